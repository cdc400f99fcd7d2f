"""Which recorded episodes a replay shows: selected from a run's tables by agent, setting
and episode, each with its moves; and the expert's optimal path from the same start."""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from racelog.agents.evaluation import EvalConfig
from racelog.agents.policy import expert_policy
from racelog.agents.rollout import rollout
from racelog.errors import RacelogError
from racelog.model.oracles import oracle_for, simulator_for
from racelog.model.physics import ACTIONS, OUTCOMES, REWARDS, visited_cells
from racelog.model.track import Track
from racelog.store.schema import EPISODE_OUTCOMES

STEP_COLUMNS = [
    "step",
    "x",
    "y",
    "vx",
    "vy",
    "ax",
    "ay",
    "applied_ax",
    "applied_ay",
    "next_x",
    "next_y",
    "next_vx",
    "next_vy",
    "reward",
    "outcome",
    "action_class",
]


@dataclass
class Episode:
    """One recorded episode: its facts and its steps as arrays."""

    run_id: str
    phase: str
    agent: str
    setting: str
    episode: int
    outcome: str
    steps: int
    total_reward: float
    discounted_return: float
    cols: dict[str, np.ndarray]

    @property
    def label(self) -> str:
        return f"{self.phase}-{self.agent}-{self.setting}-ep{self.episode}".replace(":", "_")

    def positions(self, track: Track) -> np.ndarray:
        """(steps+1, 2) positions: the start, then after each move (the end cell if it ended)."""
        c = self.cols
        pts = np.empty((len(c["x"]) + 1, 2), dtype=np.float32)
        pts[0] = c["x"][0], c["y"][0]
        pts[1:, 0], pts[1:, 1] = c["next_x"], c["next_y"]  # p + v' of running moves
        if len(c["x"]) and c["outcome"][-1] != "running":
            pts[-1] = self.move_cells(track, last=True)[0][-1]  # where the last move ended
        return pts

    def move_cells(self, track: Track, last: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Cells each move visits up to where it ended (goal or crash cell included), back
        to back, and their counts per move (``last``: the last move only)."""
        c = self.cols
        at = slice(len(c["x"]) - 1, None) if last else slice(None)
        return visited_cells(track, *(c[k][at] for k in ("x", "y", "next_vx", "next_vy")))


def select_episodes(
    root: str | os.PathLike,
    run_id: str,
    phase: str | None = None,
    agent: str | None = None,
    setting: str | None = None,
    episodes: list[int] | None = None,
    where: str | None = None,
    limit: int | None = None,
) -> list[Episode]:
    """Episodes of one run matching the filters (at most ``limit``), with their steps."""
    return select_matching(root, run_id, phase, agent, setting, episodes, where, limit)[0]


def select_matching(root, run_id, phase, agent, setting, episodes, where, limit):
    """The chosen episodes, and how many matched before the limit."""
    params = {
        "phase": phase,
        "agent": agent,
        "setting": setting,
        "episodes": list(episodes) if episodes else None,
        "limit": None if limit is None else int(limit),
    }
    import duckdb  # not in the worker processes, which only write files

    from racelog.store import queries

    if where is not None:
        queries.check_condition(where)
    con = queries.connect(root, [run_id])
    try:
        con.execute(queries.sql_text("_replay_episodes", where), params)
        rows = con.execute("SELECT * FROM chosen").fetchall()
        steps = con.execute(queries.sql_text("_replay_steps")).fetchnumpy() if rows else {}
    except duckdb.Error as exc:
        raise RacelogError(f"cannot select episodes: {queries.first_line(exc)}") from None
    finally:
        con.close()
    if not rows:
        return [], 0
    k = steps["k"]
    starts = np.searchsorted(k, np.arange(len(rows) + 1))  # steps are ordered by k
    # the codes of _replay_steps.sql
    outcomes, classes = np.array(OUTCOMES), np.array(["", "optimal", "secure", "fatal"])
    out = []
    for r in rows:
        lo, hi = starts[r[10]], starts[r[10] + 1]
        cols = {c: np.asarray(steps[c][lo:hi]) for c in STEP_COLUMNS}
        cols["outcome"] = outcomes[cols["outcome"]]
        cols["action_class"] = classes[cols["action_class"]]
        out.append(
            Episode(
                r[0], r[1], r[2], r[3], int(r[4]), r[5], int(r[6]), float(r[7]), float(r[8]), cols
            )
        )
    return out, int(rows[0][9])


def resolve_agent_name(root, run_id: str, phase: str | None, agent: str | None) -> str | None:
    """``--agent best`` of a run whose agents are saved in it means ``RUN_ID:best``; an
    agent the run does not have is one line listing those it has."""
    if agent is None:
        return None
    from racelog.store import queries

    have = [r["agent"] for r in queries.query_rows("_run_agents", root, [run_id], {"phase": phase})]
    if agent in have or not have:
        return agent
    if f"{run_id}:{agent}" in have:
        return f"{run_id}:{agent}"
    raise RacelogError(
        f"run {run_id} has no agent {agent!r}{f' in phase {phase}' if phase else ''}: "
        f"its agents are {', '.join(have)}"
    )


def episode_range(root, run_id: str, phase=None, agent=None, setting=None) -> str:
    """'lo..hi' of the episode numbers matching the filters, or 'none'."""
    params = {"phase": phase, "agent": agent, "setting": setting}
    from racelog.store import queries

    row = queries.query_rows("_episode_range", root, [run_id], params)[0]
    return f"{row['lo']}..{row['hi']}" if row["n"] else "none"


def has_classes(ep: Episode) -> bool:
    """Whether the episode's steps carry action classes (deterministic settings)."""
    return bool(any(ep.cols["action_class"]))


def expert_episode(
    track: Track, start: tuple[int, int, int, int], setting: str, episode: int
) -> Episode:
    """The expert's deterministic optimal trajectory from a state, as an Episode."""
    cfg = EvalConfig()
    policy = expert_policy(oracle_for(track, cfg.speed_bound, cfg.noise_prob))
    start_state = np.array([start], dtype=np.int64)
    sim = simulator_for(track, cfg.speed_bound, cfg.noise_prob)
    run = rollout(sim, None, policy, start_state, cfg.max_steps, keep=True)
    tr, ep = run.trajectory, run.episodes
    acc = ACTIONS[tr.actions]
    cols = {
        "step": tr.t,
        **{c: tr.states[:, i] for i, c in enumerate(("x", "y", "vx", "vy"))},
        "ax": acc[:, 0],
        "ay": acc[:, 1],
        "applied_ax": acc[:, 0],
        "applied_ay": acc[:, 1],
        **{f"next_{c}": tr.next_states[:, i] for i, c in enumerate(("x", "y", "vx", "vy"))},
        "reward": REWARDS[tr.outcome],
        "outcome": np.array(OUTCOMES)[tr.outcome],
        "action_class": np.full(len(tr.t), ""),
    }
    outcome = EPISODE_OUTCOMES[int(ep["outcome"][0])]
    total = float(ep["total_reward"][0])
    return Episode("-", "eval", "expert", setting, episode, outcome, len(tr.t), total, 0.0, cols)

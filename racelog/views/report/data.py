"""The report's numbers: every one from a named query of queries/ over the study's runs,
and the ceiling (the exact goal probability of ``optimal``) from the oracle."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from racelog.errors import RacelogError
from racelog.model.oracles import oracle_for
from racelog.model.physics import NOISE_PROB, REWARD_CRASH, REWARD_GOAL, REWARD_STEP
from racelog.model.planning import UNREACHABLE
from racelog.model.settings import DEFAULT_SPEED_BOUND, EVAL_SETTINGS, parse_setting
from racelog.model.track import load_map
from racelog.store.queries import run_query
from racelog.store.studies import Study, distinct_candidates, per_setting_label
from racelog.views.report.paired import paired_goals

ORDER = ("dqn", "dqnx", "dagger", "mlp", "lr", "lda", "expert", "optimal")
LEARNERS = ("dqn", "dagger", "mlp", "lr", "lda")  # the paper's; its findings are about these
PASSIVE = ("mlp", "lr", "lda")
LABELS = {
    "dqn": "DQN (deep RL)",
    "dqnx": "DQN, NS modes with exploring starts",
    "dagger": "DAgger (active IL)",
    "mlp": "MLP (passive IL)",
    "lr": "LR (passive IL)",
    "lda": "LDA (passive IL)",
    "expert": "expert (A*, optimal)",
    "optimal": "optimal (max goal prob.)",
}
COLORS = {
    "dqn": "#1f77b4",
    "dqnx": "#17becf",
    "dagger": "#ff7f0e",
    "mlp": "#2ca02c",
    "lr": "#d62728",
    "lda": "#9467bd",
    "expert": "#000000",
    "optimal": "#7f7f7f",
}
QUALITY_SETTINGS = ("NS-ZV-D", "RS-ZV-D", "RS-RV-D")
# A claim's quantity, named by its sampled (table, column): its exact_success column
EXACT_COLUMNS = {
    ("success", "goal_rate"): "p_goal",
    ("success", "crash_rate"): "p_crash",
    ("returns", "mean_total_reward"): "expected_total_reward",
    ("steps_to_goal", "mean_steps"): "goal_steps",
    ("action_quality", "optimal"): "optimal_share",
    ("action_quality", "secure"): "secure_share",
    ("action_quality", "fatal"): "fatal_share",
}
TRACE_SETTINGS = ("NS-ZV-D", "RS-ZV-D")


def query(name: str, root: Path, runs: list[str]) -> list[dict[str, Any]]:
    """A named query of queries/ as a list of rows (dicts)."""
    cols, rows = run_query(name, root, runs)
    return [dict(zip(cols, r, strict=True)) for r in rows]


@dataclass
class ReportData:
    """Everything the report shows, as taken from the queries."""

    study: dict[str, Any]
    success: list[dict] = field(default_factory=list)
    returns: list[dict] = field(default_factory=list)
    steps_to_goal: list[dict] = field(default_factory=list)
    action_quality: list[dict] = field(default_factory=list)
    start_cells: list[dict] = field(default_factory=list)
    exact_cells: list[dict] = field(default_factory=list)  # exact_start_cells, if recorded
    traces: list[dict] = field(default_factory=list)
    training_curve: dict[str, list[dict]] = field(default_factory=dict)  # by job: dqn-NS-D
    ceiling: list[dict] = field(default_factory=list)
    paired: list[dict] = field(default_factory=list)  # McNemar on paired episodes
    findings: list[dict] = field(default_factory=list)
    # the paper's selection: each method's best candidate per setting, its rows renamed to
    # the method (None: a study from before racelog picked both ways)
    per_setting: ReportData | None = None
    candidates: list[dict] = field(default_factory=list)  # every candidate's validation rates
    exact: list[dict] = field(default_factory=list)  # exact_success of the evaluation run
    best_ranks: list[dict] = field(default_factory=list)  # DQN `best` among its checkpoints
    use_exact: bool = True  # judge on exact figures where every agent compared has them

    @property
    def smoke(self) -> bool:
        """A smoke-scale study: budgets that test the pipeline, not the methods."""
        return self.study.get("config", {}).get("scale") == "smoke"

    def agents(self) -> list[str]:
        have = {r["agent"] for r in self.success}
        return [a for a in ORDER if a in have] + sorted(have - set(ORDER))

    def settings(self) -> list[str]:
        have = {r["setting"] for r in self.success}
        return [s for s in EVAL_SETTINGS if s in have]

    def value(self, table: str, agent: str, setting: str, column: str) -> float:
        for row in getattr(self, table):
            if row["agent"] == agent and row["setting"] == setting:
                v = row.get(column)  # absent: a run recorded before the column
                return float("nan") if v is None else float(v)
        return float("nan")

    def figures(
        self, table: str, column: str, agents: list[str], setting: str
    ) -> tuple[dict[str, float], bool]:
        """The agents' values of a claim's quantity in a setting, and whether they are
        exact: exact when every one of them has its exact figure (like with like),
        sampled otherwise (or when ``use_exact`` is off)."""
        name = EXACT_COLUMNS.get((table, column))
        if self.use_exact and name is not None:
            exact = {a: self.value("exact", a, setting, name) for a in agents}
            if all(self._exact_known(a, setting, name, v) for a, v in exact.items()):
                return exact, True
        return {a: self.value(table, a, setting, column) for a in agents}, False

    def _exact_known(self, agent: str, setting: str, name: str, v: float) -> bool:
        """An exact figure the chain gave: a number, or the mean steps to a goal that is
        never reached (NaN, exactly so; a run from before the column has NaN too, with
        its goal probability above 0)."""
        if not math.isnan(v):
            return True
        return name == "goal_steps" and self.value("exact", agent, setting, "p_goal") == 0.0

    def sampled_view(self) -> ReportData:
        """The same numbers, judged on sampled rates alone (to show what noise changes)."""
        return dataclasses.replace(self, use_exact=False)


def collect(root: Path, study: Study) -> ReportData:
    """Run the queries over the study's runs."""
    m = study.manifest
    if m.get("status") != "finished" or not m.get("eval_run"):
        raise RacelogError(
            f"study {study.study_id} is {m.get('status')}, not finished: "
            f"finish it with: racelog study --resume {study.study_id} --root {root}"
        )
    run = [m["eval_run"]]
    data = ReportData(study=m)
    data.success = [r for r in query("success_rate", root, run) if r["phase"] == "eval"]
    data.returns = query("returns", root, run)
    data.steps_to_goal = query("steps_to_goal", root, run)
    data.action_quality = query("action_quality", root, run)
    data.start_cells = query("start_cells", root, run)
    data.exact_cells = query("exact_start_cells", root, run)
    data.traces = query("traces", root, run)
    data.exact = exact_figures(root, run)
    for name, job in sorted(m["jobs"].items()):
        if name.startswith(("dqn-", "dqnx-")) and job.get("run_id"):
            data.training_curve[name] = query("training_curve", root, [job["run_id"]])
    data.ceiling = ceiling(root, study, data)
    data.best_ranks = best_ranks(root, m)
    data.paired = paired(root, m["eval_run"], data.agents())
    data.candidates = distinct_candidates(m.get("candidate_scores", []))
    if m.get("eval_paper_run"):
        data.per_setting = per_setting_view(root, m, data)
    return data


def per_setting_view(root: Path, m: dict, data: ReportData) -> ReportData:
    """The numbers under the paper's selection: in each setting, each method's row is
    that of its best candidate for the setting (run ``eval_paper_run``, the same seed,
    starts and noise as ``eval_run``); expert and optimal as in the main evaluation."""
    run = [m["eval_paper_run"]]
    label = {
        per_setting_label(method, s): (method, s)
        for method, by_setting in m["picks_per_setting"].items()
        for s in by_setting
    }

    def keep(rows: list[dict], base: list[dict]) -> list[dict]:
        mine = [
            r | {"agent": label[r["agent"]][0]}
            for r in rows
            if label.get(r["agent"], (None, None))[1] == r["setting"]
        ]
        return mine + [r for r in base if r["agent"] in ("expert", "optimal")]

    view = ReportData(study=m)
    success = [r for r in query("success_rate", root, run) if r["phase"] == "eval"]
    view.success = keep(success, data.success)
    view.returns = keep(query("returns", root, run), data.returns)
    view.steps_to_goal = keep(query("steps_to_goal", root, run), data.steps_to_goal)
    view.action_quality = keep(query("action_quality", root, run), data.action_quality)
    view.exact = keep(exact_figures(root, run), data.exact)
    return view


def best_ranks(root: Path, m: dict) -> list[dict]:
    """Each DQN job's `best` among its checkpoints, exactly (as the query best_rank does
    for a run that evaluates its own `best`): its exact goal probability (the validation
    run's exact figures of ``METHOD.MODE.best``) against the exact curve of the job's run
    (the online network at every checkpoint): its rank (1: none higher) and the gap."""
    if not m.get("validation_run"):
        return []
    exact = {(r["agent"], r["setting"]): r["p_goal"]
             for r in query("exact_success", root, [m["validation_run"]])}  # fmt: skip
    out = []
    for name, job in sorted(m["jobs"].items()):
        if not (name.startswith(("dqn-", "dqnx-")) and job.get("run_id")):
            continue
        method, mode = name.split("-", 1)
        curve: dict[str, list[tuple[int, float]]] = {}
        for r in query("_training_metrics", root, [job["run_id"]]):
            if r["metric"].startswith("exact_goal_"):
                curve.setdefault(r["metric"].removeprefix("exact_goal_"), []).append(
                    (r["index"], r["value"])
                )
        for setting, points in curve.items():
            best = exact.get((f"{method}.{mode}.best", setting))
            if best is None:
                continue
            top_episode, top = max(points, key=lambda p: p[1])
            out.append({"job": name, "setting": setting, "best_p_goal": best,
                        "checkpoints": len(points),
                        "best_rank": 1 + sum(v > best + 1e-12 for _, v in points),
                        "top_episode": top_episode, "top_p_goal": top,
                        "gap": top - best})  # fmt: skip
    return out


def exact_figures(root: Path, runs: list[str]) -> list[dict]:
    """exact_success's rows, with the expected total reward (the sampled tables' total:
    the reward is paid at the end of an episode) from the exact outcome probabilities."""
    return [
        r
        | {
            "expected_total_reward": REWARD_GOAL * r["p_goal"]
            + REWARD_CRASH * r["p_crash"]
            + REWARD_STEP * r["expected_steps"]
        }
        for r in query("exact_success", root, runs)
    ]


def paired(root: Path, eval_run: str, agents: list[str]) -> list[dict]:
    """DQN against each other learner, DQN with exploring starts against DQN and DAgger,
    and DAgger against passive imitation, episode by episode (McNemar's exact test on the
    episodes only one of the two finishes)."""
    pairs = [("dqn", a) for a in LEARNERS if a != "dqn"]
    pairs += [("dqnx", "dqn"), ("dqnx", "dagger")] + [("dagger", a) for a in PASSIVE]
    have = set(agents)
    return [r for a, b in pairs if {a, b} <= have for r in paired_goals(root, eval_run, a, b)]


def ceiling(root: Path, study: Study, data: ReportData) -> list[dict]:
    """Per setting: the exact goal probability of `optimal` over the evaluated starts, and
    the expert's mean steps; each agent's goal rate and steps beside them."""
    track = load_map(study.manifest["config"]["map"])
    oracle = oracle_for(track, DEFAULT_SPEED_BOUND, NOISE_PROB)
    _, rows = run_query("_eval_starts", root, [study.manifest["eval_run"]])
    out = []
    for setting in data.settings():
        starts = np.array([r[1:] for r in rows if r[0] == setting], dtype=np.int64)
        if len(starts) == 0:
            continue
        if parse_setting(setting).noisy:
            exact = float(oracle.goal_probability(starts).mean())
        else:
            exact = float((oracle.steps_to_goal(starts) < UNREACHABLE).mean())
        expert_steps = data.value("steps_to_goal", "expert", setting, "mean_steps")
        for agent in data.agents():
            goal = data.value("success", agent, setting, "goal_rate")
            steps = data.value("steps_to_goal", agent, setting, "mean_steps")
            out.append(
                {
                    "setting": setting,
                    "agent": agent,
                    "goal_rate": goal,
                    "optimal_goal_probability": round(exact, 4),
                    "share_of_ceiling": round(goal / exact, 4) if exact > 0 else None,
                    "mean_steps": steps,
                    "expert_mean_steps": expert_steps,
                }
            )
    return out

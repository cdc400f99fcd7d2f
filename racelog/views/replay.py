"""Recorded episodes rendered offline to rerun .rrd files, opened later with the `rerun` viewer.

One file per episode (each with its own recording id, so the viewer keeps them
apart), or one file overlaying several agents from the same initial state
(the paper's traces figure, with the expert's optimal trajectory in black).
Everything is sent as columns (``rerun_columns``): a handful of chunks per
episode, not one per step. Coordinates: x = column, y = row (pointing
down, as in the map file), one cell = one unit.
"""

from __future__ import annotations

import contextlib
import itertools
import os
import tempfile
import uuid
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from racelog.agents.evaluation import EvalConfig
from racelog.agents.policy import expert_policy
from racelog.agents.rollout import rollout
from racelog.errors import RacelogError
from racelog.model.oracles import oracle_for, simulator_for
from racelog.model.physics import ACTIONS, OUTCOMES, REWARDS, visited_cells
from racelog.model.track import FREE, GOAL, START, WALL, Track
from racelog.store.runs import find_run, read_manifest, run_track, write_atomic
from racelog.store.schema import EPISODE_OUTCOMES
from racelog.views import rerun_columns as cols
from racelog.views.workers import (
    MANY,
    default_workers,
    names_one_file,
    pandas_hidden,
    replay_pool,
    wants_pool,
)

CELL_COLORS = {
    WALL: (60, 60, 60),
    FREE: (235, 235, 230),
    START: (150, 70, 200),
    GOAL: (40, 170, 70),
}
AGENT_COLORS = [
    (31, 119, 180),
    (255, 127, 14),
    (214, 39, 40),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (188, 189, 34),
    (23, 190, 207),
    (44, 160, 44),
]
COLOR_NAMES = ["blue", "orange", "red", "purple", "brown", "pink", "olive", "cyan", "green"]
EXPERT_COLOR = (0, 0, 0)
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
    return _select(root, run_id, phase, agent, setting, episodes, where, limit)[0]


def _select(root, run_id, phase, agent, setting, episodes, where, limit):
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


def _log_map(rec: rr.RecordingStream, track: Track) -> None:
    """The map as an image, one pixel per cell, shifted so cell (x, y) is centred on (x, y)."""
    entities = _MAP_ENTITIES.get(track.sha256)
    if entities is None:  # built once per map: building the image costs more than logging it
        palette = np.array([CELL_COLORS[c] for c in range(4)], dtype=np.uint8)
        image = rr.Image(
            palette[track.grid], color_model="RGB", draw_order=-10.0, magnification_filter="Nearest"
        )
        shift = rr.Transform3D(translation=[-0.5, -0.5, 0.0])
        entities = [("map", cols.converted(shift)), ("map/cells", cols.converted(image))]
        _MAP_ENTITIES[track.sha256] = entities
    for path, components in entities:
        cols.log_static(rec, path, components)


_MAP_ENTITIES: dict[str, list[tuple[str, object]]] = {}  # by map sha256


APPLICATION = "racelog"
TRAIL = 100  # moves in a car's trail (the whole route is drawn faint beside it)
EPISODE_BASE = "episodes/episode"  # one entity path in every episode file: one cached blueprint
EXPERT_BASE = "episodes/expert-optimal-path"

# The motion panel's three lines (instances of plots/motion, in this order) and colours.
MOTION = [
    ("speed", (31, 119, 180)),  # max(|vx'|, |vy'|)
    ("vx", (44, 160, 44)),
    ("vy", (255, 127, 14)),
]
MOTION_SERIES = [("speed max(|vx|, |vy|)" if n == "speed" else n, c) for n, c in MOTION]
# The action classes' point series: instance i of plots/action_class is the class of code i.
CLASS_SERIES = [("optimal", (44, 160, 44)), ("secure", (240, 170, 0)), ("fatal", (214, 39, 40))]
CLASS_CODES = {name: code for code, (name, _) in enumerate(CLASS_SERIES)}
REWARD = [("reward", (120, 60, 160))]


def _steps_axis(n: int) -> rrb.TimeAxis:
    """An x axis over the whole episode (or run): the file opens with everything in view."""
    return rrb.TimeAxis(
        view_range=rrb.TimeRange(
            start=rrb.TimeRangeBoundary.absolute(seq=0),
            end=rrb.TimeRangeBoundary.absolute(seq=max(int(n), 1)),
        )
    )


def _episode_blueprint(ep: Episode) -> bytes:
    """The blueprint of an episode file as .rbl bytes, one per kind of episode (with or
    without action classes, largest speed) and process: building one costs more than a
    short episode."""
    c = ep.cols
    vmax = int(max(np.abs(c["next_vx"]).max(initial=0), np.abs(c["next_vy"]).max(initial=0)))
    return _stored_blueprint(has_classes(ep), vmax)


@lru_cache(maxsize=64)
def _stored_blueprint(with_classes: bool, vmax: int) -> bytes:
    """A layout saved as a blueprint file once, for rerun's loader to copy into each
    episode file (an in-memory blueprint can be written into one file only)."""
    with tempfile.TemporaryDirectory(prefix="racelog-blueprint-") as folder:
        path = Path(folder) / "episode.rbl"
        _episode_layout(with_classes, vmax).save(APPLICATION, path)
        return path.read_bytes()


def _episode_layout(with_classes: bool, vmax: int) -> rrb.Blueprint:
    """Track on the left; reward, motion (and action classes) with their own fixed value
    axes, and the episode's facts on the right. Time axes and legends are the viewer's
    defaults (the whole episode; each view property is a chunk of every file)."""
    panels = [
        rrb.TimeSeriesView(
            name="reward of each move",
            origin="/plots/reward",
            axis_y=rrb.ScalarAxis(range=(-55.0, 105.0)),
        ),
        rrb.TimeSeriesView(
            name="speed and velocity after each move",
            origin="/plots/motion",
            axis_y=rrb.ScalarAxis(range=(-vmax - 0.5, vmax + 0.5)),
        ),
    ]
    if with_classes:
        panels.append(
            rrb.TimeSeriesView(
                name="action class: 0 optimal, 1 secure, 2 fatal",
                origin="/plots/action_class",
                axis_y=rrb.ScalarAxis(range=(-0.5, 2.5), zoom_lock=True),
            )
        )
    panels.append(rrb.TextDocumentView(name="episode", origin="/facts"))
    vertical = rrb.Vertical(*panels, row_shares=[2] * (len(panels) - 1) + [3])
    return _track_beside(vertical, [EPISODE_BASE])


def _trail_ranges(bases: list[str]) -> dict[str, rrb.VisibleTimeRanges]:
    """Per trail entity, the visible time range of its last TRAIL segments."""
    last = rrb.VisibleTimeRanges(
        rrb.VisibleTimeRange(
            "step",
            start=rrb.TimeRangeBoundary.cursor_relative(seq=-(TRAIL - 1)),
            end=rrb.TimeRangeBoundary.cursor_relative(),
        )
    )
    return {f"{base}/trail": last for base in bases}


def _track_beside(right, bases: list[str]) -> rrb.Blueprint:
    """The track (with the trails of the episodes under ``bases``) left of ``right``."""
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial2DView(
                name="track",
                origin="/",
                contents=["map/**", "episodes/**"],
                overrides=_trail_ranges(bases),
            ),
            right,
            column_shares=[3, 2],
        ),
        rrb.TimePanel(timeline="step", play_state="following", state="collapsed"),
        collapse_panels=True,
    )


def _log_episode(
    rec: rr.RecordingStream,
    ep: Episode,
    track: Track,
    base: str,
    color,
    trail_only: bool = False,
    width: float = 0.08,
    path: bool = False,
):
    """Columnar logging of one episode on the `step` timeline under entity `base`: the
    car, its trail (the last TRAIL moves; with ``path`` also the whole route, faint
    and static)."""
    c = ep.cols
    n = len(c["x"])
    pos = ep.positions(track)  # n + 1 rows
    moves = np.arange(1, n + 1)
    color = tuple(int(v) for v in color)
    P = rr.Points2D
    if path:
        faint = color + (90,)
        rec.log(f"{base}/path", rr.LineStrips2D([pos], colors=[faint], radii=[0.04]), static=True)
    # the car and its trail so far, each row with its colour and size (one chunk an entity)
    car = {
        cols.descriptor(P, "positions"): cols.vec2(pos),
        **_styled(P, color, 0.35, n + 1),
    }
    cols.send(rec, f"{base}/car", np.arange(n + 1), car)
    # the trail: move k's segment at step k; the blueprint shows the last TRAIL of them
    # (a visible time range on `trail`, see _trail_ranges), so the data grows with n only
    segments = np.stack([pos[:-1], pos[1:]], axis=1).reshape(-1, 2)
    strips = {
        cols.descriptor(rr.LineStrips2D, "strips"): cols.strips2(segments, np.full(n, 2)),
        **_styled(rr.LineStrips2D, color, width, n),
    }
    cols.send(rec, f"{base}/trail", moves, strips)
    if trail_only:
        return
    cells, counts = ep.move_cells(track)
    visited = {
        cols.descriptor(P, "positions"): cols.vec2(cells, counts),
        **_styled(P, (250, 200, 0), 0.2, n),
    }
    cols.send(rec, f"{base}/visited", moves, visited)
    _log_arrows(rec, ep, f"{base}/arrows", pos)
    if ep.outcome in ("goal", "crash"):
        marker = (40, 200, 60) if ep.outcome == "goal" else (220, 20, 20)
        arrays = {
            cols.descriptor(P, "positions"): cols.vec2(pos[-1:]),
            cols.descriptor(P, "colors"): cols.colors([marker]),
            cols.descriptor(P, "radii"): cols.floats([0.6], "float32"),
            cols.descriptor(P, "labels"): cols.texts([ep.outcome]),
        }
        cols.send(rec, f"{base}/{ep.outcome}", [n], arrays)
    _log_step_plots(rec, ep, moves)


ARROW_COLORS = [(30, 30, 200), (0, 160, 220), (230, 60, 0)]  # velocity, chosen, applied


def _log_arrows(rec: rr.RecordingStream, ep: Episode, path: str, pos: np.ndarray) -> None:
    """At each step, from the car's position: its velocity, and the chosen and the applied
    acceleration of the decision taken there (none after the last move); one entity with a
    colour per arrow, so one chunk."""
    c = ep.cols
    n = len(c["x"])
    velocity = np.empty((n + 1, 2), dtype=np.float32)
    velocity[0] = c["vx"][0], c["vy"][0]
    velocity[1:, 0], velocity[1:, 1] = c["next_vx"], c["next_vy"]
    chosen = np.stack([c["ax"], c["ay"]], axis=1)
    applied = np.stack([c["applied_ax"], c["applied_ay"]], axis=1)
    vectors = np.concatenate([np.stack([velocity[:n], chosen, applied], 1).reshape(-1, 2),
                              velocity[n:]])  # fmt: skip
    origins = np.concatenate([np.repeat(pos[:n], 3, axis=0), pos[n:]])
    counts = np.full(n + 1, 3)
    counts[n] = 1
    arrays = {
        cols.descriptor(rr.Arrows2D, "origins"): cols.vec2(origins, counts),
        cols.descriptor(rr.Arrows2D, "vectors"): cols.vec2(vectors, counts),
        cols.descriptor(rr.Arrows2D, "colors"): cols.colors(
            ARROW_COLORS * n + ARROW_COLORS[:1], counts
        ),  # fmt: skip
    }
    cols.send(rec, path, np.arange(n + 1), arrays)


def _styled(archetype: type, color: tuple[int, ...], size: float, rows: int) -> dict:
    """A colour and a radius in each of ``rows`` rows of points or strips: sent in their
    data's chunk rather than as a static chunk of their own (each chunk costs a file
    about 0.13 ms)."""
    return {
        cols.descriptor(archetype, "colors"): cols.colors([color], np.full(rows, 1), repeat=True),
        cols.descriptor(archetype, "radii"): cols.floats(np.full(rows, size), "float32"),
    }


def _named(kind: type, series: list[tuple[str, tuple[int, ...]]], rows: int) -> dict:
    """The names and colours of a panel's series (instance i of each row is series i) in
    every one of ``rows`` rows: in the data's chunk rather than a static chunk of its own;
    points get a marker size."""
    counts = np.full(rows, len(series))
    style = {
        cols.descriptor(kind, "names"): cols.texts([n for n, _ in series] * rows, counts),
        cols.descriptor(kind, "colors"): cols.colors([c for _, c in series], counts, repeat=True),
    }
    if kind is rr.SeriesPoints:
        sizes = np.full(rows * len(series), 4.0)
        style[cols.descriptor(kind, "marker_sizes")] = cols.floats(sizes, "float32", counts)
    return style


def has_classes(ep: Episode) -> bool:
    """Whether the episode's steps carry action classes (deterministic settings)."""
    return bool(any(ep.cols["action_class"]))


def _log_step_plots(rec: rr.RecordingStream, ep: Episode, moves: np.ndarray) -> None:
    """The per-step series, one chunk a panel: reward; speed, vx and vy (three scalars a
    row, a line each); the action classes if any (three a row, a point series each, the
    value at the step's class and NaN, drawn as nothing, at the others)."""
    c = ep.cols
    n = len(moves)
    scalars = cols.descriptor(rr.Scalars, "scalars")
    reward = {scalars: cols.floats(c["reward"]), **_named(rr.SeriesLines, REWARD, n)}
    cols.send(rec, "plots/reward", moves, reward)
    speed = np.maximum(np.abs(c["next_vx"]), np.abs(c["next_vy"]))
    motion = np.stack([speed, c["next_vx"], c["next_vy"]], axis=1).astype(np.float64)
    lines = {scalars: cols.vectors(motion), **_named(rr.SeriesLines, MOTION_SERIES, n)}
    cols.send(rec, "plots/motion", moves, lines)
    if not has_classes(ep):
        return
    values = np.full((n, len(CLASS_CODES)), np.nan)
    for name, code in CLASS_CODES.items():
        values[c["action_class"] == name, code] = code
    points = {scalars: cols.vectors(values), **_named(rr.SeriesPoints, CLASS_SERIES, n)}
    cols.send(rec, "plots/action_class", np.arange(n), points)


def _facts(ep: Episode) -> str:
    classes = (
        "- action classes (per-step panel): how the chosen action compares with the "
        "exact oracle: 0 optimal, 1 secure (no crash is forced), 2 fatal\n"
        if has_classes(ep)
        else "- no action classes: they are computed in deterministic settings only\n"
    )
    return (
        f"### {ep.agent} · {ep.setting} · episode {ep.episode}\n\n"
        f"- run: `{ep.run_id}` ({ep.phase})\n- outcome: **{ep.outcome}**\n"
        f"- steps: {ep.steps}\n- total reward: {ep.total_reward:g}\n"
        f"- discounted return: {ep.discounted_return:.3f}\n"
        f"- start: ({int(ep.cols['x'][0])}, {int(ep.cols['y'][0])}) velocity "
        f"({int(ep.cols['vx'][0])}, {int(ep.cols['vy'][0])})\n"
        "- track: the car (dot), its trail, the cells each move crosses (yellow), velocity "
        "(dark blue), chosen (light blue) and applied (red) acceleration\n" + classes
    )


def _log_speed(rec: rr.RecordingStream, ep: Episode, path: str) -> None:
    """The speed max(|vx'|, |vy'|) after each move, on the `step` timeline."""
    c = ep.cols
    speed = np.maximum(np.abs(c["next_vx"]), np.abs(c["next_vy"])).astype(np.float64)
    scalars = {cols.descriptor(rr.Scalars, "scalars"): cols.floats(speed)}
    cols.send(rec, path, np.arange(1, len(speed) + 1), scalars)


def _new_recording(layout: rrb.Blueprint | None = None):
    """A recording held in memory until _write_file (with ``layout`` as the default
    blueprint): through rerun's file sink a small file costs 1.1-1.2x the CPU
    (benchmarks/bench_replay.py), and on a full disk the sink can stall, where a write
    of the finished bytes fails with a plain OSError."""
    rec = rr.RecordingStream(APPLICATION, recording_id=str(uuid.uuid4()), send_properties=False)
    memory = rec.memory_recording()
    if layout is not None:
        rr.send_blueprint(layout, make_active=False, make_default=True, recording=rec)
    return rec, memory


def _write_file(path: Path, rec: rr.RecordingStream, memory) -> Path:
    """A recording's bytes (with rerun's footer) into ``path``, whole or not at all."""
    data = memory.drain_as_bytes()
    rec.disconnect()
    try:
        write_atomic(path, data, durable=False)
    except OSError as exc:
        raise RacelogError(f"cannot write the replay {path}: {exc.strerror or exc}") from None
    return path


RELEASE_EVERY = 16  # files between releases of closed recordings (see release_recordings)
_WRITTEN = itertools.count(1)  # numbers the files this process writes


def write_episode(path: Path, track: Track, ep: Episode) -> Path:
    """One episode to one .rrd file."""
    rec, memory = _new_recording()
    log_episode_file(rec, track, ep)
    _write_file(path, rec, memory)
    if next(_WRITTEN) % RELEASE_EVERY == 0:
        release_recordings()
    return path


def log_episode_file(rec: rr.RecordingStream, track: Track, ep: Episode) -> None:
    """What an episode file holds, logged to ``rec``: its layout, the map, the episode's
    facts, the car's path and the per-step panels."""
    rr.log_file_from_contents("episode.rbl", _episode_blueprint(ep), recording=rec)
    _log_map(rec, track)
    rec.log("facts/episode", rr.TextDocument(_facts(ep), media_type="text/markdown"), static=True)
    _log_episode(rec, ep, track, EPISODE_BASE, AGENT_COLORS[0], path=True)


def release_recordings() -> None:
    """Free the recordings nothing refers to any more: rerun keeps each one's two threads
    and buffers until asked (rerun-io/rerun#2116), about 0.4 MB a file, so a process that
    wrote 1,000 replays held 500 MB and 2,000 threads."""
    from rerun import bindings

    bindings.flush_and_cleanup_orphaned_recordings()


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


def write_episodes(
    track: Track,
    jobs: list[tuple[Path, Episode]],
    workers: int | None = None,
    progress: bool = False,
    pool=None,
) -> None:
    """Many episode files, split between this process and worker processes (rerun's
    per-file cost is Python-bound; by default one worker less than the CPUs, as this
    process writes too; ``pool`` from replay_pool if started earlier), with a progress
    bar from MANY files on if ``progress``."""
    from tqdm import tqdm

    if workers is None:
        workers = default_workers()
    with (
        tqdm(
            total=len(jobs), desc="replay", unit="file", disable=not progress or len(jobs) < MANY
        ) as bar,
        pandas_hidden(),
    ):
        if len(jobs) < MANY or workers < 1:
            for path, ep in jobs:
                write_episode(path, track, ep)
                bar.update()
            return
        from concurrent.futures import as_completed

        size = max(1, min(8, len(jobs) // (4 * (workers + 1))))
        chunks = [jobs[i : i + size] for i in range(0, len(jobs), size)]
        pool = pool or replay_pool(workers)
        try:
            futures = [pool.submit(_write_chunk, track, chunk) for chunk in chunks]
            for fut in futures:
                fut.add_done_callback(_counted(bar))
            # this process writes chunks from the end while the workers start and work,
            # until it reaches one a worker has taken
            for chunk, fut in zip(reversed(chunks), reversed(futures), strict=True):
                if not fut.cancel():
                    break
                bar.update(_write_chunk(track, chunk))
            for fut in as_completed([f for f in futures if not f.cancelled()]):
                fut.result()  # a worker's error, raised here
        except BaseException:  # a full disk, say: the files not begun are not tried
            pool.shutdown(wait=True, cancel_futures=True)
            raise
        pool.shutdown(wait=True)


def _counted(bar):
    """A done-callback adding a worker's files to the progress bar as they finish (a
    chunk this process took back, cancelled, it counts itself)."""

    def count(fut) -> None:
        if not fut.cancelled() and fut.exception() is None:
            bar.update(fut.result())

    return count


def _write_chunk(track: Track, jobs: list[tuple[Path, Episode]]) -> int:
    for path, ep in jobs:
        write_episode(path, track, ep)
    return len(jobs)


def write_compare(
    path: Path,
    track: Track,
    episodes: list[Episode],
    expert: Episode | None,
    labels: list[str] | None = None,
) -> Path:
    """Several agents' episodes from one initial state overlaid, each under a short label;
    earlier traces are drawn wider, so a trace that coincides with a later one still shows
    around it. The expert's optimal path is the thin black line."""
    labels = labels or [ep.agent for ep in episodes]
    right = rrb.Vertical(
        rrb.TimeSeriesView(name="speed after each move", origin="/plots/speed"),
        rrb.TextDocumentView(name="traces", origin="/facts"),
        row_shares=[1, 1],
    )
    bases = [f"episodes/{label}" for label in labels] + [EXPERT_BASE] * (expert is not None)
    rec, memory = _new_recording(_track_beside(right, bases))
    _log_map(rec, track)
    lines = ["### traces from one initial state\n"]
    n = len(episodes)
    for i, (ep, label) in enumerate(zip(episodes, labels, strict=True)):
        color = AGENT_COLORS[i % len(AGENT_COLORS)]
        width = 0.08 + 0.07 * (n - 1 - i)  # the first is the widest
        _log_episode(rec, ep, track, f"episodes/{label}", color, trail_only=True, width=width)
        series = f"plots/speed/{label}"
        rec.log(series, rr.SeriesLines(colors=[color], names=[label]), static=True)
        _log_speed(rec, ep, series)
        lines.append(
            f"- **{label}** ({COLOR_NAMES[i % len(COLOR_NAMES)]}): {ep.outcome} in {ep.steps} "
            f"steps, discounted return {ep.discounted_return:.3f}"
        )
    if expert is not None:
        _log_episode(rec, expert, track, EXPERT_BASE, EXPERT_COLOR, trail_only=True, width=0.05)
        lines.append(
            f"- **the expert's optimal path** (thin black line, deterministic, from the "
            f"same start): {expert.outcome} in {expert.steps} steps"
        )
    rec.log(
        "facts/compare", rr.TextDocument("\n".join(lines), media_type="text/markdown"), static=True
    )
    return _write_file(path, rec, memory)


# Training-view panels: title -> the metrics drawn in it (each run its own colour).
TRAINING_PANELS = {
    "mean discounted return of the last 100 episodes": ["mean_return_100"],
    "goal rate of the last 100 episodes": ["goal_rate_100"],
    "epsilon": ["epsilon"],
    "loss (MSE of the learning step)": ["loss"],
    "TD error (mean |Q - target| of the batch)": ["td_error"],
    "Q of the replayed actions (mean, max)": ["q_mean", "q_max"],
    "validation goal rate of each snapshot": ["val_goal_rate", "val_goal_rate_iteration"],
}


def write_training(path: Path, root: str | os.PathLike, run_ids: list[str]) -> Path:
    """Runs' training curves on an `episode` timeline (an `index` one for imitation
    metrics): a panel per quantity, a colour per run, the whole run in view."""
    if isinstance(run_ids, str):
        run_ids = [run_ids]
    from racelog.store import queries

    rows = queries.query_numpy("_training_metrics", root, run_ids)
    if len(rows["index"]) == 0:
        raise RacelogError(f"run {', '.join(run_ids)} has no training metrics")
    metrics = set(rows["metric"].tolist())
    top = max(int(rows["index"].max()), 1)
    shown = {m for ms in TRAINING_PANELS.values() for m in ms} | {"learning_step"}
    panels = [
        rrb.TimeSeriesView(
            name=title,
            origin="/training",
            contents=[f"/training/{m}/**" for m in ms],
            axis_x=_steps_axis(top),
        )
        for title, ms in TRAINING_PANELS.items()
        if metrics & set(ms)
    ]
    others = sorted(metrics - shown)
    if others:
        panels.append(
            rrb.TimeSeriesView(
                name=f"other metrics ({', '.join(others)})",
                origin="/training",
                contents=[f"/training/{m}/**" for m in others],
                axis_x=_steps_axis(top),
            )
        )
    rec, memory = _new_recording(
        rrb.Blueprint(
            rrb.Grid(*panels),
            rrb.TimePanel(timeline="episode", state="collapsed"),
            collapse_panels=True,
        )
    )
    colors = {}
    keys = list(zip(rows["run_id"], rows["agent"], rows["metric"], strict=True))
    lo = 0
    for i in range(1, len(keys) + 1):
        if i == len(keys) or keys[i] != keys[lo]:
            run_id, agent, metric = keys[lo]
            who = run_id if len(run_ids) > 1 else agent
            color = colors.setdefault(who, AGENT_COLORS[len(colors) % len(AGENT_COLORS)])
            entity = f"training/{metric}/{who}".replace(":", "_")
            style = rr.SeriesLines(colors=[color], names=[f"{who} {metric}"])
            rec.log(entity, style, static=True)
            index, value = _thinned(rows["index"][lo:i], rows["value"][lo:i])
            rec.send_columns(
                entity,
                [rr.TimeColumn("episode", sequence=index)],
                rr.Scalars.columns(scalars=value),
            )
            lo = i
    return _write_file(path, rec, memory)


MAX_POINTS = 5_000  # per training series: a curve of 100,000 episodes loads in a blink


def _thinned(index: np.ndarray, value: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every k-th point of a long series (and its last), at most about MAX_POINTS."""
    k = -(-len(index) // MAX_POINTS)
    if k <= 1:
        return index, value
    keep = np.unique(np.append(np.arange(0, len(index), k), len(index) - 1))
    return index[keep], value[keep]


# --- what `racelog replay` does ----------------------------------------------------------


@dataclass
class ReplayResult:
    """The .rrd files written, and how many matching episodes were left out."""

    paths: list[Path]
    what: str  # "episodes", "training" or "compare"
    left_out: int = 0
    limit: int | None = None

    def text(self) -> str:
        if self.what != "episodes":
            return f"wrote {self.paths[0]}  (open with: rerun {self.paths[0]})"
        where = self.paths[0] if len(self.paths) == 1 else self.paths[0].parent
        lines = [
            f"wrote {len(self.paths)} replay file(s) to {where}  (open with: rerun {self.paths[0]})"
        ]
        if self.left_out:
            lines.append(
                f"left out {self.left_out:,} more matching episode(s) (--limit {self.limit}; "
                "narrow with --agent, --setting, --episode, --where or raise --limit)"
            )
        return "\n".join(lines)


DEFAULT_LIMIT = 10  # episodes a replay writes unless --limit says otherwise


def replay(
    run: str | list[str],
    *,
    root: str | os.PathLike = "recordings",
    phase: str = "eval",
    agent: str | None = None,
    setting: str | None = None,
    episode: int | list[int] | None = None,
    where: str | None = None,
    limit: int | None = None,
    out: str | os.PathLike | None = None,
    compare: list[str] | None = None,
    training: bool = False,
    progress: bool = True,
    pool=None,
) -> ReplayResult:
    """Render recorded episodes of a run to .rrd files (default ``RUN/replays/``; at most
    ``limit`` of them, 10 unless given); with ``training`` the training curves of one or
    more runs in one file; with ``compare`` one episode of several runs or agents
    (``[LABEL=]RUN[:AGENT]``) overlaid with the expert's optimal path. ``pool``: replay
    workers started earlier (``workers.replay_pool``), else started here if many files
    may be written."""
    runs = [run] if isinstance(run, str) else list(run)
    if not runs:
        raise RacelogError("replay needs a run")
    if len(runs) > 1 and not training:
        raise RacelogError("several runs go together only with --training (or use --compare)")
    episodes = [episode] if isinstance(episode, int) else list(episode or [])
    if limit is not None and limit < 1:
        raise RacelogError(f"--limit must be positive, got {limit}")
    if compare:
        return _replay_compare(runs[0], compare, root, setting, episodes, out)
    paths = [find_run(root, r) for r in runs]
    if training:
        target = Path(out) if out else paths[0] / "replays" / "training.rrd"
        target.parent.mkdir(parents=True, exist_ok=True)
        return ReplayResult([write_training(target, root, runs)], "training")
    run, path = runs[0], paths[0]
    track = run_track(read_manifest(path / "run.json"))
    limit = limit or max(DEFAULT_LIMIT, len(episodes))
    one_file = names_one_file(out)
    with contextlib.ExitStack() as stack:
        if pool is None and wants_pool(limit, out):  # they start while episodes are selected
            pool = stack.enter_context(replay_pool())
        return _replay_episodes(track, run, path, root, phase, agent, setting, episodes,
                                where, limit, out, one_file, progress, pool)  # fmt: skip


def _replay_episodes(
    track, run, path, root, phase, agent, setting, episodes, where, limit, out, one_file,
    progress, pool,
) -> ReplayResult:  # fmt: skip
    agent = resolve_agent_name(root, run, phase, agent)
    chosen, matching = _select(root, run, phase, agent, setting, episodes, where, limit)
    if not chosen:
        if episodes:
            have = episode_range(root, run, phase, agent, setting)
            raise RacelogError(
                f"no episode {', '.join(map(str, episodes))} of run {run} matches the "
                f"filters (episodes there: {have})"
            )
        raise RacelogError(f"no episode of run {run} matches the filters")
    if one_file and len(chosen) > 1:
        raise RacelogError(
            f"--out {out} names one file, but {matching:,} episodes match; give a folder, "
            "or narrow the choice to one episode (--episode N, --limit 1)"
        )
    if one_file:
        paths = [Path(out)]
    else:
        folder = Path(out) if out else path / "replays"
        paths = [folder / f"{ep.label}.rrd" for ep in chosen]
    for folder in {p.parent for p in paths}:
        folder.mkdir(parents=True, exist_ok=True)
    write_episodes(track, list(zip(paths, chosen, strict=True)), progress=progress, pool=pool)
    return ReplayResult(paths, "episodes", matching - len(chosen), limit)


def _compare_spec(spec: str) -> tuple[str | None, str, str]:
    """[LABEL=]RUN[:AGENT] -> (label or None, run id, agent or '')."""
    label, _, rest = spec.rpartition("=")
    run_id, _, agent = rest.partition(":")
    return label or None, run_id, agent


def _replay_compare(run, compare, root, setting, episodes, out) -> ReplayResult:
    """Overlay one evaluation episode of several runs or agents, the expert's in black."""
    if not setting or len(episodes) != 1:
        raise RacelogError("--compare needs --setting S and exactly one --episode N")
    chosen, labels, track = [], [], None
    for spec in [run, *compare]:
        label, run_id, agent = _compare_spec(spec)
        path = find_run(root, run_id)
        track = track or run_track(read_manifest(path / "run.json"))
        for ep in select_episodes(root, run_id, "eval", None, setting, episodes):
            wanted = not agent or ep.agent in (agent, f"{run_id}:{agent}")
            if wanted and all((e.run_id, e.agent) != (ep.run_id, ep.agent) for e in chosen):
                chosen.append(ep)
                labels.append(label or ep.agent.rpartition(":")[2])
    if not chosen:
        raise RacelogError(f"no eval episode {episodes[0]} in setting {setting} there")
    for i, label in enumerate(labels):  # the same short label twice: tell the runs apart
        if labels.count(label) > 1:
            labels[i] = f"{label} ({chosen[i].run_id[-6:]})"
    start = tuple(int(chosen[0].cols[c][0]) for c in ("x", "y", "vx", "vy"))
    expert = expert_episode(track, start, setting, episodes[0])
    default = find_run(root, _compare_spec(run)[1]) / "replays"
    target = Path(out) if out else default / f"compare-{setting}-ep{episodes[0]}.rrd"
    target.parent.mkdir(parents=True, exist_ok=True)
    write_compare(target, track, chosen, expert, labels)
    return ReplayResult([target], "compare")

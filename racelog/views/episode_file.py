"""One .rrd file per recorded episode (each with its own recording id, so the viewer
keeps them apart): the car's path and arrows, the step plots (speed, action classes,
reward) and its facts, sent as columns (``rerun_columns``): a handful of chunks per
episode, not one per step; many files are written by worker processes. The files of a
folder share one layout, ``layout.rbl`` beside them (a blueprint is about 60 KB, more
than an episode's data): ``rerun FOLDER/layout.rbl FOLDER/*.rrd``."""

from __future__ import annotations

import itertools
import tempfile
from functools import lru_cache
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from racelog.errors import WriteFailed
from racelog.model.track import Track
from racelog.store.runs import write_atomic
from racelog.views import rerun_columns as cols
from racelog.views.episodes import Episode, has_classes
from racelog.views.layout import (
    AGENT_COLORS,
    APPLICATION,
    ARROW_COLORS,
    CLASS_CODES,
    CLASS_SERIES,
    EPISODE_BASE,
    MOTION_SERIES,
    REWARD,
    log_map,
    new_recording,
    track_beside,
    write_file,
)
from racelog.views.workers import (
    MANY,
    default_workers,
    pandas_hidden,
    replay_pool,
)

LAYOUT_FILE = "layout.rbl"  # the layout of a folder's episode files, beside them


def largest_speed(ep: Episode) -> int:
    """The largest |vx| or |vy| an episode reaches."""
    c = ep.cols
    return int(max(np.abs(c["next_vx"]).max(initial=0), np.abs(c["next_vy"]).max(initial=0)))


def _episode_blueprint(ep: Episode) -> bytes:
    """The blueprint of one episode's file as .rbl bytes, one per kind of episode (with or
    without action classes, largest speed) and process: building one costs more than a
    short episode."""
    return _stored_blueprint(has_classes(ep), largest_speed(ep))


def write_layout(folder: Path, vmax: int) -> Path:
    """The shared layout of a folder of episode files, ``FOLDER/layout.rbl``: the same for
    every episode of the folder (later replays add files to it): the action-class panel
    (empty for a noisy episode, whose facts say why) and a motion axis that holds the
    largest speed of every episode written to the folder (``vmax`` and the earlier ones)."""
    path = folder / LAYOUT_FILE
    vmax = max(vmax, _layout_speed(path))
    try:
        write_atomic(path, _stored_blueprint(True, vmax), durable=False)
    except OSError as exc:
        raise WriteFailed(f"cannot write the replay layout {path}: {exc.strerror or exc}") from None
    return path


def _layout_speed(path: Path) -> int:
    """The largest speed the motion axis of a layout file holds (0: none, or no file)."""
    import rerun.chunk as rrc

    try:
        (blueprint,) = rrc.RrdReader(path).blueprints()
        ranges = [
            tuple(row[0])
            for chunk in rrc.RrdReader(path).stream(store=blueprint)
            for key, rows in chunk.to_record_batch().to_pydict().items()
            if key == "ScalarAxis:range"
            for row in rows
        ]
    except Exception:  # noqa: BLE001 - no file, or not one racelog wrote: start afresh
        return 0
    for lo, hi in ranges:
        if lo == -hi:  # the motion axis: the one symmetric about 0
            for v in range(int(hi) + 1):
                if motion_range(v)[1] == hi:
                    return v
    return 0


@lru_cache(maxsize=64)
def _stored_blueprint(with_classes: bool, vmax: int | None) -> bytes:
    """A layout saved as a blueprint file once, for rerun's loader to copy into each
    episode file (an in-memory blueprint can be written into one file only)."""
    with tempfile.TemporaryDirectory(prefix="racelog-blueprint-") as folder:
        path = Path(folder) / "episode.rbl"
        _episode_layout(with_classes, vmax).save(APPLICATION, path)
        return path.read_bytes()


# the reward axis: the crash's -50 and the goal's 100 inside the panel, clear of its edges
REWARD_RANGE = (-70.0, 120.0)


def motion_range(vmax: int) -> tuple[float, float]:
    """The speed and velocity axis of an episode whose largest |v| is ``vmax``: every
    value inside, a margin of a fifth of the range (at least 1) at either edge."""
    pad = max(1.0, 0.2 * vmax)
    return (-vmax - pad, vmax + pad)


def _episode_layout(with_classes: bool, vmax: int | None) -> rrb.Blueprint:
    """Track on the left; reward, motion (and action classes) with their own fixed value
    axes (motion fitted to the data if ``vmax`` is None), and the episode's facts on the
    right. Time axes and legends are the viewer's defaults (the whole episode; each view
    property is a chunk of every file)."""
    panels = [
        rrb.TimeSeriesView(
            name="reward of each move",
            origin="/plots/reward",
            axis_y=rrb.ScalarAxis(range=REWARD_RANGE),
        ),
        rrb.TimeSeriesView(
            name="speed and velocity after each move",
            origin="/plots/motion",
            axis_y=None if vmax is None else rrb.ScalarAxis(range=motion_range(vmax)),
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
    vertical = rrb.Vertical(*panels, row_shares=[3] * (len(panels) - 1) + [2])
    return track_beside(vertical, [EPISODE_BASE])


def log_episode(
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
    cols.send(rec, "plots/action_class", moves, points)  # move k's class at k, like the rest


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


def log_speed(rec: rr.RecordingStream, ep: Episode, path: str) -> None:
    """The speed max(|vx'|, |vy'|) after each move, on the `step` timeline."""
    c = ep.cols
    speed = np.maximum(np.abs(c["next_vx"]), np.abs(c["next_vy"])).astype(np.float64)
    scalars = {cols.descriptor(rr.Scalars, "scalars"): cols.floats(speed)}
    cols.send(rec, path, np.arange(1, len(speed) + 1), scalars)


RELEASE_EVERY = 16  # files between releases of closed recordings (see release_recordings)


_WRITTEN = itertools.count(1)  # numbers the files this process writes


def write_episode(path: Path, track: Track, ep: Episode, layout: bool = True) -> Path:
    """One episode to one .rrd file (with its layout in it, unless ``layout`` is False: a
    folder's files share ``layout.rbl``)."""
    rec, memory = new_recording()
    log_episode_file(rec, track, ep, layout)
    write_file(path, rec, memory)
    if next(_WRITTEN) % RELEASE_EVERY == 0:
        release_recordings()
    return path


def log_episode_file(rec: rr.RecordingStream, track: Track, ep: Episode, layout=True) -> None:
    """What an episode file holds, logged to ``rec``: its layout (if ``layout``), the map,
    the episode's facts, the car's path and the per-step panels."""
    if layout:
        rr.log_file_from_contents("episode.rbl", _episode_blueprint(ep), recording=rec)
    log_map(rec, track)
    rec.log("facts/episode", rr.TextDocument(_facts(ep), media_type="text/markdown"), static=True)
    log_episode(rec, ep, track, EPISODE_BASE, AGENT_COLORS[0], path=True)


def release_recordings() -> None:
    """Free the recordings nothing refers to any more: rerun keeps each one's two threads
    and buffers until asked (rerun-io/rerun#2116), about 0.4 MB a file, so a process that
    wrote 1,000 replays held 500 MB and 2,000 threads."""
    from rerun import bindings

    bindings.flush_and_cleanup_orphaned_recordings()


def write_episodes(
    track: Track,
    jobs: list[tuple[Path, Episode]],
    workers: int | None = None,
    progress: bool = False,
    pool=None,
    shared_layout: bool = True,
) -> None:
    """Many episode files, split between this process and worker processes (rerun's
    per-file cost is Python-bound; by default one worker less than the CPUs, as this
    process writes too; ``pool`` from replay_pool if started earlier), with a progress
    bar from MANY files on if ``progress``. With ``shared_layout`` each folder gets one
    ``layout.rbl`` and the files none; else each file holds its layout."""
    from racelog.progress import progress_bar

    embed = not shared_layout
    if workers is None:
        workers = default_workers()
    with (
        progress_bar(len(jobs), "replay", "file", progress and len(jobs) >= MANY) as bar,
        pandas_hidden(),
    ):
        speeds: dict[Path, int] = {}
        for path, ep in jobs if shared_layout else []:
            speeds[path.parent] = max(speeds.get(path.parent, 0), largest_speed(ep))
        for folder, vmax in speeds.items():
            write_layout(folder, vmax)
        if len(jobs) < MANY or workers < 1:
            for path, ep in jobs:
                write_episode(path, track, ep, embed)
                bar.update()
            return
        from concurrent.futures import as_completed

        size = max(1, min(8, len(jobs) // (4 * (workers + 1))))
        chunks = [jobs[i : i + size] for i in range(0, len(jobs), size)]
        pool = pool or replay_pool(workers)
        try:
            futures = [pool.submit(_write_chunk, track, chunk, embed) for chunk in chunks]
            for fut in futures:
                fut.add_done_callback(_counted(bar))
            # this process writes chunks from the end while the workers start and work,
            # until it reaches one a worker has taken
            for chunk, fut in zip(reversed(chunks), reversed(futures), strict=True):
                if not fut.cancel():
                    break
                bar.update(_write_chunk(track, chunk, embed))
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


def _write_chunk(track: Track, jobs: list[tuple[Path, Episode]], layout: bool) -> int:
    for path, ep in jobs:
        write_episode(path, track, ep, layout)
    return len(jobs)

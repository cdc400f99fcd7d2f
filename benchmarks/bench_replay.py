"""Episode replay files: the cost of one file, and of 1,000 with the worker processes.

Records the expert's evaluation on barto-big (``--episodes`` per setting, 6 settings)
into a temporary root, then:

- the CPU (every thread of this process, rerun's included) and wall time of one
  episode file, in blocks of ``--block`` files taken in turn, as racelog writes it
  (recorded in memory, written whole) and through rerun's file sink (``rec.save``),
  medians over ``--blocks`` blocks and their ratio;
- the wall time of ``racelog.replay(RUN, limit=--files)`` (workers included), median of
  ``--repeats``;
- against a bare rerun script (``bare_file``: the same episodes, the same entities and
  values, logged with ``rr.log`` per step and saved with ``rec.save``, in this process):
  the bytes of the ``--files`` files each way (racelog's with the folder's
  ``layout.rbl``) and the CPU seconds of writing them (racelog's worker processes
  included), median of ``--repeats``.

    .venv/bin/python benchmarks/bench_replay.py
"""

from __future__ import annotations

import argparse
import resource
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import rerun as rr
from timing import median_seconds

from racelog.agents.evaluation import EvalConfig, evaluate
from racelog.agents.policy import builtin_agent
from racelog.model.track import load_map
from racelog.store.recorder import Recorder
from racelog.views import episode_file, layout
from racelog.views.episodes import has_classes, select_episodes
from racelog.views.replay import replay


def through_file_sink(path: Path, track, ep) -> None:
    """The same file through rerun's file sink (flushed, then closed)."""
    rec = rr.RecordingStream(layout.APPLICATION, recording_id=str(path), send_properties=False)
    rec.save(path)
    episode_file.log_episode_file(rec, track, ep)
    rec.flush()
    rec.disconnect()


def bare_file(path: Path, track, ep) -> None:
    """The episode as a bare rerun script writes it: the map image, the facts and the path
    once, then at each step ``rr.log`` of the car, its last segment, the cells the move
    crossed, its arrows and the three panels' values; rerun's batcher makes the chunks."""
    import numpy as np

    rec = rr.RecordingStream(layout.APPLICATION, recording_id=str(path), send_properties=False)
    rec.save(path)
    palette = np.array([layout.CELL_COLORS[c] for c in range(4)], dtype=np.uint8)
    rec.log("map", rr.Image(palette[track.grid]), static=True)
    rec.log("facts", rr.TextDocument(episode_file._facts(ep), media_type="text/markdown"),
            static=True)  # fmt: skip
    c, pos = ep.cols, ep.positions(track)
    rec.log("path", rr.LineStrips2D([pos]), static=True)
    cells, counts = ep.move_cells(track)
    ends = np.cumsum(counts)
    n = len(c["x"])
    classes = has_classes(ep)
    for k in range(n + 1):
        rec.set_time("step", sequence=k)
        rec.log("car", rr.Points2D(pos[k : k + 1]))
        v = (c["vx"][0], c["vy"][0]) if k == 0 else (c["next_vx"][k - 1], c["next_vy"][k - 1])
        if k < n:
            accel = [(c["ax"][k], c["ay"][k]), (c["applied_ax"][k], c["applied_ay"][k])]
            rec.log("arrows", rr.Arrows2D(origins=[pos[k]] * 3, vectors=[v, *accel]))
        else:
            rec.log("arrows", rr.Arrows2D(origins=[pos[k]], vectors=[v]))
        if k == 0:
            continue
        rec.log("trail", rr.LineStrips2D([pos[k - 1 : k + 1]]))
        rec.log("visited", rr.Points2D(cells[ends[k - 1] - counts[k - 1] : ends[k - 1]]))
        rec.log("plots/reward", rr.Scalars(float(c["reward"][k - 1])))
        vx, vy = int(c["next_vx"][k - 1]), int(c["next_vy"][k - 1])
        rec.log("plots/motion", rr.Scalars([max(abs(vx), abs(vy)), vx, vy]))
        if classes:
            code = layout.CLASS_CODES[c["action_class"][k - 1]]
            rec.log("plots/action_class", rr.Scalars([code if i == code else np.nan
                                                       for i in range(3)]))  # fmt: skip
    if ep.outcome in ("goal", "crash"):
        rec.log(ep.outcome, rr.Points2D(pos[-1:], labels=[ep.outcome]))
    rec.flush()
    rec.disconnect()


def in_memory(path: Path, track, ep) -> None:
    episode_file.write_episode(path, track, ep)


def per_file(track, episodes, out: Path, block: int, blocks: int) -> dict[str, tuple]:
    """Median CPU and wall ms of one file, each way, blocks taken in turn."""
    ways = {"in memory (racelog)": in_memory, "rerun's file sink": through_file_sink}
    cpu = {w: [] for w in ways}
    wall = {w: [] for w in ways}
    for b in range(blocks + 1):  # the first block of each way warms up and is dropped
        chunk = [episodes[(b * block + i) % len(episodes)] for i in range(block)]
        for name, write in ways.items():
            c, t = time.process_time(), time.perf_counter()
            for i, ep in enumerate(chunk):
                write(out / f"{name[:3]}-{i}.rrd", track, ep)
            episode_file.release_recordings()
            if b:
                cpu[name].append((time.process_time() - c) / block * 1e3)
                wall[name].append((time.perf_counter() - t) / block * 1e3)
    return {w: (statistics.median(cpu[w]), statistics.median(wall[w])) for w in ways}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--episodes", type=int, default=200, help="evaluation episodes per setting")
    p.add_argument("--block", type=int, default=50, help="files per block")
    p.add_argument("--blocks", type=int, default=8, help="blocks per way")
    p.add_argument("--files", type=int, default=1000, help="files of the end-to-end replay")
    p.add_argument("--repeats", type=int, default=3, help="end-to-end replays")
    args = p.parse_args()
    track = load_map("barto-big")
    root = Path(tempfile.mkdtemp(prefix="racelog-bench-replay-"))
    try:
        cfg = EvalConfig(episodes=args.episodes)
        agent = builtin_agent("expert", track, cfg.speed_bound, cfg.noise_prob, 0)
        with Recorder(root, "eval", {}, 0, track, name="expert") as rec:
            evaluate(track, [agent], cfg, rec)
        episodes = select_episodes(root, "expert", limit=6 * args.episodes)
        out = root / "files"
        out.mkdir()
        print(f"one episode file ({len(episodes)} expert episodes of barto-big, in turn):")
        ways = per_file(track, episodes, out, args.block, args.blocks)
        for name, (cpu, wall) in ways.items():
            print(f"  {name:<22} {cpu:5.2f} ms CPU  {wall:5.2f} ms wall")
        (mem_cpu, _), (sink_cpu, _) = ways.values()
        print(f"  file sink / in memory: {sink_cpu / mem_cpu:.2f}x CPU")

        def replay_all() -> None:
            shutil.rmtree(out, ignore_errors=True)
            replay("expert", root=root, limit=args.files, out=out, progress=False)

        files = min(args.files, len(episodes))
        t = median_seconds(replay_all, args.repeats)
        print(f"{files:,} files with racelog.replay (workers included): {t:.2f} s")
        against_bare(track, episodes[:files], root, out, args.repeats)
    finally:
        shutil.rmtree(root, ignore_errors=True)


def _cpu() -> float:
    """CPU seconds of this process and of its children that have ended."""
    own, kids = (resource.getrusage(w) for w in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN))
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def against_bare(track, episodes, root: Path, out: Path, repeats: int) -> None:
    """Bytes and CPU of the same files, racelog's against the bare script's."""
    bare = root / "bare"
    cpu: dict[str, list[float]] = {"racelog": [], "bare": []}
    for _ in range(repeats):
        shutil.rmtree(out, ignore_errors=True)
        c = _cpu()
        replay("expert", root=root, limit=len(episodes), out=out, progress=False)
        cpu["racelog"].append(_cpu() - c)
        shutil.rmtree(bare, ignore_errors=True)
        bare.mkdir()
        c = _cpu()
        for i, ep in enumerate(episodes):
            bare_file(bare / f"{i}.rrd", track, ep)
        episode_file.release_recordings()
        cpu["bare"].append(_cpu() - c)
    size = {w: sum(f.stat().st_size for f in d.iterdir()) for w, d in (("racelog", out),
                                                                       ("bare", bare))}  # fmt: skip
    ours, theirs = (statistics.median(cpu[w]) for w in ("racelog", "bare"))
    print(f"{len(episodes):,} files against a bare rerun script (CPU median of {repeats}):")
    print(f"  racelog  {size['racelog'] / 1e6:7.2f} MB  {ours:6.2f} s CPU (layout.rbl included)")
    print(f"  bare     {size['bare'] / 1e6:7.2f} MB  {theirs:6.2f} s CPU")
    print(f"  ratio    {size['racelog'] / size['bare']:7.2f}x     {ours / theirs:6.2f}x")


if __name__ == "__main__":
    main()

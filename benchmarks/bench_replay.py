"""Episode replay files: the cost of one file, and of 1,000 with the worker processes.

Records the expert's evaluation on barto-big (``--episodes`` per setting, 6 settings)
into a temporary root, then:

- the CPU (every thread of this process, rerun's included) and wall time of one
  episode file, in blocks of ``--block`` files taken in turn, as racelog writes it
  (recorded in memory, written whole) and through rerun's file sink (``rec.save``, the
  way before), medians over ``--blocks`` blocks and their ratio;
- the wall time of ``racelog.replay(RUN, limit=--files)`` (workers included), median of
  ``--repeats``.

    .venv/bin/python benchmarks/bench_replay.py
"""

from __future__ import annotations

import argparse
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
from racelog.views.episodes import select_episodes
from racelog.views.replay import replay


def through_file_sink(path: Path, track, ep) -> None:
    """The same file through rerun's file sink (flushed, then closed)."""
    rec = rr.RecordingStream(layout.APPLICATION, recording_id=str(path), send_properties=False)
    rec.save(path)
    episode_file.log_episode_file(rec, track, ep)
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
    finally:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()

"""Recording throughput and overhead: the same batched evaluation with recording on and off.

Evaluates the built-in expert on the six settings (shared starts and noise) and
reports median wall times of `--repeats` interleaved runs, the number of step
rows recorded, step rows per second with recording on, and the on/off ratio.

    taskset -c 0 .venv/bin/python benchmarks/bench_recording.py
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import tempfile
import time
from pathlib import Path

from racelog.agents.evaluation import EvalConfig, evaluate
from racelog.agents.policy import builtin_agent
from racelog.model.oracles import oracle_for
from racelog.model.track import load_map
from racelog.store.recorder import Recorder


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--map", default="barto-big")
    p.add_argument("--agent", default="expert")
    p.add_argument("--episodes", type=int, default=10_000)
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args()
    track = load_map(args.map)
    cfg = EvalConfig(episodes=args.episodes)
    oracle_for(track, cfg.speed_bound, cfg.noise_prob)  # built once, outside the timings
    agent = builtin_agent(args.agent, track, cfg.speed_bound, cfg.noise_prob, 0)
    off, on, rows = [], [], 0
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        evaluate(track, [agent], cfg)
        off.append(time.perf_counter() - t0)
        root = Path(tempfile.mkdtemp(prefix="racelog-bench-"))
        t0 = time.perf_counter()
        with Recorder(root, "bench", {}, 0, track) as rec:
            evaluate(track, [agent], cfg, rec)
        on.append(time.perf_counter() - t0)
        rows = rec.counts["steps"]
        shutil.rmtree(root)
    t_off, t_on = statistics.median(off), statistics.median(on)
    print(f"{args.agent} on 6 x {args.episodes} episodes of {args.map}: {rows:,} step rows")
    print(f"  recording off  {t_off:.2f} s")
    print(f"  recording on   {t_on:.2f} s  ({rows / t_on:,.0f} recorded steps/s end to end)")
    print(f"  recording only {t_on - t_off:.2f} s  ({rows / max(t_on - t_off, 1e-9):,.0f} steps/s)")
    print(f"  on / off       {t_on / t_off:.2f}x")


if __name__ == "__main__":
    main()

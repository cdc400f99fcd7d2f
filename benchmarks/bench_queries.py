"""Query latency over a large recording: records `optimal` on the six settings (about
10 million step rows at the default size), then times each query in queries/ (median of
repeats, fresh DuckDB connection each time, as `racelog query` does).

    .venv/bin/python benchmarks/bench_queries.py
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
from racelog.model.track import load_map
from racelog.store.queries import available, run_query
from racelog.store.recorder import Recorder


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--episodes", type=int, default=62_000)
    p.add_argument("--repeats", type=int, default=5)
    args = p.parse_args()
    root = Path(tempfile.mkdtemp(prefix="racelog-bench-"))
    track = load_map("barto-big")
    cfg = EvalConfig(episodes=args.episodes)
    with Recorder(root, "bench", {}, 0, track) as rec:
        evaluate(track, [builtin_agent("optimal", track, 5, 0.1, 0)], cfg, rec)
    print(f"recorded {rec.counts['steps']:,} step rows, {rec.counts['episodes']:,} episodes")
    for name in available():
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            run_query(name, root)
            times.append(time.perf_counter() - t0)
        print(f"  {name:<16} median {statistics.median(times):.3f} s")
    shutil.rmtree(root)


if __name__ == "__main__":
    main()

"""Timings of the exact oracle and the A* expert on a map (medians of repeats).

taskset -c 0 .venv/bin/python benchmarks/bench_planning.py
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from racelog.model.planning import AStarExpert, Oracle
from racelog.model.settings import parse_setting
from racelog.model.track import load_map


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--map", default="barto-big")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--astar-states", type=int, default=50)
    args = p.parse_args()
    track = load_map(args.map)
    initial = parse_setting("RS-RV-D").initial_states(track)
    times, oracle = [], None
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        oracle = Oracle.build(track, initial)
        times.append(time.perf_counter() - t0)
    print(f"map {args.map}: oracle over {oracle.n_states:,} states reachable from "
          f"{len(initial):,} RS-RV starts: median {statistics.median(times):.3f} s")  # fmt: skip

    rng = np.random.default_rng(0)
    starts = parse_setting("NS-ZV-D").initial_states(track)
    sample = oracle.states[rng.choice(oracle.n_states, args.astar_states, replace=False)]
    for label, states in (("NS-ZV starts", starts), ("random reachable states", sample)):
        per = []
        for s in states.tolist():
            expert = AStarExpert(track)  # fresh cache: each query planned from scratch
            t0 = time.perf_counter()
            expert.optimal_actions(tuple(s))
            per.append(time.perf_counter() - t0)
        med = statistics.median(per)
        print(f"  A* optimal actions, {label} ({len(per)}): median {med:.3f} s, max {max(per):.3f}")
    expert = AStarExpert(track)
    t0 = time.perf_counter()
    for s in sample.tolist():
        expert.optimal_actions(tuple(s))
    took = time.perf_counter() - t0
    print(f"  A* with a shared cache over the same {len(sample)} states: {took:.3f} s in all")


if __name__ == "__main__":
    main()

"""Exact evaluation beside sampled evaluation: one agent in all six settings of a map.

Times, in this process (the oracle built once before, as in any run that evaluates the
expert): the exact figures alone (``evaluate_exact``), and the whole recorded
evaluation (``racelog.evaluate``) exact only (``episodes=0``) and sampled only
(``exact=False``, EPISODES a setting); medians of REPEATS, and their ratio.

    taskset -c 0 .venv/bin/python benchmarks/bench_exact.py --repeats 5
    .venv/bin/python benchmarks/bench_exact.py --agent recordings/RUN_ID/agents/best.pt
"""

from __future__ import annotations

import argparse
import tempfile

from timing import median_seconds

import racelog
from racelog.agents.exact import ExactConfig, evaluate_exact
from racelog.agents.saved import resolve_agent
from racelog.model.oracles import oracle_for
from racelog.model.track import load_map


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--map", default="barto-big")
    p.add_argument("--agent", default="expert", help="expert, optimal or a saved agent's path")
    p.add_argument("--episodes", type=int, default=10_000, help="sampled episodes a setting")
    p.add_argument("--repeats", type=int, default=5)
    args = p.parse_args()
    track = load_map(args.map)
    oracle_for(track, 5, 0.1)  # built once per process in every run that evaluates
    agent = resolve_agent(args.agent, track, ".", 5, 0.1, 0)
    alone = median_seconds(lambda: evaluate_exact(track, [agent], ExactConfig()), args.repeats)
    with tempfile.TemporaryDirectory() as out:

        def run(**kw):
            return lambda: racelog.evaluate(
                [args.agent], map=args.map, root=out, progress=False, **kw
            )

        exact = median_seconds(run(episodes=0, exact=True), args.repeats)
        sampled = median_seconds(run(episodes=args.episodes, exact=False), args.repeats)
    print(f"map {track.name}, agent {args.agent}, medians of {args.repeats}")
    print(f"exact figures alone (evaluate_exact, 6 settings): {alone:.3f} s")
    print(f"racelog.evaluate exact only, recorded:              {exact:.3f} s")
    print(f"racelog.evaluate {args.episodes} episodes a setting, recorded: {sampled:.3f} s")
    print(f"exact / sampled: {exact / sampled:.3f}")


if __name__ == "__main__":
    main()

"""Coverage of statistical model checking where the exact value is known: REPEATS
estimates (seeds 0..REPEATS-1) of the expert's and optimal's goal and crash
probabilities per setting at --precision and --confidence, each over the Okamoto
bound's episodes; the share of estimates within the precision of the exact value
(the bound promises at least the confidence), and the seconds an estimate takes.

    .venv/bin/python benchmarks/bench_smc.py --repeats 50
    .venv/bin/python benchmarks/bench_smc.py --map barto-small --precision 0.05 --confidence 0.9
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from racelog.agents import exact
from racelog.agents.evaluation import EvalConfig, evaluate
from racelog.agents.policy import builtin_agent
from racelog.agents.smc import Precision
from racelog.model.physics import CRASH, GOAL_REACHED
from racelog.model.track import load_map


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--map", default="barto-big")
    p.add_argument("--settings", default="NS-ZV-N,RS-RV-N")
    p.add_argument("--precision", type=float, default=0.01)
    p.add_argument("--confidence", type=float, default=0.95)
    p.add_argument("--repeats", type=int, default=50)
    args = p.parse_args()
    track = load_map(args.map)
    settings = tuple(args.settings.split(","))
    smc = Precision(args.precision, args.confidence)
    agents = [builtin_agent(a, track, 5, 0.1, 0) for a in ("expert", "optimal")]
    truth = exact.evaluate_exact(track, agents, exact.ExactConfig(settings))
    print(f"{args.map}: {smc.episodes:,} episodes an estimate (precision {smc.precision}, "
          f"confidence {smc.confidence}), {args.repeats} estimates each")  # fmt: skip
    print("| agent | setting | exact p_goal | within (goal) | exact p_crash | within (crash) "
          "| worst error | s an estimate |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|")
    for agent in agents:
        for s in settings:
            p_exact = exact.setting_means(truth[agent.name, s])
            errors, seconds = {"p_goal": [], "p_crash": []}, []
            for seed in range(args.repeats):
                cfg = EvalConfig(settings=(s,), episodes=smc.episodes, seed=seed)
                start = time.perf_counter()
                outcome = evaluate(track, [agent], cfg)[agent.name, s]["outcome"]
                seconds.append(time.perf_counter() - start)
                errors["p_goal"].append(abs(np.mean(outcome == GOAL_REACHED) - p_exact["p_goal"]))
                errors["p_crash"].append(abs(np.mean(outcome == CRASH) - p_exact["p_crash"]))
            within = {k: np.mean(np.array(v) <= smc.precision) for k, v in errors.items()}
            worst = max(max(v) for v in errors.values())
            print(f"| {agent.name} | {s} | {p_exact['p_goal']:.4f} | {within['p_goal']:.2f} | "
                  f"{p_exact['p_crash']:.4f} | {within['p_crash']:.2f} | {worst:.4f} | "
                  f"{statistics.median(seconds):.2f} |")  # fmt: skip


if __name__ == "__main__":
    main()

"""DQN quality for one configuration: train without recording, then evaluate best and final.

Trains `DQNTrainer` with the default `DQNConfig` plus the overrides given (e.g.
`--set seed=1 --set num_envs=64`), then evaluates its `best` and `final`
agents on NS-ZV-N, NS-ZV-D and RS-ZV-N and prints goal rates. Used to compare
learning-step choices across seeds (README, Learners).

    .venv/bin/python benchmarks/dqn_quality.py --set mode=RS-N --set seed=0
"""

from __future__ import annotations

import argparse
import ast
import time

import numpy as np
import torch

from racelog.agents import SavedAgent
from racelog.dqn import DQNConfig, DQNTrainer
from racelog.evaluation import Agent, EvalConfig, evaluate
from racelog.track import load_map

SETTINGS = ("NS-ZV-N", "NS-ZV-D", "RS-ZV-N")


def parse_override(text: str) -> tuple[str, object]:
    key, _, value = text.partition("=")
    if key not in DQNConfig.__dataclass_fields__:
        raise SystemExit(f"unknown DQNConfig field {key!r}")
    try:
        return key, ast.literal_eval(value)
    except (ValueError, SyntaxError):
        return key, value  # a plain string such as a mode name


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--map", default="barto-big")
    ap.add_argument("--set", action="append", default=[], help="DQNConfig field=value")
    ap.add_argument("--episodes", type=int, default=2000, help="evaluation episodes per setting")
    args = ap.parse_args()
    torch.set_num_threads(1)
    track = load_map(args.map)
    overrides = dict(parse_override(s) for s in args.set)
    trainer = DQNTrainer(track, DQNConfig(**overrides))
    t0 = time.perf_counter()
    res = trainer.train()
    print(
        f"{overrides} trained {time.perf_counter() - t0:.0f} s: {res.transitions} transitions, "
        f"{res.learning_steps} learning steps, best {res.best_mean_return:.2f} at "
        f"episode {res.best_episode}"
    )
    cfg = EvalConfig(settings=SETTINGS, episodes=args.episodes)
    for name, net in (("best", res.best), ("final", res.final)):
        agent = Agent(name, SavedAgent(name, net, {}).policy(track))
        out = evaluate(track, [agent], cfg)
        rates = {s: round(float(np.mean(v["outcome"] == 1)), 4) for (_, s), v in out.items()}
        print(f"  {name:5s} goal rates {rates}")


if __name__ == "__main__":
    main()

"""DQN quality for one configuration: train without recording, then evaluate best and final.

Trains `DQNTrainer` with the default `DQNConfig` plus the overrides given (e.g.
`--set seed=1 --set num_envs=64`), then evaluates its `best` and `final`
agents on NS-ZV-N, NS-ZV-D and RS-ZV-N and prints goal rates. With
`--snapshot-every K` it also keeps a copy of the network every K episodes from
`--snapshots-from` on and prints each copy's NS-ZV-N goal rate: how steady
late training is, which decides how much the `best` rule's pick matters.
Used to compare learning-step choices across seeds (docs/benchmarks.md).

    .venv/bin/python benchmarks/dqn_quality.py --set mode=RS-N --set seed=0
    .venv/bin/python benchmarks/dqn_quality.py --set mode=RS-N --snapshot-every 5000
"""

from __future__ import annotations

import argparse
import ast
import copy
import time

import numpy as np
import torch

from racelog.agents.evaluation import EvalConfig, evaluate
from racelog.agents.networks import QNetwork, input_scale
from racelog.agents.policy import Agent
from racelog.agents.saved import SavedAgent
from racelog.learners.dqn import DQNConfig, DQNTrainer
from racelog.model.track import load_map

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
    ap.add_argument("--snapshot-every", type=int, default=0, help="episodes; 0: no snapshots")
    ap.add_argument("--snapshots-from", type=int, default=40_000, help="first snapshot episode")
    args = ap.parse_args()
    torch.set_num_threads(1)
    track = load_map(args.map)
    overrides = dict(parse_override(s) for s in args.set)
    trainer = DQNTrainer(track, DQNConfig(**overrides))
    snapshots: dict[int, dict] = {}
    done, due = 0, args.snapshots_from

    def keep_snapshots(finished: int, eps: float, mean: float, goal_rate: float) -> None:
        nonlocal done, due
        done += finished
        if args.snapshot_every and done >= due:
            snapshots[due] = copy.deepcopy(trainer.q.state_dict())
            due += args.snapshot_every

    t0 = time.perf_counter()
    res = trainer.train(progress=keep_snapshots)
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
    if snapshots:
        one = EvalConfig(settings=("NS-ZV-N",), episodes=args.episodes)
        rates = []
        for episode, state in snapshots.items():
            net = QNetwork(input_scale(track))
            net.load_state_dict(state)
            out = evaluate(track, [Agent("snap", SavedAgent("snap", net, {}).policy(track))], one)
            rates.append(float(np.mean(next(iter(out.values()))["outcome"] == 1)))
            print(f"  snapshot at episode {episode}: NS-ZV-N goal rate {rates[-1]:.4f}")
        print(
            f"  {len(rates)} snapshots: median {np.median(rates):.4f}, "
            f"min {min(rates):.4f}, max {max(rates):.4f}"
        )


if __name__ == "__main__":
    main()

"""Why DQN from the start line (NS modes) does not find the goal on barto-big.

Drives cars from the start line (zero velocity, deterministic moves) with
explorers of increasing knowledge and prints how many episodes reach the goal
within the training step cap:

- `random`: every action uniform, as epsilon-greedy with epsilon near 1 (the
  first ~1,000 training episodes);
- `safe-walk`: uniform among the actions that are not fatal (from the exact
  oracle), and with probability `eps` a uniform action: an upper bound for an
  epsilon-greedy learner that already knows every crash but nothing else.

    .venv/bin/python benchmarks/ns_exploration.py
"""

from __future__ import annotations

import argparse

import numpy as np

from racelog.model.physics import CRASH, GOAL_REACHED, Simulator
from racelog.model.planning import FATAL, Oracle
from racelog.model.settings import parse_setting
from racelog.model.track import load_map


def drive(
    sim: Simulator,
    oracle: Oracle | None,
    starts: np.ndarray,
    eps: float,
    cap: int,
    rng: np.random.Generator,
) -> tuple[float, float]:
    """Goal and crash rates of cars from ``starts`` within ``cap`` steps."""
    s = starts.copy()
    n = len(s)
    alive = np.ones(n, dtype=bool)
    outcome = np.zeros(n, dtype=np.int8)
    for _ in range(cap):
        idx = np.flatnonzero(alive)
        if len(idx) == 0:
            break
        cur = s[idx]
        if oracle is None:
            actions = rng.integers(0, 9, len(idx))
        else:
            allowed = oracle.classes[oracle.lookup(cur)] != FATAL
            allowed[~allowed.any(axis=1)] = True  # a dead state: every action crashes
            actions = (rng.random((len(idx), 9)) * allowed).argmax(axis=1)
            explore = rng.random(len(idx)) < eps
            actions[explore] = rng.integers(0, 9, int(explore.sum()))
        res = sim.step(cur, actions)
        s[idx] = res.states
        ended = res.outcome != 0
        outcome[idx[ended]] = res.outcome[ended]
        alive[idx[ended]] = False
    return float(np.mean(outcome == GOAL_REACHED)), float(np.mean(outcome == CRASH))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--map", default="barto-big")
    p.add_argument("--episodes", type=int, default=20_000)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    track = load_map(args.map)
    rng = np.random.default_rng(args.seed)
    sim = Simulator(track)
    oracle = Oracle.build(track, parse_setting("RS-ZV-D").initial_states(track))
    starts = parse_setting("NS-ZV-D").sample(track, args.episodes, rng)
    print(f"{args.map}, {args.episodes} episodes from the start line, deterministic moves")
    for cap in (200, 1000):
        goal, crash = drive(sim, None, starts, 1.0, cap, rng)
        print(f"random                cap {cap:4d}: goal {goal:.4f}  crash {crash:.4f}")
    for eps in (0.0, 0.01, 0.1, 0.3):
        for cap in (200, 1000):
            goal, crash = drive(sim, oracle, starts, eps, cap, rng)
            print(f"safe-walk eps {eps:<5}   cap {cap:4d}: goal {goal:.4f}  crash {crash:.4f}")


if __name__ == "__main__":
    main()

"""Car-steps per second: racelog's batched simulator vs a per-car Python loop vs racetrackgym.

Random-policy cars on a map (RS-ZV-N starts, noise 0.1); finished cars restart
at once. Each contender runs `--repeats` times, side by side in one process;
the script prints median rates and ratios. Pin to one core with `taskset -c 0`.

    taskset -c 0 .venv/bin/python benchmarks/bench_simulator.py
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from racelog.model.physics import ACTIONS, NOISE_PROB, RUNNING, Simulator, apply_noise, step_single  # noqa: E402
from racelog.model.settings import parse_setting  # noqa: E402
from racelog.model.track import load_map  # noqa: E402


def batched(track, n_cars: int, steps: int, seed: int) -> float:
    rng = np.random.default_rng(seed)
    setting = parse_setting("RS-ZV-N")
    sim = Simulator(track)
    s = setting.sample(track, n_cars, rng)
    t0 = time.perf_counter()
    for _ in range(steps):
        act = apply_noise(rng.integers(0, 9, n_cars), rng.random(n_cars), NOISE_PROB)
        r = sim.step(s, act)
        s = r.states
        done = r.outcome != RUNNING
        k = int(done.sum())
        if k:
            s[done] = setting.sample(track, k, rng)
    return n_cars * steps / (time.perf_counter() - t0)


def per_car_loop(track, n_steps: int, seed: int) -> float:
    rng = np.random.default_rng(seed)
    setting = parse_setting("RS-ZV-N")
    state = tuple(int(v) for v in setting.sample(track, 1, rng)[0])
    acts = rng.integers(0, 9, n_steps).tolist()
    noise = (rng.random(n_steps) < NOISE_PROB).tolist()
    t0 = time.perf_counter()
    for a, skip in zip(acts, noise, strict=True):
        ax, ay = (0, 0) if skip else (int(ACTIONS[a][0]), int(ACTIONS[a][1]))
        m = step_single(track, *state, ax, ay)
        state = (m.x, m.y, m.vx, m.vy)
        if m.outcome != RUNNING:
            state = tuple(int(v) for v in setting.sample(track, 1, rng)[0])
    return n_steps / (time.perf_counter() - t0)


def racetrackgym_env(n_steps: int, seed: int) -> float | None:
    try:
        import gymnasium as gym
        import racetrackgym  # noqa: F401
        from racetrackgym import register_racetrack_envs
    except ImportError:
        return None
    register_racetrack_envs()
    env = gym.make("racetrack-barto_big-v0", rt_args=f"--seed {seed} -rs -n")
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    acts = rng.integers(0, 9, n_steps).tolist()
    t0 = time.perf_counter()
    for a in acts:
        _, _, term, trunc, _ = env.step(a)
        if term or trunc:
            env.reset()
    return n_steps / (time.perf_counter() - t0)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--map", default="barto-big")
    p.add_argument("--cars", type=int, default=10_000)
    p.add_argument("--steps", type=int, default=200, help="batched steps per repeat")
    p.add_argument("--loop-steps", type=int, default=50_000, help="single-car steps per repeat")
    p.add_argument("--repeats", type=int, default=5)
    args = p.parse_args()
    track = load_map(args.map)
    rates: dict[str, list[float]] = {"batched": [], "per-car loop": [], "racetrackgym": []}
    for r in range(args.repeats):  # interleaved, so machine noise hits all alike
        rates["batched"].append(batched(track, args.cars, args.steps, r))
        rates["per-car loop"].append(per_car_loop(track, args.loop_steps, r))
        rtg = racetrackgym_env(args.loop_steps // 5, r) if args.map == "barto-big" else None
        if rtg is not None:
            rates["racetrackgym"].append(rtg)
    base = statistics.median(rates["batched"])
    print(f"map {args.map}, {args.cars} random-policy cars, {args.repeats} repeats (medians)")
    for name, vals in rates.items():
        if not vals:
            print(f"  {name:<14} not installed (pip install racetrackgym==0.3.0)")
            continue
        med = statistics.median(vals)
        print(f"  {name:<14} {med:>14,.0f} car-steps/s   batched is {base / med:>8.1f}x")


if __name__ == "__main__":
    main()

"""Car-steps per second: racelog's batched simulator (direct and with its transition table)
vs a bare numpy gather vs a per-car Python loop vs racetrackgym.

Two kinds of contender. The step alone: `Simulator.step` on a fixed (N, 4) array of
states drawn from the map's reachable ones (the oracle's closure), direct and with the
table; `TransitionTable.step_index` on their indices; and one bare numpy gather in the
same table (the hardware's bound). The loop: random-policy cars (RS-ZV-N starts, noise
0.1, finished cars restart at once), with either simulator. Each contender runs
`--repeats` times, interleaved in one process; the script prints median rates and
ratios. Pin to one core with `taskset -c 0`.

    taskset -c 0 .venv/bin/python benchmarks/bench_simulator.py
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
from timing import median_seconds  # noqa: E402

from racelog.model.oracles import simulator_for  # noqa: E402
from racelog.model.physics import ACTIONS, NOISE_PROB, RUNNING, Simulator, apply_noise, step_single  # noqa: E402
from racelog.model.settings import parse_setting  # noqa: E402
from racelog.model.track import load_map  # noqa: E402


def batched(track, n_cars: int, steps: int, seed: int, sim: Simulator | None = None) -> float:
    rng = np.random.default_rng(seed)
    setting = parse_setting("RS-ZV-N")
    sim = sim or Simulator(track)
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


def step_alone(fn, repeats: int = 50) -> float:
    """Median seconds of one call."""
    return median_seconds(fn, repeats)


def step_contenders(track, n_cars: int, seed: int) -> dict[str, float]:
    """Car-steps/s of one step on states from the closure, four ways."""
    table_sim = simulator_for(track)
    table = table_sim.table
    direct = Simulator(track)
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, table.n_states, n_cars)
    states = table.states[idx].astype(np.int64)
    acts = apply_noise(rng.integers(0, 9, n_cars), rng.random(n_cars), NOISE_PROB)
    flat = table.next
    return {
        "step, direct": n_cars / step_alone(lambda: direct.step(states, acts)),
        "step, table": n_cars / step_alone(lambda: table_sim.step(states, acts)),
        "step_index": n_cars / step_alone(lambda: table.step_index(idx, acts)),
        "bare gather": n_cars / step_alone(lambda: flat[idx * 9 + acts]),
    }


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
    rates: dict[str, list[float]] = {
        "step, direct": [],
        "step, table": [],
        "step_index": [],
        "bare gather": [],
        "loop, table": [],
        "batched": [],
        "per-car loop": [],
        "racetrackgym": [],
    }
    table_sim = simulator_for(track)
    for r in range(args.repeats):  # interleaved, so machine noise hits all alike
        for name, rate in step_contenders(track, args.cars, r).items():
            rates[name].append(rate)
        rates["loop, table"].append(batched(track, args.cars, args.steps, r, table_sim))
        rates["batched"].append(batched(track, args.cars, args.steps, r))
        rates["per-car loop"].append(per_car_loop(track, args.loop_steps, r))
        rtg = racetrackgym_env(args.loop_steps // 5, r) if args.map == "barto-big" else None
        if rtg is not None:
            rates["racetrackgym"].append(rtg)
    med = {k: statistics.median(v) for k, v in rates.items() if v}
    base = med["batched"]
    print(f"map {args.map}, {args.cars} cars, {args.repeats} repeats (medians)")
    for name, vals in rates.items():
        if not vals:
            print(f"  {name:<14} not installed (pip install racetrackgym==0.3.0)")
            continue
        print(
            f"  {name:<14} {med[name]:>14,.0f} car-steps/s   batched (direct loop) is "
            f"{base / med[name]:>8.2f}x"
        )
    print(f"table step / direct step:        {med['step, table'] / med['step, direct']:.2f}x")
    print(f"step_index / bare gather:        {med['step_index'] / med['bare gather']:.2f}")
    print(f"loop cost / table step cost:     {med['step, table'] / med['loop, table']:.2f}x")


if __name__ == "__main__":
    main()

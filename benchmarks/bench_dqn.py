"""DQN learning-step and training-loop cost: racelog's step vs the textbook torch step.

The baseline is the usual way to write the step (CleanRL style): nn.Module
forward, gather, F.mse_loss, autograd, torch.optim.Adam (fused), a soft
update over the parameter list, five arrays gathered from the replay buffer.
racelog's step (DQNTrainer.learn) does the same arithmetic with gradients by
hand and Adam on one flat vector. Both sample from a full 1e5 buffer with
the default batch (DQNConfig.batch_size); they run `--repeats` times side by
side, medians and ratio printed.

The loop part times `DQNTrainer.train` per transition in the regime that
dominates NS-N training on barto-big: every car at rest on the start line
until the 200-step cap, learning every 20 transitions (lr 0, so the policy
stays put), with recording on. Pin to one core with `taskset -c 0` to see
single-core figures.

    .venv/bin/python benchmarks/bench_dqn.py
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from racelog.agents.networks import QNetwork  # noqa: E402
from racelog.learners.dqn import DQNConfig, DQNTrainer  # noqa: E402
from racelog.model.physics import NOOP  # noqa: E402
from racelog.model.track import load_map  # noqa: E402
from racelog.store.recorder import Recorder  # noqa: E402


class TextbookStep:
    """The reference learning step, written the usual way."""

    def __init__(self, scale: float, data: dict[str, np.ndarray], cfg: DQNConfig):
        torch.manual_seed(0)
        self.q = QNetwork(scale)
        self.target = QNetwork(scale)
        self.target.load_state_dict(self.q.state_dict())
        self.opt = torch.optim.Adam(self.q.parameters(), lr=cfg.learning_rate, fused=True)
        self.data, self.cfg = data, cfg
        self.rng = np.random.default_rng(0)

    def __call__(self) -> None:
        d, cfg = self.data, self.cfg
        idx = self.rng.integers(0, len(d["obs"]), cfg.batch_size)
        obs, nxt = torch.from_numpy(d["obs"][idx]), torch.from_numpy(d["next_obs"][idx])
        act, rew = torch.from_numpy(d["action"][idx]), torch.from_numpy(d["reward"][idx])
        term = torch.from_numpy(d["terminal"][idx])
        with torch.no_grad():
            target = rew + cfg.gamma * (1 - term) * self.target(nxt).max(dim=1).values
        q = self.q(obs).gather(1, act[:, None])[:, 0]
        loss = torch.nn.functional.mse_loss(q, target)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        with torch.no_grad():
            targets, params = list(self.target.parameters()), list(self.q.parameters())
            torch._foreach_lerp_(targets, params, cfg.tau)


def replay_data(n: int, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    obs = (rng.random((n, 15)) * 30).astype(np.float32)
    return {
        "obs": obs,
        "next_obs": obs[::-1].copy(),
        "action": rng.integers(0, 9, n),
        "reward": rng.choice(np.array([0.0, 100.0, -50.0], np.float32), n),
        "terminal": (rng.random(n) < 0.05).astype(np.float32),
    }


def racelog_step(track, data: dict[str, np.ndarray], cfg: DQNConfig):
    trainer = DQNTrainer(track, cfg)
    s = trainer._scale
    discount = np.where(data["terminal"] > 0, 0.0, cfg.gamma)
    trainer.buffer.add(
        data["obs"] / s, data["action"], data["reward"], data["next_obs"] / s, discount
    )
    return trainer.learn


def time_calls(fn, calls: int) -> float:
    t0 = time.perf_counter()
    for _ in range(calls):
        fn()
    return (time.perf_counter() - t0) / calls


def loop_cost(track, num_envs: int, episodes: int) -> float:
    """Seconds per transition of DQNTrainer.train with every car idling (see module doc)."""
    cfg = DQNConfig(
        mode="NS-N", episodes=episodes, num_envs=num_envs, eps_start=1e-4, learning_rate=0.0
    )
    trainer = DQNTrainer(track, cfg)
    with torch.no_grad():
        trainer.q.net[-1].weight.zero_()
        trainer.q.net[-1].bias.zero_()
        trainer.q.net[-1].bias[NOOP] = 1.0
    with tempfile.TemporaryDirectory() as root, Recorder(root, "dqn", {}, 0, track) as rec:
        t0 = time.perf_counter()
        res = trainer.train(rec)
        return (time.perf_counter() - t0) / res.transitions


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--map", default="barto-big")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--calls", type=int, default=500, help="learning steps per repeat")
    ap.add_argument("--loop-episodes", type=int, default=1000, help="0 skips the loop part")
    args = ap.parse_args()
    torch.set_num_threads(1)
    track = load_map(args.map)
    cfg = DQNConfig(mode="RS-N")
    data = replay_data(cfg.buffer_size)
    contenders = {
        "textbook": TextbookStep(float(max(track.width, track.height)), data, cfg),
        "racelog": racelog_step(track, data, cfg),
    }
    times: dict[str, list[float]] = {k: [] for k in contenders}
    for fn in contenders.values():
        time_calls(fn, 50)  # warm up
    for _ in range(args.repeats):
        for name, fn in contenders.items():
            times[name].append(time_calls(fn, args.calls))
    med = {k: statistics.median(v) for k, v in times.items()}
    print(f"learning step, batch {cfg.batch_size}, median of {args.repeats} x {args.calls}:")
    for name, t in med.items():
        print(f"  {name:9s} {t * 1e3:.3f} ms")
    print(f"  ratio textbook / racelog: {med['textbook'] / med['racelog']:.2f}x")
    if args.loop_episodes:
        print(f"training loop, all cars idling, {args.loop_episodes} episodes of 200 steps:")
        for n in (32, 64, 128):
            runs = [loop_cost(track, n, args.loop_episodes) for _ in range(3)]
            print(f"  num_envs {n:3d}: {statistics.median(runs) * 1e6:.1f} us per transition")


if __name__ == "__main__":
    main()

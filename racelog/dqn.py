"""Deep Q-learning as in the paper (section 4.2), with every training episode recorded.

The paper fixes: the 15x64x64x9 MLP on the 15 features, MSE loss, a replay
buffer of 1e5, epsilon from 1 multiplied by 0.999 after every episode down to
1e-4, gamma 0.99, a fixed target network, rewards +100 / -50 / 0, 1e5
episodes; `best` = highest mean return over the last 100 training episodes,
`final` = the weights after the last episode.

What it leaves open is chosen here (DQNConfig), after the authors' own DQN
library defaults (Adam lr 5e-4, batch 64, soft target update tau 1e-3, one
learning step per 10 transitions) with one change measured here: batch 256
every 20 transitions (12.8 replayed samples per transition, twice theirs;
every 40 cost 2.8x less than batch 64 every 10 on this CPU, so this is about
1.4x less); on barto-big RS-N it lifted NS-ZV-N from 0.92 (every 40) to 0.97.
Learning starts after 1,000 stored transitions; training episodes are capped
at 200 steps (truncated, not terminal; evaluation keeps 1000 steps). The "return" of `best` is the
discounted return (gamma 0.99) of an episode. To use the batched
simulator, `num_envs` episodes run side by side (as with vectorised envs in
CleanRL / SB3); epsilon still decays once per finished episode.
"""

from __future__ import annotations

import copy
import time
from collections import deque
from dataclasses import asdict, dataclass

import numpy as np
import torch

from racelog.agents import QNetwork, input_scale
from racelog.features import N_FEATURES, FeatureTable
from racelog.physics import GAMMA, NOISE_PROB, RUNNING, Simulator, apply_noise
from racelog.recording import discounted_return
from racelog.settings import DEFAULT_SPEED_BOUND, parse_setting
from racelog.track import Track


@dataclass
class DQNConfig:
    mode: str = "NS-N"
    episodes: int = 100_000
    seed: int = 0
    num_envs: int = 32  # episodes stepped together
    buffer_size: int = 100_000
    batch_size: int = 256
    learning_rate: float = 5e-4
    gamma: float = GAMMA
    tau: float = 1e-3  # soft target update after every learning step
    train_every: int = 20  # transitions per learning step
    learning_starts: int = 1_000  # transitions stored before learning begins
    eps_start: float = 1.0
    eps_decay: float = 0.999  # per finished episode
    eps_end: float = 1e-4
    max_steps: int = 200  # step cap of a training episode (evaluation keeps 1000)
    max_idle: int | None = None  # if set, a training episode also ends after this many steps
    # at rest on one cell (cheaper NS training; measured to cost RS-N quality, so off)
    best_window: int = 100
    q_init: float = 0.0  # initial bias of the output layer (optimistic if > 0)
    noise_prob: float = NOISE_PROB
    speed_bound: int = DEFAULT_SPEED_BOUND

    def as_dict(self) -> dict:
        return asdict(self)


def mlp_forward(params: list[torch.Tensor], scale: float, x: torch.Tensor):
    """Q-values of the 15x64x64x9 ReLU MLP from its parameter list; also the activations."""
    w1, b1, w2, b2, w3, b3 = params
    x = x / scale
    h1 = torch.relu(torch.addmm(b1, x, w1.t()))
    h2 = torch.relu(torch.addmm(b2, h1, w2.t()))
    return torch.addmm(b3, h2, w3.t()), (x, h1, h2)


def mlp_mse_grads(params, scale: float, obs, act, target) -> float:
    """Set ``p.grad`` to the gradient of mean((Q(obs)[act] - target)^2); return the loss."""
    w1, b1, w2, b2, w3, b3 = params
    q, (x, h1, h2) = mlp_forward(params, scale, obs)
    rows = torch.arange(len(act))
    err = q[rows, act] - target
    dq = torch.zeros_like(q)
    dq[rows, act] = err * (2.0 / len(act))
    dh2 = (dq @ w3) * (h2 > 0)
    dh1 = (dh2 @ w2) * (h1 > 0)
    grads = (dh1.t() @ x, dh1.sum(0), dh2.t() @ h1, dh2.sum(0), dq.t() @ h2, dq.sum(0))
    for p, g in zip(params, grads, strict=True):
        p.grad = g
    return float((err * err).mean())


class ReplayBuffer:
    """Fixed-size circular buffer of transitions in numpy arrays."""

    def __init__(self, size: int):
        self.size, self.pos, self.full = size, 0, False
        self.obs = np.zeros((size, N_FEATURES), dtype=np.float32)
        self.next_obs = np.zeros((size, N_FEATURES), dtype=np.float32)
        self.action = np.zeros(size, dtype=np.int64)
        self.reward = np.zeros(size, dtype=np.float32)
        self.terminal = np.zeros(size, dtype=np.float32)

    def __len__(self) -> int:
        return self.size if self.full else self.pos

    def add(self, obs, action, reward, next_obs, terminal) -> None:
        n = len(obs)
        idx = (self.pos + np.arange(n)) % self.size
        self.obs[idx], self.action[idx], self.reward[idx] = obs, action, reward
        self.next_obs[idx], self.terminal[idx] = next_obs, terminal
        self.full = self.full or self.pos + n >= self.size
        self.pos = (self.pos + n) % self.size

    def sample(self, rng: np.random.Generator, batch: int):
        idx = rng.integers(0, len(self), batch)
        return (
            torch.from_numpy(self.obs[idx]),
            torch.from_numpy(self.action[idx]),
            torch.from_numpy(self.reward[idx]),
            torch.from_numpy(self.next_obs[idx]),
            torch.from_numpy(self.terminal[idx]),
        )


@dataclass
class DQNResult:
    final: QNetwork
    best: QNetwork
    best_mean_return: float
    best_episode: int
    episodes_done: int
    transitions: int
    learning_steps: int
    seconds: float
    interrupted: bool = False


class DQNTrainer:
    """Trains one agent; ``train`` records into a Recorder and reports progress."""

    def __init__(self, track: Track, cfg: DQNConfig):
        self.track, self.cfg = track, cfg
        self.setting = parse_setting(cfg.mode, cfg.speed_bound, cfg.noise_prob)
        self.sim = Simulator(track)
        self.features = FeatureTable(track)
        self.rng = np.random.default_rng(cfg.seed)
        torch.manual_seed(cfg.seed)
        self.q = QNetwork(input_scale(track))
        with torch.no_grad():
            self.q.net[-1].bias.fill_(cfg.q_init)
        self.target = copy.deepcopy(self.q)
        self.opt = torch.optim.Adam(self.q.parameters(), lr=cfg.learning_rate, fused=True)
        self._params = list(self.q.parameters())  # W1, b1, W2, b2, W3, b3
        self._target_params = list(self.target.parameters())
        self._scale = float(self.q.input_scale)
        self.buffer = ReplayBuffer(cfg.buffer_size)
        self.loss_sum, self.loss_n, self.learning_steps = 0.0, 0, 0

    def learn(self) -> None:
        """One MSE step on a replay batch against the target network, then a soft update.

        The gradient of this tiny MLP is written out by hand (a few matmuls):
        on these CPUs autograd's and nn.Module's per-call overhead cost several
        times the arithmetic. ``test_dqn`` checks it against autograd.
        """
        obs, act, rew, nxt, term = self.buffer.sample(self.rng, self.cfg.batch_size)
        with torch.no_grad():
            q_next, _ = mlp_forward(self._target_params, self._scale, nxt)
            target = rew + self.cfg.gamma * (1.0 - term) * q_next.max(dim=1).values
            loss = mlp_mse_grads(self._params, self._scale, obs, act, target)
            self.opt.step()
            torch._foreach_lerp_(self._target_params, self._params, self.cfg.tau)
        self.loss_sum += loss
        self.loss_n += 1
        self.learning_steps += 1

    def train(self, recorder=None, progress=None, agent_name: str = "dqn") -> DQNResult:
        cfg, track, rng = self.cfg, self.track, self.rng
        n_envs = min(cfg.num_envs, cfg.episodes)
        states = self.setting.sample(track, n_envs, rng)
        starts = states.copy()
        episode = np.arange(n_envs)
        steps = np.zeros(n_envs, dtype=np.int64)
        idle = np.zeros(n_envs, dtype=np.int64)  # consecutive steps at rest on one cell
        active = np.ones(n_envs, dtype=bool)
        launched, done_count, transitions, pending = n_envs, 0, 0, 0
        eps = cfg.eps_start
        window: deque[float] = deque(maxlen=cfg.best_window)
        best_mean, best_episode, best_state = -np.inf, -1, copy.deepcopy(self.q.state_dict())
        t_start, t_rate, n_rate = time.perf_counter(), time.perf_counter(), 0
        interrupted = False
        try:
            while active.any():
                idx = np.flatnonzero(active)
                s = states[idx]
                obs = self.features.of_states(s)
                with torch.no_grad():
                    greedy = self.q(torch.from_numpy(obs)).argmax(dim=1).numpy()
                explore = rng.random(len(idx)) < eps
                actions = np.where(explore, rng.integers(0, 9, len(idx)), greedy)
                applied = apply_noise(actions, rng.random(len(idx)), self.setting.noise)
                res = self.sim.step(s[:, 0], s[:, 1], s[:, 2], s[:, 3], applied)
                nxt = np.stack([res.x, res.y, res.vx, res.vy], axis=1)
                terminal = res.outcome != RUNNING
                self.buffer.add(obs, actions, res.reward, self.features.of_states(nxt), terminal)
                if recorder is not None:
                    recorder.moves(
                        "train",
                        agent_name,
                        cfg.mode,
                        episode[idx],
                        steps[idx],
                        s,
                        actions,
                        applied,
                        res,
                    )
                states[idx] = nxt
                steps[idx] += 1
                transitions += len(idx)
                n_rate += len(idx)
                pending += len(idx)
                while pending >= cfg.train_every and len(self.buffer) >= cfg.learning_starts:
                    self.learn()
                    pending -= cfg.train_every
                if len(self.buffer) < cfg.learning_starts:
                    pending = 0
                at_rest = (nxt == s).all(axis=1) & (nxt[:, 2] == 0) & (nxt[:, 3] == 0)
                idle[idx] = np.where(at_rest, idle[idx] + 1, 0)
                finished = terminal | (steps[idx] >= cfg.max_steps)
                if cfg.max_idle is not None:
                    finished |= idle[idx] >= cfg.max_idle
                if not finished.any():
                    continue
                fin = idx[finished]
                outcome = np.where(terminal[finished], res.outcome[finished], 0)
                reward_end = np.where(terminal[finished], res.reward[finished], 0.0)
                disc = discounted_return(reward_end, steps[fin])
                if recorder is not None:
                    recorder.episodes(
                        "train",
                        agent_name,
                        cfg.mode,
                        episode=episode[fin],
                        start_x=starts[fin, 0],
                        start_y=starts[fin, 1],
                        start_vx=starts[fin, 2],
                        start_vy=starts[fin, 3],
                        outcome=outcome,
                        steps=steps[fin],
                        total_reward=reward_end,
                        discounted_return=disc,
                    )
                means, epsilons = [], []
                for g in disc:  # in finishing order, as if sequential
                    window.append(float(g))
                    done_count += 1
                    eps = max(eps * cfg.eps_decay, cfg.eps_end)
                    means.append(float(np.mean(window)))
                    epsilons.append(eps)
                    if len(window) == cfg.best_window and means[-1] > best_mean:
                        best_mean, best_episode = means[-1], done_count
                        best_state = copy.deepcopy(self.q.state_dict())
                if recorder is not None:
                    index = np.arange(done_count - len(disc) + 1, done_count + 1)
                    recorder.metrics(
                        agent_name,
                        index,
                        epsilon=np.array(epsilons),
                        mean_return_100=np.array(means),
                    )
                    now = time.perf_counter()
                    if now - t_rate >= 2.0:
                        extra = {}
                        if self.loss_n:
                            extra["loss"] = self.loss_sum / self.loss_n
                            self.loss_sum, self.loss_n = 0.0, 0
                        rate = n_rate / (now - t_rate)
                        recorder.metrics(agent_name, done_count, steps_per_second=rate, **extra)
                        t_rate, n_rate = now, 0
                if progress is not None:
                    progress(len(fin), eps, means[-1])
                # Start new episodes in the freed slots while the budget lasts.
                k = min(len(fin), cfg.episodes - launched)
                reuse, stop = fin[:k], fin[k:]
                if k:
                    fresh = self.setting.sample(track, k, rng)
                    states[reuse], starts[reuse] = fresh, fresh
                    episode[reuse] = launched + np.arange(k)
                    steps[reuse] = 0
                    idle[reuse] = 0
                    launched += k
                active[stop] = False
        except KeyboardInterrupt:
            interrupted = True
        best = QNetwork(input_scale(track))
        best.load_state_dict(best_state)
        return DQNResult(
            self.q,
            best,
            float(best_mean),
            best_episode,
            done_count,
            transitions,
            self.learning_steps,
            time.perf_counter() - t_start,
            interrupted,
        )

"""Deep Q-learning as in the paper (section 4.2), with every training episode recorded.

The paper fixes: the 15x64x64x9 MLP on the 15 features, MSE loss, a replay
buffer of 1e5, epsilon from 1 multiplied by 0.999 after every episode down to
1e-4, gamma 0.99, a fixed target network, rewards +100 / -50 / 0, 1e5
episodes; `best` = highest mean return over the last 100 training episodes,
`final` = the weights after the last episode.

What it leaves open is chosen here (DQNConfig), after the authors' own DQN
library defaults (Adam lr 5e-4, soft target update tau 1e-3) with a learning
step of batch 512 every 20 transitions (25.6 replayed samples per transition);
the experiments behind these choices are in docs/benchmarks.md.
Learning starts after 1,000 stored transitions; training episodes are capped
at 200 steps (truncated, not terminal; evaluation keeps 1000 steps). The "return" of `best` is the
discounted return (gamma 0.99) of an episode. To use the batched
simulator, `num_envs` episodes run side by side (as with vectorised envs in
CleanRL / SB3); epsilon still decays once per finished episode.

The learning step is the textbook one (Adam on the MSE against the target
network, soft update) written out for speed on a CPU: gradients by hand, Adam
on one flat parameter vector, replay rows gathered in one go
(benchmarks/bench_dqn.py times it against the textbook step); tests check it
against autograd and torch.optim.Adam.
"""

from __future__ import annotations

import copy
import math
import time
from collections import deque
from dataclasses import asdict, dataclass

import numpy as np
import torch

from racelog.agents.networks import QNetwork, input_scale
from racelog.configs import setting
from racelog.learners.rewards import TrainingReward
from racelog.model.features import N_FEATURES, FeatureTable
from racelog.model.physics import (
    GAMMA,
    GOAL_REACHED,
    NOISE_PROB,
    RUNNING,
    Simulator,
    apply_noise,
    discounted_return,
)
from racelog.model.settings import DEFAULT_SPEED_BOUND, parse_setting
from racelog.model.track import Track


@dataclass
class DQNConfig:
    """DQN's settings: the paper's where it fixes them, racelog's choices where it does not."""

    mode: str = setting("NS-N", "training mode: NS-D, NS-N, RS-D or RS-N")
    episodes: int = setting(100_000, "training episodes")
    seed: int = setting(0, "seed of the run (network init, exploration, starts, noise)")
    num_envs: int = setting(32, "episodes stepped together through the batched simulator")
    buffer_size: int = setting(100_000, "replay buffer size in transitions")
    batch_size: int = setting(512, "replayed transitions per learning step")
    learning_rate: float = setting(5e-4, "Adam learning rate")
    gamma: float = setting(GAMMA, "discount factor")
    tau: float = setting(1e-3, "soft target update rate after every learning step")
    train_every: int = setting(20, "transitions per learning step")
    learning_starts: int = setting(1_000, "transitions stored before learning begins")
    eps_start: float = setting(1.0, "initial epsilon of epsilon-greedy exploration")
    eps_decay: float = setting(0.999, "epsilon factor per finished episode")
    eps_end: float = setting(1e-4, "lowest epsilon")
    max_steps: int = setting(200, "step cap of a training episode (truncated, not terminal)")
    max_idle: int | None = setting(
        None, "if set, a training episode also ends after this many steps at rest on one cell"
    )
    best_window: int = setting(100, "training episodes in the window that picks `best`")
    q_init: float = setting(0.0, "initial bias of the output layer (optimistic if > 0)")
    reward_goal: float = setting(100.0, "training reward of reaching the goal (the paper: 100)")
    reward_crash: float = setting(-50.0, "training reward of a crash (the paper: -50)")
    reward_step: float = setting(0.0, "training reward of any other move (the paper: 0)")
    reward_rest: float = setting(0.0, "added to the training reward of a move ending at rest")
    shaping: str = setting(
        "none", "potential-based shaping from the exact oracle: none, distance, value, goal_prob"
    )
    shaping_scale: float = setting(1.0, "factor of the shaping potential")
    noise_prob: float = setting(NOISE_PROB, "probability that the acceleration is not applied")
    speed_bound: int = setting(DEFAULT_SPEED_BOUND, "B of random-velocity starts")

    def as_dict(self) -> dict:
        return asdict(self)


def flatten_parameters(module: torch.nn.Module) -> torch.Tensor:
    """Move a module's parameters into one flat vector and make them views of it.

    One vector lets the optimizer and the soft target update work in a few
    tensor operations however many layers the network has."""
    params = list(module.parameters())
    flat = torch.cat([p.detach().reshape(-1) for p in params])
    for p, view in zip(params, views_like(flat, [p.shape for p in params]), strict=True):
        p.data = view
    return flat


def views_like(flat: torch.Tensor, shapes: list[torch.Size]) -> list[torch.Tensor]:
    """Views of ``flat`` with the given shapes, back to back (as in flatten_parameters)."""
    out, offset = [], 0
    for shape in shapes:
        n = int(np.prod(shape))
        out.append(flat[offset : offset + n].view(shape))
        offset += n
    return out


class FlatAdam:
    """torch.optim.Adam (no weight decay, no amsgrad) on one flat parameter vector.

    The same arithmetic as torch's single-tensor Adam; written out because
    torch.optim's per-step Python overhead is about a third of a whole
    learning step of this small network. ``grad`` is filled by the caller."""

    def __init__(self, params: torch.Tensor, lr: float, betas=(0.9, 0.999), eps: float = 1e-8):
        self.params, self.lr, self.betas, self.eps = params, lr, betas, eps
        self.grad = torch.zeros_like(params)
        self.exp_avg = torch.zeros_like(params)
        self.exp_avg_sq = torch.zeros_like(params)
        self.steps = 0

    def step(self) -> None:
        beta1, beta2 = self.betas
        self.steps += 1
        self.exp_avg.lerp_(self.grad, 1 - beta1)
        self.exp_avg_sq.mul_(beta2).addcmul_(self.grad, self.grad, value=1 - beta2)
        bias2_sqrt = math.sqrt(1 - beta2**self.steps)
        denom = (self.exp_avg_sq.sqrt() / bias2_sqrt).add_(self.eps)
        self.params.addcdiv_(self.exp_avg, denom, value=-self.lr / (1 - beta1**self.steps))


def mlp_forward(weights: list[torch.Tensor], biases: list[torch.Tensor], x: torch.Tensor):
    """Q-values of a ReLU MLP on inputs already divided by the input scale, and the hidden
    activations. ``weights`` are transposed, (in, out), as x @ W."""
    hidden = []
    for w, b in zip(weights[:-1], biases[:-1], strict=True):
        x = torch.relu_(torch.addmm(b, x, w))
        hidden.append(x)
    return torch.addmm(biases[-1], x, weights[-1]), hidden


def mlp_mse_grads(weights, biases, obs, act, target, grads) -> torch.Tensor:
    """Write into ``grads`` (W1, b1, W2, b2, ...; W as in the network, (out, in)) the
    gradient of mean((Q(obs)[act] - target)^2); return the errors Q(obs)[act] - target.

    Written out by hand (a few matmuls): autograd's and nn.Module's per-call
    overhead cost several times the arithmetic of this tiny MLP on a CPU;
    ``test_dqn`` checks it against autograd."""
    q, hidden = mlp_forward(weights, biases, obs)
    col = act.view(-1, 1)
    err = q.gather(1, col).squeeze_(1).sub_(target)
    dq = torch.zeros_like(q).scatter_(1, col, (err * (2.0 / len(err))).unsqueeze_(1))
    inputs = [obs, *hidden]
    d = dq
    for layer in range(len(weights) - 1, -1, -1):
        torch.mm(d.t(), inputs[layer], out=grads[2 * layer])
        torch.sum(d, 0, out=grads[2 * layer + 1])
        if layer:
            d = torch.ops.aten.threshold_backward(torch.mm(d, weights[layer].t()), inputs[layer], 0)
    return err


class ReplayBuffer:
    """Fixed-size circular buffer of transitions, one float32 row each:
    obs | next_obs | action | reward | discount (gamma, 0 after a terminal move).

    One row per transition makes a batch one gather; observations are stored
    as the network sees them (already divided by its input scale)."""

    def __init__(self, size: int, n_features: int = N_FEATURES):
        self.size, self.pos, self.full = size, 0, False
        self.n_features = f = n_features
        self.rows = np.zeros((size, 2 * f + 3), dtype=np.float32)
        self.obs, self.next_obs = self.rows[:, :f], self.rows[:, f : 2 * f]
        self.action, self.reward, self.discount = (self.rows[:, 2 * f + i] for i in range(3))

    def __len__(self) -> int:
        return self.size if self.full else self.pos

    def add(self, obs, action, reward, next_obs, discount) -> None:
        n = len(obs)
        idx = (self.pos + np.arange(n)) % self.size
        self.obs[idx], self.action[idx], self.reward[idx] = obs, action, reward
        self.next_obs[idx], self.discount[idx] = next_obs, discount
        self.full = self.full or self.pos + n >= self.size
        self.pos = (self.pos + n) % self.size

    def sample(self, rng: np.random.Generator, batch: int):
        """obs, next_obs, action, reward, discount of ``batch`` transitions drawn uniformly
        with replacement: views of one gathered (batch, row) tensor."""
        f = self.n_features
        rows = torch.from_numpy(self.rows.take(rng.integers(0, len(self), batch), axis=0))
        return (
            rows[:, :f],
            rows[:, f : 2 * f],
            rows[:, 2 * f].long(),
            rows[:, 2 * f + 1],
            rows[:, 2 * f + 2],
        )


class BestWindow:
    """The rule for `best`: the highest mean discounted return over the last ``size``
    training episodes (a later window replaces the best only if strictly better).

    Ranking windows by the undiscounted return instead chose the same snapshots
    (docs/benchmarks.md).
    """

    def __init__(self, size: int):
        self.size = size
        self._returns: deque[float] = deque(maxlen=size)
        self.best = -np.inf
        self.mean = np.nan  # mean discounted return of the window so far (training curve)

    def add(self, discounted: float) -> bool:
        """One finished episode; True if the window is full and now the best one."""
        self._returns.append(discounted)
        self.mean = float(np.mean(self._returns))
        if len(self._returns) < self.size or self.mean <= self.best:
            return False
        self.best = self.mean
        return True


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
    goals: int = 0  # training episodes that reached the goal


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
        self.opt = FlatAdam(flatten_parameters(self.q), lr=cfg.learning_rate)
        self._target_flat = flatten_parameters(self.target)
        self._scale = float(self.q.input_scale)
        self._layers = _layers(self.q), _layers(self.target)
        self._grads = views_like(self.opt.grad, [p.shape for p in self.q.parameters()])
        self.buffer = ReplayBuffer(cfg.buffer_size)
        self.reward = TrainingReward(track, cfg)
        self.loss_sum, self.loss_n, self.learning_steps = 0.0, 0, 0

    def learn(self) -> None:
        """One MSE step on a replay batch against the target network, then a soft update."""
        obs, nxt, act, rew, discount = self.buffer.sample(self.rng, self.cfg.batch_size)
        (weights, biases), (target_w, target_b) = self._layers
        with torch.no_grad():
            q_next, _ = mlp_forward(target_w, target_b, nxt)
            target = torch.addcmul(rew, discount, q_next.amax(dim=1))
            err = mlp_mse_grads(weights, biases, obs, act, target, self._grads)
            self.opt.step()
            self._target_flat.lerp_(self.opt.params, self.cfg.tau)
        self.loss_sum += torch.dot(err, err).item() / len(err)
        self.loss_n += 1
        self.learning_steps += 1

    def _observe(self, states: np.ndarray) -> np.ndarray:
        """The 15 features of (N, 4) states divided by the input scale."""
        return self.features.of_states(states) / self._scale

    def train(self, recorder=None, progress=None, agent_name: str = "dqn") -> DQNResult:
        """Runs cfg.episodes training episodes; ``progress(k, eps, mean, goal_rate)`` is
        called after every batch of k finished episodes with epsilon and the mean return
        and goal rate of the last ``best_window`` episodes."""
        # Adam's moments of parameters whose gradient has stopped (dead units) decay
        # geometrically into subnormal floats; an Adam step on subnormals measured 8x slower
        # here (282 vs 33 us), so this thread flushes them to zero (torch's CPU flag).
        torch.set_flush_denormal(True)
        cfg, track, rng = self.cfg, self.track, self.rng
        n_envs = min(cfg.num_envs, cfg.episodes)
        states = self.setting.sample(track, n_envs, rng)
        starts = states.copy()
        observed = self._observe(states)  # each slot's features, as the network sees them
        episode = np.arange(n_envs)
        steps = np.zeros(n_envs, dtype=np.int64)
        idle = np.zeros(n_envs, dtype=np.int64)  # consecutive steps at rest on one cell
        train_return = np.zeros(n_envs)  # each slot's undiscounted training reward so far
        active = np.ones(n_envs, dtype=bool)
        launched, done_count, transitions, pending, goals = n_envs, 0, 0, 0, 0
        eps = cfg.eps_start
        window = BestWindow(cfg.best_window)
        recent_goals: deque[bool] = deque(maxlen=cfg.best_window)  # for the progress report
        best_episode, best_state = -1, copy.deepcopy(self.q.state_dict())
        t_start, t_rate, n_rate = time.perf_counter(), time.perf_counter(), 0
        interrupted = False
        try:
            while active.any():
                idx = np.flatnonzero(active)
                s = states[idx]
                obs = observed[idx]
                with torch.no_grad():
                    q, _ = mlp_forward(*self._layers[0], torch.from_numpy(obs))
                    greedy = q.argmax(dim=1).numpy()
                explore = rng.random(len(idx)) < eps
                actions = np.where(explore, rng.integers(0, 9, len(idx)), greedy)
                applied = apply_noise(actions, rng.random(len(idx)), self.setting.noise)
                res = self.sim.step(s, applied)
                nxt = res.states
                terminal = res.outcome != RUNNING
                observed[idx] = self._observe(nxt)
                reward = res.reward if self.reward.is_paper else self.reward(s, nxt, res.outcome)
                if not self.reward.is_paper:
                    train_return[idx] += reward
                self.buffer.add(
                    obs, actions, reward, observed[idx], np.where(terminal, 0.0, cfg.gamma)
                )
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
                at_rest = (nxt == s).all(axis=1)  # p' = p + v': the same cell means v' = 0
                idle[idx] = np.where(at_rest, idle[idx] + 1, 0)
                finished = terminal | (steps[idx] >= cfg.max_steps)
                if cfg.max_idle is not None:
                    finished |= idle[idx] >= cfg.max_idle
                if not finished.any():
                    continue
                fin = idx[finished]
                outcome = np.where(terminal[finished], res.outcome[finished], 0)
                reached = outcome == GOAL_REACHED
                goals += int(np.count_nonzero(reached))
                recent_goals.extend(reached.tolist())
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
                    done_count += 1
                    eps = max(eps * cfg.eps_decay, cfg.eps_end)
                    epsilons.append(eps)
                    if window.add(float(g)):
                        best_episode = done_count
                        best_state = copy.deepcopy(self.q.state_dict())
                    means.append(window.mean)
                if recorder is not None:
                    index = np.arange(done_count - len(disc) + 1, done_count + 1)
                    extra = {} if self.reward.is_paper else {"train_reward": train_return[fin]}
                    recorder.metrics(
                        agent_name,
                        index,
                        epsilon=np.array(epsilons),
                        mean_return_100=np.array(means),
                        **extra,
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
                train_return[fin] = 0.0
                if progress is not None:
                    progress(len(fin), eps, means[-1], sum(recent_goals) / len(recent_goals))
                # Start new episodes in the freed slots while the budget lasts.
                k = min(len(fin), cfg.episodes - launched)
                reuse, stop = fin[:k], fin[k:]
                if k:
                    fresh = self.setting.sample(track, k, rng)
                    states[reuse], starts[reuse] = fresh, fresh
                    observed[reuse] = self._observe(fresh)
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
            window.best,
            best_episode,
            done_count,
            transitions,
            self.learning_steps,
            time.perf_counter() - t_start,
            interrupted,
            goals,
        )


def _layers(net: QNetwork) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    """Live transposed weight views (in, out) and biases of a QNetwork's linear layers."""
    linears = [m for m in net.net if isinstance(m, torch.nn.Linear)]
    return [m.weight.t() for m in linears], [m.bias for m in linears]

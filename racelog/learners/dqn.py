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

From the start line (NS modes) of barto-big the paper's setup never meets the goal and
learns to stand still. ``explore_starts`` (off by default, an addition to the paper)
starts that share of the training episodes on a random cell, as RS does (exploring
starts, Sutton and Barto 5.3); they are recorded under their RS setting and left out of
`best`'s window, which judges the start-line episodes only.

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
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch

from racelog.agents.networks import QNetwork, input_scale
from racelog.learners.best import BestWindow
from racelog.learners.configs import DQNConfig
from racelog.learners.rewards import TrainingReward
from racelog.model.features import N_FEATURES, FeatureTable
from racelog.model.oracles import simulator_for
from racelog.model.physics import (
    GOAL_REACHED,
    RUNNING,
    apply_noise,
    discounted_return,
)
from racelog.model.settings import parse_setting
from racelog.model.track import Track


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
    interrupted: KeyboardInterrupt | None = None  # Ctrl-C or SIGTERM that stopped training
    goals: int = 0  # training episodes that reached the goal


@dataclass
class TrainingLoop:
    """What changes as DQN trains, besides the networks, the optimizer, the replay buffer
    and the random generator: the ``num_envs`` episodes in flight (one slot each) and the
    counters. A checkpoint holds it with those, so training continues where it stopped."""

    states: np.ndarray  # (slots, 4) each slot's state
    starts: np.ndarray  # (slots, 4) each slot's initial state
    observed: np.ndarray  # (slots, 15) each slot's features, as the network sees them
    episode: np.ndarray  # each slot's episode number
    steps: np.ndarray  # each slot's steps so far
    idle: np.ndarray  # each slot's consecutive steps at rest on one cell
    explored: np.ndarray  # each slot's episode began at an exploring start
    train_return: np.ndarray  # each slot's undiscounted training reward so far
    active: np.ndarray  # slots still running (the budget is not spent)
    window: BestWindow
    recent_goals: deque  # goals of the last best_window episodes (progress report)
    best_state: dict  # weights of `best`
    eps: float
    launched: int
    done: int = 0
    transitions: int = 0
    pending: int = 0  # transitions since the last learning step
    goals: int = 0
    best_episode: int = -1
    seconds: float = 0.0  # training time before this process (resumed runs)


SLOT_ARRAYS = (
    "states",
    "starts",
    "observed",
    "episode",
    "steps",
    "idle",
    "explored",
    "train_return",
    "active",
)
LOOP_COUNTERS = ("eps", "launched", "done", "transitions", "pending", "goals", "best_episode")

# Learning signals logged every ``log_every`` learning steps, of that step's batch.
SIGNALS = ("loss", "q_mean", "q_max", "td_error")


class DQNTrainer:
    """Trains one agent: ``train`` runs (or continues) the loop, records every episode
    into a Recorder, reports progress and calls ``callbacks(trainer, loop)`` after every
    batch of finished episodes (checkpoints, for example)."""

    def __init__(self, track: Track, cfg: DQNConfig):
        self.track, self.cfg = track, cfg
        self.setting = parse_setting(cfg.mode, cfg.speed_bound, cfg.noise_prob)
        # Exploring starts: RS with the mode's noise and zero velocity, as the RS modes.
        self.explore_setting = parse_setting(
            "RS-" + cfg.mode.split("-")[-1], cfg.speed_bound, cfg.noise_prob
        )
        self.sim = simulator_for(track, cfg.speed_bound, cfg.noise_prob)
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
        self.learning_steps = 0
        self._t_start: float | None = None  # when this process began training
        self._seconds_before = 0.0  # training time of the processes before a resume
        self.signals: list[tuple[float, ...]] = []  # (learning step, *SIGNALS) not yet recorded

    def learn(self) -> None:
        """One MSE step on a replay batch against the target network, then a soft update."""
        obs, nxt, act, rew, discount = self.buffer.sample(self.rng, self.cfg.batch_size)
        (weights, biases), (target_w, target_b) = self._layers
        with torch.no_grad():
            q_next, _ = mlp_forward(target_w, target_b, nxt)
            if self.cfg.double_dqn:  # van Hasselt et al. 2016
                chosen = mlp_forward(weights, biases, nxt)[0].argmax(dim=1, keepdim=True)
                next_value = q_next.gather(1, chosen).squeeze_(1)
            else:
                next_value = q_next.amax(dim=1)
            target = torch.addcmul(rew, discount, next_value)
            err = mlp_mse_grads(weights, biases, obs, act, target, self._grads)
            self.opt.step()
            self._target_flat.lerp_(self.opt.params, self.cfg.tau)
        self.learning_steps += 1
        if self.learning_steps % self.cfg.log_every == 0:
            q_taken = err + target
            self.signals.append(
                (
                    self.learning_steps,
                    torch.dot(err, err).item() / len(err),
                    q_taken.mean().item(),
                    q_taken.max().item(),
                    err.abs().mean().item(),
                )
            )

    def _observe(self, states: np.ndarray) -> np.ndarray:
        """The 15 features of (N, 4) states divided by the input scale."""
        return self.features.of_states(states) / self._scale

    def start(self) -> TrainingLoop:
        """The loop before the first move: ``num_envs`` episodes from fresh starts."""
        cfg = self.cfg
        n_envs = min(cfg.num_envs, cfg.episodes)
        states, explored = self._starts(n_envs)
        return TrainingLoop(
            states=states,
            starts=states.copy(),
            observed=self._observe(states),
            episode=np.arange(n_envs),
            steps=np.zeros(n_envs, dtype=np.int64),
            idle=np.zeros(n_envs, dtype=np.int64),
            explored=explored,
            train_return=np.zeros(n_envs),
            active=np.ones(n_envs, dtype=bool),
            window=BestWindow(cfg.best_window),
            recent_goals=deque(maxlen=cfg.best_window),
            best_state=copy.deepcopy(self.q.state_dict()),
            eps=cfg.eps_start,
            launched=n_envs,
        )

    def train(
        self,
        recorder=None,
        progress=None,
        agent_name: str = "dqn",
        callbacks: Sequence[Callable[[DQNTrainer, TrainingLoop], None]] = (),
        loop: TrainingLoop | None = None,
    ) -> DQNResult:
        """Runs the loop (``loop``: one restored from a checkpoint, else a new one) until
        cfg.episodes training episodes are done; ``progress(k, eps, mean, goal_rate)`` is
        called after every batch of k finished episodes with epsilon and the mean return
        and goal rate of the last ``best_window`` episodes."""
        # Adam's moments of parameters whose gradient has stopped (dead units) decay
        # geometrically into subnormal floats; an Adam step on subnormals measured 8x slower
        # here (282 vs 33 us), so this thread flushes them to zero (torch's CPU flag) while
        # the loop runs; the flag is the thread's, so it is cleared after, and a study's
        # next job in this worker process computes as it would in a process of its own.
        torch.set_flush_denormal(True)
        loop = self.start() if loop is None else loop
        cfg, track, rng = self.cfg, self.track, self.rng
        t_start, t_rate, n_rate = time.perf_counter(), time.perf_counter(), 0
        self._t_start, self._seconds_before = t_start, loop.seconds
        interrupted = None
        try:
            while loop.active.any():
                idx = np.flatnonzero(loop.active)
                s = loop.states[idx]
                obs = loop.observed[idx]
                with torch.no_grad():
                    q, _ = mlp_forward(*self._layers[0], torch.from_numpy(obs))
                    greedy = q.argmax(dim=1).numpy()
                explore = rng.random(len(idx)) < loop.eps
                actions = np.where(explore, rng.integers(0, 9, len(idx)), greedy)
                applied = apply_noise(actions, rng.random(len(idx)), self.setting.noise)
                res = self.sim.step(s, applied)
                nxt = res.states
                terminal = res.outcome != RUNNING
                loop.observed[idx] = self._observe(nxt)
                reward = res.reward if self.reward.is_paper else self.reward(s, nxt, res.outcome)
                if not self.reward.is_paper:
                    loop.train_return[idx] += reward
                self.buffer.add(
                    obs, actions, reward, loop.observed[idx], np.where(terminal, 0.0, cfg.gamma)
                )
                if recorder is not None:
                    for played, rows in self._by_start(loop.explored[idx]):
                        recorder.moves(
                            "train",
                            agent_name,
                            played,
                            loop.episode[idx[rows]],
                            loop.steps[idx[rows]],
                            s[rows],
                            actions[rows],
                            applied[rows],
                            res[rows],
                        )
                loop.states[idx] = nxt
                loop.steps[idx] += 1
                loop.transitions += len(idx)
                n_rate += len(idx)
                loop.pending += len(idx)
                while loop.pending >= cfg.train_every and len(self.buffer) >= cfg.learning_starts:
                    self.learn()
                    loop.pending -= cfg.train_every
                if len(self.buffer) < cfg.learning_starts:
                    loop.pending = 0
                at_rest = (nxt == s).all(axis=1)  # p' = p + v': the same cell means v' = 0
                loop.idle[idx] = np.where(at_rest, loop.idle[idx] + 1, 0)
                finished = terminal | (loop.steps[idx] >= cfg.max_steps)
                if cfg.max_idle is not None:
                    finished |= loop.idle[idx] >= cfg.max_idle
                if not finished.any():
                    continue
                fin = idx[finished]
                outcome = np.where(terminal[finished], res.outcome[finished], 0)
                reward_end = np.where(terminal[finished], res.reward[finished], 0.0)
                means = self._finish(loop, fin, outcome, reward_end, recorder, agent_name)
                if recorder is not None:
                    now = time.perf_counter()
                    if now - t_rate >= 2.0:
                        rate = n_rate / (now - t_rate)
                        recorder.metrics(agent_name, loop.done, steps_per_second=rate)
                        t_rate, n_rate = now, 0
                if progress is not None:
                    goal_rate = sum(loop.recent_goals) / len(loop.recent_goals)
                    progress(len(fin), loop.eps, means[-1], goal_rate)
                self._restart(loop, fin)
                for callback in callbacks:
                    callback(self, loop)
        except KeyboardInterrupt as exc:
            interrupted = exc
        finally:
            torch.set_flush_denormal(False)
        best = QNetwork(input_scale(track))
        best.load_state_dict(loop.best_state)
        return DQNResult(
            self.q,
            best,
            loop.window.best,
            loop.best_episode,
            loop.done,
            loop.transitions,
            self.learning_steps,
            self.seconds(),
            interrupted,
            loop.goals,
        )

    def seconds(self) -> float:
        """Training time so far, including that of the processes before a resume."""
        running = 0.0 if self._t_start is None else time.perf_counter() - self._t_start
        return self._seconds_before + running

    def _finish(self, loop, fin, outcome, reward_end, recorder, agent_name) -> list[float]:
        """Book the episodes that ended in slots ``fin``: epsilon, the best window, the
        episode rows and metrics; the window's means after each."""
        cfg = self.cfg
        reached = outcome == GOAL_REACHED
        judged = ~loop.explored[fin]  # episodes from the mode's own start
        loop.goals += int(np.count_nonzero(reached))
        loop.recent_goals.extend(reached[judged].tolist())
        disc = discounted_return(reward_end, loop.steps[fin])
        if recorder is not None:
            starts = loop.starts[fin]
            for played, rows in self._by_start(loop.explored[fin]):
                recorder.episodes(
                    "train",
                    agent_name,
                    played,
                    episode=loop.episode[fin[rows]],
                    start_x=starts[rows, 0],
                    start_y=starts[rows, 1],
                    start_vx=starts[rows, 2],
                    start_vy=starts[rows, 3],
                    outcome=outcome[rows],
                    steps=loop.steps[fin[rows]],
                    total_reward=reward_end[rows],
                    discounted_return=disc[rows],
                )
        means, epsilons = [], []
        for g, judge in zip(disc, judged, strict=True):  # in finishing order, as if sequential
            loop.done += 1
            loop.eps = max(loop.eps * cfg.eps_decay, cfg.eps_end)
            epsilons.append(loop.eps)
            if judge and loop.window.add(float(g)):
                loop.best_episode = loop.done
                loop.best_state = copy.deepcopy(self.q.state_dict())
            means.append(loop.window.mean)
        if recorder is not None:
            index = np.arange(loop.done - len(disc) + 1, loop.done + 1)
            extra = {} if self.reward.is_paper else {"train_reward": loop.train_return[fin]}
            recorder.metrics(
                agent_name,
                index,
                epsilon=np.array(epsilons),
                mean_return_100=np.array(means),
                **extra,
            )
            if self.signals:  # at the episode count they were taken by
                signals = np.array(self.signals)
                values = dict(zip(("learning_step", *SIGNALS), signals.T, strict=True))
                recorder.metrics(agent_name, np.full(len(signals), loop.done), **values)
        self.signals.clear()
        loop.train_return[fin] = 0.0
        return means

    def _restart(self, loop: TrainingLoop, fin: np.ndarray) -> None:
        """New episodes in the freed slots while the budget lasts; the other slots stop."""
        k = min(len(fin), self.cfg.episodes - loop.launched)
        reuse, stop = fin[:k], fin[k:]
        if k:
            fresh, loop.explored[reuse] = self._starts(k)
            loop.states[reuse], loop.starts[reuse] = fresh, fresh
            loop.observed[reuse] = self._observe(fresh)
            loop.episode[reuse] = loop.launched + np.arange(k)
            loop.steps[reuse] = 0
            loop.idle[reuse] = 0
            loop.launched += k
        loop.active[stop] = False

    def _starts(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """``n`` initial states and which of them are exploring starts (drawn only when
        ``explore_starts`` is set, so runs without it draw the numbers of plain starts)."""
        states = self.setting.sample(self.track, n, self.rng)
        explored = np.zeros(n, dtype=bool)
        if self.cfg.explore_starts > 0:
            explored = self.rng.random(n) < self.cfg.explore_starts
            states[explored] = self.explore_setting.sample(
                self.track, int(explored.sum()), self.rng
            )
        return states, explored

    def _by_start(self, explored: np.ndarray):
        """(setting name, row mask) of the rows from the mode's starts and from exploring
        starts: each group is recorded under the setting it was played in."""
        if not explored.any():
            return ((self.cfg.mode, slice(None)),)
        name = self.explore_setting.name.replace("-ZV", "")
        return ((self.cfg.mode, ~explored), (name, explored))

    # -- checkpoints -------------------------------------------------------------------------
    def state(self, loop: TrainingLoop) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        """Everything training depends on, as JSON-able facts and arrays (a checkpoint)."""
        n = len(self.buffer)
        meta = {name: getattr(loop, name) for name in LOOP_COUNTERS}
        meta |= {
            "seconds": loop.seconds if self._t_start is None else self.seconds(),
            "window_best": loop.window.best,
            "learning_steps": self.learning_steps,
            "adam_steps": self.opt.steps,
            "buffer_pos": self.buffer.pos,
            "buffer_full": self.buffer.full,
            "rng": self.rng.bit_generator.state,
            "config": self.cfg.as_dict(),
        }
        arrays = {name: getattr(loop, name) for name in SLOT_ARRAYS}
        arrays |= {
            "window_returns": np.array(loop.window.returns, dtype=np.float64),
            "recent_goals": np.array(loop.recent_goals, dtype=bool),
            "best": _flat(loop.best_state),
            "online": self.opt.params.numpy(),
            "target": self._target_flat.numpy(),
            "adam_exp_avg": self.opt.exp_avg.numpy(),
            "adam_exp_avg_sq": self.opt.exp_avg_sq.numpy(),
            "buffer": self.buffer.rows[: self.buffer.size if self.buffer.full else n],
            "torch_rng": torch.get_rng_state().numpy(),
        }
        return meta, arrays

    def restore(self, meta: dict[str, Any], arrays: dict[str, np.ndarray]) -> TrainingLoop:
        """Put a checkpoint's state back (into a trainer made with the same config); the
        loop to pass to ``train``."""
        saved = {**asdict(DQNConfig()), **meta["config"]}  # fields added since: defaults
        if saved != self.cfg.as_dict():
            raise ValueError("the checkpoint was written with another DQN config")
        loop = self.start()  # shapes and the window's size; every value is overwritten
        for name in SLOT_ARRAYS:
            if name in arrays:  # "explored" is absent from older checkpoints: all False
                setattr(loop, name, arrays[name].copy())
        for name in LOOP_COUNTERS:
            setattr(loop, name, meta[name])
        loop.seconds = meta["seconds"]
        loop.window.returns.extend(arrays["window_returns"].tolist())
        loop.window.best = meta["window_best"]
        if len(loop.window.returns):
            loop.window.mean = float(np.mean(loop.window.returns))
        loop.recent_goals.extend(arrays["recent_goals"].tolist())
        _unflat(loop.best_state, arrays["best"])
        with torch.no_grad():
            self.opt.params.copy_(torch.from_numpy(arrays["online"]))
            self._target_flat.copy_(torch.from_numpy(arrays["target"]))
            self.opt.exp_avg.copy_(torch.from_numpy(arrays["adam_exp_avg"]))
            self.opt.exp_avg_sq.copy_(torch.from_numpy(arrays["adam_exp_avg_sq"]))
        self.opt.steps = meta["adam_steps"]
        self.learning_steps = meta["learning_steps"]
        rows = arrays["buffer"]
        self.buffer.rows[: len(rows)] = rows
        self.buffer.pos, self.buffer.full = meta["buffer_pos"], meta["buffer_full"]
        self.rng.bit_generator.state = meta["rng"]
        torch.set_rng_state(torch.from_numpy(arrays["torch_rng"].copy()))
        return loop


def _flat(state: dict[str, torch.Tensor]) -> np.ndarray:
    return torch.cat([t.reshape(-1) for t in state.values()]).numpy()


def _unflat(state: dict[str, torch.Tensor], flat: np.ndarray) -> None:
    """Copy a flat vector (as from ``_flat``) into the tensors of a state dict."""
    offset = 0
    with torch.no_grad():
        for t in state.values():
            n = t.numel()
            t.copy_(torch.from_numpy(flat[offset : offset + n]).view_as(t))
            offset += n


def _layers(net: QNetwork) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    """Live transposed weight views (in, out) and biases of a QNetwork's linear layers."""
    linears = [m for m in net.net if isinstance(m, torch.nn.Linear)]
    return [m.weight.t() for m in linears], [m.bias for m in linears]

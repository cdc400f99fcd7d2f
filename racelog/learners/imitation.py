"""Imitation of the expert (paper section 4.1): passive (LR, LDA, MLP) and active (DAgger).

Small trainer API in the spirit of the `imitation` library: ``train_linear``
fits LR or LDA on a data set; ``BCTrainer`` trains the paper's MLP with MSE
against one-hot expert labels; ``DAggerTrainer`` pre-trains on the data set,
then each iteration follows the current policy (beta = 0) to collect new
states, labels them with the expert and trains a new policy on the aggregate
(the paper: "trains a new policy on the enlarged data set").

Choices the paper leaves open (documented in the README): features are
standardised inside the linear models; the MLP uses Adam (lr 1e-3), batch
256, the data set's feature scale like DQN's network; DAgger pre-trains for
the MLP's epochs, then each round fits a freshly initialised network for
``epochs_per_iteration`` epochs (``warm_start`` keeps training one network and
its optimiser instead); it rolls out from the data set's own start law (for the
RV recipes every reachable state) in the deterministic model (``rollouts``: the
states the current policy itself drives into, labelled with the deterministic
expert's actions; the noisy model picked snapshots as good or worse on three data
sets, docs/benchmarks.md); episodes capped at 1000 steps. Expert labels come from the exact
oracle's table, so a state is never planned twice.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from torch import nn

from racelog.agents.greedy import LinearPolicy
from racelog.agents.networks import QNetwork, input_scale, net_policy
from racelog.agents.rollout import rollout
from racelog.errors import RacelogError
from racelog.learners.configs import BCConfig, DAggerConfig
from racelog.learners.datasets import Recipe, sampler
from racelog.model.features import FeatureTable
from racelog.model.oracles import oracle_for, simulator_for
from racelog.model.physics import ACTIONS
from racelog.model.planning import OPTIMAL, UNREACHABLE
from racelog.model.settings import parse_setting
from racelog.model.track import Track

# snapshot(name, net): called with the network at each snapshot point (epoch, iteration)
Snapshot = Callable[[str, QNetwork], None]
# progress(stage, done, total, info): called after each epoch or iteration
Progress = Callable[[str, int, int, dict], None]


def train_linear(
    kind: str, features: np.ndarray, actions: np.ndarray, seed: int, max_iter: int = 1000
) -> LinearPolicy:
    """Fit scikit-learn's LogisticRegression or LDA on standardised features."""
    from sklearn.discriminant_analysis import LinearDiscriminantAnalysis
    from sklearn.linear_model import LogisticRegression

    labels = len(np.unique(actions))
    if labels < 2 or len(actions) <= labels:
        raise RacelogError(
            f"{kind} needs rows of at least two actions, more rows than actions: the data "
            f"set has {len(actions)} rows of {labels} actions"
        )
    mean = features.mean(axis=0)
    scale = features.std(axis=0)
    scale[scale == 0] = 1.0
    x = (features - mean) / scale
    if kind == "lr":
        model = LogisticRegression(max_iter=max_iter, random_state=seed).fit(x, actions)
    elif kind == "lda":
        model = LinearDiscriminantAnalysis().fit(x, actions)
    else:
        raise ValueError(kind)
    coef, intercept = np.atleast_2d(model.coef_), np.atleast_1d(model.intercept_)
    if len(model.classes_) == 2:  # binary: one score for class 1 against class 0
        coef, intercept = np.vstack([-coef, coef]) / 2, np.array([-intercept[0], intercept[0]]) / 2
    return LinearPolicy(
        coef.astype(np.float64),
        intercept.astype(np.float64),
        mean.astype(np.float64),
        scale.astype(np.float64),
        model.classes_.astype(np.int64),
    )


def _torch_seed(entropy: list[int]) -> int:
    return int(np.random.SeedSequence(entropy).generate_state(1, np.uint64)[0] >> np.uint64(1))


class BCTrainer:
    """The paper's 15x64x64x9 MLP fitted by MSE to one-hot expert actions."""

    def __init__(self, track: Track, cfg: BCConfig, stream: int = 0):
        """``stream`` > 0: an independent initialisation and example order under the same
        seed (DAgger's new network of round ``stream``)."""
        self.cfg = cfg
        entropy = cfg.seed if stream == 0 else [cfg.seed, stream]
        torch.manual_seed(cfg.seed if stream == 0 else _torch_seed(entropy))
        self.rng = np.random.default_rng(entropy)
        self.net = QNetwork(input_scale(track))
        self.opt = torch.optim.Adam(self.net.parameters(), lr=cfg.learning_rate, fused=True)

    def epoch(self, features: np.ndarray, actions: np.ndarray) -> float:
        """One pass over the data in random order; returns the mean loss."""
        x_all = torch.from_numpy(features)
        target_all = nn.functional.one_hot(torch.from_numpy(actions), len(ACTIONS)).float()
        order = torch.from_numpy(self.rng.permutation(len(actions)))
        total = 0.0
        bs = self.cfg.batch_size
        for lo in range(0, len(order), bs):
            idx = order[lo : lo + bs]
            loss = nn.functional.mse_loss(self.net(x_all[idx]), target_all[idx])
            self.opt.zero_grad(set_to_none=True)
            loss.backward()
            self.opt.step()
            total += loss.detach().item() * len(idx)
        return total / len(order)

    def train(
        self,
        features: np.ndarray,
        actions: np.ndarray,
        recorder=None,
        agent: str = "mlp",
        snapshot: Snapshot | None = None,
        progress: Progress | None = None,
    ) -> None:
        """``cfg.epochs`` epochs; after each its metrics go to ``recorder`` and, if given,
        ``snapshot("epoch-EE", net)`` is called."""
        for e in range(1, self.cfg.epochs + 1):
            loss = self.epoch(features, actions)
            if recorder is not None:
                agreement = self.agreement(features, actions)
                recorder.metrics(agent, e, loss=loss, agreement=agreement, data_size=len(actions))
            if snapshot is not None:
                snapshot(f"epoch-{e:02d}", self.net)
            if progress is not None:
                progress("epoch", e, self.cfg.epochs, {"loss": f"{loss:.4f}"})

    def agreement(self, features: np.ndarray, actions: np.ndarray) -> float:
        with torch.inference_mode():
            pred = self.net(torch.from_numpy(features)).argmax(dim=1).numpy()
        return float(np.mean(pred == actions))


class DAggerTrainer:
    """DAgger with beta = 0 around a BCTrainer; rollouts recorded as training episodes."""

    def __init__(
        self,
        track: Track,
        bc: BCTrainer,
        cfg: DAggerConfig,
        recipe: Recipe,
        speed_bound: int,
        noise_prob: float,
        seed: int,
    ):
        self.track, self.bc, self.cfg = track, bc, cfg
        noisy = "N" if cfg.rollouts == "noisy" else "D"
        self.setting = parse_setting(f"{recipe.start}-{noisy}", speed_bound, noise_prob)
        self.sample = sampler(track, recipe, speed_bound, noise_prob)
        self.oracle = oracle_for(track, speed_bound, noise_prob)
        self.sim = simulator_for(track, speed_bound, noise_prob)
        self.features = FeatureTable(track)
        self.rng = np.random.default_rng([seed, 4242])
        self.episodes = 0

    def collect(self, recorder=None, agent: str = "dagger") -> tuple[np.ndarray, float, int]:
        """Follow the current policy until enough states are visited; returns (states,
        agreement with the expert on them, unsolvable states left out)."""
        need, got = self.cfg.states_per_iteration, []
        policy = net_policy(self.bc.net)
        while sum(len(g) for g in got) < need:
            n = max(64, (need - sum(len(g) for g in got)) // 8)
            got.append(self._rollouts(n, policy, recorder, agent))
        states = np.concatenate(got)[:need]
        idx = self.oracle.lookup(states)
        solvable = self.oracle.steps[idx] < UNREACHABLE
        with torch.inference_mode():
            pred = self.bc.net(torch.from_numpy(self.features.of_states(states))).argmax(1).numpy()
        agree = float(np.mean(self.oracle.classes[idx, pred] == OPTIMAL)) if len(idx) else 0.0
        return states[solvable], agree, int((~solvable).sum())

    def _rollouts(self, n: int, policy: Callable, recorder, agent: str) -> np.ndarray:
        """n episodes of the current policy from the data set's starts; all visited states."""
        start = self.sample(n, self.rng)
        draws = self.rng.random((self.cfg.max_steps, n)) if self.setting.noisy else None
        run = rollout(
            self.sim,
            self.features,
            policy,
            start,
            self.cfg.max_steps,
            noise=None if draws is None else draws.__getitem__,
            noise_prob=self.setting.noise,
            oracle=self.oracle,
            recorder=recorder,
            tag=("train", agent, self.setting.name),
            episode_ids=self.episodes + np.arange(n),
            keep=True,
        )
        self.episodes += n
        return run.trajectory.states

    def label(self, states: np.ndarray) -> np.ndarray:
        return self.oracle.expert_actions(states)

    def train(
        self,
        features: np.ndarray,
        actions: np.ndarray,
        recorder=None,
        agent: str = "dagger",
        snapshot: Snapshot | None = None,
        progress: Progress | None = None,
    ) -> None:
        """Pre-train on the data set, then ``cfg.iterations`` rounds of collecting with the
        current policy, labelling and retraining on the aggregate; after each round its
        metrics go to ``recorder`` and ``snapshot("iter-II", net)`` is called."""
        self.bc.train(features, actions, recorder, agent, progress=progress)
        cfg = self.cfg
        for it in range(1, cfg.iterations + 1):
            states, agree, skipped = self.collect(recorder, agent)
            features = np.concatenate([features, self.features.of_states(states)])
            actions = np.concatenate([actions, self.label(states)])
            if not cfg.warm_start:
                self.bc = BCTrainer(self.track, self.bc.cfg, stream=it)
            for _ in range(cfg.epochs_per_iteration):
                loss = self.bc.epoch(features, actions)
            if recorder is not None:
                recorder.metrics(
                    agent,
                    it,
                    iteration_loss=loss,
                    rollout_agreement=agree,
                    iteration_data_size=len(actions),
                    unsolvable_left_out=skipped,
                )
            if snapshot is not None:
                snapshot(f"iter-{it:02d}", self.bc.net)
            if progress is not None:
                progress(
                    "iteration", it, cfg.iterations, {"agree": f"{agree:.3f}", "data": len(actions)}
                )

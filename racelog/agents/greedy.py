"""Greedy policies of agents that no longer learn, in plain numpy: a network's layers
(``MLP``), a linear classifier (``LinearPolicy``), and ``ActionMemo``.

Evaluating a saved agent needs no torch (importing it takes about a second); a network
in training is turned into an ``MLP`` once it is frozen (``networks.net_policy``), so a
saved agent and the network it was saved from act alike."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from racelog.model.track import Track


@dataclass
class MLP:
    """A ReLU network as arrays: inputs divided by ``input_scale``, then each layer's
    ``x @ W.T + b`` (ReLU between layers); float32 like the network it came from."""

    weights: list[np.ndarray]  # (out, in) per layer
    biases: list[np.ndarray]  # (out,) per layer
    input_scale: np.float32

    def q_values(self, features: np.ndarray) -> np.ndarray:
        h = np.asarray(features, dtype=np.float32) / self.input_scale
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            h = h @ w.T + b
            if i < last:
                np.maximum(h, 0, out=h)
        return h

    def act(self, features: np.ndarray, states: np.ndarray, t: int) -> np.ndarray:
        return self.q_values(features).argmax(axis=1)


def greedy_policy(mlp: MLP, track: Track | None = None):
    """The MLP's argmax action; with ``track``, remembered per state (``remembered``)."""
    return mlp.act if track is None else remembered(mlp.act, track)


def remembered(policy, track: Track):
    """A fixed policy (of the state alone) with its actions remembered per state of the
    map (``ActionMemo``), or the policy itself on a map too large for the table."""
    if ActionMemo.entries(track) > ActionMemo.MAX_ENTRIES:
        return policy
    return Remembered(policy, ActionMemo(track))


class Remembered:
    """A policy whose actions ``memo`` remembers. Called like any policy; ``lazily``
    takes a features function instead, so a rollout computes features only for the
    states the memo has not seen (a car at rest needs them once, not 1,000 times)."""

    def __init__(self, policy, memo: ActionMemo):
        self.policy, self.memo = policy, memo

    def __call__(self, features: np.ndarray, states: np.ndarray, t: int) -> np.ndarray:
        return self.memo.act(self.policy, features, states, t)

    def lazily(self, features_of, states: np.ndarray, t: int) -> np.ndarray:
        """Actions for ``states``; ``features_of(states)`` gives features when needed."""
        return self.memo.act_lazily(self.policy, lambda rows: features_of(states[rows]), states, t)


class ActionMemo:
    """Actions of a fixed policy remembered per state of one map.

    A frozen network's greedy action is a function of the state alone, so cars that
    revisit states (an agent idling to the step limit visits the same few states for
    1000 steps) need the network once per distinct state (NS-ZV-N, 10,000 such cars on
    barto-big). Keys cover every position of the map and velocities up
    to the map's larger side (a car still on the map after a move moved less than that).
    """

    MAX_ENTRIES = 1 << 26  # 64 MB of int8; a larger map is evaluated without the memo

    def __init__(self, track: Track):
        self.width, self.height = track.width, track.height
        self.vmax = max(track.width, track.height)
        self.span = 2 * self.vmax + 1
        self.actions = np.full(self.entries(track), -1, dtype=np.int8)

    @staticmethod
    def entries(track: Track) -> int:
        """Table size: every position times every velocity up to the map's larger side."""
        span = 2 * max(track.width, track.height) + 1
        return track.width * track.height * span**2

    def keys(self, states: np.ndarray) -> np.ndarray | None:
        """Table index of each state, or None if some state lies outside the table (or
        no states are given: a policy asked on features alone)."""
        if states is None:
            return None
        x, y, vx, vy = (states[:, i].astype(np.int64, copy=False) for i in range(4))
        inside = (x >= 0) & (x < self.width) & (y >= 0) & (y < self.height)
        inside &= (np.abs(vx) <= self.vmax) & (np.abs(vy) <= self.vmax)
        if not inside.all():
            return None
        return ((y * self.width + x) * self.span + vx + self.vmax) * self.span + vy + self.vmax

    def act(self, policy, features: np.ndarray, states: np.ndarray, t: int) -> np.ndarray:
        """``policy``'s actions, computed only for states not seen before."""
        return self.act_lazily(policy, lambda rows: features[rows], states, t)

    def act_lazily(self, policy, features_of, states: np.ndarray, t: int) -> np.ndarray:
        """As ``act``, with ``features_of(rows)`` giving the features of ``states[rows]``
        (rows a boolean mask, or all of them) only for the states not seen before."""
        key = self.keys(states)
        if key is None:
            return np.asarray(policy(features_of(slice(None)), states, t))
        actions = self.actions[key]
        miss = actions < 0
        if miss.any():
            actions[miss] = policy(features_of(miss), states[miss], t)
            self.actions[key[miss]] = actions[miss]
        return actions.astype(np.int64)


@dataclass
class LinearPolicy:
    """A linear classifier as plain arrays: classes[argmax(((x - mean) / scale) W^T + b)]."""

    coef: np.ndarray  # (k, 15)
    intercept: np.ndarray  # (k,)
    mean: np.ndarray  # (15,)
    scale: np.ndarray  # (15,)
    classes: np.ndarray  # (k,) action indices

    def act(self, features: np.ndarray, states: np.ndarray, t: int) -> np.ndarray:
        z = ((features - self.mean) / self.scale) @ self.coef.T + self.intercept
        return self.classes[np.argmax(z, axis=1)]

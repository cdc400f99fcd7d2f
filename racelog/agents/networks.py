"""The networks and linear classifiers agents act with, and their greedy policies.

``QNetwork`` is the paper's 15x64x64x9 MLP (DQN's Q-network and the imitation
MLP); ``net_policy`` acts greedily on it, remembering each state's action once the
network is frozen (``ActionMemo``); ``LinearPolicy`` is LR or LDA as plain arrays.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from racelog.model.features import N_FEATURES
from racelog.model.physics import ACTIONS
from racelog.model.track import Track

HIDDEN = (64, 64)


class QNetwork(nn.Module):
    """The paper's 15x64x64x9 MLP; inputs are divided by a fixed per-map scale first."""

    def __init__(self, input_scale: float, hidden: tuple[int, ...] = HIDDEN):
        super().__init__()
        self.register_buffer("input_scale", torch.tensor(float(input_scale)))
        layers, width = [], N_FEATURES
        for h in hidden:
            layers += [nn.Linear(width, h), nn.ReLU()]
            width = h
        layers.append(nn.Linear(width, len(ACTIONS)))
        self.net = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x / self.input_scale)


def input_scale(track: Track) -> float:
    return float(max(track.width, track.height))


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
        """Table index of each state, or None if some state lies outside the table."""
        x, y, vx, vy = (states[:, i].astype(np.int64, copy=False) for i in range(4))
        inside = (x >= 0) & (x < self.width) & (y >= 0) & (y < self.height)
        inside &= (np.abs(vx) <= self.vmax) & (np.abs(vy) <= self.vmax)
        if not inside.all():
            return None
        return ((y * self.width + x) * self.span + vx + self.vmax) * self.span + vy + self.vmax

    def act(self, policy, features: np.ndarray, states: np.ndarray, t: int) -> np.ndarray:
        """``policy``'s actions, computed only for states not seen before."""
        key = self.keys(states)
        if key is None:
            return np.asarray(policy(features, states, t))
        actions = self.actions[key]
        miss = actions < 0
        if miss.any():
            actions[miss] = policy(features[miss], states[miss], t)
            self.actions[key[miss]] = actions[miss]
        return actions.astype(np.int64)


def net_policy(net: QNetwork, track: Track | None = None):
    """Greedy policy of a Q-network (or of the imitation MLP): argmax over its 9 outputs.

    With ``track`` given, actions are remembered per state (``ActionMemo``): only for a
    network that no longer changes.
    """
    net = net.eval()

    def greedy(features: np.ndarray, states: np.ndarray, t: int) -> np.ndarray:
        with torch.inference_mode():
            return net(torch.from_numpy(features)).argmax(dim=1).numpy()

    if track is None or ActionMemo.entries(track) > ActionMemo.MAX_ENTRIES:
        return greedy
    memo = ActionMemo(track)
    return lambda features, states, t: memo.act(greedy, features, states, t)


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

"""The networks and linear classifiers agents act with, and their greedy policies.

``QNetwork`` is the paper's 15x64x64x9 MLP (DQN's Q-network and the imitation
MLP); ``net_policy`` acts greedily on it as it stands, in numpy (``greedy``), which
also holds ``ActionMemo`` and ``LinearPolicy`` (LR or LDA as plain arrays);
``mlp_of`` and ``network_of`` turn a network into its arrays and back.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from racelog.agents.greedy import MLP, greedy_policy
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


def mlp_of(net: QNetwork) -> MLP:
    """The network's layers as numpy arrays (copies: later training leaves them as they are)."""
    linears = [m for m in net.net if isinstance(m, nn.Linear)]
    return MLP(
        [m.weight.detach().numpy().copy() for m in linears],
        [m.bias.detach().numpy().copy() for m in linears],
        np.float32(net.input_scale.item()),
    )


def network_of(mlp: MLP) -> QNetwork:
    """A torch network with the arrays' layers (the inverse of ``mlp_of``)."""
    net = QNetwork(float(mlp.input_scale), tuple(len(b) for b in mlp.biases[:-1]))
    linears = [m for m in net.net if isinstance(m, nn.Linear)]
    with torch.no_grad():
        for m, w, b in zip(linears, mlp.weights, mlp.biases, strict=True):
            m.weight.copy_(torch.from_numpy(w))
            m.bias.copy_(torch.from_numpy(b))
    return net.eval()


def net_policy(net: QNetwork, track: Track | None = None):
    """Greedy policy of a Q-network (or of the imitation MLP) as it is now: argmax over its
    9 outputs, computed in numpy like a saved agent's (``greedy.MLP``). With ``track``,
    actions are remembered per state (``ActionMemo``)."""
    return greedy_policy(mlp_of(net), track)

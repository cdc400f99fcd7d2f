"""The reward DQN learns from, which may differ from the paper's reward it is judged by.

By default it is the paper's: +100 goal, -50 crash, 0 otherwise. Options (``DQNConfig``):
other goal, crash and step rewards; a penalty for a move that leaves the car at rest
(v' = 0); and potential-based shaping F = gamma * Phi(s') - Phi(s) with Phi(terminal) = 0,
which leaves the optimal policies unchanged (Ng, Harada and Russell 1999). Phi comes from
the exact oracle: ``distance`` is minus the deterministic number of moves d to the goal (a
state with no path counts as one move more than the farthest one), ``value`` is the
deterministic optimal value 100 * gamma^(d - 1) of the goal reward (0 without a path), and
``goal_prob`` is 100 times the maximal goal probability under noise; ``shaping_scale``
multiplies each. With ``distance`` a crash far from the goal and standing still earn a
shaping bonus (Phi rises to 0 at the end, and gamma shrinks a negative Phi); ``value`` and
``goal_prob`` make both cost.
Evaluation, recorded rewards and returns, and the `best` window stay in the paper's reward.
"""

from __future__ import annotations

import numpy as np

from racelog.model.oracles import oracle_for
from racelog.model.physics import REWARD_CRASH, REWARD_GOAL, REWARD_STEP, RUNNING
from racelog.model.planning import UNREACHABLE
from racelog.model.track import Track

SHAPINGS = ("none", "distance", "value", "goal_prob")


class TrainingReward:
    """Training rewards of a batch of moves (states, next states, outcome codes)."""

    def __init__(self, track: Track, cfg) -> None:
        if cfg.shaping not in SHAPINGS:
            raise ValueError(f"shaping {cfg.shaping!r}")
        self.by_outcome = np.array([cfg.reward_step, cfg.reward_goal, cfg.reward_crash])
        self.rest, self.gamma, self.shaping = cfg.reward_rest, cfg.gamma, cfg.shaping
        paper = np.array([REWARD_STEP, REWARD_GOAL, REWARD_CRASH])
        self.is_paper = (
            np.array_equal(self.by_outcome, paper) and self.rest == 0 and self.shaping == "none"
        )
        self.oracle, self.potential = None, None
        if self.shaping != "none":
            self.oracle = oracle_for(track, cfg.speed_bound, cfg.noise_prob)
            potential = _potentials(self.oracle, self.shaping, cfg.gamma)
            self.potential = cfg.shaping_scale * potential

    def phi(self, states: np.ndarray) -> np.ndarray:
        """Phi of running states (0 for a state the oracle does not hold)."""
        idx = self.oracle.lookup(states)
        return np.where(idx >= 0, self.potential[np.maximum(idx, 0)], 0.0)

    def __call__(self, states: np.ndarray, nxt: np.ndarray, outcome: np.ndarray) -> np.ndarray:
        reward = self.by_outcome[outcome]
        running = outcome == RUNNING
        if self.rest:
            reward = reward + np.where(running & (nxt[:, 2:] == 0).all(axis=1), self.rest, 0.0)
        if self.potential is not None:
            after = np.zeros(len(nxt))
            after[running] = self.phi(nxt[running])
            reward = reward + self.gamma * after - self.phi(states)
        return reward


def _potentials(oracle, shaping: str, gamma: float) -> np.ndarray:
    """Phi over the oracle's states."""
    if shaping == "goal_prob":
        return 100.0 * oracle.goal_prob.astype(np.float64)
    steps = oracle.steps.astype(np.float64)
    finite = steps < UNREACHABLE
    if shaping == "value":
        return np.where(finite, REWARD_GOAL * gamma ** (np.where(finite, steps, 1) - 1), 0.0)
    far = steps[finite].max() + 1 if finite.any() else 1.0
    return -np.where(finite, steps, far)

"""The one batched rollout: policies stepped through episodes, many cars at once.

Evaluation, DAgger's collection, the data sets' expert trajectories and the
replay's expert episode all run through ``rollout``; with ``keep=True`` it also
returns every decision as a ``Trajectory``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from racelog.agents.policy import Policy
from racelog.model.features import FeatureTable
from racelog.model.physics import RUNNING, Simulator, apply_noise, discounted_return
from racelog.model.planning import Oracle


class Trajectory(NamedTuple):
    """Every decision of a rollout, step by step (within a step, in episode order)."""

    episode: np.ndarray  # (M,) episode id
    t: np.ndarray  # (M,) step of the decision
    states: np.ndarray  # (M, 4) state before the move
    actions: np.ndarray  # (M,) chosen action index
    applied: np.ndarray  # (M,) applied action index (after noise)
    next_states: np.ndarray  # (M, 4) p + v', v'
    outcome: np.ndarray  # (M,) move outcome code


@dataclass
class Rollout:
    """Episode columns of a batch of episodes, and (if kept) every decision made."""

    episodes: dict[str, np.ndarray]
    trajectory: Trajectory | None = None


def rollout(
    sim: Simulator,
    features: FeatureTable | None,
    policy: Policy,
    start: np.ndarray,
    max_steps: int,
    noise: Callable[[int], np.ndarray] | None = None,
    noise_prob: float = 0.0,
    oracle: Oracle | None = None,
    recorder=None,
    tag: tuple[str, str, str] = ("eval", "agent", "setting"),
    episode_ids: np.ndarray | None = None,
    keep: bool = False,
) -> Rollout:
    """Run one episode per start state, all cars together, until each ends or max_steps.

    ``noise(t)`` gives the uniforms of step t for all episodes (None: deterministic);
    ``oracle`` adds action classes to the recorded steps; ``tag`` is (phase, agent,
    setting) of the recorded rows; ``episode_ids`` number them (default 0..n-1).
    ``features`` None hands the policy None (for policies of the state alone).
    """
    n = len(start)
    ids = np.arange(n) if episode_ids is None else episode_ids
    state, active = start.copy(), np.arange(n)
    outcome = np.zeros(n, dtype=np.int8)  # 0 = timeout unless a move ends the episode
    steps = np.zeros(n, dtype=np.int32)
    reward_end = np.zeros(n)
    kept: list[tuple] = []
    for t in range(max_steps):
        if len(active) == 0:
            break
        s = state[active]
        if features is not None and hasattr(policy, "lazily"):  # features of new states only
            actions = np.asarray(policy.lazily(features.of_states, s, t), dtype=np.int64)
        else:
            f = None if features is None else features.of_states(s)
            actions = np.asarray(policy(f, s, t), dtype=np.int64)
        applied = actions if noise is None else apply_noise(actions, noise(t)[active], noise_prob)
        res = sim.step(s, applied)
        if recorder is not None:
            cls = None if oracle is None else oracle.action_class(s, actions)
            recorder.moves(*tag, ids[active], t, s, actions, applied, res, cls)
        if keep:
            decision = (ids[active], np.full(len(s), t), s, actions, applied)
            kept.append((*decision, res.states, res.outcome))
        state[active] = res.states
        steps[active] = t + 1
        done = res.outcome != RUNNING
        outcome[active[done]] = res.outcome[done]
        reward_end[active[done]] = res.reward[done]
        active = active[~done]
    episodes = {
        "episode": ids,
        "start_x": start[:, 0],
        "start_y": start[:, 1],
        "start_vx": start[:, 2],
        "start_vy": start[:, 3],
        "outcome": outcome,
        "steps": steps,
        "total_reward": reward_end,
        "discounted_return": discounted_return(reward_end, steps),
    }
    if recorder is not None:
        recorder.episodes(*tag, **episodes)
    if not keep:
        return Rollout(episodes)
    if not kept:  # no step taken: an empty trajectory with the right shapes
        kept = [(ids[:0], ids[:0], start[:0], ids[:0], ids[:0], start[:0], outcome[:0])]
    return Rollout(episodes, Trajectory(*(np.concatenate(c) for c in zip(*kept, strict=True))))

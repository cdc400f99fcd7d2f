"""What an agent is: a named policy from (features, states, step) to action indices,
and the built-in agents ``random``, ``expert`` and ``optimal``."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from racelog.errors import RacelogError
from racelog.model.oracles import oracle_for
from racelog.model.planning import Oracle
from racelog.model.track import Track

# A policy maps (features (N, 15) float32, states (N, 4) int64, step t) to action indices (N,).
Policy = Callable[[np.ndarray, np.ndarray, int], np.ndarray]
BUILTIN = ("random", "expert", "optimal")


@dataclass
class Agent:
    """A named policy; ``deterministic``: one action per state whatever the step (then
    its exact figures exist, racelog.agents.exact)."""

    name: str
    policy: Policy
    deterministic: bool = True


def expert_policy(oracle: Oracle) -> Policy:
    """The A* expert's choice (the lowest-index optimal action), read from the exact oracle."""
    return lambda f, s, t: oracle.expert_actions(s)


def builtin_agent(name: str, track: Track, speed_bound: int, noise_prob: float, seed: int) -> Agent:
    """`random`, `expert` (the A* expert's choice, via the exact oracle) or `optimal`."""
    if name == "random":
        rng = np.random.default_rng([seed, 7919])
        return Agent("random", lambda f, s, t: rng.integers(0, 9, len(s)), deterministic=False)
    if name == "expert":
        return Agent("expert", expert_policy(oracle_for(track, speed_bound, noise_prob)))
    if name == "optimal":
        oracle = oracle_for(track, speed_bound, noise_prob)
        return Agent("optimal", lambda f, s, t: oracle.optimal_policy(s))
    raise RacelogError(
        f"unknown agent {name!r}: use random, expert, optimal, RUN_ID:NAME or a path"
    )

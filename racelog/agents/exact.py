"""Exact evaluation: a deterministic agent on a map is a finite Markov chain.

The oracle's closure holds every state a car can reach from any evaluation start, with
the successor of each of the 9 actions. A deterministic, stationary agent picks one
action per state; under noise the applied action is (0, 0) with probability p. Its
goal, crash and timeout probabilities within the step limit, its expected steps and
discounted return (the paper's reward), and its expected number of decisions of each
action class (the chosen action's class, as the sampled episodes record it) and
E[steps; goal] (the steps of the episodes that reach the goal, times their probability:
over p_goal, the mean steps to the goal) follow from every state by backward induction
over the step limit: V_0 = "time out now",
V_k = immediate + (1 - p) V_{k-1}[chosen successor] + p V_{k-1}[idle successor].
A setting's figure is the mean over its start law (uniform over its initial states).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from racelog.agents.external import check_actions
from racelog.agents.policy import Agent
from racelog.errors import RacelogError
from racelog.model.features import FeatureTable
from racelog.model.oracles import oracle_for
from racelog.model.physics import (
    GAMMA,
    MAX_STEPS,
    NOISE_PROB,
    NOOP,
    REWARD_CRASH,
    REWARD_GOAL,
)
from racelog.model.planning import FATAL, NEXT_GOAL, OPTIMAL, SECURE, Oracle
from racelog.model.settings import DEFAULT_SPEED_BOUND, EVAL_SETTINGS, parse_setting
from racelog.model.track import Track
from racelog.store.schema import EXACT_VALUES

# Rows of the chain's value array, in this order: the value columns of the table ``exact``.
ROWS = EXACT_VALUES
CLASS_COUNTS = ("expected_optimal", "expected_secure", "expected_fatal")  # decisions


@dataclass(frozen=True)
class ExactConfig:
    """What an exact evaluation covers (the step limit and model of the sampled one)."""

    settings: Sequence[str] = EVAL_SETTINGS
    max_steps: int = MAX_STEPS
    speed_bound: int = DEFAULT_SPEED_BOUND
    noise_prob: float = NOISE_PROB


def agent_actions(oracle: Oracle, agent: Agent, features: FeatureTable) -> np.ndarray:
    """The agent's action in every state of the oracle, one batched call of its policy
    (policies are stationary: the step argument is 0)."""
    if not agent.deterministic:
        raise RacelogError(
            f"agent {agent.name!r} chooses at random: exact evaluation needs one action per state"
        )
    states = oracle.states
    actions = agent.policy(features.of_states(states), states, 0)
    return check_actions(agent.name, actions, len(states))


def _extended(nxt: np.ndarray, index: np.ndarray) -> np.ndarray:
    """Successors as rows of the value array: ``index`` of a running state, then the
    rows ``m`` (crash) and ``m + 1`` (goal) for the ``m`` states held."""
    m = int(index.max()) + 1
    return np.where(nxt >= 0, index[np.maximum(nxt, 0)], np.where(nxt == NEXT_GOAL, m + 1, m))


def reachable(oracle: Oracle, actions: np.ndarray, noisy: bool, starts: np.ndarray) -> np.ndarray:
    """Sorted oracle indices of the states reachable from ``starts`` under ``actions``
    (and the idle move under noise): the only states the chain has to hold."""
    n = oracle.n_states
    succ = [oracle.next[np.arange(n), actions]] + ([oracle.next[:, NOOP]] if noisy else [])
    seen = np.zeros(n, dtype=bool)
    front = np.unique(starts)
    seen[front] = True
    while len(front):
        nxt = np.concatenate([s[front] for s in succ])
        nxt = np.unique(nxt[nxt >= 0])
        front = nxt[~seen[nxt]]
        seen[front] = True
    return np.flatnonzero(seen)


def chain_values(
    oracle: Oracle, actions: np.ndarray, noise: float, max_steps: int, states: np.ndarray
) -> np.ndarray:
    """(len(states), len(ROWS)) expected values from the oracle's ``states`` (closed under
    the chain: see ``reachable``) with ``max_steps`` decisions left, under the agent's
    ``actions`` and noise probability ``noise``."""
    index = np.full(oracle.n_states, -1, dtype=np.int64)
    index[states] = np.arange(len(states))
    m = len(states)
    chosen = _extended(oracle.next[states, actions[states]], index)
    idle = _extended(oracle.next[states, NOOP], index)
    noisy = noise > 0 and bool((chosen != idle).any())
    # The chain's own rows: every value but p_timeout, which is 1 - p_goal - p_crash (its
    # vanishing tail would keep the iteration going in subnormal numbers).
    rows = [r for r in ROWS if r != "p_timeout"]
    immediate = np.zeros((m, len(rows)))
    immediate[:, rows.index("expected_steps")] = 1.0
    cls = oracle.classes[states, actions[states]]
    for code, name in zip((OPTIMAL, SECURE, FATAL), CLASS_COUNTS, strict=True):
        immediate[:, rows.index(name)] = cls == code
    # arrival[j]: the value of arriving in row j; rows m (crash) and m + 1 (goal) end it
    arrival = np.zeros((m + 2, len(rows)))
    ret = rows.index("expected_return")
    arrival[m, rows.index("p_crash")], arrival[m, ret] = 1.0, REWARD_CRASH
    arrival[m + 1, rows.index("p_goal")], arrival[m + 1, ret] = 1.0, REWARD_GOAL
    # E[steps; goal]: this step counts once the car reaches the goal, so arriving in a
    # running state adds its goal probability to its own E[steps; goal]
    goal_steps, goal = rows.index("expected_goal_steps"), rows.index("p_goal")
    arrival[m + 1, goal_steps] = 1.0
    carry = np.ones(len(rows))  # a reward one step later counts GAMMA less
    carry[ret] = GAMMA
    value = np.zeros((m, len(rows)))  # no decision left: nothing more happens
    new, other = np.empty_like(value), np.empty_like(value)
    for _ in range(max_steps):
        np.multiply(value, carry, out=arrival[:m])
        arrival[:m, goal_steps] += value[:, goal]
        np.take(arrival, chosen, axis=0, out=new)  # rows gathered whole: one copy each
        if noisy:
            np.take(arrival, idle, axis=0, out=other)
            new *= 1.0 - noise
            other *= noise
            new += other
        new += immediate
        if np.array_equal(new, value):  # the same map again: every later V_k is this one
            break
        value, new = new, value
    g, c = value[:, rows.index("p_goal")], value[:, rows.index("p_crash")]
    timeout = np.maximum(1.0 - g - c, 0.0)
    return np.column_stack([timeout if r == "p_timeout" else value[:, rows.index(r)] for r in ROWS])


def evaluate_exact(
    track: Track, agents: Sequence[Agent], cfg: ExactConfig
) -> dict[tuple[str, str], dict[str, np.ndarray]]:
    """Every agent on every setting, exactly: keyed by (agent, setting), one row per
    initial state of the setting (start_x .. start_vy, weight under the start law, and
    a column per name in ROWS)."""
    oracle = oracle_for(track, cfg.speed_bound, cfg.noise_prob)
    features = FeatureTable(track)
    settings = [parse_setting(s, cfg.speed_bound, cfg.noise_prob) for s in cfg.settings]
    starts = {s.name: s.initial_states(track) for s in settings}
    held = {s.name: oracle.lookup(starts[s.name]) for s in settings}
    out = {}
    for agent in agents:
        actions = agent_actions(oracle, agent, features)
        for noise in sorted({s.noise for s in settings}):
            group = [s for s in settings if s.noise == noise]
            states = reachable(
                oracle, actions, noise > 0, np.concatenate([held[s.name] for s in group])
            )
            values = chain_values(oracle, actions, noise, cfg.max_steps, states)
            for setting in group:
                rows = values[np.searchsorted(states, held[setting.name])].T
                first = starts[setting.name]
                out[agent.name, setting.name] = {
                    "start_x": first[:, 0],
                    "start_y": first[:, 1],
                    "start_vx": first[:, 2],
                    "start_vy": first[:, 3],
                    "weight": np.full(len(first), 1.0 / len(first)),
                    **dict(zip(ROWS, rows, strict=True)),
                }
    return {(a.name, s.name): out[a.name, s.name] for a in agents for s in settings}


def setting_means(rows: dict[str, np.ndarray]) -> dict[str, float]:
    """A setting's exact figures: the start law's mean of each value."""
    w = rows["weight"]
    return {name: float(w @ rows[name] / w.sum()) for name in ROWS}

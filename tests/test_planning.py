from collections import deque

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from racelog.model.physics import ACTIONS, CRASH, GOAL_REACHED, NOOP, action_index, step_single
from racelog.model.planning import (
    FATAL,
    NEXT_CRASH,
    NEXT_GOAL,
    NOT_CLASSIFIED,
    OPTIMAL,
    SECURE,
    UNREACHABLE,
    AStarExpert,
    Oracle,
)
from racelog.model.settings import parse_setting
from racelog.model.track import load_map


@pytest.fixture(scope="module")
def small():
    t = load_map("barto-small")
    return t, Oracle.build(t, parse_setting("NS-ZV-D").initial_states(t))


@pytest.fixture(scope="module")
def big():
    t = load_map("barto-big")
    return t, Oracle.build(t, parse_setting("RS-RV-D").initial_states(t))


def test_barto_small_facts(small):
    t, o = small
    starts = parse_setting("NS-ZV-D").initial_states(t)
    assert len(starts) == 4
    assert o.n_states == 9306
    assert o.steps_to_goal(starts).tolist() == [10, 10, 10, 10]


def test_reachable_set_matches_independent_bfs(small):
    t, o = small
    seen = {tuple(s) for s in parse_setting("NS-ZV-D").initial_states(t).tolist()}
    queue = deque(seen)
    while queue:
        s = queue.popleft()
        for ax, ay in ACTIONS.tolist():
            m = step_single(t, *s, ax, ay)
            n = (m.x, m.y, m.vx, m.vy)
            if m.outcome == 0 and n not in seen:
                seen.add(n)
                queue.append(n)
    assert seen == {tuple(s) for s in o.states.tolist()}


def test_transitions_and_classes_are_consistent(small):
    t, o = small
    rng = np.random.default_rng(0)
    for i in rng.choice(o.n_states, 300, replace=False):
        s = tuple(int(v) for v in o.states[i])
        for a, (ax, ay) in enumerate(ACTIONS.tolist()):
            m = step_single(t, *s, ax, ay)
            j = o.next[i, a]
            if m.outcome == GOAL_REACHED:
                assert j == NEXT_GOAL
            elif m.outcome == CRASH:
                assert j == NEXT_CRASH and o.classes[i, a] == FATAL
            else:
                assert tuple(o.states[j]) == (m.x, m.y, m.vx, m.vy)
        if o.dead[i]:
            assert (o.classes[i] == FATAL).all() and o.steps[i] == UNREACHABLE
        else:
            assert (o.classes[i] != FATAL).any()
        if o.steps[i] < UNREACHABLE:
            assert (o.classes[i] == OPTIMAL).any()


def test_pocket_map_hand_checked():
    t = load_map("pocket")  # corridor y = 1 from s (1, 1) to g (6, 1)
    o = Oracle.build(t, parse_setting("RS-ZV-D").initial_states(t))
    # From (5, 1) standing: accelerate right reaches the goal in one move.
    assert o.steps_to_goal(np.array([[5, 1, 0, 0]])).tolist() == [1]
    # From (1, 1) standing: (1,0) -> speeds 1,2 reach x = 2, 4, then 3 passes x = 6: 3 moves.
    assert o.steps_to_goal(np.array([[1, 1, 0, 0]])).tolist() == [3]
    # Moving left at speed 2 from (1, 2): every acceleration leaves vx' <= -1, so the move
    # ends at x <= 0, a wall: dead. (Reached via (4,1,0,0) -> (3,1,-1,0) -> (1,2,-2,1).)
    i = o.lookup(np.array([[1, 2, -2, 1]]))[0]
    assert i >= 0 and o.dead[i] and (o.classes[i] == FATAL).all()
    # At speed 2 from (2, 1) braking is still possible: not dead.
    j = o.lookup(np.array([[2, 1, -2, 0]]))[0]
    assert j >= 0 and not o.dead[j]
    cls = o.classes[o.lookup(np.array([[1, 1, 0, 0]]))[0]]
    assert cls[action_index(1, 0)] == OPTIMAL
    assert cls[action_index(-1, 0)] == FATAL  # into the wall
    assert cls[NOOP] == SECURE


def test_astar_matches_oracle_on_barto_small(small):
    t, o = small
    expert = AStarExpert(t)
    rng = np.random.default_rng(1)
    idx = rng.choice(o.n_states, 150, replace=False)
    for i in idx:
        s = tuple(int(v) for v in o.states[i])
        assert expert.steps_to_goal(s) == o.steps[i]
        opt = expert.optimal_actions(s)
        assert opt == np.flatnonzero(o.classes[i] == OPTIMAL).tolist()
    assert expert.action(tuple(o.states[idx[0]])) in (None, o.expert_actions(o.states[idx[:1]])[0])


def test_astar_matches_oracle_on_barto_big_starts(big):
    t, o = big
    expert = AStarExpert(t)
    starts = parse_setting("NS-ZV-D").initial_states(t)
    for s in starts.tolist():
        assert expert.steps_to_goal(tuple(s)) == o.steps_to_goal(np.array([s]))[0]
    rng = np.random.default_rng(2)
    sample = o.states[rng.choice(o.n_states, 40, replace=False)]
    for s in sample.tolist():
        assert expert.steps_to_goal(tuple(s)) == o.steps_to_goal(np.array([s]))[0]
        assert (
            expert.optimal_actions(s) == np.flatnonzero(o.optimal_mask(np.array([s]))[0]).tolist()
        )


def test_expert_actions_are_lowest_index_optimal(big):
    t, o = big
    acts = o.expert_actions(o.states)
    solvable = o.steps < UNREACHABLE
    picked = o.classes[np.arange(o.n_states), acts]
    assert (picked[solvable] == OPTIMAL).all()
    first = np.argmax(o.classes == OPTIMAL, axis=1)
    assert (acts[solvable] == first[solvable]).all()


def policy_goal_probability(o, policy, noise):
    """Goal probability of a fixed policy by iterating its linear equations."""
    n = o.n_states
    p = np.zeros(n + 2)
    p[-1] = 1.0  # index -1 goal, -2 crash as in Oracle.next
    rows = np.arange(n)
    chosen = o.next[rows, policy]
    noop = o.next[:, NOOP]
    ci = np.where(chosen >= 0, chosen, n + 2 + chosen)
    ni = np.where(noop >= 0, noop, n + 2 + noop)
    for _ in range(5000):
        p[:n] = (1 - noise) * p[ci] + noise * p[ni]
    return p[:n]


def test_value_iteration_policy_attains_max_probability(big):
    t, o = big
    assert ((o.goal_prob >= 0) & (o.goal_prob <= 1 + 1e-12)).all()
    assert (o.goal_prob[o.dead] == 0).all()
    attained = policy_goal_probability(o, o.policy, o.noise_prob)
    assert np.abs(attained - o.goal_prob).max() < 1e-6
    # the deterministic expert is not better anywhere under noise
    expert = policy_goal_probability(o, o.expert_actions(o.states), o.noise_prob)
    assert (expert <= o.goal_prob + 1e-9).all()
    assert (expert < o.goal_prob - 1e-3).any()


def test_unknown_state_lookup(small):
    t, o = small
    assert o.lookup(np.array([[0, 0, 0, 0]])).tolist() == [-1]
    with pytest.raises(KeyError):
        o.steps_to_goal(np.array([[0, 0, 0, 0]]))


@given(data=st.data())
@settings(max_examples=60, deadline=None)
def test_action_classes_of_known_and_unknown_states(small, data):
    """A batch of states the oracle holds takes one gather; a batch with others (off the
    map, too fast) gives those NOT_CLASSIFIED and the rest the oracle's classes."""
    t, o = small
    n = data.draw(st.integers(1, 30))
    rows = data.draw(st.lists(st.integers(0, o.n_states - 1), min_size=n, max_size=n))
    states = o.states[rows].copy()
    unknown = data.draw(st.lists(st.booleans(), min_size=n, max_size=n))
    for i in np.flatnonzero(unknown):
        states[i] = data.draw(st.sampled_from([(-1, 0, 0, 0), (0, t.height, 0, 0), (1, 1, 99, 0)]))
    actions = np.array(data.draw(st.lists(st.integers(0, 8), min_size=n, max_size=n)))
    got = o.action_class(states, actions)
    for i in range(n):
        k = int(o.lookup(states[i : i + 1])[0])
        assert got[i] == (NOT_CLASSIFIED if k < 0 else o.classes[k, actions[i]])

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from racelog.model.physics import (
    ACTIONS,
    CRASH,
    GOAL_REACHED,
    NOOP,
    RUNNING,
    Simulator,
    action_index,
    apply_noise,
    line_points,
    step_single,
    visited_cells,
)
from racelog.model.track import load_map, shipped_maps

MAPS = {name: load_map(name) for name in shipped_maps()}
SIMS = {name: Simulator(t) for name, t in MAPS.items()}
SMALL_TABLE_SIMS = {name: Simulator(t, vmax=2) for name, t in MAPS.items()}


def test_action_index_layout():
    for ax in (-1, 0, 1):
        for ay in (-1, 0, 1):
            assert tuple(ACTIONS[action_index(ax, ay)]) == (ax, ay)
    assert tuple(ACTIONS[NOOP]) == (0, 0)


def test_line_points_hand_worked():
    assert line_points(3, 4, 0, 0) == [(3, 4)]
    assert line_points(0, 0, 3, 0) == [(0, 0), (1, 0), (2, 0), (3, 0)]
    # (2, 1): i=1 gives y = round(0.5) = 1 (halves go up)
    assert line_points(0, 0, 2, 1) == [(0, 0), (1, 1), (2, 1)]
    # (-2, -1): i=1 gives y = round(-0.5) = floor(0) = 0, not away from zero
    assert line_points(2, 2, -2, -1) == [(2, 2), (1, 2), (0, 1)]
    # (1, 3): n = 3 points along y; x = round(1/3), round(2/3), 1
    assert line_points(0, 0, 1, 3) == [(0, 0), (0, 1), (1, 2), (1, 3)]
    # (5, -1): y = round(-i/5) -> 0, 0, -1, -1, -1
    assert line_points(0, 1, 5, -1) == [(0, 1), (1, 1), (2, 1), (3, 0), (4, 0), (5, 0)]


def test_half_up_rounding_decides_crash():
    t = MAPS["halves"]  # s..g / .x.. / ....
    m = step_single(t, 0, 0, 1, 0, 1, 1)  # v' = (2, 1): i=1 is (1, 1), a wall
    assert (m.outcome, m.visited) == (CRASH, ((0, 0), (1, 1)))
    m = step_single(t, 2, 2, -1, 0, -1, -1)  # v' = (-2, -1): i=1 is (1, 2), free
    assert (m.outcome, (m.x, m.y, m.vx, m.vy)) == (RUNNING, (0, 1, -2, -1))
    assert m.visited == ((2, 2), (1, 2), (0, 1))


def test_goal_before_wall_on_one_move():
    t = MAPS["goal-before-wall"]  # s...gx
    m = step_single(t, 0, 0, 4, 0, 1, 0)  # v' = (5, 0) passes (4, 0) goal, then (5, 0) wall
    assert m.outcome == GOAL_REACHED and m.reward == 100.0
    assert (m.x, m.y, m.vx, m.vy) == (5, 0, 5, 0)  # next state is p + v' even on goal
    assert m.visited[-1] == (4, 0)
    m = step_single(t, 0, 1, 4, -1, 1, 0)  # v' = (5, -1) climbs to the goal row at i = 3
    assert m.outcome == GOAL_REACHED and m.visited[-1] == (4, 0)


def test_wall_before_goal_on_one_move():
    t = MAPS["wall-before-goal"]  # s.x.g
    m = step_single(t, 0, 0, 3, 0, 1, 0)
    assert m.outcome == CRASH and m.reward == -50.0 and m.visited[-1] == (2, 0)
    assert (m.x, m.y) == (4, 0)


def test_off_map_move_crashes():
    t = MAPS["barto-small"]
    assert t.cell(34, 5) == 0
    m = step_single(t, 34, 5, 0, 0, 1, 0)
    assert m.outcome == CRASH and m.visited == ((34, 5), (35, 5))
    m = step_single(t, 0, 5, 0, 0, -1, 0)
    assert m.outcome == CRASH


def test_zero_velocity_visits_only_start():
    t = MAPS["barto-small"]
    m = step_single(t, 0, 5, 0, 0, 0, 0)
    assert (m.outcome, m.visited, (m.x, m.y)) == (RUNNING, ((0, 5),), (0, 5))


def _batched(sim, states, actions):
    s = np.asarray(states, dtype=np.int64).reshape(-1, 4)
    return sim.step(s, np.asarray(actions, dtype=np.int64))


@st.composite
def map_state_action(draw):
    name = draw(st.sampled_from(sorted(MAPS)))
    t = MAPS[name]
    x = draw(st.integers(0, t.width - 1))
    y = draw(st.integers(0, t.height - 1))
    vx = draw(st.integers(-60, 60))
    vy = draw(st.integers(-60, 60))
    return name, (x, y, vx, vy), draw(st.integers(0, 8))


@given(map_state_action())
def test_batched_equals_single(case):
    name, state, a = case
    t = MAPS[name]
    m = step_single(t, *state, *(int(v) for v in ACTIONS[a]))
    for sim in (SIMS[name], SMALL_TABLE_SIMS[name]):  # table path and general path
        r = _batched(sim, [state], [a])
        got = (int(r.x[0]), int(r.y[0]), int(r.vx[0]), int(r.vy[0]), int(r.outcome[0]))
        assert got == (m.x, m.y, m.vx, m.vy, m.outcome)
        points, _ = visited_cells(t, [state[0]], [state[1]], [m.vx], [m.vy])
        assert [tuple(p) for p in points.tolist()] == list(m.visited)


@given(st.lists(map_state_action(), min_size=1, max_size=8).filter(
    lambda cases: len({name for name, _, _ in cases}) == 1))  # fmt: skip
def test_batched_visited_cells_equal_the_single_moves(cases):
    t = MAPS[cases[0][0]]
    moves = [step_single(t, *s, *(int(v) for v in ACTIONS[a])) for _, s, a in cases]
    x, y = ([s[k] for _, s, _ in cases] for k in (0, 1))
    points, counts = visited_cells(t, x, y, [m.vx for m in moves], [m.vy for m in moves])
    assert counts.tolist() == [len(m.visited) for m in moves]
    assert [tuple(p) for p in points.tolist()] == [p for m in moves for p in m.visited]


@pytest.mark.parametrize("name", ["barto-big", "barto-small", "ring", "halves"])
def test_batched_equals_single_many_random_states(name):
    t, sim = MAPS[name], SIMS[name]
    rng = np.random.default_rng(7)
    n = 5000
    states = np.stack(
        [
            rng.integers(0, t.width, n),
            rng.integers(0, t.height, n),
            rng.integers(-8, 9, n),
            rng.integers(-8, 9, n),
        ],
        axis=1,
    )
    actions = rng.integers(0, 9, n)
    r = _batched(sim, states, actions)
    for i in range(n):
        m = step_single(t, *(int(v) for v in states[i]), *(int(v) for v in ACTIONS[actions[i]]))
        assert (r.x[i], r.y[i], r.vx[i], r.vy[i], r.outcome[i]) == (m.x, m.y, m.vx, m.vy, m.outcome)
    assert set(np.unique(r.outcome)) == {RUNNING, GOAL_REACHED, CRASH} or name == "halves"


def test_rewards_by_outcome():
    sim = SIMS["goal-before-wall"]
    r = _batched(
        sim,
        [(0, 0, 4, 0), (0, 0, 0, 0), (0, 1, 0, 0)],
        [action_index(1, 0), NOOP, action_index(0, 1)],
    )
    assert r.outcome.tolist() == [GOAL_REACHED, RUNNING, CRASH]
    assert r.reward.tolist() == [100.0, 0.0, -50.0]


def test_apply_noise_replaces_with_noop_below_probability():
    actions = np.array([0, 1, 2, 8])
    u = np.array([0.05, 0.1, 0.5, 0.0999])
    assert apply_noise(actions, u, 0.1).tolist() == [NOOP, 1, 2, NOOP]
    assert apply_noise(actions, u, 0.0).tolist() == actions.tolist()


def test_empty_batch():
    r = _batched(SIMS["barto-big"], np.zeros((0, 4)), np.zeros(0))
    assert len(r.outcome) == 0

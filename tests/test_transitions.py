"""The transition-table simulator against the direct one: the same moves, byte for byte."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from racelog.model.oracles import oracle_for, simulator_for
from racelog.model.physics import Simulator, apply_noise
from racelog.model.track import load_map, parse_map, shipped_maps
from racelog.model.transitions import TransitionTable


def _same(a, b) -> None:
    np.testing.assert_array_equal(a.states, b.states)
    np.testing.assert_array_equal(a.outcome, b.outcome)
    assert a.states.dtype == b.states.dtype and a.outcome.dtype == b.outcome.dtype


def _mixed_states(track, table, rng, n: int) -> np.ndarray:
    """Half from the table's states, half anywhere on the map with any velocity up to 12."""
    on = table.states[rng.integers(0, table.n_states, n // 2)]
    off = np.stack(
        [
            rng.integers(0, track.width, n - n // 2),
            rng.integers(0, track.height, n - n // 2),
            rng.integers(-12, 13, n - n // 2),
            rng.integers(-12, 13, n - n // 2),
        ],
        axis=1,
    )
    return np.concatenate([on, off]).astype(np.int64)


@pytest.mark.parametrize("name", shipped_maps())
def test_table_steps_equal_direct_steps_on_every_shipped_map(name):
    """Every state of the closure with every action, then random states on and off the
    table with noisy actions (the applied action is what the simulator sees)."""
    track = load_map(name)
    direct = Simulator(track)
    table = simulator_for(track)
    assert table.table is not None and direct.table is None
    states = np.repeat(table.table.states, 9, axis=0).astype(np.int64)
    actions = np.tile(np.arange(9), table.table.n_states)
    _same(table.step(states, actions), direct.step(states, actions))
    rng = np.random.default_rng(11)
    states = _mixed_states(track, table.table, rng, 20_000)
    actions = apply_noise(rng.integers(0, 9, len(states)), rng.random(len(states)), 0.1)
    _same(table.step(states, actions), direct.step(states, actions))


def test_step_index_follows_the_states():
    """Stepping indices through the table visits the states stepping states does."""
    track = load_map("barto-big")
    table = TransitionTable(oracle_for(track, 5, 0.1))
    sim = Simulator(track)
    rng = np.random.default_rng(3)
    idx = rng.integers(0, table.n_states, 5000)
    states = table.states[idx].astype(np.int64)
    for _ in range(30):
        live = idx >= 0
        if not live.any():
            break
        a = rng.integers(0, 9, int(live.sum()))
        nxt = table.step_index(idx[live], a)
        outcome = table.outcome_of(nxt)
        res = sim.step(states[live], a)
        np.testing.assert_array_equal(outcome, res.outcome)
        running = nxt >= 0
        np.testing.assert_array_equal(running, res.outcome == 0)
        np.testing.assert_array_equal(table.states[nxt[running]], res.states[running])
        new = np.full(len(idx), -1)  # finished cars leave the table
        new[np.flatnonzero(live)] = nxt
        states[np.flatnonzero(live)[running]] = res.states[running]
        idx = new


@st.composite
def random_maps(draw):
    """Small maps of random walls with a start and a goal cell."""
    h, w = draw(st.integers(3, 9)), draw(st.integers(3, 12))
    cells = draw(st.lists(st.sampled_from("..x"), min_size=h * w, max_size=h * w))
    grid = [cells[i * w : (i + 1) * w] for i in range(h)]
    sx, sy = draw(st.integers(0, w - 1)), draw(st.integers(0, h - 1))
    gx, gy = draw(st.integers(0, w - 1)), draw(st.integers(0, h - 1))
    if (sx, sy) == (gx, gy):
        gx = (gx + 1) % w
    grid[sy][sx], grid[gy][gx] = "s", "g"
    return parse_map(f"dim: {h} {w}\n" + "\n".join("".join(r) for r in grid) + "\n", "random")


@settings(max_examples=40, deadline=None)
@given(random_maps(), st.integers(0, 2**32 - 1))
def test_table_steps_equal_direct_steps_on_random_maps(track, seed):
    direct, table = (
        Simulator(track),
        Simulator(track).attach(TransitionTable(oracle_for(track, 3, 0.1))),
    )
    rng = np.random.default_rng(seed)
    states = _mixed_states(track, table.table, rng, 400)
    actions = rng.integers(0, 9, len(states))
    _same(table.step(states, actions), direct.step(states, actions))

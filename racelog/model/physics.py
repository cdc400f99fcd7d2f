"""The Racetrack transition model, exactly as specified, for one car and for many.

State (x, y, vx, vy); action index = 3*(ax+1) + (ay+1) for ax, ay in {-1, 0, 1}.
A move applies v' = v + a and visits the n+1 points
(x + round(i*vx'/n), y + round(i*vy'/n)), i = 0..n, n = max(|vx'|, |vy'|),
round(z) = floor(z + 0.5). The first visited goal cell ends the move as GOAL,
the first wall or off-map point as CRASH; otherwise the car is RUNNING at p + v'.

``step_single`` is the plain reference; ``Simulator.step`` is the batched path
(numpy over all cars at once) that everything fast uses. Both agree exactly.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from racelog.errors import RacelogError
from racelog.model.track import GOAL, WALL, Track

# Outcome codes of a move.
RUNNING, GOAL_REACHED, CRASH = 0, 1, 2
OUTCOMES = ("running", "goal", "crash")

REWARD_GOAL, REWARD_CRASH, REWARD_STEP = 100.0, -50.0, 0.0
REWARDS = np.array([REWARD_STEP, REWARD_GOAL, REWARD_CRASH])  # indexed by outcome
GAMMA = 0.99
MAX_STEPS = 1000
NOISE_PROB = 0.1

# ACTIONS[i] = (ax, ay) with i = 3*(ax+1) + (ay+1).
ACTIONS = np.array([(ax, ay) for ax in (-1, 0, 1) for ay in (-1, 0, 1)], dtype=np.int64)
NOOP = 4  # the action (0, 0)
# The batched simulator's move table grows with the cube of the map's larger side.
MAX_TABLE_BYTES = int(float(os.environ.get("RACELOG_MAX_TABLE_GIB", "2")) * 2**30)
_AX, _AY = ACTIONS[:, 0].copy(), ACTIONS[:, 1].copy()


def action_index(ax: int, ay: int) -> int:
    return 3 * (ax + 1) + (ay + 1)


def round_half_up_div(num: np.ndarray | int, den: np.ndarray | int) -> np.ndarray | int:
    """round(num / den) with halves going up, exactly in integers (den > 0)."""
    return (2 * num + den) // (2 * den)


def line_points(x: int, y: int, vx: int, vy: int) -> list[tuple[int, int]]:
    """The points a move with new velocity (vx, vy) visits from (x, y), in order."""
    n = max(abs(vx), abs(vy))
    if n == 0:
        return [(x, y)]
    return [
        (x + round_half_up_div(i * vx, n), y + round_half_up_div(i * vy, n)) for i in range(n + 1)
    ]


@dataclass(frozen=True)
class Move:
    """Result of one move of one car. (x, y) is always p + v', also on goal or crash."""

    x: int
    y: int
    vx: int
    vy: int
    outcome: int
    visited: tuple[tuple[int, int], ...]  # points visited up to and including the end

    @property
    def reward(self) -> float:
        return float(REWARDS[self.outcome])


def step_single(track: Track, x: int, y: int, vx: int, vy: int, ax: int, ay: int) -> Move:
    """One move of one car: the plain reference implementation of the model."""
    nvx, nvy = vx + ax, vy + ay
    visited = []
    outcome = RUNNING
    for px, py in line_points(x, y, nvx, nvy):
        visited.append((px, py))
        cell = track.cell(px, py)
        if cell == WALL:
            outcome = CRASH
            break
        if cell == GOAL:
            outcome = GOAL_REACHED
            break
    return Move(x + nvx, y + nvy, nvx, nvy, outcome, tuple(visited))


def discounted_return(rewards_at_end: np.ndarray, steps: np.ndarray) -> np.ndarray:
    """Discounted return (GAMMA) of episodes whose only non-zero reward comes at the last step."""
    return rewards_at_end * GAMMA ** (np.asarray(steps) - 1)


def apply_noise(actions: np.ndarray, uniforms: np.ndarray, noise_prob: float) -> np.ndarray:
    """Applied action indices: NOOP where the uniform draw is below noise_prob."""
    return np.where(uniforms < noise_prob, NOOP, actions)


@dataclass
class StepBatch:
    """Result of one batched move: the next states (N, 4) = (p + v', v') and outcome codes."""

    states: np.ndarray
    outcome: np.ndarray

    def __getitem__(self, rows) -> StepBatch:
        """The moves of some cars (a mask, indices or a slice)."""
        return StepBatch(self.states[rows], self.outcome[rows])

    @property
    def x(self) -> np.ndarray:
        return self.states[:, 0]

    @property
    def y(self) -> np.ndarray:
        return self.states[:, 1]

    @property
    def vx(self) -> np.ndarray:
        return self.states[:, 2]

    @property
    def vy(self) -> np.ndarray:
        return self.states[:, 3]

    @property
    def reward(self) -> np.ndarray:
        return REWARDS[self.outcome]


class Simulator:
    """Batched Racetrack moves for one map.

    Precomputes, for every new velocity up to the map's size, the flat offsets of
    the points a move visits, so that a step for N cars is one gather into a
    wall-padded copy of the grid plus a first-hit search. Faster moves (only
    possible from unusual start states) take a general path with clipping.
    """

    def __init__(self, track: Track, vmax: int | None = None):
        self.track = track
        self.vmax = int(vmax if vmax is not None else max(track.height, track.width) + 1)
        v = self.vmax
        self.check_size(track, v)
        self.pad = v
        # Cell code -> outcome of a move that hits it: free/start pass, goal, wall.
        hit = np.zeros(4, dtype=np.int8)
        hit[GOAL], hit[WALL] = GOAL_REACHED, CRASH
        padded = np.full((track.height + 2 * v, track.width + 2 * v), CRASH, dtype=np.int8)
        padded[v:-v, v:-v] = hit[track.grid]
        self.padded_width = padded.shape[1]
        self.cells = padded.ravel()
        self.hits = hit[track.grid]  # unpadded, for the general path
        self.offsets = self._offset_table(v, self.padded_width)

    @staticmethod
    def check_size(track: Track, vmax: int | None = None) -> None:
        """Refuse a map whose move table would not fit this machine (one clear line)."""
        v = vmax if vmax is not None else max(track.height, track.width) + 1
        table = (2 * v + 1) ** 2 * (v + 1) * 8
        if table > MAX_TABLE_BYTES:
            raise RacelogError(
                f"map {track.name} ({track.height} x {track.width}) is too large: its move "
                f"table would take {table / 2**30:.1f} GiB (at most {MAX_TABLE_BYTES / 2**30:.0f} "
                "GiB; set RACELOG_MAX_TABLE_GIB to change)"
            )

    @staticmethod
    def _offset_table(v: int, row: int) -> np.ndarray:
        """offsets[(vy+v)*(2v+1) + (vx+v), i]: flat offset of point i (last point repeated)."""
        vel = np.arange(-v, v + 1)
        vy, vx = np.meshgrid(vel, vel, indexing="ij")
        vx, vy = vx.ravel()[:, None], vy.ravel()[:, None]
        n = np.maximum(np.abs(vx), np.abs(vy))
        i = np.minimum(np.arange(v + 1)[None, :], n)
        nn = np.maximum(n, 1)
        dx = round_half_up_div(i * vx, nn)
        dy = round_half_up_div(i * vy, nn)
        return (dy * row + dx).astype(np.int64)

    table = None  # a TransitionTable (racelog.model.transitions), if attached

    def attach(self, table) -> Simulator:
        """Use a transition table for the states it holds (the same outcomes, one gather)."""
        self.table = table
        return self

    def step(self, states: np.ndarray, actions: np.ndarray) -> StepBatch:
        """Move every car of an (N, 4) state array by its (applied) action index.
        Positions must lie on the map."""
        x, y = states[:, 0], states[:, 1]
        nvx = states[:, 2] + _AX[actions]  # contiguous columns: the outcome search is faster
        nvy = states[:, 3] + _AY[actions]
        if self.table is None:
            outcome = self.outcomes(x, y, nvx, nvy)
        else:
            outcome = self._table_outcomes(states, actions, x, y, nvx, nvy)
        return StepBatch(np.stack([x + nvx, y + nvy, nvx, nvy], axis=1), outcome)

    def _table_outcomes(self, states, actions, x, y, nvx, nvy) -> np.ndarray:
        """Outcomes from the table where it holds the state, computed elsewhere."""
        idx = self.table.index(states)
        if len(idx) and idx.min() >= 0:
            return self.table.outcomes(idx, actions)
        off = idx < 0
        outcome = np.empty(len(idx), dtype=np.int8)
        outcome[~off] = self.table.outcomes(idx[~off], actions[~off])
        outcome[off] = self.outcomes(x[off], y[off], nvx[off], nvy[off])
        return outcome

    def outcomes(
        self, x: np.ndarray, y: np.ndarray, nvx: np.ndarray, nvy: np.ndarray
    ) -> np.ndarray:
        """Outcome codes of moves from (x, y) with new velocities (nvx, nvy)."""
        if len(x) == 0:
            return np.zeros(0, dtype=np.int8)
        speed = int(max(np.abs(nvx).max(), np.abs(nvy).max()))
        if speed > self.vmax:
            return self._outcomes_general(x, y, nvx, nvy, speed)
        v = self.vmax
        vidx = (nvy + v) * (2 * v + 1) + (nvx + v)
        base = (y + self.pad) * self.padded_width + (x + self.pad)
        cells = self.cells[base[:, None] + self.offsets[vidx, : speed + 1]]
        return _first_hit(cells)

    def _outcomes_general(self, x, y, nvx, nvy, speed: int) -> np.ndarray:
        n = np.maximum(np.maximum(np.abs(nvx), np.abs(nvy)), 1)[:, None]
        i = np.minimum(np.arange(speed + 1)[None, :], n)
        px = x[:, None] + round_half_up_div(i * nvx[:, None], n)
        py = y[:, None] + round_half_up_div(i * nvy[:, None], n)
        h, w = self.track.height, self.track.width
        inside = (px >= 0) & (px < w) & (py >= 0) & (py < h)
        cells = np.full(px.shape, CRASH, dtype=np.int8)
        cells[inside] = self.hits[py[inside], px[inside]]
        return _first_hit(cells)


def visited_cells(
    track: Track, x: np.ndarray, y: np.ndarray, nvx: np.ndarray, nvy: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The points each of a batch of moves visits, up to and including the wall or goal
    cell where it ends (``step_single``'s ``visited``, for many moves at once): an (M, 2)
    array of the moves' points back to back, and each move's count."""
    x, y, nvx, nvy = (np.asarray(a, dtype=np.int64) for a in (x, y, nvx, nvy))
    if len(x) == 0:
        return np.zeros((0, 2), dtype=np.int64), np.zeros(0, dtype=np.int64)
    n = np.maximum(np.abs(nvx), np.abs(nvy))
    nn = np.maximum(n, 1)[:, None]
    i = np.arange(int(n.max()) + 1)[None, :]
    px = x[:, None] + round_half_up_div(i * nvx[:, None], nn)
    py = y[:, None] + round_half_up_div(i * nvy[:, None], nn)
    inside = (px >= 0) & (px < track.width) & (py >= 0) & (py < track.height)
    code = np.full(px.shape, WALL, dtype=track.grid.dtype)
    code[inside] = track.grid[py[inside], px[inside]]
    ends = (code == WALL) | (code == GOAL)
    ends[np.arange(len(x)), n] = True  # a running move ends at its last point
    count = np.argmax(ends, axis=1) + 1
    keep = i < count[:, None]
    return np.stack([px[keep], py[keep]], axis=1), count


def _first_hit(cells: np.ndarray) -> np.ndarray:
    """Per row, the code of the first non-zero cell, or RUNNING if none."""
    first = np.argmax(cells != 0, axis=1)
    return cells[np.arange(len(cells)), first]

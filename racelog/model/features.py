"""The paper's 15 state features, computed batched from a per-cell table.

Order and names are fixed (agents and data sets rely on them). Directions use
y pointing down. wall_* is the smallest k >= 1 such that (x + k*dx, y + k*dy)
is a wall or off the map; goal_dx, goal_dy point to a goal cell nearest by
Manhattan distance (ties: the first such goal cell in row-major order).
"""

from __future__ import annotations

import numpy as np

from racelog.model.track import WALL, Track

FEATURE_NAMES = (
    "x", "y", "vx", "vy",
    "wall_n", "wall_ne", "wall_e", "wall_se", "wall_s", "wall_sw", "wall_w", "wall_nw",
    "goal_dx", "goal_dy", "goal_dist",
)  # fmt: skip
N_FEATURES = len(FEATURE_NAMES)
DIRECTIONS = ((0, -1), (1, -1), (1, 0), (1, 1), (0, 1), (-1, 1), (-1, 0), (-1, -1))


def wall_distances(track: Track) -> np.ndarray:
    """(H, W, 8) int array of wall distances of every cell in the 8 directions."""
    h, w = track.height, track.width
    ys, xs = np.mgrid[0:h, 0:w]
    out = np.zeros((h, w, len(DIRECTIONS)), dtype=np.int64)
    for d, (dx, dy) in enumerate(DIRECTIONS):
        dist = np.zeros((h, w), dtype=np.int64)
        for k in range(1, max(h, w) + 2):
            px, py = xs + k * dx, ys + k * dy
            inside = (px >= 0) & (px < w) & (py >= 0) & (py < h)
            blocked = ~inside
            blocked[inside] = track.grid[py[inside], px[inside]] == WALL
            dist[(dist == 0) & blocked] = k
            if (dist > 0).all():
                break
        out[:, :, d] = dist
    return out


def goal_offsets(track: Track) -> np.ndarray:
    """(H, W, 3) int array: goal_dx, goal_dy, goal_dist to a nearest goal cell."""
    h, w = track.height, track.width
    goals = track.goal_cells  # row-major, so argmin's first minimum is the tie-break
    ys, xs = np.mgrid[0:h, 0:w]
    cells = np.stack([xs.ravel(), ys.ravel()], axis=1)
    out = np.zeros((h * w, 3), dtype=np.int64)
    for lo in range(0, len(cells), 4096):
        chunk = cells[lo : lo + 4096]
        diff = goals[None, :, :] - chunk[:, None, :]
        manhattan = np.abs(diff).sum(axis=2)
        best = np.argmin(manhattan, axis=1)
        out[lo : lo + 4096, :2] = diff[np.arange(len(chunk)), best]
        out[lo : lo + 4096, 2] = manhattan[np.arange(len(chunk)), best]
    return out.reshape(h, w, 3)


class FeatureTable:
    """Per-cell features of a map; ``__call__`` gives the 15 features of many states."""

    def __init__(self, track: Track):
        self.track = track
        self.cell = np.concatenate([wall_distances(track), goal_offsets(track)], axis=2).astype(
            np.float32
        )

    def __call__(self, x: np.ndarray, y: np.ndarray, vx: np.ndarray, vy: np.ndarray) -> np.ndarray:
        """(N, 15) float32 features. Off-map positions (after a crash) use the nearest cell."""
        cx = np.minimum(np.maximum(x, 0), self.track.width - 1)  # np.clip costs 5x more
        cy = np.minimum(np.maximum(y, 0), self.track.height - 1)
        out = np.empty((len(x), N_FEATURES), dtype=np.float32)
        out[:, 0], out[:, 1], out[:, 2], out[:, 3] = x, y, vx, vy
        out[:, 4:] = self.cell[cy, cx]
        return out

    def of_states(self, states: np.ndarray) -> np.ndarray:
        """Features of an (N, 4) state array."""
        return self(states[:, 0], states[:, 1], states[:, 2], states[:, 3])

"""Start settings of the paper: where cars start, how fast, and whether the road is wet.

NS = uniform over start cells; RS = uniform over cells that are neither wall nor
goal; ZV = velocity (0, 0); RV = each velocity component uniform in {0..B-1};
D / N = deterministic / noisy. Evaluation settings are named like NS-ZV-D,
training modes like NS-N (zero velocity).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from racelog.errors import RacelogError
from racelog.model.physics import NOISE_PROB
from racelog.model.track import Track

EVAL_SETTINGS = ("NS-ZV-D", "NS-ZV-N", "RS-ZV-D", "RS-ZV-N", "RS-RV-D", "RS-RV-N")
TRAIN_MODES = ("NS-D", "NS-N", "RS-D", "RS-N")
DEFAULT_SPEED_BOUND = 5


class SettingError(RacelogError):
    """An unknown setting or mode name."""


@dataclass(frozen=True)
class Setting:
    """Distribution of initial states plus the noise of the model."""

    random_start: bool
    random_velocity: bool
    noisy: bool
    speed_bound: int = DEFAULT_SPEED_BOUND  # B of RV
    noise_prob: float = NOISE_PROB

    def __post_init__(self) -> None:
        if not 0.0 <= self.noise_prob < 1.0:
            raise SettingError(f"noise must be in [0, 1), got {self.noise_prob}")
        if self.speed_bound < 1:
            raise SettingError(f"speed bound must be at least 1, got {self.speed_bound}")

    @property
    def noise(self) -> float:
        """Probability that the applied acceleration is (0, 0)."""
        return self.noise_prob if self.noisy else 0.0

    @property
    def name(self) -> str:
        return "-".join(
            (
                "RS" if self.random_start else "NS",
                "RV" if self.random_velocity else "ZV",
                "N" if self.noisy else "D",
            )
        )

    def cells(self, track: Track) -> np.ndarray:
        """(k, 2) the cells a car starts on: start cells (NS) or every spawn cell (RS)."""
        return track.spawn_cells if self.random_start else track.start_cells

    def sample(self, track: Track, n: int, rng: np.random.Generator) -> np.ndarray:
        """(n, 4) int64 array of initial states (x, y, vx, vy)."""
        cells = self.cells(track)
        states = np.zeros((n, 4), dtype=np.int64)
        states[:, :2] = cells[rng.integers(0, len(cells), size=n)]
        if self.random_velocity:
            states[:, 2:] = rng.integers(0, self.speed_bound, size=(n, 2))
        return states

    def initial_states(self, track: Track) -> np.ndarray:
        """All initial states the setting can produce, (k, 4)."""
        cells = track.spawn_cells if self.random_start else track.start_cells
        speeds = range(self.speed_bound) if self.random_velocity else range(1)
        vel = np.array([(vx, vy) for vx in speeds for vy in speeds], dtype=np.int64)
        out = np.zeros((len(cells) * len(vel), 4), dtype=np.int64)
        out[:, :2] = np.repeat(cells, len(vel), axis=0)
        out[:, 2:] = np.tile(vel, (len(cells), 1))
        return out


def parse_setting(
    name: str, speed_bound: int = DEFAULT_SPEED_BOUND, noise_prob: float = NOISE_PROB
) -> Setting:
    """Parse an evaluation setting (NS-ZV-D) or a training mode (NS-N, meaning zero velocity)."""
    parts = name.upper().split("-")
    if len(parts) == 2:
        parts = [parts[0], "ZV", parts[1]]
    valid = (
        len(parts) == 3
        and parts[0] in ("NS", "RS")
        and parts[1] in ("ZV", "RV")
        and parts[2] in ("D", "N")
    )
    if not valid:
        raise SettingError(
            f"unknown setting {name!r}: expected one of {', '.join(EVAL_SETTINGS)} "
            f"or a training mode {', '.join(TRAIN_MODES)}"
        )
    return Setting(parts[0] == "RS", parts[1] == "RV", parts[2] == "N", speed_bound, noise_prob)


def check_speed_bound(track: Track, speed_bound: int) -> None:
    """Random-velocity starts faster than the map is wide leave it at once: refused."""
    limit = max(track.width, track.height)
    if not 1 <= speed_bound <= limit:
        raise SettingError(
            f"speed bound must be in [1, {limit}] on map {track.name} "
            f"({track.height} x {track.width}), got {speed_bound}"
        )

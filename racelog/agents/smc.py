"""Statistical model checking: how many episodes estimate a probability to a precision.

As in DSMC (the agent determinises the MDP; the chain it leaves is checked
statistically), a goal or crash probability p of an agent in a setting is estimated by
the rate over n independent episodes. The Okamoto (Chernoff-Hoeffding) bound
P(|rate - p| >= eps) <= 2 exp(-2 n eps^2) makes n = ceil(ln(2 / (1 - kappa)) / (2 eps^2))
episodes enough for the rate to lie within eps of p with probability at least kappa,
whatever p is and whether or not the agent chooses at random.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from racelog.errors import RacelogError

BOUND = "okamoto"


@dataclass(frozen=True)
class Precision:
    """An estimate within ``precision`` of the true probability with probability at
    least ``confidence``, per agent and setting."""

    precision: float
    confidence: float
    per_cell: bool = False  # an estimate per start cell, each over ``episodes``

    def __post_init__(self) -> None:
        if not 0.0 < self.precision < 0.5:
            raise RacelogError(f"--precision must be in (0, 0.5), got {self.precision}")
        if not 0.0 < self.confidence < 1.0:
            raise RacelogError(f"--confidence must be in (0, 1), got {self.confidence}")

    @property
    def episodes(self) -> int:
        """Episodes per agent and setting (the Okamoto bound)."""
        return okamoto_episodes(self.precision, self.confidence)

    def manifest(self) -> dict:
        return {"precision": float(self.precision), "confidence": float(self.confidence),
                "bound": BOUND, "episodes": self.episodes,
                "per_cell": bool(self.per_cell)}  # fmt: skip


def okamoto_episodes(precision: float, confidence: float) -> int:
    """Episodes that estimate a probability within ``precision`` with probability at
    least ``confidence``: ceil(ln(2 / (1 - confidence)) / (2 precision^2))."""
    return math.ceil(math.log(2.0 / (1.0 - confidence)) / (2.0 * precision**2))

"""The paper's rule for a learner's `best` snapshot, shared by racelog's DQN and the
training loops it records (racelog.integrations); no torch, so recording stays light."""

from __future__ import annotations

from collections import deque

import numpy as np


class BestWindow:
    """The rule for `best`: the highest mean discounted return over the last ``size``
    training episodes (a later window replaces the best only if strictly better).

    Ranking windows by the undiscounted return instead chose the same snapshots
    (docs/benchmarks.md).
    """

    def __init__(self, size: int):
        self.size = size
        self.returns: deque[float] = deque(maxlen=size)
        self.best = -np.inf
        self.mean = np.nan  # mean discounted return of the window so far (training curve)

    def add(self, discounted: float) -> bool:
        """One finished episode; True if the window is full and now the best one."""
        self.returns.append(discounted)
        self.mean = float(np.mean(self.returns))
        if len(self.returns) < self.size or self.mean <= self.best:
            return False
        self.best = self.mean
        return True

"""The transition table: every move of every state in the oracle's closure, precomputed.

The oracle already holds, for each of the states reachable from a map's evaluation
starts, the index of the successor of each of the 9 actions (or goal / crash); it was
computed by the direct simulator, so a lookup in it gives the same outcome as the
direct path, without tracing the cells a move crosses. ``Simulator.step`` uses the
table for the cars whose state it holds and the direct computation for the others;
callers that keep state indices (``step_index``) skip even the lookup.
"""

from __future__ import annotations

import numpy as np

from racelog.model.physics import CRASH, GOAL_REACHED, RUNNING
from racelog.model.planning import NEXT_GOAL, Oracle


class TransitionTable:
    """State index x action -> next state index (NEXT_GOAL or NEXT_CRASH, both negative,
    after a terminal move) and outcome code."""

    def __init__(self, oracle: Oracle):
        self.oracle = oracle
        self.next = oracle.next.reshape(-1).astype(np.int32)
        self.outcome = self.outcome_of(self.next)
        self.states = oracle.states
        self.n_states = oracle.n_states

    @property
    def nbytes(self) -> int:
        return self.next.nbytes + self.outcome.nbytes

    def index(self, states: np.ndarray) -> np.ndarray:
        """Indices of (N, 4) states; -1 for states off the table."""
        return self.oracle.lookup(states)

    def outcomes(self, idx: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """Outcome codes of moves from table states (all ``idx`` >= 0)."""
        return self.outcome[idx * 9 + actions]

    def step_index(self, idx: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """Next state indices of moves from table states, one gather: NEXT_GOAL or
        NEXT_CRASH (negative) where the move ends the episode (``outcome_of``)."""
        return self.next[idx * 9 + actions]

    @staticmethod
    def outcome_of(nxt: np.ndarray) -> np.ndarray:
        """Outcome codes of next indices from ``step_index``."""
        return np.where(nxt >= 0, RUNNING, np.where(nxt == NEXT_GOAL, GOAL_REACHED, CRASH)).astype(
            np.int8
        )

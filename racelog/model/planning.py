"""The A* expert and the exact oracle of a map.

``Oracle`` enumerates every state reachable from a set of initial states and
solves the deterministic model exactly (steps to goal, dead states, the class
of every action) and the noisy model by value iteration (maximal probability
of reaching the goal and a policy attaining it). ``AStarExpert`` is the
paper's expert: a Racetrack-tailored A* per state, cached, cross-checked
against the oracle in the tests.

Tie-break shared by both: the expert's action is the lowest-index optimal
action; where no path to the goal exists, the lowest-index secure action,
else NOOP.
"""

from __future__ import annotations

import heapq
from collections import deque
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from racelog.model.physics import (
    ACTIONS,
    CRASH,
    GAMMA,
    GOAL_REACHED,
    NOISE_PROB,
    NOOP,
    RUNNING,
    Simulator,
    step_single,
)
from racelog.model.track import GOAL, WALL, Track

NEXT_GOAL, NEXT_CRASH = -1, -2  # entries of Oracle.next
UNREACHABLE = np.iinfo(np.int64).max // 4  # steps to goal where none is possible
OPTIMAL, SECURE, FATAL = 0, 1, 2
ACTION_CLASSES = ("optimal", "secure", "fatal")
NOT_CLASSIFIED = -1
_ACTION_LIST = [(int(ax), int(ay)) for ax, ay in ACTIONS]


def goal_distance_8(track: Track) -> np.ndarray:
    """(H, W) steps from each non-wall cell to a goal cell through 8-connected non-wall cells.

    A move visits an 8-connected chain of cells, all non-wall before its end, so
    this bounds from below the cells a car must traverse. Walls and cells with
    no such chain hold UNREACHABLE.
    """
    h, w = track.height, track.width
    dist = np.full((h, w), UNREACHABLE, dtype=np.int64)
    queue = deque()
    for x, y in track.goal_cells:
        dist[y, x] = 0
        queue.append((int(x), int(y)))
    while queue:
        x, y = queue.popleft()
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                nx, ny = x + dx, y + dy
                inside = 0 <= nx < w and 0 <= ny < h
                if inside and track.grid[ny, nx] != WALL and dist[ny, nx] == UNREACHABLE:
                    dist[ny, nx] = dist[y, x] + 1
                    queue.append((nx, ny))
    return dist


class StateIndex:
    """Sorted int64 keys of states (x, y, vx, vy) on one map, for batched lookups."""

    def __init__(self, track: Track, vbound: int):
        self.w, self.h = track.width, track.height
        self.vbound = vbound
        self.span = 2 * vbound + 1

    def encode(self, states: np.ndarray) -> np.ndarray:
        x, y, vx, vy = states[:, 0], states[:, 1], states[:, 2], states[:, 3]
        s = self.span
        return ((y * self.w + x) * s + (vy + self.vbound)) * s + (vx + self.vbound)

    def decode(self, keys: np.ndarray) -> np.ndarray:
        s = self.span
        vx = keys % s - self.vbound
        rest = keys // s
        vy = rest % s - self.vbound
        cell = rest // s
        return np.stack([cell % self.w, cell // self.w, vx, vy], axis=1)


@dataclass
class Oracle:
    """Exact solution of a map over the states reachable from ``initial``.

    states[i] = (x, y, vx, vy); next[i, a] = index of the successor state, or
    NEXT_GOAL / NEXT_CRASH; steps[i] = fewest deterministic moves to the goal
    (UNREACHABLE if none); dead[i] = every continuation crashes; classes[i, a]
    in OPTIMAL / SECURE / FATAL; goal_prob[i] = maximal probability of reaching
    the goal under noise; policy[i] = an action attaining it.
    """

    track: Track
    index: StateIndex
    keys: np.ndarray
    states: np.ndarray
    next: np.ndarray
    steps: np.ndarray
    dead: np.ndarray
    classes: np.ndarray
    noise_prob: float
    goal_prob: np.ndarray
    policy: np.ndarray

    @classmethod
    def build(
        cls, track: Track, initial: np.ndarray, noise_prob: float = NOISE_PROB, tol: float = 1e-12
    ) -> Oracle:
        sim = Simulator(track)
        vbound = max(track.width, track.height) + int(np.abs(initial[:, 2:]).max(initial=0)) + 2
        index = StateIndex(track, vbound)
        keys, states = _reachable(sim, index, initial)
        nxt = _transitions(sim, index, keys, states)
        steps = _steps_to_goal(nxt)
        dead = ~_safe_states(nxt)
        classes = _classify(nxt, steps, dead)
        goal_prob, policy = _max_goal_probability(nxt, noise_prob, tol)
        return cls(
            track, index, keys, states, nxt, steps, dead, classes, noise_prob, goal_prob, policy
        )

    @property
    def n_states(self) -> int:
        return len(self.keys)

    def lookup(self, states: np.ndarray) -> np.ndarray:
        """Indices of states (N, 4) in the oracle; -1 for states it does not hold."""
        states = np.asarray(states, dtype=np.int64)
        dense_index, dense = self._dense
        x, y, vx, vy = states[:, 0], states[:, 1], states[:, 2], states[:, 3]
        v = dense_index.vbound
        inside = (
            (x >= 0)
            & (x < self.track.width)
            & (y >= 0)
            & (y < self.track.height)
            & (np.abs(vx) <= v)
            & (np.abs(vy) <= v)
        )
        if inside.all():
            return dense[dense_index.encode(states)]
        out = np.full(len(states), -1, dtype=np.int64)
        out[inside] = dense[dense_index.encode(states[inside])]
        return out

    @cached_property
    def _dense(self) -> tuple[StateIndex, np.ndarray]:
        """A dense key -> index table over the velocity range the states use (fast lookups)."""
        v = int(np.abs(self.states[:, 2:]).max(initial=0))
        index = StateIndex(self.track, v)
        dense = np.full(self.track.width * self.track.height * index.span**2, -1, dtype=np.int64)
        dense[index.encode(self.states)] = np.arange(self.n_states)
        return index, dense

    def _require(self, states: np.ndarray) -> np.ndarray:
        idx = self.lookup(states)
        if (idx < 0).any():
            bad = np.asarray(states)[np.argmax(idx < 0)]
            raise KeyError(f"state {tuple(int(v) for v in bad)} is not among the oracle's states")
        return idx

    def optimal_mask(self, states: np.ndarray) -> np.ndarray:
        """(N, 9) bool: which actions are optimal (fewest steps to goal)."""
        return self.classes[self._require(states)] == OPTIMAL

    def action_class(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """Class codes of (state, action) pairs; NOT_CLASSIFIED for unknown states."""
        idx, actions = self.lookup(states), np.asarray(actions)
        ok = idx >= 0
        if ok.all():
            return self.classes[idx, actions]
        out = np.full(len(idx), NOT_CLASSIFIED, dtype=np.int8)
        out[ok] = self.classes[idx[ok], actions[ok]]
        return out

    def expert_actions(self, states: np.ndarray) -> np.ndarray:
        """The expert's action per state (see module docstring for the tie-break)."""
        cls_ = self.classes[self._require(states)]
        return _preferred_action(cls_)

    def optimal_policy(self, states: np.ndarray) -> np.ndarray:
        """Actions maximising the probability of reaching the goal under noise."""
        return self.policy[self._require(states)]

    def steps_to_goal(self, states: np.ndarray) -> np.ndarray:
        return self.steps[self._require(states)]

    def goal_probability(self, states: np.ndarray) -> np.ndarray:
        return self.goal_prob[self._require(states)]


def _preferred_action(classes: np.ndarray) -> np.ndarray:
    """Lowest-index optimal action, else lowest-index secure, else NOOP."""
    opt = classes == OPTIMAL
    sec = classes == SECURE
    first_opt = np.argmax(opt, axis=1)
    first_sec = np.argmax(sec, axis=1)
    return np.where(opt.any(axis=1), first_opt, np.where(sec.any(axis=1), first_sec, NOOP))


def _expand(sim: Simulator, states: np.ndarray):
    """All 9 successors of each state: (repeated states, actions, StepBatch)."""
    rep = np.repeat(states, 9, axis=0)
    acts = np.tile(np.arange(9), len(states))
    return rep, acts, sim.step(rep, acts)


CHUNK = 1 << 15  # states expanded at once: the simulator's temporaries stay small


def _sorted_unique(keys: np.ndarray) -> np.ndarray:
    """np.unique by sorting (faster here than numpy's hash-based unique)."""
    keys = np.sort(keys)
    return keys[np.concatenate(([True], keys[1:] != keys[:-1]))] if len(keys) else keys


def _running_keys(sim: Simulator, index: StateIndex, states: np.ndarray) -> np.ndarray:
    """Sorted keys of the running successors of ``states`` (expanded in chunks)."""
    out = [np.zeros(0, dtype=np.int64)]
    for i in range(0, len(states), CHUNK):
        _, _, res = _expand(sim, states[i : i + CHUNK])
        out.append(index.encode(res.states[res.outcome == RUNNING]))
    return _sorted_unique(np.concatenate(out))


def _reachable(sim: Simulator, index: StateIndex, initial: np.ndarray):
    keys = _sorted_unique(index.encode(initial))
    frontier = keys
    while len(frontier):
        succ = _running_keys(sim, index, index.decode(frontier))
        held = keys[np.minimum(np.searchsorted(keys, succ), len(keys) - 1)] == succ
        frontier = succ[~held]
        # two sorted runs: the stable sort (timsort) merges them in linear time
        keys = np.sort(np.concatenate((keys, frontier)), kind="stable")
    return keys, index.decode(keys)


def _transitions(sim: Simulator, index: StateIndex, keys: np.ndarray, states: np.ndarray):
    nxt = np.empty((len(states), 9), dtype=np.int64)
    for i in range(0, len(states), CHUNK):
        _, _, res = _expand(sim, states[i : i + CHUNK])
        run = res.outcome == RUNNING
        out = np.where(res.outcome == GOAL_REACHED, NEXT_GOAL, NEXT_CRASH).astype(np.int64)
        out[run] = np.searchsorted(keys, index.encode(res.states[run]))
        nxt[i : i + CHUNK] = out.reshape(-1, 9)
    return nxt


def _sentinel_index(nxt: np.ndarray) -> np.ndarray:
    """(9, n) successor indices into an array extended by [crash value, goal value].

    Actions run along the first axis so that reductions over actions are
    elementwise over contiguous rows (an order of magnitude faster in numpy).
    """
    n = len(nxt)
    return np.ascontiguousarray(np.where(nxt >= 0, nxt, np.where(nxt == NEXT_GOAL, n + 1, n)).T)


def _steps_to_goal(nxt: np.ndarray) -> np.ndarray:
    succ = _sentinel_index(nxt)
    ext = np.full(len(nxt) + 2, UNREACHABLE, dtype=np.int64)
    ext[-1] = 0
    while True:
        new = np.minimum(ext[succ].min(axis=0) + 1, UNREACHABLE)
        if np.array_equal(new, ext[:-2]):
            return new
        ext[:-2] = new


def _safe_states(nxt: np.ndarray) -> np.ndarray:
    """Greatest set of states with an action that reaches the goal or stays in the set."""
    succ = _sentinel_index(nxt)
    ext = np.ones(len(nxt) + 2, dtype=bool)
    ext[-2] = False
    while True:
        new = ext[succ].any(axis=0)
        if np.array_equal(new, ext[:-2]):
            return new
        ext[:-2] = new


def _classify(nxt: np.ndarray, steps: np.ndarray, dead: np.ndarray) -> np.ndarray:
    succ = _sentinel_index(nxt)
    succ = succ.T
    succ_steps = np.append(steps, [UNREACHABLE, 0])[succ]
    succ_dead = np.append(dead, [True, False])[succ]
    optimal = (steps[:, None] < UNREACHABLE) & (succ_steps + 1 == steps[:, None])
    classes = np.full(nxt.shape, SECURE, dtype=np.int8)
    classes[succ_dead] = FATAL
    classes[optimal] = OPTIMAL
    return classes


def _max_goal_probability(nxt: np.ndarray, noise: float, tol: float):
    """Value iteration for the maximal goal probability, and a policy that attains it.

    The noise term (NOOP applied instead) is the same for every chosen action,
    so a backup is (1 - noise) * max_a V[next_a] + noise * V[next_noop]. Among
    probability-maximal actions the policy takes the one with the highest
    discounted goal value, so it never idles in a loop of equal probability.
    """
    n = len(nxt)
    succ = _sentinel_index(nxt)
    noop = succ[NOOP]

    def iterate(ext: np.ndarray, scale: float, succ: np.ndarray) -> np.ndarray:
        for _ in range(100_000):
            new = scale * ((1.0 - noise) * ext[succ].max(axis=0) + noise * ext[noop])
            done = np.abs(new - ext[:n]).max(initial=0.0) < tol
            ext[:n] = new
            if done:
                break
        return ext

    prob = iterate(np.append(np.zeros(n), [0.0, 1.0]), 1.0, succ)
    q = (1.0 - noise) * prob[succ] + noise * prob[noop][None, :]
    allowed = q >= prob[None, :n] - 1e-9
    # Disallowed actions point at the crash sentinel (value 0 <= every value).
    disc = iterate(np.append(np.zeros(n), [0.0, 1.0 / GAMMA]), GAMMA, np.where(allowed, succ, n))
    policy = np.argmax(np.where(allowed, disc[succ], -1.0), axis=0)
    return prob[:n].copy(), policy.astype(np.int64)


class AStarExpert:
    """The paper's expert: A* over the deterministic model, optimal in steps to the goal.

    Heuristic: a move visits an 8-connected chain of non-wall cells and k moves
    from speed s traverse at most k*s + k(k+1)/2 cells, so the least k that
    covers the 8-connected obstacle distance to the goal is admissible. Exact
    costs found along optimal paths are cached and reused as heuristic values.
    """

    def __init__(self, track: Track):
        self.track = track
        self.d8 = goal_distance_8(track).tolist()
        sim = Simulator(track)
        # Plain-Python copies of the simulator's tables: A* runs one state at a time.
        self._cells = sim.cells.tolist()
        self._offsets = sim.offsets.tolist()
        self._row, self._pad, self._vmax = sim.padded_width, sim.pad, sim.vmax
        self.cost: dict[tuple[int, int, int, int], int] = {}  # exact steps to goal
        self.expansions = 0

    def heuristic(self, state: tuple[int, int, int, int]) -> int:
        known = self.cost.get(state)
        if known is not None:
            return known
        x, y, vx, vy = state
        dist = self.d8[y][x]
        if dist >= UNREACHABLE:
            return UNREACHABLE
        speed, k = max(abs(vx), abs(vy)), 1
        while k * speed + k * (k + 1) // 2 < dist:
            k += 1
        return k

    def successors(self, state):
        """(action, outcome, next state) for the 9 actions."""
        x, y, vx, vy = state
        v, cells, span = self._vmax, self._cells, 2 * self._vmax + 1
        base = (y + self._pad) * self._row + x + self._pad
        for a, (ax, ay) in enumerate(_ACTION_LIST):
            nvx, nvy = vx + ax, vy + ay
            n = max(abs(nvx), abs(nvy))
            if n > v:  # beyond the tables: use the reference path
                m = step_single(self.track, x, y, vx, vy, ax, ay)
                yield a, m.outcome, (m.x, m.y, m.vx, m.vy)
                continue
            outcome = RUNNING
            for off in self._offsets[(nvy + v) * span + nvx + v][: n + 1]:
                outcome = cells[base + off]
                if outcome:
                    break
            yield a, outcome, (x + nvx, y + nvy, nvx, nvy)

    def steps_to_goal(self, state: tuple[int, int, int, int]) -> int:
        """Fewest moves to the goal from a running state, UNREACHABLE if none."""
        state = tuple(int(v) for v in state)
        if state in self.cost:
            return self.cost[state]
        if self.track.cell(state[0], state[1]) in (WALL, GOAL):
            raise ValueError(f"state {state} is not a running state")
        g = {state: 0}
        parent: dict = {}
        heap = [(self.heuristic(state), 0, state)]
        best_goal, goal_parent = UNREACHABLE, None
        while heap:
            f, gs, s = heapq.heappop(heap)
            if f >= best_goal:
                break
            if gs > g[s]:
                continue
            self.expansions += 1
            known = self.cost.get(s)
            if known is not None and s != state:
                # exact cost known: finishing through s costs gs + known
                if gs + known < best_goal:
                    best_goal, goal_parent = gs + known, s
                continue
            for _, outcome, t in self.successors(s):
                if outcome == GOAL_REACHED:
                    if gs + 1 < best_goal:
                        best_goal, goal_parent = gs + 1, s
                elif outcome == RUNNING and gs + 1 < g.get(t, UNREACHABLE):
                    h = self.heuristic(t)
                    if h < UNREACHABLE:
                        g[t] = gs + 1
                        parent[t] = s
                        heapq.heappush(heap, (gs + 1 + h, gs + 1, t))
        if goal_parent is None:
            return UNREACHABLE
        # Every state on the found path lies on an optimal path: cache its exact cost.
        node = goal_parent
        while True:
            self.cost.setdefault(node, best_goal - g[node])
            if node == state:
                break
            node = parent[node]
        return self.cost[state]

    def action_costs(self, state) -> list[int]:
        """Steps to goal after each of the 9 actions (goal in one move = 1)."""
        out = []
        for _, outcome, t in self.successors(tuple(int(v) for v in state)):
            if outcome == GOAL_REACHED:
                out.append(1)
            elif outcome == CRASH:
                out.append(UNREACHABLE)
            else:
                c = self.steps_to_goal(t)
                out.append(UNREACHABLE if c >= UNREACHABLE else c + 1)
        return out

    def optimal_actions(self, state) -> list[int]:
        """All optimal action indices of a state (empty if the goal cannot be reached)."""
        costs = self.action_costs(state)
        best = min(costs)
        return [] if best >= UNREACHABLE else [a for a, c in enumerate(costs) if c == best]

    def action(self, state) -> int | None:
        """The lowest-index optimal action, None if the goal cannot be reached."""
        opt = self.optimal_actions(state)
        return opt[0] if opt else None

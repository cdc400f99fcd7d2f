"""The exact oracle of a map over every evaluation start, built once per process and map.

Evaluation (action classes, ``expert``, ``optimal``), data sets, DAgger's labels,
replays and reports all ask for the same oracle; cached by the map's text
(sha256), so jobs in one worker process that load the same map again share it.
"""

from __future__ import annotations

import numpy as np

from racelog.model.limits import check_fits, fits
from racelog.model.physics import NOISE_PROB, Simulator
from racelog.model.planning import Oracle
from racelog.model.settings import (
    DEFAULT_SPEED_BOUND,
    Setting,
    check_speed_bound,
    parse_setting,
)
from racelog.model.track import Track

_ORACLES: dict[tuple[str, int, float], Oracle] = {}
_MAX_CACHED = 8


def oracle_for(track: Track, speed_bound: int, noise_prob: float) -> Oracle:
    """The oracle over every state reachable from all evaluation starts of a map."""
    key = (track.sha256, speed_bound, noise_prob)
    if key not in _ORACLES:
        check_fits(track, speed_bound)  # one line, before a build that cannot fit
        if len(_ORACLES) >= _MAX_CACHED:
            _ORACLES.pop(next(iter(_ORACLES)))
        _ORACLES[key] = _build_oracle(track, speed_bound, noise_prob)
    return _ORACLES[key]


def _build_oracle(track: Track, speed_bound: int, noise_prob: float) -> Oracle:
    setting = Setting(True, True, False, speed_bound, noise_prob)
    initial = np.concatenate(
        [setting.initial_states(track), parse_setting("NS-ZV-D").initial_states(track)]
    )
    return Oracle.build(track, initial, noise_prob=noise_prob)


def map_facts(track: Track, setting_name: str, speed_bound: int, noise_prob: float) -> dict:
    """What the exact oracle says about a map from a setting's initial states."""
    import time

    from racelog.model.planning import UNREACHABLE

    setting = parse_setting(setting_name, speed_bound, noise_prob)
    check_speed_bound(track, speed_bound)
    check_fits(track, speed_bound)
    t0 = time.perf_counter()
    initial = setting.initial_states(track)
    oracle = Oracle.build(track, initial, noise_prob=noise_prob)
    seconds = time.perf_counter() - t0
    steps = oracle.steps_to_goal(initial)
    solvable = steps < UNREACHABLE
    prob = oracle.goal_probability(initial)
    facts = {
        "setting": setting.name,
        "seconds": seconds,
        "reachable_states": oracle.n_states,
        "dead_states": int(oracle.dead.sum()),
        "initial_states": len(initial),
        "solvable_initial_states": int(solvable.sum()),
        "goal_probability_mean": float(prob.mean()),
        "goal_probability_min": float(prob.min()),
        "noise_prob": noise_prob,
    }
    if solvable.any():
        s = steps[solvable]
        facts |= {
            "steps_min": int(s.min()),
            "steps_mean": float(s.mean()),
            "steps_max": int(s.max()),
        }
    return facts


_SIMULATORS: dict[tuple, Simulator] = {}


def simulator_for(
    track: Track, speed_bound: int = DEFAULT_SPEED_BOUND, noise_prob: float = NOISE_PROB
) -> Simulator:
    """A map's simulator with its transition table attached (from ``oracle_for``'s closure:
    every state reachable from the evaluation starts), built once per process. States off
    the table (other speed bounds, odd starts), and maps too big for an oracle, take the
    direct path."""
    from racelog.model.transitions import TransitionTable

    key = (track.sha256, speed_bound, noise_prob)
    if key not in _SIMULATORS:
        if len(_SIMULATORS) >= _MAX_CACHED:
            _SIMULATORS.pop(next(iter(_SIMULATORS)))
        if not fits(track, speed_bound):  # no closure to take moves from: the direct path
            return Simulator(track)
        table = TransitionTable(oracle_for(track, speed_bound, noise_prob))
        _SIMULATORS[key] = Simulator(track).attach(table)
    return _SIMULATORS[key]

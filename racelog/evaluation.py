"""The paper's evaluation protocol, batched over all episodes of a setting, recorded.

For setting k and seed s, episode i starts in the same initial state for every
agent, and at step t meets the same noise draw (common random numbers): the
draws come from generators keyed by (s, k) and (s, k, t), never from the agent.
Every active car steps together through the batched simulator; in
deterministic settings each decision gets its action class from the oracle.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from racelog.errors import RacelogError
from racelog.features import FeatureTable
from racelog.physics import MAX_STEPS, RUNNING, Simulator, apply_noise
from racelog.planning import Oracle
from racelog.recording import discounted_return
from racelog.settings import EVAL_SETTINGS, Setting, parse_setting
from racelog.track import Track

# A policy maps (features (N, 15) float32, states (N, 4) int64, step t) to action indices (N,).
Policy = Callable[[np.ndarray, np.ndarray, int], np.ndarray]


@dataclass
class Agent:
    name: str
    policy: Policy


_ORACLES: dict[tuple[str, int, float], Oracle] = {}


def oracle_for(track: Track, speed_bound: int, noise_prob: float) -> Oracle:
    """The oracle over every state reachable from all evaluation starts of a map.

    Cached by the map's text (sha256), so jobs in one worker process that load the
    same map again share it.
    """
    key = (track.sha256, speed_bound, noise_prob)
    if key not in _ORACLES:
        if len(_ORACLES) >= 8:
            _ORACLES.pop(next(iter(_ORACLES)))
        _ORACLES[key] = _build_oracle(track, speed_bound, noise_prob)
    return _ORACLES[key]


def _build_oracle(track: Track, speed_bound: int, noise_prob: float) -> Oracle:
    setting = Setting(True, True, False, speed_bound, noise_prob)
    initial = np.concatenate(
        [setting.initial_states(track), parse_setting("NS-ZV-D").initial_states(track)]
    )
    return Oracle.build(track, initial, noise_prob=noise_prob)


def builtin_agent(name: str, track: Track, speed_bound: int, noise_prob: float, seed: int) -> Agent:
    """`random`, `expert` (the A* expert's choice, via the exact oracle) or `optimal`."""
    if name == "random":
        rng = np.random.default_rng([seed, 7919])
        return Agent("random", lambda f, s, t: rng.integers(0, 9, len(s)))
    if name == "expert":
        oracle = oracle_for(track, speed_bound, noise_prob)
        return Agent("expert", lambda f, s, t: oracle.expert_actions(s))
    if name == "optimal":
        oracle = oracle_for(track, speed_bound, noise_prob)
        return Agent("optimal", lambda f, s, t: oracle.optimal_policy(s))
    raise RacelogError(
        f"unknown agent {name!r}: use random, expert, optimal, RUN_ID:NAME or a path"
    )


@dataclass
class EvalConfig:
    settings: Sequence[str] = EVAL_SETTINGS
    episodes: int = 10_000
    seed: int = 0
    max_steps: int = MAX_STEPS
    speed_bound: int = 5
    noise_prob: float = 0.1


def initial_states(track: Track, setting: Setting, k: int, n: int, seed: int) -> np.ndarray:
    """Initial states of setting number k: the same for every agent under one seed."""
    return setting.sample(track, n, np.random.default_rng([seed, k]))


def noise_draws(k: int, t: int, n: int, seed: int) -> np.ndarray:
    """Uniforms deciding noise at step t of setting number k, one per episode."""
    return np.random.default_rng([seed, k, t + 1]).random(n)


@dataclass
class Rollout:
    """Episode columns of a batch of episodes, and (if asked) every state they visited."""

    episodes: dict[str, np.ndarray]
    visited: np.ndarray | None = None


def rollout(
    sim: Simulator,
    features: FeatureTable,
    policy: Policy,
    start: np.ndarray,
    max_steps: int,
    noise: Callable[[int], np.ndarray] | None = None,
    noise_prob: float = 0.0,
    oracle: Oracle | None = None,
    recorder=None,
    tag: tuple[str, str, str] = ("eval", "agent", "setting"),
    episode_ids: np.ndarray | None = None,
    keep_states: bool = False,
) -> Rollout:
    """Run one episode per start state, all cars together, until each ends or max_steps.

    ``noise(t)`` gives the uniforms of step t for all episodes (None: deterministic);
    ``oracle`` adds action classes to the recorded steps; ``tag`` is (phase, agent,
    setting) of the recorded rows; ``episode_ids`` number them (default 0..n-1).
    """
    n = len(start)
    ids = np.arange(n) if episode_ids is None else episode_ids
    state, active = start.copy(), np.arange(n)
    outcome = np.zeros(n, dtype=np.int8)  # 0 = timeout unless a move ends the episode
    steps = np.zeros(n, dtype=np.int32)
    reward_end = np.zeros(n)
    visited = []
    for t in range(max_steps):
        if len(active) == 0:
            break
        s = state[active]
        if keep_states:
            visited.append(s)
        actions = np.asarray(policy(features.of_states(s), s, t), dtype=np.int64)
        applied = actions if noise is None else apply_noise(actions, noise(t)[active], noise_prob)
        res = sim.step(s[:, 0], s[:, 1], s[:, 2], s[:, 3], applied)
        if recorder is not None:
            cls = None if oracle is None else oracle.action_class(s, actions)
            recorder.moves(*tag, ids[active], t, s, actions, applied, res, cls)
        state[active] = np.stack([res.x, res.y, res.vx, res.vy], axis=1)
        steps[active] = t + 1
        done = res.outcome != RUNNING
        outcome[active[done]] = res.outcome[done]
        reward_end[active[done]] = res.reward[done]
        active = active[~done]
    episodes = {
        "episode": ids,
        "start_x": start[:, 0],
        "start_y": start[:, 1],
        "start_vx": start[:, 2],
        "start_vy": start[:, 3],
        "outcome": outcome,
        "steps": steps,
        "total_reward": reward_end,
        "discounted_return": discounted_return(reward_end, steps),
    }
    if recorder is not None:
        recorder.episodes(*tag, **episodes)
    return Rollout(episodes, np.concatenate(visited) if keep_states and visited else None)


def run_setting(
    track: Track,
    agent: Agent,
    setting: Setting,
    k: int,
    cfg: EvalConfig,
    recorder=None,
    sim: Simulator | None = None,
    features: FeatureTable | None = None,
    phase: str = "eval",
) -> dict[str, np.ndarray]:
    """Evaluate one agent on one setting; returns the episode columns (also recorded)."""
    oracle = None if setting.noisy else oracle_for(track, cfg.speed_bound, cfg.noise_prob)
    n = cfg.episodes
    return rollout(
        sim or Simulator(track),
        features or FeatureTable(track),
        agent.policy,
        initial_states(track, setting, k, n, cfg.seed),
        cfg.max_steps,
        noise=(lambda t: noise_draws(k, t, n, cfg.seed)) if setting.noisy else None,
        noise_prob=setting.noise,
        oracle=oracle,
        recorder=recorder,
        tag=(phase, agent.name, setting.name),
    ).episodes


def evaluate(
    track: Track, agents: Sequence[Agent], cfg: EvalConfig, recorder=None, progress=None
) -> dict[tuple[str, str], dict[str, np.ndarray]]:
    """Every agent on every setting; results keyed by (agent, setting)."""
    sim, features = Simulator(track), FeatureTable(track)
    out = {}
    for name in cfg.settings:
        setting = parse_setting(name, cfg.speed_bound, cfg.noise_prob)
        for agent in agents:
            out[agent.name, setting.name] = run_setting(
                track,
                agent,
                setting,
                EVAL_SETTINGS.index(setting.name),
                cfg,
                recorder,
                sim,
                features,
            )
            if progress is not None:
                progress(1)
    return out

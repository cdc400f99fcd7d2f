"""The paper's evaluation protocol, batched over all episodes of a setting, recorded.

For setting k and seed s, episode i starts in the same initial state for every
agent, and at step t meets the same noise draw (common random numbers): the
draws come from generators keyed by (s, k) and (s, k, t), never from the agent.
Every active car steps together through the batched simulator; in
deterministic settings each decision gets its action class from the oracle.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from racelog.agents.policy import Agent
from racelog.agents.rollout import rollout
from racelog.configs import CAR_BYTES, fits_in_memory, in_range, setting
from racelog.model.features import FeatureTable
from racelog.model.limits import fits
from racelog.model.oracles import oracle_for, simulator_for
from racelog.model.physics import MAX_STEPS, NOISE_PROB, Simulator
from racelog.model.settings import DEFAULT_SPEED_BOUND, EVAL_SETTINGS, Setting, parse_setting
from racelog.model.track import Track

GOAL = 1  # episode outcome code of a goal
VALIDATION_SEED_OFFSET = 1_000_003  # snapshots and study candidates are picked on seed + this


@dataclass
class EvalConfig:
    settings: Sequence[str] = EVAL_SETTINGS
    episodes: int = 10_000
    seed: int = 0
    max_steps: int = MAX_STEPS
    speed_bound: int = DEFAULT_SPEED_BOUND
    noise_prob: float = NOISE_PROB
    exact: bool = False  # also evaluate each deterministic agent exactly (agents.exact)
    per_cell: bool = False  # ``episodes`` from every start cell of a setting, not in all

    def validation(self, episodes: int) -> EvalConfig:
        """The same protocol on the validation seed, with ``episodes`` per setting."""
        return replace(
            self, episodes=episodes, seed=self.seed + VALIDATION_SEED_OFFSET, exact=False
        )


@dataclass
class EvalOptions:
    """What a run's evaluation covers (the settable part of the protocol)."""

    episodes: int = setting(10_000, "evaluation episodes per setting (training runs: 0 = none)")
    settings: tuple[str, ...] = setting(EVAL_SETTINGS, "evaluation settings")
    max_steps: int = setting(MAX_STEPS, "step limit of an evaluation episode")
    validation_episodes: int = setting(
        1000, "episodes per setting that score each snapshot on the validation seed"
    )
    exact: bool = setting(
        True,
        "also evaluate every deterministic agent exactly on the map's Markov chain "
        "(table exact, query exact_success)",
    )

    def check(self) -> None:
        """One clear error for a value outside its range."""
        in_range(self, "episodes", 0)
        in_range(self, "max_steps", 1)
        in_range(self, "validation_episodes", 1)
        fits_in_memory("episodes", self.episodes, CAR_BYTES, "the episodes of a setting")
        fits_in_memory(
            "validation_episodes", self.validation_episodes, CAR_BYTES, "the episodes of a setting"
        )


def initial_states(
    track: Track, setting: Setting, k: int, n: int, seed: int, per_cell: bool = False
) -> np.ndarray:
    """Initial states of setting number k: the same for every agent under one seed
    (``per_cell``: n from each of the setting's start cells, cell after cell)."""
    rng = np.random.default_rng([seed, k])
    if not per_cell:
        return setting.sample(track, n, rng)
    cells = setting.cells(track)
    states = np.zeros((len(cells) * n, 4), dtype=np.int64)
    states[:, :2] = np.repeat(cells, n, axis=0)
    if setting.random_velocity:
        states[:, 2:] = rng.integers(0, setting.speed_bound, size=(len(states), 2))
    return states


def noise_draws(k: int, t: int, n: int, seed: int) -> np.ndarray:
    """Uniforms deciding noise at step t of setting number k, one per episode."""
    return np.random.default_rng([seed, k, t + 1]).random(n)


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
    # action classes where the oracle fits (a map too big for it records none)
    classify = not setting.noisy and fits(track, cfg.speed_bound)
    oracle = oracle_for(track, cfg.speed_bound, cfg.noise_prob) if classify else None
    n = cfg.episodes * (len(setting.cells(track)) if cfg.per_cell else 1)
    return rollout(
        sim or simulator_for(track, cfg.speed_bound, cfg.noise_prob),
        features or FeatureTable(track),
        agent.policy,
        initial_states(track, setting, k, cfg.episodes, cfg.seed, cfg.per_cell),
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
    sim = simulator_for(track, cfg.speed_bound, cfg.noise_prob)
    features = FeatureTable(track)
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


def mean_goal_rate(results: dict[tuple[str, str], dict[str, np.ndarray]]) -> float:
    """The mean over settings of the goal rate: how snapshots and candidates are ranked."""
    return float(np.mean([np.mean(r["outcome"] == GOAL) for r in results.values()]))


def goal_rates(results: dict[tuple[str, str], dict[str, np.ndarray]]) -> dict[str, float]:
    """Setting -> goal rate of one agent's results."""
    return {s: float(np.mean(r["outcome"] == GOAL)) for (_, s), r in results.items()}


@dataclass
class Selection:
    """Snapshots scored on the validation seed: the pick and every score."""

    best: str
    scores: dict[str, float]  # snapshot -> mean goal rate over the settings
    per_setting: dict[str, dict[str, float]]  # snapshot -> setting -> goal rate


def pick_best(track: Track, agents: Sequence[Agent], cfg: EvalConfig) -> Selection:
    """The agent with the highest mean goal rate under ``cfg`` (ties: the later name), with
    every agent's mean and per-setting goal rates; a lone agent is picked unevaluated
    (score NaN, no per-setting rates)."""
    if len(agents) == 1:
        return Selection(agents[0].name, {agents[0].name: float("nan")}, {})
    per_setting = {a.name: goal_rates(evaluate(track, [a], cfg)) for a in agents}
    scores = {a: float(np.mean(list(r.values()))) for a, r in per_setting.items()}
    return Selection(max(scores, key=lambda k: (scores[k], k)), scores, per_setting)

"""Gymnasium environments: one car (``RacetrackEnv``) and many at once (``RacetrackVectorEnv``).

Observations are the paper's 15 features (racelog.model.features), actions the 9
accelerations. Rewards +100 goal, -50 crash, 0 otherwise; an episode
terminates on goal or crash and is truncated after ``max_steps`` moves.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from racelog.model.features import N_FEATURES, FeatureTable
from racelog.model.physics import (
    ACTIONS,
    MAX_STEPS,
    NOISE_PROB,
    OUTCOMES,
    RUNNING,
    Simulator,
    apply_noise,
    step_single,
)
from racelog.model.settings import DEFAULT_SPEED_BOUND, parse_setting
from racelog.model.track import Track, load_map

ENV_ID = "racelog/Racetrack-v0"
_BOUND = 1e6


def _observation_space() -> spaces.Box:
    return spaces.Box(-_BOUND, _BOUND, shape=(N_FEATURES,), dtype=np.float32)


def _load(track: Track | str) -> Track:
    return track if isinstance(track, Track) else load_map(track)


class RacetrackEnv(gym.Env):
    """One car on a Racetrack map.

    ``setting`` is an evaluation setting (NS-ZV-N) or training mode (NS-N).
    ``reset(options={"state": (x, y, vx, vy)})`` starts from a given state.
    ``info`` carries the state, the outcome and the applied action.
    """

    metadata = {"render_modes": ["ansi"]}

    def __init__(
        self,
        track: Track | str = "barto-big",
        setting: str = "NS-ZV-N",
        noise_prob: float = NOISE_PROB,
        speed_bound: int = DEFAULT_SPEED_BOUND,
        max_steps: int = MAX_STEPS,
        render_mode: str | None = None,
    ):
        self.track = _load(track)
        self.setting = parse_setting(setting, speed_bound, noise_prob)
        self.max_steps = max_steps
        self.render_mode = render_mode
        self.features = FeatureTable(self.track)
        self.observation_space = _observation_space()
        self.action_space = spaces.Discrete(len(ACTIONS))
        self.state = (0, 0, 0, 0)
        self.steps = 0

    def _obs(self) -> np.ndarray:
        return self.features.of_states(np.array([self.state], dtype=np.int64))[0]

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        if options and "state" in options:
            self.state = tuple(int(v) for v in options["state"])
        else:
            self.state = tuple(
                int(v) for v in self.setting.sample(self.track, 1, self.np_random)[0]
            )
        self.steps = 0
        return self._obs(), {"state": self.state}

    def step(self, action):
        action = int(action)
        applied = action
        if self.setting.noise > 0 and self.np_random.random() < self.setting.noise:
            applied = 4
        ax, ay = (int(v) for v in ACTIONS[applied])
        move = step_single(self.track, *self.state, ax, ay)
        self.state = (move.x, move.y, move.vx, move.vy)
        self.steps += 1
        terminated = move.outcome != RUNNING
        truncated = not terminated and self.steps >= self.max_steps
        info = {"state": self.state, "outcome": OUTCOMES[move.outcome], "applied_action": applied}
        return self._obs(), move.reward, terminated, truncated, info

    def render(self):
        if self.render_mode != "ansi":
            return None
        rows = [list(line) for line in self.track.render().splitlines()]
        x, y = self.state[0], self.state[1]
        if 0 <= x < self.track.width and 0 <= y < self.track.height:
            rows[y][x] = "@"
        return "\n".join("".join(r) for r in rows)


class RacetrackVectorEnv(VectorEnv):
    """``num_envs`` cars stepped together by the batched simulator.

    Same-step autoreset: a car that finishes is reset at once; the returned
    observation is the new episode's first, ``infos["final_obs"]`` holds the
    last observation of the finished one and ``infos["next_state"]`` every car's state
    after its move (before the reset).
    """

    metadata = {"render_modes": [], "autoreset_mode": AutoresetMode.SAME_STEP}

    def __init__(
        self,
        num_envs: int = 16,
        track: Track | str = "barto-big",
        setting: str = "NS-ZV-N",
        noise_prob: float = NOISE_PROB,
        speed_bound: int = DEFAULT_SPEED_BOUND,
        max_steps: int = MAX_STEPS,
    ):
        self.track = _load(track)
        self.setting = parse_setting(setting, speed_bound, noise_prob)
        self.max_steps = max_steps
        self.num_envs = num_envs
        self.sim = Simulator(self.track)
        self.features = FeatureTable(self.track)
        self.single_observation_space = _observation_space()
        self.single_action_space = spaces.Discrete(len(ACTIONS))
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.states = np.zeros((num_envs, 4), dtype=np.int64)
        self.steps = np.zeros(num_envs, dtype=np.int64)
        self._np_random = np.random.default_rng()

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        if seed is not None:
            self._np_random = np.random.default_rng(seed)
        self.states = self.setting.sample(self.track, self.num_envs, self._np_random)
        self.steps[:] = 0
        return self.features.of_states(self.states), {}

    def step(self, actions):
        actions = np.asarray(actions, dtype=np.int64)
        applied = apply_noise(actions, self._np_random.random(self.num_envs), self.setting.noise)
        s = self.states
        res = self.sim.step(s, applied)
        self.states = res.states
        self.steps += 1
        terminated = res.outcome != RUNNING
        truncated = ~terminated & (self.steps >= self.max_steps)
        obs = self.features.of_states(self.states)
        infos: dict[str, Any] = {
            "outcome": res.outcome,
            "applied_action": applied,
            "next_state": res.states.copy(),  # before a finished car is reset
        }
        done = terminated | truncated
        if done.any():
            infos["final_obs"] = obs.copy()
            infos["_final_obs"] = done
            fresh = self.setting.sample(self.track, int(done.sum()), self._np_random)
            self.states[done] = fresh
            self.steps[done] = 0
            obs[done] = self.features.of_states(fresh)
        return obs, res.reward.astype(np.float64), terminated, truncated, infos


def register() -> None:
    """Register the gymnasium ids (idempotent)."""
    if ENV_ID not in gym.registry:
        gym.register(
            id=ENV_ID,
            entry_point="racelog.model.env:RacetrackEnv",
            vector_entry_point="racelog.model.env:RacetrackVectorEnv",
        )


register()

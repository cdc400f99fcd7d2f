"""Any training loop recorded: gymnasium wrappers that stream every episode and step of
whatever drives racelog's environments into a racelog run.

``RecordEpisodes(env, root=..., name=...)`` wraps a ``RacetrackEnv`` (or, given a
``RacetrackVectorEnv``, returns a ``RecordVectorEpisodes``). Every move becomes a row of
``steps`` and every finished episode a row of ``episodes``, with ``phase = 'train'``, the
same schema, Parquet parts and MCAP file as racelog's own learners; ``log_metric`` adds
the learner's own curves to ``metrics``. The run ends like racelog's own: ``close()`` (or
leaving ``with``) finishes it, Ctrl-C inside ``with`` interrupts it, an exception fails
it; a killed process leaves the run as a SIGKILL leaves any racelog run. Given
``recorder=``, the wrapper records into that run and leaves its ending to its owner.

The paper's rule for `best` (the highest mean discounted return over the last 100
training episodes) is kept over the recorded episodes: ``best_episode`` says when it
last improved, which the SB3 callback (racelog.integrations.sb3) uses to keep `best`.
"""

from __future__ import annotations

import atexit
import os
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import VectorEnv, VectorWrapper

from racelog.errors import RacelogError
from racelog.learners.best import BestWindow
from racelog.model.env import RacetrackEnv, RacetrackVectorEnv
from racelog.model.physics import OUTCOMES, RUNNING, discounted_return
from racelog.progress import progress_bar
from racelog.store.recorder import Recorder

FLUSH_ROWS = 4096  # step rows held here before they go to the recorder


class EpisodeBook:
    """The episodes of ``n`` cars driven by any loop, into a Recorder: step rows as the
    cars move, an episode row as each ends, and the best window over them."""

    def __init__(self, rec: Recorder, agent: str, setting: str, n: int, best_window: int = 100):
        self.rec, self.agent, self.setting = rec, agent, setting
        self.episode = np.full(n, -1, dtype=np.int64)  # each slot's episode (-1: none)
        self.steps = np.zeros(n, dtype=np.int64)
        self.starts = np.zeros((n, 4), dtype=np.int64)
        self.launched = 0  # episodes begun
        self.done = 0  # episodes ended
        self.goals = 0
        self.window = BestWindow(best_window)
        self.best_episode = -1  # episodes done when the window was last the best
        self._moves: list[dict[str, np.ndarray]] = []
        self._held = 0
        self.bar = None  # a progress bar of the episodes ended, if any

    def begin(self, slots: np.ndarray, states: np.ndarray) -> None:
        """New episodes in ``slots`` from ``states``."""
        self.episode[slots] = self.launched + np.arange(len(slots))
        self.launched += len(slots)
        self.starts[slots] = states
        self.steps[slots] = 0

    def move(self, states, actions, applied, nxt, reward, outcome) -> None:
        """Every slot moved once: from ``states`` by ``actions`` (``applied`` after
        noise) to ``nxt`` with ``reward`` and move ``outcome`` codes."""
        self._moves.append(
            {
                "episode": self.episode.copy(),
                "step": self.steps.copy(),
                "x": states[:, 0],
                "y": states[:, 1],
                "vx": states[:, 2],
                "vy": states[:, 3],
                "action": np.asarray(actions),
                "applied_action": np.asarray(applied),
                "next_x": nxt[:, 0],
                "next_y": nxt[:, 1],
                "next_vx": nxt[:, 2],
                "next_vy": nxt[:, 3],
                "reward": np.asarray(reward),
                "outcome": np.asarray(outcome),
            }
        )
        self.steps += 1
        self._held += len(states)
        if self._held >= FLUSH_ROWS:
            self.flush()

    def flush(self) -> None:
        """The step rows held here, to the recorder."""
        if self._moves:
            columns = {k: np.concatenate([m[k] for m in self._moves]) for k in self._moves[0]}
            self.rec.steps("train", self.agent, self.setting, **columns)
        self._moves, self._held = [], 0

    def end(self, slots: np.ndarray, outcome: np.ndarray, reward_end: np.ndarray) -> None:
        """The episodes in ``slots`` ended (``outcome``: the last move's code, 0 for a
        timeout); slots without a move are left out."""
        moved = self.steps[slots] > 0
        slots, outcome, reward_end = slots[moved], outcome[moved], reward_end[moved]
        if not len(slots):
            return
        self.flush()  # an episode row never goes before its steps
        steps = self.steps[slots]
        disc = discounted_return(reward_end, steps)
        starts = self.starts[slots]
        self.rec.episodes(
            "train",
            self.agent,
            self.setting,
            episode=self.episode[slots],
            start_x=starts[:, 0],
            start_y=starts[:, 1],
            start_vx=starts[:, 2],
            start_vy=starts[:, 3],
            outcome=outcome,
            steps=steps,
            total_reward=reward_end,
            discounted_return=disc,
        )
        means = []
        for g in disc:  # in slot order, as if sequential
            self.done += 1
            if self.window.add(float(g)):
                self.best_episode = self.done
            means.append(self.window.mean)
        self.goals += int(np.count_nonzero(outcome == 1))
        if self.bar is not None:
            self.bar.set_postfix(goals=self.goals, ret100=f"{self.window.mean:.1f}", refresh=False)
            self.bar.update(len(disc))
        index = np.arange(self.done - len(disc) + 1, self.done + 1)
        self.rec.metrics(self.agent, index, mean_return_100=np.array(means))
        self.episode[slots] = -1


def _open_run(env, root, name, kind, tags, config, seed, num_envs) -> Recorder:
    track, setting = env.track, env.setting
    described = {
        "env": {
            "map": track.name,
            "setting": setting.name,
            "noise": setting.noise_prob,
            "speed_bound": setting.speed_bound,
            "max_steps": env.max_steps,
            "num_envs": num_envs,
        },
        **(config or {}),
    }
    return Recorder(root, kind, described, seed, track, name=name, tags=tags)


class _Recording:
    """What both wrappers share: the run, its book, ``log_metric`` and the ending."""

    rec: Recorder
    book: EpisodeBook

    def _start(
        self, env, root, name, kind, agent, tags, config, seed, n, recorder, progress
    ) -> None:
        self.owned = recorder is None  # a run of its own, or one its caller records and ends
        self.rec = (
            _open_run(env, root, name, kind, tags, config, seed, n) if self.owned else recorder
        )
        self.book = EpisodeBook(self.rec, agent, env.setting.name, n)
        if self.owned and progress:  # a caller's own recorder has its own progress
            self.book.bar = progress_bar(None, f"record {self.rec.run_id}", "ep")
        self._finished = False
        if self.owned:
            atexit.register(self._at_exit)

    @property
    def run_id(self) -> str:
        return self.rec.run_id

    @property
    def path(self) -> os.PathLike:
        return self.rec.path

    def log_metric(self, name: str, value, index=None) -> None:
        """A learner's own curve: ``value`` at ``index`` (default: episodes done)."""
        self.rec.metrics(
            self.book.agent, self.book.done if index is None else index, **{name: value}
        )

    def finish(self, status: str = "finished", error: str | None = None) -> None:
        """End the run (``finished``, ``interrupted`` or ``failed``); the episodes in
        flight are left out (their steps are kept)."""
        if self._finished:
            return
        self._finished = True
        self.book.flush()
        if self.book.bar is not None:
            self.book.bar.close()
        if self.owned:
            atexit.unregister(self._at_exit)
            self.rec.close(status, error)

    def _at_exit(self) -> None:
        from racelog.store.nopandas import hide_pandas

        # pyarrow imports pandas at its first array conversion, which fails at exit (no
        # new threads then); the run's rows never need pandas
        hide_pandas()
        self.finish("interrupted", "the process ended before the run was closed")

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.finish()
        elif issubclass(exc_type, KeyboardInterrupt):
            self.finish("interrupted")
        else:
            self.finish("failed", f"{exc_type.__name__}: {exc}")
        self.close()


class RecordEpisodes(_Recording, gym.Wrapper):
    """Record every episode of a ``RacetrackEnv`` into a racelog run (see the module).
    Given a ``RacetrackVectorEnv``, a ``RecordVectorEpisodes`` is made instead."""

    def __new__(cls, env, *args, **kwargs):
        if isinstance(env, VectorEnv):
            return RecordVectorEpisodes(env, *args, **kwargs)
        return super().__new__(cls)

    def __init__(
        self,
        env: gym.Env,
        root: str | os.PathLike = "recordings",
        name: str | None = None,
        *,
        kind: str = "gym",
        agent: str = "agent",
        tags: dict[str, str] | None = None,
        config: dict[str, Any] | None = None,
        seed: int | None = None,
        recorder: Recorder | None = None,
        progress: bool = True,
    ):
        if not isinstance(env.unwrapped, RacetrackEnv):
            raise RacelogError(
                f"RecordEpisodes records racelog's environments, not {type(env.unwrapped).__name__}"
            )
        gym.Wrapper.__init__(self, env)
        self._start(
            env.unwrapped, root, name, kind, agent, tags, config, seed, 1, recorder, progress
        )
        self._slot = np.zeros(1, dtype=np.int64)

    def reset(self, **kwargs):
        if self.book.episode[0] >= 0:  # reset before the episode ended: a timeout
            self.book.end(self._slot, np.zeros(1, np.int64), np.zeros(1))
        obs, info = self.env.reset(**kwargs)
        self.book.begin(self._slot, np.array([self.env.unwrapped.state]))
        return obs, info

    def step(self, action):
        state = np.array([self.env.unwrapped.state])
        obs, reward, terminated, truncated, info = self.env.step(action)
        code = OUTCOMES.index(info["outcome"])
        nxt = np.array([info["state"]])
        self.book.move(state, [int(action)], [info["applied_action"]], nxt, [reward], [code])
        if terminated or truncated:
            self.book.end(self._slot, np.array([code]), np.array([reward if terminated else 0.0]))
        return obs, reward, terminated, truncated, info

    def close(self) -> None:
        self.finish()
        super().close()

    def __enter__(self) -> RecordEpisodes:
        return self


class RecordVectorEpisodes(_Recording, VectorWrapper):
    """Record every episode of a ``RacetrackVectorEnv`` (same-step autoreset) into a
    racelog run, all cars' moves in one batch a step."""

    def __init__(
        self,
        env: VectorEnv,
        root: str | os.PathLike = "recordings",
        name: str | None = None,
        *,
        kind: str = "gym",
        agent: str = "agent",
        tags: dict[str, str] | None = None,
        config: dict[str, Any] | None = None,
        seed: int | None = None,
        recorder: Recorder | None = None,
        progress: bool = True,
    ):
        if not isinstance(env.unwrapped, RacetrackVectorEnv):
            raise RacelogError(
                "RecordVectorEpisodes records racelog's RacetrackVectorEnv, not "
                f"{type(env.unwrapped).__name__}"
            )
        VectorWrapper.__init__(self, env)
        self._start(
            env.unwrapped, root, name, kind, agent, tags, config, seed, env.num_envs, recorder,
            progress,
        )  # fmt: skip
        self._all = np.arange(env.num_envs)

    def reset(self, **kwargs):
        live = self._all[self.book.episode >= 0]
        self.book.end(live, np.zeros(len(live), np.int64), np.zeros(len(live)))
        obs, info = self.env.reset(**kwargs)
        self.book.begin(self._all, self.env.unwrapped.states.copy())
        return obs, info

    def step(self, actions):
        states = self.env.unwrapped.states.copy()
        obs, reward, terminated, truncated, info = self.env.step(actions)
        outcome = np.asarray(info["outcome"])
        self.book.move(states, actions, info["applied_action"], info["next_state"], reward, outcome)
        done = self._all[terminated | truncated]
        if len(done):
            ended = np.where(terminated[done], outcome[done], RUNNING)
            self.book.end(done, ended, np.where(terminated[done], reward[done], 0.0))
            self.book.begin(done, self.env.unwrapped.states[done])
        return obs, reward, terminated, truncated, info

    def close(self, **kwargs) -> None:
        self.finish()
        super().close(**kwargs)

    def __enter__(self) -> RecordVectorEpisodes:
        return self

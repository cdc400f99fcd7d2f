"""Stable-Baselines3 training recorded in racelog: ``RecordCallback`` beside a
``RecordEpisodes`` env.

The env wrapper records the episodes; the callback adds SB3's logger values (losses,
exploration rate, ...) as metrics, keeps `best` by the paper's rule (the policy's
weights when the mean discounted return of the last 100 training episodes was highest)
and saves `best` and `final` as SB3 files in the run's ``agents/`` folder, so
``racelog eval --agent RUN:best --trust`` evaluates them and ``racelog replay RUN
--training`` shows the run like a DQN run.
"""

from __future__ import annotations

import copy
import math
from dataclasses import asdict, dataclass
from typing import Any

from stable_baselines3.common.callbacks import BaseCallback

from racelog.configs import MAX_TIMESTEPS, in_range, setting
from racelog.errors import RacelogError
from racelog.extras import SB3_ALGOS
from racelog.integrations.record import RecordEpisodes, _Recording
from racelog.model.env import RacetrackEnv
from racelog.model.physics import GAMMA, MAX_STEPS, NOISE_PROB
from racelog.model.settings import DEFAULT_SPEED_BOUND
from racelog.model.track import Track
from racelog.store.recorder import Recorder

ALGOS = SB3_ALGOS


@dataclass
class SB3Config:
    """An SB3 learner's settings: the algorithm's own defaults but the paper's discount."""

    algo: str = setting("PPO", "Stable-Baselines3 algorithm: PPO, DQN or A2C")
    mode: str = setting("RS-N", "training mode: RS-N, RS-D, NS-D or NS-N")
    timesteps: int = setting(1_000_000, "training moves (SB3's total_timesteps)")
    seed: int = setting(0, "seed of the run (network init, exploration, starts, noise)")
    gamma: float = setting(GAMMA, "discount factor (the paper's)")
    learning_rate: float = setting(0.0, "learning rate (0: the algorithm's default)")
    max_steps: int = setting(MAX_STEPS, "step cap of a training episode (truncated)")
    noise_prob: float = setting(NOISE_PROB, "probability that the acceleration is not applied")
    speed_bound: int = setting(DEFAULT_SPEED_BOUND, "B of random-velocity starts")

    def as_dict(self) -> dict:
        return asdict(self)

    def check(self) -> None:
        """One clear error for a value outside its range."""
        if self.algo not in ALGOS:
            raise RacelogError(f"algo must be one of {', '.join(ALGOS)}, got {self.algo!r}")
        in_range(self, "timesteps", 1)
        in_range(self, "timesteps", 1, MAX_TIMESTEPS)
        in_range(self, "max_steps", 1)
        in_range(self, "gamma", 0, 1)
        in_range(self, "learning_rate", 0)


def train(track: Track, cfg: SB3Config, rec: Recorder, progress=None) -> dict[str, Any]:
    """Train ``cfg.algo`` on the map in ``cfg.mode``, every episode recorded into ``rec``,
    `best` and `final` saved in its agents folder; the training facts."""
    import time

    import stable_baselines3
    from stable_baselines3.common.logger import Logger

    env = RecordEpisodes(
        RacetrackEnv(track, cfg.mode, cfg.noise_prob, cfg.speed_bound, cfg.max_steps),
        recorder=rec,
        agent=cfg.algo.lower(),
    )
    extra = {"learning_rate": cfg.learning_rate} if cfg.learning_rate > 0 else {}
    algo = getattr(stable_baselines3, cfg.algo)
    model = algo("MlpPolicy", env, gamma=cfg.gamma, seed=cfg.seed, device="cpu", **extra)
    # a logger of no outputs: SB3's default one makes a folder tempdir/SB3-DATE per run; its
    # values reach the run through RecordCallback
    model.set_logger(Logger(folder=None, output_formats=[]))
    t0 = time.perf_counter()
    model.learn(cfg.timesteps, callback=RecordCallback(env, progress=progress))
    book = env.book
    return {
        "episodes": book.done,
        "transitions": int(model.num_timesteps),
        "seconds": round(time.perf_counter() - t0, 2),
        "best_mean_return_100": book.window.best if math.isfinite(book.window.best) else None,
        "best_at_episode": book.best_episode,
        "goal_episodes": book.goals,
    }


def _recording_of(env: Any) -> _Recording:
    """The RecordEpisodes wrapper inside an SB3 VecEnv (or the env itself)."""
    todo = [env, *getattr(env, "envs", [])]
    while todo:
        e = todo.pop(0)
        if isinstance(e, _Recording):
            return e
        inner = getattr(e, "env", None) or getattr(e, "venv", None)
        if inner is not None:
            todo.append(inner)
    raise RacelogError(
        "RecordCallback records through the env: wrap it in racelog.RecordEpisodes "
        "(or pass record=...)"
    )


class RecordCallback(BaseCallback):
    """SB3's logger values as racelog metrics, `best` and `final` saved, the run finished
    when training ends (``finish=False`` leaves it open, e.g. for more ``learn`` calls)."""

    def __init__(
        self, record: _Recording | None = None, finish: bool = True, progress=None, verbose=0
    ):
        super().__init__(verbose)
        self.record, self.finish = record, finish
        self.progress = progress  # progress(moves, episodes done) after every rollout
        self._moves = 0
        self._best_seen = -1
        self._best_state: dict | None = None

    def _init_callback(self) -> None:
        if self.record is None:
            self.record = _recording_of(self.training_env)
        self.record.rec.note(learner={"sb3": type(self.model).__name__})

    def _on_step(self) -> bool:
        book = self.record.book
        if book.best_episode != self._best_seen:  # the window is the best so far: keep it
            self._best_seen = book.best_episode
            self._best_state = copy.deepcopy(self.model.policy.state_dict())
        return True

    def _on_rollout_end(self) -> None:
        self._log_values()
        if self.progress is not None:
            self.progress(self.num_timesteps - self._moves, self.record.book.done)
            self._moves = self.num_timesteps

    def _log_values(self) -> None:
        """SB3's values recorded since its last dump, at the episodes done so far."""
        values = {
            key.replace("/", "."): float(v)
            for key, v in self.model.logger.name_to_value.items()
            if isinstance(v, int | float) and math.isfinite(v)
        }
        if values:
            self.record.rec.metrics(self.record.book.agent, self.record.book.done, **values)

    def _on_training_end(self) -> None:
        self._log_values()
        agents = self.record.path / "agents"
        self.model.save(agents / "final.zip")
        if self._best_state is not None:
            final = copy.deepcopy(self.model.policy.state_dict())
            self.model.policy.load_state_dict(self._best_state)
            self.model.save(agents / "best.zip")
            self.model.policy.load_state_dict(final)
        best = self.record.book.window.best
        self.record.rec.note(
            best_episode=self.record.book.best_episode,
            best_mean_return=best if math.isfinite(best) else None,  # None: no full window
        )
        if self.finish:
            self.record.finish()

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
from typing import Any

from stable_baselines3.common.callbacks import BaseCallback

from racelog.errors import RacelogError
from racelog.integrations.record import _Recording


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

    def __init__(self, record: _Recording | None = None, finish: bool = True, verbose: int = 0):
        super().__init__(verbose)
        self.record, self.finish = record, finish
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

"""The exact quality of a DQN network as it trains: a DQNTrainer callback.

Every ``every`` finished episodes (the checkpoint cadence by default) the online
network's greedy policy is evaluated exactly (racelog.agents.exact) in a few settings,
and each goal probability is recorded as the metric ``exact_goal_SETTING`` at that
episode: the training view and SQL then show whether further training improves the
agent, free of the sampling noise of the training episodes.
"""

from __future__ import annotations

from racelog.agents.exact import ExactConfig, evaluate_exact, setting_means
from racelog.agents.networks import net_policy
from racelog.agents.policy import Agent
from racelog.model.track import Track

CURVE_SETTINGS = ("NS-ZV-N", "RS-ZV-N")


class ExactCurve:
    """A DQNTrainer callback recording ``exact_goal_SETTING`` metrics every ``every``
    finished episodes (0: never), under the metrics' agent name ``agent``."""

    def __init__(
        self,
        track: Track,
        recorder,
        every: int,
        cfg: ExactConfig,
        agent: str = "dqn",
        first_after: int = 0,
    ):
        self.track, self.recorder, self.every, self.cfg, self.agent = (
            track, recorder, every, cfg, agent,
        )  # fmt: skip
        self._next = (first_after // every + 1) * every if every > 0 else None
        self.written = 0

    def __call__(self, trainer, loop) -> None:
        if self._next is None or loop.done < self._next:
            return
        self._next = (loop.done // self.every + 1) * self.every
        self.record(trainer.q, loop.done)

    def record(self, network, episode: int) -> dict[str, float]:
        """The exact goal probabilities of ``network``'s greedy policy, recorded."""
        policy = Agent(self.agent, net_policy(network))
        rows = evaluate_exact(self.track, [policy], self.cfg)
        values = {
            f"exact_goal_{s}": setting_means(rows[self.agent, s])["p_goal"]
            for s in self.cfg.settings
        }
        self.recorder.metrics(self.agent, episode, **values)
        self.written += 1
        return values

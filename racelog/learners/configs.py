"""The learners' configs (DQN, the imitation MLP, DAgger, LR and LDA): dataclasses of
settings with their checks, apart from the learners so that a command checks its input
before torch or scikit-learn load."""

from __future__ import annotations

from dataclasses import asdict, dataclass

from racelog.configs import CAR_BYTES, MAX_EPISODES, MAX_EPOCHS, fits_in_memory, in_range, setting
from racelog.errors import RacelogError
from racelog.model.features import N_FEATURES
from racelog.model.physics import GAMMA, MAX_STEPS, NOISE_PROB
from racelog.model.settings import DEFAULT_SPEED_BOUND


@dataclass
class DQNConfig:
    """DQN's settings: the paper's where it fixes them, racelog's choices where it does not."""

    mode: str = setting(
        "RS-N", "training mode: RS-N (learns in minutes), RS-D, or the start line NS-D, NS-N"
    )
    episodes: int = setting(100_000, "training episodes")
    seed: int = setting(0, "seed of the run (network init, exploration, starts, noise)")
    num_envs: int = setting(32, "episodes stepped together through the batched simulator")
    buffer_size: int = setting(100_000, "replay buffer size in transitions")
    batch_size: int = setting(512, "replayed transitions per learning step")
    learning_rate: float = setting(5e-4, "Adam learning rate")
    gamma: float = setting(GAMMA, "discount factor")
    tau: float = setting(1e-3, "soft target update rate after every learning step")
    double_dqn: bool = setting(
        False, "Double DQN target: the online network picks the next action, the target values it"
    )
    train_every: int = setting(20, "transitions per learning step")
    learning_starts: int = setting(1_000, "transitions stored before learning begins")
    eps_start: float = setting(1.0, "initial epsilon of epsilon-greedy exploration")
    eps_decay: float = setting(0.999, "epsilon factor per finished episode")
    eps_end: float = setting(1e-4, "lowest epsilon")
    max_steps: int = setting(200, "step cap of a training episode (truncated, not terminal)")
    max_idle: int | None = setting(
        None, "if set, a training episode also ends after this many steps at rest on one cell"
    )
    best_window: int = setting(100, "training episodes in the window that picks `best`")
    q_init: float = setting(0.0, "initial bias of the output layer (optimistic if > 0)")
    reward_goal: float = setting(100.0, "training reward of reaching the goal (the paper: 100)")
    reward_crash: float = setting(-50.0, "training reward of a crash (the paper: -50)")
    reward_step: float = setting(0.0, "training reward of any other move (the paper: 0)")
    reward_rest: float = setting(0.0, "added to the training reward of a move ending at rest")
    shaping: str = setting(
        "none", "potential-based shaping from the exact oracle: none, distance, value, goal_prob"
    )
    shaping_scale: float = setting(1.0, "factor of the shaping potential")
    explore_starts: float = setting(
        0.0,
        "share of training episodes started on a random cell of the map (exploring starts) "
        "instead of the mode's start; `best` is judged on the others",
    )
    noise_prob: float = setting(NOISE_PROB, "probability that the acceleration is not applied")
    speed_bound: int = setting(DEFAULT_SPEED_BOUND, "B of random-velocity starts")
    log_every: int = setting(100, "learning steps between logged learning signals (loss, Q)")
    checkpoint_every: int = setting(
        10_000, "episodes between checkpoints of a recorded run (0: none); --resume continues"
    )

    def as_dict(self) -> dict:
        return asdict(self)

    def check(self) -> None:
        """One clear error for a value outside its range."""
        counts = ("episodes", "num_envs", "buffer_size", "batch_size", "train_every")
        for field in (*counts, "max_steps", "max_idle", "best_window", "log_every"):
            in_range(self, field, 1)
        in_range(self, "learning_starts", 0)
        in_range(self, "checkpoint_every", 0)
        in_range(self, "episodes", 1, MAX_EPISODES)
        fits_in_memory(
            "buffer_size", self.buffer_size, (2 * N_FEATURES + 3) * 4, "the replay buffer"
        )
        fits_in_memory("num_envs", self.num_envs, CAR_BYTES, "the episodes stepped together")
        if self.batch_size > self.buffer_size:
            raise RacelogError(
                f"batch_size {self.batch_size:,} is larger than buffer_size {self.buffer_size:,}"
            )
        in_range(self, "learning_rate", 0, lo_open=True)
        in_range(self, "gamma", 0, 1)
        in_range(self, "tau", 0, 1, lo_open=True)
        for field in ("eps_start", "eps_end"):
            in_range(self, field, 0, 1)
        in_range(self, "eps_decay", 0, 1, lo_open=True)
        in_range(self, "explore_starts", 0, 1, hi_open=True)
        for field in ("reward_goal", "reward_crash", "reward_step", "reward_rest"):
            in_range(self, field)
        in_range(self, "shaping_scale")
        in_range(self, "q_init")


@dataclass
class BCConfig:
    """The imitation MLP's training (passive imitation, and DAgger's learner)."""

    epochs: int = setting(20, "epochs on the data set (DAgger: pre-training)")
    batch_size: int = setting(256, "examples per Adam step")
    learning_rate: float = setting(1e-3, "Adam learning rate")
    seed: int = setting(0, "seed of the network init and the example order")

    def as_dict(self) -> dict:
        return asdict(self)

    def check(self) -> None:
        """One clear error for a value outside its range."""
        in_range(self, "epochs", 1)  # the lower bound alone first: "must be positive"
        in_range(self, "epochs", 1, MAX_EPOCHS)
        in_range(self, "batch_size", 1)
        in_range(self, "learning_rate", 0, lo_open=True)


@dataclass
class DAggerConfig:
    """DAgger's rounds (beta 0: the current policy collects every state)."""

    iterations: int = setting(20, "rounds of collect, label, retrain")
    states_per_iteration: int = setting(5_000, "states the current policy visits per round")
    epochs_per_iteration: int = setting(8, "epochs on the aggregate data after each round")
    max_steps: int = setting(MAX_STEPS, "step cap of a collection episode")
    warm_start: bool = setting(
        False,
        "keep training the pre-trained network and its optimiser each round (false: a new "
        "network from scratch each round, as the paper)",
    )
    rollouts: str = setting(
        "deterministic", "model of the collection episodes: deterministic or noisy"
    )

    def check(self) -> None:
        """One clear error for a value outside its range."""
        in_range(self, "iterations", 0)
        in_range(self, "iterations", 0, MAX_EPOCHS)
        in_range(self, "epochs_per_iteration", 1)
        in_range(self, "epochs_per_iteration", 1, MAX_EPOCHS)
        in_range(self, "max_steps", 1)
        in_range(self, "states_per_iteration", 1)
        fits_in_memory("states_per_iteration", self.states_per_iteration, CAR_BYTES,
                       "the states of an iteration")  # fmt: skip
        if self.rollouts not in ROLLOUT_MODELS:
            raise RacelogError(
                f"dagger.rollouts must be one of {', '.join(ROLLOUT_MODELS)}, got {self.rollouts!r}"
            )


@dataclass
class LinearConfig:
    """LR and LDA (scikit-learn) on standardised features."""

    max_iter: int = setting(1000, "LR: iterations of the solver")

    def check(self) -> None:
        in_range(self, "max_iter", 1)
        in_range(self, "max_iter", 1, MAX_EPOCHS)


ROLLOUT_MODELS = ("noisy", "deterministic")


# The options of record_imitation each learner uses; a value given to another is refused.
LEARNER_OPTIONS = {
    "lr": (),
    "lda": (),
    "mlp": ("epochs",),
    "dagger": ("epochs", "iterations", "dagger_states"),
}

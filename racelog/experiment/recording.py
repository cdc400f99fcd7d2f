"""What every recorded run shares: its config from defaults, file and flags, the
checks of the model, the evaluation (sampled and exact) into the run, the replays, the
finish, the progress bars and the live view."""

from __future__ import annotations

import contextlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from racelog import configs
from racelog.agents import exact as exact_eval
from racelog.agents.evaluation import EvalConfig, EvalOptions
from racelog.agents.evaluation import evaluate as run_evaluation
from racelog.agents.policy import Agent
from racelog.agents.saved import resolve_agent
from racelog.errors import RacelogError
from racelog.model.physics import Simulator
from racelog.model.settings import (
    TRAIN_MODES,
    check_speed_bound,
    parse_setting,
)
from racelog.model.track import Track
from racelog.progress import progress_bar
from racelog.store.queries import format_table, query_rows
from racelog.store.recorder import Recorder

Config = dict[str, Any] | list[str] | None


SUCCESS_COLUMNS = ["agent", "setting", "n", "goal_rate", "crash_rate", "timeout_rate"]


EXACT_COLUMNS = ["agent", "setting", "p_goal", "p_crash", "p_timeout", "expected_steps"]


@dataclass
class RunResult:
    """A recorded run: where it is and what it showed."""

    run_id: str
    path: Path
    kind: str
    success: list[dict[str, Any]] = field(default_factory=list)  # eval rows of success_rate
    exact: list[dict[str, Any]] = field(default_factory=list)  # rows of exact_success
    training: dict[str, Any] | None = None
    selection: dict[str, Any] | None = None
    replays: list[Path] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def goal_rate(self, agent: str, setting: str) -> float:
        """The evaluation goal rate of one agent in one setting."""
        for row in self.success:
            if row["agent"] == agent and row["setting"] == setting:
                return float(row["goal_rate"])
        raise KeyError(f"no evaluation of {agent!r} in {setting!r} in run {self.run_id}")

    def text(self) -> str:
        """The run's summary as the command line prints it."""
        lines = list(self.notes)
        if self.success:
            rows = [tuple(r[c] for c in SUCCESS_COLUMNS) for r in self.success]
            lines.append(format_table(SUCCESS_COLUMNS, rows))
        elif self.kind != "eval" and not self.exact:
            lines.append("no evaluation (eval_episodes 0)")
        if self.exact:
            rows = [tuple(r[c] for c in EXACT_COLUMNS) for r in self.exact]
            lines.append("exact (the map's Markov chain, mean over each setting's starts):")
            lines.append(format_table(EXACT_COLUMNS, rows))
        if self.replays:  # the same lines as `racelog replay` (the folder shares a layout)
            from racelog.views.episode_file import LAYOUT_FILE
            from racelog.views.replay import ReplayResult

            layout = self.replays[0].parent / LAYOUT_FILE
            lines.append(ReplayResult(self.replays, "episodes", layout=layout).text())
        lines.append(f"recorded run {self.run_id} in {self.path}")
        return "\n".join(lines)


def check_positive(name: str, value: int, allow_zero: bool = False) -> None:
    if value < (0 if allow_zero else 1):
        raise RacelogError(f"{name} must be {'>= 0' if allow_zero else 'positive'}, got {value}")


def eval_settings(settings: str | Sequence[str]) -> list[str]:
    """Evaluation setting names from "NS-ZV-D,RS-RV-N" or a list; unknown names fail."""
    names = settings.split(",") if isinstance(settings, str) else list(settings)
    names = [n.strip() for n in names if n.strip()]
    for name in names:
        parse_setting(name)  # raises a one-line error for unknown names
    if not names or any(len(n.split("-")) != 3 for n in names):
        raise RacelogError(f"settings takes evaluation settings like NS-ZV-D, got {settings!r}")
    return [parse_setting(n).name for n in names]


def eval_config(opts: EvalOptions, seed: int, speed_bound: int, noise: float, zero: bool):
    """The evaluation protocol's config from a run's options (0 episodes: no sampled
    evaluation; the exact one as ``eval.exact`` says)."""
    configs.check_seed(seed)
    check_positive("eval.episodes", opts.episodes, allow_zero=zero)
    check_positive("eval.max_steps", opts.max_steps)
    return EvalConfig(
        settings=eval_settings(opts.settings),
        episodes=max(opts.episodes, 1),
        seed=seed,
        max_steps=opts.max_steps,
        speed_bound=speed_bound,
        noise_prob=noise,
        exact=opts.exact,
    )


def run_configs(sections, given, config, config_file):
    """The run's config sections from defaults, a TOML file, settings and arguments."""
    file = configs.load_file(config_file) if config_file else None
    settings = configs.parse_settings(config) if isinstance(config, list) else config
    return configs.resolve(sections, given, file, settings)


def check_model(track: Track, speed_bound: int, noise: float) -> None:
    """The model's parameters and the map's size, checked before any run folder exists."""
    check_speed_bound(track, speed_bound)
    parse_setting("RS-RV-N", speed_bound, noise)  # noise in [0, 1)
    Simulator.check_size(track)


def evaluate_into(
    rec: Recorder,
    track: Track,
    agents: list[Agent],
    cfg: EvalConfig,
    progress: bool,
    sampled: bool = True,
) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """The evaluation protocol on ``agents`` into ``rec`` (``sampled``: its episodes;
    ``cfg.exact``: the exact figures); the run's rows of success_rate and exact_success."""
    success, exact = [], []
    if sampled:
        total = len(cfg.settings) * len(agents)
        with progress_bar(total, "eval", "agent-setting", progress) as bar:
            run_evaluation(track, agents, cfg, rec, progress=bar.update)
        rec.flush()
        rows = query_rows("success_rate", rec.root, [rec.run_id])
        success = [{c: r[c] for c in SUCCESS_COLUMNS} for r in rows if r["phase"] == "eval"]
    if cfg.exact:
        exact = _exact_into(rec, track, agents, cfg)
    first = agents[0].name  # the run's own agent (best) or the first one evaluated
    sampled_rates = [r["goal_rate"] for r in success if r["agent"] == first]
    exact_rates = [r["p_goal"] for r in exact if r["agent"] == first]
    if sampled_rates or exact_rates:
        rec.note(headline={"agent": first, "goal_rate": _mean(sampled_rates),
                           "p_goal": _mean(exact_rates)})  # fmt: skip
    return success, exact


def _mean(values: list[float]) -> float | None:
    return sum(values) / len(values) if values else None


def _exact_into(
    rec: Recorder, track: Track, agents: list[Agent], cfg: EvalConfig
) -> list[dict[str, Any]]:
    """Every deterministic agent evaluated exactly into the table ``exact``; the rows of
    exact_success (agents that are not deterministic, such as ``random``, are left out)."""
    chosen = [a for a in agents if a.deterministic]
    if not chosen:
        return []
    ecfg = exact_eval.ExactConfig(cfg.settings, cfg.max_steps, cfg.speed_bound, cfg.noise_prob)
    for (agent, setting), cols in exact_eval.evaluate_exact(track, chosen, ecfg).items():
        rec.exact(agent, setting, **cols)
    rec.flush()
    return query_rows("exact_success", rec.root, [rec.run_id])


def write_replays(rec: Recorder, track: Track, k: int) -> list[Path]:
    """Replays of the first k evaluation episodes per agent and setting into RUN/replays."""
    if k <= 0:
        return []
    from racelog.views.episode_file import write_episodes  # rerun loads only when needed
    from racelog.views.episodes import select_episodes

    rec.flush()
    episodes = select_episodes(rec.root, rec.run_id, "eval", where=f"episode < {int(k)}")
    jobs = [(rec.path / "replays" / f"{ep.label}.rrd", ep) for ep in episodes]
    write_episodes(track, jobs)
    return [path for path, _ in jobs]


def finish_run(
    rec: Recorder,
    track: Track,
    result: RunResult,
    names: list[str],
    cfg: EvalConfig,
    eval_episodes: int,
    replays: int,
    progress: bool,
    trust: bool = False,
) -> None:
    """How every training run ends: its agents beside expert and optimal, then replays.
    With eval_episodes 0 the run ends untested (a study evaluates its agents together).
    ``trust``: the run's agents are files of its own that SB3 unpickles."""
    if eval_episodes == 0:
        return
    specs = [f"{rec.run_id}:{n}" for n in names] + ["expert", "optimal"]
    agents = [
        resolve_agent(a, track, rec.root, cfg.speed_bound, cfg.noise_prob, cfg.seed, trust)
        for a in specs
    ]
    result.success, result.exact = evaluate_into(rec, track, agents, cfg, progress)
    result.replays = write_replays(rec, track, replays)


def train_mode(mode: str) -> str:
    """A training mode (RS-N, NS-D, ...) as its canonical name; one line for anything else."""
    setting = parse_setting(mode)
    if setting.random_velocity or len(mode.split("-")) != 2:
        raise RacelogError(f"unknown mode {mode!r}: use {', '.join(TRAIN_MODES)}")
    return setting.name.replace("-ZV", "")


def training_run_config(track: Track, section: str, cfg, opts, eval_cfg, replays: int) -> dict:
    """The config a training run records: its learner's section, then the evaluation of
    `best` and `final` beside `expert` and `optimal`."""
    return {
        "map": track.name,
        section: cfg.as_dict(),
        "eval": {
            "settings": list(eval_cfg.settings),
            "episodes": opts.episodes,
            "max_steps": eval_cfg.max_steps,
            "agents": ["best", "final", "expert", "optimal"],
        },
        "replays": replays,
    }


def check_live(live: bool | str) -> None:
    """A viewer to spawn needs a display, one to connect to must listen: refused before
    the run exists."""
    if live is True:
        from racelog.views.live import need_display

        need_display()
    elif isinstance(live, str):
        from racelog.views.live import check_viewer

        check_viewer(live)


@contextlib.contextmanager
def live_view(rec: Recorder, track: Track, live: bool | str):
    """A live view observing the run while it records (``live``: False, True or a URL)."""
    if not live:
        yield None
        return
    from racelog.views.live import LiveView

    view = LiveView(rec.run_id, track, connect=live if isinstance(live, str) else None)
    rec.observers = (view,)
    try:
        yield view
    finally:
        rec.observers = ()
        view.close()

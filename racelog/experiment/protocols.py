"""The run protocols: what one racelog run does, from its keyword arguments to its result.

Each function records one run (or writes one data set) and returns a result
object: the run id and folder, the summary as data (the evaluation's success
rows, training and selection facts) and notes for people. ``text()`` of a
result is what the command line prints. Defaults are the paper's budgets.

- ``record_dqn``: train DQN in a mode, save `best` and `final`, evaluate them
  beside `expert` and `optimal`;
- ``record_imitation``: LR / LDA / MLP / DAgger on an expert data set, every
  snapshot scored on the validation seed, the best one evaluated;
- ``evaluate``: any agents on the evaluation settings, recorded;
- ``make_dataset``: one of the paper's expert data sets as Parquet.
"""

from __future__ import annotations

import contextlib
import json
import shutil
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from racelog import configs
from racelog.agents import exact as exact_eval
from racelog.agents import external
from racelog.agents.evaluation import EvalConfig, EvalOptions, pick_best
from racelog.agents.evaluation import evaluate as run_evaluation
from racelog.agents.policy import Agent
from racelog.agents.saved import resolve_agent, save_agent, save_linear
from racelog.errors import RacelogError
from racelog.learners import datasets
from racelog.model.physics import NOISE_PROB, Simulator
from racelog.model.settings import (
    DEFAULT_SPEED_BOUND,
    TRAIN_MODES,
    check_speed_bound,
    parse_setting,
)
from racelog.model.track import Track, load_map
from racelog.store.queries import format_table, query_rows
from racelog.store.recorder import Recorder

# settings of a run's config: {"learning_rate": 1e-3, "eval.episodes": 500} or ["key=value"]
Config = dict[str, Any] | list[str] | None
SUCCESS_COLUMNS = ["agent", "setting", "n", "goal_rate", "crash_rate", "timeout_rate"]
EXACT_COLUMNS = ["agent", "setting", "p_goal", "p_crash", "p_timeout", "expected_steps"]
IMITATION_LEARNERS = ("lr", "lda", "mlp", "dagger")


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
        if self.replays:
            folder = self.replays[0].parent
            lines.append(
                f"wrote {len(self.replays)} replays to {folder} (open with: rerun FILE.rrd)"
            )
        lines.append(f"recorded run {self.run_id} in {self.path}")
        return "\n".join(lines)


@dataclass
class DatasetResult:
    """An expert data set written to ``path`` (with its ``.json`` sidecar)."""

    path: Path
    recipe: str
    map: str
    counts: dict[str, int]
    seconds: float

    def text(self) -> str:
        c = self.counts
        unique = f", {c['not_unique_skipped']:,} not unique" if c["not_unique_skipped"] else ""
        return (
            f"wrote {c['rows']:,} rows of {self.recipe} on {self.map} to {self.path} in "
            f"{self.seconds:.1f} s (sampled {c['sampled']:,}, left out "
            f"{c['unsolvable_skipped']:,} with no path to the goal{unique})"
        )


# --- checks shared by the protocols ---------------------------------------------------


def _positive(name: str, value: int, allow_zero: bool = False) -> None:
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


def _eval_config(opts: EvalOptions, seed: int, speed_bound: int, noise: float, zero: bool):
    """The evaluation protocol's config from a run's options (0 episodes: no sampled
    evaluation; the exact one as ``eval.exact`` says)."""
    configs.check_seed(seed)
    _positive("eval.episodes", opts.episodes, allow_zero=zero)
    _positive("eval.max_steps", opts.max_steps)
    return EvalConfig(
        settings=eval_settings(opts.settings),
        episodes=max(opts.episodes, 1),
        seed=seed,
        max_steps=opts.max_steps,
        speed_bound=speed_bound,
        noise_prob=noise,
        exact=opts.exact,
    )


def _configs(sections, given, config, config_file):
    """The run's config sections from defaults, a TOML file, settings and arguments."""
    file = configs.load_file(config_file) if config_file else None
    settings = configs.parse_settings(config) if isinstance(config, list) else config
    return configs.resolve(sections, given, file, settings)


def _check_model(track: Track, speed_bound: int, noise: float) -> None:
    """The model's parameters and the map's size, checked before any run folder exists."""
    check_speed_bound(track, speed_bound)
    parse_setting("RS-RV-N", speed_bound, noise)  # noise in [0, 1)
    Simulator.check_size(track)


def _bar(total: int, desc: str, unit: str, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit=unit, disable=not enabled)


# --- evaluation -----------------------------------------------------------------------


def _evaluate_into(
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
        with _bar(len(cfg.settings) * len(agents), "eval", "agent-setting", progress) as bar:
            run_evaluation(track, agents, cfg, rec, progress=bar.update)
        rec.flush()
        rows = query_rows("success_rate", rec.root, [rec.run_id])
        success = [{c: r[c] for c in SUCCESS_COLUMNS} for r in rows if r["phase"] == "eval"]
    if cfg.exact:
        exact = _exact_into(rec, track, agents, cfg)
    first = agents[0].name  # the run's own agent (best) or the first one evaluated
    mine = [r["goal_rate"] for r in success if r["agent"] == first] or [
        r["p_goal"] for r in exact if r["agent"] == first
    ]
    if mine:
        rec.note(headline={"agent": first, "goal_rate": sum(mine) / len(mine)})
    return success, exact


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


def _write_replays(rec: Recorder, track: Track, k: int) -> list[Path]:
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


def _finish_run(
    rec: Recorder,
    track: Track,
    result: RunResult,
    names: list[str],
    cfg: EvalConfig,
    eval_episodes: int,
    replays: int,
    progress: bool,
) -> None:
    """How every training run ends: its agents beside expert and optimal, then replays.
    With eval_episodes 0 the run ends untested (a study evaluates its agents together)."""
    if eval_episodes == 0:
        return
    specs = [f"{rec.run_id}:{n}" for n in names] + ["expert", "optimal"]
    agents = [
        resolve_agent(a, track, rec.root, cfg.speed_bound, cfg.noise_prob, cfg.seed) for a in specs
    ]
    result.success, result.exact = _evaluate_into(rec, track, agents, cfg, progress)
    result.replays = _write_replays(rec, track, replays)


def evaluate(
    agents: Sequence[Any] | str,
    *,
    map: str = "barto-big",
    episodes: int | None = None,
    settings: str | Sequence[str] | None = None,
    seed: int = 0,
    speed_bound: int = DEFAULT_SPEED_BOUND,
    noise: float = NOISE_PROB,
    replays: int = 0,
    root: str | Path = "recordings",
    name: str | None = None,
    tags: dict[str, str] | None = None,
    config: Config = None,
    config_file: str | Path | None = None,
    progress: bool = True,
    exact: bool | None = None,
    trust: bool = False,
) -> RunResult:
    """Evaluate agents on the settings with shared initial states and noise, recorded.

    An agent is a spec (``random``, ``expert``, ``optimal``, ``RUN_ID:NAME``, a path,
    ``onnx:PATH``, ``sb3:PATH`` with ``trust``, or ``LABEL=AGENT``) or a Python object
    (``racelog.Agent``, a callable ``policy(features, states, t)``, a torch module, an
    SB3 model: ``racelog.agents.external``); outside agents are run on every state of
    the map before anything is recorded, and the manifest's ``agent_sources`` traces
    each agent to its kind, class and file.
    ``episodes`` and ``settings`` default to EvalOptions' (10,000, all six); ``exact``
    (default on) adds every deterministic agent's exact figures (table ``exact``), and
    with it ``episodes`` may be 0; ``config`` sets ``eval.*`` keys (a dict, or
    ``["key=value", ...]``)."""
    one = isinstance(agents, str) or not isinstance(agents, Sequence)
    agents = [agents] if one else list(agents)
    if not agents:
        raise RacelogError("evaluate needs at least one agent")
    given = {"eval.episodes": episodes, "eval.settings": settings, "eval.exact": exact}
    sections, sources = _configs({"eval": EvalOptions}, given, config, config_file)
    opts = sections["eval"]
    track = load_map(map)
    _check_model(track, speed_bound, noise)
    cfg = _eval_config(opts, seed, speed_bound, noise, zero=opts.exact)
    _positive("replays", replays, allow_zero=True)
    resolved = [_agent_of(a, track, Path(root), speed_bound, noise, seed, trust) for a in agents]
    labels = [a.name for a in resolved]
    twice = sorted({n for n in labels if labels.count(n) > 1})
    if twice:
        raise RacelogError(
            f"agent {twice[0]!r} is given twice; label each one (e.g. A={twice[0]} B={twice[0]})"
        )
    pairs = list(zip(agents, resolved, strict=True))
    resolved = [_probed(spec, a, track, speed_bound, noise) for spec, a in pairs]
    run_config = {
        "map": track.name,
        "agents": [a if isinstance(a, str) else r.name for a, r in pairs],
        "settings": list(cfg.settings),
        "episodes": opts.episodes,
        "max_steps": cfg.max_steps,
        "speed_bound": speed_bound,
        "noise_prob": noise,
    }
    with Recorder(root, "eval", run_config, seed, track, name=name, tags=tags) as rec:
        rec.note(config_sources=sources, trust=trust)
        rec.note(agent_sources=[external.describe(a, r) for a, r in pairs])
        result = RunResult(rec.run_id, rec.path, "eval")
        result.success, result.exact = _evaluate_into(
            rec, track, resolved, cfg, progress, sampled=opts.episodes > 0
        )
        result.replays = _write_replays(rec, track, replays)
    return result


def _agent_of(spec, track, root, speed_bound, noise, seed, trust) -> Agent:
    """An Agent from a spec string or a Python object (``external.from_object``)."""
    if isinstance(spec, str):
        return resolve_agent(spec, track, root, speed_bound, noise, seed, trust)
    return external.from_object(spec)


def _probed(spec, agent: Agent, track: Track, speed_bound: int, noise: float) -> Agent:
    """An outside agent run once on every state of the map (a broken one fails here, before
    anything is recorded), marked deterministic or not."""
    if not external.is_outside(spec):
        return agent
    deterministic = external.probe(agent, track, speed_bound, noise)
    return Agent(agent.name, agent.policy, agent.deterministic and deterministic)


# --- DQN ------------------------------------------------------------------------------


def record_dqn(
    *,
    map: str = "barto-big",
    mode: str | None = None,
    episodes: int | None = None,
    num_envs: int | None = None,
    seed: int | None = None,
    settings: str | Sequence[str] | None = None,
    eval_episodes: int | None = None,
    replays: int = 0,
    speed_bound: int | None = None,
    noise: float | None = None,
    root: str | Path = "recordings",
    name: str | None = None,
    tags: dict[str, str] | None = None,
    config: Config = None,
    config_file: str | Path | None = None,
    resume: str | None = None,
    live: bool | str = False,
    progress: bool = True,
) -> RunResult:
    """Train DQN as in the paper, record every episode, save `best` and `final`, and
    evaluate them beside `expert` and `optimal` (``eval_episodes`` per setting; 0: none).

    Every ``DQNConfig`` and ``EvalOptions`` field is settable: ``config`` (a dict, or
    ``["learning_rate=1e-3", "eval.max_steps=500"]``) over a TOML ``config_file`` over the
    defaults; the keyword arguments (None: not given) win over both.

    ``resume``: the id of a cut DQN run under ``root`` to continue from its last
    checkpoint, with the config it was started with (the other arguments are not used);
    the result equals that of an uninterrupted run.

    ``live``: stream the training curves and every 100th training episode to a rerun
    viewer (True spawns one; a ``rerun+http://...`` URL connects to a running one)."""
    import torch

    from racelog.learners.dqn import DQNConfig
    from racelog.learners.rewards import SHAPINGS

    torch.set_num_threads(1)
    if resume is not None:
        return _resume_dqn(Path(root), resume, progress)
    given = {
        "dqn.mode": mode,
        "dqn.episodes": episodes,
        "dqn.num_envs": num_envs,
        "dqn.seed": seed,
        "dqn.speed_bound": speed_bound,
        "dqn.noise_prob": noise,
        "eval.episodes": eval_episodes,
        "eval.settings": settings,
    }
    sections, sources = _configs(
        {"dqn": DQNConfig, "eval": EvalOptions}, given, config, config_file
    )
    cfg, opts = sections["dqn"], sections["eval"]
    _positive("replays", replays, allow_zero=True)
    setting = parse_setting(cfg.mode)
    if setting.random_velocity or len(cfg.mode.split("-")) != 2:
        raise RacelogError(f"unknown mode {cfg.mode!r}: use {', '.join(TRAIN_MODES)}")
    cfg.mode = setting.name.replace("-ZV", "")
    if cfg.shaping not in SHAPINGS:
        raise RacelogError(f"unknown shaping {cfg.shaping!r}: use {', '.join(SHAPINGS)}")
    track = load_map(map)
    _check_model(track, cfg.speed_bound, cfg.noise_prob)
    eval_cfg = _eval_config(opts, cfg.seed, cfg.speed_bound, cfg.noise_prob, zero=True)
    run_config = {
        "map": track.name,
        "dqn": cfg.as_dict(),
        "eval": {
            "settings": list(eval_cfg.settings),
            "episodes": opts.episodes,
            "max_steps": eval_cfg.max_steps,
            "agents": ["best", "final", "expert", "optimal"],
        },
        "replays": replays,
    }
    _check_live(live)
    with Recorder(root, "dqn", run_config, cfg.seed, track, name=name, tags=tags) as rec:
        rec.note(config_sources=sources)
        with _live(rec, track, live), _resumable(rec):
            return _train_dqn(rec, track, cfg, eval_cfg, opts.episodes, replays, progress)


@contextlib.contextmanager
def _resumable(rec: Recorder):
    """Ctrl-C or SIGTERM during a DQN run: the message says how to continue it."""
    try:
        yield
    except KeyboardInterrupt as exc:
        exc.add_note(f"continue with: racelog record dqn --resume {rec.run_id} --root {rec.root}")
        raise


def _check_live(live: bool | str) -> None:
    """A viewer to spawn needs a display: refused before the run exists."""
    if live is True:
        from racelog.views.live import need_display

        need_display()


@contextlib.contextmanager
def _live(rec: Recorder, track: Track, live: bool | str):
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


def _resume_dqn(root: Path, run_id: str, progress: bool) -> RunResult:
    """Continue a cut DQN run from its newest checkpoint (see ``record_dqn``)."""
    from racelog.learners import checkpoints
    from racelog.learners.dqn import DQNConfig
    from racelog.store.runs import effective_status, find_run, pid_alive, read_manifest, run_track

    path = find_run(root, run_id)
    manifest = read_manifest(path / "run.json")
    if manifest.get("kind") != "dqn":
        raise RacelogError(f"run {run_id} is a {manifest.get('kind')} run, not a DQN run")
    status = effective_status(manifest)
    if status == "running":
        raise RacelogError(f"run {run_id} is still running (pid {manifest.get('pid')})")
    if status == "finished":
        raise RacelogError(f"run {run_id} has finished; there is nothing to resume")
    writer = int(manifest.get("writer_pid") or -1)
    for _ in range(100):  # the cut run's writer process finishes the parts it was handed
        if not pid_alive(writer):
            break
        time.sleep(0.1)
    else:
        raise RacelogError(f"run {run_id}: its writer process (pid {writer}) is still writing")
    found = checkpoints.latest(path / checkpoints.FOLDER)
    # cut before its first checkpoint: recorded again from the start, under its name
    meta, arrays = checkpoints.read(found) if found is not None else (None, None)
    config = manifest["config"]
    cfg = DQNConfig(**config["dqn"])
    track = run_track(manifest)
    opts = config["eval"]
    eval_cfg = _eval_config(
        EvalOptions(
            settings=opts["settings"], episodes=opts["episodes"], max_steps=opts["max_steps"]
        ),
        cfg.seed,
        cfg.speed_bound,
        cfg.noise_prob,
        zero=True,
    )
    recorded = meta["recorder"] if meta else {"parts": 0, "counts": {}, "messages": 0}
    with (
        Recorder.resume(
            root, run_id, recorded["parts"], recorded["counts"], recorded.get("messages", 0)
        ) as rec,
        _resumable(rec),
    ):
        result = _train_dqn(
            rec,
            track,
            cfg,
            eval_cfg,
            opts["episodes"],
            int(config.get("replays", 0)),
            progress,
            checkpoint=(meta, arrays) if meta else None,
        )
    where = f"its checkpoint at episode {meta['done']:,}" if meta else "the start (no checkpoint)"
    result.notes.insert(0, f"resumed run {run_id} from {where}")
    return result


def _train_dqn(
    rec: Recorder,
    track: Track,
    cfg,
    eval_cfg: EvalConfig,
    eval_episodes: int,
    replays: int,
    progress: bool,
    checkpoint: tuple[dict, dict] | None = None,
) -> RunResult:
    """Train (or continue from ``checkpoint``) into ``rec``, save the agents, evaluate."""
    from racelog.learners.checkpoints import FOLDER, Checkpoints
    from racelog.learners.dqn import DQNTrainer
    from racelog.learners.exact_curve import CURVE_SETTINGS, ExactCurve

    trainer = DQNTrainer(track, cfg)
    loop = None if checkpoint is None else trainer.restore(*checkpoint)
    done = loop.done if loop else 0
    saver = Checkpoints(rec.path / FOLDER, cfg.checkpoint_every, rec, done)
    exact = exact_eval.ExactConfig(
        CURVE_SETTINGS, eval_cfg.max_steps, cfg.speed_bound, cfg.noise_prob
    )
    # recorded before the checkpoint of the same episode, so a resume keeps it
    curve = ExactCurve(track, rec, cfg.checkpoint_every if eval_cfg.exact else 0, exact,
                       first_after=done)  # fmt: skip
    with _bar(cfg.episodes, f"dqn {cfg.mode}", "ep", progress) as bar:
        bar.update(loop.done if loop else 0)

        def report(k: int, eps: float, mean: float, goal_rate: float) -> None:
            bar.update(k)
            bar.set_postfix(
                eps=f"{eps:.4f}",
                ret100=f"{mean:.1f}",
                goal100=f"{goal_rate:.2f}",
                refresh=False,
            )

        trained = trainer.train(rec, report, callbacks=[curve, saver], loop=loop)
    for agent_name, net in (("best", trained.best), ("final", trained.final)):
        save_agent(
            rec.path / "agents" / agent_name,
            net,
            track,
            run_id=rec.run_id,
            name=agent_name,
            trained_episodes=trained.episodes_done,
        )
    training = {
        "episodes": trained.episodes_done,
        "transitions": trained.transitions,
        "learning_steps": trained.learning_steps,
        "seconds": round(trained.seconds, 2),
        "checkpoints": saver.written,
        "checkpoint_seconds": round(saver.seconds, 3),
        "best_mean_return_100": trained.best_mean_return,
        "best_at_episode": trained.best_episode,
        "goal_episodes": trained.goals,
    }
    rec.note(training=training)
    result = RunResult(rec.run_id, rec.path, "dqn", training=training)
    result.notes.append(
        f"trained {trained.episodes_done:,} episodes ({trained.transitions:,} transitions, "
        f"{trained.learning_steps:,} learning steps) in {trained.seconds:.0f} s; "
        f"{trained.goals:,} of them reached the goal; best mean return "
        f"{trained.best_mean_return:.2f} at episode {trained.best_episode}"
    )
    if trained.goals == 0 and trained.episodes_done:
        result.notes.append(
            "note: no training episode reached the goal, so the agents never met its "
            "reward; from the start line (NS modes) of a large map DQN learns to stand "
            "still unless some episodes start elsewhere (--set explore_starts=0.5; README, "
            "'The learners')"
        )
    result.notes.append(f"agents saved in {rec.path / 'agents'} (best, final)")
    if trained.interrupted is not None:
        raise trained.interrupted
    _finish_run(rec, track, result, ["best", "final"], eval_cfg, eval_episodes, replays, progress)
    shutil.rmtree(rec.path / FOLDER, ignore_errors=True)  # a finished run is not resumed
    return result


# --- imitation ------------------------------------------------------------------------


def make_dataset(
    recipe: str,
    *,
    map: str = "barto-big",
    size: int = 100_000,
    seed: int = 0,
    speed_bound: int = DEFAULT_SPEED_BOUND,
    noise: float = NOISE_PROB,
    root: str | Path = "recordings",
    out: str | Path | None = None,
    velocities: str = "reachable",
) -> DatasetResult:
    """One of the paper's expert data sets (Table 2) as Parquet plus a JSON sidecar, by
    default under ``root/datasets/``. ``velocities`` ("reachable" or "start"): how the RV
    recipes sample states (see ``racelog.learners.datasets``)."""
    parsed = datasets.parse_recipe(recipe, velocities)
    _positive("size", size)
    track = load_map(map)
    _check_model(track, speed_bound, noise)
    path = (
        Path(out)
        if out
        else datasets.default_path(Path(root), track, parsed.name, size, seed, parsed.velocities)
    )
    if path.suffix != ".parquet" or path.is_dir():
        raise RacelogError(
            f"--out {path} is not a .parquet file name (a .json sidecar goes beside it)"
        )
    t0 = time.perf_counter()
    counts = datasets.make(track, parsed, size, seed, path, speed_bound, noise)
    return DatasetResult(path, parsed.name, track.name, counts, time.perf_counter() - t0)


def _dataset(
    spec: str, track: Track, size: int, seed: int, speed_bound, noise, root, notes, velocities
):
    """A data set file, or a recipe name generated on the fly (once) under ROOT/datasets."""
    path = Path(spec)
    if not spec.strip() or path.is_dir():
        raise RacelogError(
            f"unknown data set {spec!r}: give a file or a recipe ({', '.join(datasets.RECIPES)})"
        )
    if not path.exists() and spec.upper() in datasets.RECIPES:
        recipe = datasets.parse_recipe(spec, velocities)
        path = datasets.default_path(Path(root), track, recipe.name, size, seed, recipe.velocities)
        if not path.is_file() or _sampled_otherwise(path, recipe):
            datasets.make(track, recipe, size, seed, path, speed_bound, noise)
            notes.append(f"generated data set {path}")
    elif not path.exists():
        raise RacelogError(
            f"unknown data set {spec!r}: give a file or a recipe ({', '.join(datasets.RECIPES)})"
        )
    return datasets.load(path, track)


# The options of record_imitation each learner uses; a value given to another is refused.
LEARNER_OPTIONS = {
    "lr": (),
    "lda": (),
    "mlp": ("epochs",),
    "dagger": ("epochs", "iterations", "dagger_states"),
}


def _refuse_others(learner: str, **given: int | None) -> None:
    """One line for an option the learner has no use for (it would be recorded, and do
    nothing)."""
    for option, value in given.items():
        if value is not None and option not in LEARNER_OPTIONS[learner]:
            users = [k for k, v in LEARNER_OPTIONS.items() if option in v]
            flag = "--" + option.replace("_", "-")
            raise RacelogError(
                f"{learner} has no {flag} (it is an option of {' and '.join(users)})"
            )


def _sampled_otherwise(path: Path, recipe: datasets.Recipe) -> bool:
    """A data set file under the recipe's default name that was sampled another way (one
    written before the reachable sampling existed): made anew rather than reused."""
    try:
        meta = json.loads(datasets.sidecar(path).read_text())
    except (OSError, ValueError):
        return False  # datasets.load says what is wrong with it
    return isinstance(meta, dict) and datasets.recipe_of(meta).velocities != recipe.velocities


def record_imitation(
    learner: str,
    dataset: str | Path,
    *,
    map: str = "barto-big",
    size: int = 100_000,
    velocities: str = "reachable",
    epochs: int | None = None,
    iterations: int | None = None,
    dagger_states: int | None = None,
    val_episodes: int | None = None,
    seed: int | None = None,
    settings: str | Sequence[str] | None = None,
    eval_episodes: int | None = None,
    replays: int = 0,
    speed_bound: int = DEFAULT_SPEED_BOUND,
    noise: float = NOISE_PROB,
    root: str | Path = "recordings",
    name: str | None = None,
    tags: dict[str, str] | None = None,
    config: Config = None,
    config_file: str | Path | None = None,
    live: bool | str = False,
    progress: bool = True,
) -> RunResult:
    """Train an imitation learner (lr, lda, mlp, dagger) on an expert data set (a file or a
    recipe, generated with ``velocities`` sampling), record it, pick its best snapshot on
    the validation seed, evaluate it.

    Every ``BCConfig``, ``DAggerConfig``, ``LinearConfig`` and ``EvalOptions`` field is
    settable as in ``record_dqn`` (keys ``bc.*``, ``dagger.*``, ``linear.*``, ``eval.*``;
    a bare key names the learner's own section)."""
    import torch

    from racelog.agents.networks import net_policy
    from racelog.learners.imitation import (
        BCConfig,
        BCTrainer,
        DAggerConfig,
        DAggerTrainer,
        LinearConfig,
        train_linear,
    )

    torch.set_num_threads(1)
    if learner not in IMITATION_LEARNERS:
        raise RacelogError(f"unknown learner {learner!r}: use {', '.join(IMITATION_LEARNERS)}")
    _refuse_others(learner, epochs=epochs, iterations=iterations, dagger_states=dagger_states)
    own = {"lr": "linear", "lda": "linear", "mlp": "bc", "dagger": "dagger"}[learner]
    kinds = {"bc": BCConfig, "dagger": DAggerConfig, "linear": LinearConfig, "eval": EvalOptions}
    sections_of = {own: kinds[own]} | {k: v for k, v in kinds.items() if k != own}
    given = {
        "bc.epochs": epochs,
        "bc.seed": seed,
        "dagger.iterations": iterations,
        "dagger.states_per_iteration": dagger_states,
        "eval.validation_episodes": val_episodes,
        "eval.episodes": eval_episodes,
        "eval.settings": settings,
    }
    sections, sources = _configs(sections_of, given, config, config_file)
    bc_cfg, dagger_cfg, opts = sections["bc"], sections["dagger"], sections["eval"]
    seed = bc_cfg.seed
    for flag, value in (
        ("eval.validation_episodes", opts.validation_episodes),
        ("bc.epochs", bc_cfg.epochs),
        ("dagger.iterations", dagger_cfg.iterations),
        ("dagger.states_per_iteration", dagger_cfg.states_per_iteration),
        ("size", size),
    ):
        _positive(flag, value)
    track = load_map(map)
    _check_model(track, speed_bound, noise)
    eval_cfg = _eval_config(opts, seed, speed_bound, noise, zero=True)
    _positive("replays", replays, allow_zero=True)
    eval_episodes = opts.episodes
    notes: list[str] = []
    data = _dataset(str(dataset), track, size, seed, speed_bound, noise, root, notes, velocities)
    val_cfg = eval_cfg.validation(opts.validation_episodes)
    run_config = {
        "map": track.name,
        "learner": learner,
        "dataset": str(data.path),
        "dataset_meta": data.meta,
        "bc": bc_cfg.as_dict(),
        "dagger": asdict(dagger_cfg) if learner == "dagger" else None,
        "linear": asdict(sections["linear"]) if learner in ("lr", "lda") else None,
        "validation": {"episodes": opts.validation_episodes, "seed": val_cfg.seed},
        "eval": {"settings": list(eval_cfg.settings), "episodes": eval_episodes},
    }
    _check_live(live)
    recorder = Recorder(root, learner, run_config, seed, track, name=name, tags=tags)
    with recorder as rec, _live(rec, track, live):
        rec.note(config_sources=sources)
        result = RunResult(rec.run_id, rec.path, learner, notes=notes)
        agents_dir = rec.path / "agents"
        meta = {"run_id": rec.run_id, "learner": learner, "dataset": data.meta.get("recipe")}
        snapshots: list[Agent] = []

        def snapshot(snap: str, net) -> None:
            save_agent(agents_dir / snap, net, track, name=snap, **meta)
            snapshots.append(Agent(snap, net_policy(net, track)))  # arrays as they are now

        if learner in ("lr", "lda"):
            lin = train_linear(
                learner, data.features, data.actions, seed, **asdict(sections["linear"])
            )
            save_linear(agents_dir / "final", lin, track, name="final", **meta)
            agree = float(np.mean(lin.act(data.features, None, 0) == data.actions))
            rec.metrics(learner, 0, train_agreement=agree)
            snapshots.append(Agent("final", lin.act))
        else:
            bc = BCTrainer(track, bc_cfg)
            with _Bars(learner, progress) as bars:
                if learner == "mlp":
                    bc.train(data.features, data.actions, rec, learner, snapshot, bars.update)
                else:
                    recipe = datasets.recipe_of(data.meta)
                    dagger = DAggerTrainer(track, bc, dagger_cfg, recipe, speed_bound, noise, seed)
                    dagger.train(data.features, data.actions, rec, learner, snapshot, bars.update)
        chosen = pick_best(track, snapshots, val_cfg)
        best, scores = chosen.best, chosen.scores
        for suffix in (".pt", ".npz", ".json"):
            src = agents_dir / f"{best}{suffix}"
            if src.is_file():
                shutil.copyfile(src, agents_dir / f"best{suffix}")
        result.selection = {
            "chosen": best,
            "by": "mean goal rate over the settings on the validation seed",
            "validation_goal_rate": scores,
            "validation_goal_rates": chosen.per_setting,
        }
        rec.note(selection=result.selection)
        _record_scores(rec, learner, scores)
        if len(scores) > 1:
            notes.append(f"best snapshot on validation: {best} (mean goal rate {scores[best]:.4f})")
        _finish_run(rec, track, result, ["best"], eval_cfg, eval_episodes, replays, progress)
    return result


def _record_scores(rec: Recorder, learner: str, scores: dict[str, float]) -> None:
    """Each snapshot's validation score as a metric: val_goal_rate at its epoch (0 for a
    linear model), val_goal_rate_iteration at its DAgger iteration."""
    for snap, score in scores.items():
        kind, _, number = snap.partition("-")
        metric = "val_goal_rate_iteration" if kind == "iter" else "val_goal_rate"
        rec.metrics(learner, int(number) if number.isdigit() else 0, **{metric: score})


class _Bars:
    """One progress bar per stage of an imitation learner (pre-training, iterations)."""

    NAMES = {("dagger", "epoch"): "dagger pre-train", ("dagger", "iteration"): "dagger"}

    def __init__(self, learner: str, enabled: bool):
        self.learner, self.enabled, self.bars = learner, enabled, {}

    def update(self, stage: str, done: int, total: int, info: dict) -> None:
        bar = self.bars.get(stage)
        if bar is None:
            for other in self.bars.values():
                other.close()
            desc = self.NAMES.get((self.learner, stage), self.learner)
            bar = self.bars[stage] = _bar(
                total, desc, stage[:5] if stage == "epoch" else "iter", self.enabled
            )
        bar.update(done - bar.n)
        bar.set_postfix(info, refresh=False)

    def __enter__(self) -> _Bars:
        return self

    def __exit__(self, *exc) -> None:
        for bar in self.bars.values():
            bar.close()


PROTOCOLS = {
    "record_dqn": record_dqn,
    "record_imitation": record_imitation,
    "evaluate": evaluate,
    "make_dataset": make_dataset,
}


def call(function: str, kwargs: dict[str, Any]):
    """Run a protocol by name (how a study job or a sweep trial runs one)."""
    if function not in PROTOCOLS:
        raise RacelogError(f"unknown protocol {function!r}: use {', '.join(PROTOCOLS)}")
    return PROTOCOLS[function](**kwargs)


# --- several seeds --------------------------------------------------------------------

SEED_COLUMNS = [
    "agent",
    "setting",
    "seeds",
    "goal_mean",
    "goal_lo",
    "goal_hi",
    "goal_worst",
    "goal_best",
]


@dataclass
class SeedsRunResult:
    """The same run at several seeds: one recorded run each, and the goal rates across them."""

    group: str
    runs: list[RunResult]
    across: list[dict[str, Any]] = field(default_factory=list)  # rows of _seeds_success

    def text(self) -> str:
        lines = [f"{len(self.runs)} runs of {self.group} (tag seeds={self.group}):"]
        for r in self.runs:
            lines.append(f"  {r.run_id}  {r.path}")
        if self.across:
            rows = [tuple(r[c] for c in SEED_COLUMNS) for r in self.across]
            lines.append("goal rate across the seeds (mean, 95% t-interval, worst and best seed):")
            lines.append(format_table(SEED_COLUMNS, rows))
        return "\n".join(lines)


def record_seeds(
    function: str,
    seeds: str | list[int],
    *args: Any,
    name: str | None = None,
    tags: dict[str, str] | None = None,
    **kwargs: Any,
) -> SeedsRunResult:
    """A protocol (``record_dqn``, ``record_imitation``, ``evaluate``) at each seed, one run
    after another: runs NAME-sSEED (or generated ids) tagged ``seeds=NAME``, then each
    agent's goal rate across the seeds (agents named by their label without the run id)."""
    from racelog.configs import parse_seeds
    from racelog.store.runs import new_run_id, validate_name

    if function not in PROTOCOLS:
        raise RacelogError(f"unknown protocol {function!r}: use {', '.join(PROTOCOLS)}")
    seeds = parse_seeds(seeds)
    group = validate_name(name) if name is not None else new_run_id("seeds")
    runs = []
    for seed in seeds:
        runs.append(
            PROTOCOLS[function](
                *args,
                seed=seed,
                name=f"{group}-s{seed}",
                tags=(tags or {}) | {"seeds": group},
                **kwargs,
            )
        )
    result = SeedsRunResult(group, runs)
    if any(r.success for r in runs):
        root = kwargs.get("root", "recordings")
        result.across = query_rows("_seeds_success", root, [r.run_id for r in runs])
    return result

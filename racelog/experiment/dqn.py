"""The DQN run protocol: train in a mode, save `best` and `final`, evaluate them beside
`expert` and `optimal`; a cut run resumes from its newest checkpoint."""

from __future__ import annotations

import contextlib
import shutil
import time
from collections.abc import Sequence
from pathlib import Path

from racelog.agents import exact as exact_eval
from racelog.agents.evaluation import EvalConfig, EvalOptions
from racelog.agents.saved import save_agent
from racelog.errors import RacelogError, first_line
from racelog.experiment.recording import (
    Config,
    RunResult,
    check_live,
    check_model,
    check_positive,
    eval_config,
    finish_run,
    live_view,
    run_configs,
    train_mode,
    training_run_config,
)
from racelog.model.track import Track, load_map
from racelog.progress import progress_bar
from racelog.store.recorder import Recorder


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
    from racelog.learners.configs import DQNConfig
    from racelog.learners.rewards import SHAPINGS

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
    sections, sources = run_configs(
        {"dqn": DQNConfig, "eval": EvalOptions}, given, config, config_file
    )
    cfg, opts = sections["dqn"], sections["eval"]
    check_positive("replays", replays, allow_zero=True)
    cfg.mode = train_mode(cfg.mode)
    if cfg.shaping not in SHAPINGS:
        raise RacelogError(f"unknown shaping {cfg.shaping!r}: use {', '.join(SHAPINGS)}")
    track = load_map(map)
    check_model(track, cfg.speed_bound, cfg.noise_prob)
    eval_cfg = eval_config(opts, cfg.seed, cfg.speed_bound, cfg.noise_prob, zero=True)
    run_config = training_run_config(track, "dqn", cfg, opts, eval_cfg, replays)
    check_live(live)
    with Recorder(root, "dqn", run_config, cfg.seed, track, name=name, tags=tags) as rec:
        rec.note(config_sources=sources)
        with live_view(rec, track, live), _resumable(rec):
            return _train_dqn(rec, track, cfg, eval_cfg, opts.episodes, replays, progress)


@contextlib.contextmanager
def _resumable(rec: Recorder):
    """Ctrl-C or SIGTERM during a DQN run: the message says how to continue it."""
    try:
        yield
    except KeyboardInterrupt as exc:
        exc.add_note(f"continue with: racelog record dqn --resume {rec.run_id} --root {rec.root}")
        raise


def _resume_dqn(root: Path, run_id: str, progress: bool) -> RunResult:
    """Continue a cut DQN run from its newest checkpoint (see ``record_dqn``)."""
    from racelog.learners import checkpoints
    from racelog.learners.configs import DQNConfig
    from racelog.store.runs import (
        effective_status,
        find_run,
        read_manifest,
        run_track,
        writer_alive,
    )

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
        if not writer_alive(manifest):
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
    eval_cfg = eval_config(
        EvalOptions(
            settings=opts["settings"], episodes=opts["episodes"], max_steps=opts["max_steps"]
        ),
        cfg.seed,
        cfg.speed_bound,
        cfg.noise_prob,
        zero=True,
    )
    if meta is not None:  # the checkpoint must fit before anything of the run is cut
        _check_checkpoint(found, track, cfg, meta, arrays)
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


def _check_checkpoint(path: Path, track: Track, cfg, meta: dict, arrays: dict) -> None:
    """A checkpoint restored into a trainer of the run's config; one line if it does not
    fit (tampered with, or of another config)."""
    from racelog.learners.dqn import DQNTrainer

    try:
        DQNTrainer(track, cfg).restore(meta, arrays)
        parts, counts = int(meta["recorder"]["parts"]), dict(meta["recorder"]["counts"])
    except (KeyError, ValueError, TypeError, IndexError, RuntimeError) as exc:
        raise RacelogError(
            f"{path}: the checkpoint does not fit the run ({first_line(exc)})"
        ) from None
    if parts < 0 or not all(isinstance(v, int) and v >= 0 for v in counts.values()):
        raise RacelogError(f"{path}: the checkpoint's recorder state is {meta['recorder']!r}"[:300])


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
    import torch

    from racelog.learners.checkpoints import FOLDER, Checkpoints
    from racelog.learners.dqn import DQNTrainer
    from racelog.learners.exact_curve import CURVE_SETTINGS, ExactCurve

    torch.set_num_threads(1)  # small batches: one thread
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
    with progress_bar(cfg.episodes, f"dqn {cfg.mode}", "ep", progress) as bar:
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
            "still unless some episodes start elsewhere (--set explore_starts=0.5; "
            "docs/learners.md)"
        )
    result.notes.append(f"agents saved in {rec.path / 'agents'} (best, final)")
    if trained.interrupted is not None:
        raise trained.interrupted
    finish_run(rec, track, result, ["best", "final"], eval_cfg, eval_episodes, replays, progress)
    shutil.rmtree(rec.path / FOLDER, ignore_errors=True)  # a finished run is not resumed
    return result

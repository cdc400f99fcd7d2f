"""The Stable-Baselines3 run protocol: PPO, DQN or A2C trained on the map in a training
mode (racelog.integrations.sb3), every episode recorded, `best` and `final` evaluated
beside `expert` and `optimal` as racelog's own learners are."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from racelog.agents.evaluation import EvalOptions
from racelog.experiment.recording import (
    Config,
    RunResult,
    check_model,
    check_positive,
    eval_config,
    finish_run,
    run_configs,
    train_mode,
    training_run_config,
)
from racelog.extras import require
from racelog.model.track import load_map
from racelog.progress import progress_bar
from racelog.store.recorder import Recorder


def record_sb3(
    *,
    algo: str | None = None,
    map: str = "barto-big",
    mode: str | None = None,
    timesteps: int | None = None,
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
    progress: bool = True,
) -> RunResult:
    """Train a Stable-Baselines3 algorithm (``racelog[sb3]``), record every episode,
    save `best` (the paper's rule) and `final`, and evaluate them beside `expert` and
    `optimal`. Every ``SB3Config`` and ``EvalOptions`` field is settable as for DQN."""
    require("sb3", "record sb3")
    import torch

    from racelog.integrations import sb3

    torch.set_num_threads(1)
    given = {
        "sb3.algo": algo,
        "sb3.mode": mode,
        "sb3.timesteps": timesteps,
        "sb3.seed": seed,
        "sb3.speed_bound": speed_bound,
        "sb3.noise_prob": noise,
        "eval.episodes": eval_episodes,
        "eval.settings": settings,
    }
    sections, sources = run_configs(
        {"sb3": sb3.SB3Config, "eval": EvalOptions}, given, config, config_file
    )
    cfg, opts = sections["sb3"], sections["eval"]
    check_positive("replays", replays, allow_zero=True)
    cfg.mode = train_mode(cfg.mode)
    track = load_map(map)
    check_model(track, cfg.speed_bound, cfg.noise_prob)
    eval_cfg = eval_config(opts, cfg.seed, cfg.speed_bound, cfg.noise_prob, zero=True)
    run_config = training_run_config(track, "sb3", cfg, opts, eval_cfg, replays)
    with Recorder(root, "sb3", run_config, cfg.seed, track, name=name, tags=tags) as rec:
        rec.note(config_sources=sources)
        with progress_bar(cfg.timesteps, f"{cfg.algo} {cfg.mode}", "move", progress) as bar:

            def report(moves: int, episodes: int) -> None:
                bar.update(moves)
                bar.set_postfix(episodes=episodes, refresh=False)

            training = sb3.train(track, cfg, rec, report)
        rec.note(training=training)
        result = RunResult(rec.run_id, rec.path, "sb3", training=training)
        best = training["best_mean_return_100"]
        best = "none (no 100 episodes)" if best is None else f"{best:.2f}"
        result.notes.append(
            f"trained {cfg.algo} {training['transitions']:,} moves ({training['episodes']:,} "
            f"episodes, {training['goal_episodes']:,} reached the goal) in "
            f"{training['seconds']:.0f} s; best mean return {best} at episode "
            f"{training['best_at_episode']}"
        )
        result.notes.append(f"agents saved in {rec.path / 'agents'} (best.zip, final.zip)")
        names = ["best", "final"] if (rec.path / "agents" / "best.zip").is_file() else ["final"]
        finish_run(
            rec, track, result, names, eval_cfg, opts.episodes, replays, progress, trust=True
        )
    return result

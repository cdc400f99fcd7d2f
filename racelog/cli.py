"""The ``racelog`` command line. Every bad input ends as one line on stderr and exit code 2."""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence

import numpy as np

from racelog import __version__
from racelog.errors import RacelogError
from racelog.model.physics import NOISE_PROB
from racelog.model.settings import DEFAULT_SPEED_BOUND, EVAL_SETTINGS, parse_setting
from racelog.model.track import load_map, shipped_maps


def cmd_maps(args: argparse.Namespace) -> int:
    """List the shipped maps."""
    print(f"{'name':<20} {'size':>7} {'start':>5} {'goal':>5} {'free':>5}")
    for name in shipped_maps():
        t = load_map(name)
        print(
            f"{name:<20} {t.height:>3}x{t.width:<3} {len(t.start_cells):>5} "
            f"{len(t.goal_cells):>5} {len(t.spawn_cells):>5}"
        )
    return 0


def cmd_map(args: argparse.Namespace) -> int:
    """Show a map and what the exact oracle says about it."""
    from racelog.model.planning import UNREACHABLE, Oracle

    track = load_map(args.map)
    setting = parse_setting(args.setting, args.speed_bound, args.noise)
    print(f"{track.name}: {track.height} rows x {track.width} columns, sha256 {track.sha256[:12]}")
    print(track.render())
    t0 = time.perf_counter()
    initial = setting.initial_states(track)
    oracle = Oracle.build(track, initial, noise_prob=args.noise)
    took = time.perf_counter() - t0
    steps = oracle.steps_to_goal(initial)
    solvable = steps < UNREACHABLE
    print(f"\noracle over states reachable from {setting.name} starts ({took:.2f} s):")
    print(f"  reachable states           {oracle.n_states:,}")
    print(f"  dead states                {int(oracle.dead.sum()):,}")
    print(f"  initial states             {len(initial):,} ({int(solvable.sum()):,} can reach goal)")
    if solvable.any():
        print(
            f"  optimal steps from starts  min {steps[solvable].min()}, "
            f"mean {steps[solvable].mean():.2f}, max {steps[solvable].max()}"
        )
    prob = oracle.goal_probability(initial)
    print(
        f"  max goal probability (noise {args.noise}) mean {prob.mean():.6f}, min {prob.min():.6f}"
    )
    return 0


def _split_settings(text: str) -> list[str]:
    names = [t.strip() for t in text.split(",") if t.strip()]
    for name in names:
        parse_setting(name)  # raises a one-line error for unknown names
    if any(len(n.split("-")) != 3 for n in names):
        raise RacelogError(f"--settings takes evaluation settings like NS-ZV-D, got {text!r}")
    return [parse_setting(n).name for n in names]


def _eval_config(
    args: argparse.Namespace, episodes: int, flag: str = "--episodes", allow_zero: bool = False
):
    """The evaluation protocol's config from a command's options (0 episodes: no evaluation)."""
    from racelog.agents.evaluation import EvalConfig

    if episodes < (0 if allow_zero else 1):
        raise RacelogError(f"{flag} must be {'>= 0' if allow_zero else 'positive'}, got {episodes}")
    return EvalConfig(
        settings=_split_settings(args.settings),
        episodes=max(episodes, 1),
        seed=args.seed,
        speed_bound=args.speed_bound,
        noise_prob=args.noise,
    )


def _evaluate_and_print(track, agents, cfg, rec) -> None:
    """The evaluation protocol on the given agents into ``rec``, then the success table."""
    from tqdm import tqdm

    from racelog.agents.evaluation import evaluate
    from racelog.store.queries import format_table, run_query

    with tqdm(total=len(cfg.settings) * len(agents), desc="eval", unit="agent-setting") as bar:
        evaluate(track, agents, cfg, rec, progress=bar.update)
    rec.flush()
    success = _query_text("success_rate").rstrip().rstrip(";")
    sql = f"SELECT * FROM ({success}) WHERE phase = 'eval'"
    columns, rows = run_query(sql, rec.root, [rec.run_id])
    keep = ["agent", "setting", "n", "goal_rate", "crash_rate", "timeout_rate"]
    idx = [columns.index(c) for c in keep]
    print(format_table(keep, [tuple(r[i] for i in idx) for r in rows]))


def _evaluate_run_agents(rec, track, args, eval_cfg, names: list[str]) -> None:
    """How every run ends: its agents beside expert and optimal, the table, the replays.

    With --eval-episodes 0 the run ends untested (a study evaluates its agents together).
    """
    from racelog.agents.saved import resolve_agent

    if args.eval_episodes == 0:
        print("no evaluation (--eval-episodes 0)")
        return
    specs = [f"{rec.run_id}:{n}" for n in names] + ["expert", "optimal"]
    agents = [
        resolve_agent(a, track, rec.root, args.speed_bound, args.noise, args.seed) for a in specs
    ]
    _evaluate_and_print(track, agents, eval_cfg, rec)
    _write_replays(rec, track, args.replays)


def _write_replays(rec, track, k: int) -> None:
    """Replays of the first k evaluation episodes per agent and setting into RUN/replays."""
    from racelog.views import replay

    if k <= 0:
        return
    rec.flush()
    episodes = replay.select_episodes(rec.path, "eval", where=f"episode < {int(k)}")
    replay.write_episodes(
        track, [(rec.path / "replays" / f"{ep.label}.rrd", ep) for ep in episodes]
    )
    print(f"wrote {len(episodes)} replays to {rec.path / 'replays'} (open with: rerun FILE.rrd)")


def _query_text(name: str) -> str:
    from racelog.store.queries import QUERIES_DIR

    return (QUERIES_DIR / f"{name}.sql").read_text()


def cmd_eval(args: argparse.Namespace) -> int:
    """Evaluate agents on the paper's settings with shared initial states and noise, recorded."""
    from racelog.agents.saved import resolve_agent
    from racelog.store.recorder import Recorder

    track = load_map(args.map)
    cfg = _eval_config(args, args.episodes)
    agents = [
        resolve_agent(a, track, args.root, args.speed_bound, args.noise, args.seed)
        for a in args.agent
    ]
    config = {
        "map": track.name,
        "agents": args.agent,
        "settings": list(cfg.settings),
        "episodes": args.episodes,
        "max_steps": cfg.max_steps,
        "speed_bound": args.speed_bound,
        "noise_prob": args.noise,
    }
    with Recorder(args.root, "eval", config, args.seed, track, name=args.name) as rec:
        _evaluate_and_print(track, agents, cfg, rec)
        _write_replays(rec, track, args.replays)
    print(f"recorded run {rec.run_id} in {rec.path}")
    return 0


def cmd_record_dqn(args: argparse.Namespace) -> int:
    """Train DQN as in the paper, record every episode, evaluate it beside expert and optimal."""
    import torch
    from tqdm import tqdm

    from racelog.agents.saved import save_agent
    from racelog.learners.dqn import DQNConfig, DQNTrainer
    from racelog.store.recorder import Recorder

    torch.set_num_threads(1)
    if args.episodes < 1:
        raise RacelogError(f"--episodes must be positive, got {args.episodes}")
    mode = parse_setting(args.mode)
    if mode.random_velocity or len(args.mode.split("-")) != 2:
        raise RacelogError(f"unknown mode {args.mode!r}: use NS-D, NS-N, RS-D or RS-N")
    track = load_map(args.map)
    cfg = DQNConfig(
        mode=mode.name.replace("-ZV", ""),
        episodes=args.episodes,
        seed=args.seed,
        num_envs=args.num_envs,
        noise_prob=args.noise,
        speed_bound=args.speed_bound,
    )
    eval_cfg = _eval_config(args, args.eval_episodes, "--eval-episodes", allow_zero=True)
    config = {
        "map": track.name,
        "dqn": cfg.as_dict(),
        "eval": {
            "settings": list(eval_cfg.settings),
            "episodes": args.eval_episodes,
            "max_steps": eval_cfg.max_steps,
            "agents": ["best", "final", "expert", "optimal"],
        },
    }
    with Recorder(args.root, "dqn", config, args.seed, track, name=args.name) as rec:
        trainer = DQNTrainer(track, cfg)
        bar = tqdm(total=cfg.episodes, desc=f"dqn {cfg.mode}", unit="ep")

        def progress(k: int, eps: float, mean: float, goal_rate: float) -> None:
            bar.update(k)
            bar.set_postfix(
                eps=f"{eps:.4f}", ret100=f"{mean:.1f}", goal100=f"{goal_rate:.2f}", refresh=False
            )

        with bar:
            result = trainer.train(rec, progress)
        for name, net in (("best", result.best), ("final", result.final)):
            save_agent(
                rec.path / "agents" / name,
                net,
                track,
                run_id=rec.run_id,
                name=name,
                trained_episodes=result.episodes_done,
            )
        rec.note(
            training={
                "episodes": result.episodes_done,
                "transitions": result.transitions,
                "learning_steps": result.learning_steps,
                "seconds": round(result.seconds, 2),
                "best_mean_return_100": result.best_mean_return,
                "best_at_episode": result.best_episode,
                "goal_episodes": result.goals,
            }
        )
        print(
            f"trained {result.episodes_done:,} episodes ({result.transitions:,} transitions, "
            f"{result.learning_steps:,} learning steps) in {result.seconds:.0f} s; "
            f"{result.goals:,} of them reached the goal; best mean return "
            f"{result.best_mean_return:.2f} at episode {result.best_episode}"
        )
        if result.goals == 0 and result.episodes_done:
            print(
                "note: no training episode reached the goal, so the agents never met its "
                "reward; from the start line (NS modes) of a large map DQN learns to stand "
                "still (README, Learners: 'What we saw')"
            )
        print(f"agents saved in {rec.path / 'agents'} (best, final)")
        if result.interrupted:
            raise KeyboardInterrupt
        _evaluate_run_agents(rec, track, args, eval_cfg, ["best", "final"])
    print(f"recorded run {rec.run_id} in {rec.path}")
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    """Render recorded episodes of a run to rerun .rrd files (open them with `rerun FILE.rrd`)."""
    from pathlib import Path

    from racelog.store.runs import find_run, read_manifest
    from racelog.views import replay

    if args.compare:
        return _replay_compare(args)
    run = find_run(args.root, args.run)
    track = _run_track(read_manifest(run / "run.json"))
    if args.training:
        out = Path(args.out) if args.out else run / "replays" / "training.rrd"
        replay.write_training(out, run)
        print(f"wrote {out}  (open with: rerun {out})")
        return 0
    episodes = replay.select_episodes(
        run, args.phase, args.agent, args.setting, args.episode, args.where, args.limit
    )
    if not episodes:
        if args.episode:
            have = replay.episode_range(run, args.phase, args.agent, args.setting)
            raise RacelogError(
                f"no episode {', '.join(map(str, args.episode))} of run {args.run} matches the "
                f"filters (episodes there: {have})"
            )
        raise RacelogError(f"no episode of run {args.run} matches the filters")
    if args.out and len(episodes) == 1 and args.out.endswith(".rrd"):
        paths = [Path(args.out)]
    else:
        folder = Path(args.out) if args.out else run / "replays"
        paths = [folder / f"{ep.label}.rrd" for ep in episodes]
    for path in {p.parent for p in paths}:
        path.mkdir(parents=True, exist_ok=True)
    replay.write_episodes(track, list(zip(paths, episodes, strict=True)))
    where = paths[0] if len(paths) == 1 else paths[0].parent
    print(f"wrote {len(paths)} replay file(s) to {where}  (open with: rerun {paths[0]})")
    return 0


def _run_track(manifest: dict):
    """The map a run was recorded on, checked against its sha256."""
    info = manifest.get("map") or {}
    track = load_map(info.get("name", "barto-big"))
    if info.get("sha256") and info["sha256"] != track.sha256:
        raise RacelogError(
            f"run {manifest['run_id']} used a map {info['name']!r} whose text differs from "
            f"the one found now (sha256 {info['sha256'][:12]})"
        )
    return track


def _replay_compare(args: argparse.Namespace) -> int:
    """Overlay one evaluation episode of several runs or agents, the expert's in black."""
    from pathlib import Path

    from racelog.store.runs import find_run, read_manifest
    from racelog.views import replay

    if not args.setting or not args.episode or len(args.episode) != 1:
        raise RacelogError("--compare needs --setting S and exactly one --episode N")
    episodes, track = [], None
    for spec in [args.run, *args.compare]:
        run_id, _, agent = spec.partition(":")
        run = find_run(args.root, run_id)
        track = track or _run_track(read_manifest(run / "run.json"))
        for ep in replay.select_episodes(run, "eval", None, args.setting, args.episode):
            wanted = not agent or ep.agent in (agent, f"{run_id}:{agent}")
            if wanted and all((e.run_id, e.agent) != (ep.run_id, ep.agent) for e in episodes):
                episodes.append(ep)
    if not episodes:
        raise RacelogError(f"no eval episode {args.episode[0]} in setting {args.setting} there")
    start = tuple(int(episodes[0].cols[c][0]) for c in ("x", "y", "vx", "vy"))
    expert = replay.expert_episode(track, start, args.setting, args.episode[0])
    default = find_run(args.root, args.run.partition(":")[0]) / "replays"
    out = (
        Path(args.out) if args.out else default / f"compare-{args.setting}-ep{args.episode[0]}.rrd"
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    replay.write_compare(out, track, episodes, expert)
    print(f"wrote {out} ({len(episodes)} episodes + the expert's optimal trajectory)")
    return 0


def cmd_dataset(args: argparse.Namespace) -> int:
    """Generate one of the paper's expert data sets (Table 2) as Parquet plus a JSON sidecar."""
    import time
    from pathlib import Path

    from racelog.learners import datasets

    recipe = datasets.parse_recipe(args.recipe)
    track = load_map(args.map)
    out = (
        Path(args.out)
        if args.out
        else datasets.default_path(Path(args.root), track, recipe.name, args.size, args.seed)
    )
    t0 = time.perf_counter()
    cols, counts = datasets.generate(
        track, recipe, args.size, args.seed, args.speed_bound, args.noise
    )
    meta = {
        "recipe": recipe.name,
        "map": {"name": track.name, "sha256": track.sha256},
        "seed": args.seed,
        "size": args.size,
        "speed_bound": args.speed_bound,
        "counts": counts,
    }
    datasets.write(out, cols, meta)
    print(
        f"wrote {counts['rows']:,} rows of {recipe.name} on {track.name} to {out} "
        f"in {time.perf_counter() - t0:.1f} s (sampled {counts['sampled']:,}, left out "
        f"{counts['unsolvable_skipped']:,} with no path to the goal"
        + (f", {counts['not_unique_skipped']:,} not unique" if recipe.unique else "")
        + ")"
    )
    return 0


def _resolve_dataset(spec: str, track, args):
    """A data set file, or a recipe name generated on the fly (once) under ROOT/datasets."""
    from pathlib import Path

    from racelog.learners import datasets

    path = Path(spec)
    if not path.exists() and spec.upper() in datasets.RECIPES:
        path = datasets.default_path(Path(args.root), track, spec.upper(), args.size, args.seed)
        if not path.is_file():
            cols, counts = datasets.generate(
                track,
                datasets.parse_recipe(spec),
                args.size,
                args.seed,
                args.speed_bound,
                args.noise,
            )
            datasets.write(
                path,
                cols,
                {
                    "recipe": spec.upper(),
                    "map": {"name": track.name, "sha256": track.sha256},
                    "seed": args.seed,
                    "size": args.size,
                    "speed_bound": args.speed_bound,
                    "counts": counts,
                },
            )
            print(f"generated data set {path}")
    elif not path.exists():
        raise RacelogError(
            f"unknown data set {spec!r}: give a file or a recipe ({', '.join(datasets.RECIPES)})"
        )
    return datasets.load(path, track)


def cmd_record_imitation(args: argparse.Namespace) -> int:
    """Train an imitation learner on an expert data set, record it, evaluate its best snapshot."""
    import shutil

    import torch
    from tqdm import tqdm

    from racelog.agents.saved import save_agent, save_linear
    from racelog.learners.imitation import (
        BCConfig,
        BCTrainer,
        DAggerConfig,
        DAggerTrainer,
        net_policy,
        train_linear,
    )
    from racelog.store.recorder import Recorder

    torch.set_num_threads(1)
    learner = args.learner
    for flag, value in (
        ("--val-episodes", args.val_episodes),
        ("--epochs", args.epochs),
        ("--iterations", args.iterations),
        ("--dagger-states", args.dagger_states),
        ("--size", args.size),
    ):
        if value < 1:
            raise RacelogError(f"{flag} must be positive, got {value}")
    track = load_map(args.map)
    eval_cfg = _eval_config(args, args.eval_episodes, "--eval-episodes", allow_zero=True)
    data = _resolve_dataset(args.dataset, track, args)
    bc_cfg = BCConfig(epochs=args.epochs, seed=args.seed)
    dagger_cfg = DAggerConfig(iterations=args.iterations, states_per_iteration=args.dagger_states)
    config = {
        "map": track.name,
        "learner": learner,
        "dataset": str(data.path),
        "dataset_meta": data.meta,
        "bc": bc_cfg.as_dict(),
        "dagger": vars(dagger_cfg) if learner == "dagger" else None,
        "validation": {"episodes": args.val_episodes, "seed": args.seed + 1_000_003},
        "eval": {"settings": list(eval_cfg.settings), "episodes": args.eval_episodes},
    }
    with Recorder(args.root, learner, config, args.seed, track, name=args.name) as rec:
        agents_dir = rec.path / "agents"
        snapshots = []  # (name, policy)
        meta = {"run_id": rec.run_id, "learner": learner, "dataset": data.meta.get("recipe")}
        if learner in ("lr", "lda"):
            lin = train_linear(learner, data.features, data.actions, args.seed)
            save_linear(agents_dir / "final", lin, track, name="final", **meta)
            agree = float(np.mean(lin.act(data.features, None, 0) == data.actions))
            rec.metrics(learner, 0, train_agreement=agree)
            snapshots.append(("final", lin.act))
        else:
            bc = BCTrainer(track, bc_cfg)
            feats, acts = data.features, data.actions
            with tqdm(
                total=bc_cfg.epochs,
                desc=f"{learner} pre-train" if learner == "dagger" else learner,
                unit="epoch",
            ) as bar:
                for e in range(1, bc_cfg.epochs + 1):
                    loss = bc.epoch(feats, acts)
                    rec.metrics(
                        learner,
                        e,
                        loss=loss,
                        agreement=bc.agreement(feats, acts),
                        data_size=len(acts),
                    )
                    if learner == "mlp":
                        name = f"epoch-{e:02d}"
                        save_agent(agents_dir / name, bc.net, track, name=name, **meta)
                        snapshots.append((name, net_policy(_copy_net(bc.net), track)))
                    bar.update(1)
                    bar.set_postfix(loss=f"{loss:.4f}", refresh=False)
            if learner == "dagger":
                dagger = DAggerTrainer(
                    track,
                    bc,
                    dagger_cfg,
                    data.meta.get("recipe", "RS-RV")[:5],
                    args.speed_bound,
                    args.noise,
                    args.seed,
                )
                with tqdm(total=dagger_cfg.iterations, desc="dagger", unit="iter") as bar:
                    for it in range(1, dagger_cfg.iterations + 1):
                        states, agree, skipped = dagger.collect(rec)
                        feats = np.concatenate([feats, dagger.features.of_states(states)])
                        acts = np.concatenate([acts, dagger.label(states)])
                        for _ in range(dagger_cfg.epochs_per_iteration):
                            loss = bc.epoch(feats, acts)
                        rec.metrics(
                            learner,
                            it,
                            iteration_loss=loss,
                            rollout_agreement=agree,
                            iteration_data_size=len(acts),
                            unsolvable_left_out=skipped,
                        )
                        name = f"iter-{it:02d}"
                        save_agent(agents_dir / name, bc.net, track, name=name, **meta)
                        snapshots.append((name, net_policy(_copy_net(bc.net), track)))
                        bar.update(1)
                        bar.set_postfix(agree=f"{agree:.3f}", data=len(acts), refresh=False)
        best, scores = _select_snapshot(track, snapshots, args, eval_cfg)
        for suffix in (".pt", ".npz", ".json"):
            src = agents_dir / f"{best}{suffix}"
            if src.is_file():
                shutil.copyfile(src, agents_dir / f"best{suffix}")
        rec.note(
            selection={
                "chosen": best,
                "by": "mean goal rate over the settings on the validation seed",
                "validation_goal_rate": scores,
            }
        )
        if len(scores) > 1:
            print(f"best snapshot on validation: {best} (mean goal rate {scores[best]:.4f})")
        _evaluate_run_agents(rec, track, args, eval_cfg, ["best"])
    print(f"recorded run {rec.run_id} in {rec.path}")
    return 0


def _copy_net(net):
    import copy

    return copy.deepcopy(net).eval()


def _select_snapshot(track, snapshots, args, eval_cfg):
    """Mean goal rate of each snapshot on the validation seed (not recorded); the best name."""
    from dataclasses import replace

    from racelog.agents.evaluation import evaluate
    from racelog.agents.policy import Agent

    if len(snapshots) == 1:
        return snapshots[0][0], {snapshots[0][0]: float("nan")}
    cfg = replace(eval_cfg, episodes=args.val_episodes, seed=args.seed + 1_000_003)
    scores = {}
    for name, policy in snapshots:
        res = evaluate(track, [Agent(name, policy)], cfg)
        scores[name] = float(np.mean([np.mean(v["outcome"] == 1) for v in res.values()]))
    best = max(scores, key=lambda k: (scores[k], k))
    return best, scores


def cmd_study(args: argparse.Namespace) -> int:
    """Run the paper's whole study on a map as parallel jobs: train every method, pick one
    agent per method on a validation seed, evaluate the picks beside expert and optimal."""
    import os

    from tqdm import tqdm

    from racelog.experiment import study as st
    from racelog.store.runs import now_iso

    if args.jobs is not None and args.jobs < 1:
        raise RacelogError(f"--jobs must be positive, got {args.jobs}")
    if args.resume:
        study = st.Study.load(args.root, args.resume)
        study.manifest["status"] = "running"
        study.manifest.setdefault("resumed_at", []).append(now_iso())
    else:
        cfg = st.StudyConfig(args.map, args.scale, args.seed, args.root)
        load_map(cfg.map)  # a bad map fails here, before any job starts
        study = st.Study.create(cfg, args.argv, args.name)
    cfg = study.config
    study.manifest["backend"] = args.backend
    study.save()
    print(
        f"study {study.study_id}: {cfg.scale} scale on {cfg.map}, seed {cfg.seed}, "
        f"manifest {study.dir / 'study.json'}"
    )
    if args.backend == "ray":
        backend = st.RayBackend(args.jobs, args.ray_address)
    else:
        backend = st.LocalBackend(args.jobs or os.cpu_count() or 1)
    n_jobs = len(st.training_jobs(cfg, study.study_id, load_map(cfg.map))) + 2
    bar = tqdm(total=n_jobs, desc=f"study {cfg.scale}", unit="job")

    def progress(name: str, entry: dict) -> None:
        bar.update(1)
        secs = entry.get("seconds")
        bar.write(f"  {name:<22} {entry['status']:<9}" + (f" {secs:7.1f} s" if secs else ""))

    try:
        with bar:
            st.run_study(study, backend, progress)
    finally:
        backend.close(cancel=True)
    _print_study(study)
    return 0


def _print_study(study) -> None:
    from racelog.store.queries import format_table, run_query

    rows = [
        (m, p["candidate"], round(p["validation_goal_rate"], 4))
        for m, p in study.manifest["picks"].items()
    ]
    print("picked on validation (mean goal rate over the settings):")
    print(format_table(["method", "agent", "validation_goal_rate"], rows))
    cols, rows = run_query(
        "PIVOT (SELECT agent, setting, round(avg(CASE WHEN outcome = 'goal' THEN 1.0 ELSE 0.0 "
        "END), 4) AS goal FROM episodes WHERE phase = 'eval' GROUP BY ALL) "
        "ON setting USING first(goal) ORDER BY agent",
        study.root,
        [study.manifest["eval_run"]],
    )
    print("goal rate per setting:")
    print(format_table(cols, rows))
    print(
        f"study {study.study_id} finished: runs under {study.root}, manifest "
        f"{study.dir / 'study.json'}"
    )
    print(f"report: racelog report {study.study_id} --root {study.root} --out report/")


def cmd_report(args: argparse.Namespace) -> int:
    """Write a finished study's report: report.md, report.json and PNG figures, every number
    from the SQL in queries/ over its recorded runs."""
    from racelog.views.report import print_summary, write_report

    path = write_report(args.root, args.study, args.out)
    print_summary(path)
    print(f"wrote {path} and its figures in {path.parent}")
    return 0


def cmd_runs(args: argparse.Namespace) -> int:
    """List the runs under a recordings root."""
    from datetime import datetime

    from racelog.store.runs import list_runs

    runs = list_runs(args.root)
    if not runs:
        print(f"no runs under {args.root}")
        return 0
    print(f"{'run_id':<40} {'kind':<8} {'status':<12} {'episodes':>9} {'started':<20} duration")
    for m in runs:
        start, end = m.get("started_at"), m.get("finished_at") or m.get("heartbeat_at")
        dur = ""
        if start and end:
            secs = (datetime.fromisoformat(end) - datetime.fromisoformat(start)).total_seconds()
            dur = f"{secs:.0f} s"
        episodes = (m.get("counts") or {}).get("episodes", 0)
        print(
            f"{m['run_id']:<40} {m.get('kind', ''):<8} {m.get('status', ''):<12} "
            f"{episodes:>9} {(start or '')[:19]:<20} {dur}"
        )
    return 0


def cmd_query(args: argparse.Namespace) -> int:
    """Run a query from queries/ (or SQL text) over a recordings root."""
    import csv
    import json

    from racelog.store.queries import format_table, run_query

    columns, rows = run_query(args.name, args.root, args.run)
    if args.format == "csv":
        writer = csv.writer(sys.stdout)
        writer.writerow(columns)
        writer.writerows(rows)
    elif args.format == "json":
        print(json.dumps([dict(zip(columns, r, strict=True)) for r in rows], default=str, indent=1))
    else:
        print(format_table(columns, rows))
    return 0


def _run_args(p: argparse.ArgumentParser) -> None:
    """Options every recorded run takes."""
    p.add_argument("--map", default="barto-big", help="shipped name or path (barto-big)")
    p.add_argument(
        "--settings",
        default=",".join(EVAL_SETTINGS),
        help="comma-separated evaluation settings (all six)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the run (0)")
    p.add_argument("--root", default="recordings", help="recordings root (recordings)")
    p.add_argument("--name", help="run id to use instead of a generated one")
    p.add_argument("--speed-bound", type=int, default=DEFAULT_SPEED_BOUND, help="B of RV (5)")
    p.add_argument("--noise", type=float, default=NOISE_PROB, help="noise probability (0.1)")
    p.add_argument(
        "--replays",
        type=int,
        default=0,
        metavar="K",
        help="write .rrd replays of the first K eval episodes per agent and setting",
    )


def _record_args(p: argparse.ArgumentParser) -> None:
    """Options of the record commands: the run's, plus its final evaluation size."""
    _run_args(p)
    p.add_argument(
        "--eval-episodes",
        type=int,
        default=10_000,
        help="evaluation episodes per setting (10000; 0 = train only, no evaluation)",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="racelog",
        description="Run, record, query and replay learning experiments on the Racetrack "
        "benchmark (deep Q-learning vs imitation of an optimal A* expert).",
        epilog="typical use:\n"
        "  racelog record dqn --mode RS-N            train, record, evaluate (recordings/RUN_ID)\n"
        "  racelog record dagger --dataset RS-RV     imitation of the A* expert\n"
        "  racelog runs                              what has been recorded\n"
        "  racelog query success_rate                SQL in queries/ over all runs\n"
        "  racelog replay RUN_ID --episode 0         .rrd files; open with: rerun FILE.rrd\n"
        "'racelog COMMAND --help' explains each command.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"racelog {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    p = sub.add_parser("maps", help="list the shipped maps", description=cmd_maps.__doc__)
    p.set_defaults(func=cmd_maps)

    p = sub.add_parser(
        "map", help="show a map and its exact oracle facts", description=cmd_map.__doc__
    )
    p.add_argument("map", nargs="?", default="barto-big", help="shipped name or path (barto-big)")
    p.add_argument(
        "--setting",
        default="NS-ZV-D",
        help="setting whose initial states seed the oracle (NS-ZV-D)",
    )
    p.add_argument(
        "--speed-bound",
        type=int,
        default=DEFAULT_SPEED_BOUND,
        help="B of RV starts: velocities in {0..B-1} (5)",
    )
    p.add_argument(
        "--noise",
        type=float,
        default=NOISE_PROB,
        help="probability that the acceleration is not applied (0.1)",
    )
    p.set_defaults(func=cmd_map)

    p = sub.add_parser(
        "eval", help="evaluate agents on the six settings, recorded", description=cmd_eval.__doc__
    )
    p.add_argument(
        "--agent",
        action="append",
        required=True,
        help="agent to evaluate, repeatable: random, expert, optimal, "
        "RUN_ID:NAME (e.g. RUN_ID:best) or a path to a saved NAME.pt; "
        "LABEL=AGENT records it under the name LABEL (e.g. dqn=RUN_ID:best)",
    )
    p.add_argument("--episodes", type=int, default=10_000, help="episodes per setting (10000)")
    _run_args(p)
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser(
        "record",
        help="train an agent, record everything, evaluate it",
        description="Train, record and evaluate an agent.",
    )
    rsub = p.add_subparsers(dest="learner", metavar="LEARNER", required=True)
    p = rsub.add_parser(
        "dqn", help="deep Q-learning as in the paper", description=cmd_record_dqn.__doc__
    )
    p.add_argument(
        "--mode",
        default="NS-N",
        help="training mode NS-D, NS-N, RS-D, RS-N (NS-N); on barto-big only the RS modes "
        "(random starts) meet the goal in training, the NS ones learn to stand still",
    )
    p.add_argument("--episodes", type=int, default=100_000, help="training episodes (100000)")
    p.add_argument("--num-envs", type=int, default=32, help="episodes stepped together (32)")
    _record_args(p)
    p.set_defaults(func=cmd_record_dqn)

    for learner, text in (
        ("lr", "logistic regression (passive imitation)"),
        ("lda", "linear discriminant analysis (passive imitation)"),
        ("mlp", "the paper's MLP on expert labels (passive imitation)"),
        ("dagger", "DAgger with the MLP (active imitation)"),
    ):
        p = rsub.add_parser(learner, help=text, description=cmd_record_imitation.__doc__)
        p.add_argument(
            "--dataset",
            required=True,
            help="data set file, or a recipe (RS-RV, NS-ZV-T, ...) to generate",
        )
        p.add_argument(
            "--size", type=int, default=100_000, help="rows when generating a recipe (100000)"
        )
        p.add_argument(
            "--epochs", type=int, default=20, help="MLP epochs / DAgger pre-training (20)"
        )
        p.add_argument("--iterations", type=int, default=20, help="DAgger iterations (20)")
        p.add_argument(
            "--dagger-states",
            type=int,
            default=5_000,
            help="states DAgger collects per iteration (5000)",
        )
        p.add_argument(
            "--val-episodes",
            type=int,
            default=1000,
            help="validation episodes per setting for picking a snapshot (1000)",
        )
        _record_args(p)
        p.set_defaults(func=cmd_record_imitation, learner=learner)

    p = sub.add_parser(
        "replay",
        help="render recorded episodes to rerun .rrd files",
        description=cmd_replay.__doc__,
    )
    p.add_argument("run", help="run id (see 'racelog runs')")
    p.add_argument("--root", default="recordings", help="recordings root (recordings)")
    p.add_argument("--phase", default="eval", help="train or eval (eval)")
    p.add_argument("--agent", help="only this agent")
    p.add_argument("--setting", help="only this setting (or training mode)")
    p.add_argument("--episode", type=int, action="append", help="episode number (repeatable)")
    p.add_argument("--where", help="extra SQL condition on episodes, e.g. \"outcome = 'crash'\"")
    p.add_argument("--limit", type=int, help="at most this many episodes")
    p.add_argument("--out", help="output .rrd (one episode) or folder (default RUN/replays)")
    p.add_argument(
        "--compare",
        nargs="+",
        metavar="RUN[:AGENT]",
        help="overlay these runs' (or agents') episode on RUN's, the expert's in black",
    )
    p.add_argument("--training", action="store_true", help="write the run's training curves")
    p.set_defaults(func=cmd_replay)

    p = sub.add_parser(
        "dataset",
        help="generate an expert data set (the paper's Table 2)",
        description=cmd_dataset.__doc__,
    )
    p.add_argument("recipe", help="RS-RV, NS-ZV-T, RS-ZV-T, RS-RV-T, RS-RV-E or RS-RV-U")
    p.add_argument("--map", default="barto-big", help="shipped name or path (barto-big)")
    p.add_argument("--size", type=int, default=100_000, help="rows (100000)")
    p.add_argument("--seed", type=int, default=0, help="seed (0)")
    p.add_argument("--root", default="recordings", help="default output under ROOT/datasets")
    p.add_argument("--out", help="output .parquet file (a .json sidecar goes beside it)")
    p.add_argument("--speed-bound", type=int, default=DEFAULT_SPEED_BOUND, help="B of RV (5)")
    p.add_argument("--noise", type=float, default=NOISE_PROB, help=argparse.SUPPRESS)
    p.set_defaults(func=cmd_dataset)

    p = sub.add_parser(
        "study",
        help="the paper's whole study: every method trained, picked, evaluated",
        description=cmd_study.__doc__,
        epilog="scales: paper = the paper's budgets (1e5 DQN episodes, 1e5-row data sets, "
        "1e4 evaluation episodes; 33 minutes on 2 cores here), small = the same pipeline with "
        "smaller budgets (12 minutes), smoke = a check of the pipeline (15 s). Then: "
        "racelog report STUDY_ID --out DIR",
    )
    p.add_argument("--map", default="barto-big", help="shipped name or path (barto-big)")
    p.add_argument("--scale", default="small", help="paper, small or smoke (small)")
    p.add_argument("--seed", type=int, default=0, help="seed of every run in it (0)")
    p.add_argument("--root", default="recordings", help="recordings root (recordings)")
    p.add_argument("--name", help="study id to use instead of a generated one")
    p.add_argument("--jobs", type=int, help="jobs in parallel (local: CPU count; ray: its CPUs)")
    p.add_argument("--backend", choices=("local", "ray"), default="local", help="local or ray")
    p.add_argument("--ray-address", help="Ray cluster address (default: start a local Ray)")
    p.add_argument("--resume", metavar="STUDY_ID", help="run the jobs a stopped study is missing")
    p.set_defaults(func=cmd_study)

    p = sub.add_parser(
        "report", help="a study's report with the paper's figures", description=cmd_report.__doc__
    )
    p.add_argument("study", help="study id (see ROOT/studies/)")
    p.add_argument("--root", default="recordings", help="recordings root (recordings)")
    p.add_argument("--out", required=True, help="output folder for report.md and the figures")
    p.set_defaults(func=cmd_report)

    p = sub.add_parser("runs", help="list recorded runs", description=cmd_runs.__doc__)
    p.add_argument("--root", default="recordings", help="recordings root (recordings)")
    p.set_defaults(func=cmd_runs)

    p = sub.add_parser(
        "query", help="run a DuckDB query over recorded runs", description=cmd_query.__doc__
    )
    p.add_argument(
        "name",
        help="query name in queries/ (success_rate, returns, steps_to_goal, "
        "action_quality, training_curve, compare) or SQL text",
    )
    p.add_argument("--root", default="recordings", help="recordings root (recordings)")
    p.add_argument("--run", action="append", help="restrict to this run id (repeatable)")
    p.add_argument("--format", choices=("table", "csv", "json"), default="table")
    p.set_defaults(func=cmd_query)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)
    np.set_printoptions(linewidth=120)
    try:
        return int(args.func(args) or 0)
    except RacelogError as exc:
        print(f"racelog: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("racelog: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())

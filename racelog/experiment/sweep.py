"""`racelog sweep`: a grid of config values times seeds, every trial an ordinary run.

A sweep of ``dqn`` is the product of its grid (``learning_rate=2.5e-4,5e-4``,
``batch_size=256,512``) and its seeds; each trial is a ``record_dqn`` call with those
config values, evaluated on the metric's setting and tagged ``sweep=ID``,
``params=...`` and ``metric=...``. Trials run in worker processes (``local``) or as
Ray Tune trials (``ray``: a grid search over the trials, one CPU each, its experiment
state in the sweep's folder); a stopped sweep resumes with the trials that are missing. The table
(query ``sweep``): per parameter combination, the mean of the metric (the `best`
agent's goal rate in the metric's setting) over the seeds and its 95% t-interval.
"""

from __future__ import annotations

import itertools
import logging
import math
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from racelog import configs
from racelog.configs import parse_seeds
from racelog.errors import Failed, RacelogError
from racelog.experiment.recording import train_mode
from racelog.experiment.study import (
    Job,
    check_backend,
    job_ended,
    make_backend,
    pending_jobs,
    run_job,
    run_jobs,
    start_ray,
    study_sections,
)
from racelog.extras import require
from racelog.model.settings import EVAL_SETTINGS
from racelog.model.track import load_map
from racelog.store.queries import format_table, run_query
from racelog.store.runs import now_iso
from racelog.store.studies import Study

LEARNERS = ("dqn",)


def parse_grid(items: list[str] | None) -> dict[str, list[str]]:
    """``["learning_rate=2.5e-4,5e-4", "batch_size=256,512"]`` as a dict of value lists."""
    grid = {}
    for item in items or []:
        key, eq, values = item.partition("=")
        parts = [v.strip() for v in values.split(",") if v.strip()]
        if not eq or not key.strip() or not parts:
            raise RacelogError(f"--grid takes KEY=V1,V2,..., got {item!r}")
        key = key.strip()
        same = [k for k in grid if k.removeprefix("dqn.") == key.removeprefix("dqn.")]
        if same:  # the later one would silently replace the earlier
            raise RacelogError(f"grid key {key!r} given twice (also as {same[0]!r})")
        twice = sorted({v for v in parts if parts.count(v) > 1})
        if twice:  # the same trial twice
            raise RacelogError(f"grid key {key!r} lists {twice[0]!r} twice")
        grid[key] = parts
    if not grid:
        raise RacelogError("a sweep needs at least one --grid KEY=V1,V2,...")
    return grid


MAX_SWEEP_RUNS = 1_000  # grid points x seeds of one sweep
# what a sweep sets itself for every trial: not grid keys (a grid value would be overruled)
SWEEP_OWN = {"mode": "--mode", "episodes": "--episodes", "seed": "--seeds",
             "eval.episodes": "--eval-episodes", "eval.settings": "--metric"}  # fmt: skip


def check_grid(grid: dict[str, list[str]], seeds: int) -> None:
    """One clear error for an empty grid, a key the sweep sets itself, or more trials
    than MAX_SWEEP_RUNS."""
    if not grid or any(not values for values in grid.values()):
        empty = [k for k, v in grid.items() if not v]
        raise RacelogError(
            f"grid key {empty[0]!r} has no values"
            if empty
            else "a sweep needs a grid (--grid KEY=V1,V2)"
        )
    for key in grid:
        own = key.removeprefix("dqn.")
        if own in SWEEP_OWN:
            raise RacelogError(
                f"grid key {key!r} is set by the sweep itself: give {SWEEP_OWN[own]} instead"
            )
    trials = math.prod(len(v) for v in grid.values()) * seeds
    if trials > MAX_SWEEP_RUNS:
        raise RacelogError(f"a sweep runs at most {MAX_SWEEP_RUNS:,} trials, this grid {trials:,}")


@dataclass
class SweepConfig:
    learner: str = "dqn"
    grid: dict[str, list[str]] = field(default_factory=dict)
    seeds: list[int] = field(default_factory=lambda: [0])
    episodes: int = 100_000
    eval_episodes: int = 2_000
    metric: str = "NS-ZV-N"
    map: str = "barto-big"
    mode: str = "RS-N"
    root: str = "recordings"

    @classmethod
    def of(cls, manifest: dict[str, Any], root: str) -> SweepConfig:
        c = dict(manifest["config"])
        c["root"] = root
        return cls(**c)


def trials(cfg: SweepConfig, sweep_id: str) -> list[Job]:
    """One record_dqn call per grid point and seed."""
    keys = list(cfg.grid)
    jobs = []
    for k, values in enumerate(itertools.product(*(cfg.grid[key] for key in keys))):
        settings = dict(zip(keys, values, strict=True))
        params = ",".join(f"{key}={value}" for key, value in settings.items())
        for seed in cfg.seeds:
            run_id = f"{sweep_id}-p{k:02d}-s{seed}"
            kwargs = {
                "map": cfg.map,
                "mode": cfg.mode,
                "episodes": cfg.episodes,
                "eval_episodes": cfg.eval_episodes,
                "settings": cfg.metric,
                "seed": seed,
                "root": str(Path(cfg.root).resolve()),
                "name": run_id,
                "config": settings,
                "tags": {"sweep": sweep_id, "params": params, "metric": cfg.metric},
                "progress": False,
            }
            jobs.append(Job(f"p{k:02d}-s{seed}", "record_dqn", kwargs, run_id))
    return jobs


@dataclass
class SweepResult:
    """A finished sweep: its id, folder and table (parameters x the metric over seeds)."""

    sweep_id: str
    path: Path
    table: tuple[list[str], list[tuple]]

    def text(self) -> str:
        return "\n".join(
            [
                format_table(*self.table),
                f"sweep {self.sweep_id}: manifest {self.path / 'sweep.json'}; "
                f"again with: racelog query sweep --sweep {self.sweep_id}",
            ]
        )


def sweep(
    learner: str = "dqn",
    *,
    grid: dict[str, list] | list[str] | None = None,
    seeds: str | list[int] = "0",
    episodes: int = 100_000,
    eval_episodes: int = 2_000,
    metric: str = "NS-ZV-N",
    map: str = "barto-big",
    mode: str = "RS-N",
    root: str | os.PathLike = "recordings",
    name: str | None = None,
    jobs: int | None = None,
    backend: str = "local",
    ray_address: str | None = None,
    resume: str | None = None,
    argv: list[str] | None = None,
) -> SweepResult:
    """Train every grid point at every seed as its own recorded run, then tabulate the
    metric (the `best` agent's goal rate in setting ``metric``) per grid point."""
    check_backend(backend, jobs, ray_address)
    if resume:
        st = Study.reopen(root, resume, folder="sweeps")
        cfg = SweepConfig.of(st.manifest, str(root))
    else:
        if learner not in LEARNERS:
            raise RacelogError(f"sweeps take {', '.join(LEARNERS)}, got {learner!r}")
        grid = parse_grid(grid) if isinstance(grid, list) or grid is None else grid
        grid = {k: [str(v) for v in vs] for k, vs in grid.items()}
        check_grid(grid, len(parse_seeds(seeds)))
        sections = {k: v for k, v in study_sections().items() if k in ("dqn", "eval")}
        for key, values in grid.items():  # every value of every key, checked now
            for value in values:
                configs.resolve(sections, settings={key: value})
        if metric not in EVAL_SETTINGS:
            raise RacelogError(
                f"the metric is an evaluation setting ({', '.join(EVAL_SETTINGS)}), got {metric!r}"
            )
        mode = train_mode(mode)  # one line now, not a failed trial later
        cfg = SweepConfig(
            learner=learner,
            grid=grid,
            seeds=parse_seeds(seeds),
            episodes=episodes,
            eval_episodes=eval_episodes,
            metric=metric,
            map=map,
            mode=mode,
            root=str(root),
        )
        if episodes < 1 or eval_episodes < 1:
            raise RacelogError("a sweep's episodes and eval_episodes must be positive")
        load_map(map)
        manifest_config = {k: v for k, v in asdict(cfg).items() if k != "root"}
        st = Study.create(root, manifest_config, cfg.seeds[0], argv or [], name, folder="sweeps")
    st.manifest["backend"] = backend
    st.mark_running()
    st.save()
    try:
        failed = _run_trials(st, cfg, backend, jobs, ray_address)
    except BaseException as exc:  # the sweep is not left running
        st.finish("interrupted" if isinstance(exc, KeyboardInterrupt) else "failed")
        raise
    if failed:
        st.finish("failed")
        raise Failed(
            f"sweep {st.study_id}: {len(failed)} trial(s) failed; logs in {st.dir / 'logs'}; "
            f"rerun with --resume {st.study_id}"
        )
    st.finish("finished")
    table = run_query("sweep", root, variables={"sweep": st.study_id})
    return SweepResult(st.study_id, st.dir, table)


def _run_trials(st: Study, cfg: SweepConfig, backend, jobs, address) -> list[str]:
    """The sweep's pending trials on its backend; the names of those that failed."""
    if backend == "ray":
        return run_on_tune(st, trials(cfg, st.study_id), cfg.metric, jobs, address)
    runner = make_backend(backend, jobs, address)
    try:
        failed = run_jobs(st, trials(cfg, st.study_id), runner)
    except BaseException:
        runner.close(cancel=True)
        raise
    runner.close()
    return failed


def run_on_tune(
    st: Study, jobs: list[Job], metric: str, slots: int | None, address: str | None
) -> list[str]:
    """The sweep's pending trials as one Ray Tune grid search (one CPU per trial, at most
    ``slots`` at once); each Tune trial records its run and reports the metric. Names of
    the trials that failed."""
    os.environ.setdefault("RAY_AIR_NEW_OUTPUT", "0")  # verbose=0: no tables on the terminal
    require("ray", "--backend ray")
    import ray
    from ray import tune

    todo = pending_jobs(st, jobs)
    state = st.manifest["jobs"]
    if not todo:
        return []
    owns_ray = not ray.is_initialized()  # a Ray instance the caller started is left running
    if owns_ray:
        start_ray(address, include_dashboard=False, log_to_driver=False,
                  logging_level=logging.WARNING)  # fmt: skip
    for name in todo:
        state[name].update(status="running", started_at=now_iso())
    st.save()
    logs = {name: str(Path(state[name]["log"]).resolve()) for name in todo}

    def trial(config: dict) -> None:  # runs in a Ray worker, its own folder as cwd
        job = todo[config["trial"]]
        rc, seconds = run_job(job.function, job.kwargs, logs[job.name])
        tune.report({"exit_code": rc, "seconds": seconds, metric: _score(job, metric)})

    try:
        tuner = tune.Tuner(
            tune.with_resources(trial, {"cpu": 1}),
            param_space={"trial": tune.grid_search(sorted(todo))},
            tune_config=tune.TuneConfig(
                max_concurrent_trials=slots or max(1, int(ray.cluster_resources()["CPU"]))
            ),
            run_config=tune.RunConfig(
                name="tune", storage_path=str(st.dir.resolve()), verbose=0,
                failure_config=tune.FailureConfig(max_failures=0),
            ),
        )  # fmt: skip
        results = tuner.fit()
    finally:
        if owns_ray:
            ray.shutdown()
    failed = []
    for result in results:
        name, metrics = result.config["trial"], result.metrics or {}
        rc, seconds = metrics.get("exit_code", -1), metrics.get("seconds", 0.0)
        if not job_ended(st, todo[name], rc, seconds, result.error):
            failed.append(name)
    st.save()
    return failed


def _score(job: Job, metric: str) -> float | None:
    """A finished trial's metric: its `best` agent's goal rate in the metric's setting."""
    sql = (
        "SELECT avg(CASE WHEN outcome = 'goal' THEN 1.0 ELSE 0.0 END) FROM episodes "
        "WHERE phase = 'eval' AND agent = $agent AND setting = $setting"
    )
    params = {"agent": f"{job.run_id}:best", "setting": metric}
    try:
        return run_query(sql, job.kwargs["root"], runs=[job.run_id], params=params)[1][0][0]
    except RacelogError:
        return None

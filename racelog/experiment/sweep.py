"""`racelog sweep`: a grid of config values times seeds, every trial an ordinary run.

A sweep of ``dqn`` is the product of its grid (``learning_rate=2.5e-4,5e-4``,
``batch_size=256,512``) and its seeds; each trial is a ``record_dqn`` call with those
config values, evaluated on the metric's setting and tagged ``sweep=ID``,
``params=...`` and ``metric=...``. Trials run as a study's jobs do (worker processes or
Ray tasks) and a stopped sweep resumes with the trials that are missing. The table
(query ``sweep``): per parameter combination, the mean of the metric (the `best`
agent's goal rate in the metric's setting) over the seeds and its 95% t-interval.
"""

from __future__ import annotations

import itertools
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from racelog import configs
from racelog.configs import parse_seeds
from racelog.errors import RacelogError
from racelog.experiment.study import Job, check_backend, make_backend, run_jobs, study_sections
from racelog.model.settings import EVAL_SETTINGS
from racelog.model.track import load_map
from racelog.store.queries import format_table, run_query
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
        grid[key.strip()] = parts
    if not grid:
        raise RacelogError("a sweep needs at least one --grid KEY=V1,V2,...")
    return grid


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
    check_backend(backend, jobs)
    if resume:
        st = Study.reopen(root, resume, folder="sweeps")
        cfg = SweepConfig.of(st.manifest, str(root))
    else:
        if learner not in LEARNERS:
            raise RacelogError(f"sweeps take {', '.join(LEARNERS)}, got {learner!r}")
        grid = parse_grid(grid) if isinstance(grid, list) or grid is None else grid
        grid = {k: [str(v) for v in vs] for k, vs in grid.items()}
        sections = {k: v for k, v in study_sections().items() if k in ("dqn", "eval")}
        for key, values in grid.items():  # every value of every key, checked now
            for value in values:
                configs.resolve(sections, settings={key: value})
        if metric not in EVAL_SETTINGS:
            raise RacelogError(
                f"the metric is an evaluation setting ({', '.join(EVAL_SETTINGS)}), got {metric!r}"
            )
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
    runner = make_backend(backend, jobs, ray_address)
    try:
        failed = run_jobs(st, trials(cfg, st.study_id), runner)
    except BaseException:
        runner.close(cancel=True)
        raise
    runner.close()
    if failed:
        st.finish("failed")
        raise RacelogError(
            f"sweep {st.study_id}: {len(failed)} trial(s) failed; logs in {st.dir / 'logs'}; "
            f"rerun with --resume {st.study_id}"
        )
    st.finish("finished")
    table = run_query("sweep", root, variables={"sweep": st.study_id})
    return SweepResult(st.study_id, st.dir, table)

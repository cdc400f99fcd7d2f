"""`racelog study`: the paper's whole experiment as independent, resumable jobs.

A study is a set of ordinary racelog command lines (data sets, DQN in four
modes, lr / lda / mlp / DAgger on six data sets), run in parallel worker
processes or as Ray tasks, then a validation evaluation of every candidate agent
(its own seed) that picks one agent per method, and one shared evaluation of the
picked agents beside ``expert`` and ``optimal``. Every job records a normal run
under the root; ``<root>/studies/<study_id>/study.json`` lists them and their
status, so a study that stops part-way resumes with the jobs that are missing.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import time
import traceback
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from contextlib import redirect_stderr, redirect_stdout
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from racelog.errors import RacelogError
from racelog.learners.datasets import RECIPES, default_path
from racelog.model.track import Track
from racelog.store.runs import now_iso, read_manifest, validate_name, versions

DQN_MODES = ("NS-D", "NS-N", "RS-D", "RS-N")
IMITATION = ("lr", "lda", "mlp", "dagger")
METHODS = ("dqn", *IMITATION)
VALIDATION_SEED_OFFSET = 1_000_003  # the same offset the record commands pick snapshots with


@dataclass(frozen=True)
class Scale:
    """The budgets of one study scale."""

    name: str
    dqn_episodes: int
    dataset_size: int
    eval_episodes: int
    val_episodes: int
    epochs: int
    dagger_iterations: int
    dagger_states: int


SCALES = {
    # the paper's budgets (section 4): 1e5 DQN episodes, 1e5-entry data sets, 1e4 eval episodes
    "paper": Scale("paper", 100_000, 100_000, 10_000, 1_000, 20, 20, 5_000),
    # the same pipeline in at most 20 minutes on 2 cores
    "small": Scale("small", 30_000, 50_000, 5_000, 500, 20, 20, 2_500),
    # the same pipeline in at most 2 minutes: what the tests run
    "smoke": Scale("smoke", 150, 2_000, 100, 40, 2, 2, 300),
}


@dataclass
class StudyConfig:
    map: str = "barto-big"
    scale: str = "small"
    seed: int = 0
    root: str = "recordings"

    def budgets(self) -> Scale:
        if self.scale not in SCALES:
            raise RacelogError(f"unknown scale {self.scale!r}: use {', '.join(SCALES)}")
        return SCALES[self.scale]


@dataclass
class Job:
    """One racelog command line of the study, and the run (or file) it leaves."""

    name: str
    argv: list[str]
    run_id: str | None = None
    output: str | None = None
    needs: list[str] = field(default_factory=list)
    cost: float = 1.0  # for longest-first scheduling


def new_study_id() -> str:
    return f"study-{datetime.now(UTC).strftime('%Y%m%d-%H%M%S')}-{secrets.token_hex(2)}"


def study_dir(root: str | os.PathLike, study_id: str) -> Path:
    return Path(root) / "studies" / study_id


def training_jobs(cfg: StudyConfig, study_id: str, track: Track) -> list[Job]:
    """Data sets, DQN in the four modes, and the imitation learners on the six data sets."""
    b = cfg.budgets()
    root = str(Path(cfg.root).resolve())
    common = ["--map", cfg.map, "--seed", str(cfg.seed), "--root", root]
    jobs = []
    for recipe in RECIPES:
        out = default_path(Path(root), track, recipe, b.dataset_size, cfg.seed)
        jobs.append(
            Job(
                f"dataset-{recipe}",
                ["dataset", recipe, "--size", str(b.dataset_size), "--out", str(out), *common],
                output=str(out),
                cost=0.5,
            )
        )
    for mode in DQN_MODES:
        run_id = f"{study_id}-dqn-{mode}"
        argv = ["record", "dqn", "--mode", mode, "--episodes", str(b.dqn_episodes)]
        argv += ["--eval-episodes", "0", "--name", run_id, *common]
        # from NS starts the agent learns to stand still and episodes run to the cap
        jobs.append(Job(f"dqn-{mode}", argv, run_id, cost=40.0 if mode.startswith("NS") else 15.0))
    for learner in IMITATION:
        for recipe in RECIPES:
            run_id = f"{study_id}-{learner}-{recipe}"
            data = default_path(Path(root), track, recipe, b.dataset_size, cfg.seed)
            argv = ["record", learner, "--dataset", str(data), "--epochs", str(b.epochs)]
            argv += ["--iterations", str(b.dagger_iterations)]
            argv += ["--dagger-states", str(b.dagger_states)]
            argv += ["--val-episodes", str(b.val_episodes), "--eval-episodes", "0"]
            argv += ["--name", run_id, *common]
            cost = {"lr": 1.0, "lda": 0.5, "mlp": 3.0, "dagger": 8.0}[learner]
            jobs.append(
                Job(f"{learner}-{recipe}", argv, run_id, needs=[f"dataset-{recipe}"], cost=cost)
            )
    return jobs


def candidates(jobs: list[Job]) -> dict[str, str]:
    """Validation label -> agent spec: DQN's best and final of each mode, each run's best."""
    out = {}
    for job in jobs:
        if job.name.startswith("dqn-"):
            for agent in ("best", "final"):
                out[f"{job.name.replace('-', '.', 1)}.{agent}"] = f"{job.run_id}:{agent}"
        elif job.run_id:
            out[job.name.replace("-", ".", 1)] = f"{job.run_id}:best"
    return out


def eval_job(
    cfg: StudyConfig, name: str, run_id: str, agents: dict[str, str], seed: int, episodes: int
) -> Job:
    argv = ["eval", "--map", cfg.map, "--seed", str(seed), "--episodes", str(episodes)]
    argv += ["--root", str(Path(cfg.root).resolve()), "--name", run_id]
    for label, spec in agents.items():
        argv += ["--agent", spec if label == spec else f"{label}={spec}"]
    return Job(name, argv, run_id, cost=2.0)


def method_of(label: str) -> str:
    return label.split(".", 1)[0]


def pick_agents(root: str | os.PathLike, validation_run: str) -> dict[str, dict[str, Any]]:
    """Per method, the candidate with the highest mean goal rate over the validation settings."""
    from racelog.store.queries import run_query

    _, rows = run_query(
        "SELECT agent, avg(goal_rate) AS mean_goal_rate FROM ("
        "  SELECT agent, setting, avg(CASE WHEN outcome = 'goal' THEN 1.0 ELSE 0.0 END)"
        "  AS goal_rate FROM episodes WHERE phase = 'eval' GROUP BY ALL) GROUP BY agent",
        root,
        [validation_run],
    )
    scores = {agent: float(rate) for agent, rate in rows}
    picks = {}
    for method in METHODS:
        mine = {a: r for a, r in scores.items() if method_of(a) == method}
        if mine:
            best = max(mine, key=lambda a: (mine[a], a))
            picks[method] = {
                "candidate": best,
                "validation_goal_rate": mine[best],
                "candidates": dict(sorted(mine.items())),
            }
    return picks


# --- running jobs ---------------------------------------------------------------------


def run_job(argv: list[str], log_path: str) -> tuple[int, float]:
    """Run one racelog command line in this process, its output into log_path."""
    os.environ.setdefault("TQDM_MININTERVAL", "10")
    from racelog import cli

    t0 = time.perf_counter()
    with open(log_path, "a") as log, redirect_stdout(log), redirect_stderr(log):
        print(f"$ racelog {' '.join(argv)}", flush=True)
        try:
            rc = cli.main(argv)
        except BaseException:  # noqa: BLE001 - the log keeps it, the study reports it
            traceback.print_exc()
            rc = 1
    return rc, time.perf_counter() - t0


class LocalBackend:
    """Worker processes on this machine (spawned: no state shared with the parent)."""

    def __init__(self, jobs: int) -> None:
        import multiprocessing

        self.slots = jobs
        self.pool = ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context("spawn"))

    def submit(self, argv: list[str], log: str) -> Future:
        return self.pool.submit(run_job, argv, log)

    def close(self, cancel: bool = False) -> None:
        self.pool.shutdown(wait=not cancel, cancel_futures=cancel)


class RayBackend:
    """The same jobs as Ray tasks, one CPU each; all workers must see the same root."""

    def __init__(self, jobs: int | None, address: str | None) -> None:
        try:
            import ray
        except ImportError:
            raise RacelogError("--backend ray needs Ray: pip install 'racelog[ray]'") from None
        self.ray = ray
        self.owns_ray = not ray.is_initialized()  # a caller's own Ray session is left running
        if self.owns_ray:
            ray.init(address=address, include_dashboard=False, log_to_driver=False)
        self.slots = jobs or max(1, int(ray.cluster_resources().get("CPU", 1)))
        self.task = ray.remote(num_cpus=1, max_retries=0)(run_job)

    def submit(self, argv: list[str], log: str) -> Future:
        return self.task.remote(argv, log).future()

    def close(self, cancel: bool = False) -> None:
        if self.owns_ray:
            self.ray.shutdown()


# --- the study ------------------------------------------------------------------------


class Study:
    """A study's manifest and the scheduling of its jobs."""

    def __init__(self, root: str | os.PathLike, study_id: str, manifest: dict[str, Any]) -> None:
        self.root = Path(root)
        self.study_id = study_id
        self.dir = study_dir(root, study_id)
        self.manifest = manifest

    @classmethod
    def create(cls, cfg: StudyConfig, argv: list[str], name: str | None = None) -> Study:
        cfg.budgets()
        study_id = validate_name(name) if name else new_study_id()
        path = study_dir(cfg.root, study_id)
        if path.exists():
            raise RacelogError(f"study {study_id!r} already exists in {path.parent}")
        path.mkdir(parents=True)
        (path / "logs").mkdir()
        manifest = {
            "study_id": study_id,
            "kind": "study",
            "status": "running",
            "argv": argv,
            "config": asdict(cfg) | {"budgets": asdict(cfg.budgets())},
            "seed": cfg.seed,
            "versions": versions(),
            "started_at": now_iso(),
            "finished_at": None,
            "jobs": {},
            "picks": {},
            "validation_run": None,
            "eval_run": None,
        }
        study = cls(cfg.root, study_id, manifest)
        study.save()
        return study

    @classmethod
    def load(cls, root: str | os.PathLike, study_id: str) -> Study:
        path = study_dir(root, study_id) / "study.json"
        if not path.is_file():
            have = sorted(p.parent.name for p in Path(root).glob("studies/*/study.json"))
            raise RacelogError(
                f"no study {study_id!r} under {root} (studies there: {', '.join(have) or 'none'})"
            )
        try:
            manifest = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise RacelogError(f"{path}: not a valid study manifest ({exc.msg})") from None
        return cls(root, study_id, manifest)

    @property
    def config(self) -> StudyConfig:
        c = self.manifest["config"]
        return StudyConfig(c["map"], c["scale"], c["seed"], str(self.root))

    def save(self) -> None:
        tmp = self.dir / ".study.json.tmp"
        tmp.write_text(json.dumps(self.manifest, indent=2, default=str))
        tmp.replace(self.dir / "study.json")

    def is_done(self, job: Job) -> bool:
        """A job is done when its run finished (or its output file exists)."""
        if job.output:
            return Path(job.output).is_file()
        run = self.root / job.run_id / "run.json"
        return run.is_file() and read_manifest(run).get("status") == "finished"

    def set_aside(self, job: Job) -> None:
        """Move a job's unfinished run out of the root's way; it is kept, not deleted."""
        if job.run_id and (self.root / job.run_id).exists():
            stale = self.dir / "stale"
            stale.mkdir(exist_ok=True)
            k = len(list(stale.glob(f"{job.run_id}*")))
            shutil.move(self.root / job.run_id, stale / f"{job.run_id}.{k}")

    def run_jobs(
        self, jobs: list[Job], backend, progress: Callable[[str, dict], None] | None = None
    ) -> list[str]:
        """Run the jobs not done yet, respecting needs, longest first; names that failed."""
        state = self.manifest["jobs"]
        todo = {}
        for job in jobs:
            entry = state.setdefault(job.name, {})
            entry.update(argv=job.argv, run_id=job.run_id, output=job.output)
            if self.is_done(job):
                entry["status"] = "finished"
                if progress:
                    progress(job.name, entry)
            else:
                self.set_aside(job)
                entry.update(status="pending", log=str(self.dir / "logs" / f"{job.name}.log"))
                todo[job.name] = job
        self.save()
        running: dict[Future, Job] = {}
        failed: list[str] = []
        try:
            while todo or running:
                ready = [j for j in todo.values() if all(_done(state, n) for n in j.needs)]
                blocked = [j for j in todo.values() if any(_failed(state, n) for n in j.needs)]
                for job in blocked:
                    state[job.name]["status"] = "skipped"
                    failed.append(job.name)
                    del todo[job.name]
                for job in sorted(ready, key=lambda j: -j.cost)[: backend.slots - len(running)]:
                    entry = state[job.name]
                    entry.update(status="running", started_at=now_iso())
                    running[backend.submit(job.argv, entry["log"])] = job
                    del todo[job.name]
                self.save()
                if not running:
                    continue
                done, _ = wait(list(running), return_when=FIRST_COMPLETED)
                for fut in done:
                    job = running.pop(fut)
                    entry = state[job.name]
                    try:
                        rc, secs = fut.result()
                    except Exception as exc:  # a worker that died
                        rc, secs = -1, 0.0
                        entry["error"] = f"{type(exc).__name__}: {exc}"
                    entry.update(exit_code=rc, seconds=round(secs, 2), finished_at=now_iso())
                    entry["status"] = "finished" if rc == 0 and self.is_done(job) else "failed"
                    if entry["status"] == "failed":
                        failed.append(job.name)
                    if progress:
                        progress(job.name, entry)
                self.save()
        except KeyboardInterrupt:
            for job in running.values():
                state[job.name]["status"] = "interrupted"
            self.manifest["status"] = "interrupted"
            self.save()
            raise
        return failed

    def finish(self, status: str) -> None:
        self.manifest.update(status=status, finished_at=now_iso())
        self.save()


def _done(state: dict, name: str) -> bool:
    return state.get(name, {}).get("status") == "finished"


def _failed(state: dict, name: str) -> bool:
    return state.get(name, {}).get("status") in ("failed", "skipped")


def run_study(study: Study, backend, progress=None, log=print) -> None:
    """Training jobs, then validation and the pick per method, then the shared evaluation."""
    from racelog.model.track import load_map

    cfg = study.config
    b = cfg.budgets()
    track = load_map(cfg.map)
    jobs = training_jobs(cfg, study.study_id, track)
    failed = study.run_jobs(jobs, backend, progress)
    if failed:
        study.finish("failed")
        raise RacelogError(
            f"study {study.study_id}: {len(failed)} job(s) failed ({', '.join(failed[:4])}"
            f"{', ...' if len(failed) > 4 else ''}); logs in {study.dir / 'logs'}; "
            f"fix and rerun with --resume {study.study_id}"
        )
    val_run = f"{study.study_id}-validation"
    val = eval_job(
        cfg,
        "validation",
        val_run,
        candidates(jobs),
        cfg.seed + VALIDATION_SEED_OFFSET,
        b.val_episodes,
    )
    if study.run_jobs([val], backend, progress):
        study.finish("failed")
        raise RacelogError(
            f"study {study.study_id}: the validation evaluation failed; "
            f"see {study.dir / 'logs' / 'validation.log'}"
        )
    picks = pick_agents(study.root, val_run)
    cands = candidates(jobs)
    for pick in picks.values():
        pick["agent"] = cands[pick["candidate"]]
    study.manifest.update(validation_run=val_run, picks=picks)
    study.save()
    agents = {m: p["agent"] for m, p in picks.items()} | {"expert": "expert", "optimal": "optimal"}
    eval_run = f"{study.study_id}-eval"
    final = eval_job(cfg, "eval", eval_run, agents, cfg.seed, b.eval_episodes)
    if study.run_jobs([final], backend, progress):
        study.finish("failed")
        raise RacelogError(
            f"study {study.study_id}: the final evaluation failed; "
            f"see {study.dir / 'logs' / 'eval.log'}"
        )
    study.manifest["eval_run"] = eval_run
    study.finish("finished")

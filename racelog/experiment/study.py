"""`racelog study`: the paper's whole experiment as independent, resumable jobs.

A study is a set of protocol calls (data sets, DQN in four modes, lr / lda / mlp
/ DAgger on six data sets), each a function name of ``racelog.experiment.protocols``
with keyword arguments, run in parallel worker processes or as Ray tasks; then a
validation evaluation of every candidate agent (its own seed) that picks agents both
ways (``selection``: one per method over all settings, and the best candidate per
method and setting, as the paper presents them), and two shared evaluations on the
study's seed: the overall picks beside ``expert`` and ``optimal`` (``eval``) and the
per-setting picks (``eval-paper``). Every job records a normal run under the root;
``<root>/studies/<study_id>/study.json`` lists them (with the equivalent command
line of each) and their status, so a study that stops part-way resumes with the
jobs that are missing.
"""

from __future__ import annotations

import os
import re
import shlex
import socket
import threading
import time
import traceback
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from contextlib import redirect_stderr, redirect_stdout
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from racelog import configs
from racelog.agents.evaluation import VALIDATION_SEED_OFFSET
from racelog.errors import Failed, RacelogError, WriteFailed, first_line
from racelog.experiment import selection
from racelog.extras import SB3_ALGOS, require
from racelog.learners.configs import LEARNER_OPTIONS
from racelog.learners.datasets import RECIPES, default_path
from racelog.model.track import Track, load_map
from racelog.store.queries import format_table, run_query
from racelog.store.runs import now_iso
from racelog.store.studies import Study

DQN_MODES = ("NS-D", "NS-N", "RS-D", "RS-N")
# "dqnx": DQN from the start line with exploring starts (DQNConfig.explore_starts), beside
# the paper's DQN, whose NS runs learn to stand still on barto-big.
EXPLORE_MODES = ("NS-D", "NS-N")
EXPLORE_STARTS = 0.5
IMITATION = ("lr", "lda", "mlp", "dagger")
METHODS = ("dqn", "dqnx", *IMITATION)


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
    sb3_timesteps: int  # training moves of a method beyond the paper (--method NAME=sb3:ALGO)


SCALES = {
    # the paper's budgets (section 4): 1e5 DQN episodes, 1e5-entry data sets, 1e4 eval episodes
    "paper": Scale("paper", 100_000, 100_000, 10_000, 1_000, 20, 20, 5_000, 1_000_000),
    # the same pipeline with smaller budgets
    "small": Scale("small", 30_000, 50_000, 5_000, 500, 20, 20, 2_500, 300_000),
    # a check of the pipeline: what the tests run
    "smoke": Scale("smoke", 150, 2_000, 100, 40, 2, 2, 300, 1_000),
}


@dataclass
class StudyConfig:
    map: str = "barto-big"
    scale: str = "small"
    seed: int = 0
    root: str = "recordings"
    settings: dict[str, Any] = field(default_factory=dict)  # config keys for every job
    skip: list[str] = field(default_factory=list)  # training jobs not run (see select_jobs)
    methods: dict[str, str] = field(default_factory=dict)  # beyond the paper: name -> sb3:ALGO

    def budgets(self) -> Scale:
        if self.scale not in SCALES:
            raise RacelogError(f"unknown scale {self.scale!r}: use {', '.join(SCALES)}")
        return SCALES[self.scale]

    @classmethod
    def of(cls, study: Study) -> StudyConfig:
        c = study.manifest["config"]
        settings, skip = c.get("settings", {}), c.get("skip", [])
        methods = c.get("methods", {})
        return cls(c["map"], c["scale"], c["seed"], str(study.root), settings, skip, methods)

    def all_methods(self) -> tuple[str, ...]:
        """The paper's methods, then those added with --method."""
        return (*METHODS, *self.methods)

    def settings_for(self, sections: tuple[str, ...]) -> dict[str, Any] | None:
        """The study's config keys a job of these sections takes (None: none)."""
        mine = {k: v for k, v in self.settings.items() if k.split(".", 1)[0] in sections}
        return mine or None


def study_sections() -> dict[str, type]:
    """Every config section a study's jobs take; keys name their section (dqn.tau)."""
    from racelog.agents.evaluation import EvalOptions
    from racelog.learners.configs import BCConfig, DAggerConfig, DQNConfig, LinearConfig
    from racelog.learners.datasets import DatasetConfig

    return {
        "dataset": DatasetConfig,
        "dqn": DQNConfig,
        "bc": BCConfig,
        "dagger": DAggerConfig,
        "linear": LinearConfig,
        "eval": EvalOptions,
    }


def study_settings(config, config_file) -> dict[str, Any]:
    """A study's config keys from a TOML file and settings, checked against every section."""
    file = configs.load_file(config_file) if config_file else {}
    given = configs.parse_settings(config) if isinstance(config, list) else dict(config or {})
    merged = {**file, **given}
    bare = [k for k in merged if "." not in k]
    if bare:
        raise RacelogError(
            "a study's config keys name their section (dataset., dqn., bc., dagger., linear., "
            f"eval.): "
            f"got {', '.join(bare)}"
        )
    configs.resolve({"_": _Nothing, **study_sections()}, settings=merged)
    return merged


@dataclass
class _Nothing:
    """No bare keys in a study: they would mean a different section for each job."""


# The command line of each protocol, for the manifest and the logs (people, --resume).
COMMANDS = {
    "make_dataset": ["dataset"],
    "record_dqn": ["record", "dqn"],
    "record_sb3": ["record", "sb3"],
    "evaluate": ["eval"],
}
POSITIONAL = {"make_dataset": ("recipe",), "record_imitation": ("learner",)}
REPEATED = {"agents": "--agent"}
NOT_FLAGS = {"progress"}  # API-only keywords


def command_line(function: str, kwargs: dict[str, Any]) -> list[str]:
    """The racelog command line equivalent to a protocol call."""
    if kwargs.get("resume"):  # a resumed run takes its config from its manifest
        return [*COMMANDS[function], "--resume", kwargs["resume"], "--root", str(kwargs["root"])]
    if function == "record_imitation":
        argv = ["record", kwargs["learner"]]
    else:
        argv = list(COMMANDS[function]) + [str(kwargs[k]) for k in POSITIONAL.get(function, ())]
    for key, value in kwargs.items():
        if key in POSITIONAL.get(function, ()) or key in NOT_FLAGS or value is None:
            continue
        if key in REPEATED:
            for v in value:
                argv += [REPEATED[key], v]
        elif key in ("config", "tags"):
            for k, v in value.items():
                argv += ["--set" if key == "config" else "--tag", f"{k}={v}"]
        else:
            argv += [f"--{key.replace('_', '-')}", str(value)]
    return argv


@dataclass
class Job:
    """One protocol call of the study, and the run (or file) it leaves."""

    name: str
    function: str
    kwargs: dict[str, Any]
    run_id: str | None = None
    output: str | None = None
    needs: list[str] = field(default_factory=list)
    cost: float = 1.0  # for longest-first scheduling

    @property
    def argv(self) -> list[str]:
        return command_line(self.function, self.kwargs)


def training_jobs(cfg: StudyConfig, study_id: str, track: Track) -> list[Job]:
    """Data sets, DQN in the four modes (and from the start line with exploring starts),
    the methods added with --method in the four modes, and the imitation learners on the
    six data sets."""
    b = cfg.budgets()
    root = str(Path(cfg.root).resolve())
    common = {"map": cfg.map, "seed": cfg.seed, "root": root}
    tagged = {"tags": {"study": study_id}}
    quiet = {"progress": False}
    velocities = cfg.settings.get("dataset.velocities", "reachable")
    jobs = []
    for recipe in RECIPES:
        out = str(default_path(Path(root), track, recipe, b.dataset_size, cfg.seed, velocities))
        kwargs = {"recipe": recipe, "size": b.dataset_size, "out": out, **common}
        kwargs["velocities"] = velocities
        jobs.append(Job(f"dataset-{recipe}", "make_dataset", kwargs, output=out, cost=0.5))
    dqn_runs = [("dqn", mode, None) for mode in DQN_MODES]
    dqn_runs += [("dqnx", mode, {"dqn.explore_starts": EXPLORE_STARTS}) for mode in EXPLORE_MODES]
    for method, mode, extra in dqn_runs:
        run_id = f"{study_id}-{method}-{mode}"
        kwargs = {"mode": mode, "episodes": b.dqn_episodes, "eval_episodes": 0, "name": run_id}
        kwargs["config"] = {**(extra or {}), **(cfg.settings_for(("dqn", "eval")) or {})} or None
        # from NS starts the paper's agent learns to stand still and episodes run to the cap
        cost = 40.0 if method == "dqn" and mode.startswith("NS") else 15.0
        kwargs |= common | tagged | quiet
        jobs.append(Job(f"{method}-{mode}", "record_dqn", kwargs, run_id, cost=cost))
    for method, spec in cfg.methods.items():  # beyond the paper: trained like DQN
        for mode in DQN_MODES:
            run_id = f"{study_id}-{method}-{mode}"
            kwargs = {"algo": spec.removeprefix("sb3:"), "mode": mode, "name": run_id,
                      "timesteps": b.sb3_timesteps, "eval_episodes": 0}  # fmt: skip
            kwargs |= common | tagged | quiet
            jobs.append(Job(f"{method}-{mode}", "record_sb3", kwargs, run_id, cost=10.0))
    for learner in IMITATION:
        for recipe in RECIPES:
            run_id = f"{study_id}-{learner}-{recipe}"
            data = str(
                default_path(Path(root), track, recipe, b.dataset_size, cfg.seed, velocities)
            )
            budget = {
                "epochs": b.epochs,
                "iterations": b.dagger_iterations,
                "dagger_states": b.dagger_states,
            }
            kwargs = {
                "learner": learner,
                "dataset": data,
                **{k: v for k, v in budget.items() if k in LEARNER_OPTIONS[learner]},
                "val_episodes": b.val_episodes,
                "eval_episodes": 0,
                "name": run_id,
                "config": cfg.settings_for(("bc", "dagger", "linear", "eval")),
            }
            cost = {"lr": 1.0, "lda": 0.5, "mlp": 3.0, "dagger": 8.0}[learner]
            kwargs |= common | tagged | quiet
            job = Job(f"{learner}-{recipe}", "record_imitation", kwargs, run_id)
            job.needs, job.cost = [f"dataset-{recipe}"], cost
            jobs.append(job)
    return select_jobs(jobs, cfg.skip)


def select_jobs(jobs: list[Job], skip: list[str]) -> list[Job]:
    """The jobs not named in ``skip``; a name that is no job, or a job another kept one
    needs, is one clear error."""
    names = [j.name for j in jobs]
    unknown = [n for n in skip if n not in names]
    if unknown:
        raise RacelogError(
            f"--skip: no training job {', '.join(map(repr, unknown))} in this study "
            f"(its jobs: {', '.join(names)})"
        )
    kept = [j for j in jobs if j.name not in skip]
    for job in kept:
        needed = [n for n in job.needs if n in skip]
        if needed:
            raise RacelogError(f"--skip: job {job.name} needs {needed[0]}; skip both or neither")
    return kept


def parse_methods(methods: list[str] | dict[str, str] | None) -> dict[str, str]:
    """``["ppo=sb3:PPO"]`` (or a dict) as name -> spec: methods beyond the paper's, each a
    Stable-Baselines3 algorithm trained like DQN in the four modes."""
    pairs = methods.items() if isinstance(methods, dict) else (
        m.partition("=")[::2] for m in methods or []
    )  # fmt: skip
    out = {}
    for name, spec in pairs:
        name, spec = name.strip(), spec.strip()
        if not re.fullmatch(r"[a-z][a-z0-9_]{0,19}", name) or name in METHODS:
            taken = f" ({name} is one of the paper's)" if name in METHODS else ""
            raise RacelogError(
                f"--method NAME=sb3:ALGO: NAME is a lowercase word{taken}, got {name!r}"
            )
        if spec.removeprefix("sb3:") not in SB3_ALGOS or not spec.startswith("sb3:"):
            raise RacelogError(f"--method {name}=...: use sb3:{'|'.join(SB3_ALGOS)}, got {spec!r}")
        require("sb3", f"--method {name}={spec}")
        if name in out:
            raise RacelogError(f"--method {name} is given twice ({out[name]} and {spec})")
        out[name] = spec
    return out


def parse_skip(skip: str | list[str] | None) -> list[str]:
    """``dqn-NS-D,dqn-NS-N`` (or a list) as distinct job names, in order."""
    if skip is None:
        return []
    names = skip.split(",") if isinstance(skip, str) else list(skip)
    names = [n.strip() for n in names]
    if not all(names):
        raise RacelogError(f"--skip: an empty job name in {skip!r}")
    return list(dict.fromkeys(names))


def candidates(jobs: list[Job]) -> dict[str, str]:
    """Validation label -> agent spec: DQN's best and final of each mode, each run's best."""
    out = {}
    for job in jobs:
        if job.function in ("record_dqn", "record_sb3"):
            for agent in ("best", "final"):
                out[f"{job.name.replace('-', '.', 1)}.{agent}"] = f"{job.run_id}:{agent}"
        elif job.run_id:
            out[job.name.replace("-", ".", 1)] = f"{job.run_id}:best"
    return out


def eval_job(
    cfg: StudyConfig,
    study_id: str,
    name: str,
    agents: dict[str, str],
    seed: int,
    episodes: int,
) -> Job:
    run_id = f"{study_id}-{name}"
    specs = [spec if label == spec else f"{label}={spec}" for label, spec in agents.items()]
    kwargs = {
        "agents": specs,
        "map": cfg.map,
        "seed": seed,
        "episodes": episodes,
        "root": str(Path(cfg.root).resolve()),
        "name": run_id,
        "tags": {"study": study_id},
        "config": cfg.settings_for(("eval",)),
        "progress": False,
    }
    if cfg.methods:  # SB3's files of the study's own runs: SB3 unpickles them
        kwargs["trust"] = True
    return Job(name, "evaluate", kwargs, run_id, cost=2.0)


def snapshot_runs(jobs: list[Job]) -> dict[str, str]:
    """Candidate label prefix -> run id of the runs whose every snapshot is a candidate of
    the per-setting pick (the MLP's epochs, DAgger's iterations)."""
    return {
        job.name.replace("-", ".", 1): job.run_id
        for job in jobs
        if job.function == "record_imitation" and job.kwargs["learner"] in ("mlp", "dagger")
    }


# --- running jobs ---------------------------------------------------------------------


def run_job(function: str, kwargs: dict[str, Any], log_path: str) -> tuple[int, float]:
    """Run one protocol call in this process, its output into log_path; (exit code, seconds)."""
    from racelog.experiment.protocols import call

    t0 = time.perf_counter()
    with open(log_path, "a") as log, redirect_stdout(log), redirect_stderr(log):
        print(f"$ racelog {shlex.join(command_line(function, kwargs))}", flush=True)
        try:
            print(call(function, kwargs).text(), flush=True)
            rc = 0
        except RacelogError as exc:
            print(f"racelog: error: {exc}", flush=True)
            rc = 2
        except KeyboardInterrupt:
            print("racelog: interrupted", flush=True)
            rc = 130
        except BaseException:  # noqa: BLE001 - the log keeps it, the study reports it
            traceback.print_exc()
            rc = 1
    return rc, time.perf_counter() - t0


def check_backend(backend: str, jobs: int | None, address: str | None = None) -> None:
    """A backend name, a job count and a Ray address a study or sweep can run with
    (before any folder)."""
    most = 4 * (os.cpu_count() or 1)
    if jobs is not None and not 1 <= jobs <= most:
        raise RacelogError(f"jobs must be in [1, {most}] (4 per CPU), got {jobs}")
    if backend not in ("local", "ray"):
        raise RacelogError(f"unknown backend {backend!r}: use local or ray")
    if backend == "ray":
        require("ray", "--backend ray")
    if address is not None:
        _host_port(address)


def _host_port(address: str) -> tuple[str, int]:
    host, _, port = address.removeprefix("ray://").rpartition(":")
    if not host or not port.isdigit():
        raise RacelogError(f"--ray-address is HOST:PORT (or ray://HOST:PORT), got {address!r}")
    return host, int(port)


def make_backend(backend: str, jobs: int | None, ray_address: str | None):
    """The backend that runs a study's or a sweep's jobs."""
    check_backend(backend, jobs)
    if backend == "ray":
        return RayBackend(jobs, ray_address)
    return LocalBackend(jobs or os.cpu_count() or 1)


class LocalBackend:
    """Worker processes on this machine (spawned: no state shared with the parent). They
    die with the parent (SIGTERM closes their runs as interrupted); ``close(cancel=True)``
    stops them within seconds."""

    def __init__(self, jobs: int) -> None:
        import multiprocessing

        from racelog.signals import die_with_parent

        self.slots = jobs
        self.pool = ProcessPoolExecutor(
            jobs,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=die_with_parent,
            initargs=(os.getpid(),),
        )

    def submit(self, job: Job, log: str) -> Future:
        return self.pool.submit(run_job, job.function, job.kwargs, log)

    def close(self, cancel: bool = False, grace: float = 10.0) -> None:
        if not cancel:
            self.pool.shutdown(wait=True)
            return
        workers = list(getattr(self.pool, "_processes", {}).values())
        self.pool.shutdown(wait=False, cancel_futures=True)  # idle workers exit on their own
        deadline = time.monotonic() + 1.0
        for proc in workers:
            proc.join(max(0.0, deadline - time.monotonic()))
        for proc in workers:  # a busy one closes its run as interrupted, then exits
            if proc.is_alive():
                proc.terminate()
        deadline = time.monotonic() + grace
        for proc in workers:
            proc.join(max(0.0, deadline - time.monotonic()))
            if proc.is_alive():
                proc.kill()
                proc.join()


def ray_address(address: str | None) -> str:
    """The address for ``ray.init``: the one given, else "local", a new Ray of this
    process's own (never the cluster Ray last recorded in its temporary folder, nor
    RAY_ADDRESS)."""
    return address or "local"


# an address given to --ray-address answers within this or fails (RACELOG_RAY_CONNECT_SECONDS)
RAY_CONNECT_SECONDS = float(os.environ.get("RACELOG_RAY_CONNECT_SECONDS", "15"))


def start_ray(address: str | None, **options: Any) -> None:
    """``ray.init`` of a new local Ray (no address) or of the cluster at ``address``. An
    address that cannot be reached, or does not answer as Ray within RAY_CONNECT_SECONDS
    (Ray itself retries for minutes), ends in one line."""
    import ray

    target = ray_address(address)
    if target == "local":
        ray.init(address=target, **options)
        return
    try:
        socket.create_connection(_host_port(target), timeout=5).close()
    except OSError as exc:
        raise RacelogError(f"cannot reach Ray at {target}: {exc.strerror or exc}") from None
    outcome: list[BaseException | None] = []

    def connect() -> None:  # in a thread: a Ray that never answers cannot hold the command
        try:
            ray.init(address=target, **options)
            outcome.append(None)
        except BaseException as exc:  # noqa: BLE001 - reported below
            outcome.append(exc)

    thread = threading.Thread(target=connect, name="racelog-ray-connect", daemon=True)
    thread.start()
    thread.join(RAY_CONNECT_SECONDS)
    if not outcome:
        raise RacelogError(f"Ray at {target} did not answer within {RAY_CONNECT_SECONDS:.0f} s")
    if outcome[0] is not None:
        reason = first_line(outcome[0]).split(". ")[0].rstrip(".")  # Ray's advice runs on
        raise RacelogError(f"cannot join Ray at {target}: {reason}")


class RayBackend:
    """The same jobs as Ray tasks, one CPU each; all workers must see the same root."""

    def __init__(self, jobs: int | None, address: str | None) -> None:
        require("ray", "--backend ray")
        import ray

        self.ray = ray
        self.owns_ray = (
            not ray.is_initialized()
        )  # a Ray instance the caller started is left running
        if self.owns_ray:
            start_ray(address, include_dashboard=False, log_to_driver=False)
        self.slots = jobs or max(1, int(ray.cluster_resources().get("CPU", 1)))
        self.task = ray.remote(num_cpus=1, max_retries=0)(run_job)

    def submit(self, job: Job, log: str) -> Future:
        return self.task.remote(job.function, job.kwargs, log).future()

    def close(self, cancel: bool = False) -> None:
        if self.owns_ray:
            self.ray.shutdown()


# --- the study ------------------------------------------------------------------------


def is_done(study: Study, job: Job) -> bool:
    """A job is done when its run finished (or its output file exists)."""
    if job.output:
        return Path(job.output).is_file()
    return study.run_finished(job.run_id)


def resumable(study: Study, job: Job) -> bool:
    """A DQN job whose cut run has a checkpoint to continue from."""
    from racelog.learners.checkpoints import FOLDER, latest

    if job.function != "record_dqn" or not job.run_id:
        return False
    run = study.root / job.run_id
    return (run / "run.json").is_file() and latest(run / FOLDER) is not None


def pending_jobs(
    study: Study, jobs: list[Job], progress: Callable[[str, dict], None] | None = None
) -> dict[str, Job]:
    """Record every job in the study's manifest; the ones not done yet, by name (a cut DQN
    run to be continued from its checkpoint, any other unfinished run set aside)."""
    state = study.manifest["jobs"]
    todo = {}
    for job in jobs:
        entry = state.setdefault(job.name, {})
        entry.update(
            function=job.function,
            kwargs=job.kwargs,
            argv=job.argv,
            run_id=job.run_id,
            output=job.output,
        )
        if is_done(study, job):
            entry["status"] = "finished"
            if progress:
                progress(job.name, entry)
        else:
            if resumable(study, job):  # a cut DQN run continues from its checkpoint
                job = replace(job, kwargs=job.kwargs | {"resume": job.run_id})
                entry["resumed"] = entry.get("resumed", 0) + 1
            elif job.run_id:
                study.set_aside(job.run_id)
            entry.update(status="pending", log=str(study.log_path(job.name)))
            todo[job.name] = job
    study.save()
    return todo


def run_jobs(
    study: Study, jobs: list[Job], backend, progress: Callable[[str, dict], None] | None = None
) -> list[str]:
    """Run the jobs not done yet, respecting needs, longest first; names that failed."""
    state = study.manifest["jobs"]
    todo = pending_jobs(study, jobs, progress)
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
                running[backend.submit(job, entry["log"])] = job
                del todo[job.name]
            study.save()
            if not running:
                continue
            done, _ = wait(list(running), return_when=FIRST_COMPLETED)
            for fut in done:
                job = running.pop(fut)
                error = None
                try:
                    rc, secs = fut.result()
                except Exception as exc:  # a worker that died
                    rc, secs, error = -1, 0.0, exc
                if not job_ended(study, job, rc, secs, error):
                    failed.append(job.name)
                if progress:
                    progress(job.name, state[job.name])
            study.save()
    except KeyboardInterrupt as exc:
        for job in running.values():
            state[job.name]["status"] = "interrupted"
        study.manifest["status"] = "interrupted"
        study.save()
        command = "sweep" if study.file.name == "sweep.json" else "study"
        exc.add_note(
            f"continue with: racelog {command} --resume {study.study_id} --root {study.root}"
        )
        raise
    return failed


def job_ended(
    study: Study, job: Job, rc: int, seconds: float, error: BaseException | None = None
) -> bool:
    """Record how a job ended in the study's manifest; whether it finished."""
    entry = study.manifest["jobs"][job.name]
    if error is not None:
        entry["error"] = f"{type(error).__name__}: {error}"
    entry.update(exit_code=rc, seconds=round(seconds, 2), finished_at=now_iso())
    entry["status"] = "finished" if rc == 0 and is_done(study, job) else "failed"
    return entry["status"] == "finished"


def _done(state: dict, name: str) -> bool:
    return state.get(name, {}).get("status") == "finished"


def _failed(state: dict, name: str) -> bool:
    return state.get(name, {}).get("status") in ("failed", "skipped")


def run_study(study: Study, backend, progress=None) -> None:
    """Training jobs, then validation and the pick per method, then the shared evaluation."""
    cfg = StudyConfig.of(study)
    b = cfg.budgets()
    track = load_map(cfg.map)
    jobs = training_jobs(cfg, study.study_id, track)
    failed = run_jobs(study, jobs, backend, progress)
    if failed:
        study.finish("failed")
        raise Failed(
            f"study {study.study_id}: {len(failed)} job(s) failed ({', '.join(failed[:4])}"
            f"{', ...' if len(failed) > 4 else ''}); logs in {study.dir / 'logs'}; "
            f"fix and rerun with --resume {study.study_id}"
        )
    val_run = f"{study.study_id}-validation"
    cands = candidates(jobs)
    seed = cfg.seed + VALIDATION_SEED_OFFSET
    val = eval_job(cfg, study.study_id, "validation", cands, seed, b.val_episodes)
    if run_jobs(study, [val], backend, progress):
        study.finish("failed")
        raise RacelogError(
            f"study {study.study_id}: the validation evaluation failed; "
            f"see {study.log_path('validation')}"
        )
    picks = selection.overall_picks(study.root, val_run, cfg.all_methods())
    for pick in picks.values():
        pick["agent"] = cands[pick["candidate"]]
    scores = selection.candidate_scores(study.root, val_run, cands, snapshot_runs(jobs))
    per_setting = selection.per_setting_picks(scores)
    study.manifest.update(
        validation_run=val_run,
        picks=picks,
        picks_per_setting=per_setting,
        candidate_scores=scores,
    )
    study.save()
    agents = {m: p["agent"] for m, p in picks.items()} | {"expert": "expert", "optimal": "optimal"}
    paper_agents = {
        selection.per_setting_label(m, s): pick["agent"]
        for m, by_setting in per_setting.items()
        for s, pick in by_setting.items()
    }
    final = [
        eval_job(cfg, study.study_id, "eval", agents, cfg.seed, b.eval_episodes),
        eval_job(cfg, study.study_id, "eval-paper", paper_agents, cfg.seed, b.eval_episodes),
    ]
    if run_jobs(study, final, backend, progress):
        study.finish("failed")
        raise RacelogError(
            f"study {study.study_id}: a final evaluation failed; see "
            f"{study.log_path('eval')} and {study.log_path('eval-paper')}"
        )
    study.manifest["eval_run"] = f"{study.study_id}-eval"
    study.manifest["eval_paper_run"] = f"{study.study_id}-eval-paper"
    study.finish("finished")


@dataclass
class StudyResult:
    """A finished study: its id, folder and picks, and the picked agents' goal rates."""

    study_id: str
    path: Path
    root: Path
    picks: dict[str, dict[str, Any]]
    goal_rates: tuple[list[str], list[tuple]]  # columns, rows: agent x setting

    def text(self) -> str:
        rows = [(m, p["candidate"], p["validation_goal_rate"]) for m, p in self.picks.items()]
        return "\n".join(
            [
                "picked on validation (mean goal rate over the settings):",
                format_table(["method", "agent", "validation_goal_rate"], rows),
                "goal rate per setting:",
                format_table(*self.goal_rates),
                f"study {self.study_id} finished: runs under {self.root}, manifest "
                f"{self.path / 'study.json'}",
                f"report: racelog report {self.study_id} --root {self.root} --out report/",
            ]
        )


def study(
    *,
    map: str = "barto-big",
    scale: str = "small",
    seed: int = 0,
    root: str | os.PathLike = "recordings",
    name: str | None = None,
    jobs: int | None = None,
    backend: str = "local",
    ray_address: str | None = None,
    resume: str | None = None,
    config: dict[str, Any] | list[str] | None = None,
    config_file: str | os.PathLike | None = None,
    argv: list[str] | None = None,
    progress: bool = True,
    seeds: str | list[int] | None = None,
    skip: str | list[str] | None = None,
    methods: list[str] | dict[str, str] | None = None,
) -> StudyResult | SeedsStudyResult:
    """Run the paper's whole study on a map as parallel jobs (or ``resume`` a stopped one):
    train every method, pick one agent per method on a validation seed, evaluate the picks
    beside expert and optimal. ``config`` / ``config_file`` set config keys of every job
    (``dqn.tau``, ``bc.batch_size``, ``eval.max_steps``, ...); the scale's budgets win.
    ``seeds`` ("0-4"): one study per seed, NAME-s0, NAME-s1, ... (see ``study_seeds``).
    ``skip`` ("dqn-NS-D,dqn-NS-N"): training jobs not to run, kept by ``resume``.
    ``methods`` (["ppo=sb3:PPO"]): methods beyond the paper's, trained like DQN in the four
    modes, picked by the same rule and evaluated beside the paper's (racelog[sb3])."""
    from racelog.progress import progress_bar

    check_backend(backend, jobs, ray_address)
    if seeds is not None:
        return study_seeds(
            seeds, name=name, resume=resume, map=map, scale=scale, root=root, jobs=jobs,
            backend=backend, ray_address=ray_address, config=config, config_file=config_file,
            argv=argv, progress=progress, skip=skip, methods=methods,
        )  # fmt: skip
    if resume:
        if skip or methods:
            raise RacelogError(
                "--skip and --method go with a new study: a resumed one keeps its jobs"
            )
        st = Study.reopen(root, resume)
    else:
        settings = study_settings(config, config_file)
        cfg = StudyConfig(
            map, scale, seed, str(root), settings, parse_skip(skip), parse_methods(methods)
        )
        budgets = cfg.budgets()
        track = load_map(cfg.map)  # a bad map fails here, before any job starts
        training_jobs(cfg, "check", track)  # and so does a bad --skip
        manifest_config = asdict(cfg) | {"budgets": asdict(budgets)}
        call = {"map": map, "scale": scale, "seed": seed, "root": str(root), "name": name}
        call["skip"] = ",".join(cfg.skip) or None
        argv = argv or command_line_of_study(call, cfg.settings, cfg.methods)
        st = Study.create(root, manifest_config, seed, argv, name)
    cfg = StudyConfig.of(st)
    st.manifest["backend"] = backend
    st.mark_running()
    st.save()
    if progress:
        print(
            f"study {st.study_id}: {cfg.scale} scale on {cfg.map}, seed {cfg.seed}, "
            f"manifest {st.file}"
        )
    try:
        runner = make_backend(backend, jobs, ray_address)
    except BaseException as exc:  # nothing ran: the study is not left running
        st.finish("interrupted" if isinstance(exc, KeyboardInterrupt) else "failed")
        raise
    n_jobs = len(training_jobs(cfg, st.study_id, load_map(cfg.map))) + 3
    bar = progress_bar(n_jobs, f"study {cfg.scale}", "job", progress)

    def report(job: str, entry: dict) -> None:
        bar.update(1)
        secs = entry.get("seconds")
        if progress:
            bar.write(f"  {job:<22} {entry['status']:<9}" + (f" {secs:7.1f} s" if secs else ""))

    try:
        with bar:
            run_study(st, runner, report)
    except OSError as exc:  # a full or read-only disk under the study's own files
        runner.close(cancel=True)
        where = exc.filename or st.dir
        raise WriteFailed(
            f"study {st.study_id}: {exc.strerror or exc} writing {where}; the finished jobs "
            f"are kept: free space and continue with --resume {st.study_id}"
        ) from None
    except BaseException:
        runner.close(cancel=True)
        raise
    runner.close()
    table = run_query("_goal_rate_table", st.root, [st.manifest["eval_run"]])
    return StudyResult(st.study_id, st.dir, st.root, st.manifest["picks"], table)


@dataclass
class SeedsStudyResult:
    """Studies of one design, one per seed, named NAME-sSEED."""

    name: str
    root: Path
    studies: list[StudyResult]

    def text(self) -> str:
        lines = [f"{len(self.studies)} studies of {self.name}, one per seed:"]
        lines += [f"  {r.study_id}  ({r.path / 'study.json'})" for r in self.studies]
        lines.append(
            f"report over the seeds: racelog report {self.name} --root {self.root} --out report/"
        )
        return "\n".join(lines)


def study_seeds(
    seeds: str | list[int],
    *,
    name: str | None = None,
    resume: str | None = None,
    skip: str | list[str] | None = None,
    methods: list[str] | dict[str, str] | None = None,
    **kwargs,
) -> SeedsStudyResult:
    """The study at each seed, one after another, as studies NAME-s0, NAME-s1, ...;
    ``resume`` names such a group: finished studies are kept, the others run or resume."""
    from racelog.configs import parse_seeds
    from racelog.store.studies import new_study_id, study_dir

    seeds = parse_seeds(seeds)
    group = resume or name or new_study_id()
    root = kwargs.get("root", "recordings")
    owned_ray = None  # one Ray for all the studies (it starts once per process)
    if kwargs.get("backend") == "ray":
        require("ray", "--backend ray")
        import ray

        if not ray.is_initialized():
            start_ray(kwargs.get("ray_address"), include_dashboard=False)
            owned_ray = ray
    results = []
    try:
        for seed in seeds:
            sid = f"{group}-s{seed}"
            if study_dir(root, sid).is_dir():
                results.append(study(resume=sid, **kwargs))
            else:
                results.append(study(seed=seed, name=sid, skip=skip, methods=methods, **kwargs))
    finally:
        if owned_ray is not None:
            owned_ray.shutdown()
    return SeedsStudyResult(group, Path(root), results)


def command_line_of_study(
    call: dict[str, Any], settings: dict[str, Any], methods: dict[str, str]
) -> list[str]:
    argv = ["study"]
    for name, spec in methods.items():
        argv += ["--method", f"{name}={spec}"]
    for key, value in call.items():
        if value is not None:
            argv += [f"--{key.replace('_', '-')}", str(value)]
    for key, value in settings.items():
        argv += ["--set", f"{key}={value}"]
    return argv

"""Studies on disk: ``<root>/studies/<study_id>/study.json`` (config, budgets, versions,
every job's call, command line, run, status and seconds, the picks) and ``logs/``."""

from __future__ import annotations

import json
import os
import secrets
import shutil
import socket
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from racelog.errors import RacelogError, WriteFailed, first_line
from racelog.signals import pid_alive, process_start
from racelog.store.runs import (
    check_root,
    effective_status,
    list_runs,
    now_iso,
    pid_start_of,
    read_manifest,
    remove_leftovers,
    rename_into_place,
    select_runs,
    temp_twin,
    validate_name,
    versions,
    write_atomic,
)


def new_study_id(prefix: str = "study") -> str:
    return f"{prefix}-{datetime.now(UTC).strftime('%Y%m%d-%H%M%S')}-{secrets.token_hex(2)}"


MAX_STUDY_NAME = 56  # room for a run suffix such as -dagger-RS-RV-s1234 within 80
MANIFESTS = {"studies": "study.json", "sweeps": "sweep.json"}  # folder -> manifest file


def _what(manifest: dict[str, Any]) -> str:
    """What the manifest is of, for messages."""
    return "sweep" if manifest.get("kind") == "sweep" else "study"


def _taken(path: Path, what: str, manifest: str) -> str:
    if (path / manifest).is_file():
        return f"{what} {path.name!r} already exists in {path.parent}"
    return (
        f"{path} exists but holds no {manifest} (a start that was cut short): "
        "remove it or choose another name"
    )


def study_dir(root: str | os.PathLike, study_id: str, folder: str = "studies") -> Path:
    return Path(root) / folder / study_id


# the config fields a study's or a sweep's manifest must hold, with their types
CONFIG_FIELDS: dict[str, dict[str, type | tuple[type, ...]]] = {
    "studies": {"map": str, "scale": str, "seed": int},
    "sweeps": {"learner": str, "grid": dict, "seeds": list, "map": str, "mode": str,
               "episodes": int, "eval_episodes": int, "metric": str},
}  # fmt: skip
OPTIONAL_CONFIG = {"settings": (dict, list), "skip": list, "methods": dict}  # where present


def check_manifest(path: Path, manifest: Any, config_fields: dict) -> None:
    """A study.json or sweep.json as racelog writes it: one line naming the file and the
    field for anything else."""
    if not isinstance(manifest, dict):
        raise RacelogError(f"{path}: not a manifest (a JSON {type(manifest).__name__})")
    for field, types in (("status", str), ("config", dict), ("jobs", dict)):
        if not isinstance(manifest.get(field), types):
            raise RacelogError(f"{path}: manifest field {field!r} is {manifest.get(field)!r}"[:300])
    config = manifest["config"]
    present = {f: t for f, t in OPTIONAL_CONFIG.items() if f in config}
    for field, types in {**config_fields, **present}.items():
        value = config.get(field)
        if not isinstance(value, types) or isinstance(value, bool):
            raise RacelogError(f"{path}: manifest field 'config.{field}' is {value!r}"[:300])
    for name, job in manifest["jobs"].items():
        if not isinstance(job, dict) or not isinstance(job.get("status"), str):
            raise RacelogError(f"{path}: manifest field 'jobs.{name}' is {job!r}"[:300])


class Study:
    """A study's (or a sweep's) manifest and folder: its jobs, their status, its results."""

    def __init__(
        self,
        root: str | os.PathLike,
        study_id: str,
        manifest: dict[str, Any],
        folder: str = "studies",
    ) -> None:
        self.root = Path(root)
        self.study_id = study_id
        self.dir = study_dir(root, study_id, folder)
        self.file = self.dir / MANIFESTS[folder]
        self.manifest = manifest

    @classmethod
    def create(
        cls,
        root: str | os.PathLike,
        config: dict[str, Any],
        seed: int,
        argv: list[str],
        name: str | None = None,
        folder: str = "studies",
    ) -> Study:
        prefix = "study" if folder == "studies" else "sweep"
        if name is not None and len(name) > MAX_STUDY_NAME:
            raise RacelogError(
                f"{prefix} name {name[:20]}... is {len(name)} characters: at most "
                f"{MAX_STUDY_NAME} (its runs are named NAME-JOB, at most 80)"
            )
        study_id = validate_name(name) if name is not None else new_study_id(prefix)
        path = study_dir(root, study_id, folder)
        if path.exists():
            raise RacelogError(_taken(path, prefix, MANIFESTS[folder]))
        manifest = {
            "study_id": study_id,
            "kind": prefix,
            "status": "running",
            "argv": argv,
            "config": config,
            "seed": seed,
            "versions": versions(),
            "started_at": now_iso(),
            "finished_at": None,
            "jobs": {},
            "picks": {},
            "validation_run": None,
            "eval_run": None,
        }
        study = cls(root, study_id, manifest, folder)
        # the folder appears whole, with its manifest, or not at all: a kill at any moment
        # leaves no folder that blocks the name without saying what it is
        remove_leftovers(path.parent)
        tmp = temp_twin(path)
        try:
            (tmp / "logs").mkdir(parents=True)
            write_atomic(tmp / MANIFESTS[folder], study.encoded())
        except OSError as exc:  # a full or read-only disk: say where, leave nothing
            shutil.rmtree(tmp, ignore_errors=True)
            why = exc.strerror or type(exc).__name__
            raise WriteFailed(
                f"cannot create {prefix} {study_id} in {path.parent}: {why}"
            ) from None
        if not rename_into_place(tmp, path):  # a folder of that name appeared meanwhile
            raise RacelogError(_taken(path, prefix, MANIFESTS[folder]))
        return study

    @classmethod
    def load(cls, root: str | os.PathLike, study_id: str, folder: str = "studies") -> Study:
        path = study_dir(root, study_id, folder) / MANIFESTS[folder]
        what = "study" if folder == "studies" else "sweep"
        if not path.is_file():
            found = Path(root).glob(f"{folder}/*/{MANIFESTS[folder]}")
            have = sorted(p.parent.name for p in found if not p.parent.name.startswith("."))
            raise RacelogError(
                f"no {what} {study_id!r} under {root} ({folder} there: {', '.join(have) or 'none'})"
            )
        try:
            manifest = json.loads(path.read_bytes().decode("utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise RacelogError(f"{path}: not a valid {what} manifest ({first_line(exc)})") from None
        check_manifest(path, manifest, CONFIG_FIELDS[folder])
        return cls(root, study_id, manifest, folder)

    @classmethod
    def reopen(cls, root: str | os.PathLike, study_id: str, folder: str = "studies") -> Study:
        """A stopped study (or sweep) to run on: marked running, the resume noted."""
        study = cls.load(root, study_id, folder)
        study.check_stopped()
        study.manifest["status"] = "running"
        study.manifest.setdefault("resumed_at", []).append(now_iso())
        return study

    def check_stopped(self) -> None:
        """Refuse to go on with a study whose process, or a run of one of its jobs, is
        still alive on this host (two processes would write the same runs)."""
        m, what = self.manifest, _what(self.manifest)
        here = m.get("host") == socket.gethostname()
        alive = pid_alive(int(m.get("pid") or -1), pid_start_of(m))
        if m.get("status") == "running" and here and alive:
            raise RacelogError(
                f"{what} {self.study_id} is still running (pid {m['pid']}); stop it first"
            )
        for name, job in m.get("jobs", {}).items():
            run = self.root / str(job.get("run_id")) / "run.json"
            if job.get("status") == "running" and job.get("run_id") and run.is_file():
                try:
                    manifest = read_manifest(run)
                except RacelogError:
                    continue
                if effective_status(manifest) == "running":
                    raise RacelogError(
                        f"{what} {self.study_id}: job {name} is still writing run "
                        f"{job['run_id']} (pid {manifest.get('pid')}); stop it first"
                    )

    def mark_running(self) -> None:
        """This process runs the study now: its pid and host, for check_stopped."""
        self.manifest.update(
            pid=os.getpid(), pid_start=process_start(os.getpid()), host=socket.gethostname()
        )

    def encoded(self) -> bytes:
        return json.dumps(self.manifest, indent=2, default=str).encode()

    def save(self) -> None:
        write_atomic(self.file, self.encoded())

    def log_path(self, job: str) -> Path:
        return self.dir / "logs" / f"{job}.log"

    def run_finished(self, run_id: str) -> bool:
        run = self.root / run_id / "run.json"
        return run.is_file() and read_manifest(run).get("status") == "finished"

    def set_aside(self, run_id: str) -> None:
        """Move an unfinished run out of the root's way; it is kept, not deleted."""
        if (self.root / run_id).exists():
            stale = self.dir / "stale"
            stale.mkdir(exist_ok=True)
            k = len(list(stale.glob(f"{run_id}*")))
            shutil.move(self.root / run_id, stale / f"{run_id}.{k}")

    def finish(self, status: str) -> None:
        self.manifest.update(status=status, finished_at=now_iso())
        self.save()


def per_setting_label(method: str, setting: str) -> str:
    """The label of a method's best candidate for a setting in a study's per-setting
    evaluation (run STUDY-eval-paper): METHOD.SETTING."""
    return f"{method}.{setting}"


def distinct_candidates(rows: list[dict]) -> list[dict]:
    """Candidate score rows without a run's ``best`` where the run's every snapshot is a
    candidate too (the same network twice, as a study's rows may hold it)."""
    labels = {r["candidate"] for r in rows}
    prefixes = {label.rsplit(".", 1)[0] for label in labels if label.count(".") >= 2}
    return [r for r in rows if r["candidate"] not in prefixes]


def find_runs(
    root: str | os.PathLike = "recordings",
    *,
    kind: str | None = None,
    status: str | None = None,
    tags: dict[str, str] | None = None,
    study: str | None = None,
    sweep: str | None = None,
    since: str | None = None,
    sort: str = "started",
    limit: int | None = None,
) -> list[dict[str, Any]]:
    """The manifests of the runs under ``root`` that match every filter (``tags`` all of
    them; ``study`` or ``sweep`` its runs; ``since`` an ISO date or time), sorted by
    ``sort``. A root, study or sweep that does not exist is an error, not an empty list."""
    check_root(root)
    for folder, name in (("studies", study), ("sweeps", sweep)):
        if name is not None:
            Study.load(root, name, folder)  # one line if there is no such study or sweep
    chosen = {"study": study, "sweep": sweep}
    tags = dict(tags or {}) | {k: v for k, v in chosen.items() if v}
    return select_runs(list_runs(root), kind, status, tags, since, sort, limit)

"""Runs on disk: run ids, the manifest (run.json) with config, seed and versions, and
finding and listing the runs of a recordings root."""

from __future__ import annotations

import contextlib
import fcntl
import functools
import json
import os
import platform
import re
import secrets
import shutil
import socket
import subprocess
import sys
import time
from collections.abc import Mapping
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from racelog import __version__
from racelog.errors import RacelogError, WriteFailed, first_line
from racelog.model.track import load_map
from racelog.signals import pid_alive
from racelog.store.parts import DamagedPart, compact_run, table_files
from racelog.store.schema import TABLES

NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,79}$")


def now_iso() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


def new_run_id(kind: str) -> str:
    stamp = datetime.now(UTC).strftime("%Y%m%d-%H%M%S")
    return f"{kind}-{stamp}-{secrets.token_hex(3)}"


RESERVED = ("datasets", "studies", "sweeps", "trash")  # folders of a recordings root
RESERVED_WHAT = {"datasets": "expert data sets", "studies": "studies", "sweeps": "sweeps",
                 "trash": "removed runs (racelog rm)"}  # fmt: skip


def validate_name(name: str) -> str:
    if not NAME_RE.match(name):
        raise RacelogError(
            f"invalid run name {name!r}: use 1-80 letters, digits, '.', '_' or '-', "
            "starting with a letter or digit"
        )
    if name in RESERVED:
        folders = ", ".join(RESERVED)
        raise RacelogError(f"invalid run name {name!r}: {folders} are folders of a root")
    return name


def versions() -> dict[str, str | None]:
    """What a run's manifest records of the software and processor that made it."""
    return dict(_versions())


@functools.cache  # once a process: its code and packages do not change under it (git: 20 ms)
def _versions() -> dict[str, str | None]:
    def version(pkg: str) -> str | None:
        try:
            return metadata.version(pkg)
        except metadata.PackageNotFoundError:
            return None

    return {
        "racelog": __version__,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "torch": version("torch"),
        "pyarrow": pa.__version__,
        "duckdb": version("duckdb"),
        "mcap": version("mcap"),
        "git_commit": git_commit(),
        **cpu_facts(),
    }


def cpu_facts() -> dict[str, str | None]:
    """What picks the numeric kernels (docs/repeatability.md): the processor, its widest
    vector instructions, and the environment variables that cap them."""
    model, flags = None, set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name" and model is None:
                model = value.strip()
            elif key.strip() == "flags" and not flags:
                flags = set(value.split())
    except OSError:
        pass
    isa = next((i for i in ("avx512f", "avx2", "sse4_2") if i in flags), None)
    caps = (
        "RACELOG_PORTABLE",
        "ATEN_CPU_CAPABILITY",
        "MKL_CBWR",
        "MKL_ENABLE_INSTRUCTIONS",
        "OPENBLAS_CORETYPE",
    )
    return {
        "machine": platform.machine(),
        "cpu": model,
        "cpu_isa": isa,
        **{k.lower(): os.environ.get(k) for k in caps},
    }


def git_commit() -> str | None:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=Path(__file__).resolve().parent,
            capture_output=True,
            text=True,
            timeout=5,
            check=False,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None


def temp_twin(path: Path) -> Path:
    """A hidden name beside ``path`` that no other process uses, to write under before a
    rename puts the file (or folder) in place."""
    return path.with_name(f".{path.name}.{os.getpid()}-{secrets.token_hex(3)}.tmp")


_TEMP_TWIN = re.compile(r"^\..+\.(\d+)-[0-9a-f]{6}\.tmp$")
LEFTOVER_AGE = 600.0  # seconds: no temporary name of racelog's lives this long


def remove_leftovers(folder: Path) -> list[Path]:
    """Remove what a kill left in ``folder`` between writing under a temporary name
    (``temp_twin``'s) and the rename: those of a process gone from this host and older
    than LEFTOVER_AGE (a root shared with other hosts keeps their young ones). Only
    commands that write call this; the paths removed."""
    removed = []
    try:
        entries = list(os.scandir(folder))
    except OSError:
        return removed
    now = datetime.now(UTC).timestamp()
    for entry in entries:
        match = _TEMP_TWIN.match(entry.name)
        try:
            old = now - entry.stat(follow_symlinks=False).st_mtime > LEFTOVER_AGE
        except OSError:
            continue
        if not match or not old or pid_alive(int(match.group(1))):
            continue
        path = Path(entry.path)
        if entry.is_dir(follow_symlinks=False):
            shutil.rmtree(path, ignore_errors=True)
        else:
            path.unlink(missing_ok=True)
        removed.append(path)
    return removed


def rename_into_place(tmp: Path, final: Path) -> bool:
    """Rename a folder built under ``tmp`` to ``final`` (atomic); if a folder of that name
    is there, False and ``tmp`` removed."""
    try:
        os.rename(tmp, final)
    except OSError:
        shutil.rmtree(tmp, ignore_errors=True)
        return False
    return True


class LockHeld(RacelogError):
    """A bounded folder lock that another process held past the bound."""


HOLDER = ".lock-holder"  # the pid of the process that holds a bounded folder lock


@contextlib.contextmanager
def folder_lock(folder: Path, seconds: float | None = None, what: str = ""):
    """An exclusive advisory lock on a folder (flock on its descriptor: nothing to clean
    up, released when the process dies), for renames that must happen together. With
    ``seconds`` the wait is bounded: after a second one line says who holds ``what``,
    and past ``seconds`` a RacelogError says so."""
    fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
    try:
        if seconds is None:
            fcntl.flock(fd, fcntl.LOCK_EX)
        else:
            _bounded_flock(fd, folder, seconds, what)
            with contextlib.suppress(OSError):
                (folder / HOLDER).write_text(str(os.getpid()))
        yield
    finally:
        os.close(fd)


def _bounded_flock(fd: int, folder: Path, seconds: float, what: str) -> None:
    start, told = time.monotonic(), False
    while True:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            return
        except BlockingIOError:
            pass
        waited = time.monotonic() - start
        if waited > seconds or (waited > 1.0 and not told):
            try:
                holder = f"pid {int((folder / HOLDER).read_text())}"
            except (OSError, ValueError):
                holder = "another process"
            if waited > seconds:
                raise LockHeld(
                    f"{what} is held by {holder} for over {seconds:.0f} s; try again when it ends"
                )
            print(f"racelog: waiting for {what}, held by {holder}", file=sys.stderr)
            told = True
        time.sleep(0.05)


def write_atomic(path: Path, data: bytes, durable: bool = True) -> None:
    """Write a file whole or not at all (a temporary name of this process, then a rename;
    on failure the temporary is removed).
    ``durable`` also syncs it to disk first (a kill never needs that: a power cut does);
    a heartbeat, rewritten every few seconds, skips the sync (3 ms each here)."""
    tmp = temp_twin(path)
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            if durable:
                os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:  # a full disk, say: no half-written temporary left behind
        tmp.unlink(missing_ok=True)
        raise


def json_default(obj):
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"cannot store {type(obj).__name__} in run.json")


MANIFEST_BYTES = 64 << 20  # a run.json larger than this is not one racelog wrote
# what every run.json holds, by field: the types racelog writes (None where allowed)
MANIFEST_FIELDS: dict[str, tuple[type, ...]] = {
    "run_id": (str,),
    "kind": (str,),
    "status": (str,),
    "config": (dict, type(None)),
    "counts": (dict,),
    "tags": (dict, type(None)),
    "map": (dict, type(None)),
    "seed": (int, type(None)),
    "started_at": (str, type(None)),
    "episodes_by_phase": (dict,),
    "pid": (int,),
    "pid_start": (str, type(None)),
    "writer_pid_start": (str, type(None)),
}
REQUIRED_FIELDS = ("run_id", "status")  # what every reader of a run needs


def read_manifest(path: Path) -> dict[str, Any]:
    """A run's manifest, checked at the door: one line naming the file and the field for
    anything racelog did not write."""
    try:
        with open(path, "rb") as fh:
            raw = fh.read(MANIFEST_BYTES + 1)
        if len(raw) > MANIFEST_BYTES:
            raise RacelogError(f"{path}: a run manifest larger than {MANIFEST_BYTES:,} bytes")
        manifest = json.loads(raw.decode("utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise RacelogError(f"{path}: unreadable run manifest ({first_line(exc)})") from None
    if not isinstance(manifest, dict):
        raise RacelogError(f"{path}: not a run manifest (a JSON {type(manifest).__name__})")
    for field in REQUIRED_FIELDS:
        if field not in manifest:
            raise RacelogError(f"{path}: not a run manifest (no {field!r})")
    for field, types in MANIFEST_FIELDS.items():
        value = manifest.get(field)
        if field in manifest and (not isinstance(value, types) or isinstance(value, bool)):
            raise RacelogError(f"{path}: run manifest field {field!r} is {value!r}"[:300])
    counts = manifest.get("counts", {})
    if not all(isinstance(v, int) and not isinstance(v, bool) for v in counts.values()):
        raise RacelogError(f"{path}: run manifest field 'counts' is {counts!r}"[:300])
    return manifest


def pid_start_of(manifest: dict[str, Any]) -> str | None:
    """The writer's recorded start (a manifest from before it was recorded has none)."""
    value = manifest.get("pid_start")
    return value if isinstance(value, str) else None


def writer_alive(manifest: dict[str, Any]) -> bool:
    """Whether the run's writer process still runs: its pid, and its recorded start where
    the manifest has one (a pid reused by another process is not the writer)."""
    start = manifest.get("writer_pid_start")
    return pid_alive(
        int(manifest.get("writer_pid") or -1), start if isinstance(start, str) else None
    )


def effective_status(manifest: dict[str, Any], stale_after: float = 120.0) -> str:
    """A 'running' run whose process is gone (same host) or silent too long is interrupted."""
    status = manifest.get("status", "running")
    if status != "running":
        return status
    if manifest.get("host") == socket.gethostname():
        alive = pid_alive(int(manifest.get("pid", -1)), pid_start_of(manifest))
        return "running" if alive else "interrupted"
    beat = manifest.get("heartbeat_at")
    if beat:
        age = (datetime.now(UTC) - datetime.fromisoformat(beat)).total_seconds()
        limit = max(stale_after, 10 * float(manifest.get("flush_seconds", 2.0)))
        if age > limit:
            return "interrupted"
    return "running"


def run_manifests(root: str | os.PathLike) -> list[Path]:
    """Every RUN/run.json under root; a hidden folder (a run being created) is none."""
    return sorted(p for p in Path(root).glob("*/run.json") if not p.parent.name.startswith("."))


def list_runs(root: str | os.PathLike) -> list[dict[str, Any]]:
    """Manifests of all runs under root, oldest first, as they stand now: a 'running' run
    whose process is gone shows as interrupted, with its counts taken from the parts on
    disk (and ``unwritten_parts``, hand-overs its writer left); an unreadable run.json
    shows as 'corrupt' with the reason. Nothing is written."""
    runs = [manifest_now(path) for path in run_manifests(root)]
    return sorted(runs, key=lambda m: (m.get("started_at") or "", m["run_id"]))


def manifest_now(path: Path) -> dict[str, Any]:
    """One run's manifest as ``list_runs`` gives it (``path``: its run.json)."""
    try:
        m = read_manifest(path)
        status = effective_status(m)
    except (RacelogError, ValueError, TypeError) as exc:
        return {"run_id": path.parent.name, "status": "corrupt", "error": str(exc)}
    if m["run_id"] != path.parent.name:
        return {"run_id": path.parent.name, "status": "corrupt", "error": misnamed(path, m)}
    if status == "interrupted" and m.get("status") == "running":
        m["counts"] = counts_on_disk(path.parent) or m.get("counts")
    if status == "interrupted":  # parts its writer never wrote: `racelog repair` writes them
        m["unwritten_parts"] = len(list(path.parent.glob(".columns-*.json")))
    m["status"] = status
    return m


def misnamed(path: Path, m: dict[str, Any]) -> str:
    """Why a run folder whose run.json names another run is left out (a copy, ``cp -r``)."""
    return (
        f"run folder {path.parent.name} holds run {m['run_id']!r} (a copy of it?): left out "
        "of runs and queries, never merged into that run; give the copy its own run id"
    )


def counts_on_disk(run: Path) -> dict[str, int] | None:
    """Rows per table in a run's committed Parquet parts (their footers only)."""
    import pyarrow.parquet as pq

    counts = {}
    try:
        for table in TABLES:
            counts[table] = sum(
                pq.ParquetFile(p).metadata.num_rows for p in table_files(run, table)
            )
    except (OSError, pa.ArrowException):
        return None
    return counts


def episodes_by_phase(run: Path) -> dict[str, int] | None:
    """Episode rows per phase (train, eval) in a run's committed Parquet parts."""
    import pyarrow.parquet as pq

    out: dict[str, int] = {}
    try:
        for part in table_files(run, "episodes"):
            phases = pq.read_table(part, columns=["phase"]).column("phase")
            for entry in phases.value_counts().to_pylist():
                out[entry["values"]] = out.get(entry["values"], 0) + entry["counts"]
    except (OSError, pa.ArrowException):
        return None
    return out


def recorded_phases(root: str | os.PathLike, manifest: dict) -> dict[str, int]:
    """A run's episodes per phase: from its manifest, or from its Parquet parts for a
    manifest without ``episodes_by_phase``."""
    phases = manifest.get("episodes_by_phase")
    if phases is None:
        phases = episodes_by_phase(Path(root) / manifest["run_id"]) or {}
    return phases


def readable_runs(root: str | os.PathLike) -> list[str]:
    """Ids of the runs under root whose run.json can be read (what queries cover)."""
    out = []
    for path in run_manifests(root):
        try:
            if isinstance(json.loads(path.read_text()), dict):
                out.append(path.parent.name)
        except (OSError, ValueError):
            continue
    return out


def run_folder(root: str | os.PathLike, run_id: str) -> Path:
    """The one door from a run id to its folder: a folder directly under the root, after
    links are resolved. '..', '.', absolute paths, separators and the root's own folders
    are refused in one line, before anything is read."""
    check_run_id(run_id)
    path = Path(root) / run_id
    if path.exists() and path.resolve().parent != Path(root).resolve():
        raise RacelogError(f"run {run_id!r} links outside the recordings root {root}")
    return path


def check_run_id(run_id: str) -> str:
    """A run id that names a folder directly under a root, or one line saying why not."""
    if run_id in RESERVED:
        raise RacelogError(
            f"{run_id!r} is not a run: ROOT/{run_id} is racelog's folder of {RESERVED_WHAT[run_id]}"
        )
    if not isinstance(run_id, str) or not NAME_RE.match(run_id):
        raise RacelogError(
            f"invalid run id {run_id!r}: a run is a folder directly under the root, named "
            "with letters, digits, '.', '_' or '-' (no '/', no '..')"
        )
    return run_id


def find_run(root: str | os.PathLike, run_id: str) -> Path:
    path = run_folder(root, run_id)
    if not (path / "run.json").is_file():
        raise RacelogError(f"no run {run_id!r} under {root} (see 'racelog runs --root {root}')")
    return path


def run_track(manifest: dict[str, Any]):
    """The map a run was recorded on, checked against its sha256."""
    info = manifest.get("map") or {}
    track = load_map(info.get("name", "barto-big"))
    if info.get("sha256") and info["sha256"] != track.sha256:
        raise RacelogError(
            f"run {manifest['run_id']} used a map {info['name']!r} whose text differs from "
            f"the one found now (sha256 {info['sha256'][:12]})"
        )
    return track


# -- finding, tagging and removing runs ------------------------------------------------------
TAG_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,39}$")
SORT_KEYS = ("started", "run_id", "kind", "status", "episodes", "goal")


def check_tags(tags: dict[str, str]) -> dict[str, str]:
    """Tags are short names and values: what filters and tables show."""
    if not isinstance(tags, Mapping):
        raise RacelogError(
            f"tags are a mapping of key to value ({{'team': 'a'}}), got {type(tags).__name__} "
            f"{tags!r}"[:200]
        )
    for key, value in tags.items():
        text = str(value)
        if not TAG_RE.match(str(key)) or not 0 < len(text) <= 80 or not text.isprintable():
            raise RacelogError(
                f"invalid tag {f'{key}={value}'!r}: a key of letters, digits, '.', '_' or '-' "
                "and a value of 1-80 printable characters"
            )
    return {str(k): str(v) for k, v in tags.items()}


def parse_tags(items: list[str] | None) -> dict[str, str]:
    """``["team=a", "try=3"]`` as a dict; one clear error for a malformed one."""
    out = {}
    for item in items or []:
        key, eq, value = item.partition("=")
        if not eq:
            raise RacelogError(f"a tag is KEY=VALUE, got {item!r}")
        out[key.strip()] = value.strip()
    return check_tags(out)


def select_runs(
    runs: list[dict[str, Any]],
    kind: str | None = None,
    status: str | None = None,
    tags: dict[str, str] | None = None,
    since: str | None = None,
    sort: str = "started",
    limit: int | None = None,
) -> list[dict[str, Any]]:
    """The runs matching every filter, sorted (``goal`` and ``episodes`` highest first)."""
    if sort not in SORT_KEYS:
        raise RacelogError(f"unknown sort key {sort!r}: use {', '.join(SORT_KEYS)}")
    if since is not None:
        try:
            since = datetime.fromisoformat(since).isoformat()[: len(since)]
        except ValueError:
            raise RacelogError(f"--since takes a date like 2026-12-16, got {since!r}") from None
    out = [
        m
        for m in runs
        if (kind is None or m.get("kind") == kind)
        and (status is None or m.get("status") == status)
        and all((m.get("tags") or {}).get(k) == v for k, v in (tags or {}).items())
        and (since is None or (m.get("started_at") or "") >= since)
    ]
    keys = {
        "started": lambda m: (m.get("started_at") or "", m["run_id"]),
        "run_id": lambda m: m["run_id"],
        "kind": lambda m: (m.get("kind") or "", m["run_id"]),
        "status": lambda m: (m.get("status") or "", m["run_id"]),
        "episodes": lambda m: -((m.get("counts") or {}).get("episodes") or 0),
        "goal": lambda m: -max((g for g in headline_goal(m) if g is not None), default=-1.0),
    }
    out.sort(key=keys[sort])
    return out if limit is None else out[: max(limit, 0)]


URL_ROOT = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*://")  # file:///..., s3://...


def check_local_root(root: str | os.PathLike, what: str) -> None:
    """A root that ``what`` writes to or lists is a folder here, not a URL (URL roots are
    read by the queries alone: docs/storage.md)."""
    if isinstance(root, str) and URL_ROOT.match(root):
        raise RacelogError(
            f"--root {root}: {what} needs a folder on this machine; a URL root is read by "
            "racelog query and racelog sql only"
        )


def check_root(root: str | os.PathLike) -> None:
    """A root to read from exists (a mistyped --root is not an empty one)."""
    check_local_root(root, "this command")
    if not os.path.isdir(root):
        raise RacelogError(
            f"no recordings root {str(root)!r} here (record a run first, or give --root)"
        )


def _writable(root: str | os.PathLike, run_id: str) -> tuple[Path, dict[str, Any]]:
    """A run that no process is writing, and its manifest."""
    path = find_run(root, run_id)
    manifest = read_manifest(path / "run.json")
    _not_running(run_id, manifest)
    return path, manifest


def _not_running(run_id: str, manifest: dict[str, Any]) -> None:
    if effective_status(manifest) == "running":
        raise RacelogError(f"run {run_id} is running (pid {manifest.get('pid')}); wait for it")


def tag_run(root: str | os.PathLike, run_id: str, tags: dict[str, str]) -> dict[str, str]:
    """Add (or change) tags of a finished run; its tags afterwards."""
    tags = check_tags(tags)  # before the run is looked up: a bad argument says so first
    path, manifest = _writable(root, run_id)
    manifest["tags"] = (manifest.get("tags") or {}) | tags
    write_atomic(path / "run.json", json.dumps(manifest, indent=2, default=json_default).encode())
    return manifest["tags"]


def remove_run(root: str | os.PathLike, run_id: str, purge: bool = False) -> Path | None:
    """Move a run that is not running to ROOT/trash/ (or delete it with ``purge``); a run
    whose manifest is corrupt (``racelog runs`` says so) can be removed too."""
    import shutil

    path = find_run(root, run_id)
    try:
        manifest = read_manifest(path / "run.json")
    except RacelogError:
        manifest = None  # not a manifest racelog writes: no process of racelog's is writing it
    if manifest is not None:
        _not_running(run_id, manifest)
    if purge:
        shutil.rmtree(path)
        return None
    trash = Path(root) / "trash"
    trash.mkdir(exist_ok=True)
    target = trash / f"{run_id}.{datetime.now(UTC).strftime('%Y%m%d-%H%M%S')}"
    path.rename(target)
    return target


def compact_runs(root: str | os.PathLike, run_ids: list[str] | None = None) -> dict[str, Any]:
    """Compact the parts of finished runs into one file per table (every run under the
    root if none are named): per run the number of files replaced, or why it was left as
    it is: it has not finished (its parts are kept: an interrupted run resumes from
    them), or a part is not a whole Parquet file."""
    check_root(root)
    if run_ids is None:
        run_ids = [path.parent.name for path in run_manifests(root)]
    paths = {run_id: find_run(root, run_id) for run_id in run_ids}  # all named runs exist
    done: dict[str, Any] = {}
    for run_id, path in paths.items():
        try:
            status = effective_status(read_manifest(path / "run.json"))
        except RacelogError:  # `racelog runs` shows it corrupt
            status = "corrupt"
        if status != "finished":
            done[run_id] = f"{status}, not finished"
            continue
        try:
            done[run_id] = compact_run(path)
        except DamagedPart as exc:  # left as it is; the other runs go on
            done[run_id] = f"{exc}; queries leave it out with a warning"
        except OSError as exc:
            why = exc.strerror or type(exc).__name__
            raise WriteFailed(f"cannot compact run {run_id}: {why}") from None
    return done


def headline_goal(m: dict) -> tuple[float | None, float | None]:
    """A run's headline (its own agent's mean goal rate over the evaluated settings) as
    (sampled, exact); None where it has none (run.json of older runs: sampled only)."""
    h = m.get("headline") or {}
    return h.get("goal_rate"), h.get("p_goal")


def run_seconds(m: dict) -> float | None:
    """Seconds from a run's start to its end (or its last heartbeat); None if unknown."""
    start, end = m.get("started_at"), m.get("finished_at") or m.get("heartbeat_at")
    try:
        return (datetime.fromisoformat(end) - datetime.fromisoformat(start)).total_seconds()
    except (TypeError, ValueError):
        return None


def key_config(m: dict) -> str:
    """The few config values that tell runs apart at a glance."""
    c = m.get("config") or {}
    if "dqn" in c:
        d = c["dqn"]
        return f"{d.get('mode')} {d.get('episodes'):,} ep"
    if "sb3" in c:
        d = c["sb3"]
        return f"{d.get('algo')} {d.get('mode')} {d.get('timesteps'):,} mv"
    if "learner" in c:
        return f"{(c.get('dataset_meta') or {}).get('recipe', '?')}"
    if "agents" in c:
        n = len(c["agents"])
        return f"{n} agent{'s' if n != 1 else ''}"
    return ""

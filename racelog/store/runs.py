"""Runs on disk: run ids, the manifest (run.json) with config, seed and versions, and
finding and listing the runs of a recordings root."""

from __future__ import annotations

import json
import os
import platform
import re
import secrets
import socket
import subprocess
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from racelog import __version__
from racelog.errors import RacelogError
from racelog.model.track import load_map

NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,79}$")


def now_iso() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


def new_run_id(kind: str) -> str:
    stamp = datetime.now(UTC).strftime("%Y%m%d-%H%M%S")
    return f"{kind}-{stamp}-{secrets.token_hex(3)}"


def validate_name(name: str) -> str:
    if not NAME_RE.match(name):
        raise RacelogError(
            f"invalid run name {name!r}: use 1-80 letters, digits, '.', '_' or '-', "
            "starting with a letter or digit"
        )
    return name


def versions() -> dict[str, str | None]:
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


def write_atomic(path: Path, data: bytes) -> None:
    """Write a file whole or not at all (a temporary name of this process, then a rename)."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}-{secrets.token_hex(3)}.tmp")
    with open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def json_default(obj):
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"cannot store {type(obj).__name__} in run.json")


def read_manifest(path: Path) -> dict[str, Any]:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise RacelogError(f"{path}: unreadable run manifest ({exc})") from None


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def effective_status(manifest: dict[str, Any], stale_after: float = 120.0) -> str:
    """A 'running' run whose process is gone (same host) or silent too long is interrupted."""
    status = manifest.get("status", "running")
    if status != "running":
        return status
    if manifest.get("host") == socket.gethostname():
        return "running" if _pid_alive(int(manifest.get("pid", -1))) else "interrupted"
    beat = manifest.get("heartbeat_at")
    if beat:
        age = (datetime.now(UTC) - datetime.fromisoformat(beat)).total_seconds()
        limit = max(stale_after, 10 * float(manifest.get("flush_seconds", 2.0)))
        if age > limit:
            return "interrupted"
    return "running"


def list_runs(root: str | os.PathLike) -> list[dict[str, Any]]:
    """Manifests of all runs under root, oldest first, as they stand now: a 'running' run
    whose process is gone shows as interrupted, with its counts taken from the parts on
    disk; an unreadable run.json shows as 'corrupt' with the reason. Nothing is written."""
    root = Path(root)
    runs = []
    for path in sorted(root.glob("*/run.json")):
        try:
            m = read_manifest(path)
            if not isinstance(m, dict) or "run_id" not in m:
                raise RacelogError(f"{path}: not a run manifest")
            status = effective_status(m)
        except (RacelogError, ValueError, TypeError) as exc:
            runs.append({"run_id": path.parent.name, "status": "corrupt", "error": str(exc)})
            continue
        if status == "interrupted" and m.get("status") == "running":
            m["counts"] = counts_on_disk(path.parent) or m.get("counts")
        m["status"] = status
        runs.append(m)
    return sorted(runs, key=lambda m: (m.get("started_at") or "", m["run_id"]))


def counts_on_disk(run: Path) -> dict[str, int] | None:
    """Rows per table in a run's committed Parquet parts (their footers only)."""
    import pyarrow.parquet as pq

    counts = {}
    try:
        for table in ("steps", "episodes", "metrics"):
            counts[table] = sum(
                pq.ParquetFile(p).metadata.num_rows for p in (run / table).glob("part-*.parquet")
            )
    except (OSError, pa.ArrowException):
        return None
    return counts


def readable_runs(root: str | os.PathLike) -> list[str]:
    """Ids of the runs under root whose run.json can be read (what queries cover)."""
    out = []
    for path in sorted(Path(root).glob("*/run.json")):
        try:
            if isinstance(json.loads(path.read_text()), dict):
                out.append(path.parent.name)
        except (OSError, ValueError):
            continue
    return out


def find_run(root: str | os.PathLike, run_id: str) -> Path:
    path = Path(root) / run_id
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

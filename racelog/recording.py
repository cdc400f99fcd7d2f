"""Runs on disk: the manifest, and streaming of steps, episodes and metrics to Parquet and MCAP.

Layout of a run (the data contract; see README "Data contract"):

    <root>/<run_id>/run.json              manifest (status running/finished/failed/interrupted)
    <root>/<run_id>/run-000001.mcap ...   MCAP parts, one per flush, each a complete file
    <root>/<run_id>/episodes/*.parquet    one row per episode
    <root>/<run_id>/steps/*.parquet       one row per step
    <root>/<run_id>/metrics/*.parquet     training metrics (long format)
    <root>/<run_id>/agents/  replays/

Every file is written under a hidden temporary name and renamed into place, so
a run killed at any moment leaves only complete files: it loses at most what
was buffered since the last flush (``flush_seconds``).
"""

from __future__ import annotations

import json
import os
import platform
import queue
import re
import secrets
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from racelog import __version__, mcapcodec
from racelog.errors import RacelogError
from racelog.physics import ACTIONS, GAMMA
from racelog.physics import OUTCOMES as MOVE_OUTCOMES
from racelog.planning import ACTION_CLASSES  # code 3 (or -1) = not computed

EPISODE_OUTCOMES = ("timeout", "goal", "crash")  # code = outcome of the last move
NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,79}$")

_STR = pa.dictionary(pa.int32(), pa.string())
STEP_SCHEMA = pa.schema(
    [("run_id", _STR), ("phase", _STR), ("agent", _STR), ("setting", _STR)]
    + [("episode", pa.int32()), ("step", pa.int32())]
    + [(c, pa.int16()) for c in ("x", "y", "vx", "vy")]
    + [(c, pa.int8()) for c in ("action", "ax", "ay", "applied_ax", "applied_ay")]
    + [(c, pa.int16()) for c in ("next_x", "next_y", "next_vx", "next_vy")]
    + [("reward", pa.float32()), ("outcome", _STR), ("action_class", _STR)]
)
EPISODE_SCHEMA = pa.schema(
    [("run_id", _STR), ("phase", _STR), ("agent", _STR), ("setting", _STR)]
    + [(c, pa.int32()) for c in ("episode", "start_x", "start_y", "start_vx", "start_vy")]
    + [
        ("outcome", _STR),
        ("steps", pa.int32()),
        ("total_reward", pa.float64()),
        ("discounted_return", pa.float64()),
    ]
)
METRIC_SCHEMA = pa.schema(
    [
        ("run_id", _STR),
        ("agent", _STR),
        ("metric", _STR),
        ("index", pa.int64()),
        ("value", pa.float64()),
    ]
)


def _required(schema: pa.Schema, nullable: tuple[str, ...] = ()) -> pa.Schema:
    """Columns never null are declared so: Parquet then skips their definition levels
    (measured 20% less Parquet encoding time for the step table)."""
    return pa.schema([f.with_nullable(f.name in nullable) for f in schema])


STEP_SCHEMA = _required(STEP_SCHEMA, nullable=("action_class",))
EPISODE_SCHEMA, METRIC_SCHEMA = _required(EPISODE_SCHEMA), _required(METRIC_SCHEMA)
TABLES = {"steps": STEP_SCHEMA, "metrics": METRIC_SCHEMA, "episodes": EPISODE_SCHEMA}
MCAP_MESSAGE = {"steps": "StepBatch", "episodes": "EpisodeBatch", "metrics": "MetricBatch"}
CODED = {"outcome", "action_class"}  # int code columns stored as strings in Parquet
MAX_MESSAGE_ROWS = 65_536
# Row-group min/max only where queries filter (DuckDB skips parts by them); the rest cost
# a quarter of the Parquet write and filter nothing.
STATISTICS = ["run_id", "phase", "agent", "setting", "episode", "metric"]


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
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def _coded(codes: np.ndarray, names: list[str]) -> pa.Array:
    codes = np.asarray(codes).astype(np.int32)
    mask = (codes < 0) | (codes >= len(names))
    return pa.DictionaryArray.from_arrays(
        pa.array(np.where(mask, 0, codes), mask=mask), pa.array(names)
    )


def _constant(value: str, n: int) -> pa.Array:
    return pa.DictionaryArray.from_arrays(pa.array(np.zeros(n, dtype=np.int32)), pa.array([value]))


def _merge_runs(chunks, schema: pa.Schema):
    """Concatenate consecutive chunks that share constants and columns (order kept),
    straight into each column's stored dtype: one copy, and Arrow then takes it as is."""
    merged = []
    for constants, cols in chunks:
        if merged and merged[-1][0] == constants and merged[-1][1][0].keys() == cols.keys():
            merged[-1][1].append(cols)
        else:
            merged.append((constants, [cols]))
    out = []
    for constants, parts in merged:
        sizes = [len(next(iter(p.values()))) for p in parts]
        ends = np.cumsum(sizes)
        cols = {}
        for name in parts[0]:
            column = np.empty(int(ends[-1]), dtype=_stored_dtype(schema, name))
            for part, end, size in zip(parts, ends, sizes, strict=True):
                column[end - size : end] = part[name]
            cols[name] = column
        out.append((constants, _with_accelerations(cols)))
    return out


def _stored_dtype(schema: pa.Schema, name: str) -> np.dtype:
    """The numpy dtype a buffered column is stored with (int8 codes for coded strings
    and for the applied action index that ``Recorder.moves`` buffers)."""
    if name in CODED or name == "applied_action":
        return np.dtype(np.int8)
    return np.dtype(schema.field(name).type.to_pandas_dtype())


_AX, _AY = ACTIONS[:, 0].astype(np.int8), ACTIONS[:, 1].astype(np.int8)


def _with_accelerations(cols: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """ax, ay, applied_ax, applied_ay from the action indices that ``moves`` buffered."""
    if "applied_action" not in cols:
        return cols
    cols = dict(cols)
    applied, chosen = cols.pop("applied_action"), cols["action"]
    cols["ax"], cols["ay"] = _AX[chosen], _AY[chosen]
    cols["applied_ax"], cols["applied_ay"] = _AX[applied], _AY[applied]
    return cols


@dataclass
class _Buffer:
    """Pending batches of one table: (constant columns, array columns) pairs."""

    chunks: list[tuple[dict[str, str], dict[str, np.ndarray]]] = field(default_factory=list)
    rows: int = 0


class Recorder:
    """One run: its folder, its manifest and buffered writers for its three tables.

    Use as a context manager: leaving normally marks the run finished, Ctrl-C
    interrupted, an exception failed; data buffered so far is flushed in all
    three cases.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        kind: str,
        config: dict[str, Any],
        seed: int | None,
        track=None,
        name: str | None = None,
        flush_seconds: float = 2.0,
        max_rows: int = 131_072,
        argv: list[str] | None = None,
    ):
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.run_id = validate_name(name) if name else new_run_id(kind)
        self.path = self.root / self.run_id
        try:
            self.path.mkdir()  # atomic: two runs never share a folder
        except FileExistsError:
            raise RacelogError(f"run {self.run_id!r} already exists in {self.root}") from None
        for sub in (*TABLES, "agents", "replays"):
            (self.path / sub).mkdir()
        self.flush_seconds = flush_seconds
        self.max_rows = max_rows
        self.buffers = {t: _Buffer() for t in TABLES}
        self.parts = 0
        self.counts = {t: 0 for t in TABLES}
        self._last_flush = time.monotonic()
        self._schema_bytes = mcapcodec.file_descriptor_set()
        self.manifest: dict[str, Any] = {
            "run_id": self.run_id,
            "kind": kind,
            "status": "running",
            "argv": list(sys.argv if argv is None else argv),
            "config": config,
            "seed": seed,
            "map": None if track is None else {"name": track.name, "sha256": track.sha256},
            "versions": versions(),
            "host": socket.gethostname(),
            "pid": os.getpid(),
            "started_at": now_iso(),
            "finished_at": None,
            "heartbeat_at": now_iso(),
            "counts": self.counts,
            "flush_seconds": flush_seconds,
        }
        self._manifest_lock = threading.Lock()
        self._writer_error: Exception | None = None
        self._queue: queue.Queue = queue.Queue(maxsize=2)
        self._writer = threading.Thread(
            target=self._drain, name=f"racelog-writer-{self.run_id}", daemon=True
        )
        self._writer.start()
        for table, schema in TABLES.items():  # empty parts: SQL over the run binds from the start
            self._write_parquet(table, schema.empty_table(), 0)
        self._write_manifest()

    # -- writing ---------------------------------------------------------------------------
    def add(self, table: str, constants: dict[str, str], columns: dict[str, np.ndarray]) -> None:
        """Buffer rows of a table: ``constants`` are strings shared by the rows."""
        n = len(next(iter(columns.values())))
        if n == 0:
            return
        buf = self.buffers[table]
        buf.chunks.append(({"run_id": self.run_id, **constants}, columns))
        buf.rows += n
        if buf.rows >= self.max_rows or time.monotonic() - self._last_flush >= self.flush_seconds:
            self._enqueue()

    def steps(self, phase: str, agent: str, setting: str, **columns: np.ndarray) -> None:
        self.add("steps", {"phase": phase, "agent": agent, "setting": setting}, columns)

    def moves(
        self,
        phase: str,
        agent: str,
        setting: str,
        episode,
        step,
        states: np.ndarray,
        actions: np.ndarray,
        applied: np.ndarray,
        result,
        action_class=None,
    ) -> None:
        """Step rows for one batched move: states (N, 4), chosen and applied action indices,
        the simulator's StepBatch, and optionally action class codes. The accelerations
        (ax, ay, applied_ax, applied_ay) are looked up by the writer thread."""
        extra = {} if action_class is None else {"action_class": action_class}
        self.steps(
            phase,
            agent,
            setting,
            episode=episode,
            step=np.broadcast_to(step, len(states)),
            x=states[:, 0],
            y=states[:, 1],
            vx=states[:, 2],
            vy=states[:, 3],
            action=actions,
            applied_action=applied,
            next_x=result.x,
            next_y=result.y,
            next_vx=result.vx,
            next_vy=result.vy,
            reward=result.reward,
            outcome=result.outcome,
            **extra,
        )

    def episodes(self, phase: str, agent: str, setting: str, **columns: np.ndarray) -> None:
        self.add("episodes", {"phase": phase, "agent": agent, "setting": setting}, columns)

    def metrics(self, agent: str, index, **values) -> None:
        """One or more metrics at progress index/indices (episode or iteration)."""
        idx = np.atleast_1d(np.asarray(index, dtype=np.int64))
        for metric, value in values.items():
            vals = np.broadcast_to(np.asarray(value, dtype=np.float64), idx.shape)
            self.add("metrics", {"agent": agent, "metric": metric}, {"index": idx, "value": vals})

    def flush(self) -> None:
        """Write everything buffered and wait until it is on disk."""
        self._enqueue()
        self._sync()

    def _enqueue(self) -> None:
        """Hand the buffers to the writer thread (at most two parts wait: bounded memory)."""
        self._last_flush = time.monotonic()
        self._raise_writer_error()
        if not any(b.rows for b in self.buffers.values()):
            self._queue.put(None)  # heartbeat only
            return
        self.parts += 1
        job, self.buffers = (self.parts, self.buffers), {t: _Buffer() for t in TABLES}
        self._queue.put(job)

    def _sync(self) -> None:
        self._queue.join()
        self._raise_writer_error()

    def _raise_writer_error(self) -> None:
        if self._writer_error is not None:
            raise RacelogError(f"writing run {self.run_id} failed: {self._writer_error}")

    def _drain(self) -> None:
        while True:
            job = self._queue.get()
            try:
                if job == "stop":
                    return
                if job is not None and self._writer_error is None:
                    self._write_part(*job)
                self._heartbeat()
            except Exception as exc:  # surfaced in the recording thread
                self._writer_error = exc
            finally:
                self._queue.task_done()

    def _write_part(self, part: int, buffers: dict[str, _Buffer]) -> None:
        """One Parquet part per table and one MCAP part, committed steps first."""
        merged = {t: _merge_runs(b.chunks, TABLES[t]) for t, b in buffers.items() if b.rows}
        staged = []
        for table, chunks in merged.items():
            arrow = pa.concat_tables([self._arrow(table, c, cols) for c, cols in chunks])
            staged.append(self._write_parquet(table, arrow, part, commit=False))
        messages = [m for table, chunks in merged.items() for m in self._messages(table, chunks)]
        staged.append(self._write_mcap(messages, part, commit=False))
        # Commit steps before episodes: an episode row never shows without its steps.
        for tmp, final in staged:
            os.replace(tmp, final)
        for table, buf in buffers.items():
            self.counts[table] += buf.rows

    def _arrow(self, table: str, constants: dict[str, str], cols: dict[str, np.ndarray]):
        schema = TABLES[table]
        n = len(next(iter(cols.values())))
        arrays = []
        for f in schema:
            if f.name in constants:
                arrays.append(_constant(constants[f.name], n))
            elif f.name == "outcome":
                names = MOVE_OUTCOMES if table == "steps" else EPISODE_OUTCOMES
                arrays.append(_coded(cols["outcome"], names))
            elif f.name == "action_class":
                arrays.append(_coded(cols.get("action_class", np.full(n, -1)), ACTION_CLASSES))
            else:
                arrays.append(pa.array(np.asarray(cols[f.name]), type=f.type))
        return pa.Table.from_arrays(arrays, schema=schema)

    def _messages(self, table: str, chunks) -> list[tuple[str, bytes]]:
        msg = MCAP_MESSAGE[table]
        out = []
        for constants, cols in chunks:
            n = len(next(iter(cols.values())))
            if "action_class" in (f for f, _ in mcapcodec.MESSAGES[msg]) and table == "steps":
                ac = np.asarray(cols.get("action_class", np.full(n, -1)))
                cols = {**cols, "action_class": np.where(ac < 0, 3, ac)}
            for lo in range(0, n, MAX_MESSAGE_ROWS):
                part = {k: np.asarray(v)[lo : lo + MAX_MESSAGE_ROWS] for k, v in cols.items()}
                out.append((msg, mcapcodec.encode(msg, {**constants, **part})))
        return out

    def _write_parquet(self, table: str, arrow: pa.Table, part: int, commit: bool = True):
        path = self.path / table / f"part-{part:06d}.parquet"
        tmp = path.with_name(f".{path.name}.tmp")
        strings = [f.name for f in arrow.schema if pa.types.is_dictionary(f.type)]
        pq.write_table(
            arrow, tmp, compression="lz4", use_dictionary=strings, write_statistics=STATISTICS
        )
        if commit:
            os.replace(tmp, path)
        return tmp, path

    def _write_mcap(self, messages: list[tuple[str, bytes]], part: int, commit: bool = True):
        from mcap.writer import CompressionType, Writer

        path = self.path / f"run-{part:06d}.mcap"
        tmp = path.with_name(f".{path.name}.tmp")
        with open(tmp, "wb") as fh:
            writer = Writer(fh, compression=CompressionType.LZ4, chunk_size=4 << 20)
            writer.start(profile="", library=f"racelog {__version__}")
            channels = {}
            for msg in mcapcodec.MESSAGES:
                schema_id = writer.register_schema(
                    name=f"{mcapcodec.PACKAGE}.{msg}", encoding="protobuf", data=self._schema_bytes
                )
                channels[msg] = writer.register_channel(
                    topic=mcapcodec.TOPICS[msg], message_encoding="protobuf", schema_id=schema_id
                )
            stamp = time.time_ns()
            for seq, (msg, data) in enumerate(messages):
                writer.add_message(
                    channels[msg], log_time=stamp, data=data, publish_time=stamp, sequence=seq
                )
            writer.finish()
        if commit:
            os.replace(tmp, path)
        return tmp, path

    # -- manifest --------------------------------------------------------------------------
    def _write_manifest(self) -> None:
        with self._manifest_lock:
            data = json.dumps(self.manifest, indent=2, default=_json_default).encode()
            write_atomic(self.path / "run.json", data)

    def _heartbeat(self) -> None:
        self.manifest["heartbeat_at"] = now_iso()
        self._write_manifest()

    def note(self, **entries: Any) -> None:
        """Add top-level facts to the manifest (e.g. chosen agents)."""
        self.manifest.update(entries)
        self._write_manifest()

    def close(self, status: str = "finished", error: str | None = None) -> None:
        try:
            self.flush()
        finally:
            self._queue.put("stop")
            self._writer.join()
        self.manifest["status"] = status
        self.manifest["finished_at"] = now_iso()
        if error:
            self.manifest["error"] = error
        self._write_manifest()

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close("finished")
        elif issubclass(exc_type, KeyboardInterrupt):
            self.close("interrupted")
        else:
            self.close("failed", error=f"{exc_type.__name__}: {exc}")


def _json_default(obj):
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"cannot store {type(obj).__name__} in run.json")


def discounted_return(rewards_at_end: np.ndarray, steps: np.ndarray) -> np.ndarray:
    """Discounted return of episodes whose only non-zero reward comes at the last step."""
    return rewards_at_end * GAMMA ** (np.asarray(steps) - 1)


# -- reading runs ---------------------------------------------------------------------------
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


def list_runs(root: str | os.PathLike, repair: bool = True) -> list[dict[str, Any]]:
    """Manifests of all runs under root, oldest first; stale 'running' runs marked interrupted."""
    root = Path(root)
    runs = []
    for path in sorted(root.glob("*/run.json")):
        m = read_manifest(path)
        status = effective_status(m)
        if repair and status != m.get("status"):
            m["status"] = status
            write_atomic(path, json.dumps(m, indent=2).encode())
        runs.append(m)
    return sorted(runs, key=lambda m: (m.get("started_at") or "", m["run_id"]))


def find_run(root: str | os.PathLike, run_id: str) -> Path:
    path = Path(root) / run_id
    if not (path / "run.json").is_file():
        raise RacelogError(f"no run {run_id!r} under {root} (see 'racelog runs --root {root}')")
    return path

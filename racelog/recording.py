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
was buffered since the last flush (``flush_seconds``). Parts are encoded by a
writer process beside the recording one (see "the writer process" below).
"""

from __future__ import annotations

import contextlib
import json
import mmap
import os
import platform
import re
import secrets
import signal
import socket
import subprocess
import sys
import threading
import time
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
CONSTANTS = {  # string columns given once per batch of rows
    "steps": ("run_id", "phase", "agent", "setting"),
    "episodes": ("run_id", "phase", "agent", "setting"),
    "metrics": ("run_id", "agent", "metric"),
}
# Columns buffered per row; steps also take the applied action index (see Recorder.moves).
BUFFERED = {
    t: [f.name for f in schema if f.name not in CONSTANTS[t]]
    + (["applied_action"] if t == "steps" else [])
    for t, schema in TABLES.items()
}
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


class _Arena:
    """One table's rows of one part, copied as they come into columns in their stored
    dtypes, then written to a hidden file of the run that the writer process reads in place.

    Copying at once (instead of keeping the caller's arrays until the part is written)
    keeps the recording thread's memory small and warm: holding arrays measured 13-20%
    of an evaluation; the columns are allocated once per run and reused part after part.
    """

    def __init__(self, table: str, capacity: int):
        self.table, self.capacity = table, capacity
        self.dtypes = {name: _stored_dtype(TABLES[table], name) for name in BUFFERED[table]}
        self._columns = {name: np.empty(capacity, dtype=dt) for name, dt in self.dtypes.items()}
        self.rows = 0
        self.runs: list[list] = []  # [constants, first row, end row, column names]

    def append(self, constants: dict[str, str], columns: dict[str, Any], n: int) -> None:
        lo, hi = self.rows, self.rows + n
        for name, values in columns.items():
            column = self._columns.get(name)
            if column is None:
                raise RacelogError(f"unknown column {name!r} for table {self.table}")
            column[lo:hi] = values
        names = list(columns)
        last = self.runs[-1] if self.runs else None
        if last is not None and last[0] == constants and last[3] == names:
            last[2] = hi
        else:
            self.runs.append([constants, lo, hi, names])
        self.rows = hi

    def write_to(self, path: Path) -> dict[str, Any]:
        """Write the rows so far to a new file ``path``; their layout, for ``unpack``."""
        used = {name for run in self.runs for name in run[3]}
        layout = {"path": str(path), "columns": [], "runs": self.runs}
        offset = 0
        with open(path, "xb") as fh:
            for name, column in self._columns.items():
                if name in used:
                    layout["columns"].append([name, self.dtypes[name].str, offset])
                    fh.write(memoryview(column[: self.rows]))
                    offset += self.rows * self.dtypes[name].itemsize
        return layout

    def clear(self) -> None:
        self.rows, self.runs = 0, []


def unpack(layout: dict[str, dict]) -> dict[str, list[tuple[dict[str, str], dict]]]:
    """The tables of a handed-over part: runs of (constants, columns), read in place."""
    merged = {}
    for table, arena in layout.items():
        body = _taken(Path(arena["path"]))
        rows = arena["runs"][-1][2]
        where = {name: (np.dtype(dt), off) for name, dt, off in arena["columns"]}
        runs = []
        for constants, lo, hi, names in arena["runs"]:
            cols = {}
            for name in names:
                dtype, off = where[name]
                column = np.frombuffer(body, dtype=dtype, count=rows, offset=off)
                cols[name] = column[lo:hi]
            runs.append((constants, _with_accelerations(cols)))
        merged[table] = runs
    return merged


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


def _start_writer_process() -> subprocess.Popen:
    """A writer process running this racelog (its package directory first on the path)."""
    here = str(Path(__file__).resolve().parent.parent)
    path = os.pathsep.join(p for p in (here, os.environ.get("PYTHONPATH")) if p)
    return subprocess.Popen(
        [sys.executable, "-c", "from racelog.recording import writer_main; writer_main()"],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        env={**os.environ, "PYTHONPATH": path},
        start_new_session=True,  # Ctrl-C reaches the recording process, which closes the run
    )


# Writer processes of finished runs, kept for the next run of this process: starting one
# costs a Python start-up (~0.3 s), more than a short evaluation takes.
_IDLE_WRITERS: list[subprocess.Popen] = []
_IDLE_LOCK = threading.Lock()
os.register_at_fork(after_in_child=_IDLE_WRITERS.clear)  # a fork's pipes are its parent's


def _take_writer() -> subprocess.Popen:
    with _IDLE_LOCK:
        while _IDLE_WRITERS:
            proc = _IDLE_WRITERS.pop()
            if proc.poll() is None:
                return proc
    return _start_writer_process()


def _return_writer(proc: subprocess.Popen) -> None:
    with _IDLE_LOCK:
        _IDLE_WRITERS.append(proc)


class PartWriter:
    """Writes the files of one run's parts: a Parquet file per table and one MCAP file.

    Runs in the writer process (``writer_main``); every file goes under a hidden
    temporary name first and is renamed into place, steps before episodes.
    """

    def __init__(self, path: Path):
        self.path = path
        self._schema_bytes = mcapcodec.file_descriptor_set()

    def write_part(self, part: int, merged: dict) -> None:
        """One part: ``merged`` maps each table to runs of (constants, columns)."""
        staged = []
        for table, chunks in merged.items():
            arrow = pa.concat_tables([self._arrow(table, c, cols) for c, cols in chunks])
            staged.append(self.write_parquet(table, arrow, part, commit=False))
        messages = [m for table, chunks in merged.items() for m in self._messages(table, chunks)]
        staged.append(self.write_mcap(messages, part, commit=False))
        # Commit steps before episodes: an episode row never shows without its steps.
        for tmp, final in staged:
            os.replace(tmp, final)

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
            if table == "steps":  # the only message with action classes; 3 = not computed
                ac = np.asarray(cols.get("action_class", np.full(n, -1)))
                cols = {**cols, "action_class": np.where(ac < 0, 3, ac)}
            for lo in range(0, n, MAX_MESSAGE_ROWS):
                part = {k: np.asarray(v)[lo : lo + MAX_MESSAGE_ROWS] for k, v in cols.items()}
                out.append((msg, mcapcodec.encode(msg, {**constants, **part})))
        return out

    def write_parquet(self, table: str, arrow: pa.Table, part: int, commit: bool = True):
        path = self.path / table / f"part-{part:06d}.parquet"
        tmp = path.with_name(f".{path.name}.tmp")
        strings = [f.name for f in arrow.schema if pa.types.is_dictionary(f.type)]
        pq.write_table(
            arrow, tmp, compression="lz4", use_dictionary=strings, write_statistics=STATISTICS
        )
        if commit:
            os.replace(tmp, path)
        return tmp, path

    def write_mcap(self, messages: list[tuple[str, bytes]], part: int, commit: bool = True):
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


# -- the writer process ---------------------------------------------------------------------
# A recording process writes each part's columns to a hidden file of its run folder
# (.columns-PART-TABLE: the page cache holds it; the writer unlinks it as it maps it) and
# hands it to its own writer process with one JSON line on a pipe, so Parquet and MCAP
# encoding run beside the recording thread without sharing its interpreter lock. Each
# line is acknowledged with one JSON line ({"rows": {...}} or {"error": "..."}). The
# process ignores Ctrl-C and ends at end of input, after writing every part it was
# handed: a killed recording process loses only what it had not handed over yet.
def _taken(path: Path) -> mmap.mmap:
    """A read-only mapping of a handed-over columns file, which is unlinked at once."""
    fd = os.open(path, os.O_RDONLY)
    try:
        return mmap.mmap(fd, 0, access=mmap.ACCESS_READ)
    finally:
        os.close(fd)
        os.unlink(path)


def writer_main() -> None:
    """Entry point of the writer process: requests from stdin, acknowledgements to stdout."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    writer, failed = None, None
    for line in sys.stdin:
        header = json.loads(line)
        if header.get("close"):  # the run is over; the process waits for the next one
            writer, failed = None, None
            ack: dict[str, Any] = {"closed": True}
        else:
            try:
                if failed:
                    raise RuntimeError(failed)
                if "path" in header:
                    writer = PartWriter(Path(header["path"]))
                elif "part" in header:
                    writer.write_part(header["part"], unpack(header["layout"]))
                ack = {"rows": header.get("rows", {})}
            except Exception as exc:  # reported to the recording process, which raises it
                failed = failed or f"{type(exc).__name__}: {exc}"
                ack = {"error": failed}
        sys.stdout.write(json.dumps(ack) + "\n")
        sys.stdout.flush()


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
        self._arenas: dict[str, _Arena] = {}
        self.parts = 0
        self.counts = {t: 0 for t in TABLES}
        self._last_flush = time.monotonic()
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
        self._files = PartWriter(self.path)
        for table, schema in TABLES.items():  # empty parts: SQL over the run binds from the start
            self._files.write_parquet(table, schema.empty_table(), 0)
        self._write_manifest()
        self._writer_error: str | None = None
        self._pending = 0  # frames sent to the writer process and not yet acknowledged
        self._acked = threading.Condition()
        self._process = _take_writer()
        self._acks = threading.Thread(
            target=self._read_acks, name=f"racelog-acks-{self.run_id}", daemon=True
        )
        self._acks.start()
        self._send({"path": str(self.path)})

    # -- writing ---------------------------------------------------------------------------
    def add(self, table: str, constants: dict[str, str], columns: dict[str, Any]) -> None:
        """Record rows of a table: ``constants`` are strings shared by the rows."""
        n = len(next(iter(columns.values())))
        if n == 0:
            return
        arena = self._arenas.get(table)
        if arena is not None and arena.rows + n > arena.capacity:
            self._enqueue()
        if arena is None or n > arena.capacity:
            arena = self._arenas[table] = _Arena(table, max(self.max_rows, n))
        arena.append({"run_id": self.run_id, **constants}, columns, n)
        if time.monotonic() - self._last_flush >= self.flush_seconds:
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
        (ax, ay, applied_ax, applied_ay) are looked up by the writer process."""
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
        """Write everything recorded and wait until it is on disk.

        The last part is written by this thread while the writer process finishes what
        it was handed: waiting for it would leave this core idle.
        """
        self._raise_writer_error()
        layout, rows = self._hand_over()
        if layout:
            self._files.write_part(self.parts, unpack(layout))
            self._count(rows)
        self._sync()
        self._heartbeat()

    def _count(self, rows: dict[str, int]) -> None:
        with self._acked:
            for table, n in rows.items():
                self.counts[table] += n

    def _hand_over(self) -> tuple[dict[str, dict], dict[str, int]]:
        """Close the current part: its layout and row counts (empty if it has no rows)."""
        tables = [t for t, arena in self._arenas.items() if arena.rows]
        if not tables:
            return {}, {}
        paths = {t: self.path / f".columns-{self.parts + 1:06d}-{t}" for t in tables}
        try:
            layout = {t: self._arenas[t].write_to(paths[t]) for t in tables}
        except BaseException:  # Ctrl-C or a full disk: the rows stay for the next try
            for path in paths.values():
                path.unlink(missing_ok=True)
            raise
        self.parts += 1
        rows = {t: self._arenas[t].rows for t in tables}
        for t in tables:
            self._arenas[t].clear()
        return layout, rows

    def _enqueue(self) -> None:
        """Hand the current part to the writer process (a heartbeat if there is none)."""
        self._last_flush = time.monotonic()
        self._raise_writer_error()
        layout, rows = self._hand_over()
        if not layout:
            self._send({"beat": True})
            return
        try:
            self._send({"part": self.parts, "layout": layout, "rows": rows})
        except RacelogError:
            for arena in layout.values():
                Path(arena["path"]).unlink(missing_ok=True)
            raise

    def _send(self, header: dict[str, Any]) -> None:
        """One request to the writer process; at most two wait there (bounded memory)."""
        line = json.dumps(header).encode() + b"\n"
        with self._acked:
            while self._pending >= 2 and self._writer_error is None:
                self._acked.wait()
            self._raise_writer_error()
        try:
            self._process.stdin.write(line)
            self._process.stdin.flush()
        except OSError as exc:  # the writer died; its own report, if any, comes first
            self._acks.join(timeout=5)
            self._raise_writer_error()
            raise RacelogError(f"writing run {self.run_id} failed: {exc}") from None
        with self._acked:  # counted once sent: Ctrl-C before this never leaves a wait behind
            self._pending += 1

    def _sync(self) -> None:
        with self._acked:
            while self._pending > 0 and self._writer_error is None:
                self._acked.wait()
        self._raise_writer_error()

    def _raise_writer_error(self) -> None:
        if self._writer_error is not None:
            raise RacelogError(f"writing run {self.run_id} failed: {self._writer_error}")

    def _read_acks(self) -> None:
        """Acknowledgements from the writer process: counts, heartbeats, errors."""
        for line in self._process.stdout:
            ack = json.loads(line)
            if ack.get("closed"):
                with self._acked:
                    self._pending -= 1
                    self._acked.notify_all()
                return
            if "error" in ack:
                error = ack["error"]
            else:
                error = None
                self._count(ack.get("rows", {}))
                self._heartbeat()
            with self._acked:
                self._writer_error = self._writer_error or error
                self._pending -= 1
                self._acked.notify_all()
        with self._acked:  # end of the process: nothing more will be acknowledged
            if self._writer_error is None:
                self._writer_error = f"the writer process exited ({self._process.wait()})"
            self._pending = 0
            self._acked.notify_all()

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
        with self._manifest_lock:  # the acknowledgement thread writes it too
            self.manifest.update(entries)
        self._write_manifest()

    def close(self, status: str = "finished", error: str | None = None) -> None:
        """Write what is buffered, end the writer's part of the run, finish the manifest
        (``failed`` if the last data could not be written)."""
        try:
            self.flush()
        except Exception as exc:
            status, error = "failed", error or f"{type(exc).__name__}: {exc}"
            raise
        finally:
            self._release_writer()
            self.manifest["status"] = status
            self.manifest["finished_at"] = now_iso()
            if error:
                self.manifest["error"] = error
            self._write_manifest()

    def _release_writer(self) -> None:
        """End this run in the writer process; keep the process for the next run if healthy."""
        healthy = self._writer_error is None
        if healthy:
            try:
                self._send({"close": True})
                self._sync()
            except RacelogError:
                healthy = False
        if healthy and self._process.poll() is None:
            self._acks.join()
            _return_writer(self._process)
            return
        with contextlib.suppress(OSError):  # end of input: the writer process exits
            self._process.stdin.close()
        self._process.wait()
        self._acks.join()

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

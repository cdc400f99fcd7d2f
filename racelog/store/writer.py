"""The writer process: a run's parts encoded into Parquet and MCAP files beside the
recording process, so encoding never competes with it for Python's interpreter lock.

A recording process writes each part's columns to a hidden file of its run folder
(.columns-PART-TABLE: the page cache holds it; the writer unlinks it as it maps it) and
hands it to its own writer process with one JSON line on a pipe. Each line is
acknowledged with one JSON line ({"rows": {...}} or {"error": "..."}). The process
ignores Ctrl-C and ends at end of input, after writing every part it was handed: a
killed recording process loses only what it had not handed over yet.
"""

from __future__ import annotations

import json
import mmap
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

import racelog
from racelog import __version__
from racelog.errors import RacelogError
from racelog.model.physics import ACTIONS
from racelog.model.physics import OUTCOMES as MOVE_OUTCOMES
from racelog.model.planning import ACTION_CLASSES  # code 3 (or -1) = not computed
from racelog.store import mcapcodec
from racelog.store.runs import write_atomic
from racelog.store.schema import (
    BUFFERED,
    EPISODE_OUTCOMES,
    MAX_MESSAGE_ROWS,
    MCAP_MESSAGE,
    STATISTICS,
    TABLES,
    stored_dtype,
)


def _coded(codes: np.ndarray, names: list[str]) -> pa.Array:
    codes = np.asarray(codes).astype(np.int32)
    mask = (codes < 0) | (codes >= len(names))
    return pa.DictionaryArray.from_arrays(
        pa.array(np.where(mask, 0, codes), mask=mask), pa.array(names)
    )


def _constant(value: str, n: int) -> pa.Array:
    return pa.DictionaryArray.from_arrays(pa.array(np.zeros(n, dtype=np.int32)), pa.array([value]))


class Arena:
    """One table's rows of one part, copied as they come into columns in their stored
    dtypes, then written to a hidden file of the run that the writer process reads in place.

    Copying at once (instead of keeping the caller's arrays until the part is written)
    keeps the recording thread's memory small and warm: holding arrays measured 13-20%
    of an evaluation; the columns are allocated once per run and reused part after part.
    """

    def __init__(self, table: str, capacity: int):
        self.table, self.capacity = table, capacity
        self.dtypes = {name: stored_dtype(TABLES[table], name) for name in BUFFERED[table]}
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
    here = str(Path(racelog.__file__).resolve().parent.parent)
    path = os.pathsep.join(p for p in (here, os.environ.get("PYTHONPATH")) if p)
    return subprocess.Popen(
        [sys.executable, "-c", "from racelog.store.writer import writer_main; writer_main()"],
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


def take_writer() -> subprocess.Popen:
    with _IDLE_LOCK:
        while _IDLE_WRITERS:
            proc = _IDLE_WRITERS.pop()
            if proc.poll() is None:
                return proc
    return _start_writer_process()


def release_writer(proc: subprocess.Popen) -> None:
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


def _taken(path: Path) -> mmap.mmap:
    """A read-only mapping of a handed-over columns file, which is unlinked at once."""
    fd = os.open(path, os.O_RDONLY)
    try:
        return mmap.mmap(fd, 0, access=mmap.ACCESS_READ)
    finally:
        os.close(fd)
        os.unlink(path)


def writer_main() -> None:
    """Entry point of the writer process: requests from stdin, acknowledgements to stdout.

    If the recording process dies (its end of the pipes closes), every part it had
    handed over is still written, and the run's manifest counts them."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    writer, failed, orphaned = None, None, False
    unacked: dict[str, int] = {}  # rows written that the recording process never counted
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
        if not orphaned:
            orphaned = not _acknowledge(ack)
        if orphaned:
            for table, n in ack.get("rows", {}).items():
                unacked[table] = unacked.get(table, 0) + n
    if orphaned and writer is not None and unacked:
        _count_in_manifest(writer.path / "run.json", unacked)


def _acknowledge(ack: dict[str, Any]) -> bool:
    """Send one acknowledgement; False if the recording process is gone."""
    try:
        sys.stdout.write(json.dumps(ack) + "\n")
        sys.stdout.flush()
        return True
    except OSError:  # a closed pipe: nothing more is sent, and nothing printed at exit
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return False


def _count_in_manifest(path: Path, rows: dict[str, int]) -> None:
    """Add the rows written after the recording process died to its run's counts."""
    try:
        manifest = json.loads(path.read_text())
        counts = manifest.setdefault("counts", {})
        for table, n in rows.items():
            counts[table] = counts.get(table, 0) + n
        write_atomic(path, json.dumps(manifest, indent=2).encode())
    except (OSError, ValueError):  # an unreadable manifest stays as it is
        pass

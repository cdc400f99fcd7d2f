"""A run's parts encoded into Parquet files and its MCAP file: the hand-over format and
the writing, done by the writer process (racelog.store.writer_process) beside the
recording process so encoding never competes with it for Python's interpreter lock,
and by repair (racelog.store.repair) for parts a dead writer left.

A recording process writes each part's columns to hidden files of its run folder
(.columns-PART-TABLE, with the hand-over .columns-PART.json: the page cache holds them;
the writer removes them once the part is written) and hands it to its writer process
with one JSON line on a pipe.
"""

from __future__ import annotations

import json
import mmap
import os
import struct
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from racelog import __version__
from racelog.errors import RacelogError
from racelog.model.physics import ACTIONS
from racelog.model.physics import OUTCOMES as MOVE_OUTCOMES
from racelog.model.planning import ACTION_CLASSES  # code 3 (or -1) = not computed
from racelog.store import mcapcodec
from racelog.store.schema import (
    BUFFERED,
    EPISODE_OUTCOMES,
    MAX_MESSAGE_ROWS,
    MCAP_MESSAGE,
    SORT_KEYS,
    STATISTICS,
    TABLES,
    stored_dtype,
)


def _coded(codes: np.ndarray, names: list[str]) -> pa.Array:
    """Codes as a dictionary of ``names``; a code outside them is null."""
    codes = np.asarray(codes)
    if len(codes) and codes.min() >= 0 and codes.max() < len(names):  # no nulls: no mask
        return pa.DictionaryArray.from_arrays(pa.array(codes.astype(np.int32)), pa.array(names))
    mask = (codes < 0) | (codes >= len(names))
    indices = pa.array(np.where(mask, 0, codes).astype(np.int32), mask=mask)
    return pa.DictionaryArray.from_arrays(indices, pa.array(names))


_ZEROS = np.zeros(1 << 18, dtype=np.int32)  # shared by the constant columns of a part
_ZEROS.flags.writeable = False


def _constant(value: str, n: int) -> pa.Array:
    """``n`` rows of one string; their indices are a slice of one shared array."""
    indices = _ZEROS[:n] if n <= len(_ZEROS) else np.zeros(n, dtype=np.int32)
    return pa.DictionaryArray.from_arrays(pa.array(indices), pa.array([value]))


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
        layout = {"path": path.name, "columns": [], "runs": self.runs}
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


def write_handover(
    run_path: Path, part: int, layout: dict, rows: dict[str, int], phases: dict[str, int]
) -> dict:
    """Record a part's hand-over in the run folder (``.columns-PART.json`` beside its
    columns files), so a part whose writer died can still be written (``racelog repair``).
    ``stamp`` becomes the log time of its MCAP messages, which tells whether they are in;
    ``phases`` counts its episode rows per phase."""
    handover = {"part": part, "stamp": time.time_ns(), "rows": rows, "layout": layout}
    handover["phases"] = phases
    with open(handover_path(run_path, part), "x") as fh:
        fh.write(json.dumps(handover))  # json.dump encodes in Python, dumps in C
    return handover


def handover_path(run_path: Path, part: int) -> Path:
    return run_path / f".columns-{part:06d}.json"


def release(run_path: Path, handover: dict) -> None:
    """Remove a written part's columns files and its hand-over record."""
    for arena in handover["layout"].values():
        (run_path / arena["path"]).unlink(missing_ok=True)
    handover_path(run_path, handover["part"]).unlink(missing_ok=True)


def unpack(run_path: Path, layout: dict[str, dict]) -> dict[str, list[tuple[dict[str, str], dict]]]:
    """The tables of a handed-over part: runs of (constants, columns), read in place (the
    mappings keep their pages after ``release``)."""
    merged = {}
    for table, arena in layout.items():
        body = _mapped(run_path / arena["path"])
        rows = arena["runs"][-1][2]
        where = {name: (np.dtype(dt), off) for name, dt, off in arena["columns"]}
        runs = []
        for constants, lo, hi, names in arena["runs"]:
            cols = {}
            for name in names:
                dtype, off = where[name]
                column = np.frombuffer(body, dtype=dtype, count=rows, offset=off)
                cols[name] = column[lo:hi]
            runs.append((constants, _with_accelerations(_in_order(table, constants, cols))))
        merged[table] = runs
    return merged


def _in_order(table: str, constants: dict[str, str], cols: dict[str, np.ndarray]) -> dict:
    """A run's rows in compaction's order (``schema.SORT_KEYS``; its constants are shared):
    steps come time-major from batched moves, so each episode's rows are gathered, which
    makes a part as small and as fast to scan as a compacted file."""
    keys = [cols[k] for k in SORT_KEYS[table] if k not in constants and k in cols]
    if not keys:
        return cols
    order = np.lexsort(keys[::-1])
    return {name: np.take(column, order) for name, column in cols.items()}


_AX, _AY = ACTIONS[:, 0].astype(np.int8), ACTIONS[:, 1].astype(np.int8)


def _with_accelerations(cols: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """ax, ay, applied_ax, applied_ay from the action indices that ``moves`` buffered."""
    if "applied_action" not in cols:
        return cols
    cols = dict(cols)
    applied, chosen = cols.pop("applied_action"), cols["action"]
    cols["ax"], cols["ay"] = np.take(_AX, chosen), np.take(_AY, chosen)
    cols["applied_ax"], cols["applied_ay"] = np.take(_AX, applied), np.take(_AY, applied)
    return cols


def arrow_table(table: str, constants: dict[str, str], cols: dict[str, np.ndarray]) -> pa.Table:
    """A run of rows of one table (shared string ``constants``, numpy columns) as Arrow."""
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


# How parts are encoded, chosen with benchmarks/bench_parquet.py (docs/benchmarks.md): zstd
# at level 1 with dictionaries is a third of the bytes of LZ4 with dictionaries for the
# strings only, at about twice the writer's encoding CPU and the same DuckDB scan. Episode
# and step numbers and positions, ordered and of many values, go without a dictionary
# (PLAIN): less encoding CPU for about the same bytes (bench_parquet.py, docs/benchmarks.md).
PLAIN = ("episode", "step", "x", "y", "next_x", "next_y")
PARQUET_OPTIONS: dict[str, Any] = {"compression": "zstd", "compression_level": 1,
                                   "use_dictionary": "all but PLAIN"}  # fmt: skip


def parquet_options(schema: pa.Schema, options: dict[str, Any] = PARQUET_OPTIONS) -> dict:
    """``pq.write_table`` keywords of ``options`` for a table of ``schema``
    (``use_dictionary`` may also be "strings" or "all but PLAIN")."""
    opts = {"write_statistics": STATISTICS, **options}
    if opts.get("use_dictionary") == "strings":
        opts["use_dictionary"] = [f.name for f in schema if pa.types.is_dictionary(f.type)]
    elif opts.get("use_dictionary") == "all but PLAIN":
        opts["use_dictionary"] = [f.name for f in schema if f.name not in PLAIN]
    return opts


def write_parquet(run_path: Path, table: str, arrow: pa.Table, part: int, commit: bool = True):
    """A table's part file, under a hidden name of this process until ``commit`` (removed
    if the write fails); returns (temporary, final) paths."""
    path = run_path / table / f"part-{part:06d}.parquet"
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        pq.write_table(arrow, tmp, **parquet_options(arrow.schema))
    except BaseException:  # a full disk mid-file: no partial file left behind
        tmp.unlink(missing_ok=True)
        raise
    if commit:
        os.replace(tmp, path)
    return tmp, path


def stage_tables(run_path: Path, part: int, merged: dict) -> list[tuple[Path, Path]]:
    """Each table of a part written under its hidden name, steps first (see ``commit``)."""
    staged = []
    try:
        for table, chunks in merged.items():
            arrow = pa.concat_tables([arrow_table(table, c, cols) for c, cols in chunks])
            staged.append(write_parquet(run_path, table, arrow, part, commit=False))
    except BaseException:
        discard(staged)
        raise
    return staged


def commit(staged: list[tuple[Path, Path]]) -> None:
    """Rename staged files into place in order: an episode row never shows without its
    steps (the arenas hand over steps before episodes)."""
    for tmp, final in staged:
        os.replace(tmp, final)


def discard(staged: list[tuple[Path, Path]]) -> None:
    for tmp, _ in staged:
        tmp.unlink(missing_ok=True)


def mcap_messages(merged: dict) -> list[tuple[str, bytes]]:
    """A part's rows as MCAP messages: steps and episodes in batches of up to
    MAX_MESSAGE_ROWS rows per (phase, agent, setting), metrics one batch per (agent, metric)."""
    out = []
    for table, chunks in merged.items():
        msg = MCAP_MESSAGE[table]
        if table == "metrics":
            chunks = _grouped(chunks)
        for constants, cols in chunks:
            n = len(next(iter(cols.values())))
            if table == "steps":  # the only message with action classes; 3 = not computed
                ac = np.asarray(cols.get("action_class", np.full(n, -1)))
                cols = {**cols, "action_class": np.where(ac < 0, 3, ac)}
            for lo in range(0, n, MAX_MESSAGE_ROWS):
                part = {k: np.asarray(v)[lo : lo + MAX_MESSAGE_ROWS] for k, v in cols.items()}
                out.append((msg, mcapcodec.encode(msg, {**constants, **part})))
    return out


def _grouped(chunks) -> list[tuple[dict[str, str], dict[str, np.ndarray]]]:
    """Runs with equal constants joined, in order of first appearance (metrics come as
    many short runs, a few rows per metric)."""
    groups: dict[tuple, list] = {}
    for constants, cols in chunks:
        groups.setdefault(tuple(sorted(constants.items())), []).append((constants, cols))
    return [
        (runs[0][0], {k: np.concatenate([c[k] for _, c in runs]) for k in runs[0][1]})
        for runs in groups.values()
    ]


class PartWriter:
    """The writer process's side of one run: each part's Parquet files and its messages
    in the run's MCAP file. The MCAP chunks are flushed before the Parquet files are
    renamed into place, so every row a query sees is in ``run.mcap`` too."""

    def __init__(self, path: Path, keep_messages: int | None = None):
        self.path = path
        self.log = RunLog(path, keep_messages)

    def write_part(self, handover: dict, tables: bool = True) -> None:
        """One handed-over part (see ``write_handover``), then its files released;
        ``tables=False`` writes only its messages: the recording process writes the tables
        and releases the files once they are in place (until then a kill leaves the part
        to ``racelog repair``)."""
        merged = unpack(self.path, handover["layout"])
        staged = stage_tables(self.path, handover["part"], merged) if tables else []
        try:
            self.log.append(mcap_messages(merged), handover["stamp"])
        except BaseException:
            discard(staged)
            raise
        if tables:
            commit(staged)
            release(self.path, handover)

    def close(self) -> None:
        self.log.close()


class RunLog:
    """A run's one MCAP file, ``run.mcap``, appended part by part by the writer process.

    Each part goes out as whole chunks and is flushed, so after any kill every part written
    so far is readable (mcap's ``NonSeekingReader`` reads a file without a summary up to
    its last whole record); the summary and index are written when the run closes.
    A resumed run keeps the first ``keep`` messages of the file it finds.
    """

    NAME = "run.mcap"

    def __init__(self, run_path: Path, keep: int | None = None):
        from mcap.writer import CompressionType, Writer

        self.path = run_path / self.NAME
        self.messages = 0
        # the file found is a resumed run's, or the empty one its run was created with
        old = self.path if self.path.exists() else None
        target = self.path.with_name(f".{self.NAME}.{os.getpid()}.tmp") if old else self.path
        self._fh = open(target, "wb" if old else "xb")  # noqa: SIM115 - open until close()
        self._mcap = Writer(self._fh, compression=CompressionType.LZ4, chunk_size=4 << 20)
        self._mcap.start(profile="", library=f"racelog {__version__}")
        schema_bytes = mcapcodec.file_descriptor_set()
        self._channels = {}
        for msg in mcapcodec.MESSAGES:
            schema_id = self._mcap.register_schema(
                name=f"{mcapcodec.PACKAGE}.{msg}", encoding="protobuf", data=schema_bytes
            )
            self._channels[msg] = self._mcap.register_channel(
                topic=mcapcodec.TOPICS[msg], message_encoding="protobuf", schema_id=schema_id
            )
        if old is not None:
            self._carry_over(old, keep or 0)
            os.replace(target, self.path)
        self._mcap.flush()

    def _carry_over(self, old: Path, keep: int) -> None:
        """Copy the first ``keep`` messages of ``old`` (finished or cut short)."""
        by_topic = {mcapcodec.TOPICS[msg]: msg for msg in mcapcodec.MESSAGES}
        with open(old, "rb") as fh:
            for _schema, channel, m in read_messages(fh):
                if self.messages >= keep:
                    break
                self._add(by_topic[channel.topic], m.data, m.log_time)

    def _add(self, msg: str, data: bytes, stamp: int) -> None:
        self.messages += 1
        self._mcap.add_message(
            self._channels[msg], log_time=stamp, data=data, publish_time=stamp,
            sequence=self.messages,
        )  # fmt: skip

    def append(self, messages: list[tuple[str, bytes]], stamp: int) -> None:
        """Write one part's messages (log time ``stamp``) as whole chunks and flush them."""
        for msg, data in messages:
            self._add(msg, data, stamp)
        self._mcap.flush()

    def close(self) -> None:
        """Write the summary and the index: the file is complete."""
        if self._fh.closed:
            return
        try:
            self._mcap.finish()
        finally:
            self._fh.close()


def read_messages(fh) -> Iterator[tuple[Any, Any, Any]]:
    """(schema, channel, message) of an MCAP file in file order, through mcap's own
    ``NonSeekingReader``; a file cut short (a killed writer) ends at its last whole record."""
    from mcap.exceptions import McapError
    from mcap.reader import NonSeekingReader

    try:
        yield from NonSeekingReader(fh).iter_messages(log_time_order=False)
    except (McapError, struct.error):
        return


def _mapped(path: Path) -> mmap.mmap:
    """A read-only mapping of a handed-over columns file."""
    fd = os.open(path, os.O_RDONLY)
    try:
        return mmap.mmap(fd, 0, access=mmap.ACCESS_READ)
    finally:
        os.close(fd)

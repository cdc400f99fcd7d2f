"""A run being recorded: its folder, its manifest and buffered writers for its three tables.

Layout of a run (the data contract; see README "Data contract"):

    <root>/<run_id>/run.json              manifest (status running/finished/failed/interrupted)
    <root>/<run_id>/run.mcap              every row as MCAP messages, a chunk per flush
    <root>/<run_id>/episodes/*.parquet    one row per episode
    <root>/<run_id>/steps/*.parquet       one row per step
    <root>/<run_id>/metrics/*.parquet     training metrics (long format)
    <root>/<run_id>/agents/  replays/

Every Parquet file is written under a hidden temporary name and renamed into place,
and run.mcap is appended a whole chunk per part (its summary written at the end), so
a run killed at any moment leaves only readable files: it loses at most what was
buffered since the last flush (``flush_seconds``). Parts are encoded by a writer
process beside the recording one (racelog.store.writer_process).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import socket
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from racelog.errors import RacelogError, WriteFailed
from racelog.signals import deferred, process_start
from racelog.store import catalog
from racelog.store.parts import compact_run, span, table_files
from racelog.store.runs import (
    check_local_root,
    check_tags,
    episodes_by_phase,
    json_default,
    new_run_id,
    now_iso,
    read_manifest,
    remove_leftovers,
    rename_into_place,
    temp_twin,
    validate_name,
    versions,
    write_atomic,
)
from racelog.store.schema import TABLES, empty_table
from racelog.store.writer import (
    Arena,
    RunLog,
    commit,
    handover_path,
    release,
    stage_tables,
    unpack,
    write_handover,
    write_parquet,
)
from racelog.store.writer_process import release_writer, take_writer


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
        tags: dict[str, str] | None = None,
        compact: bool = True,
    ):
        check_local_root(root, "recording a run")
        tags = check_tags(tags or {})
        self.compact = compact  # its parts compacted when it finishes (store.parts)
        self.root = Path(root)
        self.run_id = validate_name(name) if name is not None else new_run_id(kind)
        final = self.root / self.run_id
        if final.exists():
            raise RacelogError(f"run {self.run_id!r} already exists in {self.root}")
        # built under a hidden name, then renamed into place whole (with its run.json):
        # a kill at any moment leaves either no run or one that `racelog runs` lists (and
        # a hidden folder, removed by a later run: remove_leftovers)
        remove_leftovers(self.root)
        self.path = temp_twin(final)
        try:
            for sub in (*TABLES, "agents", "replays"):
                (self.path / sub).mkdir(parents=True)
        except OSError as exc:  # a read-only or full disk: say where, leave nothing
            shutil.rmtree(self.path, ignore_errors=True)
            why = exc.strerror or type(exc).__name__
            raise WriteFailed(f"cannot create run {self.run_id} in {self.root}: {why}") from None
        self.flush_seconds = flush_seconds
        self.max_rows = max_rows
        self._arenas: dict[str, Arena] = {}
        self.parts = 0
        self.counts = {t: 0 for t in TABLES}
        self.phases: dict[str, int] = {}  # episodes per phase (train, eval), as counted
        self.messages = 0  # MCAP messages the writer process has written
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
            "pid_start": process_start(os.getpid()),
            "started_at": now_iso(),
            "finished_at": None,
            "heartbeat_at": now_iso(),
            "counts": self.counts,
            "episodes_by_phase": self.phases,
            "flush_seconds": flush_seconds,
            "tags": tags,
        }
        self._manifest_lock = threading.Lock()
        for table, schema in TABLES.items():  # empty parts: SQL over the run binds from the start
            write_parquet(self.path, table, empty_table(schema), 0)
        RunLog(self.path).close()  # a complete, empty run.mcap until the writer takes it over
        self._write_manifest()
        if not rename_into_place(self.path, final):  # two runs never share a folder
            raise RacelogError(f"run {self.run_id!r} already exists in {self.root}")
        self.path = final
        self._start_writer()

    @classmethod
    def resume(
        cls,
        root: str | os.PathLike,
        run_id: str,
        parts: int,
        counts: dict[str, int],
        messages: int = 0,
    ) -> Recorder:
        """Continue recording a cut run from a checkpoint: the parts numbered above
        ``parts`` and the MCAP messages after the first ``messages`` (recorded after it)
        are removed, and recording goes on from there."""
        self = cls.__new__(cls)
        self.compact = True
        self.root = Path(root)
        self.run_id = run_id
        self.path = self.root / run_id
        self.manifest = read_manifest(self.path / "run.json")
        files = [p for table in TABLES for p in table_files(self.path, table)]
        if any(span(p)[0] <= parts < span(p)[1] for p in files):  # only finished runs are
            raise RacelogError(f"run {run_id} was compacted; it cannot resume")
        later = [p for p in files if span(p)[0] > parts]
        self.flush_seconds = float(self.manifest.get("flush_seconds", 2.0))
        self.max_rows = 131_072
        self._arenas = {}
        self.parts = parts
        self.counts = {t: int(counts.get(t, 0)) for t in TABLES}
        self.messages = int(messages)
        self._last_flush = time.monotonic()
        for stray in self.path.glob(".*"):  # columns handed over and never written, temp files
            if stray.is_file():
                stray.unlink()
        for part in later:
            part.unlink()
        self.phases = episodes_by_phase(self.path) or {}
        resumed = self.manifest.setdefault("resumed", [])
        resumed.append({"at": now_iso(), "from_part": parts, "pid": os.getpid()})
        for key in ("finished_at", "error"):
            self.manifest.pop(key, None)
        self.manifest.update(
            status="running",
            counts=self.counts,
            episodes_by_phase=self.phases,
            host=socket.gethostname(),
            pid=os.getpid(),
            pid_start=process_start(os.getpid()),
            heartbeat_at=now_iso(),
        )
        self._manifest_lock = threading.Lock()
        self._start_writer(keep=self.messages)
        return self

    def _start_writer(self, keep: int | None = None) -> None:
        """Attach a writer process (its pid goes into the manifest) and its ack thread."""
        self._writer_error: str | None = None
        self._pending = 0  # frames sent to the writer process and not yet acknowledged
        self._sent = self._acked_requests = 0  # requests sent, and acknowledged (in order)
        self._here: list = []  # (request number, staged files, hand-over) of _write_here
        self._last_beat = 0.0  # monotonic time of the last heartbeat
        self._acked = threading.Condition()
        self._process = take_writer()
        self.manifest["writer_pid"] = self._process.pid
        self.manifest["writer_pid_start"] = process_start(self._process.pid)
        self._write_manifest()
        self._acks = threading.Thread(
            target=self._read_acks, name=f"racelog-acks-{self.run_id}", daemon=True
        )
        self._acks.start()
        self._send({"path": str(self.path), "keep": keep})

    # -- writing ---------------------------------------------------------------------------
    def add(self, table: str, constants: dict[str, str], columns: dict[str, Any]) -> None:
        """Record rows of a table: ``constants`` are strings shared by the rows."""
        n = len(next(iter(columns.values())))
        if n == 0:
            return
        arena = self._arenas.get(table)
        if arena is not None and arena.rows + n > arena.capacity:
            # a full steps arena goes alone: the episodes it ends come with a later part
            # (never before their steps), so an evaluation's episodes make one part, not one
            # small part per steps part that compaction then rewrites
            self._enqueue(only="steps" if table == "steps" else None)
        if arena is None or n > arena.capacity:
            arena = self._arenas[table] = Arena(table, max(self.max_rows, n))
        arena.append({"run_id": self.run_id, **constants}, columns, n)
        if time.monotonic() - self._last_flush >= self.flush_seconds:
            self._enqueue()

    observers: tuple = ()  # e.g. a live view: sees moves, episodes and metrics as recorded
    write_here_from = 2  # parts waiting in the writer process from which this thread
    # writes a part's Parquet files itself rather than wait (``_write_here``)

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
        for observer in self.observers:
            observer.moves(phase, episode, states, result.states)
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
        for observer in self.observers:
            observer.episodes(phase, columns)
        self.add("episodes", {"phase": phase, "agent": agent, "setting": setting}, columns)

    def metrics(self, agent: str, index, **values) -> None:
        """One or more metrics at progress index/indices (episode or iteration)."""
        idx = np.atleast_1d(np.asarray(index, dtype=np.int64))
        for observer in self.observers:
            observer.metrics(agent, idx, values)
        for metric, value in values.items():
            vals = np.broadcast_to(np.asarray(value, dtype=np.float64), idx.shape)
            self.add("metrics", {"agent": agent, "metric": metric}, {"index": idx, "value": vals})

    def exact(self, agent: str, setting: str, **columns: np.ndarray) -> None:
        """Exact figures of one agent in one setting, a row per initial state."""
        self.add("exact", {"agent": agent, "setting": setting}, columns)

    def flush(self) -> None:
        """Write everything recorded and wait until it is on disk.

        This thread writes the last part's Parquet files while the writer process writes
        its MCAP messages (after what it was handed): waiting for it would leave this
        core idle. The files are renamed into place once the messages are written.
        """
        self._raise_writer_error()
        handover = self._hand_over()
        if handover:
            self._write_here(handover)
        self._sync()
        self._commit_here()
        self._heartbeat()

    def _write_here(self, handover: dict) -> None:
        """A part's Parquet files written by this thread (under hidden names) while the
        writer process writes its MCAP messages; renamed into place by ``_commit_here``
        once the writer has acknowledged everything sent before and the messages, so
        parts appear in order and every row a query sees is in run.mcap too."""
        merged = unpack(self.path, handover["layout"])
        with deferred():  # sent, staged and remembered, or not sent
            self._send({"mcap": handover}, room=1)  # never waits: this thread has work
            staged = stage_tables(self.path, handover["part"], merged)  # a kill: repair's
            self._here.append((self._sent, staged, handover))

    def _commit_here(self) -> None:
        """Rename this thread's staged parts into place, in order, as far as the writer
        process has acknowledged their messages; then their hand-over files go."""
        while self._here and self._here[0][0] <= self._acked_requests:
            with deferred():  # renamed into place and counted, or neither
                _, staged, handover = self._here.pop(0)
                commit(staged)
                release(self.path, handover)
                self._count(handover["rows"], handover["phases"])

    def _count(self, rows: dict[str, int], phases: dict[str, int]) -> None:
        with self._acked:
            for table, n in rows.items():
                self.counts[table] += n
            for phase, n in phases.items():
                self.phases[phase] = self.phases.get(phase, 0) + n

    def _hand_over(self, only: str | None = None) -> dict | None:
        """Close the current part (of table ``only`` alone if given): its hand-over
        (``write_handover``), None if it has no rows. Ctrl-C waits until it is handed over
        (or left for the next try)."""
        with deferred():
            return self._hand_over_now(only)

    def _hand_over_now(self, only: str | None = None) -> dict | None:
        tables = [t for t, a in self._arenas.items() if a.rows and only in (None, t)]
        if not tables:
            return None
        part = self.parts + 1
        paths = {t: self.path / f".columns-{part:06d}-{t}" for t in tables}
        rows = {t: self._arenas[t].rows for t in tables}
        try:
            layout = {t: self._arenas[t].write_to(paths[t]) for t in tables}
            phases = self._phases_of_part() if "episodes" in tables else {}
            handover = write_handover(self.path, part, layout, rows, phases)
        except BaseException as exc:  # a full disk: the rows stay for the next try
            for path in [*paths.values(), handover_path(self.path, part)]:
                path.unlink(missing_ok=True)
            if isinstance(exc, OSError):
                kept = f"{self.counts['episodes']:,} episodes kept"
                raise WriteFailed(f"{_os_error(exc)} in run {self.run_id} ({kept})") from None
            raise
        self.parts = part
        for t in tables:
            self._arenas[t].clear()
        return handover

    def _phases_of_part(self) -> dict[str, int]:
        """The current part's episode rows per phase."""
        phases: dict[str, int] = {}
        arena = self._arenas.get("episodes")
        for constants, lo, hi, _ in [] if arena is None else arena.runs:
            phases[constants["phase"]] = phases.get(constants["phase"], 0) + hi - lo
        return phases

    def _enqueue(self, only: str | None = None) -> None:
        """Hand the current part (with ``only``, that table's rows alone) to the writer
        process (a heartbeat if there is none), or, if two parts wait there already, write
        its Parquet files here rather than wait. If the writer is gone, the part's files
        stay for ``racelog repair``."""
        if only is None:  # every table handed over: the flush timer starts again
            self._last_flush = time.monotonic()
        self._raise_writer_error()
        self._commit_here()
        handover = self._hand_over(only)
        if handover is None:
            self._send({"beat": True})
        elif self._pending >= self.write_here_from:
            self._write_here(handover)
        else:
            self._send({"part": handover})

    def _send(self, header: dict[str, Any], room: int = 0) -> None:
        """One request to the writer process; at most two (``room`` more) wait there
        (bounded memory)."""
        line = json.dumps(header).encode() + b"\n"
        with self._acked:
            while self._pending >= 2 + room and self._writer_error is None:
                self._acked.wait()
            self._raise_writer_error()
        try:
            self._process.stdin.write(line)
            self._process.stdin.flush()
        except OSError as exc:  # the writer died; its own report, if any, comes first
            self._acks.join(timeout=5)
            self._raise_writer_error()
            raise WriteFailed(f"writing run {self.run_id} failed: {exc}") from None
        with self._acked:  # counted once sent: Ctrl-C before this never leaves a wait behind
            self._pending += 1
            self._sent += 1

    def _sync(self) -> None:
        with self._acked:
            while self._pending > 0 and self._writer_error is None:
                self._acked.wait()
        self._raise_writer_error()

    def _raise_writer_error(self) -> None:
        if self._writer_error is not None:
            raise WriteFailed(f"writing run {self.run_id} failed: {self._writer_error}")

    def _read_acks(self) -> None:
        """Acknowledgements from the writer process: counts, heartbeats, errors. Whatever
        ends this thread releases every wait on it (no wait on a dead peer)."""
        try:
            self._take_acks()
        except BaseException as exc:  # noqa: BLE001 - reported by the recording thread
            with self._acked:
                self._writer_error = self._writer_error or f"{type(exc).__name__}: {exc}"
                self._pending = 0
                self._acked.notify_all()

    def _take_acks(self) -> None:
        for line in self._process.stdout:
            ack = json.loads(line)
            if ack.get("closed"):
                with self._acked:
                    self._writer_error = self._writer_error or ack.get("error")
                    self._pending -= 1
                    self._acked.notify_all()
                return
            if "error" in ack:
                error = ack["error"]
            else:
                error = None
                self._count(ack.get("rows", {}), ack.get("phases", {}))
                self.messages = ack.get("messages", self.messages)
                try:
                    if self._beat_due():
                        self._heartbeat()
                except OSError as exc:  # a full or read-only disk: the run cannot go on
                    error = _os_error(exc)
            with self._acked:
                self._writer_error = self._writer_error or error
                self._pending -= 1
                if self._writer_error is None:  # in order: all before it are written
                    self._acked_requests += 1
                self._acked.notify_all()
        with self._acked:  # end of the process: nothing more will be acknowledged
            if self._writer_error is None:
                self._writer_error = f"the writer process exited ({self._process.wait()})"
            self._pending = 0
            self._acked.notify_all()

    # -- manifest --------------------------------------------------------------------------
    def _write_manifest(self, durable: bool = True) -> None:
        with self._manifest_lock:
            data = json.dumps(self.manifest, indent=2, default=json_default).encode()
            write_atomic(self.path / "run.json", data, durable)

    heartbeat_seconds = 1.0  # at least this long between heartbeats from acknowledgements

    def _heartbeat(self) -> None:
        """The manifest with fresh counts and time; not synced to disk (the next one comes
        within seconds, and a dead run's counts are taken from its parts)."""
        self._last_beat = time.monotonic()
        self.manifest["heartbeat_at"] = now_iso()
        self._write_manifest(durable=False)

    def _beat_due(self) -> bool:
        """Whether an acknowledgement should write a heartbeat: each costs about 2 ms of
        the recording process (with the GIL), and parts can come many a second."""
        return time.monotonic() - self._last_beat >= self.heartbeat_seconds

    def note(self, **entries: Any) -> None:
        """Add top-level facts to the manifest (e.g. chosen agents)."""
        with self._manifest_lock:  # the acknowledgement thread writes it too
            self.manifest.update(entries)
        self._write_manifest()

    def close(self, status: str = "finished", error: str | None = None) -> None:
        """Write what is buffered, end the writer's part of the run (which completes the
        MCAP file), finish the manifest (``failed`` if the last data could not be written)."""
        try:
            self.flush()
        except Exception as exc:
            status, error = "failed", error or f"{type(exc).__name__}: {exc}"
            raise
        finally:
            closing = self._release_writer()
            if closing and status == "finished":
                status, error = "failed", closing
            self.manifest["status"] = status
            self.manifest["finished_at"] = now_iso()
            if error:
                self.manifest["error"] = error
            try:
                self._write_manifest()
            except OSError:  # a full disk: run.json keeps its last heartbeat
                if status == "finished":
                    raise
        if closing:
            raise WriteFailed(f"writing run {self.run_id} failed: {closing}")
        if status == "finished" and self.compact:
            self._compact()
        catalog.note(self.path.parent, [self.run_id])

    def _compact(self) -> None:
        """The finished run's parts as one file per table. A full disk leaves the parts
        as they are (every row is still there): compaction only makes queries faster."""
        with contextlib.suppress(OSError, pa.ArrowException):
            compact_run(self.path)

    def _release_writer(self) -> str | None:
        """End this run in the writer process; keep the process for the next run if
        healthy. The error of completing the run's files, if any."""
        healthy = self._writer_error is None
        if healthy:
            try:
                self._send({"close": True})
                self._sync()
            except RacelogError:
                healthy = False
        if healthy and self._process.poll() is None:
            self._acks.join()
            release_writer(self._process)
            return None
        with contextlib.suppress(OSError):  # end of input: the writer process exits
            self._process.stdin.close()
        self._process.wait()
        self._acks.join()
        return self._writer_error

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close("finished")
        elif issubclass(exc_type, KeyboardInterrupt):
            self.close("interrupted")
        else:
            self.close("failed", error=f"{exc_type.__name__}: {exc}")


def _os_error(exc: OSError) -> str:
    """An OS error as one line: what failed, on which file."""
    what = exc.strerror or type(exc).__name__
    return f"{what} writing {exc.filename}" if exc.filename else what

"""The writer process: one per recording process (kept for its next run), fed parts
to write on a pipe; see racelog.store.writer for the hand-over and the files it writes.

Requests come as one JSON line each on stdin and are acknowledged with one JSON line
({"rows": {...}, "messages": N} or {"error": "..."}). The process ignores Ctrl-C and
ends at end of input, after writing every part it was handed and completing the MCAP
file: a killed recording process loses only what it had not handed over yet. Only this
process writes ``run.mcap``.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import racelog
from racelog.store.repair import repair_run
from racelog.store.runs import pid_alive, read_manifest, write_atomic
from racelog.store.writer import PartWriter

_ENTRY = "from racelog.store.writer_process import writer_main; writer_main()"


def _start_writer_process() -> subprocess.Popen:
    """A writer process running this racelog (its package directory first on the path)."""
    here = str(Path(racelog.__file__).resolve().parent.parent)
    path = os.pathsep.join(p for p in (here, os.environ.get("PYTHONPATH")) if p)
    return subprocess.Popen(
        [sys.executable, "-c", _ENTRY],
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


def writer_main() -> None:
    """Entry point of the writer process: requests from stdin, acknowledgements to stdout.

    Requests: ``path`` starts a run (``keep``: messages of its MCAP file to carry over),
    ``part`` writes a hand-over, ``mcap`` only its messages, ``close`` ends the run.
    If the recording process dies (its end of the pipes closes), every part it had
    handed over is still written, the MCAP file is completed, and the run's manifest
    counts them; then the run is repaired (``racelog repair``): a part whose files it
    had written but not yet handed over, or whose Parquet files it was writing itself,
    is written too, and the run is marked interrupted."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    writer, failed, orphaned = None, None, False
    unacked: dict[str, int] = {}  # rows written that the recording process never counted
    for line in sys.stdin:
        header = json.loads(line)
        if header.get("close"):  # the run is over; the process waits for the next one
            ack: dict[str, Any] = {"closed": True}
            try:
                if writer is not None:
                    writer.close()
            except Exception as exc:
                ack["error"] = failed or f"{type(exc).__name__}: {exc}"
            writer, failed = None, None
        else:
            try:
                if failed:
                    raise RuntimeError(failed)
                if "path" in header:
                    writer = PartWriter(Path(header["path"]), header.get("keep"))
                elif "part" in header:
                    writer.write_part(header["part"])
                elif "mcap" in header:
                    writer.write_part(header["mcap"], tables=False)
                part = header.get("part", {})
                ack = {"rows": part.get("rows", {}), "phases": part.get("phases", {})}
                if writer is not None:
                    ack["messages"] = writer.log.messages
            except Exception as exc:  # reported to the recording process, which raises it
                failed = failed or f"{type(exc).__name__}: {exc}"
                ack = {"error": failed}
        if not orphaned:
            orphaned = not _acknowledge(ack)
        if orphaned:
            for table, n in ack.get("rows", {}).items():
                unacked[table] = unacked.get(table, 0) + n
    if writer is None:  # the last run was closed: nothing left behind
        return
    with contextlib.suppress(Exception):  # a full disk: readable up to its last chunk
        writer.close()
    if not _repair_orphaned(writer.path) and unacked:  # repair counts the parts itself
        _count_in_manifest(writer.path / "run.json", unacked)


def _repair_orphaned(path: Path, wait: float = 10.0) -> bool:
    """Complete the run a dead recording process left open (see ``writer_main``); False
    if that failed (``racelog repair RUN`` can still do it). Its pipes close while the
    kernel is still tearing it down, so this waits until it is gone (repair refuses a run
    whose process lives)."""
    try:
        pid = int(read_manifest(path / "run.json").get("pid") or -1)
        deadline = time.monotonic() + wait
        while pid_alive(pid) and time.monotonic() < deadline:
            time.sleep(0.02)
        repair_run(path, by_its_writer=True)
    except Exception:  # noqa: BLE001 - a full disk, a recording process that lingers
        return False
    return True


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

"""Repair of a run whose processes died: parts handed over and never written, an MCAP file
without its summary, stale counts and status in run.json.

A part is handed to the writer process as hidden files (``.columns-PART.json`` and its
columns, see racelog.store.writer); if the writer dies before it has written them they
stay. Repair writes what each of them lacks (its Parquet files, its MCAP messages, which
carry the hand-over's stamp as log time), completes ``run.mcap`` with a summary, takes
the counts from the Parquet parts and marks a 'running' run interrupted.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from racelog.errors import RacelogError
from racelog.store import catalog
from racelog.store.parts import part_on_disk
from racelog.store.runs import (
    counts_on_disk,
    effective_status,
    episodes_by_phase,
    json_default,
    now_iso,
    read_manifest,
    write_atomic,
    writer_alive,
)
from racelog.store.schema import TABLES
from racelog.store.writer import (
    RunLog,
    commit,
    mcap_messages,
    read_messages,
    release,
    stage_tables,
    unpack,
)


@dataclass
class Repair:
    """What ``repair_run`` did to a run."""

    run_id: str
    parts_written: list[int] = field(default_factory=list)  # Parquet files written
    parts_logged: list[int] = field(default_factory=list)  # MCAP messages appended
    dropped: list[str] = field(default_factory=list)  # unreadable hand-overs, temp files
    mcap_completed: bool = False
    counts: dict[str, int] = field(default_factory=dict)
    status: str = ""

    @property
    def changed(self) -> bool:
        return bool(self.parts_written or self.parts_logged or self.dropped or self.mcap_completed)


def repair_run(path: Path, by_its_writer: bool = False) -> Repair:
    """Repair the run folder ``path`` (refused while its process or its writer is alive;
    ``by_its_writer``: called by that writer, which has finished)."""
    manifest = read_manifest(path / "run.json")
    status = effective_status(manifest)
    if status == "running":
        pid = manifest.get("pid")
        raise RacelogError(f"run {path.name} is running (pid {pid}); nothing to repair")
    writer = int(manifest.get("writer_pid") or -1)
    busy = not by_its_writer and writer_alive(manifest) and _writes(writer, path)
    if manifest.get("status") == "running" and busy:
        raise RacelogError(
            f"run {path.name}: its writer process {writer} is still writing; try again when it ends"
        )
    done = Repair(path.name)
    handovers = _handovers(path, done)
    log = path / RunLog.NAME
    complete = _complete(log)
    stamps, messages = _logged(log) if handovers or not complete else (set(), 0)
    missing = [h for h in handovers if h["stamp"] not in stamps]
    if missing or not complete:
        relog = RunLog(path, keep=messages) if log.exists() else RunLog(path)
        for h in missing:
            relog.append(mcap_messages(unpack(path, h["layout"])), h["stamp"])
            done.parts_logged.append(h["part"])
        relog.close()
        done.mcap_completed = not complete
    for h in handovers:
        if not all(part_on_disk(path, t, h["part"]) for t in h["layout"]):
            commit(stage_tables(path, h["part"], unpack(path, h["layout"])))
            done.parts_written.append(h["part"])
        release(path, h)
    for stray in [*path.glob(".*.tmp"), *(p for t in TABLES for p in (path / t).glob(".*.tmp"))]:
        stray.unlink()
        done.dropped.append(stray.relative_to(path).as_posix())
    done.counts = counts_on_disk(path) or manifest.get("counts") or {}
    phases = episodes_by_phase(path) or manifest.get("episodes_by_phase") or {}
    done.status = "interrupted" if manifest.get("status") == "running" else manifest["status"]
    stale = done.counts != manifest.get("counts") or phases != manifest.get(
        "episodes_by_phase", phases
    )
    if done.changed or stale or done.status != manifest["status"]:
        manifest.update(counts=done.counts, episodes_by_phase=phases, status=done.status)
        manifest.setdefault("repaired", []).append({"at": now_iso(), **_summary(done)})
        data = json.dumps(manifest, indent=2, default=json_default).encode()
        write_atomic(path / "run.json", data)
        catalog.note(path.parent, [path.name])
    return done


def _writes(pid: int, path: Path) -> bool:
    """Whether process ``pid`` has a file of the run folder open (it is its writer)."""
    try:
        fds = Path(f"/proc/{pid}/fd").iterdir()
        return any(str(fd.readlink()).startswith(str(path.resolve())) for fd in fds)
    except OSError:
        return True  # cannot tell: assume it does


def _handovers(path: Path, done: Repair) -> list[dict]:
    """The hand-overs left in the run folder, by part; an unreadable one (the process died
    while writing it, so the part was never handed over) is dropped with its columns."""
    out = []
    for record in sorted(path.glob(".columns-*.json")):
        try:
            handover = json.loads(record.read_text())
            for arena in handover["layout"].values():
                if not (path / arena["path"]).is_file():
                    raise ValueError(f"missing {arena['path']}")
            out.append(handover)
        except (OSError, ValueError, KeyError, TypeError):
            part = record.name[len(".columns-") : -len(".json")]
            for columns in [record, *path.glob(f".columns-{part}-*")]:
                columns.unlink(missing_ok=True)
                done.dropped.append(columns.name)
    known = {f".columns-{h['part']:06d}-{t}" for h in out for t in h["layout"]}
    for columns in path.glob(".columns-*"):  # columns whose hand-over was never recorded
        if columns.suffix != ".json" and columns.name not in known:
            columns.unlink()
            done.dropped.append(columns.name)
    return out


def _complete(log: Path) -> bool:
    """Whether ``run.mcap`` exists and ends with its summary."""
    from mcap.reader import make_reader

    try:
        with open(log, "rb") as fh:
            return make_reader(fh).get_summary() is not None
    except FileNotFoundError:
        return False
    except Exception:  # noqa: BLE001 - no footer, or a cut one: the file is incomplete
        return False


def _logged(log: Path) -> tuple[set[int], int]:
    """Log times and number of the whole messages in ``run.mcap``."""
    stamps, count = set(), 0
    if log.exists():
        with open(log, "rb") as fh:
            for _schema, _channel, message in read_messages(fh):
                stamps.add(message.log_time)
                count += 1
    return stamps, count


def _summary(done: Repair) -> dict:
    return {
        "parts_written": done.parts_written,
        "parts_logged": done.parts_logged,
        "mcap_completed": done.mcap_completed,
        "dropped": done.dropped,
    }

"""The catalog of a recordings root: what queries need to know of every run without
opening it (its manifest, its Parquet files and their schemas), kept in ``ROOT/.catalog``.

The run folders stay the truth; the catalog is a cache of them that knows when it is
stale. An entry holds the stamp of its run.json (modification time, size, inode): a
query stats each run.json (about 3 us each) and reads again only the runs whose stamp
changed, that are new or gone, or that are still running (their files change; they are
read from disk every time and never written to the catalog). Finishing, compacting,
tagging, removing and repairing a run update it at once (``update``);
``racelog catalog --rebuild`` makes it anew from the run folders.

A generation is a folder ``gen-N-TOKEN/`` holding ``entries.parquet`` (one row per run)
and ``runs.ndjson`` (the readable manifests, one a line, for DuckDB's ``read_json``);
``current`` names the generation in use and is replaced atomically, under an advisory
lock on the catalog folder, so concurrent writers never lose each other's entries and
readers always see one whole generation.
"""

from __future__ import annotations

import bisect
import contextlib
import functools
import hashlib
import json
import os
import secrets
import shutil
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from racelog.errors import RacelogError
from racelog.store.parts import table_files
from racelog.store.runs import (
    NAME_RE,
    RESERVED,
    LockHeld,
    check_root,
    folder_lock,
    misnamed,
    write_atomic,
)
from racelog.store.schema import TABLES

CATALOG = ".catalog"
LOCK_SECONDS = float(os.environ.get("RACELOG_LOCK_SECONDS", "30"))  # a held catalog waited on
KEEP_SECONDS = 60.0  # an old generation outlives its replacement this long (readers in flight)
_ENTRY_SCHEMA = pa.schema(
    [("run_id", pa.string()), ("stamp", pa.string()), ("status", pa.string())]
    + [("files", pa.string()), ("line", pa.int64()), ("pack", pa.string())]
)
PACKED = ("episodes", "metrics", "exact")  # the tables packs copy (steps stay in the runs)
PACK_RUNS = 64  # finished runs outside a pack that make a new one
MAX_PACKS = 8  # more packs than this are merged into one


@dataclass(frozen=True)
class Entry:
    """What the catalog knows of one run."""

    run_id: str
    stamp: str  # of run.json: a changed, replaced or removed manifest shows
    status: str  # the manifest's status; 'unreadable' for a run.json racelog cannot read
    listing: str  # JSON of {table: [[file under the run, schema id], ...]}
    manifest: str | None = None  # the manifest as one JSON line (None: unreadable)
    pack: str = ""  # the pack holding a copy of its PACKED tables' rows, if any

    @functools.cached_property
    def files(self) -> dict[str, list[tuple[str, str]]]:
        """The run's files by table (read when asked: a query naming one run of many
        reads one)."""
        return {t: [tuple(f) for f in fs] for t, fs in json.loads(self.listing).items()}


@dataclass
class Catalog:
    """The entries of a root's runs, and the generation they were read from or written to."""

    entries: dict[str, Entry] = field(default_factory=dict)
    generation: Path | None = None  # None: not written (a root this process cannot write)
    packs: dict[str, list[str]] = field(default_factory=dict)  # pack: the runs it holds

    @property
    def manifests(self) -> Path | None:
        """The NDJSON of the readable manifests, in the order of ``entries``."""
        return None if self.generation is None else self.generation / "runs.ndjson"


def stamp(run: Path | str) -> str | None:
    """The stamp of a run's run.json, or None if it has none."""
    try:
        st = os.stat(f"{run}/run.json")
    except OSError:
        return None
    return f"{st.st_mtime_ns}:{st.st_size}:{st.st_ino}"


def runs_on_disk(root: Path) -> dict[str, str]:
    """Every run folder under the root with its run.json's stamp (a hidden folder, a run
    being created, and the root's own folders are none)."""
    out = {}
    with os.scandir(root) as entries:
        names = [e.name for e in entries if not e.name.startswith(".") and e.is_dir()]
    for name in names:
        s = stamp(f"{root}/{name}")
        if s is not None and name not in RESERVED and NAME_RE.match(name):
            out[name] = s
    return out


def schema_id(path: Path) -> str:
    """A short id of a Parquet file's schema (files of one id need no union by name)."""
    text = pq.read_schema(path).remove_metadata().to_string(show_schema_metadata=False)
    return hashlib.sha1(text.encode()).hexdigest()[:12]


def read_entry(root: Path, run_id: str, files: bool = True) -> Entry | None:
    """A run's entry from its folder now (without its files if not ``files``), or None
    if it has no run.json. Readable is what queries read: a JSON object (``racelog runs``
    checks it further)."""
    run = root / run_id
    before = stamp(run)
    if before is None:
        return None
    try:
        manifest = json.loads((run / "run.json").read_bytes())
    except (OSError, ValueError):
        manifest = None
    if not isinstance(manifest, dict):
        return Entry(run_id, before, "unreadable", "{}")
    if manifest.get("run_id") != run_id:  # a copied folder: never counted under another run
        print(f"racelog: warning: {misnamed(run / 'run.json', manifest)}", file=sys.stderr)
        return Entry(run_id, before, "unreadable", "{}")
    status = str(manifest.get("status"))
    found = {}
    if files and status != "running":  # a running run's files change: read at each query
        for table in TABLES:
            try:
                found[table] = [(p.name, schema_id(p)) for p in table_files(run, table)]
            except (OSError, pa.ArrowException):  # compacted meanwhile: a stale stamp
                return Entry(run_id, "", status, "{}")
    line = json.dumps(manifest, separators=(",", ":"))
    return Entry(run_id, before, status, json.dumps(found, separators=(",", ":")), line)


def _current(folder: Path) -> Path | None:
    try:
        name = (folder / "current").read_text().strip()
    except OSError:
        return None
    return folder / name if name.startswith("gen-") and "/" not in name else None


def load(root: Path, only: list[str] | None = None) -> Catalog:
    """The catalog as it stands (empty if there is none, or it cannot be read); with
    ``only``, the entries of those runs alone and no packs (a part, never written back)."""
    for _ in range(3):  # a generation removed between reading its name and its files
        generation = _current(root / CATALOG)
        if generation is None:
            return Catalog()
        try:
            table = _read(generation / "entries.parquet", only=only)
        except (OSError, pa.ArrowException):
            continue
        c = table.to_pydict()  # no pyarrow.compute: its arrays from lists import pandas
        wanted = None if only is None else set(only)
        entries = {}
        for run_id, st, status, files, pack in zip(
            c["run_id"], c["stamp"], c["status"], c["files"], c["pack"], strict=True
        ):
            if wanted is None or run_id in wanted:
                entries[run_id] = Entry(run_id, st, status, files, None, pack)
        if only is not None:
            return Catalog(entries, generation)
        try:
            packs = json.loads((generation / "packs.json").read_text())
        except (OSError, ValueError):
            continue
        return Catalog(entries, generation, packs)
    return Catalog()


def _read(path: Path, columns: list[str] | None = None, only=None) -> pa.Table:
    """An entries file (through ParquetFile: pq.read_table imports pandas, 0.4 s); with
    ``only``, the row groups holding those runs (a query naming one run of 10,000 reads
    one group of ENTRY_GROUP rows)."""
    f = pq.ParquetFile(path)
    if only is None:
        table = f.read(columns=columns)
    else:
        ids = f.read(columns=["run_id"]).column(0).to_pylist()
        wanted, ends, total = set(only), [], 0
        for k in range(f.num_row_groups):
            total += f.metadata.row_group(k).num_rows
            ends.append(total)
        groups = sorted({bisect.bisect_right(ends, i) for i, r in enumerate(ids) if r in wanted})
        table = f.read_row_groups(groups, columns=columns)
    if columns is None and not table.schema.equals(_ENTRY_SCHEMA):
        raise pa.ArrowInvalid(f"{path}: not a catalog's entries")
    return table


ENTRY_GROUP = 1024  # rows of a row group of entries.parquet


def _lines(catalog: Catalog) -> dict[str, str]:
    """The manifest lines of a loaded catalog, by run id."""
    if catalog.generation is None:
        return {}
    table = _read(catalog.generation / "entries.parquet", ["run_id", "line"])
    lines = (catalog.generation / "runs.ndjson").read_text().splitlines()
    ids, at = table.column("run_id").to_pylist(), table.column("line").to_pylist()
    return {r: lines[i] for r, i in zip(ids, at, strict=True) if i >= 0}


def _write(
    folder: Path, entries: dict[str, Entry], lines: dict[str, str], packs: dict[str, list[str]]
) -> Path:
    """A new generation of ``entries`` made current (with the packs any entry is in); its
    folder."""
    name = f"gen-{time.time_ns()}-{secrets.token_hex(3)}"
    tmp = folder / f".{name}.{os.getpid()}.tmp"
    tmp.mkdir()
    try:
        order = sorted(entries)
        text, at = [], []
        for run_id in order:
            line = entries[run_id].manifest or lines.get(run_id)
            at.append(len(text) if line is not None else -1)
            if line is not None:
                text.append(line)
        (tmp / "runs.ndjson").write_text("".join(f"{t}\n" for t in text))
        used = {e.pack for e in entries.values()}
        (tmp / "packs.json").write_text(json.dumps({k: v for k, v in packs.items() if k in used}))
        columns = {
            "run_id": order,
            "stamp": [entries[r].stamp for r in order],
            "status": [entries[r].status for r in order],
            "files": [entries[r].listing for r in order],
            "line": at,
            "pack": [entries[r].pack for r in order],
        }
        entries_table = pa.table(columns, schema=_ENTRY_SCHEMA)
        pq.write_table(entries_table, tmp / "entries.parquet", row_group_size=ENTRY_GROUP)
        os.rename(tmp, folder / name)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    write_atomic(folder / "current", name.encode(), durable=False)
    _remove_old(folder, name)
    return folder / name


def _remove_old(folder: Path, keep: str) -> None:
    """Generations replaced more than KEEP_SECONDS ago, packs none of the generations
    left uses, and dead temporaries."""
    now = time.time()
    for p in folder.iterdir():
        if p.name in (keep, "current") or not p.name.startswith(("gen-", ".gen-")):
            continue
        with contextlib.suppress(OSError):
            if now - p.stat().st_mtime > KEEP_SECONDS:
                shutil.rmtree(p, ignore_errors=True)
    used = set()
    for gen in folder.glob("gen-*"):
        with contextlib.suppress(OSError, ValueError):
            used |= set(json.loads((gen / "packs.json").read_text()))
    for p in (folder / "packs").glob("*.parquet") if (folder / "packs").is_dir() else []:
        with contextlib.suppress(OSError):
            if p.name.split(".")[0] not in used and now - p.stat().st_mtime > KEEP_SECONDS:
                p.unlink()


@contextlib.contextmanager
def _locked(root: Path):
    folder = root / CATALOG
    folder.mkdir(exist_ok=True)
    with folder_lock(folder, LOCK_SECONDS, f"the catalog {folder}"):
        yield folder


def update(root: str | os.PathLike, run_ids: list[str] | None = None) -> Catalog:
    """Read the named runs (all, with None: a rebuild) from their folders into the
    catalog, dropping those that are gone; the catalog written. Running runs are left
    out (they are read from disk at each query). Raises OSError where it cannot write."""
    root = Path(root)
    with _locked(root) as folder:
        old = Catalog() if run_ids is None else load(root)
        entries = dict(old.entries)
        names = runs_on_disk(root) if run_ids is None else run_ids
        for run_id in _progress(names, "cataloging runs"):
            entry = read_entry(root, run_id)
            if entry is None or entry.status == "running" or not entry.stamp:
                entries.pop(run_id, None)
            else:
                entries[run_id] = entry
        lines = {r: line for r, line in _lines(old).items() if r not in names}
        generation = _write(folder, entries, lines, old.packs)
    return Catalog({r: _without_line(e) for r, e in entries.items()}, generation, old.packs)


def _progress(items, desc: str):
    """A progress bar on a terminal for the long reads (a root's first catalog)."""
    if len(items) < PROGRESS_FROM:
        return items
    from tqdm import tqdm

    return tqdm(items, desc=desc, unit="run", leave=False, disable=None)


PROGRESS_FROM = 500  # runs


def _without_line(entry: Entry) -> Entry:
    return replace(entry, manifest=None)


def note(root: str | os.PathLike, run_ids: list[str]) -> None:
    """Bring the named runs' entries up to date after a change (best effort: a root this
    process cannot write, or whose catalog another process holds too long, keeps a stale
    catalog, which the next query reads past)."""
    try:
        with contextlib.suppress(OSError, pa.ArrowException):
            if (Path(root) / CATALOG / "current").exists():
                update(root, run_ids)
    except RacelogError as exc:
        print(f"racelog: warning: catalog not updated: {exc}", file=sys.stderr)


def _signature(entry: Entry) -> tuple:
    return tuple((t, tuple(sorted({sid for _, sid in entry.files.get(t, [])}))) for t in PACKED)


def pack(root: str | os.PathLike) -> Catalog:
    """Copy the PACKED tables of finished runs outside a pack into a new pack (when there
    are PACK_RUNS of them), and merge the packs into one when there are more than
    MAX_PACKS: a query over the whole root then reads a few files, not one a run.
    A pack holds the runs of one schema (the most common); its rows carry ``_run``, the
    run folder's name, so that a run changed since (its entry read again) is left out."""
    root = Path(root)
    with _locked(root) as folder:
        held = load(root)
        if held.generation is None:
            return held
        loose = [e for e in held.entries.values() if e.status == "finished" and not e.pack]
        by_kind: dict[tuple, list[Entry]] = {}
        for e in loose:
            by_kind.setdefault(_signature(e), []).append(e)
        members = max(by_kind.values(), key=len, default=[])
        merge = len(held.packs) + 1 > MAX_PACKS
        if len(members) < PACK_RUNS and not (merge and members):
            return held
        if merge:
            members += [e for e in held.entries.values() if e.pack]
        name = f"pack-{time.time_ns()}-{secrets.token_hex(3)}"
        _write_pack(folder, name, members)
        entries = dict(held.entries)
        for e in members:
            entries[e.run_id] = replace(e, manifest=None, pack=name)
        packs = {**held.packs, name: sorted(e.run_id for e in members)}
        packs = {k: v for k, v in packs.items() if k in {e.pack for e in entries.values()}}
        generation = _write(folder, entries, _lines(held), packs)
    return Catalog(entries, generation, packs)


def pack_file(root: Path, name: str, table: str) -> Path:
    return root / CATALOG / "packs" / f"{name}.{table}.parquet"


def _write_pack(folder: Path, name: str, members: list[Entry]) -> None:
    """The pack's files, one a PACKED table, each renamed into place whole."""
    import numpy as np
    import pyarrow.compute as pc

    from racelog.store.parts import ROW_GROUP_ROWS
    from racelog.store.writer import parquet_options

    (folder / "packs").mkdir(exist_ok=True)
    root = folder.parent
    for table in PACKED:
        pieces = []
        for old in sorted({e.pack for e in members if e.pack}):  # a merge: packs' own rows
            rows = pq.ParquetFile(pack_file(root, old, table)).read()
            keep = [e.run_id for e in members if e.pack == old]
            pieces.append(rows.filter(pc.is_in(rows["_run"].cast(pa.string()), pa.array(keep))))
        for e in _progress(members, f"packing {table}"):
            if e.pack:
                continue
            for f, _ in e.files.get(table, []):
                rows = pq.ParquetFile(root / e.run_id / table / f).read()
                codes = pa.array(np.zeros(rows.num_rows, np.int32))
                run = pa.DictionaryArray.from_arrays(codes, pa.array([e.run_id]))
                pieces.append(rows.append_column("_run", run))
        if not pieces:
            continue
        rows = pa.concat_tables(pieces).unify_dictionaries().combine_chunks()
        rows = rows.take(pc.sort_indices(rows["_run"].cast(pa.string())))  # stable: runs whole
        final = pack_file(root, name, table)
        tmp = final.with_name(f".{final.name}.{os.getpid()}.tmp")
        try:
            pq.write_table(rows, tmp, row_group_size=ROW_GROUP_ROWS, **parquet_options(rows.schema))
            os.replace(tmp, final)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise


@dataclass(frozen=True)
class Snapshot:
    """The runs a query covers, as the catalog and the disk agree on them now."""

    runs: list[str]  # readable runs, in order of id
    entries: dict[str, Entry]  # those the catalog holds fresh (never a running one)
    manifests: Path | None  # an NDJSON of exactly ``runs``' manifests, or None
    packs: dict[str, list[str]] = field(default_factory=dict)  # pack: runs (whole root only)


def snapshot(root: str | os.PathLike, runs: list[str] | None = None) -> Snapshot:
    """The catalog's entries for ``runs`` (every run under the root if None), after
    reading into it those whose run.json changed, that are new or that are gone. Where
    the catalog cannot be written, they are read from disk for this query only."""
    root = Path(root)
    if runs is None:
        on_disk = runs_on_disk(root)
    else:
        on_disk = {r: s for r in runs if (s := stamp(root / r)) is not None}
    catalog = load(root, runs)
    held = catalog.entries
    stale = [r for r, s in on_disk.items() if (held.get(r) or _NONE).stamp != s]
    if runs is None and catalog.generation is None:  # none yet: made from the folders
        now, changed = {}, stale
    else:
        now = {r: read_entry(root, r, files=False) for r in stale}
        changed = [r for r, e in now.items() if e is None or e.status != "running"]
        changed += [r for r in held if runs is None and r not in on_disk]
    if changed:
        try:
            catalog = update(root, None if len(changed) > len(held) else changed)
        except (OSError, LockHeld):  # a root this process cannot write, or held too long
            catalog = Catalog({r: e for r, e in held.items() if r in on_disk}, None)
    if runs is None and catalog.generation is not None and _packing_due(catalog):
        with contextlib.suppress(OSError, LockHeld):
            catalog = pack(root)
    entries = catalog.entries
    for r in on_disk:  # running runs the update passed over
        if r not in now and r not in entries:
            now[r] = read_entry(root, r, files=False)
    readable = sorted(
        r
        for r, s in on_disk.items()
        if (e := now.get(r) or entries.get(r)) is not None and e.status != "unreadable"
    )
    fresh = {
        r: e
        for r in readable
        if (e := entries.get(r)) is not None and e.stamp == on_disk[r] and e.status != "running"
    }
    whole = (
        runs is None
        and catalog.generation is not None
        and len(fresh) == len(readable) == sum(e.status != "unreadable" for e in entries.values())
    )
    if not whole:
        return Snapshot(readable, fresh, None)
    return Snapshot(readable, fresh, catalog.manifests, catalog.packs)


def _packing_due(catalog: Catalog) -> bool:
    loose = sum(e.status == "finished" and not e.pack for e in catalog.entries.values())
    return loose >= PACK_RUNS or len(catalog.packs) > MAX_PACKS


_NONE = Entry("", "", "", "{}")


def refresh(root: str | os.PathLike, rebuild: bool = False) -> Catalog:
    """The catalog brought up to date with the run folders (made anew with ``rebuild``)."""
    check_root(root)
    folder = Path(root) / CATALOG
    if folder.exists() and not folder.is_dir():  # queries read past it; this command cannot
        raise RacelogError(
            f"{folder} is a file, not racelog's catalog folder: move it away, then run "
            "racelog catalog again"
        )
    if rebuild:
        return update(root, None)
    snapshot(root)
    return load(Path(root))

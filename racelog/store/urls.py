"""Recordings roots given as URLs (``file:///data/recordings``, ``s3://bucket/recordings``):
the query side reads them through pyarrow's filesystems, DuckDB scanning what pyarrow
reads (docs/storage.md). The same layout and the same covering rule of compacted files
as a root on disk; no catalog (a stat of every run.json is a request each there)."""

from __future__ import annotations

import json
import os
import threading
from pathlib import PurePosixPath

import duckdb
import pyarrow as pa

from racelog.errors import RacelogError, first_line
from racelog.store.parts import span, visible
from racelog.store.runs import NAME_RE, RESERVED, URL_ROOT, check_run_id
from racelog.store.schema import TABLES, empty_table

URL = URL_ROOT  # scheme://: one pattern for what is a URL root


def is_url(root) -> bool:
    """Whether a root is given as a URL rather than a path."""
    return isinstance(root, str) and URL.match(root) is not None


ANSWER_SECONDS = float(os.environ.get("RACELOG_URL_SECONDS", "30"))


def open_root(url: str):
    """The filesystem and path of a root URL; one line if it cannot be opened, is not a
    folder, or its store does not answer within ANSWER_SECONDS (some filesystems retry
    for minutes before they give up)."""
    import pyarrow.fs as pafs

    got: dict = {}

    def first_contact():
        try:
            fs, path = pafs.FileSystem.from_uri(url)
            got["answer"] = fs, path, fs.get_file_info(path)
        except BaseException as exc:  # noqa: BLE001 - handed to the caller's thread
            got["error"] = exc

    # a daemon thread: a contact still retrying does not hold the process at its exit
    contact = threading.Thread(target=first_contact, name="racelog-url", daemon=True)
    contact.start()
    contact.join(ANSWER_SECONDS)
    if contact.is_alive():
        raise RacelogError(
            f"the recordings root {url} did not answer within {ANSWER_SECONDS:.0f} s "
            "(no network, or no access to the store?)"
        )
    exc = got.get("error")
    if isinstance(exc, (pa.ArrowException, ValueError, OSError)):
        raise RacelogError(f"cannot open the recordings root {url}: {first_line(exc)}") from None
    if exc is not None:
        raise exc
    fs, path, info = got["answer"]
    if info.type != pafs.FileType.Directory:
        raise RacelogError(f"no recordings root {url!r} (record a run first, or give --root)")
    return fs, path.rstrip("/")


def _listing(fs, folder: str):
    import pyarrow.fs as pafs

    try:
        return fs.get_file_info(pafs.FileSelector(folder, allow_not_found=True))
    except (pa.ArrowException, OSError) as exc:
        raise RacelogError(f"cannot list {folder}: {first_line(exc)}") from None


def find_runs(fs, base: str, runs: list[str] | None, url: str) -> list[str]:
    """The named runs (each must have a run.json) or every run folder with one."""
    import pyarrow.fs as pafs

    if runs:
        names = [check_run_id(r) for r in runs]
    else:
        names = sorted(
            i.base_name
            for i in _listing(fs, base)
            if i.type == pafs.FileType.Directory
            and NAME_RE.match(i.base_name)
            and i.base_name not in RESERVED
        )
    infos = fs.get_file_info([f"{base}/{r}/run.json" for r in names])
    found = [r for r, i in zip(names, infos, strict=True) if i.type == pafs.FileType.File]
    missing = [r for r in runs or [] if r not in found]
    if missing:
        raise RacelogError(f"no run {missing[0]!r} under {url}")
    if not found:
        raise RacelogError(f"no runs under {url} (record one first, or pass --root)")
    return found


def table_files(fs, base: str, run: str, table: str) -> list[str]:
    """A table's files of one run, by the covering rule of ``racelog.store.parts``."""
    folder = f"{base}/{run}/{table}"
    spans = []
    for info in _listing(fs, folder):
        s = span(PurePosixPath(info.path))
        if s is not None:
            spans.append((s, info.path))
    return [str(p) for p in visible(sorted(spans))]


def _manifests(fs, base: str, runs: list[str]) -> pa.Table:
    rows = []
    for r in runs:
        try:
            with fs.open_input_stream(f"{base}/{r}/run.json") as fh:
                manifest = json.loads(fh.read())
        except (OSError, ValueError, pa.ArrowException):
            continue  # unreadable: no run, as on disk
        if isinstance(manifest, dict):
            rows.append(manifest)
    return pa.Table.from_pylist(rows)


def views(
    con: duckdb.DuckDBPyConnection, url: str, runs: list[str] | None, wanted: list[str]
) -> None:
    """The views ``wanted`` (runs, then tables in the order given) over a root URL: each
    one a pyarrow dataset (or table) DuckDB scans."""
    import pyarrow.dataset as ds

    fs, base = open_root(url)
    names = find_runs(fs, base, runs, url)
    con.execute("SET VARIABLE racelog_runs = ?", [[f"{url.rstrip('/')}/{r}" for r in names]])
    if "runs" in wanted:
        con.register("_runs", _manifests(fs, base, names))
        con.execute("CREATE OR REPLACE VIEW runs AS SELECT * FROM _runs")
    for table in (t for t in wanted if t != "runs"):
        files = [f for r in names for f in table_files(fs, base, r, table)]
        data = (
            ds.dataset(files, schema=_nullable(TABLES[table]), format="parquet", filesystem=fs)
            if files
            else empty_table(TABLES[table])
        )
        con.register(f"_{table}", data)
        con.execute(f"CREATE OR REPLACE VIEW {table} AS SELECT * FROM _{table}")


def _nullable(schema: pa.Schema) -> pa.Schema:
    """The table's schema with every column nullable: a file of an older schema lacks some."""
    return pa.schema([f.with_nullable(True) for f in schema])

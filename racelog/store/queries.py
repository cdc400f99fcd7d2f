"""The one door to DuckDB: the SQL in queries/ run over a recordings root.

``queries/views.sql`` defines the views ``runs``, ``episodes``, ``steps`` and
``metrics``; every other file there is one query. Names starting with ``_`` are
racelog's own (replays, studies, reports) and may take ``$name`` parameters or a
``{where}`` condition; the rest are the queries users run with ``racelog query``.
"""

from __future__ import annotations

import contextlib
import decimal
import json
import math
import os
import re
import sys
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import duckdb
import pyarrow as pa

from racelog.errors import RacelogError, first_line
from racelog.resources import QUERIES_DIR
from racelog.store import catalog, urls
from racelog.store.parts import table_files
from racelog.store.runs import (
    check_root,
    effective_status,
    read_manifest,
    readable_runs,
    run_folder,
)
from racelog.store.schema import TABLES, empty_table

# The views over a run's tables; episodes listed before steps (see ``_views_without``).
VIEW_TABLES = ("episodes", "steps", "metrics", "exact")
# manifest fields a shipped query reads that not every run has: always in the runs view
RUNS_ALWAYS = (
    "UNION ALL BY NAME SELECT NULL::STRUCT(precision DOUBLE, confidence DOUBLE, "
    "bound VARCHAR, episodes BIGINT, per_cell BOOLEAN) AS smc WHERE false"
)
ALL_VIEWS = frozenset(("runs", *VIEW_TABLES))


def views_of(con: duckdb.DuckDBPyConnection, sql: str) -> set[str] | None:
    """The racelog views one SQL statement reads (DuckDB's own parser, on ``con``); None
    where it cannot tell (several statements, say): then every view is built."""
    try:
        names = con.get_table_names(sql)
    except duckdb.Error:
        return None
    return {n.rsplit(".", 1)[-1] for n in names} & ALL_VIEWS


_NAME = re.compile(r"[A-Za-z0-9_]+")


def available() -> list[str]:
    """The names of the queries users run (``racelog query NAME``)."""
    return sorted(
        p.stem
        for p in QUERIES_DIR.glob("*.sql")
        if p.stem != "views" and not p.stem.startswith("_")
    )


def views_list() -> str:
    """``racelog query views``: the views racelog defines over a root, each with its
    columns (runs: the manifest's keys, one row per run)."""
    from racelog.store.schema import TABLES

    rows = [("runs", "run_id, kind, status, seed, config, tags, ... (from each run.json)")]
    rows += [
        (t, ", ".join(f.name for f in TABLES[t])) for t in ("episodes", "steps", "metrics", "exact")
    ]
    values = ", ".join(f"('{v}', '{c}')" for v, c in rows)
    return f"SELECT * FROM (VALUES {values}) AS t(view, columns)"


def sql_text(name: str, where: str | None = None) -> str:
    """The SQL of ``queries/NAME.sql``; ``where`` fills its ``{where}`` condition."""
    if name == "views":  # the file that defines the views: the query lists them
        return views_list()
    path = QUERIES_DIR / f"{name}.sql"
    if not _NAME.fullmatch(name) or not path.is_file():
        raise RacelogError(f"unknown query {name!r}: available: {', '.join(available())}")
    text = path.read_text()
    return text.replace("{where}", f"({where})" if where else "true")


def connect(
    root: str | os.PathLike,
    runs: list[str] | None = None,
    variables: dict[str, Any] | None = None,
    unsafe: bool = False,
    skip: list[str] | None = None,
    sql: str | None = None,
    from_disk: set[str] | None = None,
) -> duckdb.DuckDBPyConnection:
    """A DuckDB connection with the views runs, episodes, steps, metrics, exact over
    ``root`` (only those ``sql`` reads, if given: a root of many runs lists only the files
    a query needs); ``variables`` become DuckDB variables ``racelog_NAME``.

    The connection reaches no file outside the root: external access is off except for
    the root, extensions are neither installed nor loaded, and the configuration is
    locked (``unsafe`` leaves DuckDB as it is). ``skip``: Parquet parts left out.
    Which runs there are and what files they hold comes from the root's catalog
    (store.catalog), but for ``from_disk``: runs whose files are listed again. A root
    given as a URL is read through pyarrow's filesystems (store.urls)."""
    if urls.is_url(root):
        return _connect_url(root, runs, variables, unsafe, sql)
    root = Path(root)
    for run in runs or []:
        if not (run_folder(root, run) / "run.json").is_file():
            raise RacelogError(f"no run {run!r} under {root} (see 'racelog runs --root {root}')")
    snap = _snapshot(root, runs)
    if not runs:  # every readable run: a folder without a readable run.json is none
        runs = readable_runs(root) if snap is None else snap.runs
    if not runs:
        raise RacelogError(f"no runs under {root} (record one first, or pass --root)")
    base = root.resolve()
    con = _guarded(unsafe, base)
    try:
        con.execute("SET VARIABLE racelog_runs = ?", [[f"{base}/{r}" for r in runs]])
        _variables(con, variables)
        views = None if sql is None else views_of(con, sql)
        listing = _Listing(base, runs, snap, from_disk or set())
        _views(con, listing, skip, ALL_VIEWS if views is None else views)
    except duckdb.Error as exc:
        con.close()
        raise RacelogError(f"cannot read the runs under {root}: {first_line(exc)}") from None
    return con


def _guarded(unsafe: bool, base: Path | None) -> duckdb.DuckDBPyConnection:
    """A connection that reaches no file but under ``base`` (none: no file at all), with
    extensions neither installed nor loaded and its configuration locked; ``unsafe``
    leaves DuckDB as it is."""
    guard = (
        {}
        if unsafe
        else {"autoinstall_known_extensions": False, "autoload_known_extensions": False}
    )
    con = duckdb.connect(config=guard)
    if base is not None:
        con.execute("SET file_search_path = ?", [str(base)])
    if not unsafe:
        allowed = [] if base is None else [f"{base}{os.sep}"]
        con.execute("SET allowed_directories = ?::VARCHAR[]", [allowed])
        con.execute("SET enable_external_access = false")
        con.execute("SET lock_configuration = true")
    return con


def _variables(con: duckdb.DuckDBPyConnection, variables: dict[str, Any] | None) -> None:
    for name, value in (variables or {}).items():
        con.execute(f"SET VARIABLE racelog_{_checked(name)} = ?", [value])


def _connect_url(url: str, runs, variables, unsafe: bool, sql) -> duckdb.DuckDBPyConnection:
    """The views over a root URL: DuckDB scans what pyarrow reads, and reaches no file."""
    con = _guarded(unsafe, None)
    try:
        _variables(con, variables)
        views = None if sql is None else views_of(con, sql)
        wanted = ALL_VIEWS if views is None else views
        urls.views(con, url, runs, [v for v in ("runs", *VIEW_TABLES) if v in wanted])
    except (duckdb.Error, pa.ArrowException, OSError) as exc:
        con.close()
        raise RacelogError(f"cannot read the runs under {url}: {first_line(exc)}") from None
    except RacelogError:
        con.close()
        raise
    return con


def _snapshot(root: Path, runs: list[str] | None) -> catalog.Snapshot | None:
    """The catalog's view of the runs, or None where it cannot be read (then every run is
    read from its folder)."""
    try:
        return catalog.snapshot(root, runs)
    except (OSError, ValueError, pa.ArrowException):
        return None


@dataclass
class _Listing:
    """The runs a connection's views cover, and where their files are listed from."""

    base: Path
    runs: list[str]
    snap: catalog.Snapshot | None
    from_disk: set[str]

    def files(self, table: str) -> list[tuple[str, str | None, list[str] | None]]:
        """The table's files of every run: (path, schema id where the catalog has it, and
        for a pack the runs to take from it if not all it holds)."""
        entries = {} if self.snap is None else self.snap.entries
        whole = self.snap is not None and self.runs == self.snap.runs and not self.from_disk
        packs = self.snap.packs if whole and table in catalog.PACKED else {}
        out, packed = [], {}
        for run in self.runs:
            entry = entries.get(run)
            if entry is None or run in self.from_disk:
                out += [(str(p), None, None) for p in table_files(self.base / run, table)]
            elif entry.pack in packs:
                packed.setdefault(entry.pack, []).append(run)
            else:
                folder = f"{self.base}/{run}/{table}"
                out += [(f"{folder}/{f}", sid, None) for f, sid in entry.files[table]]
        for name, runs in packed.items():
            path = catalog.pack_file(self.base, name, table)
            if path.exists():  # none: its runs have no rows of the table
                only = None if len(runs) == len(packs[name]) else runs
                out.insert(0, (str(path), f"pack:{name}", only))
        return out

    def manifests(self) -> str:
        """The argument of read_json that reads the runs' manifests."""
        whole = self.snap is not None and self.snap.manifests is not None
        if whole and self.runs == self.snap.runs and not self.from_disk:
            path = str(self.snap.manifests).replace("'", "''")
            return f"'{path}', format = 'newline_delimited', sample_size = -1"
        files = [str(self.base / r / "run.json") for r in self.runs]
        return f"{_listed(files)}, union_by_name = true, format = 'auto'"

    def maybe_running(self) -> list[str]:
        """The runs the catalog does not hold: only those can be running."""
        entries = {} if self.snap is None else self.snap.entries
        return [r for r in self.runs if r not in entries]


def _views(con, listing: _Listing, skip: list[str] | None, views) -> None:
    """The ``views`` (of runs, episodes, steps, metrics, exact) over the files on disk now
    (a snapshot: see ``_views_without``). With ``skip`` (a list) an unreadable Parquet
    part is added to it with one warning line and left out, instead of failing."""
    for attempt in range(RELISTS + 1):  # an unreadable part shows when a query reads it
        try:
            _views_without(con, listing, set(skip or ()), views)
            return
        except duckdb.Error as exc:
            if attempt < RELISTS and _vanished(exc, listing.base):
                listing.from_disk.add(_relisted(exc, listing.base))
                continue
            if attempt < RELISTS and PACKS_OFF not in listing.from_disk and _in_pack(exc):
                listing.from_disk.add(PACKS_OFF)
                continue
            if skip is None:
                raise
            _skip_part(exc, listing.base, skip)


RELISTS = 5  # times the files are listed again when one vanished (a compaction's)
PACKS_OFF = ".packs"  # in ``from_disk`` (no run's name): read no pack, only the runs' files


def _in_pack(exc: duckdb.Error) -> bool:
    """Whether an error names one of the catalog's packs (a copy: the runs hold the rows)."""
    return f"/{catalog.CATALOG}/packs/" in str(exc)


def _relisted(exc: duckdb.Error, base: Path) -> str:
    """The run of the vanished part an error names, its catalog entry brought up to date
    (a compaction that was cut before it told the catalog); its files are listed again."""
    run = Path(_unreadable_part(exc, base)).relative_to(base).parts[0]
    catalog.note(base, [run])
    return run


def _vanished(exc: duckdb.Error, base: Path) -> bool:
    """Whether an error names a part that is gone: compacted since it was listed."""
    part = _unreadable_part(exc, base)
    return part is not None and not Path(part).exists()


def _skip_part(exc: duckdb.Error, base: Path, skip: list[str]) -> None:
    """Add the unreadable part an error names to ``skip`` (one warning line), or re-raise."""
    bad = _unreadable_part(exc, base)
    if bad is None or bad in skip:
        raise exc
    skip.append(bad)
    print(f"racelog: warning: left out unreadable part {bad} ({first_line(exc)})", file=sys.stderr)


def _listed(paths: list[str]) -> str:
    return "[" + ", ".join("'" + p.replace("'", "''") + "'" for p in paths) + "]"


def _views_without(con, listing: _Listing, skip: set[str], views) -> None:
    """The views over the files listed now, without the skipped parts. Episodes are
    listed before steps: a writer commits a part's steps before its episodes, so every
    episode row in view has its steps in view, however the queries run meanwhile."""
    if "runs" in views:
        gone = _gone_runs(listing.base, listing.maybe_running())
        # a variable, not a registered table: registering makes DuckDB import pandas
        con.execute("SET VARIABLE racelog_gone = ?::VARCHAR[]", [gone])
        con.execute(
            "CREATE OR REPLACE VIEW runs AS SELECT r.* REPLACE (CASE WHEN list_contains("
            "getvariable('racelog_gone'), r.run_id) THEN 'interrupted' ELSE r.status END "
            f"AS status) FROM read_json({listing.manifests()}) r {RUNS_ALWAYS}"
        )
    for table in VIEW_TABLES:
        if table not in views:
            continue
        files = [f for f in listing.files(table) if f[0] not in skip]
        if not files:  # runs recorded before the table existed: an empty view of its columns
            con.register(f"_empty_{table}", empty_table(TABLES[table]))
            con.execute(f"CREATE OR REPLACE VIEW {table} AS SELECT * FROM _empty_{table}")
            continue
        scan = _scan(files)
        if table == "exact":  # its columns grew: runs recorded before read as NULL there
            con.register("_empty_exact", empty_table(TABLES["exact"]))
            scan += " UNION ALL BY NAME SELECT * FROM _empty_exact"
        con.execute(f"CREATE OR REPLACE VIEW {table} AS {scan}")


def _scan(files: list[tuple[str, str | None, list[str] | None]]) -> str:
    """SQL reading the files: those of one schema id in one read_parquet (no union by
    name to bind, which reads every file's footer), the rest by name, a pack without
    its ``_run`` column (and the runs no longer its own), all unioned by name in the
    order of the files."""
    groups: dict[str | None, list[str]] = {}
    scans = []
    for f, sid, only in files:
        if sid is not None and sid.startswith("pack:"):
            where = "" if only is None else f" WHERE _run IN ({_listed(only)[1:-1]})"
            scans.append(f"SELECT * EXCLUDE (_run) FROM read_parquet({_listed([f])}){where}")
        else:
            groups.setdefault(sid, []).append(f)
    scans += [
        f"SELECT * FROM read_parquet({_listed(paths)}"
        + (", union_by_name = true)" if sid is None and len(paths) > 1 else ")")
        for sid, paths in groups.items()
    ]
    return " UNION ALL BY NAME ".join(scans)


def _gone_runs(base: Path, runs: list[str]) -> list[str]:
    """The runs whose manifest says 'running' but whose writer is gone: the SQL view
    shows them interrupted, as ``racelog runs`` does."""
    gone = []
    for run in runs:
        try:
            manifest = read_manifest(base / run / "run.json")
            if manifest["status"] == "running" and effective_status(manifest) != "running":
                gone.append(manifest["run_id"])
        except (RacelogError, ValueError, TypeError):
            continue  # the view shows what read_json makes of it
    return gone


_BAD_PART = re.compile(r"""['"]([^'"]+/part-\d+(?:-\d+)?\.parquet)['"]""")


def _unreadable_part(exc: duckdb.Error, base: Path) -> str | None:
    """The Parquet part of a run under ``base`` that an error names, if it names one."""
    found = _BAD_PART.search(str(exc))
    if found is None:
        return None
    path = Path(found.group(1))
    path = path if path.is_absolute() else base / path
    return str(path) if base in path.parents else None


def check_condition(where: str) -> str:
    """A user's SQL condition (``replay --where``) that stays one expression: no second
    statement, no comment that swallows the rest of the query."""
    if not where.strip():
        raise RacelogError("an empty condition: give an SQL expression, e.g. \"outcome = 'crash'\"")
    try:
        statements = duckdb.connect().extract_statements(f"SELECT 1 WHERE ({where})")
    except duckdb.Error as exc:
        raise RacelogError(f"invalid condition {where!r}: {first_line(exc)}") from None
    if len(statements) != 1 or "--" in where or "/*" in where:
        raise RacelogError(f"invalid condition {where!r}: one SQL expression, no statements")
    if not _parentheses_nest(where):
        raise RacelogError(f"invalid condition {where!r}: its parentheses do not pair up")
    return where


def _parentheses_nest(sql: str) -> bool:
    """Whether the parentheses of an expression pair up within it (outside strings and
    quoted names), so that pasted between parentheses it cannot close them early."""
    tokens = duckdb.tokenize(sql)
    ends = [pos for pos, _ in tokens[1:]] + [len(sql)]
    depth = 0
    for (pos, kind), end in zip(tokens, ends, strict=True):
        if kind != duckdb.token_type.operator:
            continue
        for ch in sql[pos:end]:
            depth += (ch == "(") - (ch == ")")
            if depth < 0:
                return False
    return depth == 0


READ_ONLY = {"SELECT", "EXPLAIN"}


def check_read_only(sql: str) -> None:
    """User SQL for ``racelog query``: SELECT (or EXPLAIN) statements only."""
    try:
        statements = duckdb.connect().extract_statements(sql)
    except duckdb.Error as exc:
        raise RacelogError(f"query failed: {first_line(exc)}") from None
    if not statements:
        raise RacelogError("query failed: no SQL statement given")
    for st in statements:
        kind = st.type.name
        if kind not in READ_ONLY:
            raise RacelogError(
                f"racelog query runs SELECT statements only (got {kind}); --unsafe runs "
                "any SQL, with DuckDB's full access to files and extensions"
            )


def _checked(name: str) -> str:
    if not _NAME.fullmatch(name):
        raise RacelogError(f"invalid query variable {name!r}")
    return name


def _fetch(name_or_sql, root, runs, params, where, fetch, variables=None, unsafe=False):
    """Run a named query or SQL text over the runs and ``fetch`` from its result. A part
    that cannot be read is left out with one warning line, unless the runs were named."""
    if not urls.is_url(root):
        check_root(root)
    named = _NAME.fullmatch(name_or_sql)
    if where is not None:
        check_condition(where)
    sql = sql_text(name_or_sql, where) if named else name_or_sql
    if not named and not unsafe:
        check_read_only(sql)
    skip: list[str] | None = None if runs else []  # named runs: an unreadable part fails
    relists, from_disk = 0, set()
    while True:
        con = connect(root, runs, variables, unsafe, skip, sql, from_disk)
        try:
            return interruptible(
                con, lambda c: fetch(c.sql(sql, params=params) if params else c.sql(sql))
            )
        except duckdb.Error as exc:
            if relists < RELISTS and _vanished(exc, Path(root).resolve()):
                relists += 1  # compacted meanwhile: list the files again
                from_disk.add(_relisted(exc, Path(root).resolve()))
                continue
            if PACKS_OFF not in from_disk and _in_pack(exc):
                from_disk.add(PACKS_OFF)
                continue
            try:
                if skip is None:
                    raise
                _skip_part(exc, Path(root).resolve(), skip)
            except duckdb.Error:
                raise RacelogError(f"query failed: {first_line(exc)}") from None
        finally:
            with contextlib.suppress(duckdb.Error):  # busy: an interrupted query winds down
                con.close()


def interruptible(con: duckdb.DuckDBPyConnection, work: Callable[[Any], Any]) -> Any:
    """``work(con)`` in a thread while this one waits: Ctrl-C and SIGTERM (whose
    Python handlers run only in the main thread, between bytecodes, never inside DuckDB's
    C++) interrupt the query at once instead of after it."""
    done: dict[str, Any] = {}

    def run() -> None:
        try:
            done["value"] = work(con)
        except BaseException as exc:  # noqa: BLE001 - handed to the waiting thread
            done["error"] = exc

    thread = threading.Thread(target=run, name="racelog-query", daemon=True)
    thread.start()
    try:
        while thread.is_alive():
            thread.join(0.05)
    except BaseException:
        con.interrupt()
        thread.join(1.0)  # DuckDB checks for the interrupt between chunks of work
        raise
    if "error" in done:
        raise done["error"]
    return done["value"]


def run_query(
    name_or_sql: str,
    root: str | os.PathLike,
    runs: list[str] | None = None,
    params: dict[str, Any] | None = None,
    where: str | None = None,
    variables: dict[str, Any] | None = None,
    unsafe: bool = False,
) -> tuple[list[str], list[tuple]]:
    """Run a named query (queries/NAME.sql) or SQL text; returns (columns, rows). SQL text
    must be SELECT statements unless ``unsafe`` (which also lifts the file guard)."""

    def rows(rel):
        return ([] if rel is None else rel.columns), ([] if rel is None else rel.fetchall())

    return _fetch(name_or_sql, root, runs, params, where, rows, variables, unsafe)


def sweep_variables(root, name: str, sweep: str | None) -> dict[str, Any] | None:
    """The variables of the query ``sweep`` for one existing sweep (None: every sweep)."""
    if sweep is None:
        return None
    if name != "sweep":
        raise RacelogError("--sweep goes with the query 'sweep' (racelog query sweep --sweep ID)")
    from racelog.store.studies import Study

    Study.load(root, sweep, "sweeps")  # one line if there is no such sweep
    return {"sweep": sweep}


def query_rows(
    name_or_sql: str,
    root: str | os.PathLike,
    runs: list[str] | None = None,
    params: dict[str, Any] | None = None,
    where: str | None = None,
) -> list[dict[str, Any]]:
    """A query's rows as dicts keyed by column."""
    cols, rows = run_query(name_or_sql, root, runs, params, where)
    return [dict(zip(cols, r, strict=True)) for r in rows]


def query_numpy(name_or_sql: str, root, runs=None, params=None, where=None) -> dict[str, Any]:
    """A query's columns as numpy arrays (for many rows)."""
    return _fetch(name_or_sql, root, runs, params, where, lambda rel: rel.fetchnumpy())


def query_arrow(name_or_sql: str, root, runs=None, params=None, where=None):
    """A query's result as a pyarrow Table."""
    return _fetch(name_or_sql, root, runs, params, where, lambda rel: rel.to_arrow_table())


def format_json(columns: list[str], rows: list[tuple]) -> str:
    """Rows as strict JSON, a list of objects: NaN and infinities become null, decimals
    numbers, other values without a JSON type (dates, lists of them) their text."""

    def value(v: Any) -> Any:
        if isinstance(v, float):
            return v if math.isfinite(v) else None
        if isinstance(v, decimal.Decimal):
            return float(v) if v.is_finite() else None
        if isinstance(v, list | tuple):
            return [value(x) for x in v]
        if isinstance(v, dict):
            return {str(k): value(x) for k, x in v.items()}
        if v is None or isinstance(v, bool | int | str):
            return v
        return str(v)

    objects = [{c: value(v) for c, v in zip(columns, r, strict=True)} for r in rows]
    return json.dumps(objects, indent=1, allow_nan=False)


def format_csv(columns: list[str], rows: list[tuple]) -> str:
    """Rows as CSV with a header line."""
    import csv
    import io

    out = io.StringIO()
    writer = csv.writer(out)
    writer.writerow(columns)
    writer.writerows(rows)
    return out.getvalue()


def format_table(columns: list[str], rows: list[tuple]) -> str:
    """A plain-text table: numbers right-aligned, text left-aligned."""
    cells = [[_fmt(v) for v in row] for row in rows]
    widths = [max([len(c)] + [len(r[i]) for r in cells]) for i, c in enumerate(columns)]
    text = [any(isinstance(row[i], str) for row in rows) for i in range(len(columns))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(columns, widths, strict=True))]
    lines.append("  ".join("-" * w for w in widths))
    for r in cells:
        lines.append(
            "  ".join(
                v.ljust(w) if t else v.rjust(w) for v, w, t in zip(r, widths, text, strict=True)
            ).rstrip()
        )
    return "\n".join(lines)


def _fmt(v) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.4f}"
    return str(v)

"""The one door to DuckDB: the SQL in queries/ run over a recordings root.

``queries/views.sql`` defines the views ``runs``, ``episodes``, ``steps`` and
``metrics``; every other file there is one query. Names starting with ``_`` are
racelog's own (replays, studies, reports) and may take ``$name`` parameters or a
``{where}`` condition; the rest are the queries users run with ``racelog query``.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any

import duckdb

from racelog.errors import RacelogError
from racelog.resources import QUERIES_DIR
from racelog.store.runs import readable_runs

_NAME = re.compile(r"[A-Za-z0-9_]+")


def available() -> list[str]:
    """The names of the queries users run (``racelog query NAME``)."""
    return sorted(
        p.stem
        for p in QUERIES_DIR.glob("*.sql")
        if p.stem != "views" and not p.stem.startswith("_")
    )


def sql_text(name: str, where: str | None = None) -> str:
    """The SQL of ``queries/NAME.sql``; ``where`` fills its ``{where}`` condition."""
    path = QUERIES_DIR / f"{name}.sql"
    if not _NAME.fullmatch(name) or not path.is_file():
        raise RacelogError(f"unknown query {name!r}: available: {', '.join(available())}")
    text = path.read_text()
    return text.replace("{where}", f"({where})" if where else "true")


def connect(
    root: str | os.PathLike,
    runs: list[str] | None = None,
    variables: dict[str, Any] | None = None,
) -> duckdb.DuckDBPyConnection:
    """A DuckDB connection with the views runs, episodes, steps, metrics over ``root``;
    ``variables`` become DuckDB variables ``racelog_NAME`` (``getvariable`` in queries)."""
    root = Path(root)
    for run in runs or []:
        if not (root / run / "run.json").is_file():
            raise RacelogError(f"no run {run!r} under {root} (see 'racelog runs --root {root}')")
    runs = list(runs) if runs else readable_runs(root)  # a folder without run.json: no run
    if not runs:
        raise RacelogError(f"no runs under {root} (record one first, or pass --root)")
    con = duckdb.connect()
    try:
        con.execute("SET file_search_path = ?", [str(root.resolve())])
        con.execute("SET VARIABLE racelog_runs = ?", [runs])
        for name, value in (variables or {}).items():
            con.execute(f"SET VARIABLE racelog_{_checked(name)} = ?", [value])
        con.execute(sql_text("views"))
    except duckdb.Error as exc:
        con.close()
        raise RacelogError(f"cannot read the runs under {root}: {first_line(exc)}") from None
    return con


def _checked(name: str) -> str:
    if not _NAME.fullmatch(name):
        raise RacelogError(f"invalid query variable {name!r}")
    return name


def _fetch(name_or_sql, root, runs, params, where, fetch, variables=None):
    """Run a named query or SQL text over the runs and ``fetch`` from its result."""
    sql = sql_text(name_or_sql, where) if _NAME.fullmatch(name_or_sql) else name_or_sql
    con = connect(root, runs, variables)
    try:
        return fetch(con.sql(sql, params=params) if params else con.sql(sql))
    except duckdb.Error as exc:
        raise RacelogError(f"query failed: {first_line(exc)}") from None
    finally:
        con.close()


def run_query(
    name_or_sql: str,
    root: str | os.PathLike,
    runs: list[str] | None = None,
    params: dict[str, Any] | None = None,
    where: str | None = None,
    variables: dict[str, Any] | None = None,
) -> tuple[list[str], list[tuple]]:
    """Run a named query (queries/NAME.sql) or SQL text; returns (columns, rows)."""

    def rows(rel):
        return ([] if rel is None else rel.columns), ([] if rel is None else rel.fetchall())

    return _fetch(name_or_sql, root, runs, params, where, rows, variables)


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


def first_line(exc: Exception) -> str:
    lines = [ln for ln in str(exc).strip().splitlines() if ln.strip()]
    return lines[0] if lines else type(exc).__name__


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

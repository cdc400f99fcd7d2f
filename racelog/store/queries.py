"""The SQL in queries/ run with DuckDB over a recordings root."""

from __future__ import annotations

import os
import re
from pathlib import Path

import duckdb

from racelog.errors import RacelogError
from racelog.resources import QUERIES_DIR  # noqa: E402


def available() -> list[str]:
    return sorted(p.stem for p in QUERIES_DIR.glob("*.sql") if p.stem != "views")


def connect(root: str | os.PathLike, runs: list[str] | None = None) -> duckdb.DuckDBPyConnection:
    """A DuckDB connection with the views runs, episodes, steps, metrics over ``root``."""
    root = Path(root)
    if not any(root.glob("*/run.json")):
        raise RacelogError(f"no runs under {root} (record one first, or pass --root)")
    for run in runs or []:
        if not (root / run / "run.json").is_file():
            raise RacelogError(f"no run {run!r} under {root} (see 'racelog runs --root {root}')")
    con = duckdb.connect()
    try:
        con.execute("SET file_search_path = ?", [str(root.resolve())])
        con.execute("SET VARIABLE racelog_runs = ?", [list(runs) if runs else ["*"]])
        con.execute((QUERIES_DIR / "views.sql").read_text())
    except duckdb.Error as exc:
        con.close()
        raise RacelogError(f"cannot read the runs under {root}: {_first_line(exc)}") from None
    return con


def run_query(
    name_or_sql: str, root: str | os.PathLike, runs: list[str] | None = None
) -> tuple[list[str], list[tuple]]:
    """Run a named query (queries/NAME.sql) or SQL text; returns (columns, rows)."""
    if re.fullmatch(r"[A-Za-z0-9_]+", name_or_sql):
        path = QUERIES_DIR / f"{name_or_sql}.sql"
        if not path.is_file():
            raise RacelogError(
                f"unknown query {name_or_sql!r}: available: {', '.join(available())}"
            )
        sql = path.read_text()
    else:
        sql = name_or_sql
    con = connect(root, runs)
    try:
        rel = con.execute(sql)
        columns = [d[0] for d in rel.description] if rel.description else []
        return columns, rel.fetchall()
    except duckdb.Error as exc:
        raise RacelogError(f"query failed: {_first_line(exc)}") from None
    finally:
        con.close()


def _first_line(exc: Exception) -> str:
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

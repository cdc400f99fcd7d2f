"""A run's Parquet files of one table: the parts its writer commits while it records,
and the files they are compacted into when the run has finished.

A part is ``TABLE/part-K.parquet``, its rows sorted by SORT_KEYS within each run of
shared strings; a compacted file ``TABLE/part-A-B.parquet`` holds the rows of the small
parts A..B, sorted within row groups of DuckDB's size (a part of KEEP_ROWS rows or more
already is one, and stays). It appears with one
atomic rename, hides the parts it covers from then on, and those are removed after it:
whatever moment a process is killed, every row is listed exactly once (``table_files``).
A glob of ``TABLE/*.parquet`` (plain DuckDB) sees both only if a SIGKILL lands in the
milliseconds between that rename and the last removal; ``racelog compact`` then removes
the parts left.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from racelog.errors import RacelogError, first_line
from racelog.signals import deferred, pid_alive
from racelog.store.schema import SORT_KEYS, TABLES

PART = re.compile(r"^part-(\d+)(?:-(\d+))?\.parquet$")
TEMPORARY = re.compile(r"^\.part-[\d-]+\.parquet\.(\d+)\.tmp$")  # write_parquet's, ours
ROW_GROUP_ROWS = 122_880  # DuckDB's row group: its unit of parallel scan and skipping


def span(path: Path) -> tuple[int, int] | None:
    """The parts a file holds (first, last), or None if it is not a part's name."""
    found = PART.match(path.name)
    if found is None:
        return None
    first = int(found.group(1))
    return first, int(found.group(2) or first)


def _spans(folder: Path) -> list[tuple[tuple[int, int], Path]]:
    try:
        names = list(folder.iterdir())
    except OSError:
        return []
    return sorted((s, p) for p in names if (s := span(p)) is not None)


def visible(spans: list[tuple[tuple[int, int], Path]]) -> list[Path]:
    """The files not covered by a compacted file of a wider span, in order of parts."""
    wide = [s for s, _ in spans if s[0] != s[1]]
    return [p for s, p in spans if not any(w != s and w[0] <= s[0] and s[1] <= w[1] for w in wide)]


def table_files(run: Path, table: str) -> list[Path]:
    """The files that hold a table's rows now, in order of parts: every row once."""
    return visible(_spans(run / table))


def part_on_disk(run: Path, table: str, part: int) -> bool:
    """Whether part ``part`` of a table is committed (itself, or in a compacted file)."""
    return any(s[0] <= part <= s[1] for s, _ in _spans(run / table))


def compact_table(run: Path, table: str) -> int:
    """The table's small files merged: each stretch of two or more consecutive files of
    one to KEEP_ROWS - 1 rows becomes one file, rows sorted within row groups of DuckDB's
    size. A file of KEEP_ROWS rows or more is left as it is: its rows were sorted when it
    was written (the writer orders each part's rows), so it already is a row group of a
    compacted file, and rewriting it would encode every row a second time. A file of no
    rows (a run's start writes one per table) is removed, not merged, unless the table
    has no other. The number of files replaced (0: nothing to merge, or files of
    different schemas)."""

    folder = run / table
    _remove_dead_temporaries(folder)
    files = visible(_spans(folder))
    footers = {f: _footer(f) for f in files}
    filled = [f for f in files if footers[f].num_rows]
    stretches = _small_stretches(filled, [footers[f].num_rows for f in filled])
    replaced = sum(
        _merge(folder, table, group, [footers[f].schema.to_arrow_schema() for f in group])
        for group in stretches
    )
    keep = set(filled) or set(files[:1])  # a table of no rows keeps one file: its schema
    for f in files:
        if f not in keep and f.exists():  # no rows (one between merged parts went with them)
            f.unlink()
            replaced += 1
    _remove_hidden(_spans(folder))
    return replaced


class DamagedPart(RacelogError):
    """A part that is not a whole Parquet file (emptied or cut by something outside)."""


def _footer(path: Path):
    """A part's Parquet footer; DamagedPart naming the file if it has none."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        return pq.read_metadata(path)
    except (pa.ArrowInvalid, OSError) as exc:
        raise DamagedPart(f"unreadable part {path} ({first_line(exc)})") from None


KEEP_ROWS = ROW_GROUP_ROWS // 2  # a file this big stays as it is (see compact_table)


def _small_stretches(files: list[Path], rows: list[int]) -> list[list[Path]]:
    """Maximal stretches of two or more consecutive files of fewer than KEEP_ROWS rows."""
    stretches, current = [], []
    for f, n in zip([*files, None], [*rows, KEEP_ROWS], strict=True):
        if n < KEEP_ROWS:
            current.append(f)
            continue
        if len(current) > 1:
            stretches.append(current)
        current = []
    return stretches


def _merge(folder: Path, table: str, files: list[Path], schemas: list) -> int:
    """``files`` (consecutive, of Arrow ``schemas``) as one file ``part-A-B.parquet``; how
    many it replaced (none if their schemas differ)."""
    import pyarrow.parquet as pq

    from racelog.store.writer import parquet_options

    schema = schemas[0]
    if any(not s.equals(schema) for s in schemas[1:]):
        return 0
    first, last = span(files[0])[0], span(files[-1])[1]
    final = folder / f"part-{first:06d}-{last:06d}.parquet"
    tmp = final.with_name(f".{final.name}.{os.getpid()}.tmp")
    try:
        with pq.ParquetWriter(tmp, schema, **parquet_options(schema)) as out:
            for rows in _row_groups(files):
                out.write_table(sort_rows(rows, table), row_group_size=ROW_GROUP_ROWS)
        with deferred():  # in place and its parts removed together: only SIGKILL cuts it
            os.replace(tmp, final)
            _remove_hidden(_spans(folder))
    except BaseException:  # a full disk or Ctrl-C: the parts stay, no partial file
        tmp.unlink(missing_ok=True)
        raise
    return len(files)


def _row_groups(files: list[Path]):
    """The files' rows in order, about ROW_GROUP_ROWS at a time (memory stays bounded)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    held, rows = [], 0
    for f in files:
        t = pq.ParquetFile(f).read()  # pq.read_table imports pandas (0.4 s)
        held.append(t)
        rows += t.num_rows
        if rows >= ROW_GROUP_ROWS:
            yield pa.concat_tables(held).unify_dictionaries().combine_chunks()
            held, rows = [], 0
    if held:
        yield pa.concat_tables(held).unify_dictionaries().combine_chunks()


def sort_rows(rows, table: str):
    """A table's rows in compaction's order (SORT_KEYS; a dictionary column by its
    strings, through the ranks of its dictionary: Arrow's sort of strings is 6x slower)."""
    import numpy as np
    import pyarrow as pa

    keys = []
    for k in (k for k in SORT_KEYS[table] if k in rows.column_names):
        column = rows[k].combine_chunks()
        if pa.types.is_dictionary(column.type):
            names = np.array(column.dictionary.to_pylist(), dtype=object)
            rank = np.append(np.argsort(np.argsort(names, kind="stable")), len(names))
            codes = column.indices.fill_null(len(names)).to_numpy()  # a null sorts last
            keys.append(rank[codes])
        else:
            keys.append(column.to_numpy(zero_copy_only=False))
    return rows.take(np.lexsort(keys[::-1])) if keys else rows


def _remove_hidden(spans) -> None:
    """Remove the files a compacted file covers (left by a compaction that was cut)."""
    shown = set(visible(spans))
    for _, p in spans:
        if p not in shown:
            p.unlink(missing_ok=True)


def _remove_dead_temporaries(folder: Path) -> None:
    """Remove the temporary files of processes that are gone (a compaction killed)."""
    for p in folder.glob(".part-*.tmp"):
        found = TEMPORARY.match(p.name)
        if found and not pid_alive(int(found.group(1))):
            p.unlink(missing_ok=True)


def compact_run(run: Path) -> int:
    """Every table of a finished run compacted; the number of files replaced."""
    return sum(compact_table(run, table) for table in TABLES)

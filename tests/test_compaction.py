"""Compaction: a finished run's small parts become one file, every row once at every
moment; parts big enough to be a row group stay (racelog.store.parts)."""

import random
import shutil
import signal
import subprocess
import time
from pathlib import Path

import duckdb
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from conftest import RACELOG, SETTINGS
from hypothesis import given
from hypothesis import strategies as st

from racelog.agents.evaluation import EvalConfig, evaluate
from racelog.agents.policy import builtin_agent
from racelog.model.track import load_map
from racelog.store import parts as parts_module
from racelog.store import queries
from racelog.store.parts import SORT_KEYS, compact_run, sort_rows, span, table_files, visible
from racelog.store.recorder import Recorder
from racelog.store.runs import counts_on_disk
from racelog.store.schema import TABLES


def _record(root, name: str, compact: bool, max_rows: int = 60):
    """The same evaluation (same seed) in many small parts: a full arena of 60 rows is
    handed over (steps alone, episodes with the steps before them)."""
    track = load_map("barto-small")
    cfg = EvalConfig(settings=SETTINGS, episodes=60, seed=7)
    agents = [builtin_agent(a, track, 5, 0.1, 7) for a in ("random", "expert")]
    with Recorder(root, "eval", {}, 7, track, name=name, max_rows=max_rows, compact=compact) as rec:
        evaluate(track, agents, cfg, rec)
    return rec


def _rows(path, table: str) -> list[tuple]:
    """A table's rows without run_id, in one canonical order."""
    files = [str(p) for p in table_files(path, table)]
    sql = f"SELECT * EXCLUDE (run_id) FROM read_parquet({files}) ORDER BY ALL"
    return duckdb.sql(sql).fetchall()


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    root = tmp_path_factory.mktemp("compaction")
    return root, _record(root, "parts", compact=False), _record(root, "compacted", compact=True)


def test_a_finished_run_is_one_file_per_table_with_the_same_rows(pair):
    root, parts, compacted = pair
    for table in ("steps", "episodes"):
        many = table_files(parts.path, table)
        (one,) = table_files(compacted.path, table)
        assert len(many) > 5  # the uncompacted twin really had many parts
        assert span(one)[1] == max(span(p)[1] for p in many)
        assert list((compacted.path / table).iterdir()) == [one]  # the parts are gone
        assert _rows(compacted.path, table) == _rows(parts.path, table)
    assert counts_on_disk(compacted.path) == counts_on_disk(parts.path) == compacted.counts


def test_rows_of_a_compacted_file_are_sorted_within_each_row_group(pair):
    _, _, compacted = pair
    for table in ("steps", "episodes"):
        (one,) = table_files(compacted.path, table)
        f = pq.ParquetFile(one)
        for g in range(f.num_row_groups):
            cols = f.read_row_group(g, columns=list(SORT_KEYS[table])).to_pydict()
            keys = list(zip(*cols.values(), strict=True))
            assert keys == sorted(keys)


def test_each_part_is_written_in_order_within_its_runs_of_shared_strings(pair):
    """Batched moves come time-major; the writer gathers each episode's rows."""
    _, parts, _ = pair
    for table in ("steps", "episodes"):
        for f in table_files(parts.path, table):
            cols = pq.ParquetFile(f).read(columns=list(SORT_KEYS[table])).to_pydict()
            rows = list(zip(*cols.values(), strict=True))
            for key in dict.fromkeys(r[:3] for r in rows):
                keys = [r[3:] for r in rows if r[:3] == key]
                assert keys == sorted(keys), f"{f.name} {key}"


def test_sort_rows_is_duckdbs_order_by_for_dictionaries_in_any_order():
    rng = np.random.default_rng(3)
    names = ["zeta", "alpha", "mid", "beta"]  # a dictionary not in alphabetical order
    n = 500
    codes = rng.integers(0, len(names), n).astype(np.int32)
    setting = pa.DictionaryArray.from_arrays(pa.array(codes), pa.array(names))
    rows = pa.table({
        "phase": pa.array(["eval"] * n).dictionary_encode(),
        "agent": setting, "setting": setting.cast(pa.string()).dictionary_encode(),
        "episode": pa.array(rng.integers(0, 5, n).astype(np.int32)),
        "step": pa.array(rng.permutation(n).astype(np.int32)),
    })  # fmt: skip
    got = sort_rows(rows, "steps").to_pydict()
    keys = ", ".join(SORT_KEYS["steps"])
    expected = duckdb.sql(f"SELECT * FROM rows ORDER BY {keys}").to_arrow_table()
    assert got == expected.to_pydict()


@pytest.mark.parametrize("keep", [50, 5000])
def test_parts_of_keep_rows_stay_and_the_small_ones_between_are_merged(
    tmp_path, pair, monkeypatch, keep
):
    """With parts of up to 60 rows: KEEP_ROWS 50 leaves the full parts and merges only
    stretches of smaller ones; KEEP_ROWS 5000 merges everything into one file."""
    _, parts, _ = pair
    monkeypatch.setattr(parts_module, "KEEP_ROWS", keep)
    run = tmp_path / "run"
    shutil.copytree(parts.path, run)
    before = {t: table_files(run, t) for t in TABLES}
    sizes = {t: [pq.ParquetFile(f).metadata.num_rows for f in before[t]] for t in TABLES}
    compact_run(run)
    for table in TABLES:
        after = table_files(run, table)
        assert sorted(after) == sorted(p for p in (run / table).iterdir()), "a part was left"
        assert _rows(run, table) == _rows(parts.path, table)
        kept = [f for f, n in zip(before[table], sizes[table], strict=True) if n >= keep]
        assert set(kept) <= set(after)  # untouched, by name
        small_left = [f for f in before[table] if f in after and f not in kept]
        for a, b in zip(small_left, small_left[1:], strict=False):  # two small ones side by side
            assert before[table].index(b) != before[table].index(a) + 1, f"{a.name} {b.name}"
        merged = [f for f in after if f not in before[table]]
        for f in merged:
            pf = pq.ParquetFile(f)
            for g in range(pf.num_row_groups):
                cols = pf.read_row_group(g, columns=list(SORT_KEYS[table])).to_pydict()
                keys = list(zip(*cols.values(), strict=True))
                assert keys == sorted(keys)
    if keep == 5000:
        assert all(len(table_files(run, t)) == 1 for t in ("steps", "episodes"))
    else:
        assert any(f in table_files(run, "steps") for f in before["steps"])


def test_a_part_of_no_rows_is_removed_and_its_one_neighbour_left_as_written(tmp_path):
    """A run's start writes an empty part per table; beside one part of rows it goes, and
    the part is not encoded again. A table with no rows at all keeps one empty file."""
    rec = _record(tmp_path, "one-part", compact=False, max_rows=1 << 20)
    before = {t: table_files(rec.path, t) for t in TABLES}
    assert [pq.read_metadata(f).num_rows for f in before["steps"]][0] == 0
    written = {t: [(f, f.stat().st_ino) for f in before[t][1:]] for t in TABLES}
    compact_run(rec.path)
    for table in TABLES:
        after = table_files(rec.path, table)
        if len(before[table]) == 1:
            assert after == before[table]
            continue
        assert [(f, f.stat().st_ino) for f in after] == written[table], table
    assert counts_on_disk(rec.path) == rec.counts


def test_a_compaction_cut_at_any_step_lists_every_row_once(tmp_path, pair):
    """Between the compacted file's rename and the last part's removal, every state a kill
    can leave counts each row once; compacting again finishes the job."""
    _, parts, _ = pair
    run = tmp_path / "cut"
    shutil.copytree(parts.path, run)
    compact_run(run)
    steps = run / "steps"
    (one,) = table_files(run, "steps")
    first, last = span(one)
    originals = sorted(parts.path.joinpath("steps").iterdir())
    for k in range(0, len(originals) + 1, 5):  # parts k.. still there: removed up to k
        for p in steps.iterdir():
            if p != one:
                p.unlink()
        for p in originals[k:]:
            shutil.copy(p, steps / p.name)
        (steps / f".{one.name}.12345.tmp").write_bytes(b"half a file")  # another's temporary
        assert counts_on_disk(run) == parts.counts
        assert queries.run_query("SELECT count(*) FROM steps", run.parent, [run.name])[1] == [
            (parts.counts["steps"],)
        ]
        listed = table_files(run, "steps")  # with the start's empty part, not yet removed
        assert [f for f in listed if pq.read_metadata(f).num_rows] == [one]
        (steps / f".{one.name}.12345.tmp").unlink()
    compact_run(run)
    assert sorted(steps.iterdir()) == [one] and span(one) == (first, last)


@given(
    n=st.integers(1, 40),
    data=st.data(),
)
def test_every_part_is_listed_once_in_every_state_compaction_passes_through(n, data):
    """Parts 0..n-1, maybe a compacted file of parts 0..c (itself maybe compacted again
    later with the parts after it), and any subset of the covered files already removed:
    each part number is held by exactly one listed file."""
    c = data.draw(st.integers(0, n - 1))
    files = [(k, k) for k in range(n)]
    if c > 0 and data.draw(st.booleans()):  # a compacted file holds two parts or more
        files.append((0, c))
        if n - 1 > c and data.draw(st.booleans()):
            files.append((0, n - 1))  # a second compaction over the first and the rest
    widest = max(files, key=lambda s: s[1] - s[0])
    covered = [s for s in files if s != widest and widest[0] <= s[0] and s[1] <= widest[1]]
    gone = set(data.draw(st.lists(st.sampled_from(covered), unique=True))) if covered else set()
    on_disk = [(s, Path(f"part-{s[0]:06d}-{s[1]:06d}.parquet")) for s in files if s not in gone]
    listed = [s for s, p in on_disk if p in visible(sorted(on_disk))]
    held = sorted(k for first, last in listed for k in range(first, last + 1))
    assert held == list(range(n))


def test_a_query_lists_the_files_again_when_a_compaction_removed_one(tmp_path, pair, monkeypatch):
    """A query whose files were listed just before the run compacted reads the new file."""
    _, parts, _ = pair
    run = tmp_path / "late"
    shutil.copytree(parts.path, run)
    real = queries.connect
    calls = []

    def connect_then_compact(*args, **kwargs):
        con = real(*args, **kwargs)
        calls.append(1)
        if len(calls) == 1:
            compact_run(run)  # after the views listed the parts, before the query reads them
        return con

    monkeypatch.setattr(queries, "connect", connect_then_compact)
    n = queries.run_query("SELECT count(*) FROM steps", tmp_path, [run.name])[1][0][0]
    assert n == parts.counts["steps"] and len(calls) == 2


def test_sigkill_at_any_moment_of_racelog_compact_leaves_every_row_once(tmp_path, pair, cli):
    _, parts, _ = pair
    root = tmp_path / "root"
    rng = random.Random(5)
    t0 = time.monotonic()
    shutil.copytree(parts.path, root / "whole")
    assert cli("compact", "whole", "--root", root).returncode == 0
    took = time.monotonic() - t0
    for trial in range(3):
        run = root / f"k{trial}"
        shutil.copytree(parts.path, run)
        proc = subprocess.Popen([*RACELOG, "compact", run.name, "--root", root])
        time.sleep(rng.uniform(0, took))
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        assert counts_on_disk(run) == parts.counts, f"trial {trial}"
        for table in TABLES:
            assert _rows(run, table) == _rows(parts.path, table), f"trial {trial} {table}"
        done = cli("compact", run.name, "--root", root)
        assert done.returncode == 0, done.stderr
        assert all(len(list((run / t).iterdir())) == 1 for t in TABLES)
        assert counts_on_disk(run) == parts.counts


def test_racelog_compact_leaves_runs_that_have_not_finished_and_names_unknown_ones(
    tmp_path, pair, cli
):
    _, parts, _ = pair
    root = tmp_path / "root"
    shutil.copytree(parts.path, root / "old")
    shutil.copytree(parts.path, root / "cut")
    manifest = (root / "cut" / "run.json").read_text()
    (root / "cut" / "run.json").write_text(manifest.replace('"finished"', '"interrupted"', 1))
    before = sorted((root / "cut" / "steps").iterdir())
    p = cli("compact", "--root", root)
    assert p.returncode == 0, p.stderr
    assert "left run cut as it is: interrupted" in p.stdout
    assert "compacted run old:" in p.stdout
    assert sorted((root / "cut" / "steps").iterdir()) == before
    assert len(list((root / "old" / "steps").iterdir())) == 1
    again = cli("compact", "old", "--root", root)
    assert again.returncode == 0 and "compacted 0 files (1 run under" in again.stdout
    missing = cli("compact", "nope", "--root", root)
    assert missing.returncode == 2 and "Traceback" not in missing.stderr
    assert missing.stderr.strip().splitlines() == [missing.stderr.strip()]
    assert "no run 'nope'" in missing.stderr


def test_compact_over_an_emptied_part_names_it_and_goes_on_with_the_other_runs(tmp_path, cli):
    root = tmp_path / "R"
    for name in ("a", "b"):
        p = cli("eval", "--map", "barto-small", "--agent", "random", "--episodes", "3",
                "--settings", "NS-ZV-D", "--root", root, "--name", name)  # fmt: skip
        assert p.returncode == 0, p.stderr
    (part,) = sorted((root / "a" / "episodes").glob("*.parquet"))
    part.write_bytes(b"")  # emptied by something outside racelog
    before = {p: p.read_bytes() for p in (root / "b").rglob("*.parquet")}
    p = cli("compact", "--root", root)
    assert p.returncode == 0 and "Traceback" not in p.stderr, p.stderr
    assert f"left run a as it is: unreadable part {part}" in p.stdout
    assert part.exists() and part.stat().st_size == 0  # nothing of it removed or rewritten
    assert "compacted" in p.stdout.splitlines()[-1]
    q = cli("query", "SELECT count(*) AS n FROM episodes", "--root", root, "--run", "b",
            "--format", "csv")  # fmt: skip
    assert q.stdout.split() == ["n", "3"] and len(before) > 0

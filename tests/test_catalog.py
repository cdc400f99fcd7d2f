"""The root's catalog (store.catalog): queries read it instead of every run folder, and
give the rows they give without it, however runs change, appear, go or write at once."""

import json
import multiprocessing
import os
import shutil

import duckdb
import pyarrow.parquet as pq
import pytest

from racelog.agents.evaluation import EvalConfig, evaluate
from racelog.agents.policy import builtin_agent
from racelog.model.track import load_map
from racelog.resources import QUERIES_DIR
from racelog.signals import process_start
from racelog.store import catalog
from racelog.store.queries import run_query
from racelog.store.recorder import Recorder

QUERIES = (
    "success_rate",
    "SELECT run_id, agent, setting, count(*), sum(reward) FROM steps GROUP BY ALL ORDER BY ALL",
    "SELECT run_id, status, kind, tags, seed FROM runs ORDER BY run_id",
    "SELECT run_id, count(*) FROM metrics GROUP BY ALL ORDER BY ALL",
)


def _record(root, name: str, agent: str, seed: int) -> None:
    track = load_map("barto-small")
    cfg = EvalConfig(settings=("NS-ZV-N", "RS-RV-N"), episodes=40, seed=seed)
    with Recorder(root, "eval", {"agent": agent}, seed, track, name=name) as rec:
        evaluate(track, [builtin_agent(agent, track, 5, 0.1, seed)], cfg, rec)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Three finished runs; the tests copy them into roots of their own."""
    root = tmp_path_factory.mktemp("catalog")
    for i, agent in enumerate(("random", "expert", "optimal")):
        _record(root, f"r{i}", agent, i)
    return root


def _as_run(src, dst) -> None:
    """A copy of run ``src`` that is a run of its own, named by its folder: its run.json
    and its rows carry the new run id (a plain ``cp -r`` is left out as a copy)."""
    import pyarrow as pa

    shutil.copytree(src, dst)
    manifest = json.loads((dst / "run.json").read_text())
    (dst / "run.json").write_text(json.dumps(manifest | {"run_id": dst.name}))
    for part in dst.glob("*/*.parquet"):
        table = pq.read_table(part)
        if "run_id" in table.column_names and table.num_rows:
            i = table.column_names.index("run_id")
            field = table.schema.field(i)  # the same type and nullability: the same schema
            ids = pa.array([dst.name] * table.num_rows).cast(field.type)
            pq.write_table(table.set_column(i, field, ids), part)


def _copy(runs, tmp_path, names=("r0", "r1", "r2")):
    root = tmp_path / "root"
    root.mkdir()
    for name in names:
        shutil.copytree(runs / name, root / name)
    return root


def _plain(root, sql: str) -> list[tuple]:
    """The query by plain DuckDB: queries/views.sql globbing the run folders."""
    if " " not in sql:  # a query of queries/
        sql = (QUERIES_DIR / f"{sql}.sql").read_text().replace("{where}", "true")
    con = duckdb.connect()
    con.execute("SET file_search_path = ?", [str(root)])
    con.execute((QUERIES_DIR / "views.sql").read_text())
    return con.sql(sql).fetchall()


def _all(root) -> list[list[tuple]]:
    return [run_query(sql, root)[1] for sql in QUERIES]


def test_queries_give_what_plain_duckdb_gives_before_and_after_the_catalog(runs, tmp_path):
    root = _copy(runs, tmp_path)
    first = _all(root)  # builds the catalog
    assert (root / catalog.CATALOG / "current").is_file()
    assert sorted(catalog.load(root).entries) == ["r0", "r1", "r2"]
    assert _all(root) == first  # read from the catalog
    assert first == [_plain(root, sql) for sql in QUERIES]
    assert len(first[0]) == 3 * 2 and len(first[2]) == 3


def test_the_runs_view_has_the_columns_and_types_of_the_manifests(runs, tmp_path):
    root = _copy(runs, tmp_path)
    run_query("SELECT 1 FROM runs", root)
    described = run_query("DESCRIBE SELECT * FROM runs", root)[1]
    assert described == _plain(root, "DESCRIBE SELECT * FROM runs")
    entry = catalog.load(root).entries["r1"]
    assert catalog.snapshot(root).manifests is not None and entry.status == "finished"


def test_a_changed_new_removed_or_unreadable_run_shows_at_the_next_query(runs, tmp_path, cli):
    root = _copy(runs, tmp_path, ("r0", "r1"))
    run_query("success_rate", root)
    assert cli("tag", "r0", "team=a", "--root", root).returncode == 0
    shutil.copytree(runs / "r2", root / "r2")  # a run copied in
    (root / "r1" / "run.json").write_text("{not json")  # racelog runs calls it corrupt
    rows = run_query("SELECT run_id, tags.team FROM runs ORDER BY run_id", root)[1]
    assert rows == [("r0", "a"), ("r2", None)]
    assert {r[0] for r in run_query("success_rate", root)[1]} == {"r0", "r2"}
    shutil.rmtree(root / "r0")
    assert run_query("SELECT list(run_id) FROM runs", root)[1] == [(["r2"],)]
    assert sorted(catalog.load(root).entries) == ["r1", "r2"]  # r1 unreadable, not re-read
    assert catalog.load(root).entries["r1"].status == "unreadable"


def test_a_running_run_is_read_from_its_folder_and_never_cataloged(runs, tmp_path):
    root = _copy(runs, tmp_path)
    manifest = json.loads((root / "r2" / "run.json").read_text())
    manifest.update(status="running", pid=os.getpid(), pid_start=process_start(os.getpid()))
    (root / "r2" / "run.json").write_text(json.dumps(manifest))  # this process writes r2
    before = run_query("SELECT count(*) FROM episodes WHERE run_id = 'r2'", root)[1]
    part = next((root / "r2" / "episodes").glob("*.parquet"))
    shutil.copy(part, root / "r2" / "episodes" / "part-999999.parquet")  # it commits a part
    after = run_query("SELECT count(*) FROM episodes WHERE run_id = 'r2'", root)[1]
    assert after[0][0] == before[0][0] + pq.read_metadata(part).num_rows
    assert sorted(catalog.load(root).entries) == ["r0", "r1"]
    status = run_query("SELECT status FROM runs WHERE run_id = 'r2'", root)[1]
    assert status == [("running",)]


def test_a_catalog_that_names_a_vanished_file_is_read_past_and_corrected(runs, tmp_path):
    root = _copy(runs, tmp_path)
    want = _all(root)
    for table in ("episodes", "steps"):  # a hand-made split: files the catalog never saw
        (old,) = (root / "r1" / table).glob("*.parquet")
        rows = pq.read_table(old)
        old.unlink()
        pq.write_table(rows.slice(0, 10), old.with_name("part-000100.parquet"))
        pq.write_table(rows.slice(10), old.with_name("part-000101.parquet"))
    assert _all(root) == want  # the vanished files are listed again from the folder
    files = catalog.load(root).entries["r1"].files
    assert [f for f, _ in files["episodes"]] == ["part-000100.parquet", "part-000101.parquet"]


def test_a_corrupt_catalog_is_made_anew(runs, tmp_path, cli):
    root = _copy(runs, tmp_path)
    want = _all(root)
    generation = catalog.load(root).generation
    (generation / "entries.parquet").write_bytes(b"garbage")
    assert _all(root) == want
    p = cli("catalog", "--root", root, "--rebuild")
    assert p.returncode == 0 and p.stderr == ""
    assert p.stdout.strip() == f"catalog of 3 runs (3 finished) in {root / catalog.CATALOG}"
    assert _all(root) == want


def test_a_hand_edited_finished_run_shows_after_a_rebuild(runs, tmp_path, cli):
    """A finished run's files change only through racelog (which tells the catalog); one
    edited by hand, its run.json untouched, shows once the catalog is made anew."""
    root = _copy(runs, tmp_path)
    n = run_query("SELECT count(*) FROM episodes", root)[1][0][0]
    (part,) = (root / "r0" / "episodes").glob("*.parquet")
    shutil.copy(part, part.with_name("part-999999.parquet"))
    assert run_query("SELECT count(*) FROM episodes", root)[1][0][0] == n
    assert cli("catalog", "--root", root, "--rebuild").returncode == 0
    extra = pq.read_metadata(part).num_rows
    assert run_query("SELECT count(*) FROM episodes", root)[1][0][0] == n + extra


def _note_many(root: str, names: list[str], start) -> None:
    start.wait()
    for name in names:
        catalog.update(root, [name])


def test_concurrent_writers_lose_no_entry(runs, tmp_path):
    """Eight processes, each cataloging its own runs at once under the catalog's lock."""
    root = tmp_path / "root"
    root.mkdir()
    names = [f"c{i}-{k}" for i in range(8) for k in range(4)]
    for name in names:
        _as_run(runs / "r0", root / name)
    ctx = multiprocessing.get_context("spawn")
    start = ctx.Barrier(8)
    procs = [
        ctx.Process(target=_note_many, args=(str(root), names[4 * i : 4 * i + 4], start))
        for i in range(8)
    ]
    for p in procs:
        p.start()
    for p in procs:
        p.join(600)
    assert [p.exitcode for p in procs] == [0] * 8
    assert sorted(catalog.load(root).entries) == sorted(names)
    lines = catalog.load(root).manifests.read_text().splitlines()
    assert len(lines) == len(names)


@pytest.fixture
def packing(monkeypatch):
    """Packs of two runs (PACK_RUNS is 64): a root of three makes one."""
    monkeypatch.setattr(catalog, "PACK_RUNS", 2)


def test_packs_copy_the_small_tables_and_queries_give_the_same_rows(runs, tmp_path, packing):
    root = _copy(runs, tmp_path)
    want = [_plain(root, sql) for sql in QUERIES]
    assert _all(root) == want  # the first query packs the three runs
    held = catalog.load(root)
    (name,) = held.packs
    assert held.packs[name] == ["r0", "r1", "r2"]
    assert {e.pack for e in held.entries.values()} == {name}
    episodes = pq.read_table(catalog.pack_file(root, name, "episodes"))
    assert episodes.num_rows == sum(r[4] for r in run_query("success_rate", root)[1])
    assert _all(root) == want
    (own,) = (root / "r1" / "episodes").glob("*.parquet")
    own.rename(own.with_name(".moved"))  # the whole root's query reads the pack instead
    assert run_query("success_rate", root)[1] == want[0]


def test_a_run_changed_or_removed_after_packing_is_counted_once(runs, tmp_path, packing, cli):
    root = _copy(runs, tmp_path)
    _all(root)
    assert cli("tag", "r1", "team=b", "--root", root).returncode == 0  # r1 leaves the pack
    shutil.rmtree(root / "r2")
    assert _all(root) == [_plain(root, sql) for sql in QUERIES]
    held = catalog.load(root)
    assert held.entries["r1"].pack == "" and held.entries["r0"].pack != ""


def test_packs_merge_into_one(runs, tmp_path, packing, monkeypatch):
    monkeypatch.setattr(catalog, "MAX_PACKS", 1)
    root = _copy(runs, tmp_path, ("r0", "r1"))
    _all(root)
    shutil.copytree(runs / "r2", root / "r2")
    for name in ("r3", "r4"):  # runs of their own with r2's rows
        _as_run(runs / "r2", root / name)
    assert _all(root) == [_plain(root, sql) for sql in QUERIES]
    (name,) = catalog.load(root).packs
    assert catalog.load(root).packs[name] == ["r0", "r1", "r2", "r3", "r4"]
    packs = sorted(p.name for p in (root / catalog.CATALOG / "packs").iterdir())
    assert packs[-1].startswith(name) and len(packs) <= 6  # older ones go after KEEP_SECONDS


def test_a_corrupt_pack_is_read_past(runs, tmp_path, packing):
    root = _copy(runs, tmp_path)
    want = _all(root)
    (name,) = catalog.load(root).packs
    catalog.pack_file(root, name, "episodes").write_bytes(b"PAR1 not a parquet file")
    assert _all(root) == want


def test_a_query_naming_runs_reads_their_entries_alone(runs, tmp_path, monkeypatch):
    monkeypatch.setattr(catalog, "ENTRY_GROUP", 2)  # three runs: two row groups
    root = _copy(runs, tmp_path)
    want = {r: run_query("success_rate", root, [r])[1] for r in ("r0", "r1", "r2")}
    assert pq.ParquetFile(catalog.load(root).generation / "entries.parquet").num_row_groups == 2
    for names in (["r2"], ["r0", "r2"], ["r1"]):
        part = catalog.load(root, names)
        assert sorted(part.entries) == sorted(names) and part.packs == {}
        assert run_query("success_rate", root, names)[1] == [x for r in names for x in want[r]]


def test_a_catalog_held_by_another_process_is_waited_on_for_a_bounded_time(runs, tmp_path, cli):
    import subprocess
    import sys

    root = _copy(runs, tmp_path)
    assert cli("query", "SELECT 1", "--root", root).returncode == 0  # the catalog exists
    hold = ("import sys, time; from pathlib import Path; from racelog.store.runs import "
            "folder_lock\nwith folder_lock(Path(sys.argv[1]), 5, 'x'):\n"
            "    print('held', flush=True); time.sleep(1200)")  # fmt: skip
    holder = subprocess.Popen([sys.executable, "-c", hold, str(root / ".catalog")],
                              stdout=subprocess.PIPE, text=True)  # fmt: skip
    try:
        assert holder.stdout.readline().strip() == "held"
        env = {"RACELOG_LOCK_SECONDS": "2"}
        # ended while the lock is still held (the timeout only guards against a hang)
        p = cli("tag", "r0", "team=a", "--root", root, env=os.environ | env, timeout=600)
        assert holder.poll() is None
        # the tag is written; the catalog is left stale (queries read past it), and said so
        assert p.returncode == 0 and "Traceback" not in p.stderr, p.stderr
        assert f"held by pid {holder.pid}" in p.stderr and "catalog not updated" in p.stderr
        assert json.loads((root / "r0" / "run.json").read_text())["tags"] == {"team": "a"}
        q = cli("query", "SELECT tags.team AS team FROM runs WHERE run_id = 'r0'", "--root",
                root, "--format", "csv", env=os.environ | env)  # fmt: skip
        assert q.stdout.split() == ["team", "a"], q.stderr
        p = cli("catalog", "--rebuild", "--root", root, env=os.environ | env)
        assert p.returncode != 0 and "Traceback" not in p.stderr
        assert f"is held by pid {holder.pid} for over 2 s" in p.stderr.strip().splitlines()[-1]
    finally:
        holder.kill()
        holder.wait()


def test_reserved_names_and_a_catalog_that_is_a_file_are_said_for_what_they_are(
    runs, tmp_path, cli
):
    root = _copy(runs, tmp_path, names=("r0",))
    p = cli("rm", "trash", "--root", root)
    assert p.returncode == 2 and "'trash' is not a run: ROOT/trash is racelog's folder" in p.stderr
    (root / ".catalog").write_text("not a folder")
    p = cli("catalog", "--rebuild", "--root", root)
    assert p.returncode == 2 and "is a file, not racelog's catalog folder" in p.stderr
    q = cli("query", "SELECT count(*) AS n FROM runs", "--root", root, "--format", "csv")
    assert q.returncode == 0 and q.stdout.split() == ["n", "1"]  # queries read past it

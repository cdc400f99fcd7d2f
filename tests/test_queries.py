"""The SQL in queries/ over recorded runs, checked against numbers computed in Python."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from racelog.errors import RacelogError
from racelog.store.queries import available, run_query


def test_success_rate_query_matches_python(recorded):
    root, rec, results = recorded
    cols, rows = run_query("success_rate", root)
    got = {(r[cols.index("agent")], r[cols.index("setting")]): r for r in rows}
    assert len(got) == len(results)
    for (agent, setting), ep in results.items():
        r = got[agent, setting]
        n = len(ep["outcome"])
        assert r[cols.index("n")] == n
        for code, name in ((1, "goal"), (2, "crash"), (0, "timeout")):
            p = np.mean(ep["outcome"] == code)
            assert r[cols.index(f"{name}_rate")] == pytest.approx(p, abs=1e-4)
            lo, hi = r[cols.index(f"{name}_lo")], r[cols.index(f"{name}_hi")]
            assert lo <= p + 1e-4 and p - 1e-4 <= hi
            if 0 < p < 1:  # Wilson interval, computed here independently
                z = 1.96
                centre = (p + z * z / (2 * n)) / (1 + z * z / n)
                half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
                assert (lo, hi) == pytest.approx((centre - half, centre + half), abs=1e-4)


def test_returns_and_steps_queries_match_python(recorded):
    root, _, results = recorded
    cols, rows = run_query("returns", root)
    ret = {(r[cols.index("agent")], r[cols.index("setting")]): r for r in rows}
    cols2, rows2 = run_query("steps_to_goal", root)
    stg = {(r[cols2.index("agent")], r[cols2.index("setting")]): r for r in rows2}
    for key, ep in results.items():
        reward = np.where(ep["outcome"] == 1, 100.0, np.where(ep["outcome"] == 2, -50.0, 0.0))
        disc = reward * 0.99 ** (ep["steps"] - 1)
        assert ret[key][cols.index("mean_discounted_return")] == pytest.approx(
            disc.mean(), abs=1e-4
        )
        goal = ep["outcome"] == 1
        if goal.any():
            assert stg[key][cols2.index("mean_steps")] == pytest.approx(
                ep["steps"][goal].mean(), abs=1e-4
            )


def test_a_truncated_part_is_left_out_with_a_warning_unless_its_run_is_named(
    tmp_path, recorded, cli
):
    import pyarrow.parquet as pq

    root, rec, _ = recorded
    copy = tmp_path / "root"
    shutil.copytree(root, copy)
    parts = sorted((copy / rec.run_id / "episodes").glob("part-*.parquet"))
    part = max(parts, key=lambda p: pq.read_metadata(p).num_rows)
    lost = pq.read_metadata(part).num_rows
    data = part.read_bytes()
    part.write_bytes(data[: len(data) // 2])
    proc = cli("query", "SELECT count(*) AS n FROM episodes", "--root", copy, "--format", "csv")
    assert proc.returncode == 0, proc.stderr
    (warning,) = proc.stderr.strip().splitlines()
    assert warning.startswith("racelog: warning: left out unreadable part") and part.name in warning
    assert proc.stdout.split() == ["n", str(rec.counts["episodes"] - lost)]
    named = cli("query", "success_rate", "--root", copy, "--run", rec.run_id)
    assert named.returncode == 2 and "Traceback" not in named.stderr
    assert len(named.stderr.strip().splitlines()) == 1 and part.name in named.stderr


@pytest.mark.parametrize(
    "sql, message",
    [
        ("SELECT * FROM read_text('/etc/passwd')", "file system operations are disabled"),
        ("SELECT * FROM read_csv('https://example.com/x.csv')", "disabled"),
        ("COPY (SELECT 1) TO 'x.csv'", "SELECT statements only (got COPY)"),
        ("ATTACH 'x.db'", "SELECT statements only (got ATTACH)"),
        ("INSTALL httpfs", "SELECT statements only"),
        ("SELECT 1; DROP VIEW episodes", "SELECT statements only (got DROP)"),
        (";", "no SQL statement"),
        ("", "an empty argument"),
    ],
)
def test_query_reaches_nothing_outside_the_root(recorded, tmp_path, cli, sql, message):
    root, _, _ = recorded
    assert cli("query", "SELECT 1", "--root", root).returncode == 0  # the catalog, built once
    before = sorted(p.name for p in root.rglob("*"))
    proc = cli("query", sql, "--root", root, cwd=tmp_path)
    assert proc.returncode == 2, proc.stdout
    assert message in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    assert sorted(p.name for p in root.rglob("*")) == before
    assert not list(tmp_path.iterdir())


def test_unsafe_query_has_duckdbs_full_access(recorded, tmp_path, cli):
    root, _, _ = recorded
    outside = tmp_path / "note.txt"
    outside.write_text("hello")
    sql = f"SELECT content FROM read_text('{outside}')"
    assert cli("query", sql, "--root", root).returncode == 2
    proc = cli("query", sql, "--root", root, "--unsafe", "--format", "csv")
    assert proc.returncode == 0 and proc.stdout.split() == ["content", "hello"]


@pytest.mark.parametrize(
    "where",
    [
        "true); DROP TABLE chosen; SELECT (1",
        "true) -- ",
        "episode = (SELECT count(*) FROM read_text('/etc/passwd'))",
    ],
)
def test_replay_where_is_one_guarded_expression(recorded, tmp_path, cli, where):
    root, rec, _ = recorded
    proc = cli("replay", rec.run_id, "--root", root, "--where", where, "--out", tmp_path / "o")
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize(
    "query, message",
    [
        ("no_such_query", "unknown query 'no_such_query'"),
        ("SELECT nope FROM episodes", "query failed"),
    ],
)
def test_bad_queries_fail_in_one_line(recorded, query, message, cli):
    root, _, _ = recorded
    proc = cli("query", query, "--root", root)
    assert proc.returncode == 2
    assert proc.stderr.startswith(f"racelog: error: {message}")
    assert len(proc.stderr.strip().splitlines()) == 1


def test_sweep_option_names_an_existing_sweep_of_the_sweep_query(recorded, cli):
    root, _, _ = recorded
    for name, message in (
        ("success_rate", "--sweep goes with the query 'sweep'"),
        ("sweep", "no sweep 'nope' under"),
    ):
        proc = cli("query", name, "--root", root, "--sweep", "nope")
        assert proc.returncode == 2 and message in proc.stderr, proc.stderr
        assert len(proc.stderr.strip().splitlines()) == 1


def test_run_filter_and_unknown_run(recorded):
    root, rec, _ = recorded
    assert run_query("SELECT count(DISTINCT run_id) FROM episodes", root, [rec.run_id])[1] == [(1,)]
    with pytest.raises(RacelogError, match="no run 'missing'"):
        run_query("success_rate", root, ["missing"])


def test_parts_from_older_nullable_schema_read_together(tmp_path, recorded):
    """Runs recorded before columns were declared required still query with new ones."""

    import pyarrow as pa
    import pyarrow.parquet as pq

    root, rec, _ = recorded
    shutil.copytree(rec.path, tmp_path / rec.run_id)
    steps = tmp_path / rec.run_id / "steps"
    part = sorted(p for p in steps.glob("part-*.parquet") if pq.read_metadata(p).num_rows)[0]
    table = pq.read_table(part)
    old = table.cast(pa.schema([f.with_nullable(True) for f in table.schema]))
    pq.write_table(old, steps / "part-999999.parquet")
    assert not pq.read_schema(part).field("x").nullable
    n = run_query("SELECT count(*) FROM steps", tmp_path)[1][0][0]
    assert n == rec.counts["steps"] + table.num_rows
    assert run_query("success_rate", tmp_path)[1]


def test_one_bad_run_never_blocks_the_others(tmp_path, recorded, cli):
    root, rec, _ = recorded
    copy = tmp_path / "root"
    shutil.copytree(root, copy)
    shutil.copytree(copy / rec.run_id, copy / "garbled")
    (copy / "garbled" / "run.json").write_text('{"run_id": "garbled", "status": ')
    shutil.copytree(copy / rec.run_id, copy / "no-manifest")
    (copy / "no-manifest" / "run.json").unlink()
    before = {p: p.stat().st_mtime_ns for p in copy.rglob("run.json")}
    listed = cli("runs", "--root", copy)
    assert listed.returncode == 0, listed.stderr
    lines = listed.stdout.splitlines()
    assert any(line.split()[:2] == ["garbled", "corrupt"] for line in lines)
    assert any(line.startswith("corrupt: ") and "garbled" in line for line in lines)
    assert not any(line.startswith("no-manifest") for line in lines)
    assert {p: p.stat().st_mtime_ns for p in copy.rglob("run.json")} == before  # read only
    # queries cover the readable runs only: the same numbers as the original root
    assert run_query("success_rate", copy) == run_query("success_rate", root)
    n = run_query("SELECT count(DISTINCT run_id) FROM episodes", copy)[1]
    assert n == [(1,)]


def test_rates_are_exact_and_runs_are_never_pooled(tmp_path, cli):
    import racelog

    for name, seed in (("one", 1), ("two", 2)):
        racelog.evaluate(
            ["expert", "random"],
            map="barto-small",
            episodes=300,
            settings="NS-ZV-N",
            seed=seed,
            root=tmp_path,
            name=name,
            progress=False,
        )
    p = cli("query", "success_rate", "--root", tmp_path, "--format", "json")
    rows = {(r["run_id"], r["agent"]): r for r in json.loads(p.stdout)}
    assert set(rows) == {(run, a) for run in ("one", "two") for a in ("expert", "random")}
    for (run, agent), row in rows.items():
        goals = run_query(
            f"SELECT count(*) FROM episodes WHERE agent = '{agent}' AND outcome = 'goal'",
            tmp_path,
            [run],
        )[1][0][0]
        assert row["goal_rate"] == goals / 300  # exact: 8 of 300 is 0.02666..., not 0.0267
        assert 0.0 <= row["goal_lo"] <= row["goal_rate"] <= row["goal_hi"] <= 1.0
    cols, compare = run_query("compare", tmp_path)
    assert cols[:3] == ["run_id", "setting", "agent"]
    assert sorted((r[0], r[2], r[3]) for r in compare) == sorted(
        (run, agent, 300) for run in ("one", "two") for agent in ("expert", "random")
    )
    never = run_query("success_rate", tmp_path, ["one"])[1]
    assert all(r[0] == "one" for r in never)


def test_a_closed_pipe_ends_quietly(recorded):
    root, _, _ = recorded
    query = f"{sys.executable} -m racelog query 'SELECT * FROM steps' --root {root} --format csv"
    cmd = f"{query} | head -1"  # far more than a pipe holds: the writer meets a closed pipe
    p = subprocess.run(["bash", "-o", "pipefail", "-c", cmd], capture_output=True, text=True)
    assert p.stdout.startswith("run_id,phase,") and len(p.stdout.splitlines()) == 1
    assert p.stderr == "" and p.returncode == 0


def test_a_connection_sees_the_files_of_its_moment(tmp_path, recorded):
    """Parts a running run commits after a connection was opened stay out of its views (a
    snapshot in which every episode has its steps), and the next connection sees them."""
    from racelog.signals import process_start
    from racelog.store.queries import connect

    root, rec, _ = recorded
    shutil.copytree(rec.path, tmp_path / rec.run_id)
    manifest = json.loads((tmp_path / rec.run_id / "run.json").read_text())
    manifest.update(status="running", pid=os.getpid(), pid_start=process_start(os.getpid()))
    (tmp_path / rec.run_id / "run.json").write_text(json.dumps(manifest))  # this process writes
    con = connect(tmp_path)
    before = con.execute("SELECT count(*) FROM episodes").fetchall()[0][0]
    episodes = tmp_path / rec.run_id / "episodes"
    biggest = max(episodes.glob("part-*.parquet"), key=lambda p: p.stat().st_size)
    shutil.copy(biggest, episodes / "part-999999.parquet")  # committed after the connect
    assert con.execute("SELECT count(*) FROM episodes").fetchall()[0][0] == before
    con.close()
    assert run_query("SELECT count(*) FROM episodes", tmp_path)[1][0][0] > before


def test_json_output_is_strict_json(recorded, cli):
    """NaN and infinities as null, decimals as numbers: a strict parser reads it."""
    root, _, _ = recorded
    sql = (
        "SELECT agent, avg(steps) AS steps, 'nan'::DOUBLE AS nan, '-inf'::DOUBLE AS inf, "
        "1.25::DECIMAL(5, 2) AS dec FROM episodes GROUP BY agent ORDER BY agent"
    )
    proc = cli("query", sql, "--root", root, "--format", "json")
    assert proc.returncode == 0, proc.stderr

    def refuse(name):
        raise ValueError(f"not strict JSON: {name}")

    rows = json.loads(proc.stdout, parse_constant=refuse)
    assert [r["agent"] for r in rows] == ["expert", "optimal", "random"]
    assert all(r["nan"] is None and r["inf"] is None and r["dec"] == 1.25 for r in rows)
    _, expected = run_query("SELECT agent, avg(steps) FROM episodes GROUP BY 1 ORDER BY 1", root)
    assert [r["steps"] for r in rows] == [s for _, s in expected]


def test_sigterm_ends_a_long_query_at_once(recorded):
    """DuckDB runs the query in a thread; SIGTERM interrupts it (exit 143, one line)."""
    import signal
    import time

    from conftest import RACELOG

    root, _, _ = recorded
    sql = "SELECT count(*) FROM steps a, steps b, steps c WHERE a.x + b.x + c.x = 7"
    proc = subprocess.Popen(
        [*RACELOG, "query", sql, "--root", str(root)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    time.sleep(3.0)  # well into the query (it would run for hours)
    assert proc.poll() is None
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=60) == 143
    assert proc.stderr.read().strip().splitlines() == ["racelog: terminated"]


def test_compare_fits_100_columns_and_names_a_runs_own_agents_short(tmp_path):
    """A record run's agents are RUN:best and RUN:final: the table names them best and
    final, so a long run id is not printed twice a row."""
    import dataclasses

    from racelog.agents.evaluation import EvalConfig, evaluate
    from racelog.agents.policy import builtin_agent
    from racelog.model.track import load_map
    from racelog.store.recorder import Recorder

    run = "dagger-20261221-174235-1a2b3c"  # as long as the default run ids come
    track = load_map("barto-small")
    expert = builtin_agent("expert", track, 5, 0.1, 0)
    agents = [dataclasses.replace(expert, name=f"{run}:best"), expert]
    cfg = EvalConfig(settings=("NS-ZV-D", "RS-RV-N"), episodes=50, seed=0)
    with Recorder(tmp_path, "eval", {}, 0, track, name=run) as rec:
        evaluate(track, agents, cfg, rec)
    out = subprocess.run(
        [sys.executable, "-m", "racelog", "query", "compare", "--root", tmp_path],
        capture_output=True, text=True, check=True,
    ).stdout.splitlines()  # fmt: skip
    assert max(len(line.rstrip()) for line in out) <= 100, out
    agents_shown = {line.split()[2] for line in out[2:]}
    assert agents_shown == {"best", "expert"}


def test_every_query_is_honest_over_runs_without_samples_or_without_exact_rows(tmp_path):
    """A figure with no data behind it is NULL, never a certain 0 or 1: over an exact-only
    run (``--episodes 0``) the sampled columns are NULL, and over a run with sampled episodes
    but no exact rows (``random``) the exact query has no row of it; every shipped query
    runs over both."""
    import racelog

    racelog.evaluate(["expert"], map="barto-small", episodes=0, settings="NS-ZV-D,NS-ZV-N",
                     root=tmp_path, name="exact", progress=False)  # fmt: skip
    racelog.evaluate(["random"], map="barto-small", episodes=20, settings="NS-ZV-N",
                     root=tmp_path, name="sampled", progress=False)  # fmt: skip
    cols, rows = run_query("exact_success", tmp_path)
    got = {(r[0], r[1], r[2]): dict(zip(cols, r, strict=True)) for r in rows}
    assert set(got) == {("exact", "expert", "NS-ZV-D"), ("exact", "expert", "NS-ZV-N")}
    for row in got.values():
        assert 0.0 < row["p_goal"] <= 1.0
        sampled = ("episodes", "sampled_goal_rate", "sampled_lo99", "sampled_hi99")
        assert [row[c] for c in sampled] == [None] * 4
    heads = {m["run_id"]: m["headline"] for m in racelog.runs(tmp_path)}
    assert heads["exact"]["goal_rate"] is None and 0 < heads["exact"]["p_goal"] <= 1
    assert heads["sampled"]["p_goal"] is None and heads["sampled"]["goal_rate"] is not None
    for name in available():
        for run in ("exact", "sampled"):
            if name == "sweep":
                continue  # over a sweep's runs only; its own tests
            cols, rows = run_query(name, tmp_path, [run])
            if run == "exact" and name not in ("exact_success", "exact_start_cells"):
                # no episodes: nothing sampled to show, not rows of zeros or ones
                assert all(
                    v is None
                    for r in rows
                    for c, v in zip(cols, r, strict=True)
                    if c.endswith(("_rate", "_lo", "_hi", "lo99", "hi99"))
                ), name


def test_racelog_sql_opens_duckdbs_shell_with_the_views(recorded, tmp_path, cli):
    """Plain DuckDB SQL over a root from an installed racelog: `racelog sql` (the duckdb
    command of racelog[cli], installed by the README's test command) with the views
    loaded; `--views` names the shipped views.sql; without the shell, one line."""
    root = recorded[0]
    views = Path(cli("sql", "--views").stdout.strip())
    assert views.is_file() and "CREATE OR REPLACE VIEW episodes" in views.read_text()
    sql = "SELECT count(*) AS n FROM episodes WHERE outcome = 'goal';"
    p = cli("sql", "--root", root, input=sql)
    assert p.returncode == 0, p.stderr
    (want,) = run_query("SELECT count(*) FROM episodes WHERE outcome = 'goal'", root)[1][0]
    assert f" {want} " in p.stdout
    env = dict(os.environ, PATH=str(tmp_path))  # a PATH with no duckdb on it
    p = cli("sql", "--root", root, env=env)
    assert p.returncode == 2 and "pip install 'racelog[cli]'" in p.stderr, p.stderr
    assert len(p.stderr.strip().splitlines()) == 1


def test_query_views_lists_the_views_and_their_columns(recorded, cli):
    from racelog.store.schema import TABLES

    p = cli("query", "views", "--root", recorded[0], "--format", "json")
    assert p.returncode == 0, p.stderr
    rows = {r["view"]: r["columns"] for r in json.loads(p.stdout)}
    assert list(rows) == ["runs", "episodes", "steps", "metrics", "exact"]
    for table, fields in TABLES.items():
        assert rows[table] == ", ".join(f.name for f in fields)
        cols, _ = run_query(f"SELECT * FROM {table} LIMIT 0", recorded[0])
        assert cols == [f.name for f in fields]  # what the view really has


def test_an_evaluation_that_would_record_nothing_is_one_line(tmp_path, cli):
    import racelog

    for args, words in (
        (["--agent", "random"], "random is not deterministic"),
        (["--agent", "expert", "--set", "exact=false"], "eval.episodes must be positive"),
    ):
        p = cli("eval", *args, "--episodes", "0", "--map", "barto-small", "--root", tmp_path)
        assert p.returncode == 2 and words in p.stderr and p.stderr.count("\n") == 1, p.stderr
    assert not list(tmp_path.glob("eval-*")), "a run was written"
    with pytest.raises(RacelogError, match="tags are a mapping of key to value"):
        racelog.tag("anything", "team=a", root=tmp_path)

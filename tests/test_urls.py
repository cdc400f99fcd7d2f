"""A recordings root given as a URL (store.urls): the query side reads it through
pyarrow's filesystems, here the local one behind file://, with the same rows as the path."""

import os

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from racelog.agents.evaluation import EvalConfig, evaluate
from racelog.agents.policy import builtin_agent
from racelog.errors import RacelogError
from racelog.model.track import load_map
from racelog.store.queries import run_query
from racelog.store.recorder import Recorder

QUERIES = (
    "success_rate",
    "compare",
    "SELECT run_id, agent, setting, count(*), sum(reward), max(step) FROM steps GROUP BY ALL "
    "ORDER BY ALL",
    "SELECT run_id, status, kind, seed, config.agent FROM runs ORDER BY run_id",
    "SELECT run_id, outcome, count(*), sum(discounted_return) FROM episodes GROUP BY ALL "
    "ORDER BY ALL",
)


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    """Two finished runs: one compacted, one left as its parts."""
    root = tmp_path_factory.mktemp("urlroot")
    track = load_map("barto-small")
    for i, (agent, compact) in enumerate((("expert", True), ("random", False))):
        cfg = EvalConfig(settings=("NS-ZV-N", "RS-RV-D"), episodes=30, seed=i)
        with Recorder(root, "eval", {"agent": agent}, i, track, name=f"u{i}", compact=compact,
                      max_rows=500) as rec:  # fmt: skip
            evaluate(track, [builtin_agent(agent, track, 5, 0.1, i)], cfg, rec)
    parts = sorted((root / "u1" / "steps").glob("part-*.parquet"))
    assert len(parts) >= 2
    # a compaction cut between its rename and the removals: a file covering two parts,
    # and the parts, which the covering rule hides
    both = pa.concat_tables([pq.read_table(p) for p in parts[:2]])
    pq.write_table(both, parts[0].with_name("part-000000-000001.parquet"))
    return root


@pytest.mark.parametrize("sql", QUERIES)
def test_a_file_url_gives_the_rows_of_the_path(root, sql):
    by_path = run_query(sql, root)
    assert by_path[1] and run_query(sql, f"file://{root}") == by_path
    assert run_query(sql, f"file://{root}", ["u1"]) == run_query(sql, root, ["u1"])


def test_a_url_root_reaches_no_other_file(root):
    with pytest.raises(RacelogError, match="file system operations are disabled"):
        run_query("SELECT * FROM read_csv('/etc/hostname')", f"file://{root}")


@pytest.mark.parametrize(
    ("url", "runs", "message"),
    [
        ("file:///nonexistent/racelog", None, "no recordings root 'file:///nonexistent/racelog'"),
        ("nope://bucket/root", None, "cannot open the recordings root nope://bucket/root"),
        ("ROOT", ["u9"], "no run 'u9' under file://"),
        ("ROOT", ["../u0"], "invalid run id '../u0'"),
    ],
)
def test_bad_url_roots_are_one_line(root, url, runs, message, cli):
    url = url.replace("ROOT", f"file://{root}")
    p = cli("query", "success_rate", "--root", url, *[a for r in runs or [] for a in ("--run", r)])
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and message in p.stderr, p.stderr


def test_commands_that_write_refuse_a_url_root_up_front(tmp_path, cli):
    url = f"file://{tmp_path}/rec"
    for args in (["eval", "--agent", "random", "--map", "barto-small", "--episodes", "2"],
                 ["record", "dqn", "--map", "barto-small", "--episodes", "5"],
                 ["runs"], ["compact"]):  # fmt: skip
        p = cli(*args, "--root", url, cwd=tmp_path)
        assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr
        (line,) = p.stderr.strip().splitlines()
        assert f"--root {url}: racelog {args[0]} needs a folder on this machine" in line
    assert list(tmp_path.iterdir()) == []  # no literal ./file:/... tree, no root


def test_a_store_that_never_answers_ends_in_one_line(tmp_path, cli):
    p = cli(
        "query",
        "success_rate",
        "--root",
        "gs://racelog-no-such-bucket/rec",
        env=os.environ | {"RACELOG_URL_SECONDS": "3"},
        timeout=600,
    )  # a hang guard
    assert p.returncode == 2 and "Traceback" not in p.stderr
    (line,) = p.stderr.strip().splitlines()
    assert "gs://racelog-no-such-bucket/rec" in line  # no answer within 3 s, or an error

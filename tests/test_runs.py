"""Finding runs: filters, sorting, tags, show, diff and rm, as a user types them."""

import json
import os

import pytest

import racelog


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    for name, seed, tags in (("e1", 1, {"try": "1"}), ("e2", 2, {"try": "2"})):
        racelog.evaluate(
            ["expert", "random"],
            map="barto-small",
            episodes=40,
            settings="NS-ZV-N",
            seed=seed,
            root=root,
            name=name,
            tags=tags,
            progress=False,
        )
    return root


def _ids(stdout: str) -> list[str]:
    return [line.split()[0] for line in stdout.splitlines()[1:] if not line.startswith("corrupt")]


def test_runs_filter_sort_and_show_tags_and_headline(root, cli):
    p = cli("runs", "--root", root)
    assert p.returncode == 0 and _ids(p.stdout) == ["e1", "e2"]
    assert "try=1" in p.stdout and "goal" in p.stdout.splitlines()[0]
    assert _ids(cli("runs", "--root", root, "--tag", "try=2").stdout) == ["e2"]
    assert _ids(cli("runs", "--root", root, "--kind", "dqn").stdout) == []
    for args, message in (
        (["--sweep", "nope"], "no sweep 'nope' under"),
        (["--study", "nope"], "no study 'nope' under"),
        (["--kind", "dqm"], "argument --kind: invalid choice: 'dqm'"),
        (["--status", "done"], "argument --status: invalid choice: 'done'"),
        (["--limit", "-1"], "argument --limit: a positive integer, got -1"),
        (["--tag", ""], "argument --tag: an empty value"),
    ):
        bad = cli("runs", "--root", root, *args)
        assert bad.returncode == 2 and message in bad.stderr, bad.stderr
        assert len(bad.stderr.strip().splitlines()) == 1
    missing = cli("runs", "--root", root / "missing")
    assert missing.returncode == 2 and "no recordings root" in missing.stderr
    assert _ids(cli("runs", "--root", root, "--sort", "run_id", "--limit", "1").stdout) == ["e1"]
    assert _ids(cli("runs", "--root", root, "--since", "2999-01-01").stdout) == []
    by_goal = [m["run_id"] for m in racelog.runs(root, sort="goal")]
    goals = [m["headline"]["goal_rate"] for m in racelog.runs(root, sort="goal")]
    assert goals == sorted(goals, reverse=True) and set(by_goal) == {"e1", "e2"}
    expert = racelog.open_run("e1", root=root).sql(
        "SELECT avg(CASE WHEN outcome = 'goal' THEN 1.0 ELSE 0.0 END) AS g FROM episodes "
        "WHERE agent = 'expert'"
    )
    exact = racelog.open_run("e1", root=root).sql(
        "SELECT avg(p_goal) AS p FROM exact WHERE agent = 'expert'"
    )
    headline = racelog.open_run("e1", root=root).manifest["headline"]
    assert headline == {
        "agent": "expert",
        "goal_rate": expert.column("g")[0].as_py(),
        "p_goal": pytest.approx(exact.column("p")[0].as_py(), rel=1e-12),
    }
    row = p.stdout.splitlines()[1].split()
    assert p.stdout.split()[5:7] == ["sampled_goal", "exact_goal"]
    assert row[5:7] == [f"{headline['goal_rate']:.4f}", f"{headline['p_goal']:.4f}"]
    bad = cli("runs", "--root", root, "--sort", "colour")
    assert bad.returncode == 2 and "unknown sort key 'colour'" in bad.stderr


def test_show_and_diff(root, cli):
    p = cli("show", "e1", "--root", root)
    assert p.returncode == 0 and "run e1: eval, finished, seed 1" in p.stdout
    assert "episodes = 40" in p.stdout and "expert  NS-ZV-N" in p.stdout
    d = cli("diff", "e1", "e2", "--root", root)
    assert d.returncode == 0
    assert any(line.split()[:3] == ["seed", "1", "2"] for line in d.stdout.splitlines())
    assert any(line.split()[:2] == ["expert", "NS-ZV-N"] for line in d.stdout.splitlines())
    missing = cli("show", "nope", "--root", root)
    assert missing.returncode == 2 and "no run 'nope'" in missing.stderr


def test_tag_and_rm(tmp_path, root, cli):
    import shutil

    mine = tmp_path / "mine"
    shutil.copytree(root, mine)
    assert cli("tag", "e1", "team=a", "--root", mine).returncode == 0
    assert json.loads((mine / "e1" / "run.json").read_text())["tags"] == {"try": "1", "team": "a"}
    bad = cli("tag", "e1", "no-equals", "--root", mine)
    assert bad.returncode == 2 and "a tag is KEY=VALUE" in bad.stderr
    p = cli("rm", "e2", "--root", mine)
    assert p.returncode == 0 and "moved run e2 to" in p.stdout
    assert _ids(cli("runs", "--root", mine).stdout) == ["e1"]
    assert list((mine / "trash").glob("e2.*/run.json"))
    assert cli("rm", "e1", "--purge", "--root", mine).returncode == 0
    assert not (mine / "e1").exists()
    (mine / "live").mkdir()  # a run whose process is alive is left alone
    manifest = json.loads((root / "e1" / "run.json").read_text())
    manifest |= {"run_id": "live", "status": "running", "pid": __import__("os").getpid()}
    (mine / "live" / "run.json").write_text(json.dumps(manifest))
    p = cli("rm", "live", "--root", mine)
    assert p.returncode == 2 and "is running" in p.stderr and (mine / "live").exists()


def test_a_run_or_study_cut_while_being_created_leaves_nothing_in_the_way(tmp_path, monkeypatch):
    """A kill while a run's (or a study's) folder is being made: no folder under its name,
    nothing listed; the same name works next time. A folder left by such a cut without
    a manifest is named in one line."""
    from mcap.reader import make_reader

    from racelog.errors import RacelogError
    from racelog.model.track import load_map
    from racelog.store import recorder, studies
    from racelog.store.recorder import Recorder
    from racelog.store.runs import list_runs
    from racelog.store.studies import Study

    def cut(*args, **kwargs):
        raise KeyboardInterrupt  # where a kill would land

    track = load_map("barto-small")
    with monkeypatch.context() as m:
        m.setattr(recorder, "write_parquet", cut)
        with pytest.raises(KeyboardInterrupt):
            Recorder(tmp_path, "eval", {}, 1, track, name="r")
    assert not (tmp_path / "r").exists() and list_runs(tmp_path) == []
    with Recorder(tmp_path, "eval", {}, 1, track, name="r"):
        pass
    assert [r["run_id"] for r in list_runs(tmp_path)] == ["r"]
    # cut once the run has appeared, before its writer process took over: listed (as
    # running while this process lives), with a complete run.mcap holding no message
    with monkeypatch.context() as m:
        m.setattr(recorder, "take_writer", cut)
        with pytest.raises(KeyboardInterrupt):
            Recorder(tmp_path, "eval", {}, 1, track, name="early")
    (early,) = [r for r in list_runs(tmp_path) if r["run_id"] == "early"]
    assert early["status"] == "running" and early["pid"] == os.getpid()
    with open(tmp_path / "early" / "run.mcap", "rb") as fh:
        reader = make_reader(fh)
        assert reader.get_summary() is not None and list(reader.iter_messages()) == []

    with monkeypatch.context() as m:
        m.setattr(studies, "write_atomic", cut)
        with pytest.raises(KeyboardInterrupt):
            Study.create(tmp_path, {}, 1, [], name="s")
    assert not (tmp_path / "studies" / "s").exists()
    assert Study.create(tmp_path, {}, 1, [], name="s").file.is_file()
    (tmp_path / "studies" / "old" / "logs").mkdir(parents=True)
    with pytest.raises(RacelogError, match="holds no study.json"):
        Study.create(tmp_path, {}, 1, [], name="old")


def test_a_later_run_removes_what_a_kill_left_under_a_temporary_name(tmp_path):
    """A hidden folder or file of temp_twin's whose process is gone and that is old
    enough goes when the next run is created in its folder (studies and data sets do the
    same in theirs); a young one, one of a live process and any other hidden file stay;
    reading (`runs`) removes nothing."""
    import subprocess
    import sys

    from racelog.model.track import load_map
    from racelog.store.recorder import Recorder
    from racelog.store.runs import LEFTOVER_AGE, list_runs

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True).stdout.strip()  # fmt: skip
    old = __import__("time").time() - LEFTOVER_AGE - 60
    names = {
        "dead-old": f".r1.{dead}-0a1b2c.tmp",
        "dead-young": f".r2.{dead}-0a1b2d.tmp",
        "live-old": f".r3.{__import__('os').getpid()}-0a1b2e.tmp",
        "other": ".keep.me",
        "dead-old-file": f".d.parquet.{dead}-0a1b2f.tmp",
    }
    for what, name in names.items():
        path = tmp_path / name
        if what.endswith("file") or what == "other":
            path.write_text("x")
        else:
            (path / "steps").mkdir(parents=True)
        if what != "dead-young":
            __import__("os").utime(path, (old, old))
    list_runs(tmp_path)
    assert all((tmp_path / n).exists() for n in names.values())  # a read writes nothing
    with Recorder(tmp_path, "eval", {}, 1, load_map("barto-small"), name="r"):
        pass
    left = {what for what, name in names.items() if (tmp_path / name).exists()}
    assert left == {"dead-young", "live-old", "other"}


def test_a_run_folder_copied_by_hand_is_named_and_never_counted_twice(tmp_path, cli):
    import shutil

    root = tmp_path / "R"
    p = cli("eval", "--map", "barto-small", "--agent", "random", "--episodes", "4",
            "--settings", "NS-ZV-D", "--root", root, "--name", "a")  # fmt: skip
    assert p.returncode == 0, p.stderr
    shutil.copytree(root / "a", root / "a-copy")
    runs = cli("runs", "--root", root)
    assert "run folder a-copy holds run 'a' (a copy of it?)" in runs.stdout
    q = cli("query", "SELECT run_id, count(*) AS n FROM episodes GROUP BY 1", "--root", root,
            "--format", "csv")  # fmt: skip
    assert q.returncode == 0 and q.stdout.split() == ["run_id,n", "a,4"]
    assert "run folder a-copy holds run 'a'" in q.stderr

"""`racelog sweep`: grid x seeds as recorded runs, the table from SQL, resume, both backends."""

import json
import os
import subprocess
import sys

import pytest

import racelog
from racelog.experiment.sweep import parse_grid, parse_seeds
from racelog.store.queries import run_query

GRID = ["--grid", "learning_rate=5e-4,1e-3", "--seeds", "0-1", "--episodes", "300"]
SMALL = ["--eval-episodes", "100", "--map", "barto-small", "--metric", "RS-ZV-N", "--jobs", "2"]


def test_grid_and_seed_parsing():
    assert parse_grid(["a=1,2", "b=x"]) == {"a": ["1", "2"], "b": ["x"]}
    assert parse_seeds("0-2,5") == [0, 1, 2, 5] and parse_seeds("3") == [3]
    for bad in ("0-", "a", "1,1"):
        with pytest.raises(racelog.errors.RacelogError):
            parse_seeds(bad)


@pytest.mark.slow
def test_a_sweep_records_every_trial_and_tabulates_them(tmp_path, cli):
    p = cli("sweep", "dqn", *GRID, *SMALL, "--root", tmp_path, "--name", "sw")
    assert p.returncode == 0, p.stderr
    runs = racelog.runs(tmp_path, tags={"sweep": "sw"})
    assert len(runs) == 4 and {r["seed"] for r in runs} == {0, 1}
    listed = cli("runs", "--root", tmp_path, "--sweep", "sw").stdout.splitlines()[1:]
    assert sorted(line.split()[0] for line in listed) == sorted(r["run_id"] for r in runs)
    rates = {}
    for r in runs:
        got = racelog.open_run(r["run_id"], root=tmp_path)
        assert got.config["dqn"]["learning_rate"] in (5e-4, 1e-3)
        assert got.manifest["config_sources"]["dqn.learning_rate"] == "flag"
        row = [x for x in got.sql("success_rate").to_pylist() if x["agent"].endswith(":best")]
        rates.setdefault(r["tags"]["params"], []).append(row[0]["goal_rate"])
    out = json.loads(
        cli("query", "sweep", "--sweep", "sw", "--root", tmp_path, "--format", "json").stdout
    )
    assert {r["params"] for r in out} == set(rates) and all(r["seeds"] == 2 for r in out)
    assert {r["metric"] for r in out} == {"goal rate in RS-ZV-N"}  # the table names it
    for r in out:
        assert r["mean"] == pytest.approx(sum(rates[r["params"]]) / 2)
        assert r["lo"] <= r["mean"] <= r["hi"]
    manifest = tmp_path / "sweeps" / "sw" / "sweep.json"
    assert json.loads(manifest.read_text())["status"] == "finished"
    before = {r["run_id"]: (tmp_path / r["run_id"] / "run.json").stat().st_mtime_ns for r in runs}
    again = cli("sweep", "--resume", "sw", "--root", tmp_path)
    assert again.returncode == 0, again.stderr
    after = {r: (tmp_path / r / "run.json").stat().st_mtime_ns for r in before}
    assert after == before  # a finished sweep resumes with nothing to run


@pytest.mark.parametrize(
    "args, message",
    [
        (["--grid", "nope=1,2"], "unknown config key 'nope'"),
        (["--grid", "batch_size=big"], "dqn.batch_size takes an integer, got 'big'"),
        (["--grid", "batch_size"], "--grid takes KEY=V1,V2"),
        (["--grid", "tau=1", "--seeds", "x"], "seeds are like 0-4"),
        (["--grid", "tau=1", "--metric", "RS-N"], "the metric is an evaluation setting"),
        (["--grid", "tau=1", "--mode", "XX-N"], "unknown setting 'XX-N'"),
        (["--grid", "tau=1", "--mode", "RS-RV-N"], "unknown mode 'RS-RV-N'"),
        (["--resume", "nothing"], "no sweep 'nothing'"),
        (["--grid", "tau=1", "--name", "x" * 75], "is 75 characters: at most 56"),
    ],
)
def test_bad_sweeps_are_one_line(tmp_path, args, message, cli):
    p = cli("sweep", *args, "--root", tmp_path)
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and message in p.stderr, p.stderr
    assert not (tmp_path / "sweeps").exists() or not any((tmp_path / "sweeps").iterdir())


BOTH_BACKENDS = """
import hashlib, json, sys
from pathlib import Path
import racelog
out = {}
for backend in ("local", "ray"):
    root = Path(sys.argv[1]) / backend
    result = racelog.sweep(
        "dqn", grid={"batch_size": [128, 256]}, seeds="0", episodes=200, eval_episodes=50,
        metric="RS-ZV-N", map="barto-small", root=root, name="s", jobs=2, backend=backend,
    )
    agents = {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
              for p in root.glob("s-*/agents/*.pt")}
    out[backend] = {"table": [list(r) for r in result.table[1]], "agents": agents}
print(json.dumps(out))
"""


@pytest.mark.slow
def test_ray_backend_gives_the_same_sweep(tmp_path):
    pytest.importorskip("ray")  # installed by the README's test command (racelog[ray])
    # a process of its own: Ray does not start a second time in a process that ran it
    env = dict(os.environ, HOME=str(tmp_path))  # ray writes its temporary files there
    p = subprocess.run(
        [sys.executable, "-c", BOTH_BACKENDS, str(tmp_path)],
        capture_output=True,
        text=True,
        env=env,
        timeout=1800,  # a guard against a hang: Ray starts slowly on a loaded machine
    )
    assert p.returncode == 0, p.stderr[-3000:]
    out = json.loads(p.stdout.strip().splitlines()[-1])
    assert out["local"]["table"] == out["ray"]["table"] and len(out["local"]["table"]) == 2
    assert out["local"]["agents"] == out["ray"]["agents"] and len(out["local"]["agents"]) == 4
    assert run_query("sweep", tmp_path / "ray")[1] == [tuple(r) for r in out["ray"]["table"]]
    # the ray trials ran under Ray Tune: its experiment state and each trial's reported
    # metric (the trial's goal rate) are in the sweep's folder
    tune = tmp_path / "ray" / "sweeps" / "s" / "tune"
    assert list(tune.glob("experiment_state-*.json"))
    reported = [json.loads(f.read_text().splitlines()[-1]) for f in tune.glob("*/result.json")]
    assert len(reported) == 2 and all(r["exit_code"] == 0 for r in reported)
    rates = sorted(r["RS-ZV-N"] for r in reported)
    per_seed = run_query(
        "SELECT avg(CASE WHEN outcome = 'goal' THEN 1.0 ELSE 0.0 END) FROM episodes "
        "WHERE phase = 'eval' AND agent = run_id || ':best' GROUP BY run_id",
        tmp_path / "ray",
    )[1]
    assert rates == pytest.approx(sorted(r[0] for r in per_seed))


@pytest.mark.slow
@pytest.mark.parametrize("listening", [False, True], ids=["closed-port", "silent-listener"])
def test_a_ray_address_that_does_not_answer_ends_in_one_line_and_marks_the_sweep(
    tmp_path, cli, listening
):
    """Nothing listens, or something listens that is not Ray (Ray itself retries for
    minutes, or gives up at once with an authentication error, depending on timing): one
    line, exit 2, the sweep failed and none of its trials running."""
    import socket

    pytest.importorskip("ray")
    from conftest import free_port

    server = socket.socket()
    if listening:
        server.bind(("127.0.0.1", 0))
        server.listen()
        port = server.getsockname()[1]
    else:
        port = free_port()
    try:
        p = cli(
            "sweep", "dqn", "--grid", "learning_rate=1e-3", "--episodes", "50",
            "--map", "barto-small", "--backend", "ray", "--ray-address", f"127.0.0.1:{port}",
            "--root", tmp_path, "--name", "sw", home=tmp_path,
            # not 15 s: it never answers (past Ray's own 5 s, whose message comes first)
            env=dict(os.environ, RACELOG_RAY_CONNECT_SECONDS="7"),
        )  # fmt: skip
    finally:
        server.close()
    assert p.returncode == 2
    last = p.stderr.strip().splitlines()[-1]
    assert last.startswith("racelog: error: ") and f"Ray at 127.0.0.1:{port}" in last, p.stderr
    if listening:
        assert "did not answer within 7 s" in last or "cannot join Ray" in last, last
    else:
        assert "cannot reach Ray" in last, last
    assert len(last) < 300, last
    manifest = json.loads((tmp_path / "sweeps" / "sw" / "sweep.json").read_text())
    assert manifest["status"] == "failed"
    assert {j["status"] for j in manifest["jobs"].values()} == {"pending"}


def test_a_malformed_ray_address_is_refused_before_any_folder(tmp_path, cli):
    p = cli("sweep", "dqn", "--grid", "learning_rate=1e-3", "--backend", "ray",
            "--ray-address", "nonsense", "--root", tmp_path)  # fmt: skip
    assert p.returncode == 2 and "--ray-address is HOST:PORT" in p.stderr
    assert not any(tmp_path.iterdir())

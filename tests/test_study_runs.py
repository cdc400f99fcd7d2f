"""`racelog study` end to end beyond one smoke study: resuming, signals, Ray, several seeds and
methods beyond the paper, each on the real pipeline at smoke scale."""

import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import episode_table, goal_rates, interruptible, run_cli, wait_for

import racelog
import racelog.views.report
from racelog.cli import main
from racelog.experiment.study import METHODS, SCALES, Job, command_line, run_jobs
from racelog.model.settings import EVAL_SETTINGS
from racelog.signals import kill_group, live_in_group
from racelog.store.studies import Study

SMOKE = SCALES["smoke"]


def _unfinished(root: Path, run_id: str | None) -> bool:
    """A run that has started recording and not finished."""
    path = root / run_id / "run.json" if run_id else None
    return bool(path and path.is_file()) and json.loads(path.read_text())["status"] != "finished"


def test_resume_after_sigkill_reruns_only_what_is_missing(tmp_path):
    cmd = [sys.executable, "-m", "racelog", "study", "--scale", "smoke", "--map"]
    cmd += ["barto-small", "--root", str(tmp_path), "--name", "k", "--jobs", "2"]
    proc = subprocess.Popen(
        cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True
    )
    manifest = tmp_path / "studies" / "k" / "study.json"
    deadline = time.time() + 600  # a guard against a hang on a loaded machine
    finished = []
    while time.time() < deadline:
        if manifest.is_file():
            try:
                jobs = json.loads(manifest.read_text())["jobs"]
            except json.JSONDecodeError:
                continue
            finished = [n for n, j in jobs.items() if j.get("status") == "finished"]
            midway = [
                j
                for j in jobs.values()
                if j.get("status") == "running" and _unfinished(tmp_path, j.get("run_id"))
            ]
            if len(finished) >= 3 and midway:  # some jobs done, one run half recorded
                break
        time.sleep(0.05)
    assert kill_group(proc.pid) == set()  # a killed run's pid counts as writing until gone
    proc.wait()
    assert 3 <= len(finished) < 36, "kill came too late to test a resume"
    before = json.loads(manifest.read_text())
    kept = {
        n: (tmp_path / j["run_id"] / "run.json").stat().st_mtime_ns
        for n, j in before["jobs"].items()
        if j.get("status") == "finished" and j.get("run_id")
    }
    # a job still "running" in the study's manifest may have finished its run just before
    # the kill: only runs not finished on disk count as cut
    cut = [
        j["run_id"]
        for j in before["jobs"].values()
        if j.get("status") == "running" and _unfinished(tmp_path, j.get("run_id"))
    ]
    assert cut
    assert main(["study", "--resume", "k", "--root", str(tmp_path), "--jobs", "2"]) == 0
    after = Study.load(tmp_path, "k").manifest
    assert after["status"] == "finished" and len(after["resumed_at"]) == 1
    assert all(j["status"] == "finished" for j in after["jobs"].values())
    for n, mtime in kept.items():  # finished runs were not run again
        assert (tmp_path / after["jobs"][n]["run_id"] / "run.json").stat().st_mtime_ns == mtime
    # runs the kill cut short were kept aside, not deleted, and recorded again
    stale = tmp_path / "studies" / "k" / "stale"
    for run_id in cut:
        assert (stale / f"{run_id}.0" / "run.json").is_file()
        assert json.loads((tmp_path / run_id / "run.json").read_text())["status"] == "finished"


@pytest.mark.parametrize(
    "argv, words",
    [
        (["study", "--scale", "huge"], "unknown scale 'huge'"),
        (["study", "--map", "nowhere"], "nowhere"),
        (["study", "--resume", "nope"], "no study 'nope'"),
        (["report", "nope", "--out", "x"], "no study 'nope'"),
        (["study", "--skip", "dqn-XX"], "no training job 'dqn-XX' in this study"),
        (["study", "--skip", "dataset-RS-RV"], "needs dataset-RS-RV; skip both or neither"),
        (["study", "--skip", "dqn-NS-D,"], "an empty job name"),
        (["study", "--resume", "x", "--skip", "dqn-NS-D"], "a resumed one keeps its jobs"),
        (["study", "--method", "ppo=sb3:PPO", "--method", "ppo=sb3:A2C"], "ppo is given twice"),
    ],
)
def test_bad_study_input_is_one_line(tmp_path, capsys, argv, words):
    assert main([*argv, "--root", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and words in err[0]
    assert not (tmp_path / "studies").exists() or not any((tmp_path / "studies").iterdir())


def test_report_of_an_unfinished_study_says_so(tmp_path, capsys):
    study = Study.create(tmp_path, {"map": "barto-big", "scale": "smoke", "seed": 0}, 0, [], "u")
    study.finish("interrupted")
    assert main(["report", "u", "--root", str(tmp_path), "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert "is interrupted, not finished" in err and "--resume u" in err


def _two_jobs(root: Path) -> list[Job]:
    data = str(root / "datasets" / "d.parquet")
    common = {"map": "barto-small", "seed": 3, "root": str(root)}
    make = {"recipe": "RS-RV", "size": 800, "out": data, **common}
    lda = {"learner": "lda", "dataset": data, "eval_episodes": 0, "name": "lda", **common}
    return [
        Job("dataset", "make_dataset", make, output=data),
        Job("lda", "record_imitation", lda | {"progress": False}, run_id="lda", needs=["dataset"]),
    ]


def test_a_jobs_command_line_is_the_same_call(tmp_path):
    """The command line a study keeps for each job parses back to the job's call."""
    from racelog.cli import build_parser

    parser = build_parser()
    for job in _two_jobs(tmp_path):
        args = parser.parse_args(job.argv)
        for key, value in job.kwargs.items():
            if key != "progress":
                assert getattr(args, key) == value, (job.name, key)
    assert command_line("evaluate", {"agents": ["a=x:best", "expert"], "episodes": 5}) == [
        "eval",
        "--agent",
        "a=x:best",
        "--agent",
        "expert",
        "--episodes",
        "5",
    ]


def test_ray_backend_runs_the_same_jobs_as_local(tmp_path, monkeypatch):
    ray = pytest.importorskip("ray")  # installed by the README's test command (racelog[ray])
    from racelog.experiment.study import LocalBackend, RayBackend

    monkeypatch.setenv("HOME", str(tmp_path))  # ray writes its temporary files there
    # a stale record of a cluster that is gone: without --ray-address racelog starts its
    # own Ray instead of joining it (a short folder: Ray's sockets live there)
    ray_tmp = Path(tempfile.mkdtemp(prefix="rt", dir="/tmp"))
    monkeypatch.setenv("RAY_TMPDIR", str(ray_tmp))
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    (ray_tmp / "ray").mkdir()
    (ray_tmp / "ray" / "ray_current_cluster").write_text("127.0.0.1:1")
    results = {}
    for name in ("local", "ray"):
        root = tmp_path / name
        study = Study.create(root, {"map": "barto-small", "scale": "smoke", "seed": 3}, 3, [], name)
        backend = LocalBackend(2) if name == "local" else RayBackend(2, None)
        try:
            assert run_jobs(study, _two_jobs(root), backend) == []
            if name == "ray":  # a second backend joins the running Ray instance, leaves it up
                guest = RayBackend(None, None)
                assert backend.owns_ray and not guest.owns_ray
                guest.close()
                assert ray.is_initialized()
        finally:
            backend.close()
        assert all(j["status"] == "finished" for j in study.manifest["jobs"].values())
        with np.load(root / "lda" / "agents" / "final.npz") as z:
            results[name] = {k: z[k] for k in z.files}
    assert not ray.is_initialized()
    for k, v in results["local"].items():
        np.testing.assert_array_equal(v, results["ray"][k])


def test_resume_continues_a_cut_dqn_job_from_its_checkpoint(tmp_path):
    """A study's DQN job killed after a checkpoint is continued from it, not run again."""
    from racelog.experiment.study import LocalBackend

    kwargs = {
        "map": "barto-small", "mode": "RS-N", "episodes": 3000, "eval_episodes": 0,
        "root": str(tmp_path), "name": "d", "config": {"checkpoint_every": 500},
        "progress": False,
    }  # fmt: skip
    job = Job("dqn-RS-N", "record_dqn", kwargs, run_id="d")
    proc = subprocess.Popen([sys.executable, "-m", "racelog", *job.argv], stderr=subprocess.DEVNULL)
    wait_for(lambda: list((tmp_path / "d" / "checkpoints").glob("ckpt-00000[1-9]*.npz")), proc)
    proc.kill()
    proc.wait()
    study = Study.create(tmp_path, {"map": "barto-small", "scale": "smoke", "seed": 0}, 0, [], "s")
    backend = LocalBackend(1)
    try:
        assert run_jobs(study, [job], backend) == []
    finally:
        backend.close()
    entry = study.manifest["jobs"]["dqn-RS-N"]
    assert entry["status"] == "finished" and entry["resumed"] == 1
    run = json.loads((tmp_path / "d" / "run.json").read_text())
    assert run["status"] == "finished" and len(run["resumed"]) == 1
    assert run["training"]["episodes"] == 3000
    assert not (study.dir / "stale").exists()  # kept in place, not set aside
    log = study.log_path("dqn-RS-N").read_text()
    assert "racelog record dqn --resume d --root" in log and "resumed run d" in log


def _descendants(pid: int) -> set[int]:
    """Pids of a process's children and their children (from /proc)."""
    parents = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        parents.setdefault(int(fields[1]), []).append(int(stat.parent.name))
    out, todo = set(), [pid]
    while todo:
        for child in parents.get(todo.pop(), []):
            if child not in out:
                out.add(child)
                todo.append(child)
    return out


def _alive(pids: set[int]) -> set[int]:
    from racelog.store.runs import pid_alive

    return {p for p in pids if pid_alive(p)}


def _start_study(root: Path, name: str) -> tuple[subprocess.Popen, Path]:
    """A smoke study in the background, returned once a job is recording a run."""
    cmd = [sys.executable, "-m", "racelog", "study", "--scale", "smoke", "--map"]
    cmd += ["barto-small", "--root", str(root), "--name", name, "--jobs", "2"]
    root.mkdir(parents=True, exist_ok=True)
    proc = subprocess.Popen(
        cmd,
        stdout=subprocess.DEVNULL,
        stderr=open(root / f"{name}.stderr", "w"),  # noqa: SIM115 - the child holds it
        start_new_session=True,
        preexec_fn=interruptible,  # a shell that started the tests in the background ignores SIGINT
    )
    manifest = root / "studies" / name / "study.json"
    deadline = time.time() + 600  # a guard against a hang on a loaded machine
    while time.time() < deadline:
        try:
            jobs = json.loads(manifest.read_text())["jobs"]
        except (OSError, json.JSONDecodeError):
            jobs = {}
        running = [
            j
            for j in jobs.values()
            if j.get("status") == "running" and _unfinished(root, j.get("run_id"))
        ]
        if running and (root / running[0]["run_id"] / "run.json").is_file():
            return proc, manifest
        time.sleep(0.05)
    kill_group(proc.pid)
    raise AssertionError("no job started recording within 90 s")


def _runs_still_running(root: Path) -> list[str]:
    from racelog.store.runs import list_runs

    return [r["run_id"] for r in list_runs(root) if r["status"] == "running"]


def test_a_study_killed_with_sigkill_leaves_no_process_and_no_run_running(tmp_path):
    """Its workers die with it (closing their runs as interrupted), their writers finish;
    while it ran, a second process could not resume it."""
    proc, _ = _start_study(tmp_path, "k")
    second = run_cli("study", "--resume", "k", "--root", tmp_path)
    assert second.returncode == 2 and "is still running (pid" in second.stderr
    family = _descendants(proc.pid)
    assert family
    os.kill(proc.pid, signal.SIGKILL)  # the study process only, not its group
    proc.wait()
    wait_for(lambda: not _alive(family), every=0.1)
    assert _runs_still_running(tmp_path) == []
    assert live_in_group(proc.pid) == set()  # nothing left of the study's process group


@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_sigint_or_sigterm_to_the_study_stops_it_and_its_workers(tmp_path, sig, code):
    proc, manifest = _start_study(tmp_path, "s")
    family = _descendants(proc.pid)
    proc.send_signal(sig)  # how fast: benchmarks/signal_latency.py
    assert proc.wait(timeout=600) == code
    wait_for(lambda: not _alive(family), every=0.1)
    study = json.loads(manifest.read_text())
    assert study["status"] == "interrupted"
    assert _runs_still_running(tmp_path) == []
    lines = (tmp_path / "s.stderr").read_text().splitlines()
    word = "terminated" if code == 143 else "interrupted"
    assert f"racelog: {word}; continue with: racelog study --resume s --root {tmp_path}" in lines


# --- several seeds ------------------------------------------------------------------------


@pytest.fixture(scope="module")
def seeds(smoke_seeds, tmp_path_factory):
    """Two smoke studies of one design, seeds 0 and 1 (conftest.smoke_seeds), and their
    multi-seed report."""
    report = racelog.report("g", root=smoke_seeds, out=tmp_path_factory.mktemp("report"))
    return smoke_seeds, report


def _paired_by_hand(root: Path, run_id: str, a: str, b: str) -> dict[str, tuple[int, int]]:
    """Episodes only a / only b finished, per setting, from the Parquet files with pyarrow."""
    ep = episode_table(root, run_id)
    goal = {
        (agent, s, int(e)): o == "goal"
        for agent, s, e, o in zip(
            ep["agent"], ep["setting"], ep["episode"], ep["outcome"], strict=True
        )
    }
    out: dict[str, list[int]] = {}
    for (agent, s, e), g in goal.items():
        if agent == a and (b, s, e) in goal:
            counts = out.setdefault(s, [0, 0])
            counts[0] += g and not goal[b, s, e]
            counts[1] += goal[b, s, e] and not g
    return {s: tuple(c) for s, c in out.items()}


def test_multi_seed_report_numbers_come_from_each_seed(seeds):
    from racelog.views.report import build

    root, report = seeds
    numbers = json.loads((report.path.parent / "report.json").read_text())
    per_seed = [build(root, s) for s in ("g-s0", "g-s1")]
    rates = [goal_rates(root, d.study["eval_run"]) for d in per_seed]
    for row in numbers["summary"]:
        key = (row["agent"], row["setting"])
        values = [r[key] for r in rates]
        assert row["seeds"] == 2 and row["goal_mean"] == pytest.approx(np.mean(values))
        assert row["goal_worst"] == min(values) and row["goal_best"] == max(values)
        assert 0.0 <= row["goal_lo"] <= row["goal_mean"] <= row["goal_hi"] <= 1.0
    for f in numbers["findings"]:  # each seed's verdict is that study's own report's
        mine = [
            next(
                x["verdict"]
                for x in d.findings
                if (x["claim"], x["selection"]) == (f["claim"], f["selection"])
            )
            for d in per_seed
        ]
        assert f["verdicts"] == mine
        assert f["overall"].startswith(f"confirmed in {mine.count('confirmed')} of 2 seeds")
    per_setting = {(r["agent"], r["setting"]): r for r in numbers["summary_per_setting"]}
    paper = [goal_rates(root, d.study["eval_paper_run"]) for d in per_seed]
    for (agent, setting), row in per_setting.items():  # each method's pick for the setting
        values = [r[f"{agent}.{setting}", setting] for r in paper]
        assert row["goal_mean"] == pytest.approx(np.mean(values))
        assert row["goal_seeds"] == [round(v, 4) for v in values]
    assert len(per_setting) == len(METHODS) * len(EVAL_SETTINGS)
    assert (
        report.smoke
        and "say nothing about the methods" in (report.path.parent / "report.md").read_text()
    )
    assert (report.path.parent / "fig_seeds_goal_rate.png").stat().st_size > 10_000
    for seed in (0, 1):  # the spread of each seed's candidates
        assert (report.path.parent / f"fig_candidates_s{seed}.png").stat().st_size > 10_000


def test_paired_comparisons_count_the_episodes_only_one_agent_finished(seeds):
    from racelog.views.report import build

    root, report = seeds
    numbers = json.loads((report.path.parent / "report.json").read_text())
    per_seed = {s: build(root, s) for s in ("g-s0", "g-s1")}
    pooled = {}
    for d in per_seed.values():
        assert d.paired
        for r in d.paired:
            want = _paired_by_hand(root, d.study["eval_run"], r["a"], r["b"])[r["setting"]]
            assert (r["only_a"], r["only_b"]) == want
            sums = pooled.setdefault((r["a"], r["b"], r["setting"]), [0, 0])
            sums[0] += want[0]
            sums[1] += want[1]
    for r in numbers["paired"]:
        assert [r["only_a"], r["only_b"]] == pooled[r["a"], r["b"], r["setting"]]


def test_mcnemar_is_the_exact_binomial_test():
    from scipy.stats import binomtest

    from racelog.views.report.paired import mcnemar

    for b, c in [(0, 0), (5, 0), (10, 3), (3, 10), (100, 130), (4000, 3800), (7, 7)]:
        want = binomtest(min(b, c), b + c, 0.5).pvalue if b + c else 1.0
        assert mcnemar(b, c) == pytest.approx(want, rel=1e-9, abs=1e-300)


def test_a_multi_seed_report_needs_one_design(seeds, tmp_path):
    root, _ = seeds
    with pytest.raises(racelog.errors.RacelogError, match="share a seed"):
        racelog.report(["g-s0", "g-s0"], root=root, out=tmp_path / "r")


@pytest.mark.slow
def test_a_study_on_an_unreachable_ray_ends_in_one_line_and_is_marked_failed(tmp_path, cli):
    pytest.importorskip("ray")
    from conftest import free_port

    address = f"127.0.0.1:{free_port()}"
    p = cli("study", "--scale", "smoke", "--backend", "ray", "--ray-address", address,
            "--root", tmp_path, "--name", "st", home=tmp_path)  # fmt: skip
    assert p.returncode == 2
    assert p.stderr.strip().splitlines()[-1].startswith("racelog: error: cannot reach Ray at")
    assert (
        json.loads((tmp_path / "studies" / "st" / "study.json").read_text())["status"] == "failed"
    )


@pytest.mark.slow
def test_a_method_beyond_the_paper_and_skipped_jobs(tmp_path, cli):
    """--method ppo=sb3:PPO: four SB3 runs like DQN's modes, a pick by the same rule, the
    shared evaluation and the report's tables; the paper's claims stay on its methods.
    --skip leaves the named training jobs out of the study, its validation and its
    resume; the methods keep their picks from the other jobs, and the report is written."""
    skip = ["dqn-NS-D", "dqn-NS-N"]
    p = cli("study", "--scale", "smoke", "--map", "barto-small", "--method", "ppo=sb3:PPO",
            "--skip", ",".join(skip), "--root", tmp_path, "--name", "m", "--jobs", "2")  # fmt: skip
    assert p.returncode == 0, p.stderr[-3000:]
    study = Study.load(tmp_path, "m")
    m = study.manifest
    assert m["config"]["methods"] == {"ppo": "sb3:PPO"}
    assert m["config"]["skip"] == skip and not set(skip) & set(m["jobs"])
    assert not (tmp_path / "m-dqn-NS-D").exists() and (tmp_path / "m-dqn-RS-D").is_dir()
    picks = m["picks"]
    assert set(picks) == {*METHODS, "ppo"} and picks["dqn"]["candidate"].startswith("dqn.RS-")
    assert not [c for c in picks["dqn"]["candidates"] if c.startswith("dqn.NS-")]
    assert main(["study", "--resume", "m", "--root", str(tmp_path), "--jobs", "2"]) == 0
    assert not (tmp_path / "m-dqn-NS-D").exists()
    for mode in ("NS-D", "NS-N", "RS-D", "RS-N"):
        run = json.loads((tmp_path / f"m-ppo-{mode}" / "run.json").read_text())
        assert run["kind"] == "sb3" and run["status"] == "finished"
        assert run["config"]["sb3"]["timesteps"] == SMOKE.sb3_timesteps
    pick = m["picks"]["ppo"]
    assert pick["candidate"].startswith("ppo.") and pick["agent"].startswith("m-ppo-")
    assert pick["validation_goal_rate"] == max(pick["candidates"].values())
    ep = episode_table(tmp_path, m["eval_run"])
    key = ["start_x", "start_y", "start_vx", "start_vy"]
    for s in EVAL_SETTINGS:  # the same starts as every other agent
        mine = (ep["agent"] == "ppo") & (ep["setting"] == s)
        ref = (ep["agent"] == "optimal") & (ep["setting"] == s)
        assert mine.sum() == SMOKE.eval_episodes
        assert all(np.array_equal(ep[k][mine], ep[k][ref]) for k in key)
    report = racelog.report("m", root=tmp_path, out=tmp_path / "report")
    text = (tmp_path / "report" / "report.md").read_text()
    assert "| ppo " in text or "ppo |" in text
    assert report.findings and not any("ppo" in f["claim"].lower() for f in report.findings)
    again = cli("study", "--resume", "m", "--method", "a2c=sb3:A2C", "--root", tmp_path)
    assert again.returncode == 2 and "go with a new study" in again.stderr
    bad = cli("study", "--method", "dqn=sb3:PPO", "--root", tmp_path)
    assert bad.returncode == 2 and "one of the paper's" in bad.stderr

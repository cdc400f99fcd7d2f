"""Faults from outside: a read-only recordings root and writers that race each other.

(Kills, a full disk and damaged files are tested beside the code they hit: test_dqn,
test_study_runs, test_recording, test_runs, test_queries.)"""

import contextlib
import json
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pyarrow.parquet as pq
import pytest
from conftest import RACELOG, interruptible, tmpfs

from racelog.learners import datasets
from racelog.model.track import load_map
from racelog.store.queries import run_query

EVAL = ["eval", "--agent", "expert", "--episodes", "200", "--map", "barto-small"]


def _one_line_error(p: subprocess.CompletedProcess, *words: str) -> None:
    """A write the disk refused: one line naming it, exit 1 (bad input is 2)."""
    assert p.returncode == 1 and "Traceback" not in p.stderr, p.stderr
    (line,) = [x for x in p.stderr.splitlines() if x.startswith("racelog: error:")]
    assert all(w in line for w in words), line


@pytest.fixture
def read_only_root(tmp_path):
    """A root holding one recorded run, then remounted read-only (root can write through
    permission bits, not through a read-only mount)."""
    with tmpfs(tmp_path / "ro", "64m") as root:
        done = subprocess.run([*RACELOG, *EVAL, "--root", root, "--name", "base"], text=True,
                              capture_output=True)  # fmt: skip
        assert done.returncode == 0, done.stderr
        subprocess.run(["mount", "-o", "remount,ro", str(root)], check=True)
        yield root


def test_read_commands_work_on_a_read_only_root_and_writes_fail_in_one_line(
    read_only_root, tmp_path, cli
):
    root = read_only_root
    before = sorted(str(p.relative_to(root)) for p in root.rglob("*"))
    runs = cli("runs", "--root", root)
    assert runs.returncode == 0 and "base" in runs.stdout and "finished" in runs.stdout
    rates = cli("query", "success_rate", "--root", root, "--run", "base")
    assert rates.returncode == 0 and "NS-ZV-D" in rates.stdout
    assert cli("show", "base", "--root", root).returncode == 0
    out = tmp_path / "replays"
    replay = cli("replay", "base", "--root", root, "--limit", "2", "--out", out)
    assert replay.returncode == 0 and len(list(out.glob("*.rrd"))) == 2
    for args in (
        [*EVAL, "--root", root, "--name", "two"],
        ["record", "dqn", "--map", "barto-small", "--episodes", "20", "--root", root],
    ):
        _one_line_error(cli(*args), "cannot create run", f"in {root}:", "Read-only file system")
    data = ["dataset", "NS-ZV-T", "--size", "100", "--map", "barto-small", "--root", root]
    _one_line_error(cli(*data), "Read-only file system", str(root))
    assert sorted(str(p.relative_to(root)) for p in root.rglob("*")) == before


def test_two_runs_of_one_name_at_once_one_wins_whole(tmp_path):
    """Both processes start; one records the run, the other refuses in one line."""
    args = [*RACELOG, *EVAL, "--root", tmp_path, "--name", "same"]
    procs = [subprocess.Popen(args, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    ends = [(p.wait(timeout=600), p.stderr.read()) for p in procs]
    assert sorted(code for code, _ in ends) == [0, 2], ends
    loser = next(err for code, err in ends if code == 2)
    assert "Traceback" not in loser and "run 'same' already exists" in loser
    manifest = json.loads((tmp_path / "same" / "run.json").read_text())
    assert manifest["status"] == "finished"
    n = run_query("SELECT count(*) FROM episodes", tmp_path, ["same"])[1][0][0]
    assert n == 6 * 200 == manifest["counts"]["episodes"]  # the expert in six settings
    hidden = [p.name for p in tmp_path.iterdir() if p.name.startswith(".")]
    assert hidden in ([], [".catalog"])  # no leftover: the catalog is the root's own


def test_two_data_sets_racing_for_one_file_leave_one_writers_pair(tmp_path):
    """Seeds 1 and 2 written to one name at once, three times: the file is whole and is
    the data set its sidecar describes (the seed's own table, made apart beforehand)."""
    track = load_map("barto-small")
    alone = {}
    for seed in (1, 2):
        path = datasets.default_path(tmp_path / "apart", track, "NS-ZV-T", 3000, seed)
        datasets.make(track, datasets.parse_recipe("NS-ZV-T"), 3000, seed, path)
        alone[seed] = pq.read_table(path)
    assert not alone[1].equals(alone[2])
    out = tmp_path / "same.parquet"
    args = [*RACELOG, "dataset", "NS-ZV-T", "--size", "3000", "--map", "barto-small",
            "--root", tmp_path, "--out", out]  # fmt: skip
    for _ in range(3):
        procs = [
            subprocess.Popen([*args, "--seed", seed], stderr=subprocess.PIPE, text=True)
            for seed in ("1", "2")
        ]
        ends = [(p.wait(timeout=600), p.stderr.read()) for p in procs]
        assert all(code == 0 and "Traceback" not in err for code, err in ends), ends
        seed = json.loads(datasets.sidecar(out).read_text())["seed"]
        assert pq.read_table(out).equals(alone[seed])
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


def test_a_data_set_writer_that_stalls_between_its_renames_keeps_its_pair(tmp_path, monkeypatch):
    """The interleaving that mixed two writers' files: writer 1 stalls after its sidecar
    while writer 2 writes both of its files; then writer 1 finishes. The pair on disk must
    be one writer's (writer 2 waits for the folder's lock)."""
    real = datasets.write_atomic

    def stalling(path, data):
        real(path, data)
        if b'"seed": 1' in data:
            time.sleep(0.5)

    monkeypatch.setattr(datasets, "write_atomic", stalling)
    out = tmp_path / "same.parquet"
    tables = {s: {"x": np.full(10, s, dtype=np.float32)} for s in (1, 2)}
    one = threading.Thread(target=datasets.write, args=(out, tables[1], {"seed": 1}))
    one.start()
    time.sleep(0.1)
    datasets.write(out, tables[2], {"seed": 2})
    one.join()
    seed = json.loads(datasets.sidecar(out).read_text())["seed"]
    assert pq.read_table(out).column("x").to_pylist() == [float(seed)] * 10


@pytest.fixture
def small_disk(tmp_path):
    with tmpfs(tmp_path / "disk", "1m") as disk:
        yield disk


def test_a_full_disk_under_a_data_set_or_replays_is_one_line_naming_the_file(
    small_disk, tmp_path, cli
):
    big = cli("dataset", "RS-RV", "--size", "100000", "--root", small_disk)
    _one_line_error(big, "cannot write the data set", str(small_disk), "No space left on device")
    assert [p.name for p in (small_disk / "datasets").iterdir()] == []  # no partial file
    assert cli(*EVAL, "--root", tmp_path, "--name", "src").returncode == 0
    out = small_disk / "replays"
    p = cli("replay", "src", "--root", tmp_path, "--limit", "200", "--out", out)
    _one_line_error(p, "cannot write the replay", str(out), "No space left on device")
    assert not [f for f in out.iterdir() if f.name.startswith(".")]  # no temporary left


def test_a_full_disk_under_a_new_study_or_sweep_leaves_no_hidden_folder(small_disk, cli):
    """The folder of a study or sweep is built under a hidden name: on a full disk that
    name is removed again, and the one line names where."""
    with open(small_disk / "filler", "wb") as fh, contextlib.suppress(OSError):
        while True:
            fh.write(b"x" * 65536)
            fh.flush()
    for command, what in (
        (["sweep", "--grid", "tau=0.1", "--episodes", "20", "--map", "barto-small"], "sweep"),
        (["study", "--scale", "smoke", "--map", "barto-small"], "study"),
    ):
        p = cli(*command, "--root", small_disk, "--name", "full")
        _one_line_error(p, f"cannot create {what} full in {small_disk}", "No space left")
    assert sorted(p.name for p in small_disk.rglob(".*")) == []


def test_a_terminated_that_code_swallows_still_ends_the_process(tmp_path):
    """SIGTERM raises Terminated; code that catches and drops it (a library's catch-all)
    cannot keep the process running: it exits 143 once the grace period is over, and at
    once on a second SIGTERM."""
    program = (
        "import sys, time, racelog.signals as s\n"
        "s.GRACE_SECONDS = float(sys.argv[1])\n"
        "s.terminate_like_interrupt()\n"
        "first = True\n"
        "while True:\n"
        "    try:\n"
        "        if first:\n"
        "            first = False\n"
        "            print('ready', flush=True)  # inside the catch-all: no signal escapes it\n"
        "        time.sleep(0.01)\n"
        "    except BaseException as exc:\n"
        "        print('caught', type(exc).__name__, flush=True)\n"
    )
    for second, grace in ((False, "0.5"), (True, "3600")):  # a second signal: no waiting
        proc = subprocess.Popen(
            [sys.executable, "-c", program, grace], stdout=subprocess.PIPE,
            stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        assert proc.stdout.readline().strip() == "ready"
        proc.send_signal(signal.SIGTERM)
        if second:  # once the first has been handled (two pending signals make one call)
            assert proc.stdout.readline().strip() == "caught Terminated"
            proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=120) == 143
        assert proc.stderr.read().strip().splitlines()[-1] == "racelog: terminated"


@pytest.mark.parametrize(
    "signum, raised", [("SIGINT", "KeyboardInterrupt"), ("SIGTERM", "Terminated")]
)
def test_a_signal_inside_a_deferred_block_is_handled_when_the_block_ends(signum, raised):
    """What must all happen or none (a part renamed into place and counted) is not cut by
    Ctrl-C or SIGTERM: the signal is handled once the block is done, and only then."""
    program = (
        "import signal, sys, racelog.signals as s\n"
        "s.terminate_like_interrupt()\n"
        "done = []\n"
        "try:\n"
        "    with s.deferred():\n"
        "        signal.raise_signal(getattr(signal, sys.argv[1]))\n"
        "        done.append('inside')\n"
        "    done.append('after')\n"
        "except KeyboardInterrupt as exc:\n"
        "    done.append(type(exc).__name__)\n"
        "print(*done, signal.getsignal(signal.SIGINT) is signal.default_int_handler)\n"
    )
    p = subprocess.run(
        [sys.executable, "-c", program, signum], capture_output=True, text=True,
        preexec_fn=interruptible,  # a shell that ran the tests in the background ignores SIGINT
    )  # fmt: skip
    assert p.stdout.split() == ["inside", raised, "True"], p.stderr

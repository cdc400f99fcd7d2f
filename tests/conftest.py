import contextlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

# Small, repeatable hypothesis runs; CI sets no profile of its own.
from filelock import FileLock
from hypothesis import settings

from racelog.agents.evaluation import EvalConfig, evaluate
from racelog.agents.policy import builtin_agent
from racelog.model.track import load_map
from racelog.store.recorder import Recorder

settings.register_profile("racelog", max_examples=200, deadline=None)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "racelog"))

SETTINGS = ("NS-ZV-D", "NS-ZV-N", "RS-RV-D", "RS-RV-N")


@pytest.fixture(scope="session")
def recorded(tmp_path_factory):
    """random, expert and optimal on barto-small, 300 episodes of four settings, recorded."""
    root = tmp_path_factory.mktemp("rec")
    track = load_map("barto-small")
    cfg = EvalConfig(settings=SETTINGS, episodes=300, seed=4)
    agents = [builtin_agent(a, track, 5, 0.1, 4) for a in ("random", "expert", "optimal")]
    with Recorder(root, "eval", {"test": True}, 4, track, flush_seconds=0.05) as rec:
        results = evaluate(track, agents, cfg, rec)
    return root, rec, results


@pytest.fixture(scope="session")
def smoke_seeds(tmp_path_factory, worker_id):
    """Two smoke studies of one design on barto-small, seeds 0 and 1 (``g-s0``, ``g-s1``),
    and the report of ``g-s0`` (ROOT/report-s0): built once per test run and shared by
    every worker (the first to ask builds it under a file lock; the tests only read it).
    Its root."""
    import racelog

    shared = tmp_path_factory.getbasetemp()
    shared = shared.parent if worker_id != "master" else shared
    root = shared / "smoke-seeds"
    with FileLock(str(shared / "smoke-seeds.lock")):
        if not (root / "built").is_file():
            shutil.rmtree(root, ignore_errors=True)
            result = racelog.study(
                scale="smoke", map="barto-small", seeds="0-1", name="g", root=root, jobs=2,
                progress=False,
            )  # fmt: skip
            assert [r.study_id for r in result.studies] == ["g-s0", "g-s1"]
            assert "racelog report g" in result.text()
            one = racelog.report("g-s0", root=root, out=root / "report-s0")
            assert one.path == root / "report-s0" / "report.md" and one.findings
            (root / "built").write_text("")
    return root


RACELOG = [sys.executable, "-m", "racelog"]  # the command line, as a user types it


def run_cli(*args, home=None, **kw) -> subprocess.CompletedProcess:
    """``racelog ARGS...`` in a fresh process; ``home`` sets HOME (rerun writes there)."""
    env = dict(kw.pop("env", None) or os.environ)
    if home is not None:
        env["HOME"] = str(home)
    return subprocess.run(
        [*RACELOG, *map(str, args)], capture_output=True, text=True, env=env, **kw
    )


def wait_for(ready, proc=None, seconds: float = 600.0, every: float = 0.02) -> None:
    """Poll ``ready()`` until it holds. A guard against a hang, not a timing: the deadline
    suits a machine loaded 10x; ``proc`` ending first fails at once."""
    deadline = time.monotonic() + seconds
    while not ready():
        if proc is not None and proc.poll() is not None:
            pytest.fail(f"the process ended (exit {proc.returncode}) before it was ready")
        if time.monotonic() > deadline:
            pytest.fail(f"not ready after {seconds:.0f} s: a hang")
        time.sleep(every)


def interruptible() -> None:
    """For a child that a test stops with SIGINT: a shell that started the tests in the
    background leaves SIGINT ignored, and Python then never raises KeyboardInterrupt."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


@pytest.fixture
def cli():
    """Run racelog's command line as a shell would: ``cli("runs", "--root", path)``."""
    return run_cli


@contextlib.contextmanager
def tmpfs(folder, size: str):
    """A tmpfs of ``size`` (``"8m"``) mounted on ``folder`` (made) while the block runs;
    the test is skipped where mounting is not allowed (not root, or no permission)."""
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    folder.mkdir(parents=True, exist_ok=True)
    if subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(folder)]
    ).returncode:
        pytest.skip("this machine does not let root mount a tmpfs")
    try:
        yield folder
    finally:
        subprocess.run(["umount", "-l", str(folder)])


def free_port() -> int:
    """A loopback port no one listens on now (for a viewer of the test's own)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def episode_table(root: Path, run_id: str) -> dict[str, np.ndarray]:
    """A run's episode table read with pyarrow, not DuckDB."""
    table = pq.ParquetDataset(sorted((root / run_id / "episodes").glob("*.parquet"))).read()
    return {c: np.asarray(table.column(c).to_pylist()) for c in table.column_names}


def exact_means(root: Path, run_id: str, column: str) -> dict[tuple[str, str], float]:
    """A run's exact figure per (agent, setting): its ``exact`` rows' weighted mean, read
    with pyarrow, not DuckDB."""
    table = pq.ParquetDataset(sorted((root / run_id / "exact").glob("*.parquet"))).read()
    ex = {c: np.asarray(table.column(c).to_pylist()) for c in table.column_names}
    out = {}
    for a, s in set(zip(ex["agent"], ex["setting"], strict=True)):
        mine = (ex["agent"] == a) & (ex["setting"] == s)
        out[a, s] = float(ex["weight"][mine] @ ex[column][mine] / ex["weight"][mine].sum())
    return out


def goal_rates(root: Path, run_id: str) -> dict[tuple[str, str], float]:
    """Goal rate of a run's episodes per (agent, setting)."""
    ep = episode_table(root, run_id)
    out = {}
    for a in np.unique(ep["agent"]):
        for s in np.unique(ep["setting"]):
            mine = (ep["agent"] == a) & (ep["setting"] == s)
            out[a, s] = float(np.mean(ep["outcome"][mine] == "goal"))
    return out

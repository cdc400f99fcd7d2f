"""`racelog repair`: a run whose recording and writer processes both died, with parts
handed over and never written, is completed from its hidden hand-over files."""

import json
import subprocess
import sys
import textwrap

from conftest import RACELOG
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from racelog.store.queries import run_query

BOTH_KILLED = textwrap.dedent("""
    import os, signal, sys
    import numpy as np
    from racelog.store.recorder import Recorder
    rec = Recorder(sys.argv[1], "stress", {}, 0, name="dead", flush_seconds=1e9)
    def part(episode, n):
        z = np.zeros(n, dtype=np.int64)
        rec.steps("eval", "a", "NS-ZV-D", episode=z + episode, step=np.arange(n), x=z, y=z,
                  vx=z, vy=z, action=z, ax=z, ay=z, applied_ax=z, applied_ay=z, next_x=z,
                  next_y=z, next_vx=z, next_vy=z, reward=np.zeros(n), outcome=z)
        rec.episodes("eval", "a", "NS-ZV-D", episode=[episode], start_x=[0], start_y=[0],
                     start_vx=[0], start_vy=[0], outcome=[0], steps=[n],
                     total_reward=[0.0], discounted_return=[0.0])
    part(0, 1000)
    rec.flush()  # written: Parquet and run.mcap
    os.kill(rec._process.pid, signal.SIGSTOP)  # the writer takes no more
    part(1, 2000)
    rec._enqueue()
    part(2, 3000)
    rec._enqueue()  # two parts handed over, neither written
    os.kill(rec._process.pid, signal.SIGKILL)
    os.kill(os.getpid(), signal.SIGKILL)
""")


def _mcap_steps(path) -> list[int]:
    """Episodes of the step rows in a complete MCAP file (read through its summary)."""
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        assert reader.get_summary() is not None
        return [e for *_, m in reader.iter_decoded_messages(topics=["/steps"]) for e in m.episode]


def test_repair_writes_the_parts_a_dead_writer_left_and_completes_the_mcap(tmp_path, cli):
    proc = subprocess.run([sys.executable, "-c", BOTH_KILLED, str(tmp_path)])
    assert proc.returncode < 0
    run = tmp_path / "dead"
    assert len(list(run.glob(".columns-*.json"))) == 2
    assert run_query("SELECT count(*) FROM steps", tmp_path)[1] == [(1000,)]
    listing = cli("runs", "--root", tmp_path).stdout
    assert "interrupted" in listing and "2 parts handed over and never written" in listing

    res = cli("repair", "dead", "--root", tmp_path)
    assert res.returncode == 0, res.stderr
    assert "wrote the Parquet files of part 2" in res.stdout
    assert "wrote the Parquet files of part 3" in res.stdout
    assert "added the messages of parts 2, 3 to run.mcap" in res.stdout
    assert "completed run.mcap" in res.stdout
    assert "repaired run dead (interrupted; 6,000 steps" in res.stdout
    assert not list(run.glob(".*"))
    rows = run_query("SELECT episode, count(*) FROM steps GROUP BY 1 ORDER BY 1", tmp_path)[1]
    assert rows == [(0, 1000), (1, 2000), (2, 3000)]
    episodes = run_query("SELECT episode, steps FROM episodes ORDER BY 1", tmp_path)[1]
    assert episodes == [(0, 1000), (1, 2000), (2, 3000)]
    steps = _mcap_steps(run / "run.mcap")
    assert sorted(steps) == [0] * 1000 + [1] * 2000 + [2] * 3000
    m = json.loads((run / "run.json").read_text())
    assert m["status"] == "interrupted" and m["counts"]["steps"] == 6000
    assert m["repaired"][0]["parts_written"] == [2, 3]

    again = cli("repair", "dead", "--root", tmp_path)
    assert again.returncode == 0 and "nothing to repair in run dead" in again.stdout
    assert sorted(_mcap_steps(run / "run.mcap")) == sorted(steps)  # nothing added twice


def test_repair_refuses_a_running_run_and_an_unknown_one(tmp_path, cli):
    run = tmp_path / "live"
    (run / "steps").mkdir(parents=True)
    manifest = {"run_id": "live", "status": "running", "pid": 1, "host": _host()}
    (run / "run.json").write_text(json.dumps(manifest))
    res = cli("repair", "live", "--root", tmp_path)
    assert res.returncode == 2 and "run live is running (pid 1)" in res.stderr
    assert res.stderr.count("\n") == 1 and "Traceback" not in res.stderr
    missing = subprocess.run(
        [*RACELOG, "repair", "nope", "--root", str(tmp_path)], capture_output=True, text=True
    )
    assert missing.returncode == 2 and "no run 'nope'" in missing.stderr


def _host() -> str:
    import socket

    return socket.gethostname()

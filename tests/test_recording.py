import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import duckdb
import numpy as np
import pytest
from conftest import SETTINGS, interruptible, tmpfs, wait_for
from hypothesis import given
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from racelog.agents.evaluation import EvalConfig, evaluate
from racelog.agents.policy import builtin_agent
from racelog.errors import RacelogError
from racelog.model.track import load_map
from racelog.store import recorder
from racelog.store.queries import run_query
from racelog.store.recorder import Recorder
from racelog.store.runs import list_runs


def test_manifest(recorded):
    root, rec, _ = recorded
    m = json.loads((rec.path / "run.json").read_text())
    assert m["status"] == "finished" and m["seed"] == 4 and m["kind"] == "eval"
    assert m["map"]["name"] == "barto-small" and len(m["map"]["sha256"]) == 64
    for key in ("racelog", "python", "numpy", "torch"):
        assert m["versions"][key]
    assert m["started_at"] and m["finished_at"] and m["host"]
    assert m["counts"]["episodes"] == 3 * len(SETTINGS) * 300


def test_steps_table_is_consistent_with_episodes(recorded):
    root, rec, results = recorded
    con = duckdb.connect()
    df = con.execute(
        f"SELECT agent, setting, episode, count(*) AS n, max(step) AS last, "
        f"arg_max(outcome, step) AS final FROM read_parquet('{rec.path}/steps/*.parquet') "
        f"GROUP BY ALL"
    ).fetchall()
    by_key = {(a, s, e): (n, last, final) for a, s, e, n, last, final in df}
    for (agent, setting), ep in results.items():
        for i in range(0, 300, 37):
            n, last, final = by_key[agent, setting, i]
            assert n == ep["steps"][i] and last == n - 1
            assert final == {0: "running", 1: "goal", 2: "crash"}[int(ep["outcome"][i])]


def test_step_rows_follow_the_model(recorded):
    """Chosen and applied accelerations are the action's, next velocity = v + applied
    acceleration and next position = p + next velocity on every row; noise only ever
    replaces an action by (0, 0), and only in noisy settings."""
    from racelog.model.physics import ACTIONS

    root, rec, _ = recorded
    rows = (
        duckdb.connect()
        .execute(
            f"SELECT setting, action, ax, ay, applied_ax, applied_ay, x, y, vx, vy, next_x, "
            f"next_y, next_vx, next_vy FROM read_parquet('{rec.path}/steps/*.parquet')"
        )
        .fetchnumpy()
    )
    act = rows["action"].astype(int)
    assert np.array_equal(rows["ax"], ACTIONS[act, 0]) and np.array_equal(
        rows["ay"], ACTIONS[act, 1]
    )
    assert np.array_equal(rows["next_vx"], rows["vx"] + rows["applied_ax"])
    assert np.array_equal(rows["next_vy"], rows["vy"] + rows["applied_ay"])
    assert np.array_equal(rows["next_x"], rows["x"] + rows["next_vx"])
    assert np.array_equal(rows["next_y"], rows["y"] + rows["next_vy"])
    changed = (rows["applied_ax"] != rows["ax"]) | (rows["applied_ay"] != rows["ay"])
    assert not (rows["applied_ax"][changed].any() or rows["applied_ay"][changed].any())
    noisy = np.char.endswith(rows["setting"].astype(str), "-N")
    assert changed[noisy].any() and not changed[~noisy].any()


def test_action_classes_only_in_deterministic_settings(recorded):
    root, _, _ = recorded
    cols, rows = run_query("action_quality", root)
    settings = {r[cols.index("setting")] for r in rows}
    assert settings == {"NS-ZV-D", "RS-RV-D"}
    expert = [r for r in rows if r[cols.index("agent")] == "expert"]
    for r in expert:  # the expert's own decisions are optimal wherever the goal is reachable
        assert r[cols.index("optimal")] + r[cols.index("fatal")] == pytest.approx(1.0, abs=1e-4)


def test_an_episode_row_is_never_in_a_part_before_its_steps(tmp_path):
    """A full steps arena is handed over alone; the episodes it ends come in a later part,
    never an earlier one; the rest of a part comes whole (a time flush, the close)."""
    import pyarrow.parquet as pq

    from racelog.store.parts import span, table_files

    track = load_map("barto-small")
    cfg = EvalConfig(settings=SETTINGS, episodes=40, seed=3)
    agents = [builtin_agent(a, track, 5, 0.1, 3) for a in ("random", "expert")]
    with Recorder(tmp_path, "eval", {}, 3, track, max_rows=200, compact=False) as rec:
        evaluate(track, agents, cfg, rec)

    def part_of(table):  # (phase, agent, setting, episode) -> the parts holding its rows
        held = {}
        for f in table_files(rec.path, table):
            cols = pq.ParquetFile(f).read(columns=["agent", "setting", "episode"]).to_pydict()
            for key in zip(*cols.values(), strict=True):
                held.setdefault(key, set()).add(span(f)[0])
        return held

    steps, episodes = part_of("steps"), part_of("episodes")
    step_parts = {span(f)[0] for f in table_files(rec.path, "steps")}
    episode_parts = {span(f)[0] for f in table_files(rec.path, "episodes")}
    assert episodes.keys() == steps.keys()
    for key, (part,) in episodes.items():
        assert max(steps[key]) <= part, key
    # episodes wait for a part of their own (not one small part per steps part)
    assert any(max(steps[key]) < part for key, (part,) in episodes.items())
    assert len(episode_parts) * 2 < len(step_parts)


def test_timeout_episode_ends_with_a_running_step(tmp_path):
    track = load_map("barto-big")
    cfg = EvalConfig(settings=("NS-ZV-D",), episodes=20, max_steps=5)
    with Recorder(tmp_path, "eval", {}, 0, track) as rec:
        res = evaluate(track, [builtin_agent("expert", track, 5, 0.1, 0)], cfg, rec)
    assert (res["expert", "NS-ZV-D"]["outcome"] == 0).all()  # 21 steps needed, 5 allowed
    cols, rows = run_query("SELECT DISTINCT outcome FROM episodes", tmp_path)
    assert rows == [("timeout",)]
    cols, rows = run_query(
        "SELECT outcome, count(*) FROM steps WHERE step = 4 GROUP BY 1", tmp_path
    )
    assert rows == [("running", 20)]


def test_mcap_matches_parquet_message_for_message(recorded):
    root, rec, _ = recorded
    decoded = {"/steps": [], "/episodes": [], "/metrics": [], "/exact": []}
    assert [p.name for p in rec.path.glob("*.mcap")] == ["run.mcap"]
    with open(rec.path / "run.mcap", "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()  # written when the run closed
        assert {c.topic for c in summary.channels.values()} == set(decoded)
        assert summary.statistics.message_count == rec.messages > 0
        for _, channel, _, msg in reader.iter_decoded_messages():
            decoded[channel.topic].append(msg)
    cols = [
        "episode",
        "step",
        "x",
        "y",
        "vx",
        "vy",
        "action",
        "ax",
        "ay",
        "applied_ax",
        "applied_ay",
        "next_x",
        "next_y",
        "next_vx",
        "next_vy",
        "reward",
    ]
    from_mcap = {
        c: np.concatenate([np.asarray(getattr(m, c)) for m in decoded["/steps"]]) for c in cols
    }
    agents = np.concatenate([[m.agent] * len(m.episode) for m in decoded["/steps"]])
    settings = np.concatenate([[m.setting] * len(m.episode) for m in decoded["/steps"]])
    outcome = np.concatenate([np.asarray(m.outcome) for m in decoded["/steps"]])
    # the compacted Parquet file is sorted, run.mcap in the order of moves: both by key
    order = np.lexsort((from_mcap["step"], from_mcap["episode"], settings, agents))
    from_mcap = {c: v[order] for c, v in from_mcap.items()}
    agents, outcome = agents[order], outcome[order]
    table = (
        duckdb.connect()
        .execute(
            f"SELECT * FROM read_parquet('{rec.path}/steps/part-*.parquet') "
            "ORDER BY agent, setting, episode, step"
        )
        .fetchnumpy()
    )
    assert len(table["x"]) == len(from_mcap["x"]) == rec.counts["steps"]
    for c in cols:
        assert np.array_equal(np.asarray(table[c], dtype=float), from_mcap[c].astype(float)), c
    assert np.array_equal(np.asarray(table["agent"], dtype=str), agents)
    names = np.array(["running", "goal", "crash"])
    assert np.array_equal(np.asarray(table["outcome"], dtype=str), names[outcome])
    n_episodes = sum(len(m.episode) for m in decoded["/episodes"])
    assert n_episodes == rec.counts["episodes"]
    assert sum(len(m.index) for m in decoded["/metrics"]) == rec.counts["metrics"]


def test_metrics_go_out_one_message_per_metric_and_part(tmp_path):
    with Recorder(tmp_path, "train", {}, 0, flush_seconds=1e9) as rec:
        for episode in range(300):  # interleaved, as a trainer logs them
            rec.metrics("dqn", episode, epsilon=0.5, mean_return=1.0)
            rec.metrics("dqn", episode, loss=2.0)
    with open(rec.path / "run.mcap", "rb") as fh:
        messages = [(c.topic, m) for _, c, _, m in make_reader(
            fh, decoder_factories=[DecoderFactory()]).iter_decoded_messages()]  # fmt: skip
    metrics = [m for topic, m in messages if topic == "/metrics"]
    assert sorted(m.metric for m in metrics) == ["epsilon", "loss", "mean_return"]
    for m in metrics:
        assert list(m.index) == list(range(300))


WRITER = textwrap.dedent("""
    import sys, numpy as np
    from racelog.store.recorder import Recorder
    rec = Recorder(sys.argv[1], "stress", {}, 0, name="victim", flush_seconds=0.2)
    i = 0
    with rec:
        while True:
            n = 5000
            z = np.zeros(n, dtype=np.int64)
            rec.steps("eval", "a", "NS-ZV-D", episode=np.full(n, i), step=np.arange(n), x=z, y=z,
                      vx=z, vy=z, action=z, ax=z, ay=z, applied_ax=z, applied_ay=z, next_x=z,
                      next_y=z, next_vx=z, next_vy=z, reward=np.zeros(n), outcome=z)
            rec.episodes("eval", "a", "NS-ZV-D", episode=[i], start_x=[0], start_y=[0],
                         start_vx=[0], start_vy=[0], outcome=[0], steps=[n],
                         total_reward=[0.0], discounted_return=[0.0])
            i += 1
""")


def _start_writer(root: Path) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-c", WRITER, str(root)], preexec_fn=interruptible)
    wait_for(lambda: len(list((root / "victim").glob("steps/part-*.parquet"))) >= 3, proc)
    return proc


def _settled(run: Path, quiet: float = 1.0, limit: float = 600.0) -> None:
    """Wait until no file of the run has changed for ``quiet`` seconds."""
    deadline, last, since = time.time() + limit, None, time.time()
    while time.time() < deadline:
        now = []
        for p in run.rglob("*"):
            try:
                now.append((p.name, p.stat().st_size))
            except FileNotFoundError:  # renamed into place while we looked
                continue
        now.sort()
        if now != last:
            last, since = now, time.time()
        elif time.time() - since >= quiet:
            return
        time.sleep(0.1)
    raise AssertionError(f"files of {run} still changing after {limit} s")


def test_sigkill_keeps_earlier_data_readable(tmp_path):
    proc = _start_writer(tmp_path)
    time.sleep(0.3)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    run = tmp_path / "victim"
    _settled(run)  # the writer process commits the parts it was handed, then ends
    [(n_steps, n_eps)] = run_query(
        "SELECT (SELECT count(*) FROM steps), (SELECT count(*) FROM episodes)", tmp_path
    )[1]
    assert n_eps > 0 and n_steps >= 5000 * n_eps  # whole parts only
    # every visible episode has all its steps (steps parts are committed first)
    partial = run_query(
        "SELECT count(*) FROM episodes e WHERE e.steps != "
        "(SELECT count(*) FROM steps s WHERE s.episode = e.episode)",
        tmp_path,
    )
    assert partial[1] == [(0,)]
    with open(run / "run.mcap", "rb") as fh:  # the writer process completed it
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        assert reader.get_summary() is not None
        rows = sum(len(m.episode) for _, c, _, m in reader.iter_decoded_messages()
                   if c.topic == "/steps")  # fmt: skip
    assert rows >= n_steps
    [m] = list_runs(tmp_path)
    assert m["status"] == "interrupted"
    proc = subprocess.run(
        [sys.executable, "-m", "racelog", "runs", "--root", str(tmp_path)],
        capture_output=True,
        text=True,
    )
    assert "victim" in proc.stdout and "interrupted" in proc.stdout


def _mcap_step_rows(path: Path) -> int:
    """Step rows in an MCAP file read with mcap's own stream reader (a file without a
    summary ends with an error at its cut; every whole message before it counts)."""
    from mcap.exceptions import McapError
    from mcap.reader import NonSeekingReader

    decoder, rows = DecoderFactory(), 0
    with open(path, "rb") as fh:
        try:
            for schema, channel, message in NonSeekingReader(fh).iter_messages(
                log_time_order=False
            ):
                if channel.topic == "/steps":
                    decoded = decoder.decoder_for("protobuf", schema)(message.data)
                    rows += len(decoded.episode)
        except McapError:
            pass
    return rows


def test_a_run_killed_with_its_writer_keeps_a_readable_mcap(tmp_path):
    proc = _start_writer(tmp_path)
    run = tmp_path / "victim"
    writer = json.loads((run / "run.json").read_text())["writer_pid"]
    os.kill(writer, signal.SIGKILL)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    [p] = run.glob("*.mcap")
    assert p.name == "run.mcap"
    n_steps = run_query("SELECT count(*) FROM steps", tmp_path)[1][0][0]
    assert n_steps >= 5000
    # every row a query sees was flushed to run.mcap before its Parquet part was renamed
    assert _mcap_step_rows(p) >= n_steps


def test_reading_a_cut_mcap_gives_the_messages_before_the_cut(tmp_path):
    from racelog.store.writer import RunLog, read_messages

    log = RunLog(tmp_path)
    for i in range(6):
        log.append([("MetricBatch", bytes([i]) * 50)], stamp=i)
    log.close()
    data = (tmp_path / "run.mcap").read_bytes()
    with open(tmp_path / "run.mcap", "rb") as fh:
        full = [m.data for _, _, m in read_messages(fh)]
    assert full == [bytes([i]) * 50 for i in range(6)]
    cut = tmp_path / "cut.mcap"
    seen = set()
    for n in range(0, len(data), 7):
        cut.write_bytes(data[:n])
        with open(cut, "rb") as fh:
            got = [m.data for _, _, m in read_messages(fh)]
        assert got == full[: len(got)]
        seen.add(len(got))
    assert seen == set(range(7))  # each part readable as soon as its chunk is whole


def test_a_resumed_run_keeps_the_messages_of_its_checkpoint(tmp_path):
    rec = Recorder(tmp_path, "train", {}, 0, name="r", flush_seconds=1e9)
    for i in range(3):
        rec.metrics("dqn", i, epsilon=float(i))
        rec.flush()
    kept, parts, counts = rec.messages, rec.parts, dict(rec.counts)
    rec.metrics("dqn", 99, epsilon=99.0)  # after the "checkpoint": dropped on resume
    rec.close("interrupted")  # cut (a finished run is compacted, and resumes from nothing)
    with Recorder.resume(tmp_path, "r", parts, counts, kept) as rec:
        rec.metrics("dqn", 3, epsilon=3.0)
    with open(tmp_path / "r" / "run.mcap", "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        messages = [(m.sequence, list(d.index)) for _, _, m, d in reader.iter_decoded_messages()]
    assert messages == [(1, [0]), (2, [1]), (3, [2]), (4, [3])]
    assert run_query("SELECT list(index ORDER BY index) FROM metrics", tmp_path)[1] == [
        ([0, 1, 2, 3],)
    ]


def test_ctrl_c_stops_cleanly_and_keeps_data(tmp_path):
    proc = _start_writer(tmp_path)
    proc.send_signal(signal.SIGINT)
    proc.wait(timeout=30)
    m = json.loads((tmp_path / "victim" / "run.json").read_text())
    assert m["status"] == "interrupted" and m["finished_at"]
    n_steps = run_query("SELECT count(*) FROM steps", tmp_path)[1][0][0]
    assert n_steps == m["counts"]["steps"] > 0


def test_run_names_are_validated_and_unique(tmp_path):
    with pytest.raises(RacelogError, match="invalid run name"):
        Recorder(tmp_path, "eval", {}, 0, name="../escape")
    Recorder(tmp_path, "eval", {}, 0, name="same").close()
    with pytest.raises(RacelogError, match="already exists"):
        Recorder(tmp_path, "eval", {}, 0, name="same")
    assert json.loads((tmp_path / "same" / "run.json").read_text())["status"] == "finished"
    assert os.path.isdir(tmp_path / "same" / "agents")


@given(
    st.lists(st.integers(-(2**31), 2**31 - 1), max_size=50),
    st.lists(st.integers(0, 2**32 - 1), max_size=50),
)
def test_numpy_varints_match_protobuf_own_encoder(signed, unsigned):
    from google.protobuf.internal import encoder, wire_format

    from racelog.store.mcapcodec import varints, zigzag

    want_u = b"".join(encoder._VarintBytes(v) for v in unsigned)
    assert varints(np.array(unsigned, dtype=np.uint64)) == want_u
    want_s = b"".join(encoder._VarintBytes(wire_format.ZigZagEncode(v)) for v in signed)
    assert varints(zigzag(np.array(signed, dtype=np.int64))) == want_s
    wide = [v + 2**32 for v in unsigned]  # the 64-bit path (values up to 2**33 here)
    assert varints(np.array(wide, dtype=np.uint64)) == b"".join(map(encoder._VarintBytes, wide))


@given(
    st.lists(st.integers(0, 2**14 - 1), min_size=1, max_size=80),
    st.sampled_from([np.int32, np.uint16, np.int64]),
)
def test_one_and_two_byte_varints_match_protobufs(values, dtype):
    """Episode and step numbers below 2**14 take a two-byte path (mixed with one-byte
    values below 128); it must agree with protobuf's encoder."""
    from google.protobuf.internal import encoder

    from racelog.store.mcapcodec import varints

    want = b"".join(encoder._VarintBytes(v) for v in values)
    assert varints(np.array(values, dtype=dtype)) == want


@given(st.lists(st.integers(-(2**15), 2**15 - 1), max_size=50))
def test_narrow_columns_zigzag_like_protobuf(values):
    """int16 and int8 columns take a 32-bit zigzag path; it must agree with protobuf's."""
    from google.protobuf.internal import encoder, wire_format

    from racelog.store.mcapcodec import varints, zigzag

    for dtype in (np.int16, np.int8):
        vals = [int(v) for v in np.array(values, dtype=np.int64).clip(*_range(dtype))]
        want = b"".join(encoder._VarintBytes(wire_format.ZigZagEncode(v)) for v in vals)
        assert varints(zigzag(np.array(vals, dtype=dtype))) == want


def _range(dtype) -> tuple[int, int]:
    info = np.iinfo(dtype)
    return int(info.min), int(info.max)


@given(st.lists(st.integers(-(2**15), 2**15 - 1), min_size=1, max_size=40), st.integers(0, 9999))
def test_step_batch_encoding_matches_protobuf_serialization(coords, first_episode):
    """A StepBatch from racelog's encoder equals protobuf's own serialization of it."""
    from google.protobuf import descriptor_pool, message_factory
    from google.protobuf.descriptor_pb2 import FileDescriptorSet

    from racelog.store import mcapcodec

    pool = descriptor_pool.DescriptorPool()
    for fd in FileDescriptorSet.FromString(mcapcodec.file_descriptor_set()).file:
        pool.Add(fd)
    cls = message_factory.GetMessageClass(pool.FindMessageTypeByName("racelog.StepBatch"))
    n = len(coords)
    cols = {name: np.array(coords) for name in ("x", "y", "vx", "vy", "next_x", "next_y")}
    cols |= {"episode": first_episode + np.arange(n), "step": np.arange(n) % 1000}
    cols |= {"action": np.arange(n) % 9, "ax": np.arange(n) % 3 - 1, "reward": np.ones(n)}
    values = {"run_id": "r", "phase": "eval", **cols}
    want = cls(**{k: (v if isinstance(v, str) else v.tolist()) for k, v in values.items()})
    assert mcapcodec.encode("StepBatch", values) == want.SerializeToString()


def _zeros_steps(rec: Recorder, n: int, episode: int = 0) -> None:
    z = np.zeros(n, dtype=np.int64)
    rec.steps("eval", "a", "NS-ZV-D", episode=np.full(n, episode), step=np.arange(n), x=z, y=z,
              vx=z, vy=z, action=z, ax=z, ay=z, applied_ax=z, applied_ay=z, next_x=z, next_y=z,
              next_vx=z, next_vy=z, reward=np.zeros(n), outcome=z)  # fmt: skip


def test_writer_process_death_is_a_clear_error_and_a_failed_run(tmp_path):
    exited = pytest.raises(RacelogError, match="writing run dies failed: the writer process exited")
    with exited, Recorder(tmp_path, "eval", {}, 0, name="dies", max_rows=1000) as rec:
        _zeros_steps(rec, 1000)
        rec.flush()  # the first part is on disk
        rec._process.kill()
        for i in range(1, 5):
            _zeros_steps(rec, 1000, i)
        rec.flush()
    m = json.loads((tmp_path / "dies" / "run.json").read_text())
    assert m["status"] == "failed" and "writer process exited" in m["error"]
    n = run_query("SELECT count(*) FROM steps", tmp_path)[1][0][0]
    assert n >= 1000 and n % 1000 == 0  # what was written stays readable, in whole parts


def test_runs_share_idle_writer_processes_and_leave_no_hidden_files(tmp_path):
    from racelog.store import writer_process as recording

    with Recorder(tmp_path, "eval", {}, 0, name="first", max_rows=500) as first:
        with Recorder(tmp_path, "eval", {}, 0, name="second", max_rows=500) as second:
            assert first._process.pid != second._process.pid  # open together: one each
            for i in range(4):
                _zeros_steps(first, 300, i)
                _zeros_steps(second, 200, i)
        pid = first._process.pid
    with Recorder(tmp_path, "eval", {}, 0, name="third") as third:
        assert third._process.pid in (pid, second._process.pid)  # an idle one, reused
        _zeros_steps(third, 10)
    counts = dict(run_query("SELECT run_id, count(*) FROM steps GROUP BY run_id", tmp_path)[1])
    assert counts == {"first": 1200, "second": 800, "third": 10}
    for run in ("first", "second", "third"):
        assert not list((tmp_path / run).glob(".*")), "hand-over or temporary files left"
    assert all(p.poll() is None for p in recording._IDLE_WRITERS)


def test_a_forked_process_never_uses_its_parents_writers(tmp_path):
    from racelog.store import writer_process as recording

    Recorder(tmp_path, "eval", {}, 0).close()
    assert recording._IDLE_WRITERS
    pid = os.fork()
    if pid == 0:  # child: the inherited pipes belong to the parent's runs
        os._exit(0 if not recording._IDLE_WRITERS else 1)
    assert os.waitpid(pid, 0)[1] == 0


def test_unknown_column_is_a_clear_error(tmp_path):
    unknown = pytest.raises(RacelogError, match="unknown column 'speed' for table steps")
    with unknown, Recorder(tmp_path, "eval", {}, 0) as rec:
        rec.steps("eval", "a", "NS-ZV-D", episode=np.zeros(3), speed=np.zeros(3))


KILLED_BETWEEN_HANDOVER_AND_SEND = textwrap.dedent("""
    import os, signal, sys
    import numpy as np
    from racelog.store.recorder import Recorder
    rec = Recorder(sys.argv[1], "stress", {}, 0, name="cut", flush_seconds=1e9)
    z = np.zeros(20000, dtype=np.int64)
    rec.steps("eval", "a", "NS-ZV-D", episode=z, step=z, x=z, y=z, vx=z, vy=z,
              action=z, ax=z, ay=z, applied_ax=z, applied_ay=z, next_x=z, next_y=z,
              next_vx=z, next_vy=z, reward=np.zeros(len(z)), outcome=z)
    rec._hand_over()  # the part's files are written; the writer never hears of them
    print(rec._process.pid, flush=True)
    os.kill(os.getpid(), signal.SIGKILL)
""")


def _killed_and_its_writer_gone(script: str, tmp_path: Path) -> None:
    """Run a script that prints its writer's pid and SIGKILLs itself; wait for that writer
    process, left alone, to finish."""
    proc = subprocess.run(
        [sys.executable, "-c", script, str(tmp_path)], capture_output=True, text=True
    )
    assert proc.returncode == -signal.SIGKILL
    _wait_gone(int(proc.stdout.split()[0]))


def _wait_gone(pid: int, limit: float = 600.0) -> None:
    deadline = time.time() + limit
    while time.time() < deadline:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return
        time.sleep(0.05)
    raise AssertionError(f"process {pid} did not finish")


def test_a_part_not_yet_handed_over_at_a_kill_is_written_by_the_orphaned_writer(tmp_path):
    """A kill between writing a part's hand-over files and telling the writer: the writer
    process, left alone, repairs the run (the fault-injection script found such a part)."""
    _killed_and_its_writer_gone(KILLED_BETWEEN_HANDOVER_AND_SEND, tmp_path)
    run = tmp_path / "cut"
    assert not list(run.glob(".columns-*")), "a hand-over was left behind"
    assert run_query("SELECT count(*) FROM steps", tmp_path)[1] == [(20_000,)]
    with open(run / "run.mcap", "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        rows = sum(len(m.episode) for _, _, _, m in reader.iter_decoded_messages())
    assert rows == 20_000
    manifest = json.loads((run / "run.json").read_text())
    assert manifest["status"] == "interrupted" and manifest["counts"]["steps"] == 20_000


KILLED_WITH_PARTS_QUEUED = textwrap.dedent("""
    import os, signal, sys
    import numpy as np
    from racelog.store.recorder import Recorder
    rec = Recorder(sys.argv[1], "stress", {}, 0, name="queued", flush_seconds=1e9)
    z = np.zeros(20000, dtype=np.int64)
    for part in range(2):  # two parts handed over, neither acknowledged yet
        rec.steps("eval", "a", "NS-ZV-D", episode=z + part, step=z, x=z, y=z, vx=z, vy=z,
                  action=z, ax=z, ay=z, applied_ax=z, applied_ay=z, next_x=z, next_y=z,
                  next_vx=z, next_vy=z, reward=np.zeros(len(z)), outcome=z)
        rec._enqueue()
    print(rec._process.pid, flush=True)
    os.kill(os.getpid(), signal.SIGKILL)
""")


def test_parts_handed_over_before_a_kill_are_all_written_and_counted(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-c", KILLED_WITH_PARTS_QUEUED, str(tmp_path)],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == -signal.SIGKILL
    writer = int(proc.stdout.split()[0])
    deadline = time.time() + 600  # a guard against a hang on a loaded machine
    while time.time() < deadline:  # the writer process finishes on its own
        try:
            os.kill(writer, 0)
        except ProcessLookupError:
            break
        time.sleep(0.05)
    else:
        raise AssertionError("the writer process did not finish")
    run = tmp_path / "queued"
    assert not list(run.glob(".columns-*")), "a handed-over part was left unwritten"
    assert run_query("SELECT count(*) FROM steps", tmp_path)[1] == [(40_000,)]
    assert [p.name for p in run.glob("*.mcap")] == ["run.mcap"]
    with open(run / "run.mcap", "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        rows = sum(len(m.episode) for _, _, _, m in reader.iter_decoded_messages())
    assert rows == 40_000
    assert json.loads((run / "run.json").read_text())["counts"]["steps"] == 40_000
    assert "Traceback" not in proc.stderr


def _rows_in_mcap(run: Path) -> int:
    with open(run / "run.mcap", "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        return sum(len(m.episode) for _, _, _, m in reader.iter_decoded_messages())


def _steps(rec, part: int, n: int = 20_000) -> None:
    z = np.full(n, part, dtype=np.int64)
    rec.steps("eval", "a", "NS-ZV-D", episode=z, step=z, x=z, y=z, vx=z, vy=z, action=z,
              ax=z, ay=z, applied_ax=z, applied_ay=z, next_x=z, next_y=z, next_vx=z,
              next_vy=z, reward=np.zeros(n), outcome=np.zeros(n, dtype=np.int64))  # fmt: skip


@pytest.mark.parametrize("write_here_from", [0, 1])
def test_parts_written_by_the_recording_thread_appear_in_order_and_in_the_mcap(
    tmp_path, monkeypatch, write_here_from
):
    """When parts wait in the writer process, the recording thread writes the next one's
    Parquet files itself: every part appears once, in order of parts, in run.mcap too."""
    monkeypatch.setattr(Recorder, "write_here_from", write_here_from)
    seen = []
    original = recorder.commit

    def commit(staged):
        seen.extend(int(final.stem.split("-")[1]) for _, final in staged)
        original(staged)

    monkeypatch.setattr(recorder, "commit", commit)
    with Recorder(tmp_path, "stress", {}, 0, name="here", flush_seconds=1e9, compact=False) as rec:
        for part in range(6):
            _steps(rec, part)
            rec._enqueue()
    run = tmp_path / "here"
    assert seen and seen == sorted(seen)  # the parts this thread renamed, in order
    parts = sorted(p.name for p in (run / "steps").glob("part-*.parquet"))
    assert parts == [f"part-{k:06d}.parquet" for k in range(7)]  # 0: the empty first part
    episodes = run_query("SELECT episode, count(*) FROM steps GROUP BY 1 ORDER BY 1", tmp_path)
    assert episodes[1] == [(k, 20_000) for k in range(6)]
    assert _rows_in_mcap(run) == 120_000 and rec.counts["steps"] == 120_000
    assert not list(run.glob(".columns-*")) and not list(run.glob("*/.*.tmp"))


KILLED_BEFORE_ITS_OWN_PART_IS_IN_PLACE = textwrap.dedent("""
    import os, signal, sys
    import numpy as np
    from racelog.store.recorder import Recorder
    Recorder.write_here_from = 0  # every part: Parquet here, messages in the writer
    rec = Recorder(sys.argv[1], "stress", {}, 0, name="staged", flush_seconds=1e9)
    z = np.zeros(20000, dtype=np.int64)
    rec.steps("eval", "a", "NS-ZV-D", episode=z, step=z, x=z, y=z, vx=z, vy=z,
              action=z, ax=z, ay=z, applied_ax=z, applied_ay=z, next_x=z, next_y=z,
              next_vx=z, next_vy=z, reward=np.zeros(len(z)), outcome=z)
    rec._enqueue()  # staged under hidden names, its messages sent; not yet renamed
    print(rec._process.pid, flush=True)
    os.kill(os.getpid(), signal.SIGKILL)
""")


def test_a_kill_before_the_recording_threads_part_is_in_place_loses_nothing(tmp_path):
    """The part's hand-over files stay until its Parquet files are in place, so the
    orphaned writer's repair writes them (its messages are in run.mcap once)."""
    _killed_and_its_writer_gone(KILLED_BEFORE_ITS_OWN_PART_IS_IN_PLACE, tmp_path)
    run = tmp_path / "staged"
    assert not list(run.glob(".columns-*")) and not list(run.glob("*/.*.tmp"))
    assert run_query("SELECT count(*) FROM steps", tmp_path)[1] == [(20_000,)]
    assert _rows_in_mcap(run) == 20_000
    manifest = json.loads((run / "run.json").read_text())
    assert manifest["status"] == "interrupted" and manifest["counts"]["steps"] == 20_000


def test_a_full_disk_ends_the_run_with_one_line(tmp_path, cli):
    with tmpfs(tmp_path / "disk", "8m") as disk:
        p = cli(
            "eval",
            "--agent",
            "expert",
            "--episodes",
            "10000",
            "--root",
            disk,
            "--name",
            "full",
            timeout=600,  # ends rather than hangs; how fast is benchmarks' business
        )
        assert p.returncode == 1 and "Traceback" not in p.stderr, p.stderr
        last = p.stderr.strip().splitlines()[-1]
        assert last.startswith("racelog: error:") and "No space left on device" in last
        manifest = json.loads((disk / "full" / "run.json").read_text())
        assert manifest["status"] == "failed"
        assert not list((disk / "full").rglob(".*tmp")), "a temporary file was left behind"


def test_a_run_whose_pid_was_reused_is_interrupted_in_runs_and_in_sql(tmp_path):
    """Liveness is the recorded pid and that process's start: a live process that took
    the pid later does not keep a dead writer's run 'running', in `runs` and in SQL."""
    import socket

    from racelog.signals import process_start

    me, started = os.getpid(), process_start(os.getpid())
    assert started and started == process_start(me)
    child = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                           capture_output=True, text=True, check=True)  # fmt: skip
    assert process_start(int(child.stdout)) is None  # gone: /proc cannot tell
    cases = {"alive": started, "reused": started.rsplit(":", 1)[0] + ":1", "unrecorded": None}
    for name, start in cases.items():
        (tmp_path / name).mkdir()
        manifest = {"run_id": name, "status": "running", "host": socket.gethostname(),
                    "pid": me, "pid_start": start, "counts": {}}  # fmt: skip
        (tmp_path / name / "run.json").write_text(json.dumps(manifest))
    want = {"alive": "running", "reused": "interrupted", "unrecorded": "running"}
    assert {m["run_id"]: m["status"] for m in list_runs(tmp_path)} == want
    assert dict(run_query("SELECT run_id, status FROM runs", tmp_path)[1]) == want

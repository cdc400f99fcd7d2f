"""Outside training loops recorded: the gymnasium wrappers and the SB3 callback, with
real gymnasium, real Stable-Baselines3, real Parquet read by DuckDB and real MCAP."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import racelog
from racelog.errors import RacelogError
from racelog.model.env import RacetrackEnv, RacetrackVectorEnv
from racelog.model.oracles import simulator_for
from racelog.model.physics import OUTCOMES
from racelog.model.track import load_map
from racelog.store.queries import run_query

RERUN = Path(sys.executable).with_name("rerun")


def _drive_vector(root, name, n_steps=400, num_envs=8, setting="RS-N", seed=3):
    env = racelog.RecordEpisodes(
        RacetrackVectorEnv(num_envs, "barto-small", setting, max_steps=60), root, name
    )
    rng = np.random.default_rng(seed)
    with env:
        env.reset(seed=seed)
        for _ in range(n_steps):
            env.step(rng.integers(0, 9, num_envs))
    return env


def _drive_single(root, name, n_steps=300, seed=5):
    env = racelog.RecordEpisodes(RacetrackEnv("barto-small", "RS-N", max_steps=60), root, name)
    rng = np.random.default_rng(seed)
    with env:
        env.reset(seed=seed)
        for _ in range(n_steps):
            *_, terminated, truncated, _ = env.step(int(rng.integers(0, 9)))
            if terminated or truncated:
                env.reset()
    return env


def _steps(root, run):
    sql = (
        "SELECT episode, step, x, y, vx, vy, applied_ax, applied_ay, next_x, next_y, next_vx, "
        "next_vy, reward, outcome FROM steps ORDER BY episode, step"
    )
    return run_query(sql, root, [run])[1]


@pytest.mark.parametrize("drive", [_drive_vector, _drive_single], ids=["vector", "single"])
def test_every_recorded_move_is_the_models_move_and_every_episode_is_whole(tmp_path, drive):
    env = drive(tmp_path, "r")
    assert isinstance(
        env, racelog.RecordVectorEpisodes if drive is _drive_vector else racelog.RecordEpisodes
    )
    steps = _steps(tmp_path, "r")
    assert len(steps) == (400 * 8 if drive is _drive_vector else 300)
    sim = simulator_for(load_map("barto-small"))
    s = np.array([r[2:6] for r in steps])
    a = np.array([r[6:8] for r in steps])
    res = sim.step(s, [3 * (ax + 1) + (ay + 1) for ax, ay in a])
    assert (res.states == np.array([r[8:12] for r in steps])).all()  # the simulator's move
    assert [OUTCOMES[o] for o in res.outcome] == [r[13] for r in steps]
    assert np.allclose(res.reward, [r[12] for r in steps])
    episodes = run_query(
        "SELECT episode, start_x, start_y, start_vx, start_vy, outcome, steps, total_reward "
        "FROM episodes ORDER BY episode",
        tmp_path,
        ["r"],
    )[1]
    assert len(episodes) == env.book.done > 10
    by_episode = {}
    for r in steps:
        by_episode.setdefault(r[0], []).append(r)
    for ep, *start, outcome, n, total in episodes:
        rows = by_episode[ep]
        assert [r[1] for r in rows] == list(range(n))  # every step, in order
        assert tuple(rows[0][2:6]) == tuple(start)
        for before, after in zip(rows, rows[1:], strict=False):
            assert tuple(before[8:12]) == tuple(after[2:6])  # one move leads to the next
        last = rows[-1][13]
        assert outcome == ("timeout" if last == "running" else last)
        assert total == (rows[-1][12] if last != "running" else 0.0)
        assert n <= 60
    m = json.loads((tmp_path / "r" / "run.json").read_text())
    assert m["status"] == "finished" and m["kind"] == "gym"
    assert m["config"]["env"]["map"] == "barto-small" and m["counts"]["steps"] == len(steps)
    assert m["episodes_by_phase"] == {"train": len(episodes)}
    curve = run_query("SELECT count(*) FROM metrics WHERE metric = 'mean_return_100'", tmp_path)
    assert curve[1] == [(len(episodes),)]


def test_the_mcap_file_holds_the_rows_the_tables_hold(tmp_path):
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    _drive_vector(tmp_path, "r", n_steps=200)
    counts = {}
    with open(tmp_path / "r" / "run.mcap", "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        for _, channel, _, m in reader.iter_decoded_messages():
            n = len(m.episode) if channel.topic in ("/steps", "/episodes") else len(m.index)
            counts[channel.topic] = counts.get(channel.topic, 0) + n
    sql = (
        "SELECT (SELECT count(*) FROM steps), (SELECT count(*) FROM episodes), "
        "(SELECT count(*) FROM metrics)"
    )
    steps, episodes, metrics = run_query(sql, tmp_path, ["r"])[1][0]
    assert counts == {"/steps": steps, "/episodes": episodes, "/metrics": metrics}


def test_a_failing_or_interrupted_loop_leaves_its_run_failed_or_interrupted(tmp_path):
    for name, error, status in (
        ("bad", ValueError("boom"), "failed"),
        ("cut", KeyboardInterrupt(), "interrupted"),
    ):
        env = racelog.RecordEpisodes(RacetrackEnv("barto-small", "NS-N"), tmp_path, name)
        with pytest.raises(type(error)), env:
            env.reset(seed=0)
            for _ in range(5):
                env.step(4)
            raise error
        m = json.loads((tmp_path / name / "run.json").read_text())
        assert m["status"] == status and m["counts"]["steps"] == 5
    assert "boom" in json.loads((tmp_path / "bad" / "run.json").read_text())["error"]


def test_a_run_left_open_is_closed_interrupted_when_the_process_ends(tmp_path):
    program = (
        "import sys, racelog\n"
        "from racelog.model.env import RacetrackEnv\n"
        "env = racelog.RecordEpisodes(RacetrackEnv('barto-small', 'NS-N'), sys.argv[1], 'open')\n"
        "env.reset(seed=0)\n"
        "env.step(4)\n"
    )
    subprocess.run([sys.executable, "-c", program, str(tmp_path)], check=True)
    m = json.loads((tmp_path / "open" / "run.json").read_text())
    assert m["status"] == "interrupted" and "before the run was closed" in m["error"]


def test_only_racelogs_environments_are_recorded(tmp_path):
    import gymnasium as gym

    with pytest.raises(RacelogError, match="records racelog's environments, not CartPoleEnv"):
        racelog.RecordEpisodes(gym.make("CartPole-v1"), tmp_path)
    assert not any(tmp_path.iterdir())  # no run begun


def test_log_metric_adds_the_learners_own_curve(tmp_path):
    with racelog.RecordEpisodes(RacetrackEnv("barto-small", "NS-N"), tmp_path, "m") as env:
        for i in range(3):
            env.log_metric("my_loss", 1.0 / (i + 1), index=i)
    got = run_query(
        "SELECT index, value FROM metrics WHERE metric = 'my_loss' ORDER BY 1", tmp_path
    )
    assert got[1] == [(0, 1.0), (1, 0.5), (2, 1.0 / 3)]


@pytest.mark.slow
def test_an_sb3_ppo_training_is_recorded_with_metrics_best_final_and_replays(tmp_path, cli):
    import torch
    from stable_baselines3 import PPO

    from racelog.integrations.sb3 import RecordCallback

    torch.set_num_threads(1)
    env = racelog.RecordEpisodes(
        RacetrackEnv("barto-small", "RS-N", max_steps=100), tmp_path, "ppo", kind="ppo", agent="ppo"
    )
    model = PPO("MlpPolicy", env, n_steps=256, batch_size=64, n_epochs=1, seed=0, device="cpu")
    model.learn(1500, callback=RecordCallback())
    m = json.loads((tmp_path / "ppo" / "run.json").read_text())
    assert m["status"] == "finished" and m["learner"] == {"sb3": "PPO"}
    assert m["episodes_by_phase"]["train"] == env.book.done > 100  # a full best window
    assert m["best_episode"] == env.book.best_episode >= 100
    metrics = {r[0] for r in run_query("SELECT DISTINCT metric FROM metrics", tmp_path)[1]}
    assert {"mean_return_100", "train.loss", "train.entropy_loss"} <= metrics
    assert {p.name for p in (tmp_path / "ppo" / "agents").iterdir()} == {"best.zip", "final.zip"}
    ev = cli(
        "eval", "--agent", "ppo:best", "--agent", "ppo:final", "--trust", "--map", "barto-small",
        "--episodes", "20", "--settings", "NS-ZV-D", "--root", tmp_path, "--name", "ev",
    )  # fmt: skip
    assert ev.returncode == 0, ev.stderr
    agents = run_query("SELECT DISTINCT agent FROM episodes ORDER BY 1", tmp_path, ["ev"])[1]
    assert agents == [("ppo:best",), ("ppo:final",)]
    refused = cli("eval", "--agent", "ppo:best", "--map", "barto-small", "--root", tmp_path)
    assert refused.returncode == 2 and "--trust" in refused.stderr
    out = tmp_path / "training.rrd"
    shown = cli("replay", "ppo", "--training", "--root", tmp_path, "--out", out)
    assert shown.returncode == 0, shown.stderr
    assert (
        subprocess.run([str(RERUN), "rrd", "verify", str(out)], capture_output=True).returncode == 0
    )
    episodes = cli(
        "replay",
        "ppo",
        "--phase",
        "train",
        "--limit",
        "2",
        "--root",
        tmp_path,
        "--out",
        tmp_path / "eps",
    )
    assert episodes.returncode == 0, episodes.stderr
    assert len(list((tmp_path / "eps").glob("*.rrd"))) == 2


@pytest.mark.slow
def test_record_sb3_trains_records_and_evaluates_like_racelogs_own_learners(tmp_path, cli):
    args = ["record", "sb3", "--map", "barto-small", "--timesteps", "1200", "--root", tmp_path]
    scratch = tmp_path / "tmp"  # the process's temporary folder: SB3's default logger's
    scratch.mkdir()
    env = {**os.environ, "TMPDIR": str(scratch)}
    p = cli(*args, "--eval-episodes", "20", "--settings", "NS-ZV-D,RS-RV-N", "--name", "a", env=env)
    assert p.returncode == 0, p.stderr
    assert not list(scratch.glob("SB3-*"))  # nothing left outside the root
    assert "agents saved in" in p.stdout and "recorded run a in" in p.stdout
    m = json.loads((tmp_path / "a" / "run.json").read_text())
    assert m["kind"] == "sb3" and m["config"]["sb3"]["algo"] == "PPO" and m["status"] == "finished"
    assert m["training"]["transitions"] >= 1200 and m["training"]["episodes"] > 100
    evaluated = run_query(
        "SELECT agent, count(*) FROM episodes WHERE phase = 'eval' GROUP BY 1 ORDER BY 1",
        tmp_path,
        ["a"],
    )[1]
    assert evaluated == [("a:best", 40), ("a:final", 40), ("expert", 40), ("optimal", 40)]
    again = cli(*args, "--eval-episodes", "0", "--name", "b")  # the same seed: the same run
    assert again.returncode == 0, again.stderr
    sql = (
        "SELECT episode, outcome, steps, start_x, start_y FROM episodes "
        "WHERE phase = 'train' ORDER BY episode"
    )
    assert run_query(sql, tmp_path, ["a"])[1] == run_query(sql, tmp_path, ["b"])[1]
    bad = cli(*args, "--algo", "SAC")
    assert bad.returncode == 2 and bad.stderr.strip() == (
        "racelog: error: sb3.algo must be one of PPO, DQN, A2C, got 'SAC'"
    )

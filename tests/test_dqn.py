import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch
from conftest import RACELOG, interruptible, wait_for

from racelog.agents.networks import QNetwork
from racelog.learners.dqn import BestWindow, DQNConfig, DQNTrainer, ReplayBuffer
from racelog.model.track import load_map
from racelog.store.queries import run_query
from racelog.store.recorder import Recorder

TINY = dict(episodes=150, num_envs=8, learning_starts=50, max_steps=50)
TRAIN_GOALS = "SELECT count(*) FROM episodes WHERE phase = 'train' AND outcome = 'goal'"


def _train(seed, recorder=None, **kw):
    torch.set_num_threads(1)
    cfg = DQNConfig(**{"mode": "NS-N", "seed": seed, **TINY, **kw})
    return DQNTrainer(load_map("barto-small"), cfg).train(recorder)


def test_same_seed_same_run_and_different_seed_differs():
    a, b, c = _train(3), _train(3), _train(4)
    for x, y in zip(a.final.state_dict().values(), b.final.state_dict().values(), strict=True):
        assert torch.equal(x, y)
    assert a.transitions == b.transitions and a.learning_steps == b.learning_steps > 0
    pairs = zip(a.final.state_dict().values(), c.final.state_dict().values(), strict=True)
    assert any(not torch.equal(x, y) for x, y in pairs)


def test_subnormals_are_flushed_only_while_training():
    """The flush-to-zero flag is the thread's: set for the loop, cleared after it, so a
    study's next job in the same worker process computes as in a process of its own."""
    tiny = np.array([1e-40], dtype=np.float32)
    assert (tiny * np.float32(1.0))[0] != 0  # subnormals kept before
    _train(3)
    assert (tiny * np.float32(1.0))[0] != 0 and float(torch.tensor([1e-40]) * 1.0) != 0


@pytest.mark.parametrize("mode", ["NS-N", "RS-D"])
def test_training_is_recorded(tmp_path, mode):
    track = load_map("barto-small")
    with Recorder(tmp_path, "dqn", {}, 0, track, name="t") as rec:
        res = _train(0, rec, mode=mode)
    assert res.episodes_done == TINY["episodes"]
    cols, rows = run_query(
        "SELECT count(*), count(DISTINCT episode), max(episode) FROM episodes "
        "WHERE phase = 'train'",
        tmp_path,
    )
    assert rows == [(150, 150, 149)]
    assert run_query("SELECT count(*) FROM steps", tmp_path)[1] == [(res.transitions,)]
    assert run_query("SELECT sum(steps) FROM episodes", tmp_path)[1] == [(res.transitions,)]
    assert run_query(TRAIN_GOALS, tmp_path)[1] == [(res.goals,)]
    assert (res.goals > 0) == (mode == "RS-D")  # random starts next to the goal line
    names = {r[0] for r in run_query("SELECT DISTINCT metric FROM metrics", tmp_path)[1]}
    assert {"epsilon", "mean_return_100"} <= names
    eps = run_query("SELECT value FROM metrics WHERE metric = 'epsilon' ORDER BY index", tmp_path)[
        1
    ]
    assert eps[0][0] == pytest.approx(0.999) and eps[-1][0] == pytest.approx(0.999**150)
    curve = run_query("training_curve", tmp_path)[1]
    assert len(curve) == 150


def test_exploring_starts_are_recorded_as_random_starts_and_not_judged(tmp_path):
    """explore_starts=0.5 from the start line: about half the training episodes start on
    random cells and are recorded as RS-D; `best`'s window (here holding every episode)
    averages only the NS-D episodes' discounted returns."""
    track = load_map("barto-small")
    with Recorder(tmp_path, "dqn", {}, 0, track, name="t") as rec:
        res = _train(0, rec, mode="NS-D", explore_starts=0.5, best_window=1000)
    by = dict(
        (r[0], r[1:])
        for r in run_query(
            "SELECT setting, count(*), avg(discounted_return), sum((outcome = 'goal')::int) "
            "FROM episodes WHERE phase = 'train' GROUP BY setting",
            tmp_path,
        )[1]
    )
    assert set(by) == {"NS-D", "RS-D"} and by["NS-D"][0] + by["RS-D"][0] == 150
    assert 50 <= by["RS-D"][0] <= 100
    assert by["RS-D"][2] > 0 and res.goals == by["RS-D"][2] + by["NS-D"][2]
    start_line = {tuple(c) for c in track.start_cells.tolist()}
    starts = run_query(
        "SELECT setting, start_x, start_y FROM episodes WHERE phase = 'train'", tmp_path
    )[1]
    assert all(((x, y) in start_line) == (s == "NS-D") for s, x, y in starts if s == "NS-D")
    assert any((x, y) not in start_line for s, x, y in starts if s == "RS-D")
    last = run_query(
        "SELECT value FROM metrics WHERE metric = 'mean_return_100' ORDER BY index DESC LIMIT 1",
        tmp_path,
    )[1][0][0]
    assert last == pytest.approx(by["NS-D"][1])
    steps = run_query(
        "SELECT s.setting = e.setting, count(*) FROM steps s JOIN episodes e "
        "USING (phase, episode) GROUP BY 1",
        tmp_path,
    )[1]
    assert steps == [(True, res.transitions)]


def test_progress_reports_the_goal_rate_of_the_window():
    calls = []
    cfg = DQNConfig(mode="RS-D", seed=0, best_window=1000, **TINY)  # the window holds every episode
    res = DQNTrainer(load_map("barto-small"), cfg).train(progress=lambda *a: calls.append(a))
    assert sum(c[0] for c in calls) == res.episodes_done == 150
    assert res.goals > 0 and calls[-1][3] == pytest.approx(res.goals / 150)
    assert calls[-1][1] == pytest.approx(0.999**150)


def test_best_is_the_highest_running_mean(tmp_path):
    res = _train(1, best_window=20)
    assert res.best_episode >= 20
    assert np.isfinite(res.best_mean_return)


def test_best_window_by_hand():
    """Window of 3: three goals from far away, then goal, crash, goal from near by."""
    window = BestWindow(3)
    returns = [30, 30, 30, 99, -10, 99, 99, 99, 30]
    # window means from the third on: 30, 53, 39.7, 62.7, 62.7, 99, 76
    got = [window.add(g) for g in returns]
    assert got == [False, False, True, True, False, True, False, True, False]
    assert window.best == pytest.approx(99.0)
    assert window.mean == pytest.approx(76.0)


def test_replay_buffer_wraps():
    buf = ReplayBuffer(5)
    obs = np.arange(7 * 15, dtype=np.float32).reshape(7, 15)
    buf.add(obs[:4], np.arange(4), np.zeros(4), obs[:4], np.zeros(4))
    assert len(buf) == 4
    buf.add(obs[4:], np.arange(4, 7), np.ones(3), obs[4:], np.ones(3))
    assert len(buf) == 5 and buf.pos == 2
    assert buf.action.tolist() == [5, 6, 2, 3, 4]


@pytest.mark.slow
def test_record_dqn_end_to_end_then_eval_saved_agent(tmp_path, cli):
    root = str(tmp_path)
    p = cli(
        "record",
        "dqn",
        "--map",
        "barto-small",
        "--episodes",
        "200",
        "--eval-episodes",
        "30",
        "--root",
        root,
        "--name",
        "e2e",
        "--num-envs",
        "16",
    )
    assert p.returncode == 0, p.stderr
    assert "goal_rate" in p.stdout and "recorded run e2e" in p.stdout
    m = json.loads((tmp_path / "e2e" / "run.json").read_text())
    assert m["status"] == "finished" and m["training"]["episodes"] == 200
    assert run_query(TRAIN_GOALS, tmp_path)[1] == [(m["training"]["goal_episodes"],)]
    assert f"{m['training']['goal_episodes']:,} of them reached the goal" in p.stdout
    assert ("no training episode reached the goal" in p.stdout) == (
        m["training"]["goal_episodes"] == 0
    )
    assert (tmp_path / "e2e" / "agents" / "best.pt").is_file()
    agents = {
        r[0]
        for r in run_query("SELECT DISTINCT agent FROM episodes WHERE phase = 'eval'", tmp_path)[1]
    }
    assert agents == {"e2e:best", "e2e:final", "expert", "optimal"}
    p = cli("replay", "e2e", "--root", root, "--training")
    assert p.returncode == 0, p.stderr
    import rerun.chunk as rrc

    paths = {
        c.entity_path for c in rrc.RrdReader(tmp_path / "e2e" / "replays" / "training.rrd").stream()
    }
    assert {"/training/mean_return_100/dqn", "/training/epsilon/dqn"} <= paths
    p = cli(
        "eval",
        "--agent",
        "e2e:best",
        "--map",
        "barto-small",
        "--episodes",
        "20",
        "--settings",
        "NS-ZV-D",
        "--root",
        root,
        "--name",
        "again",
    )
    assert p.returncode == 0, p.stderr
    p = cli(
        "eval",
        "--agent",
        "e2e:best",
        "--map",
        "barto-big",
        "--episodes",
        "20",
        "--root",
        root,
        "--name",
        "wrongmap",
    )
    assert p.returncode == 2 and "trained on map 'barto-small'" in p.stderr
    assert not (tmp_path / "wrongmap").exists()


@pytest.mark.parametrize(
    "args, message",
    [
        (["record", "dqn", "--mode", "XX-N"], "unknown setting 'XX-N'"),
        (["record", "dqn", "--mode", "NS-ZV-N"], "unknown mode 'NS-ZV-N'"),
        (["record", "dqn", "--episodes", "-5"], "episodes must be positive"),
        (["record", "dqn", "--set", "explore_starts=1"], "explore_starts must be in [0, 1)"),
        (["record", "dqn", "--map", "nowhere"], "nowhere: no such map"),
        (["eval", "--agent", "nobody"], "unknown agent 'nobody'"),
        (["eval", "--agent", "expert", "--settings", "NS-ZV-Q"], "unknown setting 'NS-ZV-Q'"),
        (
            ["eval", "--agent", "expert", "--episodes", "0", "--no-exact"],
            "episodes must be positive",
        ),
        (["eval", "--agent", "expert", "--noise", "2"], "noise must be in [0, 1), got 2.0"),
        (["record", "dqn", "--noise", "-0.1"], "noise must be in [0, 1), got -0.1"),
        (["eval", "--agent", "expert", "--speed-bound", "1000"], "speed bound must be in [1, 33]"),
        (["record", "dqn", "--speed-bound", "0"], "speed bound must be in [1, 33]"),
        (["record", "dqn", "--map", "BIG"], "is too large: its move table would take 6.5 GiB"),
        (["eval", "--agent", "random", "--map", "BIG"], "is too large"),
        (["study", "--jobs", "1000"], "jobs must be in [1, "),
        (["record", "dqn", "--seeds", ""], "argument --seeds: an empty value"),
        (["record", "dqn", "--seeds=", "0"], "argument --seeds: an empty value"),
        (["record", "dqn", "--seeds", "0-99999"], "at most 100 seeds in one command"),
        (["record", "dqn", "--seeds", "0,3-1"], "seeds are like 0-4 or 0,2,5, got '0,3-1'"),
        (["record", "dqn", "--seeds", "2147483647-2147483648"], "a seed is in [0, 2147483647]"),
        (["record", "dqn", "--resume", ""], "argument --resume: an empty value"),
        (["eval", "--agent", "expert", "--agent", "expert"], "agent 'expert' is given twice"),
        (["eval", "--agent", " "], "an empty agent"),
        (["eval", "--agent", "expert", "--tag", "a=b\nc"], "1-80 printable characters"),
    ],
)
def test_bad_input_is_one_line_and_leaves_no_run(tmp_path, args, message, cli):
    if "BIG" in args:  # a 600 x 600 map: 360 KB of text, a 6.5 GiB move table
        big = tmp_path.parent / f"{tmp_path.name}-big.track"
        big.write_text("dim: 600 600\n" + "s" + "." * 598 + "g\n" + ("." * 600 + "\n") * 599)
        args = [str(big) if a == "BIG" else a for a in args]
    p = cli(*args, "--root", str(tmp_path))
    assert p.returncode == 2, p.stderr
    assert p.stderr.strip().splitlines() == [p.stderr.strip()] and message in p.stderr
    assert not any(tmp_path.iterdir())


@pytest.mark.slow
def test_ctrl_c_during_training_keeps_data_and_agents(tmp_path):
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "racelog.cli",
            "record",
            "dqn",
            "--map",
            "barto-small",
            "--episodes",
            "100000",
            "--root",
            str(tmp_path),
            "--name",
            "cc",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=interruptible,
    )
    wait_for(lambda: len(list((tmp_path / "cc").glob("episodes/part-*.parquet"))) >= 2, proc)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    m = json.loads((tmp_path / "cc" / "run.json").read_text())
    assert m["status"] == "interrupted"
    assert (tmp_path / "cc" / "agents" / "final.pt").is_file()
    n = run_query("SELECT count(*) FROM episodes", tmp_path)[1][0][0]
    assert n == m["counts"]["episodes"] > 0


def test_hand_written_gradient_matches_autograd():
    from racelog.learners.dqn import _layers, mlp_mse_grads

    torch.manual_seed(0)
    net = QNetwork(33.0)
    params = list(net.parameters())
    obs = torch.rand(64, 15) * 30
    act = torch.randint(0, 9, (64,))
    target = torch.randn(64) * 10
    q = net(obs).gather(1, act[:, None])[:, 0]
    loss = torch.nn.functional.mse_loss(q, target)
    expected = torch.autograd.grad(loss, params)
    grads = [torch.full_like(p, float("nan")) for p in params]
    with torch.no_grad():
        err = mlp_mse_grads(*_layers(net), obs / 33.0, act, target, grads)
    assert float((err * err).mean()) == pytest.approx(loss.item(), rel=1e-5)
    for g, want in zip(grads, expected, strict=True):
        assert torch.allclose(g, want, atol=1e-6, rtol=1e-4)


def test_flat_adam_matches_torch_adam():
    """FlatAdam on flattened parameters follows torch.optim.Adam step for step."""
    from racelog.learners.dqn import FlatAdam, flatten_parameters, views_like

    torch.manual_seed(1)
    ours, ref = QNetwork(33.0), QNetwork(33.0)
    ref.load_state_dict(ours.state_dict())
    start = [p.detach().clone() for p in ours.parameters()]
    opt = FlatAdam(flatten_parameters(ours), lr=1e-2)
    grads = views_like(opt.grad, [p.shape for p in ours.parameters()])
    ref_opt = torch.optim.Adam(ref.parameters(), lr=1e-2, foreach=False)
    for _ in range(5):
        gs = [torch.randn_like(p) for p in ref.parameters()]
        for view, p, g in zip(grads, ref.parameters(), gs, strict=True):
            view.copy_(g)
            p.grad = g.clone()
        opt.step()
        ref_opt.step()
    for a, b in zip(ours.parameters(), ref.parameters(), strict=True):
        assert torch.allclose(a, b, atol=1e-7, rtol=1e-6)
    moved = [
        float((a.detach() - b).abs().max()) for a, b in zip(ours.parameters(), start, strict=True)
    ]
    assert min(moved) > 1e-3  # five steps of lr 1e-2 moved every parameter tensor


@pytest.mark.parametrize("max_idle, max_steps, want", [(7, 50, 7), (100, 30, 30)])
def test_a_car_at_rest_ends_its_training_episode(tmp_path, max_idle, max_steps, want):
    """A policy that always idles from zero velocity: episodes end after max_idle steps at
    rest (or at the step cap, whichever comes first), as timeouts, never terminal."""
    torch.set_num_threads(1)
    cfg = DQNConfig(
        mode="NS-N", episodes=40, num_envs=8, eps_start=0.0, eps_end=0.0,
        learning_starts=10**9, max_idle=max_idle, max_steps=max_steps,
    )  # fmt: skip
    trainer = DQNTrainer(load_map("barto-small"), cfg)
    with torch.no_grad():
        trainer.q.net[-1].bias[4] = 1e6  # action 4 = (0, 0)
    with Recorder(tmp_path, "dqn", {}, 0, load_map("barto-small"), name="idle") as rec:
        res = trainer.train(rec)
    assert res.transitions == 40 * want
    rows = run_query("SELECT DISTINCT steps, outcome FROM episodes", tmp_path)[1]
    assert rows == [(want, "timeout")]
    moved = run_query("SELECT count(*) FROM steps WHERE x != next_x OR y != next_y", tmp_path)
    assert moved[1] == [(0,)]


# --- checkpoints and resume -------------------------------------------------------------


class _Stop(Exception):
    pass


def _weights(result):
    return [t.clone() for net in (result.final, result.best) for t in net.state_dict().values()]


@pytest.mark.parametrize(
    "mode, shaping, explore", [("RS-N", "none", 0.0), ("NS-D", "value", 0.0), ("NS-N", "none", 0.5)]
)
def test_a_restored_checkpoint_continues_to_the_uninterrupted_result(
    tmp_path, mode, shaping, explore
):
    """Train straight through; train again, stop after the checkpoint at 60 episodes, and
    continue a fresh trainer from the file: the same networks, counters and `best`."""
    from racelog.learners import checkpoints

    torch.set_num_threads(1)
    cfg = DQNConfig(mode=mode, seed=5, shaping=shaping, explore_starts=explore, log_every=3, **TINY)
    track = load_map("barto-small")
    straight = DQNTrainer(track, cfg).train()
    saver = checkpoints.Checkpoints(tmp_path, every=60)

    def stop_after_checkpoint(trainer, loop):
        saver(trainer, loop)
        if saver.written:
            raise _Stop

    with pytest.raises(_Stop):
        DQNTrainer(track, cfg).train(callbacks=[stop_after_checkpoint])
    path = checkpoints.latest(tmp_path)
    assert path is not None and len(list(tmp_path.iterdir())) == 1  # no temporary left
    meta, arrays = checkpoints.read(path)
    assert 60 <= meta["done"] < TINY["episodes"]
    again = DQNTrainer(track, cfg)
    resumed = again.train(loop=again.restore(meta, arrays))
    for a, b in zip(_weights(straight), _weights(resumed), strict=True):
        assert torch.equal(a, b)
    for field in ("episodes_done", "transitions", "learning_steps", "best_episode", "goals"):
        assert getattr(resumed, field) == getattr(straight, field), field
    assert resumed.best_mean_return == straight.best_mean_return


def test_a_checkpoint_refuses_another_config(tmp_path):
    from racelog.learners import checkpoints

    track = load_map("barto-small")
    cfg = DQNConfig(mode="RS-N", seed=0, **TINY)
    trainer = DQNTrainer(track, cfg)
    loop = trainer.start()
    checkpoints.write(tmp_path, 0, *trainer.state(loop))
    other = DQNTrainer(track, DQNConfig(mode="RS-N", seed=1, **TINY))
    with pytest.raises(ValueError, match="another DQN config"):
        other.restore(*checkpoints.read(checkpoints.latest(tmp_path)))


def test_a_checkpoint_from_before_exploring_starts_still_restores(tmp_path):
    """A checkpoint written without the explore_starts field and the explored slots (as
    before they existed) restores into a trainer with the default config."""
    from racelog.learners import checkpoints

    track = load_map("barto-small")
    cfg = DQNConfig(mode="NS-N", seed=0, **TINY)
    trainer = DQNTrainer(track, cfg)
    loop = trainer.start()
    meta, arrays = trainer.state(loop)
    del meta["config"]["explore_starts"], arrays["explored"]
    checkpoints.write(tmp_path, 0, meta, arrays)
    restored = DQNTrainer(track, cfg).restore(*checkpoints.read(checkpoints.latest(tmp_path)))
    assert not restored.explored.any() and np.array_equal(restored.states, loop.states)


def test_checkpoints_keep_only_the_newest(tmp_path):
    from racelog.learners import checkpoints

    cfg = DQNConfig(mode="RS-N", seed=0, **TINY)
    saver = checkpoints.Checkpoints(tmp_path, every=40)
    DQNTrainer(load_map("barto-small"), cfg).train(callbacks=[saver])
    assert saver.written == 3  # after 40, 80 and 120 of the 150 episodes
    (left,) = tmp_path.iterdir()
    assert checkpoints.read(left)[0]["done"] >= 120


@pytest.mark.parametrize("mode, log_every", [("RS-D", 5), ("NS-N", 1)])
def test_learning_signals_are_logged_every_n_learning_steps(tmp_path, mode, log_every):
    """Also when several are taken between two finished episodes (NS-N: long episodes)."""
    track = load_map("barto-small")
    with Recorder(tmp_path, "dqn", {}, 0, track, name="t") as rec:
        res = _train(0, rec, mode=mode, log_every=log_every)
    sql = (
        "SELECT metric, count(*), min(value), max(value) FROM metrics "
        "WHERE metric IN ('learning_step', 'loss', 'q_mean', 'q_max', 'td_error') GROUP BY metric"
    )
    rows = {r[0]: r[1:] for r in run_query(sql, tmp_path)[1]}
    n = res.learning_steps // log_every
    assert n > 3 and {m: r[0] for m, r in rows.items()} == dict.fromkeys(
        ("learning_step", "loss", "q_mean", "q_max", "td_error"), n
    )
    assert rows["learning_step"][1:] == (log_every, log_every * n)
    assert rows["loss"][1] >= 0 and rows["td_error"][1] >= 0
    assert rows["q_max"][1] >= rows["q_mean"][1]


def _rows(root, run_id: str, table: str) -> list[tuple]:
    """A run's rows without its run id (agent labels RUN:NAME reduced to NAME), sorted."""
    import duckdb

    files = f"{root}/{run_id}/{table}/*.parquet"
    sql = (
        f"SELECT * EXCLUDE (run_id, agent), replace(agent, '{run_id}:', '') AS agent "
        f"FROM read_parquet('{files}')"
    )
    return sorted(duckdb.connect().execute(sql).fetchall(), key=repr)


def _mcap_episodes(root, run_id: str) -> list[tuple]:
    """A run's episode rows as its run.mcap holds them (read with mcap's reader), sorted."""
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    rows = []
    with open(root / run_id / "run.mcap", "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        for *_, m in reader.iter_decoded_messages(topics=["/episodes"]):
            agent = m.agent.replace(f"{run_id}:", "")
            columns = zip(m.episode, m.outcome, m.steps, strict=True)
            rows += [(m.phase, agent, m.setting, *r) for r in columns]
    return sorted(rows)


def _assert_same_run(root, run: str, other: str) -> None:
    """The same agent files (bytes), episode and step rows and MCAP episodes."""
    for agent in ("best.pt", "final.pt"):
        theirs = (root / other / "agents" / agent).read_bytes()
        assert theirs == (root / run / "agents" / agent).read_bytes(), agent
    for table in ("episodes", "steps"):
        assert _rows(root, run, table) == _rows(root, other, table), table
    assert _mcap_episodes(root, run) == _mcap_episodes(root, other)


def test_a_run_killed_with_sigkill_resumes_to_the_uninterrupted_result(tmp_path, cli):
    """`record dqn` killed with SIGKILL after its second checkpoint, then `--resume`: the
    same best.pt and final.pt bytes, the same episode and step rows, counts and status."""

    root = tmp_path / "rec"
    args = [
        "record", "dqn", "--map", "barto-small", "--mode", "RS-N", "--episodes", "1500",
        "--eval-episodes", "20", "--settings", "NS-ZV-N,RS-RV-D", "--root", root,
        "--set", "checkpoint_every=300", "--seed", "2",
    ]  # fmt: skip
    assert cli(*args, "--name", "whole").returncode == 0
    proc = subprocess.Popen([*RACELOG, *map(str, args), "--name", "cut"], stderr=subprocess.DEVNULL)
    folder = root / "cut" / "checkpoints"

    def second_checkpoint() -> bool:  # episode 600
        return any(p.stem[5:].isdigit() and int(p.stem[5:]) >= 600 for p in folder.glob("ckpt-*"))

    wait_for(second_checkpoint, proc)
    time.sleep(0.2)  # recording goes on past the checkpoint: those rows must be dropped
    proc.kill()
    proc.wait()
    assert cli("runs", "--root", root).stdout.count("interrupted") == 1
    res = cli("record", "dqn", "--resume", "cut", "--root", root)
    assert res.returncode == 0, res.stderr
    assert "resumed run cut from its checkpoint at episode" in res.stdout
    _assert_same_run(root, "cut", "whole")
    assert len(_mcap_episodes(root, "whole")) == len(_rows(root, "whole", "episodes"))
    listed = {
        line.split()[0]: line.split() for line in cli("runs", "--root", root).stdout.splitlines()
    }
    for run in ("whole", "cut"):  # training and evaluation episodes apart, resumed or not
        sql = "SELECT phase, count(*) FROM episodes GROUP BY phase"
        phases = dict(run_query(sql, root, [run])[1])
        assert phases["train"] == 1500 and phases["eval"] > 0
        assert json.loads((root / run / "run.json").read_text())["episodes_by_phase"] == phases
        assert listed[run][3:5] == [str(phases["train"]), str(phases["eval"])]
    whole, cut = (json.loads((root / r / "run.json").read_text()) for r in ("whole", "cut"))
    assert cut["status"] == "finished" and len(cut["resumed"]) == 1
    assert cut["counts"]["episodes"] == whole["counts"]["episodes"]
    assert cut["counts"]["steps"] == whole["counts"]["steps"]
    assert not list((root / "cut").glob(".*"))
    assert not (root / "cut" / "checkpoints").exists()  # a finished run keeps none
    # A finished run is not resumed again; a run without checkpoints cannot be; nor can
    # --resume take settings of its own.
    again = cli("record", "dqn", "--resume", "cut", "--root", root)
    assert again.returncode == 2 and "nothing to resume" in again.stderr
    assert "Traceback" not in again.stderr and again.stderr.count("\n") == 1
    mixed = cli("record", "dqn", "--resume", "cut", "--root", root, "--episodes", "5")
    assert mixed.returncode == 2 and "drop --episodes" in mixed.stderr
    missing = cli("record", "dqn", "--resume", "nope", "--root", root)
    assert missing.returncode == 2 and "no run 'nope'" in missing.stderr


def test_a_run_cut_before_its_first_checkpoint_resumes_from_the_start(tmp_path, cli):
    """Ctrl-C before the first checkpoint: the message names the command that continues
    it, and --resume records it again from the start under its name, to the rows and
    agents of an uncut run."""
    root = tmp_path / "rec"
    args = [
        "record", "dqn", "--map", "barto-small", "--mode", "RS-N", "--episodes", "2000",
        "--eval-episodes", "20", "--settings", "NS-ZV-N", "--root", root, "--seed", "3",
    ]  # fmt: skip
    assert cli(*args, "--name", "whole").returncode == 0
    proc = subprocess.Popen(
        [*RACELOG, *map(str, args), "--name", "early"],
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=interruptible,
    )
    wait_for(lambda: list((root / "early" / "steps").glob("part-000001.parquet")), proc)
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=60) == 130
    last = proc.stderr.read().strip().splitlines()[-1]
    assert (
        last
        == f"racelog: interrupted; continue with: racelog record dqn --resume early --root {root}"
    )
    assert not (root / "early" / "checkpoints").exists() or not list(
        (root / "early" / "checkpoints").glob("*.npz")
    )
    res = cli("record", "dqn", "--resume", "early", "--root", root)
    assert res.returncode == 0, res.stderr
    assert "resumed run early from the start (no checkpoint)" in res.stdout
    _assert_same_run(root, "early", "whole")


def test_sigterm_closes_the_run_like_ctrl_c(tmp_path):
    """SIGTERM (what `kill` and schedulers send): exit 143, the run closed as interrupted
    with every buffered row written and counted."""
    root = tmp_path / "rec"
    args = ["record", "dqn", "--map", "barto-small", "--episodes", "100000", "--root", root]
    proc = subprocess.Popen(
        [*RACELOG, *map(str, args), "--name", "t"], stderr=subprocess.PIPE, text=True
    )
    wait_for((root / "t" / "steps" / "part-000002.parquet").is_file, proc)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=30) == 143
    last = proc.stderr.read().strip().splitlines()[-1]
    assert (
        last == f"racelog: terminated; continue with: racelog record dqn --resume t --root {root}"
    )
    manifest = json.loads((root / "t" / "run.json").read_text())
    assert manifest["status"] == "interrupted" and manifest["finished_at"]
    counted = run_query("SELECT count(*) FROM steps", root)[1][0][0]
    assert counted == manifest["counts"]["steps"] > 0


@pytest.mark.parametrize("double", [False, True])
def test_learning_step_loss_is_the_textbook_target_and_double_dqn_changes_it(double):
    """One learn() on a random replay buffer: its logged loss is the MSE against
    r + discount * Q_target(s', a') with a' = argmax Q_target (DQN) or argmax Q_online
    (Double DQN), both computed here with the networks as modules."""
    import copy

    torch.manual_seed(0)
    cfg = DQNConfig(mode="RS-N", log_every=1, double_dqn=double, buffer_size=2000)
    trainer = DQNTrainer(load_map("barto-small"), cfg)
    rng = np.random.default_rng(3)
    n = 2000
    trainer.buffer.add(
        rng.random((n, 15), dtype=np.float32),
        rng.integers(0, 9, n),
        rng.normal(size=n) * 10,
        rng.random((n, 15), dtype=np.float32),
        np.where(rng.random(n) < 0.1, 0.0, 0.99),
    )
    with torch.no_grad():  # a target network unlike the online one
        for p in trainer.target.parameters():
            p.add_(torch.randn_like(p) * 0.5)
    sampler = copy.deepcopy(trainer.rng)
    obs, nxt, act, rew, disc = trainer.buffer.sample(sampler, cfg.batch_size)
    scale = float(trainer.q.input_scale)
    with torch.no_grad():
        q_target_next = trainer.target(nxt * scale)
        online_next = trainer.q(nxt * scale).argmax(dim=1, keepdim=True)
        target_next = q_target_next.amax(dim=1)
        double_next = q_target_next.gather(1, online_next)[:, 0]
        q = trainer.q(obs * scale).gather(1, act[:, None])[:, 0]
    want = {
        False: torch.mean((q - (rew + disc * target_next)) ** 2).item(),
        True: torch.mean((q - (rew + disc * double_next)) ** 2).item(),
    }
    assert abs(want[True] - want[False]) > 1e-3 * want[False]  # the two targets differ here
    trainer.learn()
    ((_, loss, *_),) = trainer.signals
    assert loss == pytest.approx(want[double], rel=1e-4)


def test_record_with_seeds_makes_a_run_per_seed_and_the_goal_rate_across_them(tmp_path, cli):
    root = tmp_path / "rec"
    args = ["record", "dqn", "--map", "barto-small", "--episodes", "200", "--eval-episodes"]
    args += ["60", "--settings", "RS-ZV-D", "--root", root, "--name", "two"]
    res = cli(*args, "--seeds", "3,5")
    assert res.returncode == 0, res.stderr
    runs = {}
    for seed in (3, 5):
        m = json.loads((root / f"two-s{seed}" / "run.json").read_text())
        assert m["seed"] == seed and m["config"]["dqn"]["seed"] == seed
        assert m["tags"] == {"seeds": "two"}
        runs[seed] = m
    rates = {
        seed: run_query(
            "SELECT avg((outcome = 'goal')::INT) FROM episodes WHERE phase = 'eval' "
            f"AND agent = 'expert' AND run_id = 'two-s{seed}'",
            root,
        )[1][0][0]
        for seed in (3, 5)
    }
    line = next(x for x in res.stdout.splitlines() if x.startswith("expert "))
    assert float(line.split()[3]) == pytest.approx(np.mean(list(rates.values())), abs=5e-5)
    both = cli(*args, "--seeds", "0-1", "--seed", "2")
    assert both.returncode == 2 and "--seed or --seeds" in both.stderr


def test_a_dead_writer_whose_pid_is_reused_does_not_block_the_resume_or_repair(tmp_path, cli):
    from racelog.signals import process_start
    from racelog.store.runs import writer_alive

    me = os.getpid()  # a live process that is not a run's writer
    assert writer_alive({"writer_pid": me, "writer_pid_start": process_start(me)})
    assert not writer_alive({"writer_pid": me, "writer_pid_start": "another-boot:1"})
    root = tmp_path / "rec"
    args = ["record", "dqn", "--map", "barto-small", "--mode", "RS-N", "--episodes", "8000",
            "--eval-episodes", "0", "--root", root, "--name", "cut"]  # fmt: skip
    proc = subprocess.Popen([*RACELOG, *map(str, args)], stderr=subprocess.DEVNULL,
                            preexec_fn=interruptible)  # fmt: skip
    wait_for(lambda: list((root / "cut" / "steps").glob("part-000001.parquet")), proc)
    proc.kill()  # a SIGKILL: the run stays 'running' on disk, its writer finishes and ends
    proc.wait()
    path = root / "cut" / "run.json"
    wait_for(lambda: not writer_alive(json.loads(path.read_text())), None)
    m = json.loads(path.read_text())
    assert isinstance(m["writer_pid_start"], str)  # recorded beside writer_pid
    # the writer's pid now belongs to a live process that is not the writer (this one)
    path.write_text(json.dumps(m | {"writer_pid": me, "writer_pid_start": "another-boot:1"}))
    res = cli("repair", "cut", "--root", root)
    assert res.returncode == 0 and "still writing" not in res.stderr, res.stderr

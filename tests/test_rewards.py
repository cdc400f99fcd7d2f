"""DQN's training reward: the paper's by default, the options worked by hand, and what is
recorded stays the paper's."""

import json

import numpy as np
import pytest

from racelog.learners.configs import DQNConfig
from racelog.learners.rewards import TrainingReward
from racelog.model.oracles import oracle_for
from racelog.model.physics import CRASH, GOAL_REACHED, RUNNING, Simulator
from racelog.model.track import load_map

SMALL = load_map("barto-small")


def test_the_default_is_the_papers_reward():
    r = TrainingReward(SMALL, DQNConfig())
    assert r.is_paper
    s = np.array([[0, 5, 0, 0]] * 3)
    assert r(s, s, np.array([RUNNING, GOAL_REACHED, CRASH])).tolist() == [0.0, 100.0, -50.0]
    assert not TrainingReward(SMALL, DQNConfig(reward_step=-1)).is_paper


def test_step_and_rest_rewards_by_hand():
    r = TrainingReward(SMALL, DQNConfig(reward_step=-1.0, reward_rest=-2.0, reward_goal=10.0))
    s = np.array([[3, 5, 1, 0], [3, 5, 0, 0], [3, 5, 1, 0]])
    nxt = np.array([[4, 5, 1, 0], [3, 5, 0, 0], [9, 5, 6, 0]])  # moving, at rest, at the goal
    got = r(s, nxt, np.array([RUNNING, RUNNING, GOAL_REACHED]))
    assert got.tolist() == [-1.0, -3.0, 10.0]


def test_distance_shaping_by_hand_along_the_experts_race():
    cfg = DQNConfig(shaping="distance", shaping_scale=2.0)
    r = TrainingReward(SMALL, cfg)
    oracle, sim = oracle_for(SMALL, 5, 0.1), Simulator(SMALL)
    state = np.array([[int(SMALL.start_cells[0][0]), int(SMALL.start_cells[0][1]), 0, 0]])
    d = int(oracle.steps_to_goal(state)[0])
    for k in range(d):  # each optimal move brings the goal one move closer
        res = sim.step(state, oracle.expert_actions(state))
        got = r(state, res.states, res.outcome)[0]
        if k < d - 1:
            assert res.outcome[0] == RUNNING
            assert got == pytest.approx(0.99 * -2.0 * (d - k - 1) + 2.0 * (d - k))
        else:  # Phi(terminal) = 0: the goal move gets the goal reward plus Phi(s) removed
            assert res.outcome[0] == GOAL_REACHED and got == pytest.approx(100.0 + 2.0 * 1)
        state = res.states


def test_goal_probability_shaping_is_its_potential_difference():
    r = TrainingReward(SMALL, DQNConfig(shaping="goal_prob"))
    oracle = oracle_for(SMALL, 5, 0.1)
    s = np.array([[3, 5, 0, 0]])
    nxt = np.array([[4, 5, 1, 0]])
    expect = 0.99 * 100 * oracle.goal_probability(nxt)[0] - 100 * oracle.goal_probability(s)[0]
    assert r(s, nxt, np.array([RUNNING]))[0] == pytest.approx(expect)


@pytest.mark.slow
def test_a_shaped_run_records_the_papers_reward_and_its_own(tmp_path, cli):
    p = cli(
        "record",
        "dqn",
        "--map",
        "barto-small",
        "--mode",
        "RS-N",
        "--episodes",
        "200",
        "--eval-episodes",
        "0",
        "--set",
        "shaping=distance",
        "--set",
        "reward_step=-1",
        "--name",
        "s",
        "--root",
        tmp_path,
    )
    assert p.returncode == 0, p.stderr
    import racelog

    run = racelog.open_run("s", root=tmp_path)
    episodes = run.sql("SELECT outcome, total_reward FROM episodes").to_pylist()
    paper = {"goal": 100.0, "crash": -50.0, "timeout": 0.0}
    assert all(e["total_reward"] == paper[e["outcome"]] for e in episodes)
    steps = run.sql("SELECT DISTINCT reward FROM steps").column("reward").to_pylist()
    assert set(steps) <= {0.0, 100.0, -50.0}
    train = run.sql("SELECT count(*) AS n FROM metrics WHERE metric = 'train_reward'")
    assert train.column("n")[0].as_py() == 200
    assert json.loads((tmp_path / "s" / "run.json").read_text())["config"]["dqn"]["shaping"] == (
        "distance"
    )
    bad = cli("record", "dqn", "--set", "shaping=magic", "--root", tmp_path)
    assert bad.returncode == 2 and "unknown shaping 'magic'" in bad.stderr


def test_value_shaping_pays_nothing_along_an_optimal_race_and_charges_standing_still():
    r = TrainingReward(SMALL, DQNConfig(shaping="value"))
    oracle, sim = oracle_for(SMALL, 5, 0.1), Simulator(SMALL)
    state = np.array([[int(SMALL.start_cells[0][0]), int(SMALL.start_cells[0][1]), 0, 0]])
    d = int(oracle.steps_to_goal(state)[0])
    idle = r(state, state, np.array([RUNNING]))[0]
    assert idle == pytest.approx(-0.01 * 100 * 0.99 ** (d - 1))
    total = 0.0
    for _ in range(d):
        res = sim.step(state, oracle.expert_actions(state))
        total += r(state, res.states, res.outcome)[0] - (100.0 if res.outcome[0] else 0.0)
        state = res.states
    # each running move 0, the goal move gives back Phi = 100 of its last state
    assert res.outcome[0] == GOAL_REACHED and total == pytest.approx(-100.0)

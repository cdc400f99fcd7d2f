"""The one rollout and the evaluation protocol: the batched path against the single-car
model, common random numbers, and how snapshots are picked."""

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from racelog.agents.evaluation import EvalConfig, evaluate, mean_goal_rate, pick_best
from racelog.agents.policy import Agent, builtin_agent
from racelog.agents.rollout import rollout
from racelog.model.features import FeatureTable
from racelog.model.oracles import oracle_for
from racelog.model.physics import ACTIONS, NOOP, RUNNING, Simulator, step_single
from racelog.model.settings import parse_setting
from racelog.model.track import load_map
from racelog.views.episodes import expert_episode

SMALL = load_map("barto-small")
SIM, FEATURES = Simulator(SMALL), FeatureTable(SMALL)


@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.integers(1, 40),
    noisy=st.booleans(),
    max_steps=st.integers(1, 60),
)
def test_kept_trajectory_follows_the_single_car_model(seed, n, noisy, max_steps):
    rng = np.random.default_rng(seed)
    start = parse_setting("RS-RV-N").sample(SMALL, n, rng)
    policy_rng = np.random.default_rng(seed + 1)
    uniforms = np.random.default_rng(seed + 2).random((max_steps, n))
    run = rollout(
        SIM,
        FEATURES,
        lambda f, s, t: policy_rng.integers(0, 9, len(s)),
        start,
        max_steps,
        noise=(lambda t: uniforms[t]) if noisy else None,
        noise_prob=0.3 if noisy else 0.0,
        keep=True,
    )
    tr, ep = run.trajectory, run.episodes
    state = {i: tuple(int(v) for v in start[i]) for i in range(n)}
    for k in range(len(tr.t)):
        i, t = int(tr.episode[k]), int(tr.t[k])
        assert tuple(tr.states[k]) == state[i]
        expect_applied = NOOP if noisy and uniforms[t, i] < 0.3 else tr.actions[k]
        assert tr.applied[k] == expect_applied
        ax, ay = (int(v) for v in ACTIONS[tr.applied[k]])
        m = step_single(SMALL, *state[i], ax, ay)
        assert tuple(tr.next_states[k]) == (m.x, m.y, m.vx, m.vy) and tr.outcome[k] == m.outcome
        state[i] = (m.x, m.y, m.vx, m.vy)
    steps = np.bincount(tr.episode, minlength=n)
    assert np.array_equal(steps, ep["steps"])
    last = {int(e): o for e, o in zip(tr.episode, tr.outcome, strict=True)}  # each one's end
    for i in range(n):
        ended = last[i] != RUNNING
        assert ep["outcome"][i] == (last[i] if ended else 0)
        assert ended or steps[i] == max_steps


def test_every_agent_meets_the_same_starts_and_noise():
    cfg = EvalConfig(settings=("RS-RV-N", "NS-ZV-N"), episodes=200, seed=3)
    noop = Agent("noop", lambda f, s, t: np.full(len(s), NOOP))
    expert = builtin_agent("expert", SMALL, 5, 0.1, 3)
    res = evaluate(SMALL, [noop, expert], cfg)
    for setting in cfg.settings:
        a, b = res["noop", setting], res["expert", setting]
        for c in ("start_x", "start_y", "start_vx", "start_vy"):
            assert np.array_equal(a[c], b[c])
    again = evaluate(SMALL, [Agent("other name", expert.policy)], cfg)
    for setting in cfg.settings:  # the draws come from the seed and setting, not the agent
        assert np.array_equal(
            again["other name", setting]["outcome"], res["expert", setting]["outcome"]
        )


def test_the_expert_is_picked_over_a_car_that_never_moves():
    cfg = EvalConfig(settings=("NS-ZV-D", "RS-ZV-D"), episodes=50, seed=0)
    noop = Agent("noop", lambda f, s, t: np.full(len(s), NOOP))
    expert = builtin_agent("expert", SMALL, 5, 0.1, 0)
    sel = pick_best(SMALL, [noop, expert], cfg)
    assert sel.best == "expert" and sel.scores["noop"] == 0.0 and sel.scores["expert"] == 1.0
    assert sel.per_setting["expert"] == {"NS-ZV-D": 1.0, "RS-ZV-D": 1.0}
    assert sel.per_setting["noop"] == {"NS-ZV-D": 0.0, "RS-ZV-D": 0.0}
    assert mean_goal_rate(evaluate(SMALL, [noop], cfg)) == 0.0
    lone = pick_best(SMALL, [noop], cfg)
    assert lone.best == "noop" and np.isnan(lone.scores["noop"]) and lone.per_setting == {}


def test_the_replays_expert_episode_is_an_optimal_race():
    oracle = oracle_for(SMALL, 5, 0.1)
    for x, y in SMALL.start_cells[:3]:
        start = (int(x), int(y), 0, 0)
        ep = expert_episode(SMALL, start, "NS-ZV-D", 0)
        assert ep.outcome == "goal" and ep.total_reward == 100.0
        assert ep.steps == int(oracle.steps_to_goal(np.array([start]))[0])
        assert list(ep.cols["step"]) == list(range(ep.steps))
        assert (ep.cols["next_x"][:-1] == ep.cols["x"][1:]).all()

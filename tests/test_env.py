import gymnasium as gym
import numpy as np
from gymnasium.utils.env_checker import check_env

from racelog.model.env import ENV_ID, RacetrackEnv, RacetrackVectorEnv
from racelog.model.features import FeatureTable
from racelog.model.physics import ACTIONS, NOOP, step_single
from racelog.model.track import load_map


def test_env_passes_gymnasium_checker():
    check_env(RacetrackEnv("barto-small", "NS-ZV-N"), skip_render_check=True)


def test_registered_id_and_seeded_reset():
    env = gym.make(ENV_ID, track="barto-big", setting="RS-RV-N")
    a, _ = env.reset(seed=3)
    b, _ = env.reset(seed=3)
    assert np.array_equal(a, b) and a.shape == (15,)
    env.close()


def test_episode_follows_the_model_and_truncates():
    env = RacetrackEnv("barto-small", "NS-ZV-D", max_steps=5)
    obs, info = env.reset(seed=0, options={"state": (0, 5, 0, 0)})
    t = env.track
    ft = FeatureTable(t)
    state = (0, 5, 0, 0)
    for _step in range(5):
        obs, r, term, trunc, info = env.step(NOOP)
        m = step_single(t, *state, 0, 0)
        state = (m.x, m.y, m.vx, m.vy)
        assert info["state"] == state and r == 0.0 and not term
        assert np.array_equal(obs, ft.of_states(np.array([state]))[0])
    assert trunc  # standing still for 5 steps hits the step limit


def test_noise_rate_is_about_the_configured_probability():
    env = RacetrackEnv("barto-big", "NS-ZV-N", noise_prob=0.3)
    env.reset(seed=11)
    applied = []
    for _ in range(3000):
        _, _, term, trunc, info = env.step(0)
        applied.append(info["applied_action"])
        if term or trunc:
            env.reset()
    rate = np.mean(np.array(applied) == NOOP)
    assert abs(rate - 0.3) < 0.03  # 3000 draws: sd ~ 0.008


def test_vector_env_matches_single_car_and_autoresets():
    t = load_map("barto-big")
    venv = RacetrackVectorEnv(64, t, "RS-RV-D", max_steps=1000)
    obs, _ = venv.reset(seed=5)
    rng = np.random.default_rng(0)
    finished = 0
    for _ in range(30):
        before = venv.states.copy()
        acts = rng.integers(0, 9, 64)
        obs, rew, term, trunc, infos = venv.step(acts)
        for i in range(64):
            m = step_single(t, *(int(v) for v in before[i]), *(int(v) for v in ACTIONS[acts[i]]))
            assert rew[i] == m.reward and term[i] == (m.outcome != 0)
            if not term[i]:
                assert tuple(venv.states[i]) == (m.x, m.y, m.vx, m.vy)
        finished += int(term.sum())
        if term.any():
            assert "final_obs" in infos and infos["_final_obs"][term].all()
    assert finished > 0
    assert obs.shape == (64, 15)

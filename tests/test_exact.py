"""Exact evaluation: hand-worked chains, a plain recursion over the single-car model, the
Storm model checker, and the sampled episodes of the same agents."""

from __future__ import annotations

import functools
import math

import numpy as np
import pyarrow.parquet as pq
import pytest
from conftest import exact_means

from racelog.agents import exact
from racelog.agents.greedy import MLP, greedy_policy
from racelog.agents.policy import Agent, builtin_agent
from racelog.agents.rollout import rollout
from racelog.errors import RacelogError
from racelog.model.features import N_FEATURES, FeatureTable
from racelog.model.oracles import oracle_for, simulator_for
from racelog.model.physics import ACTIONS, GAMMA, GOAL_REACHED, NOOP, RUNNING, step_single
from racelog.model.settings import parse_setting
from racelog.model.track import load_map, parse_map
from racelog.store.queries import query_rows

CORRIDOR = "dim: 1 3\ns.g\n"  # start, one free cell, goal: two moves to the goal


def _cfg(settings, max_steps=1000, speed_bound=1, noise=0.1):
    return exact.ExactConfig(tuple(settings), max_steps, speed_bound, noise)


def _mean(rows):
    return exact.setting_means(rows)


def test_the_corridor_by_hand():
    # The expert accelerates right, then reaches the goal whatever it does. Under noise
    # the first move succeeds with q = 0.9 a try: P(goal within T) = 1 - 0.1^(T-1),
    # E[steps] = 1/q + 1, E[return] = 100 E[GAMMA^G] = 100 q GAMMA / (1 - (1 - q) GAMMA).
    track = parse_map(CORRIDOR)
    expert = builtin_agent("expert", track, 1, 0.1, 0)
    for t in (2, 3, 1000):
        rows = exact.evaluate_exact(track, [expert], _cfg(["NS-ZV-N"], max_steps=t))
        m = _mean(rows["expert", "NS-ZV-N"])
        assert m["p_goal"] == pytest.approx(1 - 0.1 ** (t - 1), abs=1e-15)
        assert m["p_timeout"] == pytest.approx(0.1 ** (t - 1), abs=1e-15)
        assert m["p_crash"] == 0.0
        # the goal in 2 steps if the first try succeeds (0.9), in 3 if the second does
        goal_steps = {2: 0.9 * 2, 3: 0.9 * 2 + 0.09 * 3}.get(t, 1 / 0.9 + 1)
        assert m["expected_goal_steps"] == pytest.approx(goal_steps, rel=1e-12)
    q = 0.9
    assert m["expected_steps"] == pytest.approx(1 / q + 1, rel=1e-12)
    assert m["expected_return"] == pytest.approx(100 * q * GAMMA / (1 - (1 - q) * GAMMA), rel=1e-12)
    assert m["expected_optimal"] == pytest.approx(1 / q + 1, rel=1e-12)  # every decision optimal
    det = _mean(exact.evaluate_exact(track, [expert], _cfg(["NS-ZV-D"]))["expert", "NS-ZV-D"])
    assert (det["p_goal"], det["expected_steps"], det["expected_return"]) == (1.0, 2.0, 100 * GAMMA)


def test_a_car_that_never_moves_times_out_with_every_step_taken():
    track = parse_map(CORRIDOR)
    idle = Agent("idle", lambda f, s, t: np.full(len(s), NOOP))
    m = _mean(
        exact.evaluate_exact(track, [idle], _cfg(["NS-ZV-D"], max_steps=7))["idle", "NS-ZV-D"]
    )
    assert (m["p_goal"], m["p_crash"], m["p_timeout"], m["expected_steps"]) == (0.0, 0.0, 1.0, 7.0)
    assert m["expected_return"] == 0.0


def test_random_is_refused_with_one_line():
    track = parse_map(CORRIDOR)
    with pytest.raises(RacelogError, match="random"):
        exact.evaluate_exact(track, [builtin_agent("random", track, 1, 0.1, 0)], _cfg(["NS-ZV-D"]))


def _network_agent(track, seed: int) -> Agent:
    """A saved-agent-like policy: a random ReLU network read as numpy (as saved agents are)."""
    rng = np.random.default_rng(seed)
    w = [rng.normal(size=(32, N_FEATURES)).astype(np.float32), rng.normal(size=(9, 32))]
    b = [rng.normal(size=32).astype(np.float32), rng.normal(size=9).astype(np.float32)]
    mlp = MLP([w[0], w[1].astype(np.float32)], b, np.float32(10.0))
    return Agent("net", greedy_policy(mlp, track))


def _recursive_values(track, policy, start, noise: float, t: int):
    """(p_goal, p_crash, expected steps, E[steps; goal]) by plain recursion over the
    single-car model."""
    features = FeatureTable(track)

    @functools.cache
    def value(state: tuple, k: int) -> tuple[float, float, float, float]:
        if k == 0:
            return 0.0, 0.0, 0.0, 0.0
        s = np.array([state])
        a = int(policy(features.of_states(s), s, 0)[0])
        out = np.zeros(4)
        for applied, p in ((a, 1 - noise), (NOOP, noise)):
            if p == 0:
                continue
            move = step_single(track, *state, *map(int, ACTIONS[applied]))
            if move.outcome == RUNNING:
                g, c, n, gn = value((move.x, move.y, move.vx, move.vy), k - 1)
                out += p * np.array([g, c, n + 1, gn + g])  # this step, if it ends at the goal
            else:
                goal = move.outcome == GOAL_REACHED
                out += p * np.array([goal, not goal, 1, goal])
        return tuple(out)

    return value(tuple(int(v) for v in start), t)


@pytest.mark.parametrize("noise", [0.0, 0.1])
def test_the_chain_agrees_with_a_recursion_over_the_single_car_model(noise):
    track = load_map("pocket")
    agent = _network_agent(track, 3)
    setting = "RS-RV-N" if noise else "RS-RV-D"
    rows = exact.evaluate_exact(track, [agent], _cfg([setting], max_steps=12, speed_bound=3))
    rows = rows["net", setting]
    for i in range(0, len(rows["p_goal"]), 7):
        start = (rows["start_x"][i], rows["start_y"][i], rows["start_vx"][i], rows["start_vy"][i])
        g, c, n, gn = _recursive_values(track, agent.policy, start, noise, 12)
        assert rows["p_goal"][i] == pytest.approx(g, abs=1e-12)
        assert rows["p_crash"][i] == pytest.approx(c, abs=1e-12)
        assert rows["expected_steps"][i] == pytest.approx(n, abs=1e-9)
        assert rows["expected_goal_steps"][i] == pytest.approx(gn, abs=1e-9)


def test_the_agent_acts_in_the_chain_as_in_its_sampled_episodes():
    track = load_map("barto-small")
    oracle = oracle_for(track, 5, 0.1)
    in_chain = exact.agent_actions(oracle, _network_agent(track, 5), FeatureTable(track))
    setting = parse_setting("RS-RV-N")
    start = setting.sample(track, 3000, np.random.default_rng(1))
    noise_rng = np.random.default_rng(2)
    decided = rollout(
        simulator_for(track, 5, 0.1),
        FeatureTable(track),
        _network_agent(track, 5).policy,
        start,
        200,
        noise=lambda t: noise_rng.random(len(start)),
        noise_prob=0.1,
        keep=True,
    ).trajectory
    assert len(decided.actions) > 3000
    assert np.array_equal(decided.actions, in_chain[oracle.lookup(decided.states)])


def test_expert_and_optimal_on_barto_big_match_an_independent_reference():
    # Reference values computed outside racelog (see the issue on exact evaluation).
    track = load_map("barto-big")
    agents = [builtin_agent(n, track, 5, 0.1, 0) for n in ("expert", "optimal")]
    rows = exact.evaluate_exact(track, agents, _cfg(["NS-ZV-N", "RS-RV-N"], speed_bound=5))
    assert round(_mean(rows["expert", "NS-ZV-N"])["p_goal"], 4) == 0.5553
    assert round(_mean(rows["expert", "RS-RV-N"])["p_goal"], 4) == 0.5988
    assert round(_mean(rows["optimal", "RS-RV-N"])["p_goal"], 4) == 0.7037


# --- Storm -------------------------------------------------------------------------------


def _drn(oracle, actions: np.ndarray | None, noise: float) -> str:
    """The oracle's model in Storm's explicit format: the agent's chain (``actions``) or
    the whole MDP (None); states n and n + 1 are crash and goal."""
    n = oracle.n_states

    def succ(a):
        nxt = oracle.next[:, a]
        return np.where(nxt >= 0, nxt, np.where(nxt == -1, n + 1, n))

    lines = ["@type: " + ("DTMC" if actions is not None else "MDP"), "@parameters", ""]
    lines += ["@reward_models", "", "@nr_states", str(n + 2), "@nr_choices"]
    choices = range(9) if actions is None else None
    lines += [str((n if choices is None else 9 * n) + 2), "@model"]
    idle = succ(NOOP)
    per_action = [succ(a) for a in range(9)]
    for i in range(n):
        lines.append(f"state {i}" + (" init" if i == 0 else ""))
        for k, a in enumerate([actions[i]] if choices is None else choices):
            lines.append(f"\taction {k}")
            moved, stay = int(per_action[a][i]), int(idle[i])
            if moved == stay or noise == 0:
                lines.append(f"\t\t{moved} : 1")
            else:
                for j, p in sorted({moved: 1 - noise, stay: noise}.items()):
                    lines.append(f"\t\t{j} : {p!r}")
    lines += [f"state {n}", "\taction 0", f"\t\t{n} : 1"]
    lines += [f"state {n + 1} goal", "\taction 0", f"\t\t{n + 1} : 1"]
    return "\n".join(lines) + "\n"


def _storm(tmp_path, text: str, formula: str) -> np.ndarray:
    stormpy = pytest.importorskip("stormpy")  # installed by the README's test command
    path = tmp_path / "model.drn"
    path.write_text(text)
    model = stormpy.build_model_from_drn(str(path))
    prop = stormpy.parse_properties(formula)[0]
    return np.array(
        stormpy.model_checking(model, prop, only_initial_states=False).get_value_vector()
    )


@pytest.mark.slow
def test_storm_agrees_with_the_exact_goal_probability_from_every_state(tmp_path):
    track = load_map("barto-small")
    oracle = oracle_for(track, 5, 0.1)
    agent = builtin_agent("expert", track, 5, 0.1, 0)
    actions = exact.agent_actions(oracle, agent, FeatureTable(track))
    states = np.arange(oracle.n_states)
    ours = exact.chain_values(oracle, actions, 0.1, 1000, states)[:, exact.ROWS.index("p_goal")]
    storm = _storm(tmp_path, _drn(oracle, actions, 0.1), 'P=? [F<=1000 "goal"]')[: oracle.n_states]
    assert np.abs(ours - storm).max() < 1e-9


@pytest.mark.slow
def test_storm_agrees_with_the_ceiling_from_every_state(tmp_path):
    track = load_map("pocket")
    oracle = oracle_for(track, 5, 0.1)
    storm = _storm(tmp_path, _drn(oracle, None, 0.1), 'Pmax=? [F "goal"]')[: oracle.n_states]
    assert np.abs(oracle.goal_prob - storm).max() < 1e-6


# --- recorded --------------------------------------------------------------------------


def test_eval_records_the_exact_table_and_the_sampled_rates_lie_in_its_intervals(tmp_path, cli):
    root = tmp_path / "R"
    p = cli("eval", "--agent", "expert", "--agent", "optimal", "--agent", "random",
            "--map", "barto-small", "--episodes", "2000", "--root", root)  # fmt: skip
    assert p.returncode == 0, p.stderr
    assert "exact (the map's Markov chain" in p.stdout
    rows = query_rows("exact_success", root)
    assert {r["agent"] for r in rows} == {"expert", "optimal"}  # random has no single action
    assert len(rows) == 12
    for r in rows:
        assert r["episodes"] == 2000
        assert r["sampled_lo99"] <= r["p_goal"] <= r["sampled_hi99"], r
        assert math.isclose(r["p_goal"] + r["p_crash"] + r["p_timeout"], 1.0, abs_tol=1e-12)
    _mcap_matches_parquet(root)
    cells = query_rows("exact_start_cells", root)
    track = load_map("barto-small")
    assert len(cells) == 2 * (2 * len(track.start_cells) + 4 * len(track.spawn_cells))


def _mcap_matches_parquet(root):
    """The run's /exact messages hold the rows of its Parquet table ``exact``."""
    import duckdb
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    (run,) = [p for p in root.iterdir() if (p / "run.json").is_file()]
    with open(run / "run.mcap", "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        msgs = [m for *_, m in reader.iter_decoded_messages(topics=["/exact"])]
    key = ("agent", "setting", "start_x", "start_y", "start_vx", "start_vy")
    table = duckdb.sql(  # compacted: sorted by key, where run.mcap is in the order written
        f"SELECT * FROM read_parquet('{run}/exact/*.parquet') ORDER BY {', '.join(key)}"
    ).fetchnumpy()
    assert sum(len(m.p_goal) for m in msgs) == len(table["p_goal"]) > 0

    def column(name: str) -> np.ndarray:
        if name in ("agent", "setting"):
            return np.concatenate([[getattr(m, name)] * len(m.p_goal) for m in msgs])
        return np.concatenate([np.asarray(getattr(m, name)) for m in msgs])

    order = np.lexsort([column(k) for k in reversed(key)])
    for name in ("start_x", "start_vy", "weight", "p_goal", "expected_return"):
        got = column(name)[order].astype(float)
        assert np.array_equal(got, np.asarray(table[name], dtype=float)), name


def test_eval_exact_without_episodes(tmp_path, cli):
    root = tmp_path / "R"
    p = cli("eval", "--agent", "expert", "--map", "barto-small", "--episodes", "0", "--root", root)
    assert p.returncode == 0, p.stderr
    assert "goal_rate" not in p.stdout and "p_goal" in p.stdout
    rows = query_rows("exact_success", root)
    assert len(rows) == 6 and all(r["episodes"] is None for r in rows)
    q = cli("eval", "--agent", "expert", "--map", "barto-small", "--episodes", "0", "--no-exact",
            "--root", root)  # fmt: skip
    assert q.returncode != 0 and "episodes" in q.stderr and "Traceback" not in q.stderr


# --- training curves -------------------------------------------------------------------


def test_the_exact_curve_records_the_networks_exact_goal_probability(tmp_path):
    torch = pytest.importorskip("torch")
    from racelog.agents.networks import QNetwork
    from racelog.agents.saved import resolve_agent, save_agent
    from racelog.learners.exact_curve import ExactCurve
    from racelog.store.recorder import Recorder

    track = load_map("barto-small")
    torch.manual_seed(1)  # a random network that reaches the goal from a few starts
    net = QNetwork(10.0)
    cfg = _cfg(["RS-ZV-N", "RS-RV-D"], speed_bound=5)
    with Recorder(tmp_path, "dqn", {}, 0, track, name="r") as rec:
        values = ExactCurve(track, rec, 1000, cfg).record(net, 1000)
    save_agent(tmp_path / "agents" / "net", net, track)
    saved = resolve_agent(str(tmp_path / "agents" / "net.pt"), track, tmp_path, 5, 0.1, 0)
    rows = exact.evaluate_exact(track, [saved], cfg)
    for setting in ("RS-ZV-N", "RS-RV-D"):
        assert values[f"exact_goal_{setting}"] == _mean(rows["net", setting])["p_goal"]
    assert min(values.values()) > 0
    from racelog.store.queries import run_query

    _, got = run_query("SELECT metric, index, value FROM metrics ORDER BY metric", tmp_path)
    assert got == [
        (f"exact_goal_{s}", 1000, values[f"exact_goal_{s}"]) for s in ("RS-RV-D", "RS-ZV-N")
    ]


def test_a_dqn_run_records_its_exact_curve_at_every_checkpoint(tmp_path, cli):
    root = tmp_path / "R"
    p = cli("record", "dqn", "--map", "barto-small", "--episodes", "2000", "--eval-episodes",
            "10", "--set", "checkpoint_every=500", "--root", root, "--name", "c")  # fmt: skip
    assert p.returncode == 0, p.stderr
    from racelog.store.queries import run_query

    _, got = run_query(
        "SELECT metric, list(index ORDER BY index) FROM metrics WHERE metric LIKE 'exact%' "
        "GROUP BY metric ORDER BY metric",
        root,
    )
    assert [m for m, _ in got] == ["exact_goal_NS-ZV-N", "exact_goal_RS-ZV-N"]
    for _, episodes in got:  # at the first finished episode from each multiple of 500 on
        assert [e // 500 for e in episodes] == [1, 2, 3, 4] and episodes[-1] == 2000
    # where `best` stands among the checkpoints, exactly (query best_rank), checked against
    # the run's exact table and metrics read with pyarrow
    best = exact_means(root, "c", "p_goal")
    metrics = pq.ParquetDataset(sorted((root / "c" / "metrics").glob("*.parquet"))).read()
    metrics = metrics.to_pylist()
    ranked = query_rows("best_rank", root, ["c"])
    assert [r["setting"] for r in ranked] == ["NS-ZV-N", "RS-ZV-N"]
    for r in ranked:
        curve = [m["value"] for m in metrics if m["metric"] == f"exact_goal_{r['setting']}"]
        mine = best["c:best", r["setting"]]
        assert r["best_p_goal"] == pytest.approx(mine, abs=1e-12) and r["checkpoints"] == 4
        assert r["best_rank"] == 1 + sum(v > mine + 1e-12 for v in curve)
        assert r["top_p_goal"] == max(curve) and r["gap"] == pytest.approx(max(curve) - mine)

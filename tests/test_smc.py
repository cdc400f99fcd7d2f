"""Statistical model checking (--precision/--confidence) and the limits of exact work."""

import json

import numpy as np
import pytest

from racelog.agents import exact
from racelog.agents.evaluation import EvalConfig, evaluate
from racelog.agents.policy import builtin_agent
from racelog.agents.smc import Precision, okamoto_episodes
from racelog.errors import RacelogError
from racelog.model import limits
from racelog.model.oracles import oracle_for
from racelog.model.physics import CRASH, GOAL_REACHED
from racelog.model.track import load_map, parse_map


def test_the_okamoto_bound_by_hand():
    # ceil(ln(2 / 0.05) / (2 * 0.01^2)) = ceil(3.6889 / 0.0002) = ceil(18444.4)
    assert okamoto_episodes(0.01, 0.95) == 18445
    # ceil(ln(20) / (2 * 0.05^2)) = ceil(2.9957 / 0.005) = ceil(599.1)
    assert okamoto_episodes(0.05, 0.9) == 600
    assert Precision(0.05, 0.9).manifest() == {
        "precision": 0.05, "confidence": 0.9, "bound": "okamoto", "episodes": 600,
        "per_cell": False,
    }  # fmt: skip
    for bad in ((0.0, 0.9), (0.5, 0.9), (0.1, 1.0), (0.1, 0.0)):
        with pytest.raises(RacelogError):
            Precision(*bad)


def test_estimates_lie_within_the_precision_at_least_as_often_as_the_confidence_says():
    # The expert on barto-small, whose chain is solved: 60 estimates (seeds 0-59) per
    # noisy setting, each over the bound's 600 episodes at precision 0.05, confidence 0.9.
    track = load_map("barto-small")
    expert = builtin_agent("expert", track, 5, 0.1, 0)
    settings = ("NS-ZV-N", "RS-RV-N")
    truth = exact.evaluate_exact(track, [expert], exact.ExactConfig(settings))
    smc = Precision(0.05, 0.9)
    for s in settings:
        p = exact.setting_means(truth["expert", s])
        hits = {"p_goal": 0, "p_crash": 0}
        for seed in range(60):
            cfg = EvalConfig(settings=(s,), episodes=smc.episodes, seed=seed)
            outcome = evaluate(track, [expert], cfg)["expert", s]["outcome"]
            hits["p_goal"] += abs(np.mean(outcome == GOAL_REACHED) - p["p_goal"]) <= smc.precision
            hits["p_crash"] += abs(np.mean(outcome == CRASH) - p["p_crash"]) <= smc.precision
        assert 0.05 < p["p_goal"] < 0.95  # a probability the estimate can miss either way
        assert hits["p_goal"] / 60 >= smc.confidence, (s, hits)
        assert hits["p_crash"] / 60 >= smc.confidence, (s, hits)


def _open_map(n: int) -> str:
    return f"dim: {n} {n}\n" + "\n".join(["g" * n] + ["." * n] * (n - 2) + ["s" * n]) + "\n"


def test_the_closure_bound_holds_on_every_shipped_map_and_open_maps():
    for name in ("barto-small", "barto-big", "ring", "maze", "pocket", "halves"):
        track = load_map(name)
        oracle = oracle_for(track, 5 if name.startswith(("barto", "ring", "maze")) else 1, 0.1)
        speed = int(np.abs(oracle.states[:, 2:]).max())
        bound = limits.closure_bound(track, 5 if speed > 1 else 1)
        assert oracle.n_states <= bound, name
    for n in (6, 20, 40):
        track = parse_map(_open_map(n), f"open{n}")
        oracle = oracle_for(track, 5, 0.1)
        top = np.abs(oracle.states[:, 2:]).max(axis=0)
        assert top[0] <= limits.top_speed(n, 5) and top[1] <= limits.top_speed(n, 5)
        assert oracle.n_states <= limits.closure_bound(track, 5)


def test_a_map_too_big_for_exact_work_is_refused_in_one_line_and_estimated(tmp_path, cli):
    big = tmp_path / "open300.track"
    big.write_text(_open_map(300))
    root = tmp_path / "rec"
    for agent, extra in (("expert", []), ("random", ["--exact"]), ("optimal", [])):
        p = cli(
            "eval",
            "--map",
            big,
            "--agent",
            agent,
            "--episodes",
            "5",
            *extra,
            "--root",
            root,
            timeout=600,
        )  # a guard against a build that cannot fit, not a timing
        assert p.returncode == 2 and "Traceback" not in p.stderr
        (line,) = p.stderr.strip().splitlines()
        assert "too big for exact work" in line and "--precision EPS --confidence KAPPA" in line
    assert not root.exists()  # refused before any run
    p = cli("eval", "--map", big, "--agent", "random", "--precision", "0.2", "--confidence",
            "0.9", "--settings", "NS-ZV-D,RS-ZV-N", "--root", root, "--name", "smc")  # fmt: skip
    assert p.returncode == 0, p.stderr
    assert "exact figures left out" in p.stdout and "38 episodes per agent and setting" in p.stdout
    manifest = json.loads((root / "smc" / "run.json").read_text())
    assert manifest["smc"] == {"precision": 0.2, "confidence": 0.9, "bound": "okamoto",
                               "episodes": 38, "per_cell": False}  # fmt: skip
    q = cli("query", "smc", "--root", root, "--format", "json")
    rows = json.loads(q.stdout)
    assert [(r["setting"], r["episodes"], r["precision"]) for r in rows] == [
        ("NS-ZV-D", 38, 0.2), ("RS-ZV-N", 38, 0.2)]  # fmt: skip
    for r in rows:
        assert r["goal_lo"] == pytest.approx(max(0.0, r["goal_rate"] - 0.2))


def test_max_states_refuses_what_the_memory_would_allow(tmp_path, cli):
    bound = limits.closure_bound(load_map("barto-small"), 5)
    args = ["eval", "--map", "barto-small", "--agent", "expert", "--episodes", "5"]
    p = cli(*args, "--max-states", str(bound - 1), "--root", tmp_path)
    assert p.returncode == 2 and f"over the limit of {bound - 1:,}" in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1
    p = cli(*args, "--max-states", str(bound), "--root", tmp_path, "--settings", "NS-ZV-D")
    assert p.returncode == 0, p.stderr


def test_precision_and_episodes_conflict_in_one_line(tmp_path, cli):
    base = ["eval", "--map", "barto-small", "--agent", "random", "--root", tmp_path]
    for extra, message in (
        (["--precision", "0.1", "--episodes", "10"], "drop --episodes"),
        (["--confidence", "0.9"], "--confidence needs --precision"),
        (["--precision", "0.7"], "--precision must be in (0, 0.5)"),
    ):
        p = cli(*base, *extra)
        assert p.returncode == 2 and message in p.stderr, p.stderr
        assert len(p.stderr.strip().splitlines()) == 1
    assert not list(tmp_path.iterdir())


def test_per_cell_estimates_lie_within_the_precision_of_each_cells_exact_value(tmp_path, cli):
    track = load_map("barto-small")
    expert = builtin_agent("expert", track, 5, 0.1, 0)
    rows = exact.evaluate_exact(track, [expert], exact.ExactConfig(("NS-ZV-N",)))
    rows = rows["expert", "NS-ZV-N"]
    truth = {(x, y): g for x, y, g in zip(rows["start_x"], rows["start_y"], rows["p_goal"],
                                          strict=True)}  # fmt: skip
    smc = Precision(0.1, 0.9, per_cell=True)
    hits = total = 0
    for seed in range(20):
        cfg = EvalConfig(settings=("NS-ZV-N",), episodes=smc.episodes, seed=seed, per_cell=True)
        ep = evaluate(track, [expert], cfg)["expert", "NS-ZV-N"]
        assert len(ep["outcome"]) == smc.episodes * len(truth)  # every start cell, n each
        for cell, p in truth.items():
            mine = (ep["start_x"] == cell[0]) & (ep["start_y"] == cell[1])
            assert mine.sum() == smc.episodes
            hits += abs(np.mean(ep["outcome"][mine] == GOAL_REACHED) - p) <= smc.precision
            total += 1
    assert hits / total >= smc.confidence, (hits, total)
    p = cli("eval", "--map", "barto-small", "--agent", "expert", "--precision", "0.2",
            "--per-cell", "--settings", "NS-ZV-N", "--root", tmp_path, "--name", "pc")  # fmt: skip
    assert p.returncode == 0, p.stderr
    got = json.loads(cli("query", "smc", "--root", tmp_path, "--format", "json").stdout)
    assert sorted((r["cell_x"], r["cell_y"]) for r in got) == sorted(truth)
    assert {r["episodes"] for r in got} == {okamoto_episodes(0.2, 0.95)}

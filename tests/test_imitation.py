import json

import numpy as np
import pytest
import torch

from racelog.learners import datasets
from racelog.learners.imitation import BCConfig, BCTrainer, DAggerConfig, DAggerTrainer
from racelog.model.features import FEATURE_NAMES
from racelog.model.track import load_map

TRACK = load_map("barto-big")


def _states(cols):
    return np.stack([cols[c] for c in ("x", "y", "vx", "vy")], axis=1).astype(np.int64)


@pytest.mark.slow
@pytest.mark.parametrize("learner", ["mlp", "dagger", "lda"])
def test_record_imitation_end_to_end(tmp_path, learner, cli):
    budget = {"mlp": ["--epochs", "2"], "dagger": ["--epochs", "2", "--iterations", "2"]}
    p = cli(
        "record",
        learner,
        "--dataset",
        "RS-RV",
        "--size",
        "3000",
        "--map",
        "barto-small",
        *budget.get(learner, []),
        "--val-episodes",
        "20",
        "--eval-episodes",
        "20",
        "--root",
        str(tmp_path),
        "--name",
        "im",
    )
    assert p.returncode == 0, p.stderr
    run = tmp_path / "im"
    m = json.loads((run / "run.json").read_text())
    assert m["status"] == "finished" and m["kind"] == learner
    names = {q.stem for q in (run / "agents").glob("*.json")}
    expected = {
        "mlp": {"epoch-01", "epoch-02"},
        "dagger": {"iter-01", "iter-02"},
        "lda": {"final"},
    }[learner]
    assert expected | {"best"} == names
    assert m["selection"]["chosen"] in expected
    assert "goal_rate" in p.stdout
    assert m["config"]["dataset_meta"]["velocities"] == "reachable"
    if learner != "lda":  # every snapshot's goal rate in each validation setting
        rates = m["selection"]["validation_goal_rates"]
        assert set(rates) == expected and all(len(r) == 6 for r in rates.values())
    out = tmp_path / "best.rrd"  # --agent best: the run's own RUN_ID:best
    r = cli("replay", "im", "--root", tmp_path, "--agent", "best", "--episode", "0",
            "--setting", "NS-ZV-D", "--out", out)  # fmt: skip
    assert r.returncode == 0 and out.is_file(), r.stderr


def test_dagger_trains_a_new_network_each_round_unless_warm_started():
    track = load_map("barto-small")
    recipe = datasets.parse_recipe("RS-RV")
    cols, _ = datasets.generate(track, recipe, 2000, seed=1)
    data = (np.stack([cols[c] for c in FEATURE_NAMES], 1).astype(np.float32), cols["action"])
    data = (data[0], data[1].astype(np.int64))
    nets = {}
    for warm in (False, True):
        bc = BCTrainer(track, BCConfig(epochs=1))
        cfg = DAggerConfig(iterations=2, states_per_iteration=300, epochs_per_iteration=1,
                           warm_start=warm)  # fmt: skip
        dagger = DAggerTrainer(track, bc, cfg, recipe, 5, 0.1, seed=0)
        seen = []
        dagger.train(*data, snapshot=lambda name, net, seen=seen: seen.append(net))
        assert (dagger.bc is bc) == warm and not dagger.setting.noisy
        assert (seen[0] is seen[1]) == warm  # round 2's network is round 1's when warm
        nets[warm] = [p.detach().clone() for p in dagger.bc.net.parameters()]
    assert any(not torch.equal(a, b) for a, b in zip(nets[False], nets[True], strict=True))
    noisy = DAggerConfig(rollouts="noisy")
    assert DAggerTrainer(track, bc, noisy, recipe, 5, 0.1, seed=0).setting.noisy


@pytest.mark.parametrize(
    "flag, key",
    [
        ("--epochs", "bc.epochs"),
        ("--iterations", "dagger.iterations"),
        ("--val-episodes", "eval.validation_episodes"),
        ("--dagger-states", "dagger.states_per_iteration"),
        ("--size", "size"),
    ],
)
def test_non_positive_counts_fail_before_any_work(tmp_path, flag, key, cli):
    p = cli("record", "dagger", "--dataset", "RS-RV", flag, "0", "--root", str(tmp_path))
    assert p.returncode == 2 and f"{key} must be positive, got 0" in p.stderr
    assert not any(tmp_path.iterdir())  # no data set generated, no run folder


@pytest.mark.parametrize("kind", ["lr", "lda"])
@pytest.mark.parametrize(
    "actions", [np.array([4]), np.array([4, 4, 4]), np.array([1, 4])], ids=["one", "same", "two"]
)
def test_a_linear_learner_needs_two_actions_and_more_rows_than_actions(kind, actions):
    from racelog.errors import RacelogError
    from racelog.learners.imitation import train_linear

    features = np.arange(len(actions) * 15, dtype=np.float64).reshape(len(actions), 15)
    with pytest.raises(RacelogError, match=f"{kind} needs rows of at least two actions"):
        train_linear(kind, features, actions, seed=0)
    more = np.array([1, 4, 1, 4, 7])
    policy = train_linear(kind, np.random.default_rng(0).normal(size=(5, 15)), more, seed=0)
    assert list(policy.classes) == [1, 4, 7]


@pytest.mark.parametrize(
    ("learner", "flag"),
    [("lr", "--epochs"), ("lda", "--iterations"), ("mlp", "--dagger-states")],
)
def test_a_flag_the_learner_has_no_use_for_is_refused_in_one_line(tmp_path, cli, learner, flag):
    root = tmp_path / "R"
    p = cli("record", learner, "--dataset", "RS-RV", flag, "3", "--map", "barto-small",
            "--root", root)  # fmt: skip
    assert p.returncode == 2
    users = "mlp and dagger" if flag == "--epochs" else "dagger"
    assert (
        p.stderr.strip() == f"racelog: error: {learner} has no {flag} (it is an option of {users})"
    )
    assert not root.exists() or not any(root.iterdir())

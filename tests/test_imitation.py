import json

import numpy as np
import pytest

from racelog.model.track import load_map

TRACK = load_map("barto-big")


def _states(cols):
    return np.stack([cols[c] for c in ("x", "y", "vx", "vy")], axis=1).astype(np.int64)


@pytest.mark.slow
@pytest.mark.parametrize("learner", ["mlp", "dagger", "lda"])
def test_record_imitation_end_to_end(tmp_path, learner, cli):
    p = cli(
        "record",
        learner,
        "--dataset",
        "RS-RV",
        "--size",
        "3000",
        "--map",
        "barto-small",
        "--epochs",
        "2",
        "--iterations",
        "2",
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

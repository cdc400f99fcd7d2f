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

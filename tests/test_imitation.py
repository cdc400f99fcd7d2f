import json
import subprocess
import sys

import numpy as np
import pytest

from racelog.agents.saved import resolve_agent, save_linear
from racelog.errors import RacelogError
from racelog.learners import datasets
from racelog.learners.imitation import train_linear
from racelog.model.features import FEATURE_NAMES
from racelog.model.oracles import oracle_for
from racelog.model.physics import GOAL_REACHED, RUNNING, Simulator
from racelog.model.planning import OPTIMAL
from racelog.model.track import load_map

TRACK = load_map("barto-big")


def _states(cols):
    return np.stack([cols[c] for c in ("x", "y", "vx", "vy")], axis=1).astype(np.int64)


@pytest.mark.parametrize("recipe", datasets.RECIPES)
def test_every_label_is_an_optimal_action(recipe):
    cols, counts = datasets.generate(TRACK, datasets.parse_recipe(recipe), 3000, seed=5)
    assert counts["rows"] == 3000 and all(len(v) == 3000 for v in cols.values())
    assert list(cols)[:15] == list(FEATURE_NAMES)
    oracle = oracle_for(TRACK, 5, 0.1)
    states = _states(cols)
    idx = oracle.lookup(states)
    assert (idx >= 0).all()
    assert (oracle.classes[idx, cols["action"]] == OPTIMAL).all()
    starts = states[cols["t"] == 0]
    if recipe.startswith("NS"):
        assert {tuple(s[:2]) for s in starts} <= {tuple(c) for c in TRACK.start_cells}
    if "ZV" in recipe:
        assert (starts[:, 2:] == 0).all()
    if recipe.endswith("-U"):
        assert ((oracle.classes[idx] == OPTIMAL).sum(axis=1) == 1).all()
        assert counts["not_unique_skipped"] > 0
    if recipe.endswith("-E"):
        for s in np.unique(cols["sample"])[:-1][:200]:  # the last sample may be cut by size
            rows = cols["sample"] == s
            want = set(np.flatnonzero(oracle.classes[idx[rows][0]] == OPTIMAL))
            assert set(cols["action"][rows]) == want
    if "RV" in recipe:
        assert counts["unsolvable_skipped"] > 0  # some random starts cannot be saved


@pytest.mark.parametrize("recipe", ["NS-ZV-T", "RS-RV-T"])
def test_trajectories_follow_the_model_to_the_goal(recipe):
    cols, _ = datasets.generate(TRACK, datasets.parse_recipe(recipe), 2000, seed=1)
    states, sim = _states(cols), Simulator(TRACK)
    samples = np.unique(cols["sample"])[:-1]  # whole trajectories only
    for s in samples[:100]:
        rows = np.flatnonzero(cols["sample"] == s)
        assert cols["t"][rows].tolist() == list(range(len(rows)))
        st, a = states[rows], cols["action"][rows].astype(np.int64)
        r = sim.step(st, a)
        assert (r.outcome[:-1] == RUNNING).all() and r.outcome[-1] == GOAL_REACHED
        assert (r.states[:-1] == st[1:]).all()


def test_dataset_files_and_bad_input(tmp_path):
    p = subprocess.run(
        [
            sys.executable,
            "-m",
            "racelog.cli",
            "dataset",
            "RS-RV-U",
            "--size",
            "500",
            "--map",
            "barto-small",
            "--out",
            str(tmp_path / "d.parquet"),
        ],
        capture_output=True,
        text=True,
    )
    assert p.returncode == 0, p.stderr
    meta = json.loads((tmp_path / "d.parquet.json").read_text())
    assert meta["recipe"] == "RS-RV-U" and meta["counts"]["rows"] == 500
    assert meta["map"]["sha256"] == load_map("barto-small").sha256
    data = datasets.load(tmp_path / "d.parquet", load_map("barto-small"))
    assert data.features.shape == (500, 15)
    with pytest.raises(RacelogError, match="made on map 'barto-small', not 'barto-big'"):
        datasets.load(tmp_path / "d.parquet", TRACK)
    (tmp_path / "junk.parquet").write_text("nope")
    with pytest.raises(RacelogError, match="not a racelog data set"):
        datasets.load(tmp_path / "junk.parquet", TRACK)
    for args, msg in (
        (["dataset", "XX-YY"], "unknown data set recipe 'XX-YY'"),
        (["dataset", "RS-RV", "--size", "0"], "size must be positive"),
        (
            ["record", "lr", "--dataset", str(tmp_path / "d.parquet")],
            "made on map 'barto-small', not 'barto-big'",
        ),
        (["record", "mlp", "--dataset", "nothing"], "unknown data set 'nothing'"),
    ):
        p = subprocess.run(
            [sys.executable, "-m", "racelog.cli", *args, "--root", str(tmp_path / "root")],
            capture_output=True,
            text=True,
        )
        assert p.returncode == 2 and msg in p.stderr, p.stderr
        assert len(p.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize("kind", ["lr", "lda"])
def test_linear_agents_match_scikit_learn_and_roundtrip(kind, tmp_path):
    from sklearn.discriminant_analysis import LinearDiscriminantAnalysis
    from sklearn.linear_model import LogisticRegression

    cols, _ = datasets.generate(TRACK, datasets.parse_recipe("RS-RV"), 4000, seed=2)
    x = np.stack([cols[c] for c in FEATURE_NAMES], axis=1).astype(np.float32)
    y = cols["action"].astype(np.int64)
    lin = train_linear(kind, x, y, seed=0)
    z = (x - x.mean(0)) / np.where(x.std(0) == 0, 1, x.std(0))
    model = (
        LogisticRegression(max_iter=1000, random_state=0)
        if kind == "lr"
        else LinearDiscriminantAnalysis()
    ).fit(z, y)
    assert np.mean(lin.act(x, None, 0) == model.predict(z)) > 0.999
    save_linear(tmp_path / "a", lin, TRACK, name="a")
    agent = resolve_agent(str(tmp_path / "a.npz"), TRACK, tmp_path, 5, 0.1, 0)
    assert np.array_equal(agent.policy(x, None, 0), lin.act(x, None, 0))


def _cli(*args):
    return subprocess.run(
        [sys.executable, "-m", "racelog.cli", *args], capture_output=True, text=True
    )


@pytest.mark.slow
@pytest.mark.parametrize("learner", ["mlp", "dagger", "lda"])
def test_record_imitation_end_to_end(tmp_path, learner):
    p = _cli(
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


@pytest.mark.parametrize("flag", ["--epochs", "--iterations", "--val-episodes", "--size"])
def test_non_positive_counts_fail_before_any_work(tmp_path, flag):
    p = _cli("record", "dagger", "--dataset", "RS-RV", flag, "0", "--root", str(tmp_path))
    assert p.returncode == 2 and f"{flag[2:].replace('-', '_')} must be positive, got 0" in p.stderr
    assert not any(tmp_path.iterdir())  # no data set generated, no run folder

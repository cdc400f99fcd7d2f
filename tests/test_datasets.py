"""The expert data sets of Table 2: labels, trajectories, files."""

import json
from pathlib import Path

import numpy as np
import pytest

from racelog.errors import RacelogError
from racelog.learners import datasets
from racelog.model.features import FEATURE_NAMES
from racelog.model.oracles import oracle_for
from racelog.model.physics import GOAL_REACHED, RUNNING, Simulator
from racelog.model.planning import OPTIMAL, UNREACHABLE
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


def test_dataset_files_and_bad_input(tmp_path, cli):
    out = tmp_path / "d.parquet"
    p = cli("dataset", "RS-RV-U", "--size", "500", "--map", "barto-small", "--out", out)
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
        (["record", "mlp", "--dataset", str(tmp_path)], "unknown data set"),
        (["dataset", "RS-RV", "--out", str(tmp_path)], "is not a .parquet file name"),
        (["dataset", "RS-RV", "--out", str(tmp_path / "d.csv")], "is not a .parquet file name"),
    ):
        p = cli(*args, "--root", tmp_path / "root")
        assert p.returncode == 2 and msg in p.stderr, p.stderr
        assert len(p.stderr.strip().splitlines()) == 1


def test_rv_recipes_sample_every_reachable_state_by_default(tmp_path, cli):
    """The paper's RS-RV: all positions and all possible velocities (negative ones too);
    the evaluation start law (velocities in {0..B-1}) is one option away."""
    oracle = oracle_for(TRACK, 5, 0.1)
    closure = {tuple(s) for s in oracle.states}
    for recipe in ("RS-RV", "RS-RV-E", "RS-RV-U"):
        cols, _ = datasets.generate(TRACK, datasets.parse_recipe(recipe), 20_000, seed=3)
        st = _states(cols)
        assert (st[:, 2] < 0).mean() > 0.2 and (st[:, 3] < 0).mean() > 0.2, recipe
        assert ((st[:, 2] < 0) & (st[:, 3] < 0)).any()
        assert {tuple(s) for s in st} <= closure
        old, _ = datasets.generate(TRACK, datasets.parse_recipe(recipe, "start"), 5000, seed=3)
        v = _states(old)[:, 2:]
        assert (v >= 0).all() and (v <= 4).all(), recipe
    # uniform over the solvable reachable states: every such state about equally often
    cols, counts = datasets.generate(TRACK, datasets.parse_recipe("RS-RV"), 200_000, seed=0)
    solvable = oracle.steps < UNREACHABLE
    idx, hits = np.unique(oracle.lookup(_states(cols)), return_counts=True)
    # 200,000 draws over ~21,600 states: each is missed with probability e^-9.3 (about 2)
    assert solvable[idx].all() and len(idx) > solvable.sum() - 20
    assert hits.std() / hits.mean() < 0.4  # Poisson spread about a mean of ~9
    share = counts["unsolvable_skipped"] / counts["sampled"]
    assert abs(share - (~solvable).mean()) < 0.01
    out = tmp_path / "a.parquet"
    for velocities, flag in (("reachable", []), ("start", ["--velocities", "start"])):
        path = tmp_path / f"{velocities}.parquet"
        p = cli("dataset", "RS-RV-T", "--size", "800", "--out", path, *flag)
        assert p.returncode == 0, p.stderr
        meta = json.loads(datasets.sidecar(path).read_text())
        assert meta["velocities"] == velocities
        assert ("start law" if velocities == "start" else "reachable") in meta["sampling"]
        assert datasets.recipe_of(meta).velocities == velocities
    assert not out.exists()
    p = cli("dataset", "RS-RV", "--velocities", "fast", "--out", out)
    assert p.returncode == 2 and "invalid choice" in p.stderr
    zv = datasets.parse_recipe("RS-ZV-T", "reachable")
    assert zv.velocities == "start" and "zero velocity" in zv.sampling
    # a sidecar from before the option was sampled with the start law
    assert datasets.recipe_of({"recipe": "RS-RV-E"}).velocities == "start"
    root = Path(tmp_path)
    assert datasets.default_path(root, TRACK, "RS-RV", 10, 0, "start").name == (
        "barto-big-RS-RV-vstart-10-s0.parquet"
    )
    assert (
        datasets.default_path(root, TRACK, "RS-RV", 10, 0).name == "barto-big-RS-RV-10-s0.parquet"
    )


def test_a_data_set_sampled_the_old_way_is_made_anew_not_reused(tmp_path, cli):
    """A file under the recipe's default name from before the reachable sampling (its
    sidecar names no velocities) is regenerated by `record --dataset RECIPE`."""
    small = load_map("barto-small")
    path = datasets.default_path(tmp_path, small, "RS-RV", 800, 0)
    datasets.make(small, datasets.parse_recipe("RS-RV", "start"), 800, 0, path)
    meta = json.loads(datasets.sidecar(path).read_text())
    del meta["velocities"], meta["sampling"]
    datasets.sidecar(path).write_text(json.dumps(meta))
    args = ["record", "lda", "--dataset", "RS-RV", "--size", "800", "--map", "barto-small"]
    p = cli(*args, "--eval-episodes", "0", "--root", tmp_path, "--name", "l")
    assert p.returncode == 0, p.stderr
    run = json.loads((tmp_path / "l" / "run.json").read_text())
    assert run["config"]["dataset_meta"]["velocities"] == "reachable"
    assert (datasets.load(path, small).features[:, 2:4] < 0).any()

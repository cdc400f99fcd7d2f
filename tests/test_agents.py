"""Agents: saved networks and linear policies, specs turned into agents, remembered actions."""

import json

import numpy as np
import pytest
import torch

from racelog.agents.greedy import ActionMemo
from racelog.agents.networks import QNetwork, input_scale, net_policy
from racelog.agents.saved import load_agent, resolve_agent, save_agent, save_linear
from racelog.errors import RacelogError
from racelog.learners import datasets
from racelog.learners.imitation import train_linear
from racelog.model.features import FEATURE_NAMES
from racelog.model.track import load_map

TRACK = load_map("barto-big")


def test_agent_roundtrip_and_map_check(tmp_path):
    track = load_map("barto-small")
    net = QNetwork(35.0)
    save_agent(tmp_path / "a", net, track, name="a")
    meta = json.loads((tmp_path / "a.json").read_text())
    assert meta["layers"] == [15, 64, 64, 9] and meta["map"]["sha256"] == track.sha256
    loaded = load_agent(tmp_path / "a")
    x = torch.randn(4, 15)
    assert torch.equal(loaded.network(x), net(x))
    agent = resolve_agent(str(tmp_path / "a.pt"), track, tmp_path, 5, 0.1, 0)
    states = np.array([[0, 5, 0, 0]])
    assert agent.policy(np.zeros((1, 15), np.float32), states, 0).shape == (1,)
    with pytest.raises(RacelogError, match="trained on map 'barto-small', not 'barto-big'"):
        resolve_agent(str(tmp_path / "a.pt"), load_map("barto-big"), tmp_path, 5, 0.1, 0)
    (tmp_path / "bad.pt").write_bytes(b"not a torch file")
    (tmp_path / "bad.json").write_text((tmp_path / "a.json").read_text())
    with pytest.raises(RacelogError, match="cannot load agent weights"):
        load_agent(tmp_path / "bad")
    with pytest.raises(RacelogError, match="unknown agent 'nobody'"):
        resolve_agent("nobody", track, tmp_path, 5, 0.1, 0)
    with pytest.raises(RacelogError, match="no run 'missing'"):
        resolve_agent("missing:best", track, tmp_path, 5, 0.1, 0)


def test_action_memo_gives_the_networks_own_actions():
    """A frozen network's evaluation is the same with actions remembered per state."""
    from racelog.agents.evaluation import EvalConfig, evaluate
    from racelog.agents.policy import Agent

    torch.manual_seed(3)
    track = load_map("barto-small")
    net = QNetwork(input_scale(track))
    cfg = EvalConfig(settings=("NS-ZV-D", "RS-RV-N"), episodes=300, max_steps=60)
    plain = evaluate(track, [Agent("a", net_policy(net))], cfg)
    memo = evaluate(track, [Agent("a", net_policy(net, track))], cfg)
    for key, cols in plain.items():
        for name, values in cols.items():
            assert np.array_equal(values, memo[key][name]), (key, name)


def test_action_memo_runs_the_policy_once_per_new_state():

    track = load_map("barto-small")
    asked = []

    def policy(features, states, t):
        asked.append(len(states))
        return states[:, 0] % 9  # any function of the state

    memo = ActionMemo(track)
    states = np.array([[1, 2, 0, 0], [3, 2, 1, -1], [1, 2, 0, 0]])
    feats = np.zeros((3, 15), dtype=np.float32)
    assert memo.act(policy, feats, states, 0).tolist() == [1, 3, 1]
    assert memo.act(policy, feats, states[::-1], 1).tolist() == [1, 3, 1]  # all remembered
    assert asked == [3]  # once, for the first call's states (duplicates included)
    fast = np.array([[1, 2, 99, 0]])  # a velocity beyond the table: asked directly
    assert memo.act(policy, feats[:1], fast, 2).tolist() == [1] and asked == [3, 1]
    # through a rollout: features are computed only for states the memo has not seen
    from racelog.agents.greedy import Remembered

    featured = []

    def features_of(s):
        featured.append(len(s))
        return np.zeros((len(s), 15), dtype=np.float32)

    lazy = Remembered(policy, ActionMemo(track))
    assert lazy.lazily(features_of, states, 0).tolist() == [1, 3, 1]
    assert lazy.lazily(features_of, states[:2], 1).tolist() == [1, 3]
    assert featured == [3]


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


def _tampered_mlp(tmp_path, meta=None, nan=False):
    track = TRACK
    net = QNetwork(input_scale(track))
    if nan:
        with torch.no_grad():
            net.net[0].weight[0, 0] = float("nan")
    pt = save_agent(tmp_path / "a", net, track)
    js = pt.with_suffix(".json")
    js.write_text(json.dumps(json.loads(js.read_text()) | (meta or {})))
    return pt


@pytest.mark.parametrize(
    "meta, nan, message",
    [
        ({"layers": [15, 200_000, 9]}, False, "'layers' must be"),
        ({"layers": [15, 64, 64, 4]}, False, "'layers' must be"),
        ({"layers": "64"}, False, "'layers' must be"),
        ({"input_scale": 0}, False, "'input_scale' must be a positive number"),
        ({"input_scale": "big"}, False, "'input_scale' must be a positive number"),
        (None, True, "agent weights are not all finite numbers"),
    ],
)
def test_a_tampered_network_file_is_refused_with_one_line(tmp_path, meta, nan, message):
    pt = _tampered_mlp(tmp_path, meta, nan)
    with pytest.raises(RacelogError, match=message):
        load_agent(pt)


@pytest.mark.parametrize(
    "edit, message",
    [
        ({"classes": -3}, "classes must be action indices 0-8"),
        ({"classes": 9}, "classes must be action indices 0-8"),
        ({"scale": 0.0}, "'scale' has zeros"),
        ({"coef": float("nan")}, "not all finite numbers"),
    ],
)
def test_a_tampered_linear_file_is_refused_with_one_line(tmp_path, edit, message):
    cols, _ = datasets.generate(TRACK, datasets.parse_recipe("RS-RV"), 500, seed=2)
    x = np.stack([cols[c] for c in FEATURE_NAMES], axis=1).astype(np.float32)
    policy = train_linear("lr", x, cols["action"].astype(np.int64), seed=0)
    npz = save_linear(tmp_path / "lin", policy, TRACK)
    with np.load(npz) as z:
        arrays = dict(z)
    for key, value in edit.items():
        arrays[key] = np.full_like(arrays[key], value)
    np.savez(npz, **arrays)
    with pytest.raises(RacelogError, match=message):
        load_agent(npz)


def test_torch_files_read_without_torch_give_torch_s_own_tensors(tmp_path):
    """What ``torch.load(weights_only=True)`` gives, for a saved agent and for tensors
    that are strided views of a shared storage."""
    from racelog.agents.torchfile import read_tensors

    torch.manual_seed(0)
    pt = save_agent(tmp_path / "a", QNetwork(35.0), TRACK)
    base = torch.randn(5, 6, dtype=torch.float64)
    torch.save({"t": base.t(), "part": base[1:, ::2], "ints": torch.arange(7)}, tmp_path / "v.pt")
    for path in (pt, tmp_path / "v.pt"):
        ours, theirs = read_tensors(path), torch.load(path, weights_only=True)
        assert set(ours) == set(theirs)
        for k, v in theirs.items():
            assert ours[k].dtype == v.numpy().dtype and np.array_equal(ours[k], v.numpy()), k


class _Code:
    def __reduce__(self):
        return (print, ("this ran",))


def test_a_torch_file_holding_code_or_bad_tensors_is_refused(tmp_path, capsys):
    from racelog.agents.torchfile import NotATensorFile, _rebuild_tensor, read_tensors

    torch.save({"w": torch.zeros(2), "x": _Code()}, tmp_path / "code.pt")
    with pytest.raises(NotATensorFile, match="refuses .*print"):
        read_tensors(tmp_path / "code.pt")
    assert "this ran" not in capsys.readouterr().out
    storage = np.zeros(4, np.float32)
    with pytest.raises(NotATensorFile, match="outside its storage"):
        _rebuild_tensor(storage, 2, (3,), (1,), False, {})
    with pytest.raises(NotATensorFile, match="negative"):
        _rebuild_tensor(storage, 0, (2,), (-1,), False, {})
    with pytest.raises(NotATensorFile, match="outside its storage"):  # no 4 GB from 16 bytes
        _rebuild_tensor(storage, 0, (10**9,), (0,), False, {})
    # a damaged file, at 40 places: a clean refusal (or the untouched agent), nothing else
    pt = save_agent(tmp_path / "a", QNetwork(35.0), TRACK)
    good = pt.read_bytes()
    (tmp_path / "b.json").write_text(pt.with_suffix(".json").read_text())
    refused = 0
    for at in range(0, len(good) - 16, len(good) // 40):
        (tmp_path / "b.pt").write_bytes(good[:at] + b"\x5a" * 16 + good[at + 16 :])
        try:
            load_agent(tmp_path / "b")
        except RacelogError as exc:
            refused += 1
            assert "b.pt: " in str(exc) and "\n" not in str(exc)
    assert refused >= 30


def test_a_saved_network_acts_as_the_network_it_was_saved_from(tmp_path):
    """Q-values in numpy equal torch's to float32 rounding, and so do greedy actions
    (on features of states the agent meets)."""
    torch.manual_seed(1)
    net = QNetwork(input_scale(TRACK))
    loaded = load_agent(save_agent(tmp_path / "a", net, TRACK))
    rng = np.random.default_rng(0)
    x = (rng.random((5000, 15), dtype=np.float32) * 40).astype(np.float32)
    with torch.no_grad():
        q = net(torch.from_numpy(x)).numpy()
    ours = loaded.mlp.q_values(x)
    np.testing.assert_allclose(ours, q, rtol=1e-5, atol=1e-5)
    gap = np.sort(q, axis=1)[:, -1] - np.sort(q, axis=1)[:, -2]
    clear = gap > 1e-4  # not a near-tie that rounding could flip
    assert clear.mean() > 0.99
    assert np.array_equal(ours.argmax(1)[clear], q.argmax(1)[clear])

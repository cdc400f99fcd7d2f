"""Agents from outside racelog: callables, Agent objects, torch modules, ONNX files and
Stable-Baselines3 models, evaluated like racelog's own; broken ones end in one line."""

from __future__ import annotations

import json

import numpy as np
import pytest

import racelog
from racelog.agents.greedy import LinearPolicy
from racelog.agents.saved import export_onnx, save_agent, save_linear
from racelog.errors import RacelogError
from racelog.model.features import N_FEATURES
from racelog.model.track import load_map
from racelog.store.queries import run_query

MAP = "barto-small"
SETTINGS = "NS-ZV-D,RS-ZV-N"


def _linear(seed: int = 0) -> LinearPolicy:
    rng = np.random.default_rng(seed)
    coef = rng.normal(size=(9, N_FEATURES))
    return LinearPolicy(coef, rng.normal(size=9), np.zeros(N_FEATURES), np.ones(N_FEATURES),
                        np.arange(9))  # fmt: skip


def _episodes(root, run_id):
    _, rows = run_query(
        "SELECT setting, episode, start_x, start_y, outcome, steps, discounted_return "
        f"FROM episodes WHERE run_id = '{run_id}' ORDER BY setting, episode",
        root,
    )
    return rows


def _eval(agents, root, **kw):
    return racelog.evaluate(agents, map=MAP, episodes=200, settings=SETTINGS, root=root,
                            progress=False, **kw)  # fmt: skip


def test_a_callable_records_the_same_episodes_as_the_same_policy_saved(tmp_path):
    track = load_map(MAP)
    lin = _linear()
    save_linear(tmp_path / "agents" / "lin", lin, track)
    saved = _eval([f"lin={tmp_path / 'agents' / 'lin.npz'}"], tmp_path / "R")
    given = _eval([racelog.Agent("lin", lin.act)], tmp_path / "R")
    rows = _episodes(tmp_path / "R", saved.run_id)
    assert len(rows) == 400 and rows == _episodes(tmp_path / "R", given.run_id)
    exact = {(r["agent"], r["setting"]): r["p_goal"] for r in given.exact}
    assert exact == {(r["agent"], r["setting"]): r["p_goal"] for r in saved.exact}
    manifest = json.loads((given.path / "run.json").read_text())
    (source,) = manifest["agent_sources"]
    assert source["kind"] == "agent" and source["name"] == "lin"


def test_a_plain_function_and_a_torch_module(tmp_path):
    torch = pytest.importorskip("torch")

    def idle(features, states, t):
        return np.full(len(states), 4)

    net = torch.nn.Sequential(torch.nn.Linear(N_FEATURES, 9))
    result = _eval([idle, net], tmp_path / "R")
    agents = {r["agent"] for r in result.success}
    assert agents == {"idle", "sequential"}
    idle_rows = [r for r in result.success if r["agent"] == "idle"]
    assert all(r["timeout_rate"] + r["crash_rate"] == 1.0 for r in idle_rows)
    sources = json.loads((result.path / "run.json").read_text())["agent_sources"]
    assert [s["kind"] for s in sources] == ["python", "torch"]
    assert sources[0]["source"].endswith("idle")


def test_a_torch_module_acts_on_one_thread_and_leaves_the_callers_setting(tmp_path):
    """Small batches on one thread (a second one waits ~10 ms a layer beside other
    work); the caller's thread count is restored after every call."""
    torch = pytest.importorskip("torch")
    seen = []

    class Counting(torch.nn.Module):
        def forward(self, x):
            seen.append(torch.get_num_threads())
            return torch.zeros(len(x), 9)

    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        _eval([Counting()], tmp_path / "R")
        assert seen and set(seen) == {1}
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


def test_an_onnx_export_acts_like_its_saved_network(tmp_path):
    torch = pytest.importorskip("torch")
    pytest.importorskip("onnxruntime")
    from racelog.agents.networks import QNetwork

    track = load_map(MAP)
    torch.manual_seed(0)
    save_agent(tmp_path / "agents" / "net", QNetwork(10.0, (32, 16)), track)
    onnx_path = export_onnx(tmp_path / "agents" / "net.pt", tmp_path / "net.onnx")
    result = _eval([f"pt={tmp_path / 'agents' / 'net.pt'}", f"onnx:{onnx_path}"], tmp_path / "R")
    by = {(r["agent"], r["setting"]): r["goal_rate"] for r in result.success}
    for setting in SETTINGS.split(","):
        assert by["pt", setting] == by["net", setting]
    sources = json.loads((result.path / "run.json").read_text())["agent_sources"]
    assert sources[1]["kind"] == "onnx" and len(sources[1]["sha256"]) == 64


@pytest.mark.slow
def test_an_sb3_model_from_python_and_from_its_file(tmp_path, cli):
    sb3 = pytest.importorskip("stable_baselines3")
    import racelog.model.env  # noqa: F401 - registers racelog/Racetrack-v0
    from racelog.model.env import RacetrackEnv

    env = RacetrackEnv(MAP, "RS-N")
    model = sb3.PPO("MlpPolicy", env, n_steps=64, batch_size=32, seed=0, device="cpu")
    model.learn(128)
    model.save(tmp_path / "ppo.zip")
    from_python = _eval([model], tmp_path / "R", exact=False)
    spec = f"sb3:{tmp_path / 'ppo.zip'}"
    p = cli("eval", "--agent", spec, "--trust", "--map", MAP, "--episodes", "200",
            "--settings", SETTINGS, "--no-exact", "--root", tmp_path / "R")  # fmt: skip
    assert p.returncode == 0, p.stderr
    (run,) = [m for m in racelog.runs(tmp_path / "R") if m["run_id"] != from_python.run_id]
    assert _episodes(tmp_path / "R", run["run_id"]) == _episodes(tmp_path / "R", from_python.run_id)
    assert run["trust"] is True and run["agent_sources"][0]["kind"] == "sb3"
    refused = cli("eval", "--agent", f"sb3:{tmp_path / 'ppo.zip'}", "--map", MAP,
                  "--root", tmp_path / "R")  # fmt: skip
    assert refused.returncode != 0 and "--trust" in refused.stderr
    assert "Traceback" not in refused.stderr


BROKEN = {
    "shape": lambda f, s, t: np.zeros((len(s), 2), dtype=int),
    "nan": lambda f, s, t: np.full(len(s), np.nan),
    "nine": lambda f, s, t: np.full(len(s), 9),
    "raises": lambda f, s, t: 1 / 0,
    "text": lambda f, s, t: np.array(["a"] * len(s)),
}


@pytest.mark.parametrize("what", sorted(BROKEN))
def test_a_broken_agent_ends_in_one_line_and_records_nothing(tmp_path, what):
    root = tmp_path / "R"
    root.mkdir()
    with pytest.raises(RacelogError, match=f"agent '{what}'") as err:
        _eval([racelog.Agent(what, BROKEN[what])], root)
    assert "\n" not in str(err.value)
    assert not [p for p in root.iterdir() if (p / "run.json").exists()]


def test_a_bad_object_and_a_bad_onnx_file_end_in_one_line(tmp_path, cli):
    with pytest.raises(RacelogError, match="give a spec string"):
        _eval([42], tmp_path / "R")
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not a model")
    p = cli("eval", "--agent", f"onnx:{bad}", "--map", MAP, "--root", tmp_path / "R")
    assert p.returncode != 0 and "not a readable ONNX model" in p.stderr
    assert "Traceback" not in p.stderr and len(p.stderr.strip().splitlines()) == 1


def _onnx_gemm(path, w: np.ndarray, b: np.ndarray):
    """An ONNX model features (N, 15) -> features @ w.T + b, written with the onnx helpers."""
    onnx = pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    from onnx import TensorProto, helper, numpy_helper

    graph = helper.make_graph(
        [helper.make_node("Gemm", ["features", "w", "b"], ["values"], transB=1)],
        "gemm",
        [helper.make_tensor_value_info("features", TensorProto.FLOAT, ["n", N_FEATURES])],
        [helper.make_tensor_value_info("values", TensorProto.FLOAT, ["n", len(b)])],
        [
            numpy_helper.from_array(w.astype(np.float32), "w"),
            numpy_helper.from_array(b.astype(np.float32), "b"),
        ],  # fmt: skip
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.save(model, str(path))
    return path


def test_an_onnx_model_of_the_wrong_shape_or_nan_values_is_refused_before_any_run(tmp_path, cli):
    five = _onnx_gemm(tmp_path / "five.onnx", np.ones((5, N_FEATURES)), np.zeros(5))
    nan = _onnx_gemm(tmp_path / "nan.onnx", np.ones((9, N_FEATURES)), np.full(9, np.nan))
    for path, message in ((five, "gives 5 values a state: expected 9"),
                          (nan, "non-finite action value")):  # fmt: skip
        p = cli("eval", "--agent", f"onnx:{path}", "--map", MAP, "--root", tmp_path / "R")
        assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr
        (line,) = p.stderr.strip().splitlines()
        assert message in line
    assert not (tmp_path / "R").exists()
    for spec, message in (("onnx:", "names no file: give onnx:PATH.onnx"),
                          (f"onnx:{tmp_path}", "is a folder, not a .onnx file"),
                          ("sb3:", "names no file: give sb3:PATH.zip")):  # fmt: skip
        p = cli("eval", "--agent", spec, "--trust", "--map", MAP, "--root", tmp_path / "R")
        assert p.returncode == 2 and message in p.stderr, p.stderr

"""Saved agents: their safe on-disk format, and turning any agent spec into an Agent.

A saved agent is two files side by side: ``NAME.pt`` (a torch state_dict of tensors,
read without torch and without running any code it might hold, ``torchfile``) or
``NAME.npz`` (a linear agent's arrays) and ``NAME.json`` (what it needs to run:
kind, feature layout, network shape, input scale, map name and sha256, and
provenance). Specs users type: ``random``, ``expert``, ``optimal``,
``RUN_ID:NAME`` (an agent saved in a run of the recordings root) or a path.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from racelog.agents import external
from racelog.agents.greedy import MLP, LinearPolicy, greedy_policy, remembered
from racelog.agents.policy import BUILTIN, Agent, builtin_agent
from racelog.agents.torchfile import NotATensorFile, read_tensors
from racelog.errors import RacelogError, first_line
from racelog.extras import require
from racelog.model.features import FEATURE_NAMES, N_FEATURES
from racelog.model.physics import ACTIONS
from racelog.model.track import Track
from racelog.store.runs import NAME_RE, run_folder


@dataclass
class SavedAgent:
    """A saved network: its layers as arrays (``greedy.MLP``) and its metadata."""

    name: str
    mlp: MLP
    meta: dict[str, Any]

    def policy(self, track: Track | None = None):
        return greedy_policy(self.mlp, track)

    @property
    def network(self):
        """The network as a torch module (imports torch), e.g. to train it further."""
        from racelog.agents.networks import network_of

        return network_of(self.mlp)


def save_linear(path_stem: Path, policy: LinearPolicy, track: Track, **meta: Any) -> Path:
    """Write NAME.npz (plain arrays, no pickle) and NAME.json."""
    path_stem.parent.mkdir(parents=True, exist_ok=True)
    npz = path_stem.with_suffix(".npz")
    np.savez(
        npz,
        coef=policy.coef,
        intercept=policy.intercept,
        mean=policy.mean,
        scale=policy.scale,
        classes=policy.classes,
    )
    info = {
        "format": "racelog-agent-1",
        "kind": "linear",
        "features": list(FEATURE_NAMES),
        "map": {"name": track.name, "sha256": track.sha256},
        **meta,
    }
    path_stem.with_suffix(".json").write_text(json.dumps(info, indent=2))
    return npz


def save_agent(path_stem: Path, network, track: Track, **meta: Any) -> Path:
    """Write NAME.pt and NAME.json of a ``QNetwork``; returns the .pt path."""
    import torch

    path_stem.parent.mkdir(parents=True, exist_ok=True)
    pt, js = path_stem.with_suffix(".pt"), path_stem.with_suffix(".json")
    state = {k: v.detach().clone() for k, v in network.state_dict().items()}
    torch.save(state, pt)
    hidden = [len(v) for k, v in state.items() if k.endswith(".bias")][:-1]  # the network's own
    info = {
        "format": "racelog-agent-1",
        "kind": "mlp",
        "features": list(FEATURE_NAMES),
        "layers": [N_FEATURES, *hidden, len(ACTIONS)],
        "input_scale": float(network.input_scale),
        "map": {"name": track.name, "sha256": track.sha256},
        **meta,
    }
    js.write_text(json.dumps(info, indent=2))
    return pt


def _agent_files(path: Path) -> tuple[Path, Path] | None:
    js = path.with_suffix(".json")
    for suffix in (".pt", ".npz"):
        if path.with_suffix(suffix).is_file() and js.is_file():
            return path.with_suffix(suffix), js
    return None


def load_agent(path: Path, name: str | None = None):
    """A saved agent (MLP or linear) with a ``policy()`` and its metadata ``meta``."""
    files = _agent_files(path)
    if files is None:
        raise RacelogError(
            f"{path}: not a saved racelog agent (needs NAME.pt or NAME.npz beside NAME.json)"
        )
    weights, js = files
    meta = read_meta(js)
    if meta["kind"] == "linear":
        try:
            with np.load(weights, allow_pickle=False) as z:
                lin = LinearPolicy(z["coef"], z["intercept"], z["mean"], z["scale"], z["classes"])
        except (OSError, ValueError, KeyError) as exc:
            raise RacelogError(
                f"{weights}: cannot load agent arrays ({type(exc).__name__})"
            ) from None
        _check_linear(lin, weights)
        return SavedLinear(name or weights.stem, lin, meta)
    hidden, _ = _network_shape(meta, js)
    try:
        tensors = read_tensors(weights)
    except NotATensorFile as exc:
        raise RacelogError(f"{weights}: cannot load agent weights ({exc})") from None
    return SavedAgent(name or weights.stem, _mlp(tensors, hidden, weights), meta)


KINDS = ("mlp", "linear")  # a saved agent's kind: a network (.pt) or a linear model (.npz)
MAX_META_BYTES = 1 << 20


def read_meta(js: Path) -> dict[str, Any]:
    """A saved agent's metadata (NAME.json), checked field by field: one line naming the
    file and the field for anything else."""
    try:
        with open(js, "rb") as fh:
            raw = fh.read(MAX_META_BYTES + 1)
        if len(raw) > MAX_META_BYTES:
            raise RacelogError(f"{js}: agent metadata larger than {MAX_META_BYTES:,} bytes")
        meta = json.loads(raw.decode("utf-8"))
    except OSError as exc:
        raise RacelogError(f"{js}: cannot read agent metadata ({exc.strerror or exc})") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise RacelogError(f"{js}: unreadable agent metadata ({first_line(exc)})") from None
    if not isinstance(meta, dict):
        raise RacelogError(f"{js}: agent metadata must be a JSON object, got {type(meta).__name__}")
    if meta.get("format") != "racelog-agent-1" or meta.get("features") != list(FEATURE_NAMES):
        raise RacelogError(f"{js}: not a racelog agent or an unknown feature layout")
    if meta.get("kind") not in KINDS:
        raise RacelogError(
            f"{js}: 'kind' must be one of {', '.join(KINDS)}, got {meta.get('kind')!r}"
        )
    trained_on = meta.get("map")
    if not (
        isinstance(trained_on, dict)
        and isinstance(trained_on.get("name"), str)
        and isinstance(trained_on.get("sha256"), str)
    ):
        raise RacelogError(
            f'{js}: \'map\' must be {{"name": ..., "sha256": ...}}, got {trained_on!r}'[:300]
        )
    return meta


def _mlp(tensors: dict[str, np.ndarray], hidden: tuple[int, ...], weights: Path) -> MLP:
    """A QNetwork's state (net.0.weight, net.0.bias, net.2..., input_scale) as an MLP,
    its shapes those the metadata gives and every number finite."""
    widths = [len(FEATURE_NAMES), *hidden, len(ACTIONS)]
    shapes = {"input_scale": ()}
    for i, (n_in, n_out) in enumerate(zip(widths[:-1], widths[1:], strict=True)):
        shapes[f"net.{2 * i}.weight"], shapes[f"net.{2 * i}.bias"] = (n_out, n_in), (n_out,)
    got = {k: v.shape for k, v in tensors.items()}
    if got != shapes or any(v.dtype != np.float32 for v in tensors.values()):
        shape = f"tensors {got} of a network of layers {widths}"
        raise RacelogError(f"{weights}: cannot load agent weights ({shape})"[:300])
    if not all(np.isfinite(v).all() for v in tensors.values()):
        raise RacelogError(f"{weights}: agent weights are not all finite numbers")
    scale = np.float32(tensors["input_scale"])
    if not scale > 0:
        raise RacelogError(f"{weights}: agent 'input_scale' must be a positive number")
    n = len(widths) - 1
    return MLP(
        [tensors[f"net.{2 * i}.weight"] for i in range(n)],
        [tensors[f"net.{2 * i}.bias"] for i in range(n)],
        scale,
    )


MAX_WIDTH, MAX_HIDDEN_LAYERS = 4096, 8  # a saved network larger than this is refused


def _network_shape(meta: dict[str, Any], js: Path) -> tuple[tuple[int, ...], float]:
    """Hidden widths and input scale of a saved network, checked before anything is built."""
    layers, scale = meta.get("layers"), meta.get("input_scale")
    ok_layers = (
        isinstance(layers, list)
        and 2 <= len(layers) <= MAX_HIDDEN_LAYERS + 2
        and all(isinstance(w, int) and not isinstance(w, bool) for w in layers)
        and layers[0] == len(FEATURE_NAMES)
        and layers[-1] == len(ACTIONS)
        and all(1 <= w <= MAX_WIDTH for w in layers[1:-1])
    )
    if not ok_layers:
        raise RacelogError(
            f"{js}: 'layers' must be [{len(FEATURE_NAMES)}, up to {MAX_HIDDEN_LAYERS} widths in "
            f"[1, {MAX_WIDTH}], {len(ACTIONS)}], got {layers!r}"[:300]
        )
    if not isinstance(scale, int | float) or isinstance(scale, bool) or not 0 < scale < 1e9:
        raise RacelogError(f"{js}: 'input_scale' must be a positive number, got {scale!r}")
    return tuple(layers[1:-1]), float(scale)


def _check_linear(lin: LinearPolicy, weights: Path) -> None:
    """Shapes, finite values and action indices of a saved linear agent."""
    k, n = len(lin.classes), len(FEATURE_NAMES)
    arrays = {"coef": lin.coef, "intercept": lin.intercept, "mean": lin.mean, "scale": lin.scale}
    for key, a in {**arrays, "classes": lin.classes}.items():
        if a.dtype.kind not in "fiu":
            raise RacelogError(f"{weights}: agent array {key!r} holds {a.dtype}, not numbers")
    shapes = (lin.coef.shape, lin.intercept.shape, lin.mean.shape, lin.scale.shape)
    if shapes != ((k, n), (k,), (n,), (n,)) or lin.classes.ndim != 1 or k == 0:
        raise RacelogError(f"{weights}: agent arrays of the wrong shapes {shapes}")
    if not all(np.isfinite(a).all() for a in (lin.coef, lin.intercept, lin.mean, lin.scale)):
        raise RacelogError(f"{weights}: agent arrays are not all finite numbers")
    if (lin.scale == 0).any():
        raise RacelogError(f"{weights}: agent 'scale' has zeros")
    classes = lin.classes
    if classes.dtype.kind not in "iu" or classes.min() < 0 or classes.max() >= len(ACTIONS):
        raise RacelogError(f"{weights}: agent classes must be action indices 0-8")


@dataclass
class SavedLinear:
    name: str
    linear: LinearPolicy
    meta: dict[str, Any]

    def policy(self, track: Track | None = None):
        return self.linear.act if track is None else remembered(self.linear.act, track)


def validate_label(label: str) -> str:
    """An agent label: what SQL and file names will carry."""
    if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.:-]{0,79}", label):
        raise RacelogError(
            f"invalid agent label {label!r}: use letters, digits, '.', '_', ':' or '-'"
        )
    return label


def resolve_agent(
    spec: str,
    track: Track,
    root: Path,
    speed_bound: int,
    noise_prob: float,
    seed: int,
    trust: bool = False,
) -> Agent:
    """An evaluable Agent from a user's spec; checks a saved agent's map.

    ``LABEL=SPEC`` gives the agent the name LABEL in the recordings; ``onnx:PATH`` and
    ``sb3:PATH`` (only with ``trust``: SB3 unpickles) are files of other formats.
    """
    if not spec.strip():
        raise RacelogError(f"an empty agent: use {', '.join(BUILTIN)}, RUN_ID:NAME or a path")
    label, eq, rest = spec.partition("=")
    if eq and label and not Path(spec).exists():
        validate_label(label)
        agent = resolve_agent(rest, track, root, speed_bound, noise_prob, seed, trust)
        return Agent(label, agent.policy, agent.deterministic)
    if spec in BUILTIN:
        return builtin_agent(spec, track, speed_bound, noise_prob, seed)
    if spec.startswith("onnx:"):
        path = Path(spec[len("onnx:") :])
        agent = external.onnx_agent(path, path.stem)  # the file first, then its name
        validate_label(agent.name)
        return agent
    if spec.startswith("sb3:"):
        path = Path(spec[len("sb3:") :])
        agent = external.sb3_agent(path, path.stem, trust)
        validate_label(agent.name)
        return agent
    if ":" in spec and not Path(spec).exists():
        run_id, name = spec.split(":", 1)
        run = run_folder(root, run_id)
        if not (run / "run.json").is_file():
            raise RacelogError(f"unknown agent {spec!r}: no run {run_id!r} under {root}")
        if not NAME_RE.match(name):
            raise RacelogError(f"unknown agent {spec!r}: {name!r} is no agent name of a run")
        path = run / "agents" / name
        if _agent_files(path) is None and path.with_suffix(".zip").is_file():  # SB3's
            return external.sb3_agent(path.with_suffix(".zip"), validate_label(spec), trust)
        if _agent_files(path) is None:
            have = sorted(
                {p.stem for p in (run / "agents").glob("*.json")}
                | {p.stem for p in (run / "agents").glob("*.zip")}
            )
            listing = ", ".join(have) or "none"
            raise RacelogError(f"unknown agent {spec!r}: run {run_id} has agents {listing}")
        label = spec
    else:
        path = Path(spec)
        if _agent_files(path) is None:
            raise RacelogError(
                f"unknown agent {spec!r}: use {', '.join(BUILTIN)}, RUN_ID:NAME, a path "
                "to a saved agent (NAME.pt or NAME.npz), onnx:PATH or sb3:PATH"
            )
        label = path.stem
    saved = load_agent(path)
    trained_on = saved.meta["map"]
    if trained_on["sha256"] != track.sha256:
        raise RacelogError(
            f"agent {spec!r} was trained on map {trained_on.get('name')!r}, not {track.name!r}"
        )
    return Agent(label, saved.policy(track))


def export_onnx(agent_path: str | Path, out: str | Path) -> Path:
    """Write a saved racelog network agent (``NAME.pt``) as an ONNX model from the raw
    features (N, 15) float32 to its 9 action values, the input scale inside the graph
    (needs the ``onnx`` package); ``onnx:OUT`` then evaluates it."""
    require("onnx", "exporting to ONNX", ("onnx",))
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    saved = load_agent(Path(agent_path).with_suffix(""))
    mlp = getattr(saved, "mlp", None)
    if mlp is None:
        raise RacelogError(f"{agent_path}: a linear agent; only network agents export to ONNX")
    inits = [numpy_helper.from_array(np.array([mlp.input_scale], dtype=np.float32), "scale")]
    nodes = [helper.make_node("Div", ["features", "scale"], ["h0"])]
    last = len(mlp.weights) - 1
    for i, (w, b) in enumerate(zip(mlp.weights, mlp.biases, strict=True)):
        inits += [numpy_helper.from_array(w, f"w{i}"), numpy_helper.from_array(b, f"b{i}")]
        out_name = "values" if i == last else f"z{i}"
        nodes.append(helper.make_node("Gemm", [f"h{i}", f"w{i}", f"b{i}"], [out_name], transB=1))
        if i < last:
            nodes.append(helper.make_node("Relu", [out_name], [f"h{i + 1}"]))
    graph = helper.make_graph(
        nodes,
        f"racelog-{saved.name}",
        [helper.make_tensor_value_info("features", TensorProto.FLOAT, ["n", N_FEATURES])],
        [helper.make_tensor_value_info("values", TensorProto.FLOAT, ["n", 9])],
        inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    onnx.save(model, str(out))
    return out

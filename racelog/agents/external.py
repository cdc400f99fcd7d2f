"""Agents from outside racelog: a batched callable, an ``Agent``, a torch module, a
Stable-Baselines3 model, an ONNX file.

A policy is ``policy(features, states, t) -> actions``: features (N, 15) float32 in
``FEATURE_NAMES`` order (the gymnasium environments' observations), states (N, 4)
int64 (x, y, vx, vy), t the step, actions (N,) integers in 0..8 (``ACTIONS``). Every
outside policy is wrapped by ``checked``, so a wrong shape, a NaN, an action outside
0..8 or an exception ends in one line naming the agent; ``probe`` runs it on every
state of the map before anything is recorded. ``describe`` gives what a run's manifest
records of each agent (kind, source, class, sha256 of its file).
"""

from __future__ import annotations

import contextlib
import hashlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from racelog.agents.policy import Agent, Policy
from racelog.errors import RacelogError, first_line
from racelog.extras import require
from racelog.model.features import N_FEATURES, FeatureTable
from racelog.model.oracles import oracle_for
from racelog.model.track import Track

PREFIXES = ("onnx:", "sb3:")  # agent specs of files in other formats


def _body(spec: str) -> str:
    """A spec without its ``LABEL=``."""
    label, eq, rest = spec.partition("=")
    return rest if eq and label and not Path(spec).exists() else spec


def is_outside(spec: Any) -> bool:
    """Whether an agent comes from outside racelog (a Python object or another format)."""
    return not isinstance(spec, str) or _body(spec).startswith(PREFIXES)


def sha256_of(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def checked(name: str, policy: Policy) -> Policy:
    """``policy`` with its answers checked: one clear line for a broken agent."""

    def act(features, states, t):
        try:
            out = policy(features, states, t)
        except RacelogError:
            raise
        except Exception as exc:  # noqa: BLE001 - any failure of outside code is the agent's
            raise RacelogError(f"agent {name!r} failed: {type(exc).__name__}: {exc}") from None
        return check_actions(name, out, len(states))

    return act


def check_actions(name: str, out: Any, n: int) -> np.ndarray:
    """Actions (n,) int64 in 0..8 from what an agent returned, or one line saying why not."""
    arr = np.asarray(out)
    if arr.shape != (n,):
        raise RacelogError(
            f"agent {name!r} returned shape {arr.shape} for {n} states: expected ({n},), "
            "one action index per state"
        )
    if arr.dtype.kind == "f":
        if not np.isfinite(arr).all():
            raise RacelogError(f"agent {name!r} returned a non-finite action (NaN or inf)")
        if (arr != np.round(arr)).any():
            raise RacelogError(f"agent {name!r} returned a fractional action, not an index 0..8")
    elif arr.dtype.kind not in "iub":
        raise RacelogError(f"agent {name!r} returned {arr.dtype} values, not action indices")
    arr = arr.astype(np.int64)
    if n and (arr.min() < 0 or arr.max() > 8):
        bad = int(arr[(arr < 0) | (arr > 8)][0])
        raise RacelogError(f"agent {name!r} returned action {bad}, outside 0..8")
    return arr


def probe(agent: Agent, track: Track, speed_bound: int, noise_prob: float) -> bool:
    """Run the agent on every state of the map's oracle (the states any evaluation can
    meet) before anything is recorded; whether it is deterministic there (the same
    actions at step 0 and step 1: then its exact figures are computed)."""
    oracle = oracle_for(track, speed_bound, noise_prob)
    features = FeatureTable(track).of_states(oracle.states)
    first = agent.policy(features, oracle.states, 0)
    return bool(np.array_equal(first, agent.policy(features, oracle.states, 1)))


def from_object(obj: Any, name: str | None = None, input_scale: float = 1.0) -> Agent:
    """An Agent from a Python object: an ``Agent``, a torch module from the 15 features
    (divided by ``input_scale``) to 9 action values, an SB3 model (``predict``), or a
    callable policy. ``name`` labels it (default: the agent's or the object's name)."""
    if isinstance(obj, Agent):
        return Agent(name or obj.name, checked(name or obj.name, obj.policy))
    label = name or _default_name(obj)
    if _is_torch_module(obj):
        return Agent(label, checked(label, _module_policy(obj, input_scale)))
    if hasattr(obj, "predict") and hasattr(obj, "policy"):  # a Stable-Baselines3 model
        return Agent(label, checked(label, _sb3_policy(obj)))
    if callable(obj):
        return Agent(label, checked(label, obj))
    raise RacelogError(
        f"agent {label!r} is a {type(obj).__name__}: give a spec string, an Agent, a callable "
        "policy(features, states, t), a torch module or an SB3 model"
    )


def _default_name(obj: Any) -> str:
    name = getattr(obj, "__name__", None) or type(obj).__name__.lower()
    return "policy" if name == "<lambda>" else name


def _is_torch_module(obj: Any) -> bool:
    import sys

    torch = sys.modules.get("torch")  # a module can only exist if torch is imported
    return torch is not None and isinstance(obj, torch.nn.Module)


@contextlib.contextmanager
def one_torch_thread() -> Iterator[None]:
    """Torch on one thread for a call: an evaluation step is a small batch, and beside
    other work a second thread waits for it (docs/benchmarks.md, 7995619)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _module_policy(module, input_scale: float) -> Policy:
    import torch

    def act(features, states, t):
        with torch.no_grad(), one_torch_thread():
            x = torch.as_tensor(np.asarray(features, dtype=np.float32) / np.float32(input_scale))
            values = module(x)
        if tuple(values.shape) != (len(states), 9):
            raise RacelogError(
                f"torch module returned shape {tuple(values.shape)}: expected (N, 9) action values"
            )
        return values.argmax(dim=1).numpy()

    return act


def _sb3_policy(model) -> Policy:
    def act(features, states, t):
        with one_torch_thread():
            actions, _ = model.predict(np.asarray(features, dtype=np.float32), deterministic=True)
        return np.asarray(actions).reshape(-1)

    return act


def describe(spec: Any, agent: Agent) -> dict[str, Any]:
    """What a manifest records of one agent: kind, source, class and file sha256."""
    if isinstance(spec, str):
        body = _body(spec)
        for prefix in PREFIXES:
            if body.startswith(prefix):
                path = Path(body[len(prefix) :])
                return {"name": agent.name, "kind": prefix[:-1], "source": str(path),
                        "class": None, "sha256": sha256_of(path)}  # fmt: skip
        return {"name": agent.name, "kind": "spec", "source": body, "class": None, "sha256": None}
    cls = type(spec)
    kind = "sb3" if hasattr(spec, "predict") and hasattr(spec, "policy") else "python"
    if _is_torch_module(spec):
        kind = "torch"
    elif isinstance(spec, Agent):
        kind = "agent"
    named = spec if hasattr(spec, "__qualname__") else cls  # a function names itself
    source = f"{getattr(named, '__module__', '?')}.{named.__qualname__}"
    return {"name": agent.name, "kind": kind, "source": source, "class": cls.__qualname__,
            "sha256": None}  # fmt: skip


# --- files --------------------------------------------------------------------------


def _check_file(kind: str, path: Path, suffix: str) -> None:
    """The file of an ``onnx:``/``sb3:`` agent, or one line saying what it is instead."""
    if str(path) in ("", "."):
        raise RacelogError(f"agent '{kind}:' names no file: give {kind}:PATH{suffix}")
    if path.is_dir():
        raise RacelogError(f"agent '{kind}:{path}': {path} is a folder, not a {suffix} file")
    if not path.is_file():
        raise RacelogError(f"unknown agent '{kind}:{path}': no such file")


def onnx_agent(path: Path, name: str) -> Agent:
    """An ONNX file (onnxruntime, CPU) from features (N, 15) float32 to action values
    (N, 9), whose argmax is taken, or to action indices (N,)."""
    require("onnx", "onnx agents", ("onnxruntime",))
    import onnxruntime as ort

    _check_file("onnx", path, ".onnx")
    try:
        options = ort.SessionOptions()  # small batches: one thread, as for torch
        options.intra_op_num_threads = options.inter_op_num_threads = 1
        session = ort.InferenceSession(
            str(path), sess_options=options, providers=["CPUExecutionProvider"]
        )
    except Exception as exc:  # noqa: BLE001 - onnxruntime's own errors
        raise RacelogError(f"onnx:{path}: not a readable ONNX model ({first_line(exc)})") from None
    inputs = session.get_inputs()
    if len(inputs) != 1 or (inputs[0].shape and inputs[0].shape[-1] not in (N_FEATURES, None)):
        shapes = [i.shape for i in inputs]
        raise RacelogError(f"onnx:{path}: expects inputs {shapes}, not one (N, {N_FEATURES})")
    feed = inputs[0].name

    def act(features, states, t):
        out = session.run(None, {feed: np.asarray(features, dtype=np.float32)})[0]
        if out.ndim == 2:
            if out.shape[1] != 9:
                raise RacelogError(
                    f"onnx:{path} gives {out.shape[1]} values a state: expected 9 action "
                    "values (or one action index)"
                )
            if out.dtype.kind == "f" and not np.isfinite(out).all():
                raise RacelogError(f"onnx:{path} gives a non-finite action value (NaN or inf)")
            return out.argmax(axis=1)
        return out.reshape(-1)

    return Agent(name, checked(name, act))


def sb3_agent(path: Path, name: str, trust: bool) -> Agent:
    """A Stable-Baselines3 model file (``.zip``): its policy, rebuilt from the file's
    policy class and weights. SB3 unpickles parts of the file to read it, which can run
    any code the file holds: only with ``trust``."""
    _check_file("sb3", path, ".zip")
    if not trust:
        raise RacelogError(
            f"sb3:{path}: loading an SB3 model unpickles it, which can run code it holds; "
            "pass --trust (trust=True) if you trust the file (the run records it)"
        )
    require("sb3", "sb3 agents")
    from stable_baselines3.common.save_util import load_from_zip_file

    try:
        data, params, _ = load_from_zip_file(path, device="cpu", print_system_info=False)
        policy = data["policy_class"](
            data["observation_space"],
            data["action_space"],
            lambda _: 0.0,  # the learning rate schedule: unused when acting
            **(data.get("policy_kwargs") or {}),
        )
        policy.load_state_dict(params["policy"])
    except Exception as exc:  # noqa: BLE001 - SB3's and zipfile's own errors
        raise RacelogError(f"sb3:{path}: not a readable SB3 model ({first_line(exc)})") from None
    policy.set_training_mode(False)
    return Agent(name, checked(name, _sb3_policy(policy)))

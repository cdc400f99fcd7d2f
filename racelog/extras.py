"""racelog's optional extras: which modules each needs, and one clear line, before any work,
when a command needs an extra that is not installed."""

from __future__ import annotations

import importlib.util

from racelog.errors import RacelogError

# extra -> the top-level modules it installs (pyproject.toml's optional-dependencies)
EXTRAS: dict[str, tuple[str, ...]] = {
    "sb3": ("stable_baselines3",),
    "onnx": ("onnxruntime", "onnx"),
    "ray": ("ray",),
    "ui": ("starlette", "uvicorn", "jinja2", "plotly"),
}

SB3_ALGOS = ("PPO", "DQN", "A2C")  # the Stable-Baselines3 algorithms racelog trains


def installed(module: str) -> bool:
    """Whether ``module`` can be imported, found without importing it."""
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):
        return False


def require(extra: str, what: str, modules: tuple[str, ...] | None = None) -> None:
    """Raise one line naming ``racelog[extra]`` if a module of it is missing: ``what``
    says which part of the command needs it (``"--method ppo=sb3:PPO"``)."""
    missing = [m for m in (modules or EXTRAS[extra]) if not installed(m)]
    if missing:
        raise RacelogError(f"{what}: {missing[0]} is not installed; pip install 'racelog[{extra}]'")

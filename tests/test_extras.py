"""A base install (no extra): the commands that name no extra work, and a command that
needs one says so in one line before any work. The extras' modules are hidden from a
fresh racelog process by an import hook, as if they were not installed (CI's
scripts/fresh_install.sh runs the same commands in a venv that has no extra)."""

import os
import subprocess
import sys

import pytest
from conftest import RACELOG

HIDE = """
import sys

HIDDEN = {"stable_baselines3", "onnxruntime", "onnx", "ray", "starlette", "uvicorn", "plotly"}


class Hide:
    def find_spec(self, name, path=None, target=None):
        if name.partition(".")[0] in HIDDEN:
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
        return None


sys.meta_path.insert(0, Hide())
"""


@pytest.fixture
def base(tmp_path):
    """Run ``racelog ARGS`` (or ``python ARGS`` with ``python=True``) with the extras'
    modules hidden (a sitecustomize on PYTHONPATH)."""
    hook = tmp_path / "hook"
    hook.mkdir()
    (hook / "sitecustomize.py").write_text(HIDE)
    path = os.pathsep.join(filter(None, [str(hook), os.environ.get("PYTHONPATH")]))
    env = dict(os.environ, PYTHONPATH=path, HOME=str(tmp_path))

    def run(*args, python=False):
        cmd = [sys.executable, *args] if python else [*RACELOG, *map(str, args)]
        return subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=tmp_path)

    return run


def test_base_commands_run_with_the_extras_hidden(base, tmp_path):
    p = base("-c", "import ray", python=True)
    assert p.returncode == 1 and "No module named 'ray'" in p.stderr
    root = tmp_path / "r"
    p = base("eval", "--agent", "expert", "--agent", "random", "--map", "barto-small",
             "--episodes", "5", "--settings", "NS-ZV-D", "--root", root, "--name", "e")  # fmt: skip
    assert p.returncode == 0, p.stderr[-2000:]
    p = base("query", "success_rate", "--root", root)
    assert p.returncode == 0 and "expert" in p.stdout, p.stderr[-2000:]


@pytest.mark.parametrize(
    ("args", "extra", "what"),
    [
        (("study", "--scale", "smoke", "--method", "x=sb3:PPO"), "sb3", "--method x=sb3:PPO"),
        (("study", "--scale", "smoke", "--backend", "ray"), "ray", "--backend ray"),
        (("sweep", "dqn", "--grid", "tau=1e-3", "--backend", "ray"), "ray", "--backend ray"),
        (("record", "sb3", "--timesteps", "10"), "sb3", "record sb3"),
        (("eval", "--agent", "onnx:model.onnx", "--episodes", "1"), "onnx", "onnx agents"),
        (("eval", "--agent", "sb3:m.zip", "--trust", "--episodes", "1"), "sb3", "sb3 agents"),
        (("ui",), "ui", "racelog ui"),
    ],
)
def test_a_command_needing_an_extra_says_so_in_one_line_before_any_work(
    base, tmp_path, args, extra, what
):
    root = tmp_path / "r"
    (tmp_path / "model.onnx").write_bytes(b"not read")
    (tmp_path / "m.zip").write_bytes(b"not read")
    p = base(*args, "--root", root)
    assert p.returncode == 2, p.stderr[-2000:]
    (line,) = p.stderr.strip().splitlines()
    assert line.startswith(f"racelog: error: {what}: ") and "is not installed" in line
    assert line.endswith(f"pip install 'racelog[{extra}]'")
    assert not root.exists() or not any(root.iterdir()), "work began before the check"

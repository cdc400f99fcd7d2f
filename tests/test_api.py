"""The Python API as a user calls it, and the house's import rules."""

import ast
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

import racelog

REPO = Path(__file__).resolve().parent.parent
PACKAGE = REPO / "racelog"
# Each part of the package may import only parts at its own level or below.
LAYERS = {
    "racelog": 0,
    "racelog.errors": 0,
    "racelog.resources": 0,
    "racelog.signals": 0,
    "racelog.model": 1,
    "racelog.store": 2,
    "racelog.agents": 3,
    "racelog.learners": 4,
    "racelog.integrations": 4,
    "racelog.views": 5,
    "racelog.experiment": 6,
    "racelog.api": 7,
    "racelog.cli": 8,
    "racelog.__main__": 9,
}


def _layer(module: str) -> int:
    parts = module.split(".")
    for k in range(len(parts), 0, -1):
        if ".".join(parts[:k]) in LAYERS:
            return LAYERS[".".join(parts[:k])]
    raise KeyError(module)


def _imports(path: Path) -> set[str]:
    """Every racelog module a file imports, at the top or inside a function."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.startswith("racelog")}
        elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("racelog"):
            out |= {node.module} | {f"{node.module}.{a.name}" for a in node.names}
    return {m for m in out if m.split(".")[0] == "racelog"}


def _modules():
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(REPO).with_suffix("")
        name = ".".join(p for p in rel.parts if p != "__init__")
        yield name, path


def test_imports_only_point_down_and_nothing_imports_the_cli():
    wrong = []
    for name, path in _modules():
        if name == "racelog":  # __init__ re-exports the API lazily, on first use
            continue
        for imported in _imports(path):
            if imported.startswith("racelog.cli") and name != "racelog.__main__":
                wrong.append(f"{name} imports the CLI")
            elif imported in LAYERS or imported.rsplit(".", 1)[0] in LAYERS or "." in imported:
                try:
                    if _layer(imported) > _layer(name):
                        wrong.append(f"{name} imports {imported} (a level above it)")
                except KeyError:
                    pass
    assert not wrong, "\n".join(wrong)


def _import_graph() -> dict[str, set[str]]:
    """Module -> the racelog modules it imports (a name imported from a module counts as
    that module; the package's lazy ``racelog/__init__`` is left out)."""
    paths = dict(_modules())

    def module_of(name: str) -> str:
        while name not in paths and "." in name:
            name = name.rsplit(".", 1)[0]
        return name

    return {
        name: {module_of(m) for m in _imports(path)} - {name, "racelog"}
        for name, path in paths.items()
        if name != "racelog"
    }


def _circle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import circle of ``graph`` (its modules in order), or None."""
    state: dict[str, int] = {}  # 1 on the current path, 2 done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return path[path.index(nxt) :] + [nxt]
            if nxt not in state and (found := visit(nxt)):
                return found
        path.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (found := visit(node)):
            return found
    return None


def test_the_circle_finder_finds_a_two_module_circle():
    assert _circle({"a": {"b"}, "b": {"c"}, "c": {"b"}}) == ["b", "c", "b"]
    assert _circle({"a": {"b", "c"}, "b": {"c"}, "c": set()}) is None


def test_no_import_circle_at_module_or_function_level():
    circle = _circle(_import_graph())
    assert circle is None, " -> ".join(circle)


def _guide_example(section: str = "Python API") -> str:
    """The first Python example of a section of docs/guide.md (the README links to it)."""
    text = (REPO / "docs" / "guide.md").read_text()
    section = text[text.index(f"## {section}") :]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


@pytest.mark.slow
def test_the_guide_python_example_runs_as_written(tmp_path, cli):
    p = subprocess.run(
        [sys.executable, "-c", _guide_example()],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert p.returncode == 0, p.stderr
    listed = cli("runs", "--root", tmp_path / "R")
    assert listed.returncode == 0
    runs = [line.split()[0] for line in listed.stdout.splitlines()[1:]]
    assert len(runs) == 2 and [r.split("-")[0] for r in runs] == ["dqn", "eval"]
    assert all(r in p.stdout for r in runs)


@pytest.mark.slow
def test_api_results_are_data(tmp_path):
    r = racelog.record_dqn(
        map="barto-small",
        mode="RS-N",
        episodes=300,
        eval_episodes=50,
        root=tmp_path,
        name="d",
        settings="NS-ZV-D,RS-ZV-N",
        progress=False,
    )
    assert r.run_id == "d" and r.path == tmp_path / "d" and r.kind == "dqn"
    assert {(row["agent"], row["setting"]) for row in r.success} == {
        (a, s) for a in ("d:best", "d:final", "expert", "optimal") for s in ("NS-ZV-D", "RS-ZV-N")
    }
    assert r.goal_rate("expert", "NS-ZV-D") == 1.0
    assert r.training["episodes"] == 300 and r.training["transitions"] > 300
    run = racelog.open_run("d", root=tmp_path)
    assert run.status == "finished" and run.seed == 0 and run.agents == ["best", "final"]
    assert run.config["dqn"]["episodes"] == 300
    episodes = run.episodes()
    assert episodes.num_rows == 300 + 4 * 2 * 50
    per_phase = run.sql("SELECT phase, count(*) AS n FROM episodes GROUP BY phase ORDER BY phase")
    assert per_phase.to_pydict() == {"phase": ["eval", "train"], "n": [400, 300]}
    assert run.steps().num_rows == int(sum(episodes.column("steps").to_pylist()))
    e = racelog.evaluate(
        ["best=d:best", "random"],
        map="barto-small",
        episodes=20,
        root=tmp_path,
        settings=["NS-ZV-D"],
        progress=False,
        replays=1,
    )
    assert [row["agent"] for row in e.success] == ["best", "random"]
    assert e.goal_rate("best", "NS-ZV-D") == r.goal_rate("d:best", "NS-ZV-D")
    assert len(e.replays) == 2 and all(p.is_file() for p in e.replays)
    folder = e.replays[0].parent  # it says how to open them, as `racelog replay` says it
    assert f"(open with: rerun {folder}/" in e.text() and f"{folder}/layout.rbl" in e.text()
    assert (folder / "layout.rbl").is_file()
    shown = racelog.replay(e.run_id, root=tmp_path, agent="random", episode=[0, 1])
    assert len(shown.paths) == 2 and all(p.suffix == ".rrd" for p in shown.paths)
    with pytest.raises(racelog.errors.RacelogError, match="no run 'nope'"):
        racelog.open_run("nope", root=tmp_path)


@pytest.mark.slow
def test_the_guide_own_agent_example_runs_as_written(tmp_path):
    p = subprocess.run(
        [sys.executable, "-c", _guide_example("Your own agent")],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert p.returncode == 0, p.stderr
    rates = {}
    for line in p.stdout.splitlines():
        parts = line.split()
        if len(parts) == 6 and parts[1] in ("NS-ZV-D", "RS-RV-N"):
            rates[parts[0], parts[1]] = float(parts[3])
    assert rates["idle", "NS-ZV-D"] == 0.0
    assert rates["best", "RS-RV-N"] == rates["pt", "RS-RV-N"]
    assert rates["best", "NS-ZV-D"] == rates["pt", "NS-ZV-D"]


@pytest.mark.slow
def test_the_guide_training_loop_example_runs_as_written(tmp_path):
    p = subprocess.run(
        [sys.executable, "-c", _guide_example("Your own training loop")],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert p.returncode == 0, p.stderr
    run = json.loads((tmp_path / "R" / "ppo" / "run.json").read_text())
    assert run["status"] == "finished" and run["kind"] == "ppo"
    assert run["episodes_by_phase"]["train"] > 0
    evaluated = {tuple(line.split()[:2]) for line in p.stdout.splitlines() if line.strip()}
    assert {("ppo:best", "NS-ZV-D"), ("ppo:final", "RS-RV-N"), ("expert", "NS-ZV-N")} <= evaluated

"""One door for run ids: every command that takes a run refuses ids that reach outside the
recordings root ('..', absolute paths, '.', separators, links out), in one line, and
touches nothing outside the root."""

import json
import os

import pytest

TRAVERSALS = ["../outside/victim", "{abs}", ".", "..", "a/b", "trash"]


@pytest.fixture
def roots(tmp_path, recorded):
    """R (a root with one run of its own) beside outside/victim, a run outside R."""
    src_root, rec, _ = recorded
    root, outside = tmp_path / "R", tmp_path / "outside"
    root.mkdir()
    outside.mkdir()
    for dest in (root / "mine", outside / "victim"):
        dest.mkdir()
        manifest = json.loads((rec.path / "run.json").read_text())
        manifest |= {"run_id": dest.name, "status": "finished"}
        (dest / "run.json").write_text(json.dumps(manifest))
    os.symlink(outside / "victim", root / "link")
    return root, outside / "victim"


def _commands(run: str) -> list[list[str]]:
    return [
        ["tag", run, "owned=yes"],
        ["rm", run, "--purge"],
        ["rm", run],
        ["show", run],
        ["repair", run],
        ["replay", run],
        ["replay", run, "--training"],
        ["replay", "mine", "--compare", f"{run}:best"],
        ["eval", "--agent", f"{run}:best", "--episodes", "1"],
        ["eval", "--agent", "mine:../../outside/victim/agents/best", "--episodes", "1"],
        ["record", "dqn", "--resume", run],
        ["query", "success_rate", "--run", run],
        ["diff", run, "mine"],
    ]


def _refused_everywhere(root, victim, cli, commands):
    before = (victim / "run.json").read_bytes()
    for args in commands:
        p = cli(*args, "--root", root)
        assert p.returncode == 2, (args, p.stdout, p.stderr)
        assert "Traceback" not in p.stderr and len(p.stderr.strip().splitlines()) == 1, args
    assert (victim / "run.json").read_bytes() == before  # not read-modified, not removed
    assert sorted(p.name for p in root.iterdir()) == ["link", "mine"]  # no trash/, no run


def test_no_command_takes_a_run_outside_the_root(roots, cli):
    root, victim = roots
    _refused_everywhere(root, victim, cli, _commands("../outside/victim"))


@pytest.mark.parametrize("form", [*TRAVERSALS, "link"])
def test_every_form_of_reaching_outside_is_refused(roots, cli, form):
    root, victim = roots
    run = form.format(abs=victim)
    commands = [["tag", run, "a=b"], ["rm", run, "--purge"], ["replay", run]]
    _refused_everywhere(root, victim, cli, [*commands, ["eval", "--agent", f"{run}:best"]])

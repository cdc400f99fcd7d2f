"""A plain (not editable) install works from another directory: maps and queries ship
inside the wheel."""

import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent


def _run(cmd, **kw):
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=600, **kw)
    assert p.returncode == 0, f"{cmd}: {p.stdout[-2000:]}\n{p.stderr[-2000:]}"
    return p


@pytest.mark.slow
def test_wheel_installed_elsewhere_records_queries_and_replays(tmp_path):
    wheels = tmp_path / "wheels"
    _run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", wheels, REPO])
    (wheel,) = wheels.glob("racelog-*.whl")
    venv = tmp_path / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", venv])
    site = Path(sysconfig.get_path("purelib", vars={"base": str(venv), "platbase": str(venv)}))
    # the dependencies come from this environment (a path, so its .pth files, and with
    # them the editable racelog, stay out); racelog itself only from the wheel
    (site / "deps.pth").write_text(sysconfig.get_path("purelib") + "\n")
    py = venv / "bin" / "python"
    _run([sys.executable, "-m", "pip", "--python", py, "install", "-q", "--no-deps", wheel])
    work = tmp_path / "elsewhere"
    work.mkdir()
    where = _run(
        [py, "-c", "import racelog.resources as r; print(r.__file__, r.MAPS_DIR)"], cwd=work
    )
    module, maps = where.stdout.split()
    assert module.startswith(str(site)) and maps.startswith(str(site)), where.stdout
    racelog = [py, "-m", "racelog"]
    assert "barto-big" in _run([*racelog, "maps"], cwd=work).stdout
    _run(
        [
            *racelog,
            "record",
            "dqn",
            "--map",
            "barto-small",
            "--mode",
            "RS-N",
            "--episodes",
            "60",
            "--eval-episodes",
            "10",
            "--settings",
            "NS-ZV-D",
            "--name",
            "w",
            "--root",
            "rec",
        ],
        cwd=work,
    )
    rates = _run([*racelog, "query", "success_rate", "--root", "rec", "--format", "csv"], cwd=work)
    assert "w:best,NS-ZV-D" in rates.stdout.replace('"', "")
    shown = _run(
        [*racelog, "replay", "w", "--root", "rec", "--agent", "expert", "--episode", "0"], cwd=work
    )
    assert (work / "rec" / "w" / "replays" / "eval-expert-NS-ZV-D-ep0.rrd").is_file(), shown.stdout

"""The live view in rerun's own (headless) viewer: curves while a run records, and `watch`."""

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import RACELOG, free_port, wait_for

RERUN = Path(sys.executable).with_name("rerun")
pytestmark = pytest.mark.skipif(
    not list(Path("/usr/share/vulkan/icd.d").glob("lvp_icd*.json")),
    reason="needs Debian's mesa-vulkan-drivers (scripts/test.sh installs it)",
)


@pytest.fixture
def viewer(tmp_path, monkeypatch):
    from rerun.experimental import ViewerClient

    monkeypatch.setenv("HOME", str(tmp_path))
    client = ViewerClient.spawn(
        headless=True,
        port=free_port(),
        hide_welcome_screen=True,
        detach_process=False,
        executable_path=str(RERUN),
    )
    yield client
    client.quit()


def _coloured(png: Path) -> int:
    """Pixels of saturated colour in the curves' half of the viewer (left; the map with its
    coloured start and goal lines is on the right), not the viewer's greys."""
    from matplotlib.image import imread

    img = imread(png)[..., :3]
    curves = img[:, : int(img.shape[1] * 0.55)]
    return int(((curves.max(axis=2) - curves.min(axis=2)) > 0.35).sum())


def _rows(root: Path, run_id: str, table: str) -> list[tuple]:
    import duckdb

    sql = f"SELECT * EXCLUDE (run_id, agent) FROM read_parquet('{root}/{run_id}/{table}/*.parquet')"
    return sorted(duckdb.connect().execute(sql).fetchall(), key=repr)


def test_live_view_shows_curves_while_the_run_records(viewer, tmp_path):
    """A screenshot taken while a long run records shows its curves; the run is then
    stopped with SIGTERM."""
    root = tmp_path / "rec"
    args = ["record", "dqn", "--map", "barto-small", "--episodes", "200000", "--eval-episodes"]
    args += ["0", "--root", str(root), "--name", "live", "--live", viewer.url]
    proc = subprocess.Popen(
        [*RACELOG, *args], stderr=subprocess.DEVNULL, env={**os.environ, "HOME": str(tmp_path)}
    )
    try:
        wait_for((root / "live" / "metrics" / "part-000002.parquet").is_file, proc)
        time.sleep(1.5)  # a send period of the live view
        shot = tmp_path / "live.png"
        viewer.save_screenshot(str(shot))
        assert proc.poll() is None, "the run ended before the screenshot: nothing tested live"
    finally:
        proc.terminate()
        proc.wait(timeout=60)
    assert _coloured(shot) > 2000  # curves drawn in colour


def test_recording_is_the_same_with_the_live_view(viewer, tmp_path, cli):
    root = tmp_path / "rec"
    args = ["record", "dqn", "--map", "barto-small", "--episodes", "1500", "--eval-episodes"]
    args += ["50", "--root", root, "--seed", "4"]
    assert cli(*args, "--name", "live", "--live", viewer.url, home=tmp_path).returncode == 0
    assert cli(*args, "--name", "quiet").returncode == 0
    for table in ("episodes", "steps"):
        assert _rows(root, "live", table) == _rows(root, "quiet", table)


def test_watch_follows_a_run_into_the_viewer(viewer, tmp_path, cli):
    root = tmp_path / "rec"
    args = ["record", "dqn", "--map", "barto-small", "--episodes", "1500", "--eval-episodes"]
    assert cli(*args, "0", "--root", root, "--name", "w").returncode == 0
    res = cli("watch", "w", "--root", root, "--connect", viewer.url, home=tmp_path)
    assert res.returncode == 0, res.stderr
    assert "followed run w" in res.stdout and "the run has stopped" in res.stdout
    shot = tmp_path / "watch.png"
    viewer.save_screenshot(str(shot))
    assert _coloured(shot) > 2000
    missing = cli("watch", "nope", "--root", root, "--connect", viewer.url)
    assert missing.returncode == 2 and "no run 'nope'" in missing.stderr

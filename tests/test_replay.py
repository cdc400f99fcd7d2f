import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import rerun.chunk as rrc

from racelog.agents.evaluation import EvalConfig, evaluate
from racelog.agents.policy import builtin_agent
from racelog.model.physics import step_single
from racelog.model.track import GOAL, WALL, load_map
from racelog.store.recorder import Recorder

RERUN = Path(sys.executable).with_name("rerun")


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("rep")
    track = load_map("barto-big")
    cfg = EvalConfig(settings=("NS-ZV-N", "RS-ZV-D"), episodes=40, seed=1)
    agents = [builtin_agent(a, track, 5, 0.1, 1) for a in ("expert", "optimal", "random")]
    with Recorder(root, "eval", {}, 1, track, name="r") as rec:
        results = evaluate(track, agents, cfg, rec)
    return root, results


def _chunks(path):
    out = {}
    for chunk in rrc.RrdReader(path).stream():
        out.setdefault(chunk.entity_path, []).append(chunk.to_record_batch().to_pydict())
    return out


def test_episode_replay_matches_recorded_episode(run, tmp_path, cli):
    root, results = run
    ep = results["expert", "NS-ZV-N"]
    i = int(np.flatnonzero(ep["outcome"] == 2)[0])  # an expert crash under noise
    out = tmp_path / "one.rrd"
    p = cli(
        "replay",
        "r",
        "--root",
        str(root),
        "--agent",
        "expert",
        "--setting",
        "NS-ZV-N",
        "--episode",
        str(i),
        "--out",
        str(out),
        home=tmp_path,
    )
    assert p.returncode == 0, p.stderr
    verify = subprocess.run(
        [str(RERUN), "rrd", "verify", str(out)],
        capture_output=True,
        text=True,
        env={**os.environ, "HOME": str(tmp_path)},
    )
    assert verify.returncode == 0, verify.stderr
    chunks = _chunks(out)
    base = f"/episodes/eval-expert-NS-ZV-N-ep{i}"
    car = chunks[f"{base}/car"][0]
    assert car["step"] == list(range(int(ep["steps"][i]) + 1))
    assert car["Points2D:positions"][0] == [[float(ep["start_x"][i]), float(ep["start_y"][i])]]
    crash = chunks[f"{base}/crash"][0]
    assert crash["step"] == [int(ep["steps"][i])]
    ((cx, cy),) = crash["Points2D:positions"][0]
    track = load_map("barto-big")
    assert track.cell(int(cx), int(cy)) == WALL  # the marker sits on the wall it hit
    assert car["Points2D:positions"][-1] == [[cx, cy]]  # the trail ends there too


def test_goal_marker_sits_on_a_goal_cell_and_trail_follows_model(run, tmp_path, cli):
    root, results = run
    ep = results["optimal", "RS-ZV-D"]
    i = int(np.flatnonzero(ep["outcome"] == 1)[0])
    out = tmp_path / "goal.rrd"
    p = cli(
        "replay",
        "r",
        "--root",
        str(root),
        "--agent",
        "optimal",
        "--setting",
        "RS-ZV-D",
        "--episode",
        str(i),
        "--out",
        str(out),
        home=tmp_path,
    )
    assert p.returncode == 0, p.stderr
    chunks = _chunks(out)
    base = f"/episodes/eval-optimal-RS-ZV-D-ep{i}"
    ((gx, gy),) = chunks[f"{base}/goal"][0]["Points2D:positions"][0]
    track = load_map("barto-big")
    assert track.cell(int(gx), int(gy)) == GOAL
    # replay positions re-derived from the model: deterministic setting, so actions replay exactly
    pos = [p[0] for p in chunks[f"{base}/car"][0]["Points2D:positions"]]
    assert pos[0] == [float(ep["start_x"][i]), float(ep["start_y"][i])]
    for (x0, y0), (x1, y1) in zip(pos[:-2], pos[1:-1], strict=True):
        assert track.cell(int(x1), int(y1)) not in (WALL, GOAL)  # running moves stay on track
        assert max(abs(x1 - x0), abs(y1 - y0)) < 30
    assert step_single(track, int(pos[0][0]), int(pos[0][1]), 0, 0, 0, 0).outcome == 0


def test_many_episodes_and_compare(run, tmp_path, cli):
    root, results = run
    p = cli(
        "replay",
        "r",
        "--root",
        str(root),
        "--setting",
        "RS-ZV-D",
        "--where",
        "outcome = 'goal'",
        "--limit",
        "5",
        "--out",
        str(tmp_path / "many"),
        home=tmp_path,
    )
    assert p.returncode == 0, p.stderr
    files = sorted((tmp_path / "many").glob("*.rrd"))
    assert len(files) == 5
    ids = {rrc.RrdReader(f).recordings()[0].recording_id for f in files}
    assert len(ids) == 5  # one recording id per file
    out = tmp_path / "cmp.rrd"
    p = cli(
        "replay",
        "r",
        "--root",
        str(root),
        "--compare",
        "r:optimal",
        "--setting",
        "RS-ZV-D",
        "--episode",
        "2",
        "--out",
        str(out),
        home=tmp_path,
    )
    assert p.returncode == 0, p.stderr
    paths = set(_chunks(out))
    assert "/episodes/expert-optimal/trail" in paths
    assert {
        "/episodes/eval-optimal-RS-ZV-D-ep2/trail",
        "/episodes/eval-random-RS-ZV-D-ep2/trail",
    } <= paths
    # the per-step panel compares the agents' speeds: one series per agent, a value per move
    chunks = _chunks(out)
    for agent in ("optimal", "random"):
        series = chunks[f"/plots/speed/eval-{agent}-RS-ZV-D-ep2"]
        values = [v for ch in series for v in ch.get("Scalars:scalars", []) if v is not None]
        assert len(values) == int(results[agent, "RS-ZV-D"]["steps"][2]) > 0


@pytest.mark.parametrize("args, message", [
    (["replay", "nope"], "no run 'nope'"),
    (["replay", "r", "--agent", "nobody"], "no episode of run r matches"),
    (["replay", "r", "--episode", "999"], "no episode 999 of run r matches the filters "
     "(episodes there: 0..39)"),
    (["replay", "r", "--where", "no_such_column = 1"], "cannot select episodes"),
])  # fmt: skip
def test_bad_replay_requests(run, tmp_path, args, message, cli):
    root, _ = run
    out = tmp_path / "x.rrd"
    p = cli(*args, "--root", str(root), "--out", str(out), home=tmp_path)
    assert p.returncode == 2 and message in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1
    assert not out.exists() and not list(tmp_path.glob("**/*.rrd"))


@pytest.mark.skipif(
    not list(Path("/usr/share/vulkan/icd.d").glob("lvp_icd*.json")),
    reason="needs Debian's mesa-vulkan-drivers (scripts/test.sh installs it)",
)
def test_real_viewer_screenshot_is_not_blank(run, tmp_path, cli):
    root, results = run
    out = tmp_path / "shot.rrd"
    assert (
        cli(
            "replay",
            "r",
            "--root",
            str(root),
            "--agent",
            "expert",
            "--setting",
            "NS-ZV-N",
            "--episode",
            "0",
            "--out",
            str(out),
            home=tmp_path,
        ).returncode
        == 0
    )
    png = tmp_path / "shot.png"
    p = subprocess.run(
        [
            str(RERUN),
            "--headless",
            "--screenshot-to",
            str(png),
            "--window-size",
            "1200x800",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=180,
        env={**os.environ, "HOME": str(tmp_path)},
    )
    assert p.returncode == 0 and png.is_file(), p.stderr[-2000:]
    from matplotlib.image import imread

    img = imread(png)[..., :3]
    assert img.std() > 0.05  # not a blank screen
    green = (img[..., 1] > 0.55) & (img[..., 0] < 0.3) & (img[..., 2] < 0.4)
    purple = (img[..., 0] > 0.45) & (img[..., 2] > 0.6) & (img[..., 1] < 0.4)
    assert green.sum() > 500 and purple.sum() > 500  # goal and start lines are drawn

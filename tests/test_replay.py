import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import rerun.chunk as rrc
from conftest import free_port

from racelog.agents.evaluation import EvalConfig, evaluate
from racelog.agents.policy import builtin_agent
from racelog.model.physics import step_single
from racelog.model.track import GOAL, WALL, load_map
from racelog.store.queries import run_query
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


def _view_names(path) -> set[str]:
    """The names of the views in a file's one blueprint."""
    reader = rrc.RrdReader(path)
    (blueprint,) = reader.blueprints()
    names = set()
    for chunk in reader.stream(store=blueprint):
        for key, values in chunk.to_record_batch().to_pydict().items():
            if key.endswith("display_name"):
                names.update(v for row in values for v in (row or []))
    return names


EPISODE_VIEWS = {
    "track",
    "reward of each move",
    "speed and velocity after each move",
    "action class: 0 optimal, 1 secure, 2 fatal",
    "episode",
}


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
    from rerun import bindings

    assert bindings.check_for_rrd_footer(str(out))  # written whole, with rerun's index
    # a file named by --out stands alone: its layout is inside (no action classes under noise)
    assert _view_names(out) == EPISODE_VIEWS - {"action class: 0 optimal, 1 secure, 2 fatal"}
    assert not (tmp_path / "layout.rbl").exists()
    chunks = _chunks(out)
    base = "/episodes/episode"
    car = chunks[f"{base}/car"][0]
    assert car["step"] == list(range(int(ep["steps"][i]) + 1))
    assert car["Points2D:positions"][0] == [[float(ep["start_x"][i]), float(ep["start_y"][i])]]
    crash = chunks[f"{base}/crash"][0]
    assert crash["step"] == [int(ep["steps"][i])]
    ((cx, cy),) = crash["Points2D:positions"][0]
    track = load_map("barto-big")
    assert track.cell(int(cx), int(cy)) == WALL  # the marker sits on the wall it hit
    assert car["Points2D:positions"][-1] == [[cx, cy]]  # the trail ends there too
    # arrows at each step, from the car: velocity, chosen and applied acceleration (the
    # steps table read on its own); after the last move the velocity only
    (arrows,) = chunks[f"{base}/arrows"]
    steps = run_query(
        "SELECT vx, vy, ax, ay, applied_ax, applied_ay, next_vx, next_vy FROM steps "
        f"WHERE agent = 'expert' AND setting = 'NS-ZV-N' AND episode = {i} ORDER BY step",
        root,
    )[1]
    n = len(steps)
    assert arrows["step"] == list(range(n + 1))
    for k, (vx, vy, ax, ay, bx, by, _, _) in enumerate(steps):
        assert arrows["Arrows2D:vectors"][k] == [[vx, vy], [ax, ay], [bx, by]]
        assert arrows["Arrows2D:origins"][k] == car["Points2D:positions"][k] * 3
    assert arrows["Arrows2D:vectors"][n] == [[steps[-1][6], steps[-1][7]]]
    assert len({c for row in arrows["Arrows2D:colors"][:n] for c in row}) == 3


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
    base = "/episodes/episode"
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
    # the trail: move k's segment (position k-1 to k) at step k, nothing more (the file's
    # blueprint shows the last 100 of them)
    (trail,) = [c for c in chunks[f"{base}/trail"] if "LineStrips2D:strips" in c]
    assert trail["step"] == list(range(1, len(pos)))
    assert [s[0] for s in trail["LineStrips2D:strips"]] == [
        [a, b] for a, b in zip(pos[:-1], pos[1:], strict=True)
    ]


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
    # the folder's files share one layout beside them; a file opened alone has none
    assert [len(rrc.RrdReader(f).blueprints()) for f in files] == [0] * 5
    assert _view_names(tmp_path / "many" / "layout.rbl") == EPISODE_VIEWS
    assert "layout.rbl" in p.stdout  # the command says how to open them with it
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
    assert "/episodes/expert-optimal-path/trail" in paths
    # traces are labelled by agent, not by run id
    assert {"/episodes/optimal/trail", "/episodes/random/trail"} <= paths
    # the per-step panel compares the agents' speeds: one series per agent, a value per move
    chunks = _chunks(out)
    for agent in ("optimal", "random"):
        series = chunks[f"/plots/speed/{agent}"]
        values = [v for ch in series for v in ch.get("Scalars:scalars", []) if v is not None]
        assert len(values) == int(results[agent, "RS-ZV-D"]["steps"][2]) > 0


def test_compare_labels_and_coinciding_traces(run, tmp_path, cli):
    """LABEL=RUN:AGENT names a trace; earlier traces are drawn wider, so a later one on
    the same path (here the optimal agent on the expert's) leaves them visible."""
    root, _ = run
    out = tmp_path / "cmp.rrd"
    p = cli(
        "replay", "r:expert", "--root", root, "--compare", "again=r:optimal", "r:random",
        "--setting", "RS-ZV-D", "--episode", "2", "--out", out, home=tmp_path,
    )  # fmt: skip
    assert p.returncode == 0, p.stderr
    chunks = _chunks(out)
    widths = {}
    for label in ("expert", "again", "random"):
        style = [c for c in chunks[f"/episodes/{label}/trail"] if "LineStrips2D:radii" in c]
        widths[label] = style[0]["LineStrips2D:radii"][0][0]
    assert widths["expert"] > widths["again"] > widths["random"]
    text = chunks["/facts/compare"][0]["TextDocument:text"][0][0]
    assert "**again**" in text and "the expert's optimal path" in text
    assert text.startswith("### RS-ZV-D, episode 2:") and "run r)" in text  # what it shows


def _series(chunks, path):
    """The scalar values of a series, in order."""
    rows = [v for ch in chunks[path] for v in ch.get("Scalars:scalars", []) if v is not None]
    return [x for row in rows for x in row]


def _steps(chunks, path):
    """The `step` of each row of a series, in order."""
    return [t for ch in chunks[path] if "Scalars:scalars" in ch for t in ch["step"]]


def _style(chunks, path, kind="SeriesLines"):
    return next(ch for ch in chunks[path] if f"{kind}:names" in ch)[f"{kind}:names"][0]


@pytest.mark.parametrize("setting", ["RS-ZV-D", "NS-ZV-N"])
def test_per_step_panels_have_their_own_series(run, tmp_path, cli, setting):
    """Reward, speed and velocity as named series; action classes (deterministic settings
    only) as a point series per class; the episode text says which."""
    root, results = run
    out = tmp_path / "ep.rrd"
    args = ["replay", "r", "--root", root, "--agent", "random", "--setting", setting]
    assert cli(*args, "--episode", "4", "--out", out, home=tmp_path).returncode == 0
    chunks = _chunks(out)
    n = int(results["random", setting]["steps"][4])
    assert len(_series(chunks, "/plots/reward")) == n
    assert _style(chunks, "/plots/reward") == ["reward"]
    # speed, vx and vy: three lines of one entity, a row of three per step
    assert _style(chunks, "/plots/motion") == ["speed max(|vx|, |vy|)", "vx", "vy"]
    speed, vx, vy = np.array(_series(chunks, "/plots/motion")).reshape(n, 3).T
    np.testing.assert_array_equal(speed, np.maximum(np.abs(vx), np.abs(vy)))
    from racelog.store.queries import run_query

    recorded = run_query(
        "SELECT next_vx, next_vy FROM steps WHERE phase = 'eval' AND agent = 'random' "
        f"AND setting = '{setting}' AND episode = 4 ORDER BY step",
        root,
    )[1]
    np.testing.assert_array_equal(np.stack([vx, vy], axis=1), np.array(recorded))
    text = chunks["/facts/episode"][0]["TextDocument:text"][0][0]
    if setting.endswith("-D"):
        # three point series of one entity: row t holds the code of step t's class at
        # that class's instance, NaN (drawn as nothing) at the other two
        names = _style(chunks, "/plots/action_class", "SeriesPoints")
        moves = list(range(1, n + 1))  # move k's value at step k in every panel
        assert _steps(chunks, "/plots/action_class") == _steps(chunks, "/plots/reward") == moves
        assert names == ["optimal", "secure", "fatal"]
        rows = np.array(_series(chunks, "/plots/action_class")).reshape(n, 3)
        codes = np.nanmax(rows, axis=1)
        np.testing.assert_array_equal(np.isnan(rows), np.arange(3) != codes[:, None])
        labelled = run_query(
            "SELECT action_class FROM steps WHERE phase = 'eval' AND agent = 'random' "
            f"AND setting = '{setting}' AND episode = 4 ORDER BY step",
            root,
        )[1]
        codes_of = {"optimal": 0, "secure": 1, "fatal": 2}  # the panel's title says so
        assert [codes_of[c] for (c,) in labelled] == codes.tolist()
        assert "0 optimal, 1 secure" in text
    else:
        assert not any(p.startswith("/plots/action_class") for p in chunks)
        assert "no action classes" in text


def test_replay_without_filters_writes_ten_and_says_what_it_left_out(run, tmp_path, cli):
    root, _ = run
    p = cli("replay", "r", "--root", root, "--out", tmp_path / "all", home=tmp_path)
    assert p.returncode == 0, p.stderr
    assert len(list((tmp_path / "all").glob("*.rrd"))) == 10
    assert "left out 230 more matching episode(s) (--limit 10" in p.stdout  # 3 x 2 x 40 = 240
    one = tmp_path / "one.rrd"
    p = cli("replay", "r", "--root", root, "--setting", "RS-ZV-D", "--out", one, home=tmp_path)
    assert p.returncode == 2 and "names one file, but 120 episodes match" in p.stderr
    assert p.stderr.count("\n") == 1 and not one.exists()


def test_training_view_of_two_runs(tmp_path, cli):
    """One file, a panel per quantity, a series per run; the goal rate of the last 100
    training episodes is the one SQL gives."""
    root = tmp_path / "rec"
    for seed in (1, 2):
        args = ["record", "dqn", "--map", "barto-small", "--episodes", "300", "--eval-episodes"]
        args += ["0", "--root", root, "--name", f"s{seed}", "--seed", seed, "--set", "log_every=5"]
        assert cli(*args).returncode == 0
    out = tmp_path / "t.rrd"
    p = cli("replay", "s1", "s2", "--training", "--root", root, "--out", out, home=tmp_path)
    assert p.returncode == 0, p.stderr
    chunks = _chunks(out)
    for run_id in ("s1", "s2"):
        for metric in ("mean_return_100", "goal_rate_100", "epsilon", "loss", "q_max"):
            assert _series(chunks, f"/training/{metric}/{run_id}"), (metric, run_id)
        # the legend names the run (the panel's title its quantity), a shared panel both
        assert _style(chunks, f"/training/goal_rate_100/{run_id}") == [run_id]
        assert _style(chunks, f"/training/q_max/{run_id}") == [f"{run_id} q_max"]
    from racelog.store.queries import run_query

    goals = run_query(
        "SELECT count(*) FILTER (WHERE outcome = 'goal') FROM episodes "
        "WHERE run_id = 's2' AND phase = 'train' AND episode >= 200",
        root,
    )[1][0][0]
    assert _series(chunks, "/training/goal_rate_100/s2")[-1] == pytest.approx(goals / 100)
    # every panel's value axis holds all of both runs' values, inside its edges
    reader = rrc.RrdReader(out)
    (blueprint,) = reader.blueprints()
    axes = {}
    for chunk in reader.stream(store=blueprint):
        d = chunk.to_record_batch().to_pydict()
        parts = str(chunk.entity_path).split("/")
        if len(parts) < 3:
            continue
        view = parts[2]
        for key in ("ScalarAxis:range", "ViewContents:query"):
            if key in d:
                axes.setdefault(view, {})[key] = d[key][0]
    checked = 0
    for view in axes.values():
        if "ScalarAxis:range" not in view or "ViewContents:query" not in view:
            continue
        lo, hi = view["ScalarAxis:range"][0]
        for query in view["ViewContents:query"]:
            metric = query.removeprefix("+ ").strip("/").split("/")[1]
            for run_id in ("s1", "s2"):
                values = _series(chunks, f"/training/{metric}/{run_id}")
                finite = [v for v in values if np.isfinite(v)]
                if finite:
                    assert lo < min(finite) and max(finite) < hi, (metric, lo, hi)
                    checked += 1
    assert checked >= 10
    bad = cli("replay", "s1", "s2", "--root", root, home=tmp_path)
    assert bad.returncode == 2 and "only with --training" in bad.stderr
    for pair, name in ((("s1", "s2"), "training-s2.rrd"), (("s1",), "training.rrd")):
        shown = cli("replay", *pair, "--training", "--root", root, home=tmp_path)
        assert shown.returncode == 0 and (root / "s1" / "replays" / name).is_file()


@pytest.mark.parametrize("args, message", [
    (["replay", "nope"], "no run 'nope'"),
    (["replay", "r", "--agent", "nobody"], "no agent 'nobody' in phase eval: its agents are "
     "expert, optimal, random"),
    (["replay", "r", "--episode", "999"], "no episode 999 of run r matches the filters "
     "(episodes there: 0..39)"),
    (["replay", "r", "--where", "no_such_column = 1"], "cannot select episodes"),
    (["replay", "r", "--where", "1=1) OR (1=1"], "its parentheses do not pair up"),
    (["replay", "r", "--where", "  "], "an empty condition"),
    (["replay", "r", "--limit", "0"], "argument --limit: a positive integer, got 0"),
    (["replay", "r", "--episode", "-3"], "argument --episode: a count is at least 0"),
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
    from matplotlib.image import imread

    for _ in range(3):  # on a loaded machine the first frames can come before the file's
        p = subprocess.run(
            [
                str(RERUN),
                "--headless",
                "--port",  # a viewer of its own: never one the user has open on 9876
                str(free_port()),
                "--screenshot-to",
                str(png),
                "--window-size",
                "1200x800",
                str(out),
            ],
            capture_output=True,
            text=True,
            timeout=600,  # a guard against a hang: software rendering crawls when loaded
            env={**os.environ, "HOME": str(tmp_path)},
        )
        assert p.returncode == 0 and png.is_file(), p.stderr[-2000:]
        img = imread(png)[..., :3]
        green = (img[..., 1] > 0.55) & (img[..., 0] < 0.3) & (img[..., 2] < 0.4)
        purple = (img[..., 0] > 0.45) & (img[..., 2] > 0.6) & (img[..., 1] < 0.4)
        if green.sum() > 500 and purple.sum() > 500:
            break
    assert img.std() > 0.05  # not a blank screen
    assert green.sum() > 500 and purple.sum() > 500  # goal and start lines are drawn


def test_many_replays_through_worker_processes(run, tmp_path, cli):
    """From 64 files on, worker processes and this one share the work: every file is
    written once, whole, with its layout."""
    root, _ = run
    out = tmp_path / "pool"
    p = cli("replay", "r", "--root", root, "--limit", "70", "--out", out, home=tmp_path)
    assert p.returncode == 0, p.stderr
    files = sorted(out.glob("*.rrd"))
    assert len(files) == 70 and not list(out.glob(".*"))
    readers = [rrc.RrdReader(f) for f in files]
    assert [len(r.blueprints()) for r in readers] == [0] * 70
    assert _view_names(out / "layout.rbl") == EPISODE_VIEWS
    assert len({r.recordings()[0].recording_id for r in readers}) == 70


def test_writing_replays_leaves_pandas_unimported_and_importable(run, tmp_path):
    """pyarrow would import pandas (0.2 s) for the first arrays of a replay; it is hidden
    while replays are written, and importable again afterwards."""
    pytest.importorskip("pandas")  # installed with the ray extra
    root, _ = run
    code = f"""
import sys
from racelog.model.track import load_map
from racelog.views.episode_file import write_episodes
from racelog.views.episodes import select_episodes
from pathlib import Path
eps = select_episodes({str(root)!r}, "r", limit=70)
write_episodes(load_map("barto-big"), [(Path({str(tmp_path)!r}) / f"{{i}}.rrd", e)
               for i, e in enumerate(eps)], workers=1)
assert "pandas" not in sys.modules, "pandas was imported"
import pandas
print("ok", len(list(Path({str(tmp_path)!r}).glob("*.rrd"))))
"""
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    assert p.stdout.split() == ["ok", "70"]


def test_exact_heat_maps_show_each_agents_exact_goal_probability_beside_the_ceiling(tmp_path, cli):
    """`replay RUN --exact`: an image per agent whose cells have the colour of its exact
    goal probability from the cell (the exact rows), the ceiling's, and the difference."""
    from racelog.views.exact_map import _rgb, cell_grid

    root = tmp_path / "rec"
    p = cli("eval", "--agent", "expert", "--agent", "optimal", "--map", "barto-small",
            "--episodes", "0", "--root", root, "--name", "ex")  # fmt: skip
    assert p.returncode == 0, p.stderr
    out = tmp_path / "exact.rrd"
    shown = cli("replay", "ex", "--exact", "--root", root, "--out", out)
    assert shown.returncode == 0, shown.stderr
    assert (
        subprocess.run([str(RERUN), "rrd", "verify", str(out)], capture_output=True).returncode == 0
    )
    chunks = _chunks(out)
    images = {
        path: batches[0]["Image:buffer"][0][0]
        for path, batches in chunks.items()
        if str(path).startswith("/exact/")
    }
    assert set(map(str, images)) == {
        "/exact/ceiling",
        "/exact/expert",
        "/exact/expert-minus-ceiling",
    }
    track = load_map("barto-small")
    cols, rows = run_query("SELECT * FROM exact WHERE start_vx = 0 AND start_vy = 0", root)
    rows = [dict(zip(cols, r, strict=True)) for r in rows]
    expert = cell_grid(rows, track, "expert", "RS-ZV-N")
    ceiling = cell_grid(rows, track, "optimal", "RS-ZV-N")
    assert np.isfinite(expert).sum() == len(track.spawn_cells)  # every free cell a start
    assert 0 < np.nanmean(expert) < np.nanmean(ceiling) <= 1  # the expert is below it
    logged = {str(k): np.array(v, dtype=np.uint8) for k, v in images.items()}
    assert (logged["/exact/expert"] == _rgb(expert, track, "viridis", 0, 1).ravel()).all()
    diff = _rgb(expert - ceiling, track, "RdBu", -1, 1).ravel()
    assert (logged["/exact/expert-minus-ceiling"] == diff).all()
    bad = cli("replay", "ex", "--exact", "--setting", "NS-ZV-Q", "--root", root)
    assert bad.returncode == 2 and "has no exact figures in NS-ZV-Q" in bad.stderr


def test_compare_refuses_another_model_and_names_an_agent_without_the_episode(tmp_path, cli):
    """An agent of a run recorded on another map is refused in one line, as `eval` refuses
    it; an agent with no episode under the filters is named, never left out in silence; the
    file's name names every run and agent it holds, so another set never overwrites it."""
    root = tmp_path / "root"
    cfg = EvalConfig(settings=("RS-ZV-D",), episodes=5, seed=1)
    for name, map_name in (("r", "barto-big"), ("small", "barto-small")):
        track = load_map(map_name)
        agents = [builtin_agent(a, track, 5, 0.1, 1) for a in ("expert", "optimal", "random")]
        with Recorder(root, "eval", {}, 1, track, name=name) as rec:
            evaluate(track, agents, cfg, rec)
    args = ["--root", root, "--setting", "RS-ZV-D", "--episode", "2"]
    p = cli("replay", "r:expert", "--compare", "other=small:expert", *args, home=tmp_path)
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1, p.stderr
    assert "map barto-small" in p.stderr and "map barto-big" in p.stderr
    p = cli("replay", "r:expert", "--compare", "r:nobody", *args, home=tmp_path)
    assert p.returncode == 2 and "--compare r:nobody: no eval episode 2" in p.stderr, p.stderr
    first = cli("replay", "r:expert", "--compare", "r:optimal", *args, home=tmp_path)
    second = cli("replay", "r:expert", "--compare", "r:random", *args, home=tmp_path)
    assert first.returncode == second.returncode == 0, first.stderr + second.stderr
    files = sorted((root / "r" / "replays").glob("compare-RS-ZV-D-ep2-*.rrd"))
    assert [f.name for f in files] == [
        "compare-RS-ZV-D-ep2-r.expert+r.optimal.rrd",
        "compare-RS-ZV-D-ep2-r.expert+r.random.rrd",
    ]


def _axis_ranges(path) -> list[tuple[float, float]]:
    reader = rrc.RrdReader(path)
    (blueprint,) = reader.blueprints()
    return [
        tuple(row[0])
        for chunk in reader.stream(store=blueprint)
        for key, rows in chunk.to_record_batch().to_pydict().items()
        if key == "ScalarAxis:range"
        for row in rows
    ]


def test_an_episode_files_axes_hold_all_its_values_clear_of_the_edges(run, tmp_path, cli):
    """A crash's -50, the goal's 100 and every speed and velocity lie inside their panel's
    axis, a margin from its edges (a value on the edge hides under the panel's labels)."""
    root, results = run
    crash = int(np.flatnonzero(results["random", "NS-ZV-N"]["outcome"] == 2)[0])  # a crash
    out = tmp_path / "ep.rrd"
    p = cli("replay", "r", "--root", root, "--agent", "random", "--setting", "NS-ZV-N",
            "--episode", crash, "--out", out, home=tmp_path)  # fmt: skip
    assert p.returncode == 0, p.stderr
    (speed,) = run_query(
        "SELECT max(greatest(abs(next_vx), abs(next_vy))) FROM steps WHERE agent = 'random' "
        f"AND setting = 'NS-ZV-N' AND episode = {crash}", root,
    )[1][0]  # fmt: skip
    ranges = _axis_ranges(out)
    motion = next(r for r in ranges if r[0] == -r[1])  # speed and velocity: about 0
    reward = max(ranges, key=lambda r: r[1] - r[0])
    assert motion[0] <= -speed - 1 and motion[1] >= speed + 1
    assert reward[0] <= -50 - 10 and reward[1] >= 100 + 10
    # a folder's shared layout holds the largest speed of every episode written to it
    folder = tmp_path / "many"
    for setting in ("NS-ZV-N", "RS-ZV-D"):
        p = cli("replay", "r", "--root", root, "--setting", setting, "--limit", "6",
                "--out", folder, home=tmp_path)  # fmt: skip
        assert p.returncode == 0, p.stderr
    (fastest,) = run_query(
        "SELECT max(greatest(abs(next_vx), abs(next_vy))) FROM steps WHERE phase = 'eval' "
        "AND setting IN ('NS-ZV-N', 'RS-ZV-D') AND episode < 6", root,
    )[1][0]  # fmt: skip
    motion = next(r for r in _axis_ranges(folder / "layout.rbl") if r[0] == -r[1])
    assert motion[0] <= -fastest - 1 and motion[1] >= fastest + 1

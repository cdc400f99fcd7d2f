"""`racelog ui` end to end: a real server over the shared smoke studies (DQN and imitation
runs, evaluations with exact rows, two studies), driven by a real headless Chromium
(Debian's chromium, through Playwright) as a person would click through it; what a page
shows is checked against `racelog query` over the same root."""

import contextlib
import csv
import io
import json
import os
import shutil
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest
from conftest import free_port, wait_for

from racelog.store.queries import query_rows, run_query

CHROMIUM = shutil.which("chromium")
pytestmark = pytest.mark.skipif(
    CHROMIUM is None, reason="Debian's chromium is not installed (scripts/test.sh installs it)"
)
ARGS = ["--no-sandbox", "--disable-quic", "--no-first-run", "--disable-background-networking",
        "--disable-component-update", "--disable-sync", "--use-angle=swiftshader",
        "--enable-unsafe-swiftshader"]  # fmt: skip
SHOTS = os.environ.get("RACELOG_UI_SHOTS")  # a folder: each page's screenshot goes there


@contextlib.contextmanager
def ui_server(root: Path, home: Path):
    """`racelog ui` over ``root`` on a free port while the block runs; its base URL."""
    port = free_port()
    env = dict(os.environ, HOME=str(home), RACELOG_CACHE=str(home / "cache"))
    proc = subprocess.Popen(
        [sys.executable, "-m", "racelog", "ui", "--root", str(root), "--port", str(port)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
    )  # fmt: skip
    base = f"http://127.0.0.1:{port}"

    def up() -> bool:
        try:
            urllib.request.urlopen(base + "/", timeout=5).close()
            return True
        except OSError:
            return False

    wait_for(up, proc, seconds=120)
    try:
        yield base
    finally:
        proc.terminate()
        out, err = proc.communicate(timeout=30)
    assert f"http://127.0.0.1:{port}/" in out and "Traceback" not in err, err


@pytest.fixture(scope="module")
def server(smoke_seeds, tmp_path_factory):
    """`racelog ui` over the shared smoke studies; its base URL."""
    with ui_server(smoke_seeds, tmp_path_factory.mktemp("ui-home")) as base:
        yield base


@pytest.fixture(scope="module")
def browser():
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        yield b
        b.close()


@pytest.fixture
def page(browser, request):
    """A fresh page; the test fails if the browser console shows an error."""
    errors: list[str] = []
    pg = browser.new_page(viewport={"width": 1400, "height": 900})
    pg.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    pg.on("pageerror", lambda e: errors.append(str(e)))
    yield pg
    if SHOTS:
        Path(SHOTS).mkdir(parents=True, exist_ok=True)
        whole = pg.locator("#viewer").count() == 0  # a viewer's page: as it is on screen
        pg.screenshot(
            path=f"{SHOTS}/ui-{request.node.name.removeprefix('test_')}.png", full_page=whole
        )
    pg.close()
    assert errors == [], errors


def _cells(page, selector: str) -> list[list[str]]:
    return page.eval_on_selector_all(
        f"{selector} tbody tr",
        "rows => rows.map(r => [...r.querySelectorAll('td')].map(td => td.innerText.trim()))",
    )


def _f(v) -> str:
    return "" if v is None else f"{v:.4f}"


def test_runs_page_lists_every_run_and_filters_sorts_and_pages(server, page, smoke_seeds):
    import racelog

    runs = racelog.runs(smoke_seeds)
    page.goto(server + "/")
    assert page.inner_text("#run-count") == str(len(runs))
    first = [r[1] for r in _cells(page, "#runs")]
    page.click("#next-page")
    rest = [r[1] for r in _cells(page, "#runs")]
    assert sorted(first + rest) == sorted(m["run_id"] for m in runs)  # every run, once
    page.goto(server + "/")
    page.select_option("select[name=kind]", "dqn")
    page.click("form.filters button")
    dqn = sorted(r[1] for r in _cells(page, "#runs"))
    assert dqn == sorted(m["run_id"] for m in runs if m["kind"] == "dqn")
    page.goto(server + "/?sort=goal&desc=1")
    shown = [float(r[9]) for r in _cells(page, "#runs") if r[9]]
    assert shown == sorted(shown, reverse=True) and shown


def test_run_page_shows_the_queries_numbers_and_its_curves(server, page, smoke_seeds):
    page.goto(server + "/?q=g-s0-eval")
    page.click("a[href='/run/g-s0-eval']")
    page.wait_for_selector("#success")
    shown = {(r[0], r[1]): r for r in _cells(page, "#success")}
    sampled = [
        r for r in query_rows("success_rate", smoke_seeds, ["g-s0-eval"]) if r["phase"] == "eval"
    ]
    exact = {
        (r["agent"], r["setting"]): r
        for r in query_rows("exact_success", smoke_seeds, ["g-s0-eval"])
    }
    assert len(shown) == len(sampled) and exact
    for r in sampled:
        row = shown[r["agent"], r["setting"]]
        assert row[2] == f"{r['n']:,}" and row[3] == _f(r["goal_rate"])
        assert row[4] == f"{_f(r['goal_lo'])}–{_f(r['goal_hi'])}"
        assert row[5] == _f(exact.get((r["agent"], r["setting"]), {}).get("p_goal"))
    # a DQN run's curves: one plot per metric, each with its curve
    page.goto(server + "/run/g-s0-dqn-RS-N")
    page.wait_for_function("document.querySelector('#curves').dataset.curves > 0")
    metrics = {
        r[0]
        for r in run_query("SELECT DISTINCT metric FROM metrics", smoke_seeds, ["g-s0-dqn-RS-N"])[1]
    }
    plots = page.eval_on_selector_all(
        "#curves .plot",
        "ps => ps.map(p => [p.dataset.metric, p.querySelectorAll('.scatterlayer .trace').length])",
    )
    assert {m for m, _ in plots} == metrics | {"goal_rate_100"}
    assert all(n == 1 for _, n in plots), plots
    page.fill("#smoothing", "0.9")
    page.check("#logy")  # redraws without an error


def test_an_episode_opens_its_replay_in_rerun_web_viewer(server, page, smoke_seeds, tmp_path):
    from PIL import Image

    rerun = Path(sys.executable).with_name("rerun")
    episodes = server + "/run/g-s0-eval?agent=expert&setting=NS-ZV-D"
    # every agent from an episode's start, a training view of two runs, the exact heat maps
    page.goto(episodes)
    page.click("#episodes a.compare >> nth=0")
    files = [page.get_attribute("#rrd", "href")]
    for view in ("view=training&run=g-s0-dqn-RS-N&with=g-s1-dqn-RS-N", "view=exact&run=g-s0-eval"):
        page.goto(f"{server}/replay?{view}")
        files.append(page.get_attribute("#rrd", "href"))
    # one episode: its row, its replay file and the viewer drawing it
    page.goto(episodes)
    first = _cells(page, "#episodes")[0]
    assert first[:2] == ["expert", "NS-ZV-D"]
    page.click("#episodes a.replay >> nth=0")
    page.wait_for_selector("#viewer")
    files.append(page.get_attribute("#rrd", "href"))
    for i, url in enumerate(files):
        with urllib.request.urlopen(url) as r:
            (tmp_path / f"{i}.rrd").write_bytes(r.read())
    verify = [rerun, "rrd", "verify", *(tmp_path / f"{i}.rrd" for i in range(len(files)))]
    assert subprocess.run(verify, capture_output=True).returncode == 0
    frame = page.frame_locator("#viewer")
    frame.locator("canvas").wait_for(timeout=120_000)
    colours = 0
    for _ in range(60):  # the viewer loads its WebAssembly, then the file, then draws
        time.sleep(2)
        page.locator("#viewer").screenshot(path=tmp_path / "viewer.png")
        colours = len(Image.open(tmp_path / "viewer.png").convert("RGB").getcolors(1 << 20) or [])
        if colours > 500:
            break
    assert colours > 500, "the viewer's canvas drew nothing"
    time.sleep(3)  # the panels fill in after the first frame


def test_compare_puts_runs_side_by_side_with_their_curves(server, page, smoke_seeds):
    page.goto(server + "/?q=-eval")
    page.check("input[value='g-s0-eval']")
    page.check("input[value='g-s1-eval']")
    page.click("#compare-form button[type=submit]")
    page.wait_for_selector("#compare")
    shown = {(r[0], r[1]): r[2:] for r in _cells(page, "#compare")}
    heads = page.eval_on_selector_all("#compare thead th", "hs => hs.map(h => h.innerText)")
    columns = [h.splitlines()[0] for h in heads[2:]]
    assert sorted(columns) == ["g-s0-eval", "g-s1-eval"]
    for i, run in enumerate(columns):
        for r in query_rows("success_rate", smoke_seeds, [run]):
            if r["phase"] == "eval":
                assert shown[r["agent"], r["setting"]][i].startswith(_f(r["goal_rate"]))
    paired = _cells(page, "#paired")
    assert paired and all(0 <= float(r[7]) <= 1 for r in paired)


def test_a_study_page_gives_each_verdict_and_the_runs_behind_it(server, page, smoke_seeds):
    report = json.loads((smoke_seeds / "report-s0" / "report.json").read_text())
    page.goto(server + "/studies")
    page.click("a[href='/study/g-s0']")
    page.wait_for_selector("#findings")
    rows = _cells(page, "#findings")

    def shown(f):  # the verdict, and what the sampled rates alone say where it differs
        other = f["sampled_verdict"]
        aside = "" if other == f["verdict"] else f"\non sampled rates alone: {other}"
        return f["claim"], f["selection"], f["verdict"] + aside, f["basis"]

    want = [shown(f) for f in report["findings"]]
    assert [tuple(r[:4]) for r in rows] == want
    page.click("#findings a.behind >> nth=0")
    assert page.inner_text("h1").startswith("g-s0-eval")
    page.goto(server + "/study/g")  # both seeds: each verdict per seed
    assert len(_cells(page, "#findings")) == len(want)


def test_sql_console_runs_the_sandboxed_query_and_gives_csv(server, page, smoke_seeds):
    sql = (
        "SELECT agent, count(*) AS n FROM episodes WHERE run_id = 'g-s0-eval' GROUP BY 1 ORDER BY 1"
    )
    page.goto(server + "/sql")
    page.fill("#sql-text", sql)
    page.click("#sql-form button")
    page.wait_for_selector("#result")
    want = run_query(sql, smoke_seeds)[1]
    assert _cells(page, "#result") == [[a, str(n)] for a, n in want]
    with urllib.request.urlopen(server + page.get_attribute("#csv", "href")) as r:
        rows = list(csv.reader(io.StringIO(r.read().decode())))
    assert rows == [["agent", "n"]] + [[a, str(n)] for a, n in want]
    page.click("a.query:text('success_rate')")
    assert page.inner_text("#row-count") == str(len(run_query("success_rate", smoke_seeds)[1]))


@pytest.mark.parametrize(
    "path",
    ["/run/..%2F..%2Fetc", "/run/..", "/static/..%2F..%2Fapp.py", "/viewer/..%2F..%2Fx",
     "/rrd/..%2F..%2Frun.json", "/static/ui.py", "/api/curves?run=..%2Fg-s0-eval"],
)  # fmt: skip
def test_nothing_outside_the_root_or_racelogs_assets_is_served(server, path):
    with pytest.raises(urllib.error.HTTPError) as err:
        urllib.request.urlopen(server + path)
    assert err.value.code in (400, 404)


def test_sql_reading_a_file_outside_the_root_is_refused(server, page):
    page.goto(server + "/sql?q=" + urllib.request.quote("SELECT * FROM read_csv('/etc/passwd')"))
    assert "file system operations are disabled" in page.inner_text("#error")
    page.goto(server + "/sql?q=" + urllib.request.quote("COPY (SELECT 1) TO 'x.csv'"))
    assert page.inner_text("#error")


def test_a_running_runs_page_follows_it_without_a_reload(page, tmp_path):
    root = tmp_path / "live"
    args = ["record", "dqn", "--map", "barto-small", "--episodes", "100000", "--root", root,
            "--name", "live", "--set", "checkpoint_every=0"]  # fmt: skip
    rec = subprocess.Popen([sys.executable, "-m", "racelog", *map(str, args)],
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    try:
        manifest = root / "live" / "run.json"
        wait_for(
            lambda: manifest.is_file() and json.loads(manifest.read_text())["counts"]["episodes"],
            rec,
        )
        with ui_server(root, tmp_path / "home") as base:
            page.goto(base + "/run/live")
            assert page.inner_text("#run-status") == "running"
            before = int(page.inner_text("#train-episodes").replace(",", ""))
            count = "document.querySelector('#train-episodes').innerText.replace(/,/g, '')"
            page.wait_for_function(f"parseInt({count}) > {before}", timeout=120_000)
            page.wait_for_function("document.querySelector('#curves').dataset.curves > 0")
            page.goto("about:blank")  # stop polling before the server stops
    finally:
        rec.kill()
        rec.wait()


def test_a_bad_root_or_a_port_in_use_is_one_line(tmp_path):
    import socket

    p = subprocess.run([sys.executable, "-m", "racelog", "ui", "--root", tmp_path / "none"],
                       capture_output=True, text=True)  # fmt: skip
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "no recordings root" in p.stderr
    (tmp_path / "r").mkdir()
    with socket.create_server(("127.0.0.1", 0)) as taken:
        port = taken.getsockname()[1]
        args = ["ui", "--root", tmp_path / "r", "--port", str(port)]
        p = subprocess.run([sys.executable, "-m", "racelog", *args], capture_output=True,
                           text=True, timeout=60)  # fmt: skip
    assert p.returncode == 2 and p.stderr.count("\n") == 1, p.stderr
    assert f"cannot listen on 127.0.0.1:{port}: Address already in use" in p.stderr

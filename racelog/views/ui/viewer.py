"""rerun's web viewer and the replays it opens, for ``racelog ui``.

The viewer's files (its page, JavaScript and WebAssembly) ship inside rerun-sdk, which
serves them itself only on all interfaces; racelog copies them once, from a rerun web
server it starts on a free port for a second or two, into its cache, and serves them from
the same origin as the page (no network at run time: the page's web-font links are
dropped). Replays are written on demand by ``racelog.api.replay`` into the cache, never
into the root, one file per request, kept.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

from racelog.errors import RacelogError

VIEWER_FILES = ("index.html", "re_viewer.js", "re_viewer_bg.wasm", "favicon.ico")
RRD_NAME = re.compile(r"[0-9a-f]{24}\.rrd")


def cache_dir() -> Path:
    """racelog's cache: RACELOG_CACHE, else $XDG_CACHE_HOME/racelog, else ~/.cache/racelog."""
    if os.environ.get("RACELOG_CACHE"):
        return Path(os.environ["RACELOG_CACHE"])
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "racelog"


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


_LOCK = threading.Lock()


def viewer_dir() -> Path:
    """The folder of rerun's web viewer files for the installed rerun-sdk (copied once)."""
    import rerun

    folder = cache_dir() / f"web-viewer-{rerun.__version__}"
    with _LOCK:
        if all((folder / f).is_file() for f in VIEWER_FILES):
            return folder
        port = _free_port()
        code = (
            "import rerun as rr, time; "
            f"rr.serve_web_viewer(web_port={port}, open_browser=False); time.sleep(60)"
        )
        proc = subprocess.Popen(
            [sys.executable, "-c", code], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
        )
        try:
            tmp = folder.with_name(f".{folder.name}.{os.getpid()}.tmp")
            tmp.mkdir(parents=True, exist_ok=True)
            for name in VIEWER_FILES:
                (tmp / name).write_bytes(_fetch(f"http://127.0.0.1:{port}/{name}", proc))
            (tmp / "index.html").write_text(_offline((tmp / "index.html").read_text()))
            if folder.exists():
                import shutil

                shutil.rmtree(folder)
            tmp.rename(folder)
        finally:
            proc.kill()
            proc.wait()
    return folder


# the viewer asks rerun's servers for usage reports and its latest release: answered
# here (nothing), never sent; the page and the replays come from racelog's own server
NO_OUTSIDE = """<script>
const racelogFetch = window.fetch;
window.fetch = (url, options) => {
  const to = new URL(url instanceof Request ? url.url : String(url), location.href);
  return to.origin === location.origin ? racelogFetch(url, options)
    : Promise.resolve(new Response(null, {status: 204}));
};
</script>"""


def _offline(page: str) -> str:
    """rerun's viewer page without its web fonts (links to Google's servers) and with no
    request beyond racelog's server."""
    page = re.sub(r"<link[^>]*fonts\.(googleapis|gstatic)\.com[^>]*>", "", page)
    return page.replace("<head>", "<head>\n" + NO_OUTSIDE, 1)


def _fetch(url: str, proc: subprocess.Popen, seconds: float = 60.0) -> bytes:
    deadline = time.monotonic() + seconds
    while True:
        try:
            with urllib.request.urlopen(url, timeout=30) as r:
                return r.read()
        except OSError:
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RacelogError("could not start rerun's web viewer to copy its files") from None
            time.sleep(0.1)


def replay_file(root: str | os.PathLike, request: dict) -> Path:
    """The .rrd of a replay request (``racelog.api.replay``'s keywords, ``run`` among
    them), written on first use into the cache and kept while its runs stay as they are."""
    from racelog.store.catalog import stamp
    from racelog.store.runs import find_run
    from racelog.views.replay import compare_spec, replay

    runs = request["run"] if isinstance(request["run"], list) else [request["run"]]
    runs += [compare_spec(spec)[1] for spec in request.get("compare") or []]
    # the runs' manifests as they are now: a run that records on is rendered anew
    stamps = [stamp(find_run(root, r)) for r in runs]
    key = json.dumps({"root": str(Path(root).resolve()), "stamps": stamps, **request},
                     sort_keys=True)  # fmt: skip
    name = hashlib.sha256(key.encode()).hexdigest()[:24] + ".rrd"
    folder = cache_dir() / "replays"
    path = folder / name
    with _LOCK:
        if not path.is_file():
            folder.mkdir(parents=True, exist_ok=True)
            options = {k: v for k, v in request.items() if k != "run"}
            replay(request["run"], root=root, out=path, progress=False, **options)
    return path


def cached_replay(name: str) -> Path:
    """A replay file of the cache by its name, refused unless it is one."""
    path = cache_dir() / "replays" / name
    if not RRD_NAME.fullmatch(name) or not path.is_file():
        raise RacelogError(f"no replay {name!r}")
    return path

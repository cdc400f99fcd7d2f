"""The web app of ``racelog ui``: server-rendered pages over one recordings root, read-only.

Starlette routes each page to a function of ``data`` (racelog's store and queries do the
work) and a Jinja2 template; curves are JSON the page draws with Plotly (its JavaScript
from the plotly package); replays open in rerun's web viewer, served from this origin
(``viewer``). Nothing is written into the root; the replays are made in racelog's cache.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING, Any
from urllib.parse import quote

import racelog.views.ui.data as data
import racelog.views.ui.viewer as viewer
from racelog.errors import RacelogError, first_line
from racelog.store.queries import available, format_csv, format_json, run_query

if TYPE_CHECKING:
    from starlette.applications import Starlette
    from starlette.requests import Request
    from starlette.responses import HTMLResponse, Response

STATIC = Path(__file__).parent / "static"
STATIC_FILES = {"ui.css": "text/css", "ui.js": "text/javascript"}
SQL_ROWS = 1000  # rows a result shows on the page (the CSV has them all)


def _plotly_js() -> Path:
    import plotly

    return Path(plotly.__file__).parent / "package_data" / "plotly.min.js"


def _fmt(v: Any, digits: int = 4) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return str(v)


def _duration(seconds: float | None) -> str:
    if seconds is None:
        return ""
    s = int(seconds)
    return f"{s // 3600}h {s % 3600 // 60:02d}m" if s >= 3600 else f"{s // 60}m {s % 60:02d}s"


def make_app(root: str | os.PathLike) -> Starlette:
    """The app over ``root`` (racelog[ui]: its packages load here, not on import)."""
    from jinja2 import Environment, PackageLoader, select_autoescape
    from starlette.applications import Starlette
    from starlette.responses import (
        FileResponse,
        HTMLResponse,
        JSONResponse,
        PlainTextResponse,
        Response,
    )
    from starlette.routing import Route

    root = Path(root)
    env = Environment(
        loader=PackageLoader("racelog.views.ui", "templates"),
        autoescape=select_autoescape(["html"]),
    )
    env.filters["fmt"] = _fmt
    env.filters["duration"] = _duration
    index = data.RunIndex(root)  # the runs table's rows, kept between requests

    def page(request: Request, template: str, status: int = 200, **values) -> HTMLResponse:
        html = env.get_template(template).render(request=request, root=str(root), **values)
        return HTMLResponse(html, status_code=status)

    def refused(request: Request, exc: Exception, status: int = 404) -> HTMLResponse:
        return page(request, "error.html", status=status, message=first_line(exc))

    def q(request: Request, key: str, default: str = "") -> str:
        return request.query_params.get(key, default).strip()

    def qint(request: Request, key: str, default: int) -> int:
        try:
            return int(request.query_params.get(key, default))
        except ValueError:
            return default

    def runs(request: Request) -> Response:
        filters = {k: q(request, k) for k in ("kind", "status", "map", "tag", "q")}
        sort = q(request, "sort", "started")
        desc = q(request, "desc", "1") != "0"
        try:
            result = data.runs_page(root, **filters, sort=sort, desc=desc,
                                    page=qint(request, "page", 1), index=index)  # fmt: skip
        except RacelogError as exc:
            return refused(request, exc, 400)
        return page(request, "runs.html", result=result, filters=filters, sort=sort, desc=desc)

    def run(request: Request) -> Response:
        run_id = request.path_params["run_id"]
        try:
            view = data.run_view(root, run_id)
            phase = q(request, "phase") or ("eval" if view.row.eval_episodes else "train")
            episodes = data.episodes_page(
                root, run_id, phase=phase, agent=q(request, "agent"),
                setting=q(request, "setting"), outcome=q(request, "outcome"),
                page=qint(request, "page", 1),
            )  # fmt: skip
        except RacelogError as exc:
            return refused(request, exc)
        filters = {k: q(request, k) for k in ("agent", "setting", "outcome")} | {"phase": phase}
        return page(request, "run.html", view=view, episodes=episodes, filters=filters)

    def curves(request: Request) -> Response:
        ids = request.query_params.getlist("run")
        try:
            got = data.curves(root, ids, qint(request, "points", data.CURVE_POINTS))
        except RacelogError as exc:
            return JSONResponse({"error": first_line(exc)}, status_code=404)
        return JSONResponse(got)

    def status(request: Request) -> Response:
        try:
            view = data.run_status(root, request.path_params["run_id"])
        except RacelogError as exc:
            return JSONResponse({"error": first_line(exc)}, status_code=404)
        return JSONResponse({"status": view.status, "train_episodes": view.train_episodes,
                             "eval_episodes": view.eval_episodes})  # fmt: skip

    def compare(request: Request) -> Response:
        ids = request.query_params.getlist("run")
        try:
            view = data.compare_view(root, ids)
        except RacelogError as exc:
            return refused(request, exc, 400)
        return page(request, "compare.html", view=view, ids=ids)

    def studies(request: Request) -> Response:
        return page(request, "studies.html", studies=data.studies(root))

    def study(request: Request) -> Response:
        try:
            view = data.study_view(root, request.path_params["study_id"])
        except RacelogError as exc:
            return refused(request, exc)
        return page(request, "study.html", view=view)

    def sql(request: Request) -> Response:
        text = q(request, "q") or q(request, "query")  # SQL, or a shipped query's name
        cols: list[str] = []
        rows: list[tuple] = []
        error = ""
        if text:
            try:
                cols, rows = run_query(text, root)
            except RacelogError as exc:
                error = first_line(exc)
        if q(request, "format") == "csv" and not error:
            return PlainTextResponse(format_csv(cols, rows), media_type="text/csv")
        if q(request, "format") == "json" and not error:
            return Response(format_json(cols, rows), media_type="application/json")
        return page(request, "sql.html", text=text, cols=cols, rows=rows[:SQL_ROWS],
                    total=len(rows), error=error, queries=available())  # fmt: skip

    def replay(request: Request) -> Response:
        p = request.query_params
        kind = p.get("view", "episode")
        try:
            request_args = _replay_request(kind, p)
            path = viewer.replay_file(root, request_args)
        except RacelogError as exc:
            return refused(request, exc, 400)
        base = str(request.base_url).rstrip("/")
        url = f"{base}/rrd/{path.name}"
        return page(request, "replay.html", kind=kind, args=request_args, rrd=url,
                    viewer=f"/viewer/index.html?persist=0&url={quote(url, safe='')}")  # fmt: skip

    def rrd(request: Request) -> Response:
        try:
            path = viewer.cached_replay(request.path_params["name"])
        except RacelogError as exc:
            return PlainTextResponse(first_line(exc), status_code=404)
        return FileResponse(path, media_type="application/octet-stream")

    def viewer_file(request: Request) -> Response:
        name = request.path_params["name"]
        if name not in viewer.VIEWER_FILES:
            return PlainTextResponse("not a file of the viewer", status_code=404)
        types = {".html": "text/html", ".js": "text/javascript", ".wasm": "application/wasm"}
        path = viewer.viewer_dir() / name
        return FileResponse(path, media_type=types.get(path.suffix, "application/octet-stream"))

    def static(request: Request) -> Response:
        name = request.path_params["name"]
        if name == "plotly.min.js":
            return FileResponse(_plotly_js(), media_type="text/javascript")
        if name not in STATIC_FILES:
            return PlainTextResponse("no such file", status_code=404)
        return FileResponse(STATIC / name, media_type=STATIC_FILES[name])

    routes = [
        Route("/", runs),
        Route("/run/{run_id}", run),
        Route("/api/curves", curves),
        Route("/api/run/{run_id}/status", status),
        Route("/compare", compare),
        Route("/studies", studies),
        Route("/study/{study_id}", study),
        Route("/sql", sql),
        Route("/replay", replay),
        Route("/rrd/{name}", rrd),
        Route("/viewer/{name}", viewer_file),
        Route("/static/{name}", static),
    ]
    return Starlette(routes=routes)


def _replay_request(kind: str, p) -> dict[str, Any]:
    """The keywords of racelog.api.replay for a replay page's query string."""
    run = p.get("run", "")
    if not run:
        raise RacelogError("a replay names its run (run=RUN_ID)")
    if kind == "episode":
        episode = p.get("episode", "")
        if not episode.isdigit():
            raise RacelogError(f"episode must be a number, got {episode!r}")
        return {
            "run": run, "phase": p.get("phase", "eval"), "agent": p.get("agent") or None,
            "setting": p.get("setting") or None, "episode": int(episode), "limit": 1,
        }  # fmt: skip
    if kind == "compare":
        episode = p.get("episode", "")
        if not episode.isdigit():
            raise RacelogError(f"episode must be a number, got {episode!r}")
        return {"run": run, "compare": p.getlist("with"), "setting": p.get("setting") or None,
                "episode": int(episode)}  # fmt: skip
    if kind == "training":
        return {"run": [run, *p.getlist("with")], "training": True}
    if kind == "exact":
        return {"run": run, "exact": True}
    raise RacelogError(f"unknown view {kind!r}: use episode, compare, training or exact")

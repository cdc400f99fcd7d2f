"""``racelog ui``: a local web page over a recordings root, where runs, curves, studies'
verdicts, SQL and replays are browsed together (``racelog[ui]``: Starlette, uvicorn,
Jinja2, Plotly). Read-only: nothing is written into the root."""

from __future__ import annotations

import os
from pathlib import Path

from racelog.errors import RacelogError
from racelog.extras import require

LOOPBACK = ("127.0.0.1", "localhost", "::1")


def serve(
    root: str | os.PathLike = "recordings", host: str = "127.0.0.1", port: int = 8765
) -> None:
    """Serve the page over ``root`` at http://HOST:PORT until Ctrl-C."""
    require("ui", "racelog ui", ("starlette", "uvicorn", "jinja2", "plotly"))
    import uvicorn

    from racelog.store.runs import check_root
    from racelog.views.ui.app import make_app

    check_root(root)
    if not 0 < port < 65536:
        raise RacelogError(f"--port must be in [1, 65535], got {port}")
    _check_port(host, port)
    if host not in LOOPBACK:
        print(f"racelog ui: listening on {host}: anyone who can reach it can read {root}")
    shown = "127.0.0.1" if host in LOOPBACK else host
    print(f"racelog ui: http://{shown}:{port}/ over {Path(root)} (Ctrl-C stops it)", flush=True)
    uvicorn.run(make_app(root), host=host, port=port, log_level="warning")


def _check_port(host: str, port: int) -> None:
    """One line if the address cannot be listened on (a port in use, an unknown host)."""
    import socket

    try:
        with socket.create_server((host, port)):
            pass
    except OSError as exc:
        why = os.strerror(exc.errno) if exc.errno else str(exc)
        raise RacelogError(f"cannot listen on {host}:{port}: {why} (give another --port)") from None

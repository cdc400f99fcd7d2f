"""A live view: a run's training curves and every k-th training episode, streamed to a rerun
viewer while the run records (``--live``), or followed from its recorded parts (``watch``).

Following rerun's conventions, the stream either spawns a viewer or connects to one that
is running (``connect``: a ``rerun+http://HOST:PORT/proxy`` URL, as printed by ``rerun``).
It is a Recorder observer: it sees the rows the run records and never changes them; what
goes to disk is the same with or without it.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from racelog.errors import RacelogError
from racelog.model.physics import CRASH, GOAL_REACHED
from racelog.model.track import Track

CURVES = {  # panel -> metrics
    "mean return of the last 100 episodes": ["mean_return_100"],
    "goal rate of the last 100 episodes": ["goal_rate_100"],
    "epsilon": ["epsilon"],
    "loss": ["loss", "iteration_loss"],
    "Q of the replayed actions": ["q_mean", "q_max"],
}


def _blueprint() -> rrb.Blueprint:
    curves = [
        rrb.TimeSeriesView(name=title, origin="/curves", contents=[f"/curves/{m}" for m in ms])
        for title, ms in CURVES.items()
    ]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Grid(*curves),
            rrb.Spatial2DView(
                name="latest shown episode", origin="/", contents=["map/**", "episode/**"]
            ),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(timeline="episode", play_state="following", state="collapsed"),
        collapse_panels=True,
    )


def _viewer_on_path() -> None:
    """rerun spawns the `rerun` executable from PATH: the one installed beside this Python
    (rerun-sdk's) when PATH has none."""
    import shutil
    import sys

    here = Path(sys.executable).parent
    if shutil.which("rerun") is None and (here / "rerun").exists():
        os.environ["PATH"] = f"{here}{os.pathsep}{os.environ.get('PATH', '')}"


NO_DISPLAY = (
    "no display for a rerun viewer (neither DISPLAY nor WAYLAND_DISPLAY is set): start a "
    "viewer where there is a screen, or a headless one here (`rerun --serve-web`), and "
    "give its URL with --connect (rerun+http://HOST:9876/proxy)"
)


def need_display() -> None:
    """A spawned viewer needs a screen; without one it dies and the stream would wait for
    it for good, so the command ends in one line instead."""
    import sys

    if sys.platform.startswith("linux") and not (
        os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
    ):
        raise RacelogError(NO_DISPLAY)


def check_viewer(url: str, seconds: float = 5.0) -> None:
    """A viewer listens at ``url``, or one line says it does not (rerun's stream would
    retry in the background and fail only when it flushes)."""
    import socket
    from urllib.parse import urlsplit

    try:
        parts = urlsplit(url)
        host, port = parts.hostname, parts.port or 9876
    except ValueError as exc:
        raise RacelogError(f"--connect {url!r}: not a URL ({exc})") from None
    if not host or not parts.scheme.startswith("rerun"):
        raise RacelogError(f"--connect {url!r}: expected rerun+http://HOST:PORT/proxy")
    try:
        socket.create_connection((host, port), timeout=seconds).close()
    except OSError as exc:
        why = exc.strerror or type(exc).__name__
        raise RacelogError(f"cannot reach a rerun viewer at {url}: {why}") from None


class LiveView:
    """Streams a run's metrics (and every ``every``-th training episode's path) to a viewer,
    at most once per ``period`` seconds."""

    def __init__(
        self,
        run_id: str,
        track: Track | None = None,
        connect: str | None = None,
        every: int = 100,
        period: float = 1.0,
    ):
        self.rec = rr.RecordingStream("racelog", recording_id=f"live-{run_id}")
        blueprint = _blueprint()
        try:
            if connect:
                check_viewer(connect)
                self.rec.connect_grpc(connect, default_blueprint=blueprint)
            else:
                need_display()
                _viewer_on_path()
                self.rec.spawn(default_blueprint=blueprint)
        except RacelogError:
            raise
        except Exception as exc:  # noqa: BLE001 - no viewer to show: say so in one line
            raise RacelogError(f"cannot reach a rerun viewer ({exc})") from None
        self.every, self.period = every, period
        self._pending: dict[str, tuple[list, list]] = {}
        self._goals = np.zeros(0, dtype=bool)  # the last 99 training episodes' goals
        self._paths: dict[int, list[np.ndarray]] = {}
        self._last = time.monotonic()
        self._count = 0
        if track is not None:
            from racelog.views.layout import log_map

            log_map(self.rec, track)

    # -- what a Recorder hands its observers --------------------------------------------------
    def metrics(self, agent: str, index: np.ndarray, values: dict[str, np.ndarray]) -> None:
        for metric, value in values.items():
            idx, vals = self._pending.setdefault(metric, ([], []))
            idx.append(np.asarray(index, dtype=np.int64))
            vals.append(np.broadcast_to(np.asarray(value, dtype=np.float64), np.shape(index)))
        self._maybe_send()

    def episodes(self, phase: str, columns: dict[str, np.ndarray]) -> None:
        if phase != "train":
            return
        goals = np.asarray(columns["outcome"]) == GOAL_REACHED
        history = np.concatenate([self._goals, goals])  # up to 99 earlier episodes, then these
        sums = np.concatenate([[0], np.cumsum(history)])
        count = self._count + np.arange(1, len(goals) + 1)  # episodes seen after each
        end = len(self._goals) + np.arange(1, len(goals) + 1)
        window = np.minimum(count, 100)
        rates = (sums[end] - sums[end - window]) / window
        self._count += len(goals)
        self._goals = history[-99:]
        self.metrics("", count, {"goal_rate_100": rates})
        for ep in np.asarray(columns["episode"]).tolist():
            pts = self._paths.pop(int(ep), None)
            if pts is not None:
                path = np.concatenate(pts).astype(np.float32)
                self.rec.set_time("episode", sequence=self._count)
                self.rec.log(
                    "episode/path",
                    rr.LineStrips2D(
                        [path], colors=[(31, 119, 180)], radii=[0.12], labels=[f"episode {ep}"]
                    ),
                )

    def moves(self, phase: str, episode: np.ndarray, states: np.ndarray, nxt: np.ndarray) -> None:
        if phase != "train":
            return
        shown = np.flatnonzero(np.asarray(episode) % self.every == 0)
        for i in shown.tolist():
            pts = self._paths.setdefault(int(episode[i]), [states[i : i + 1, :2]])
            pts.append(nxt[i : i + 1, :2])

    # -- sending ------------------------------------------------------------------------------
    def _maybe_send(self, force: bool = False) -> None:
        if not force and time.monotonic() - self._last < self.period:
            return
        self._last = time.monotonic()
        for metric, (idx, vals) in self._pending.items():
            if not idx:
                continue
            index, value = np.concatenate(idx), np.concatenate(vals)
            self.rec.send_columns(
                f"curves/{metric}",
                [rr.TimeColumn("episode", sequence=index)],
                rr.Scalars.columns(scalars=value),
            )
            idx.clear()
            vals.clear()

    def close(self) -> None:
        self._maybe_send(force=True)
        self.rec.flush()
        self.rec.disconnect()


def watch(
    root: str | os.PathLike, run_id: str, connect: str | None = None, poll: float = 1.0
) -> int:
    """Follow a run's recorded parts into a viewer until the run stops; the parts sent."""
    import pyarrow.parquet as pq

    from racelog.store.parts import span, table_files
    from racelog.store.runs import effective_status, find_run, read_manifest, run_track

    path = find_run(root, run_id)
    manifest = read_manifest(path / "run.json")
    view = LiveView(run_id, run_track(manifest), connect=connect, period=0.0)
    seen: dict[str, set[int]] = {"metrics": set(), "episodes": set()}  # parts sent
    try:
        while True:
            status = effective_status(read_manifest(path / "run.json"))
            for table, sent in seen.items():
                for part in table_files(path, table):
                    first, last = span(part)
                    covered = set(range(first, last + 1))
                    new = not covered & sent  # a compacted file of parts partly sent: skipped
                    sent |= covered
                    if not new:
                        continue
                    cols = pq.read_table(part).to_pydict()
                    if not cols.get("run_id"):
                        continue
                    if table == "metrics":
                        _send_metrics(view, cols)
                    else:
                        _send_episodes(view, cols)
            view._maybe_send(force=True)
            if status != "running":
                return sum(len(sent) for sent in seen.values())
            time.sleep(poll)
    finally:
        view.close()


def _send_metrics(view: LiveView, cols: dict) -> None:
    metric = np.asarray(cols["metric"])
    index, value = np.asarray(cols["index"]), np.asarray(cols["value"], dtype=np.float64)
    for name in np.unique(metric):
        mine = metric == name
        view.metrics("", index[mine], {str(name): value[mine]})


def _send_episodes(view: LiveView, cols: dict) -> None:
    phase, names = np.asarray(cols["phase"]), np.asarray(cols["outcome"])
    outcome = np.where(names == "goal", GOAL_REACHED, np.where(names == "crash", CRASH, 0))
    train = phase == "train"
    view.episodes(
        "train", {"outcome": outcome[train], "episode": np.asarray(cols["episode"])[train]}
    )

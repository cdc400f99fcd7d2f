"""The training view: one .rrd file of one or more runs' training curves."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from racelog.errors import RacelogError
from racelog.views.layout import AGENT_COLORS, new_recording, steps_axis, write_file

# Training-view panels: title -> the metrics drawn in it (each run its own colour), the
# value axis (None: fitted to the runs' values) and the legend's corner, where the curve seldom is
# (returns and rates rise, epsilon and losses fall).
RATE = (-0.02, 1.02)
TRAINING_PANELS: dict[str, tuple[list[str], tuple[float, float] | None, str]] = {
    "mean discounted return of the last 100 episodes": (["mean_return_100"], None, "RightBottom"),
    "goal rate of the last 100 episodes": (["goal_rate_100"], RATE, "RightBottom"),
    "epsilon": (["epsilon"], RATE, "RightTop"),
    "loss (MSE of the learning step)": (["loss"], None, "RightTop"),
    "TD error (mean |Q - target| of the batch)": (["td_error"], None, "RightTop"),
    "Q of the replayed actions (mean, max)": (["q_mean", "q_max"], None, "RightBottom"),
    "validation goal rate of each snapshot": (
        ["val_goal_rate", "val_goal_rate_iteration"],
        RATE,
        "RightBottom",
    ),
}


def fitted(rows: dict[str, np.ndarray], metrics: list[str]) -> tuple[float, float] | None:
    """A value axis that holds every finite value of ``metrics`` in ``rows``, with a
    twentieth of its span at either edge: fixed in the file, so the viewer does not fit
    it to the part of the data it has loaded when it first draws (and clip the rest)."""
    values = rows["value"][np.isin(rows["metric"], metrics)].astype(float)
    values = values[np.isfinite(values)]
    if not len(values):
        return None
    lo, hi = float(values.min()), float(values.max())
    pad = (hi - lo) / 20 or max(abs(hi) / 20, 0.05)
    return (lo - pad, hi + pad)


def _panel(title: str, metrics: list[str], top: int, value_range, corner: str):
    return rrb.TimeSeriesView(
        name=title,
        origin="/training",
        contents=[f"/training/{m}/**" for m in metrics],
        axis_x=steps_axis(top),
        axis_y=None if value_range is None else rrb.ScalarAxis(range=value_range),
        plot_legend=rrb.PlotLegend(corner=getattr(rrb.components.Corner2D, corner)),
    )


def write_training(path: Path, root: str | os.PathLike, run_ids: list[str]) -> Path:
    """Runs' training curves on an `episode` timeline (an `index` one for imitation
    metrics): a panel per quantity, a colour per run, the whole run in view."""
    if isinstance(run_ids, str):
        run_ids = [run_ids]
    from racelog.store import queries

    rows = queries.query_numpy("_training_metrics", root, run_ids)
    if len(rows["index"]) == 0:
        raise RacelogError(f"run {', '.join(run_ids)} has no training metrics")
    metrics = set(rows["metric"].tolist())
    top = max(int(rows["index"].max()), 1)
    shown = {m for ms, _, _ in TRAINING_PANELS.values() for m in ms} | {"learning_step"}
    panels = [
        _panel(title, ms, top, value_range or fitted(rows, ms), corner)
        for title, (ms, value_range, corner) in TRAINING_PANELS.items()
        if metrics & set(ms)
    ]
    exact = sorted(m for m in metrics if m.startswith("exact_goal_"))
    if exact:  # the exact goal probability at each checkpoint, a curve per setting
        title = "exact goal probability at each checkpoint"
        panels.append(_panel(title, exact, top, RATE, "RightBottom"))
    others = sorted(metrics - shown - set(exact))
    if others:
        title = f"other metrics ({', '.join(others)})"
        panels.append(_panel(title, others, top, fitted(rows, others), "RightTop"))
    rec, memory = new_recording(
        rrb.Blueprint(
            rrb.Grid(*panels),
            rrb.TimePanel(timeline="episode", play_state="following", state="collapsed"),
            collapse_panels=True,
        )
    )
    colors = {}
    keys = list(zip(rows["run_id"], rows["agent"], rows["metric"], strict=True))
    lo = 0
    for i in range(1, len(keys) + 1):
        if i == len(keys) or keys[i] != keys[lo]:
            run_id, agent, metric = keys[lo]
            who = run_id if len(run_ids) > 1 else agent
            color = colors.setdefault(who, AGENT_COLORS[len(colors) % len(AGENT_COLORS)])
            entity = f"training/{metric}/{who}".replace(":", "_")
            # a panel of one metric names it in its title; the legend names the run
            alone = any(ms == [metric] for ms, _, _ in TRAINING_PANELS.values())
            style = rr.SeriesLines(colors=[color], names=[who if alone else f"{who} {metric}"])
            rec.log(entity, style, static=True)
            index, value = _thinned(rows["index"][lo:i], rows["value"][lo:i])
            rec.send_columns(
                entity,
                [rr.TimeColumn("episode", sequence=index)],
                rr.Scalars.columns(scalars=value),
            )
            lo = i
    return write_file(path, rec, memory)


MAX_POINTS = 5_000  # per training series: a curve of 100,000 episodes loads in a blink


def _thinned(index: np.ndarray, value: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every k-th point of a long series (and its last), at most about MAX_POINTS."""
    k = -(-len(index) // MAX_POINTS)
    if k <= 1:
        return index, value
    keep = np.unique(np.append(np.arange(0, len(index), k), len(index) - 1))
    return index[keep], value[keep]

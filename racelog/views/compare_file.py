"""One .rrd file overlaying several agents from the same initial state (the paper's
traces figure), with the expert's optimal path in black."""

from __future__ import annotations

from pathlib import Path

import rerun as rr
import rerun.blueprint as rrb

from racelog.model.track import Track
from racelog.views.episode_file import largest_speed, log_episode, log_speed, motion_range
from racelog.views.episodes import Episode
from racelog.views.layout import (
    AGENT_COLORS,
    COLOR_NAMES,
    EXPERT_BASE,
    EXPERT_COLOR,
    log_map,
    new_recording,
    track_beside,
    write_file,
)


def write_compare(
    path: Path,
    track: Track,
    episodes: list[Episode],
    expert: Episode | None,
    labels: list[str] | None = None,
) -> Path:
    """Several agents' episodes from one initial state overlaid, each under a short label;
    earlier traces are drawn wider, so a trace that coincides with a later one still shows
    around it. The expert's optimal path is the thin black line."""
    labels = labels or [ep.agent for ep in episodes]
    fastest = max(largest_speed(ep) for ep in episodes)
    right = rrb.Vertical(
        rrb.TimeSeriesView(
            name="speed after each move",
            origin="/plots/speed",
            axis_y=rrb.ScalarAxis(range=(-1.0, motion_range(fastest)[1])),
        ),
        rrb.TextDocumentView(name="traces", origin="/facts"),
        row_shares=[1, 1],
    )
    bases = [f"episodes/{label}" for label in labels] + [EXPERT_BASE] * (expert is not None)
    rec, memory = new_recording(track_beside(right, bases))
    log_map(rec, track)
    first = episodes[0]
    start = tuple(int(first.cols[c][0]) for c in ("x", "y", "vx", "vy"))
    lines = [
        f"### {first.setting}, episode {first.episode}: traces from one initial state\n",
        f"start (x, y, vx, vy) = {start}\n",
    ]
    n = len(episodes)
    for i, (ep, label) in enumerate(zip(episodes, labels, strict=True)):
        color = AGENT_COLORS[i % len(AGENT_COLORS)]
        width = 0.08 + 0.07 * (n - 1 - i)  # the first is the widest
        log_episode(rec, ep, track, f"episodes/{label}", color, trail_only=True, width=width)
        series = f"plots/speed/{label}"
        rec.log(series, rr.SeriesLines(colors=[color], names=[label]), static=True)
        log_speed(rec, ep, series)
        lines.append(
            f"- **{label}** ({COLOR_NAMES[i % len(COLOR_NAMES)]}, run {ep.run_id}): "
            f"{ep.outcome} in {ep.steps} steps, discounted return {ep.discounted_return:.3f}"
        )
    if expert is not None:
        log_episode(rec, expert, track, EXPERT_BASE, EXPERT_COLOR, trail_only=True, width=0.05)
        lines.append(
            f"- **the expert's optimal path** (thin black line, deterministic, from the "
            f"same start): {expert.outcome} in {expert.steps} steps"
        )
    rec.log(
        "facts/compare", rr.TextDocument("\n".join(lines), media_type="text/markdown"), static=True
    )
    return write_file(path, rec, memory)

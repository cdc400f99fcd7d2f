"""Heat maps of exact goal probability: each free cell of the map coloured by an agent's
exact goal probability from that cell at zero velocity (table ``exact``, query
``exact_start_cells``), beside the ceiling (``optimal``: the highest goal probability
any policy reaches) and the agent's difference from it. One .rrd file per run for the
rerun viewer (``racelog replay RUN --exact``); the report draws the same grids."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from racelog.errors import RacelogError
from racelog.model.oracles import oracle_for
from racelog.model.settings import DEFAULT_SPEED_BOUND, parse_setting
from racelog.model.track import WALL, Track
from racelog.store.queries import query_rows

HEATMAP_SETTING = "RS-ZV-N"  # every free cell is a start at zero velocity, with noise
CEILING = "optimal"


def cell_grid(rows: list[dict], track: Track, agent: str, setting: str) -> np.ndarray:
    """(H, W) exact goal probability from each start cell; NaN where there is none."""
    grid = np.full(track.grid.shape, np.nan)
    for r in rows:
        if r["agent"] == agent and r["setting"] == setting:
            grid[r["start_y"], r["start_x"]] = r["p_goal"]
    return grid


def ceiling_grid(rows: list[dict], track: Track, setting: str, speed_bound: int) -> np.ndarray:
    """The ceiling's grid: the run's ``optimal`` rows, else the oracle's maximal goal
    probability from each free cell at zero velocity under the setting's noise."""
    if any(r["agent"] == CEILING and r["setting"] == setting for r in rows):
        return cell_grid(rows, track, CEILING, setting)
    s = parse_setting(setting)
    xs, ys = track.spawn_cells[:, 0], track.spawn_cells[:, 1]
    states = np.stack([xs, ys, np.zeros_like(xs), np.zeros_like(xs)], axis=1)
    grid = np.full(track.grid.shape, np.nan)
    grid[ys, xs] = oracle_for(track, speed_bound, s.noise_prob).goal_probability(states)
    if not s.noisy:  # no noise: any cell the oracle can reach the goal from is certain
        grid[ys, xs] = np.where(grid[ys, xs] > 0, 1.0, 0.0)
    return grid


def _rgb(grid: np.ndarray, track: Track, cmap: str, lo: float, hi: float) -> np.ndarray:
    """(H, W, 3) uint8: the grid through a matplotlib colormap, walls dark, no data grey."""
    from matplotlib import colormaps

    norm = np.clip((np.nan_to_num(grid) - lo) / (hi - lo), 0.0, 1.0)
    rgb = (colormaps[cmap](norm)[..., :3] * 255).astype(np.uint8)
    rgb[np.isnan(grid)] = (200, 200, 200)
    rgb[track.grid == WALL] = (40, 40, 40)
    return rgb


def write_exact_map(path: Path, root, run_id: str, track: Track, setting: str) -> Path:
    """The run's heat maps of ``setting`` as one .rrd: the ceiling, then per agent its
    exact goal probability and its difference from the ceiling."""
    import rerun as rr
    import rerun.blueprint as rrb

    from racelog.views.layout import new_recording, write_file

    rows = query_rows("exact_start_cells", root, [run_id])
    agents = sorted({r["agent"] for r in rows if r["setting"] == setting} - {CEILING})
    if not agents:
        have = sorted({r["setting"] for r in rows})
        raise RacelogError(
            f"run {run_id} has no exact figures in {setting}"
            + (f" (it has {', '.join(have)}: --setting)" if have else "")
            + "; evaluate with: racelog eval --agent ... (exact is on by default)"
        )
    ceiling = ceiling_grid(rows, track, setting, DEFAULT_SPEED_BOUND)  # B: RV starts only
    panels = [("ceiling", f"{CEILING}: the ceiling", ceiling, "viridis", 0, 1)]
    for agent in agents:
        grid = cell_grid(rows, track, agent, setting)
        short = agent.removeprefix(f"{run_id}:")  # the run is in the facts: titles stay short
        panels.append((agent, f"{short}: exact goal", grid, "viridis", 0, 1))
        panels.append(
            (f"{agent}-minus-ceiling", f"{short} minus ceiling", grid - ceiling, "RdBu", -1, 1)
        )
    views = [rrb.Spatial2DView(origin=f"exact/{name}", name=title) for name, title, *_ in panels]
    text = rrb.TextDocumentView(origin="facts", name="what the colours say")
    rec, memory = new_recording(rrb.Blueprint(rrb.Grid(*views, text), collapse_panels=True))
    for name, _, grid, cmap, lo, hi in panels:
        rec.log(f"exact/{name}", rr.Image(_rgb(grid, track, cmap, lo, hi)), static=True)
    facts = (
        f"### exact goal probability from each cell, {setting}, zero velocity\n"
        f"run {run_id}, map {track.name}. viridis: 0 (purple) to 1 (yellow); "
        "the differences RdBu: -1 (red, below the ceiling) to +1 (blue); walls dark, "
        "cells without a start grey.\n\n"
        + "\n".join(
            f"- **{a}**: mean {np.nanmean(cell_grid(rows, track, a, setting)):.4f} over the "
            f"cells, ceiling {np.nanmean(ceiling):.4f}"
            for a in agents
        )
    )
    rec.log("facts", rr.TextDocument(facts, media_type="text/markdown"), static=True)
    return write_file(path, rec, memory)

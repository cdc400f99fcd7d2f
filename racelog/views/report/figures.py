"""The report's PNG figures (the paper's Figures 2-6 and the start-cell map), matplotlib."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from racelog.model.oracles import oracle_for
from racelog.model.physics import NOISE_PROB
from racelog.model.settings import DEFAULT_SPEED_BOUND, EVAL_SETTINGS
from racelog.model.track import GOAL, START, WALL, Track
from racelog.views.exact_map import HEATMAP_SETTING
from racelog.views.report.data import (
    COLORS,
    LABELS,
    ORDER,
    QUALITY_SETTINGS,
    TRACE_SETTINGS,
    ReportData,
)


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _label(agent: str) -> str:
    return LABELS.get(agent, agent)


def fig_success(d: ReportData, path: Path) -> None:
    plt = _plt()
    settings, agents = d.settings(), d.agents()
    fig, axes = plt.subplots(2, 3, figsize=(15, 7.5), sharex=True)
    for ax, s in zip(axes.flat, settings, strict=False):
        y = np.arange(len(agents))
        left = np.zeros(len(agents))
        for col, color, name in (
            ("goal_rate", "#2ca02c", "goal"),
            ("crash_rate", "#d62728", "crash"),
            ("timeout_rate", "#bbbbbb", "timeout"),
        ):
            vals = np.array([d.value("success", a, s, col) for a in agents])
            ax.barh(y, vals, left=left, color=color, label=name)
            left += vals
        for i, a in enumerate(agents):
            ax.text(
                0.01,
                i,
                f"{d.value('success', a, s, 'goal_rate'):.3f}",
                va="center",
                fontsize=8,
                color="white",
            )
        ax.set_yticks(y, [_label(a) for a in agents], fontsize=8)
        ax.invert_yaxis()
        ax.set_title(s)
        ax.set_xlim(0, 1)
    for ax in axes.flat[len(settings) :]:
        ax.axis("off")
    handles, names = axes.flat[0].get_legend_handles_labels()
    fig.legend(handles, names, loc="upper right", ncol=3, fontsize=9, frameon=False)  # off the bars
    fig.suptitle("Success rate per setting (goal / crash / timeout)")
    fig.supxlabel("fraction of evaluation episodes")
    fig.tight_layout(rect=(0, 0, 1, 0.96))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _grouped_bars(ax, d: ReportData, table: str, column: str, agents, settings) -> None:
    width = 0.8 / len(agents)
    x = np.arange(len(settings))
    for i, a in enumerate(agents):
        vals = [d.value(table, a, s, column) for s in settings]
        ax.bar(
            x + (i - (len(agents) - 1) / 2) * width,
            vals,
            width,
            color=COLORS.get(a),
            label=_label(a),
        )
    ax.set_xticks(x, settings, fontsize=8)


def fig_return_steps(d: ReportData, path: Path) -> None:
    plt = _plt()
    settings, agents = d.settings(), d.agents()
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(15, 5))
    _grouped_bars(a1, d, "returns", "mean_discounted_return", agents, settings)
    a1.axhline(0, color="black", lw=0.5)
    a1.set_title("Mean discounted return (gamma 0.99), all episodes")
    _grouped_bars(a2, d, "steps_to_goal", "mean_steps", agents, settings)
    a2.set_title("Mean steps of the episodes that reached the goal")
    a2.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1))
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def fig_action_quality(d: ReportData, path: Path) -> None:
    plt = _plt()
    settings = [s for s in QUALITY_SETTINGS if s in d.settings()]
    agents = [a for a in d.agents() if any(r["agent"] == a for r in d.action_quality)]
    fig, axes = plt.subplots(
        1, max(1, len(settings)), figsize=(15, 4.5), sharey=True, squeeze=False
    )
    for ax, s in zip(axes[0], settings, strict=False):
        bottom = np.zeros(len(agents))
        x = np.arange(len(agents))
        for col, color in (("optimal", "#2ca02c"), ("secure", "#1f77b4"), ("fatal", "#d62728")):
            vals = np.nan_to_num([d.value("action_quality", a, s, col) for a in agents])
            ax.bar(x, vals, bottom=bottom, color=color, label=col)
            bottom += vals
        ax.set_xticks(x, agents, fontsize=8, rotation=30)
        ax.set_title(f"{s[:5]} (decisions in {s})")
        ax.set_ylim(0, 1)
    axes[0][0].set_ylabel("fraction of decisions")
    axes[0][-1].legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1))
    fig.suptitle("Quality of the chosen actions (exact oracle)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _draw_map(ax, track: Track) -> None:
    from matplotlib.colors import ListedColormap

    codes = np.select([track.grid == WALL, track.grid == GOAL, track.grid == START], [0, 2, 3], 1)
    cmap = ListedColormap(["#444444", "#f4f4f4", "#b8e6b8", "#ffe08a"])
    ax.imshow(
        codes,
        cmap=cmap,
        vmin=0,
        vmax=3,
        interpolation="nearest",
        extent=(-0.5, track.width - 0.5, track.height - 0.5, -0.5),
    )
    ax.set_xticks([])
    ax.set_yticks([])


def fig_traces(d: ReportData, track: Track, path: Path) -> None:
    plt = _plt()
    settings = [s for s in TRACE_SETTINGS if s in d.settings()]
    fig, axes = plt.subplots(len(settings), 1, figsize=(12, 6.5 * len(settings)), squeeze=False)
    for ax, s in zip(axes[:, 0], settings, strict=False):
        _draw_map(ax, track)
        rows = [r for r in d.traces if r["setting"] == s]
        drawn = [a for a in d.agents() if a != "optimal"][::-1]
        for i, a in enumerate(drawn):
            mine = [r for r in rows if r["agent"] == a]
            if not mine:
                continue
            # a small offset per agent keeps identical paths apart (the expert's is exact)
            off = 0.0 if a == "expert" else 0.1 * (i - len(drawn) / 2)
            xs = np.array([mine[0]["x"]] + [r["next_x"] for r in mine]) + off
            ys = np.array([mine[0]["y"]] + [r["next_y"] for r in mine]) + off
            end = mine[-1]["outcome"]
            lw = 3.0 if a == "expert" else 1.8
            ax.plot(
                xs,
                ys,
                "-o",
                color=COLORS.get(a),
                lw=lw,
                ms=3,
                label=f"{_label(a)}: {len(mine)} steps, {end}",
            )
            marker = {"goal": "*", "crash": "X"}.get(end, "s")  # running: cut at the limit
            ax.plot(xs[-1], ys[-1], marker, color=COLORS.get(a), ms=11, mec="white")
        ax.plot([], [], "X", color="gray", label="end: X crash, * goal, square: step limit")
        ax.set_xlim(-0.5, track.width - 0.5)
        ax.set_ylim(track.height - 0.5, -0.5)
        episode = rows[0]["episode"] if rows else "-"
        ax.set_title(f"{s}, evaluation episode {episode} (same initial state for every agent)")
        ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1))
    fig.suptitle("Traces; black: the A* expert's optimal trajectory (others offset by < 0.3 cell)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def fig_training(d: ReportData, path: Path) -> None:
    plt = _plt()
    modes = [
        m
        for m in ("RS-N", "NS-D", "RS-D", "NS-N")
        if f"dqn-{m}" in d.training_curve or f"dqnx-{m}" in d.training_curve
    ]
    fig, axes = plt.subplots(2, 2, figsize=(13, 8), squeeze=False)
    for ax, mode in zip(axes.flat, modes, strict=False):
        ax2 = ax.twinx()
        for method, what in (("dqn", ""), ("dqnx", ", exploring starts")):
            # episodes from exploring starts (an RS setting) are not the mode's curve
            rows = [r for r in d.training_curve.get(f"{method}-{mode}", []) if r["setting"] == mode]
            if not rows:
                continue
            ep = np.array([r["episode"] for r in rows])
            reward = [r["mean_reward_100"] for r in rows]
            label = f"mean reward, last 100 episodes{what}"
            ax.plot(ep, reward, color=COLORS[method], lw=1, label=label)
            goal = [r["goal_rate_100"] for r in rows]
            label = f"goal rate, last 100 episodes{what}"
            ax2.plot(ep, goal, color="#2ca02c" if method == "dqn" else "#e377c2", lw=0.8,
                     alpha=0.7, label=label)  # fmt: skip
        ax2.set_ylim(0, 1)
        ax.set_title(
            f"DQN training mode {mode}"
            + (" (the paper's Figure 2)" if mode in ("RS-N", "NS-D") else "")
        )
        ax.set_xlabel("training episode")
        ax.set_ylabel("reward (+100 goal, -50 crash)")
        ax2.set_ylabel("goal rate")
        ax.set_ylim(-55, 105)
        if ax.get_lines() and (mode == modes[0] or mode.startswith("NS")):
            pairs = zip(
                ax.get_legend_handles_labels(), ax2.get_legend_handles_labels(), strict=True
            )
            ax.legend(*[sum(z, []) for z in pairs], fontsize=8, loc="lower right")
    for ax in axes.flat[len(modes) :]:
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def start_cell_grid(d: ReportData, track: Track, agent: str, setting: str) -> np.ndarray:
    """(H, W) goal rate from each start cell; NaN where no episode started."""
    grid = np.full(track.grid.shape, np.nan)
    for r in d.start_cells:
        if r["agent"] == agent and r["setting"] == setting:
            grid[r["start_y"], r["start_x"]] = r["goal_rate"]
    return grid


def exact_start_grid(track: Track) -> np.ndarray:
    """(H, W) exact maximal goal probability from each spawn cell with zero velocity."""
    xs, ys = track.spawn_cells[:, 0], track.spawn_cells[:, 1]
    grid = np.full(track.grid.shape, np.nan)
    states = np.stack([xs, ys, np.zeros_like(xs), np.zeros_like(xs)], axis=1)
    grid[ys, xs] = oracle_for(track, DEFAULT_SPEED_BOUND, NOISE_PROB).goal_probability(states)
    return grid


def fig_start_cells(d: ReportData, track: Track, path: Path) -> None:
    plt = _plt()
    agents = d.agents()
    grids = {a: start_cell_grid(d, track, a, HEATMAP_SETTING) for a in agents}
    panels = [("exact", exact_start_grid(track))] + list(grids.items())
    cols = 4
    rows = math.ceil(len(panels) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.6 * rows), squeeze=False)
    for ax, (name, grid) in zip(axes.flat, panels, strict=False):
        _draw_map(ax, track)
        im = ax.imshow(
            np.ma.masked_invalid(grid),
            cmap="viridis",
            vmin=0,
            vmax=1,
            interpolation="nearest",
            extent=(-0.5, track.width - 0.5, track.height - 0.5, -0.5),
        )
        title = (
            "optimal: exact max goal probability"
            if name == "exact"
            else f"{_label(name)}: goal rate"
        )
        ax.set_title(title, fontsize=9)
    for ax in axes.flat[len(panels) :]:
        ax.axis("off")
    fig.colorbar(im, ax=axes.ravel().tolist(), shrink=0.6, label="goal rate from the cell")
    fig.suptitle(f"Goal rate by start cell, {HEATMAP_SETTING} (zero velocity, noise 0.1)")
    fig.savefig(path, dpi=100)
    plt.close(fig)


def fig_exact_cells(d: ReportData, track: Track, path: Path) -> None:
    """Per agent its exact goal probability from each cell (zero velocity) and its
    difference from the ceiling, after the ceiling itself (views.exact_map's grids)."""
    from racelog.views.exact_map import CEILING, ceiling_grid, cell_grid

    plt = _plt()
    rows = d.exact_cells
    have = {r["agent"] for r in rows} - {CEILING}
    agents = [a for a in ORDER if a in have] + sorted(have - set(ORDER))
    ceiling = ceiling_grid(rows, track, HEATMAP_SETTING, DEFAULT_SPEED_BOUND)
    panels = [("optimal (the ceiling)", ceiling, "viridis", 0)]
    for a in agents:
        grid = cell_grid(rows, track, a, HEATMAP_SETTING)
        panels.append((f"{a}: exact", grid, "viridis", 0))
        panels.append((f"{a} minus the ceiling", grid - ceiling, "RdBu", -1))
    cols = 5
    rows_n = math.ceil(len(panels) / cols)
    fig, axes = plt.subplots(
        rows_n, cols, figsize=(2.6 * cols + 2, 3.0 * rows_n), squeeze=False, layout="constrained"
    )
    images = {}
    for ax, (title, grid, cmap, lo) in zip(axes.flat, panels, strict=False):
        _draw_map(ax, track)
        images[cmap] = ax.imshow(
            np.ma.masked_invalid(grid), cmap=cmap, vmin=lo, vmax=1, interpolation="nearest",
            extent=(-0.5, track.width - 0.5, track.height - 0.5, -0.5),
        )  # fmt: skip
        ax.set_title(title, fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    for ax in axes.flat[len(panels) :]:
        ax.axis("off")
    fig.colorbar(images["viridis"], ax=axes, shrink=0.45, label="goal probability")
    if "RdBu" in images:
        fig.colorbar(images["RdBu"], ax=axes, shrink=0.45, label="minus the ceiling")
    fig.suptitle(f"Exact goal probability by start cell, {HEATMAP_SETTING} (zero velocity)")
    fig.savefig(path, dpi=90)
    plt.close(fig)


def fig_candidates(d: ReportData, path: Path) -> None:
    """Every candidate's validation goal rate, a strip per method and setting; the overall
    pick (ring) and the per-setting pick (star) marked: how much the choice matters."""
    plt = _plt()
    settings = [s for s in EVAL_SETTINGS if any(r["setting"] == s for r in d.candidates)]
    methods = [m for m in ORDER if any(r["method"] == m for r in d.candidates)]
    overall = {m: p["agent"] for m, p in d.study.get("picks", {}).items()}
    best = d.study.get("picks_per_setting", {})
    rng = np.random.default_rng(0)  # jitter only
    fig, axes = plt.subplots(2, 3, figsize=(15, 7.5), sharey=True)
    for ax, s in zip(axes.flat, settings, strict=False):
        for i, m in enumerate(methods):
            rows = [r for r in d.candidates if r["method"] == m and r["setting"] == s]
            y = np.array([r["goal_rate"] for r in rows])
            x = i + rng.uniform(-0.25, 0.25, len(y))
            ax.scatter(x, y, s=8, alpha=0.5, color=COLORS.get(m, "#888"))
            for r, xi in zip(rows, x, strict=True):
                if r["agent"] == overall.get(m):
                    ax.scatter(xi, r["goal_rate"], s=70, facecolors="none", edgecolors="black")
            pick = best.get(m, {}).get(s)
            if pick is not None:
                ax.scatter(i, pick["validation_goal_rate"], s=90, marker="*", color="black")
        ax.set_xticks(range(len(methods)), methods, fontsize=8)
        ax.set_title(f"{s} ({sum(r['setting'] == s for r in d.candidates)} candidates)")
        ax.set_ylim(-0.03, 1.03)
    for ax in axes.flat[len(settings) :]:
        ax.axis("off")
    fig.suptitle(
        "Validation goal rate of every candidate (ring: the overall pick, star: the best "
        "candidate of the setting)"
    )
    fig.supylabel("goal rate on the validation seed")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


FIGURES = {
    "fig1_success.png": "Success rate per setting and agent class (the paper's Figure 3)",
    "fig2_return_steps.png": "Mean discounted return and mean steps to goal (Figure 4)",
    "fig3_action_quality.png": "Action quality in NS-ZV, RS-ZV, RS-RV (Figure 5)",
    "fig4_traces.png": "Traces from one initial state in NS-ZV-D and RS-ZV-D (Figure 6)",
    "fig5_training.png": "DQN training progress (Figure 2)",
    "fig6_start_cells.png": "Goal rate by start cell beside the exact ceiling",
    "fig7_candidates.png": "Validation goal rate of every candidate per method and setting",
    "fig8_exact_cells.png": "Exact goal probability by start cell beside the ceiling",
}

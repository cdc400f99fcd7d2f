"""`racelog report`: a study's figures and findings, every number from the SQL in queries/.

The report reads only recorded data: the study's final evaluation run (success,
returns, steps, action quality, start cells, traces) and its DQN runs (training
curves), each through a named query of ``queries/``. The one number not recorded
is the ceiling, the exact maximal goal probability of ``optimal``, which comes
from the exact oracle over the same initial states.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from racelog.errors import RacelogError
from racelog.physics import NOISE_PROB
from racelog.queries import format_table, run_query
from racelog.settings import DEFAULT_SPEED_BOUND, EVAL_SETTINGS, parse_setting
from racelog.study import Study
from racelog.track import GOAL, START, WALL, Track, load_map

ORDER = ("dqn", "dagger", "mlp", "lr", "lda", "expert", "optimal")
LEARNERS = ("dqn", "dagger", "mlp", "lr", "lda")
PASSIVE = ("mlp", "lr", "lda")
LABELS = {
    "dqn": "DQN (deep RL)",
    "dagger": "DAgger (active IL)",
    "mlp": "MLP (passive IL)",
    "lr": "LR (passive IL)",
    "lda": "LDA (passive IL)",
    "expert": "expert (A*, optimal)",
    "optimal": "optimal (max goal prob.)",
}
COLORS = {
    "dqn": "#1f77b4",
    "dagger": "#ff7f0e",
    "mlp": "#2ca02c",
    "lr": "#d62728",
    "lda": "#9467bd",
    "expert": "#000000",
    "optimal": "#7f7f7f",
}
QUALITY_SETTINGS = ("NS-ZV-D", "RS-ZV-D", "RS-RV-D")
TRACE_SETTINGS = ("NS-ZV-D", "RS-ZV-D")
HEATMAP_SETTING = "RS-ZV-N"


def query(name: str, root: Path, runs: list[str]) -> list[dict[str, Any]]:
    """A named query of queries/ as a list of rows (dicts)."""
    cols, rows = run_query(name, root, runs)
    return [dict(zip(cols, r, strict=True)) for r in rows]


@dataclass
class ReportData:
    """Everything the report shows, as taken from the queries."""

    study: dict[str, Any]
    success: list[dict] = field(default_factory=list)
    returns: list[dict] = field(default_factory=list)
    steps_to_goal: list[dict] = field(default_factory=list)
    action_quality: list[dict] = field(default_factory=list)
    start_cells: list[dict] = field(default_factory=list)
    traces: list[dict] = field(default_factory=list)
    training_curve: dict[str, list[dict]] = field(default_factory=dict)
    ceiling: list[dict] = field(default_factory=list)
    findings: list[dict] = field(default_factory=list)

    def agents(self) -> list[str]:
        have = {r["agent"] for r in self.success}
        return [a for a in ORDER if a in have] + sorted(have - set(ORDER))

    def settings(self) -> list[str]:
        have = {r["setting"] for r in self.success}
        return [s for s in EVAL_SETTINGS if s in have]

    def value(self, table: str, agent: str, setting: str, column: str) -> float:
        for row in getattr(self, table):
            if row["agent"] == agent and row["setting"] == setting:
                v = row[column]
                return float("nan") if v is None else float(v)
        return float("nan")


def collect(root: Path, study: Study) -> ReportData:
    """Run the queries over the study's runs."""
    m = study.manifest
    if m.get("status") != "finished" or not m.get("eval_run"):
        raise RacelogError(
            f"study {study.study_id} is {m.get('status')}, not finished: "
            f"finish it with: racelog study --resume {study.study_id} --root {root}"
        )
    run = [m["eval_run"]]
    data = ReportData(study=m)
    data.success = [r for r in query("success_rate", root, run) if r["phase"] == "eval"]
    data.returns = query("returns", root, run)
    data.steps_to_goal = query("steps_to_goal", root, run)
    data.action_quality = query("action_quality", root, run)
    data.start_cells = query("start_cells", root, run)
    data.traces = query("traces", root, run)
    for name, job in sorted(m["jobs"].items()):
        if name.startswith("dqn-") and job.get("run_id"):
            data.training_curve[name[4:]] = query("training_curve", root, [job["run_id"]])
    data.ceiling = ceiling(root, study, data)
    data.findings = findings(data)
    return data


def ceiling(root: Path, study: Study, data: ReportData) -> list[dict]:
    """Per setting: the exact goal probability of `optimal` over the evaluated starts, and
    the expert's mean steps; each agent's goal rate and steps beside them."""
    from racelog.evaluation import oracle_for
    from racelog.planning import UNREACHABLE

    track = load_map(study.config.map)
    oracle = oracle_for(track, DEFAULT_SPEED_BOUND, NOISE_PROB)
    _, rows = run_query(
        "SELECT setting, start_x, start_y, start_vx, start_vy FROM episodes "
        "WHERE phase = 'eval' AND agent = 'optimal' ORDER BY setting, episode",
        root,
        [study.manifest["eval_run"]],
    )
    out = []
    for setting in data.settings():
        starts = np.array([r[1:] for r in rows if r[0] == setting], dtype=np.int64)
        if len(starts) == 0:
            continue
        if parse_setting(setting).noisy:
            exact = float(oracle.goal_probability(starts).mean())
        else:
            exact = float((oracle.steps_to_goal(starts) < UNREACHABLE).mean())
        expert_steps = data.value("steps_to_goal", "expert", setting, "mean_steps")
        for agent in data.agents():
            goal = data.value("success", agent, setting, "goal_rate")
            steps = data.value("steps_to_goal", agent, setting, "mean_steps")
            out.append(
                {
                    "setting": setting,
                    "agent": agent,
                    "goal_rate": goal,
                    "optimal_goal_probability": round(exact, 4),
                    "share_of_ceiling": round(goal / exact, 4) if exact > 0 else None,
                    "mean_steps": steps,
                    "expert_mean_steps": expert_steps,
                }
            )
    return out


# --- findings ------------------------------------------------------------------------


def _verdict(ok: int, total: int, close: int = 0) -> str:
    """confirmed / partly confirmed (ok of total) / not confirmed; ``close`` counts the
    settings that go against the claim by less than the 95% intervals can tell apart."""
    if total == 0:
        return "not testable (agents missing)"
    if ok == total:
        return "confirmed"
    if not close:
        note = ""
    elif close == total - ok:
        note = "; the rest within the 95% intervals"
    else:
        note = f"; {close} more within the 95% intervals"
    return f"partly confirmed ({ok} of {total}{note})" if ok else f"not confirmed{note}"


def _overlap(d: ReportData, a: str, b: str, s: str, rate: str) -> bool:
    """Do the 95% Wilson intervals of two agents' rates in one setting overlap?"""
    lo, hi = rate.replace("_rate", "_lo"), rate.replace("_rate", "_hi")
    a_lo, a_hi = d.value("success", a, s, lo), d.value("success", a, s, hi)
    b_lo, b_hi = d.value("success", b, s, lo), d.value("success", b, s, hi)
    return a_lo <= b_hi and b_lo <= a_hi


def _leads(
    d: ReportData,
    agent: str,
    rivals: list[str],
    rate: str,
    claim: str,
    higher: bool = True,
    strict: bool = False,
) -> dict:
    """A claim that `agent` has the highest (or lowest) rate of `rivals` in every setting."""
    settings = d.settings()
    ok, close, evidence = 0, 0, []
    for s in settings:
        mine = d.value("success", agent, s, rate)
        vals = {a: d.value("success", a, s, rate) for a in rivals}
        best = (max if higher else min)(vals, key=vals.get)
        if higher:
            wins = mine > vals[best] if strict else mine >= vals[best]
        else:
            wins = mine < vals[best] if strict else mine <= vals[best]
        near = not wins and _overlap(d, agent, best, s, rate)
        ok, close = ok + wins, close + near
        evidence.append(
            f"{s}: {agent} {mine:.4f} vs {best} {vals[best]:.4f}"
            + (" (within the 95% intervals)" if near else "")
        )
    return {
        "claim": claim,
        "evidence": "; ".join(evidence),
        "verdict": _verdict(ok, len(settings), close),
    }


def findings(d: ReportData) -> list[dict]:
    """The paper's findings (section 5), tested on this study's numbers."""
    out = []
    agents, settings = set(d.agents()), d.settings()
    others = [a for a in LEARNERS if a in agents and a != "dqn"]
    if "dqn" in agents and others:
        out.append(
            _leads(
                d,
                "dqn",
                others,
                "goal_rate",
                "DQN reaches the goal most often of the learned agents in every setting",
            )
        )
    if {"dqn", "dagger"} <= agents and "NS-ZV-N" in settings:
        g = d.value("success", "dqn", "NS-ZV-N", "goal_rate")
        h = d.value("success", "dagger", "NS-ZV-N", "goal_rate")
        ratio = g / h if h > 0 else math.inf
        out.append(
            {
                "claim": "DQN reaches the goal more than 1.5 times as often as DAgger in NS-ZV-N",
                "evidence": f"DQN {g:.4f}, DAgger {h:.4f}: ratio {ratio:.2f}",
                "verdict": _verdict(int(g > 0 and ratio > 1.5), 1),
            }
        )
    passive = [a for a in PASSIVE if a in agents]
    if "dagger" in agents and passive:
        out.append(
            _leads(
                d,
                "dagger",
                passive,
                "goal_rate",
                "DAgger reaches the goal more often than passive imitation (LR, LDA, MLP)",
                strict=True,
            )
        )
    q_settings = [s for s in QUALITY_SETTINGS if s in settings]
    rivals = [a for a in ("dagger", "dqn") if a in agents]
    if "mlp" in agents and rivals and q_settings:
        opt = {
            (a, s): d.value("action_quality", a, s, "optimal")
            for a in ["mlp", *rivals]
            for s in q_settings
        }
        wins = [s for s in q_settings if all(opt["mlp", s] > opt[a, s] for a in rivals)]
        out.append(
            {
                "claim": "passive MLP imitation picks optimal actions more often than DAgger "
                "and DQN",
                "evidence": "; ".join(
                    f"{s}: MLP {opt['mlp', s]:.4f} vs "
                    + ", ".join(f"{a} {opt[a, s]:.4f}" for a in rivals)
                    for s in q_settings
                ),
                "verdict": _verdict(len(wins), len(q_settings)),
            }
        )
    if {"dqn", "expert"} <= agents:
        pairs = [
            (
                s,
                d.value("steps_to_goal", "dqn", s, "mean_steps"),
                d.value("steps_to_goal", "expert", s, "mean_steps"),
            )
            for s in settings
        ]
        pairs = [p for p in pairs if not (math.isnan(p[1]) or math.isnan(p[2]))]
        more = [p for p in pairs if p[1] > p[2]]
        out.append(
            {
                "claim": "DQN takes more steps to the goal than the optimal expert",
                "evidence": "; ".join(f"{s}: DQN {a:.2f} vs expert {b:.2f}" for s, a, b in pairs)
                or "DQN reached the goal in no setting",
                "verdict": _verdict(len(more), len(pairs)),
            }
        )
    if "dqn" in agents and others:
        out.append(
            _leads(
                d,
                "dqn",
                others,
                "crash_rate",
                "DQN crashes least often of the learned agents (RL drives more safely)",
                higher=False,
            )
        )
    return out


# --- figures -------------------------------------------------------------------------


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
    axes.flat[0].legend(loc="lower right", fontsize=8)
    fig.suptitle("Success rate per setting (goal / crash / timeout)")
    fig.supxlabel("fraction of evaluation episodes")
    fig.tight_layout()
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
    modes = [m for m in ("RS-N", "NS-D", "RS-D", "NS-N") if m in d.training_curve]
    fig, axes = plt.subplots(2, 2, figsize=(13, 8), squeeze=False)
    for ax, mode in zip(axes.flat, modes, strict=False):
        rows = d.training_curve[mode]
        ep = np.array([r["episode"] for r in rows])
        ax.plot(
            ep,
            [r["mean_reward_100"] for r in rows],
            color=COLORS["dqn"],
            lw=1,
            label="mean reward, last 100 episodes",
        )
        ax2 = ax.twinx()
        ax2.plot(
            ep,
            [r["goal_rate_100"] for r in rows],
            color="#2ca02c",
            lw=0.8,
            alpha=0.7,
            label="goal rate, last 100 episodes",
        )
        ax2.set_ylim(0, 1)
        ax.set_title(
            f"DQN training mode {mode}"
            + (" (the paper's Figure 2)" if mode in ("RS-N", "NS-D") else "")
        )
        ax.set_xlabel("training episode")
        ax.set_ylabel("reward (+100 goal, -50 crash)")
        ax2.set_ylabel("goal rate")
        ax.set_ylim(-55, 105)
        if mode == modes[0]:
            ax.legend(
                *[
                    sum(z, [])
                    for z in zip(
                        ax.get_legend_handles_labels(), ax2.get_legend_handles_labels(), strict=True
                    )
                ],
                fontsize=8,
                loc="lower right",
            )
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
    from racelog.evaluation import oracle_for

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


# --- the report ----------------------------------------------------------------------

FIGURES = {
    "fig1_success.png": "Success rate per setting and agent class (the paper's Figure 3)",
    "fig2_return_steps.png": "Mean discounted return and mean steps to goal (Figure 4)",
    "fig3_action_quality.png": "Action quality in NS-ZV, RS-ZV, RS-RV (Figure 5)",
    "fig4_traces.png": "Traces from one initial state in NS-ZV-D and RS-ZV-D (Figure 6)",
    "fig5_training.png": "DQN training progress (Figure 2)",
    "fig6_start_cells.png": "Goal rate by start cell beside the exact ceiling",
}


def write_report(root: str | os.PathLike, study_id: str, out: str | os.PathLike) -> Path:
    """report.md, report.json and the PNG figures of a finished study into out/."""
    root, out = Path(root), Path(out)
    study = Study.load(root, study_id)
    data = collect(root, study)
    track = load_map(study.config.map)
    out.mkdir(parents=True, exist_ok=True)
    fig_success(data, out / "fig1_success.png")
    fig_return_steps(data, out / "fig2_return_steps.png")
    fig_action_quality(data, out / "fig3_action_quality.png")
    fig_traces(data, track, out / "fig4_traces.png")
    fig_training(data, out / "fig5_training.png")
    fig_start_cells(data, track, out / "fig6_start_cells.png")
    numbers = {
        k: v for k, v in vars(data).items() if k not in ("start_cells", "traces", "training_curve")
    }
    (out / "report.json").write_text(json.dumps(numbers, indent=1, default=str))
    (out / "report.md").write_text(markdown(data, root))
    return out / "report.md"


def _table(rows: list[dict], columns: list[str]) -> str:
    """A GitHub markdown table."""

    def cell(v):
        if isinstance(v, float):
            return "" if math.isnan(v) else f"{v:.4f}".rstrip("0").rstrip(".") if v != 0 else "0"
        return "" if v is None else str(v)

    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(cell(r.get(c)) for c in columns) + " |" for r in rows]
    return "\n".join(lines)


def _sorted(d: ReportData, rows: list[dict]) -> list[dict]:
    order = {a: i for i, a in enumerate(d.agents())}
    sorder = {s: i for i, s in enumerate(EVAL_SETTINGS)}
    return sorted(rows, key=lambda r: (sorder.get(r["setting"], 99), order.get(r["agent"], 99)))


def markdown(d: ReportData, root: Path) -> str:
    m = d.study
    b = m["config"]["budgets"]
    lines = [
        f"# racelog study report: {m['study_id']}",
        "",
        f"Map **{m['config']['map']}**, scale **{m['config']['scale']}**, seed {m['seed']}: "
        f"DQN {b['dqn_episodes']:,} training episodes per mode, data sets of "
        f"{b['dataset_size']:,} rows, MLP {b['epochs']} epochs, DAgger {b['dagger_iterations']} "
        f"iterations x {b['dagger_states']:,} states, validation {b['val_episodes']:,} and "
        f"evaluation {b['eval_episodes']:,} episodes per setting (1000-step limit, shared "
        "initial states and common noise for all agents).",
        f"Started {m['started_at']}, finished {m['finished_at']}; racelog "
        f"{m['versions'].get('racelog')}, git {str(m['versions'].get('git_commit'))[:10]}, "
        f"torch {m['versions'].get('torch')}. Recordings root: `{root}`; evaluation run "
        f"`{m['eval_run']}`, validation run `{m['validation_run']}`.",
        "",
        "Every number below comes from the SQL in `queries/` over the recorded runs "
        "(`racelog query NAME --root ROOT --run RUN`), except the ceiling, which is the exact "
        "oracle's maximal goal probability.",
        "",
        "## Agents (one per method, picked on the validation seed)",
        "",
        _table(
            [
                {
                    "method": k,
                    "picked": p["candidate"],
                    "agent": p["agent"],
                    "validation mean goal rate": p["validation_goal_rate"],
                    "candidates": len(p["candidates"]),
                }
                for k, p in m["picks"].items()
            ],
            ["method", "picked", "agent", "validation mean goal rate", "candidates"],
        ),
        "",
        "## Findings of the paper, tested",
        "",
    ]
    for f in d.findings:
        lines.append(f"- **{f['claim']}**: {f['verdict']}. {f['evidence']}.")
    cols = [
        "setting",
        "agent",
        "n",
        "goal_rate",
        "goal_lo",
        "goal_hi",
        "crash_rate",
        "timeout_rate",
    ]
    lines += [
        "",
        "## 1. Success rate",
        "",
        f"![{FIGURES['fig1_success.png']}](fig1_success.png)",
        "",
        "Query `success_rate` (95% Wilson intervals):",
        "",
        _table(_sorted(d, d.success), cols),
        "",
        "## 2. Return and steps to goal",
        "",
        f"![{FIGURES['fig2_return_steps.png']}](fig2_return_steps.png)",
        "",
        "Queries `returns` and `steps_to_goal`:",
        "",
        _table(
            _sorted(d, _merge(d.returns, d.steps_to_goal)),
            [
                "setting",
                "agent",
                "n",
                "mean_discounted_return",
                "stderr",
                "n_goal",
                "mean_steps",
                "min_steps",
                "max_steps",
            ],
        ),
        "",
        "## 3. Action quality",
        "",
        f"![{FIGURES['fig3_action_quality.png']}](fig3_action_quality.png)",
        "",
        "Query `action_quality` (every decision of the deterministic settings, classed by the "
        "exact oracle):",
        "",
        _table(
            _sorted(d, d.action_quality), ["setting", "agent", "n", "optimal", "secure", "fatal"]
        ),
        "",
        "## 4. Traces",
        "",
        f"![{FIGURES['fig4_traces.png']}](fig4_traces.png)",
        "",
        "Query `traces`: per deterministic setting, the first evaluation episode whose optimal "
        "race is longer than 3 in 4 of the expert's; every agent starts it in the same state. "
        "The same overlay opens in rerun with "
        "`racelog replay RUN --compare ...`.",
        "",
        "## 5. DQN training",
        "",
        f"![{FIGURES['fig5_training.png']}](fig5_training.png)",
        "",
        "Query `training_curve` over the four DQN runs (mean over the last 100 training episodes).",
        "",
        "## 6. Where agents lose: goal rate by start cell",
        "",
        f"![{FIGURES['fig6_start_cells.png']}](fig6_start_cells.png)",
        "",
        f"Query `start_cells` ({HEATMAP_SETTING}); the first panel is the exact maximal goal "
        "probability from each cell (zero velocity) under noise 0.1.",
        "",
        "## 7. Against the ceiling",
        "",
        "Goal rate beside the exact maximal goal probability over the same initial states "
        "(`optimal`'s expected rate), and mean steps to goal beside the expert's:",
        "",
        _table(
            _sorted(d, d.ceiling),
            [
                "setting",
                "agent",
                "goal_rate",
                "optimal_goal_probability",
                "share_of_ceiling",
                "mean_steps",
                "expert_mean_steps",
            ],
        ),
        "",
        "## Runs",
        "",
        _table(
            [
                {
                    "job": k,
                    "run": j.get("run_id") or j.get("output"),
                    "status": j.get("status"),
                    "seconds": j.get("seconds"),
                }
                for k, j in m["jobs"].items()
            ],
            ["job", "run", "status", "seconds"],
        ),
        "",
    ]
    return "\n".join(lines)


def _merge(a: list[dict], b: list[dict]) -> list[dict]:
    """Rows of a with the columns of b's row of the same agent and setting."""
    by = {(r["agent"], r["setting"]): r for r in b}
    return [
        r | {k: v for k, v in by.get((r["agent"], r["setting"]), {}).items() if k not in r}
        for r in a
    ]


def print_summary(path: Path) -> None:
    data = json.loads((path.parent / "report.json").read_text())
    rows = [(f["verdict"], f["claim"]) for f in data["findings"]]
    print(format_table(["verdict", "finding"], rows))

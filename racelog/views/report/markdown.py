"""report.md: the study's tables, figures and findings as GitHub markdown."""

from __future__ import annotations

import math
from pathlib import Path

from racelog.model.settings import EVAL_SETTINGS
from racelog.views.exact_map import HEATMAP_SETTING
from racelog.views.report.data import ReportData
from racelog.views.report.figures import FIGURES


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


def per_setting_section(d: ReportData) -> list[str]:
    """The paper's selection: each method's best candidate per setting, its validation and
    test goal rates beside the overall pick's, and the spread of the candidates."""
    picks = d.study.get("picks_per_setting")
    if not picks or d.per_setting is None:
        return []
    rows = []
    for method, by_setting in picks.items():
        for s in EVAL_SETTINGS:
            p = by_setting.get(s)
            if p is None:
                continue
            rows.append(
                {
                    "method": method,
                    "setting": s,
                    "best candidate": p["candidate"],
                    "of": sum(r["method"] == method and r["setting"] == s for r in d.candidates),
                    "validation": p["validation_goal_rate"],
                    "goal rate": d.per_setting.value("success", method, s, "goal_rate"),
                    "overall pick's goal rate": d.value("success", method, s, "goal_rate"),
                }
            )
    return [
        "## The paper's selection: the best candidate per method and setting",
        "",
        "Candidates: every MLP epoch and DAgger iteration of each data set, each linear "
        "agent, DQN's best and final of each mode, scored on the validation seed; each "
        f"pick evaluated on the study's seed (run `{d.study.get('eval_paper_run')}`).",
        "",
        _table(
            rows,
            [
                "method",
                "setting",
                "best candidate",
                "of",
                "validation",
                "goal rate",
                "overall pick's goal rate",
            ],
        ),
        "",
        f"![{FIGURES['fig7_candidates.png']}](fig7_candidates.png)",
        "",
    ]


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
        *SMOKE_NOTE * d.smoke,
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
        *per_setting_section(d),
        "## Findings of the paper, tested",
        "",
        "Each claim under both selections: *overall* (one agent per method) and *per "
        "setting* (each method's best candidate in each setting, as the paper presents "
        "its agents). A claim is judged on the agents' exact figures (table `exact`: "
        "goal and crash probabilities, expected total reward, mean steps to the goal, "
        "action-class shares) in every setting where each agent it compares has them, "
        "and on the sampled rates with their 95% intervals elsewhere; each verdict says "
        "which, and where the sampled rates alone would say otherwise, it says what.",
        "",
    ]
    for f in d.findings:
        sel = f" ({f['selection']} pick)" if f.get("selection") else ""
        other = f.get("sampled_verdict", f["verdict"])
        aside = "" if other == f["verdict"] else f" On sampled rates alone: {other}."
        lines.append(
            f"- **{f['claim']}**{sel}: {f['verdict']} (judged on {f['basis']} figures). "
            f"{f['evidence']}.{aside}"
        )
    if d.paired:
        lines += ["", *paired_section(d.paired)]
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
        "Query `training_curve` over the DQN runs (mean over the last 100 training episodes "
        "started as the mode starts); in the NS panels the runs with exploring starts "
        "(`explore_starts`) beside the paper's.",
        "",
        *_best_ranks_section(d),
        "## 6. Where agents lose: goal rate by start cell",
        "",
        f"![{FIGURES['fig6_start_cells.png']}](fig6_start_cells.png)",
        "",
        f"Query `start_cells` ({HEATMAP_SETTING}); the first panel is the exact maximal goal "
        "probability from each cell (zero velocity) under noise 0.1.",
        "",
        *_exact_cells_section(d),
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
                    "run": j.get("run_id") or _under(j.get("output"), root),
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


SMOKE_NOTE = [
    "> **Smoke scale.** These budgets test that the pipeline runs; the numbers and the "
    "verdicts below say nothing about the methods.",
    "",
]


def _p(p: float) -> str:
    """A p-value for a table (one below the smallest float shows as such, not as 0)."""
    return "< 1e-300" if p < 1e-300 else f"{p:.2g}"


def paired_section(rows: list[dict]) -> list[str]:
    """The paired comparisons: per pair and setting, the episodes only one agent finished."""
    table = [
        {
            "a vs b": f"{r['a']} vs {r['b']}",
            "setting": r["setting"],
            "n": r["n"],
            "goal rate a": r["goal_rate_a"],
            "goal rate b": r["goal_rate_b"],
            "only a": r["only_a"],
            "only b": r["only_b"],
            "p (McNemar)": _p(r["p_value"]),
        }
        for r in rows
    ]
    return [
        "### Paired comparisons (common random numbers)",
        "",
        "Both agents of a row meet the same initial state and noise in each episode; McNemar's "
        "exact test asks whether the episodes only one of them brings to the goal split evenly "
        "(query `_paired_goals`).",
        "",
        _table(table, list(table[0])),
    ]


def _merge(a: list[dict], b: list[dict]) -> list[dict]:
    """Rows of a with the columns of b's row of the same agent and setting."""
    by = {(r["agent"], r["setting"]): r for r in b}
    return [
        r | {k: v for k, v in by.get((r["agent"], r["setting"]), {}).items() if k not in r}
        for r in a
    ]


def _under(path: str | None, root: Path) -> str | None:
    """A job's output file named relative to the recordings root where it lies under it."""
    if path is None:
        return None
    try:
        return str(Path(path).resolve().relative_to(Path(root).resolve()))
    except ValueError:
        return path


def _exact_cells_section(d) -> list[str]:
    """The exact heat maps, where the evaluation recorded exact figures."""
    if not d.exact_cells:
        return []
    return [
        f"![{FIGURES['fig8_exact_cells.png']}](fig8_exact_cells.png)",
        "",
        "Query `exact_start_cells`: each agent's exact goal probability from every cell "
        "(no sampling noise) and its difference from the ceiling.",
        "",
    ]


def _best_ranks_section(d) -> list[str]:
    """DQN's `best` among its checkpoints, by their exact goal probabilities."""
    if not d.best_ranks:
        return []
    return [
        "`best` (picked by the sampled goal rate of a window of training episodes) among "
        "the run's checkpoints (the online network every `checkpoint_every` episodes), "
        "by exact goal probability: its rank (1: no checkpoint is higher) and the gap to "
        "the exactly best checkpoint (negative: `best` is above them all).",
        "",
        _table(
            d.best_ranks,
            [
                "job",
                "setting",
                "best_p_goal",
                "checkpoints",
                "best_rank",
                "top_episode",
                "top_p_goal",
                "gap",
            ],
        ),  # fmt: skip
        "",
    ]

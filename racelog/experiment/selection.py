"""How a study picks its agents, both ways on the validation seed.

``overall``: one agent per method, the candidate with the highest mean goal rate
over the validation settings (racelog's pick). ``per setting``: for each method and
setting the candidate with the highest goal rate in that setting (the paper: "for
each learning method we present the best-performing parameter combination of all
those that we tested"). The candidates of the per-setting pick are every agent the
paper counts: each MLP epoch and DAgger iteration of every data set (scored by the
run's own snapshot selection, on the same validation seed, starts and episodes as the
study's validation run), each linear agent and DQN's best and final of each mode
(scored by the study's validation run).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from racelog.store.queries import query_rows
from racelog.store.runs import read_manifest
from racelog.store.studies import per_setting_label

__all__ = [
    "candidate_scores",
    "method_of",
    "overall_picks",
    "per_setting_label",
    "per_setting_picks",
]


def method_of(label: str) -> str:
    """The method of a candidate label (mlp.RS-RV.epoch-07 -> mlp)."""
    return label.split(".", 1)[0]


def overall_picks(
    root: str | os.PathLike, validation_run: str, methods: tuple[str, ...]
) -> dict[str, dict[str, Any]]:
    """Per method, the candidate with the highest mean goal rate over the validation settings."""
    rows = query_rows("_candidate_scores", root, [validation_run])
    scores = {r["agent"]: float(r["mean_goal_rate"]) for r in rows}
    picks = {}
    for method in methods:
        mine = {a: r for a, r in scores.items() if method_of(a) == method}
        if mine:
            best = max(mine, key=lambda a: (mine[a], a))
            picks[method] = {
                "candidate": best,
                "validation_goal_rate": mine[best],
                "candidates": dict(sorted(mine.items())),
            }
    return picks


def candidate_scores(
    root: str | os.PathLike, validation_run: str, cands: dict[str, str], snapshot_runs: dict
) -> list[dict[str, Any]]:
    """Every candidate's validation goal rate per setting: rows of method, candidate (its
    label), agent (its spec), setting, goal_rate. ``cands``: label -> spec of the agents
    in the validation run; ``snapshot_runs``: label prefix (mlp.RS-RV) -> run id of the
    runs whose every snapshot is a candidate."""
    out = [
        {
            "method": method_of(r["agent"]),
            "candidate": r["agent"],
            "agent": cands.get(r["agent"], r["agent"]),
            "setting": r["setting"],
            "goal_rate": float(r["goal_rate"]),
        }
        for r in query_rows("_candidate_setting_scores", root, [validation_run])
        if r["agent"] in cands and r["agent"] not in snapshot_runs  # a run's best: a snapshot
    ]
    for prefix, run_id in snapshot_runs.items():
        manifest = read_manifest(Path(root) / run_id / "run.json")
        rates = (manifest.get("selection") or {}).get("validation_goal_rates") or {}
        for snap, per_setting in sorted(rates.items()):
            for setting, rate in per_setting.items():
                out.append(
                    {
                        "method": method_of(prefix),
                        "candidate": f"{prefix}.{snap}",
                        "agent": f"{run_id}:{snap}",
                        "setting": setting,
                        "goal_rate": float(rate),
                    }
                )
    return out


def per_setting_picks(scores: list[dict[str, Any]]) -> dict[str, dict[str, dict[str, Any]]]:
    """method -> setting -> the candidate with the highest validation goal rate there
    (ties: the later label), with its spec, its rate and the number of candidates."""
    groups: dict[tuple[str, str], list[dict]] = {}
    for row in scores:
        groups.setdefault((row["method"], row["setting"]), []).append(row)
    picks: dict[str, dict[str, dict[str, Any]]] = {}
    for (method, setting), rows in sorted(groups.items()):
        best = max(rows, key=lambda r: (r["goal_rate"], r["candidate"]))
        picks.setdefault(method, {})[setting] = {
            "candidate": best["candidate"],
            "agent": best["agent"],
            "validation_goal_rate": best["goal_rate"],
            "candidates": len(rows),
        }
    return picks

"""The report over several studies of one design, one per seed: each agent's goal rate as a
mean with its 95% t-interval across seeds, every finding's verdict per seed and overall,
and paired comparisons pooled over the seeds."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from racelog.errors import RacelogError
from racelog.model.settings import EVAL_SETTINGS
from racelog.views.report.data import ORDER, ReportData, query
from racelog.views.report.markdown import SMOKE_NOTE, _p, _table
from racelog.views.report.paired import mcnemar

SIGNIFICANT = 0.05


@dataclass
class SeedsData:
    """The numbers of a multi-seed report."""

    studies: list[str]
    seeds: list[int]
    per_seed: list[ReportData]
    summary: list[dict] = field(default_factory=list)
    summary_per_setting: list[dict] = field(default_factory=list)  # the paper's selection
    findings: list[dict] = field(default_factory=list)
    paired: list[dict] = field(default_factory=list)

    @property
    def smoke(self) -> bool:
        return any(d.smoke for d in self.per_seed)


def collect_seeds(root: Path, per_seed: list[ReportData]) -> SeedsData:
    """Combine the reports of the studies (one per seed)."""
    designs = {
        json.dumps({k: v for k, v in d.study["config"].items() if k != "seed"}, sort_keys=True)
        for d in per_seed
    }
    if len(designs) > 1:
        raise RacelogError(
            "a multi-seed report needs studies that differ only in their seed: "
            + ", ".join(d.study["study_id"] for d in per_seed)
        )
    seeds = [int(d.study["seed"]) for d in per_seed]
    if len(set(seeds)) != len(seeds):
        raise RacelogError(f"two of the studies share a seed ({seeds})")
    data = SeedsData([d.study["study_id"] for d in per_seed], seeds, per_seed)
    data.summary = query("_seeds_success", root, [d.study["eval_run"] for d in per_seed])
    paper_runs = [d.study["eval_paper_run"] for d in per_seed if d.study.get("eval_paper_run")]
    if len(paper_runs) == len(per_seed):
        data.summary_per_setting = query("_seeds_success", root, paper_runs)
    data.findings = _findings(per_seed)
    data.paired = _pooled(per_seed)
    return data


def _findings(per_seed: list[ReportData]) -> list[dict]:
    """Each claim's verdict in every seed, and in how many it is confirmed."""
    claims: dict[tuple[str, str], list[dict]] = {}
    for d in per_seed:
        for f in d.findings:
            claims.setdefault((f["claim"], f.get("selection", "")), []).append(f)
    n = len(per_seed)
    out = []
    for (claim, sel), found in claims.items():
        verdicts = [f["verdict"] for f in found]
        sampled = [f.get("sampled_verdict", f["verdict"]) for f in found]
        bases = sorted({f.get("basis", "sampled") for f in found})
        confirmed = sum(v == "confirmed" for v in verdicts)
        testable = "" if len(verdicts) == n else f" (testable in {len(verdicts)})"
        out.append(
            {
                "claim": claim,
                "selection": sel,
                "verdicts": verdicts,
                "overall": f"confirmed in {confirmed} of {n} seeds{testable}",
                "confirmed": confirmed,
                "basis": bases[0] if len(bases) == 1 else "by seed: " + "; ".join(bases),
                "sampled_verdicts": sampled,
                "sampled_confirmed": sum(v == "confirmed" for v in sampled),
            }
        )
    return out


def _pooled(per_seed: list[ReportData]) -> list[dict]:
    """Per pair and setting: discordant episodes summed over the seeds (independent
    episodes), McNemar on the sums, and the seeds where one agent is significantly ahead."""
    groups: dict[tuple, list[dict]] = {}
    for d in per_seed:
        for r in d.paired:
            groups.setdefault((r["a"], r["b"], r["setting"]), []).append(r)
    out = []
    for (a, b, setting), rows in groups.items():
        only_a = sum(int(r["only_a"]) for r in rows)
        only_b = sum(int(r["only_b"]) for r in rows)
        out.append(
            {
                "a": a,
                "b": b,
                "setting": setting,
                "seeds": len(rows),
                "only_a": only_a,
                "only_b": only_b,
                "p_value": mcnemar(only_a, only_b),
                "a_ahead": sum(
                    r["p_value"] < SIGNIFICANT and r["only_a"] > r["only_b"] for r in rows
                ),
                "b_ahead": sum(
                    r["p_value"] < SIGNIFICANT and r["only_b"] > r["only_a"] for r in rows
                ),
            }
        )
    return out


def _count(verdict: str) -> str:
    """A verdict without its note on the 95% intervals (exact figures have none)."""
    return verdict.split(";")[0].removesuffix(")") + (")" if "(" in verdict else "")


def _changed(d: SeedsData) -> str:
    """The claims and seeds whose verdict the exact figures changed (beyond the note on
    the intervals that only sampled rates carry), in one sentence."""
    changed = []
    for f in d.findings:
        pairs = zip(d.seeds, f["verdicts"], f["sampled_verdicts"], strict=False)
        seeds = [str(s) for s, a, b in pairs if _count(a) != _count(b)]
        if seeds:
            changed.append(f"{f['claim']} ({f['selection']}: seed {', '.join(seeds)})")
    if not changed:
        return "No verdict differs between the two beyond the sampled rates' note on intervals."
    return (
        "Verdicts that differ between the two (beyond the sampled rates' note on their "
        "intervals): " + "; ".join(changed) + "."
    )


def _order(rows: list[dict]) -> list[dict]:
    agent = {a: i for i, a in enumerate(ORDER)}
    setting = {s: i for i, s in enumerate(EVAL_SETTINGS)}
    return sorted(rows, key=lambda r: (setting.get(r["setting"], 99), agent.get(r["agent"], 99)))


def markdown_seeds(d: SeedsData, root: Path) -> str:
    """report.md of a multi-seed report."""
    first = d.per_seed[0].study
    b = first["config"]["budgets"]
    lines = [
        f"# racelog multi-seed report: {len(d.seeds)} studies",
        "",
        f"Map **{first['config']['map']}**, scale **{first['config']['scale']}**, seeds "
        f"{', '.join(map(str, d.seeds))} (studies {', '.join(f'`{s}`' for s in d.studies)}): "
        f"DQN {b['dqn_episodes']:,} episodes per mode, data sets of {b['dataset_size']:,} rows, "
        f"evaluation {b['eval_episodes']:,} episodes per setting. Recordings root `{root}`; "
        "`racelog report STUDY` gives each study's own report.",
        "",
        *SMOKE_NOTE * d.smoke,
        "## Findings of the paper, per seed",
        "",
        _table(
            [
                {
                    "finding": f["claim"],
                    "pick": f["selection"],
                    **{f"seed {s}": v for s, v in zip(d.seeds, f["verdicts"], strict=False)},
                    "overall": f["overall"],
                    "judged on": f["basis"],
                    "on sampled rates alone": f"confirmed in {f['sampled_confirmed']} of "
                    f"{len(d.seeds)} seeds",
                }
                for f in d.findings
            ],
            [
                "finding",
                "pick",
                *[f"seed {s}" for s in d.seeds],
                "overall",
                "judged on",
                "on sampled rates alone",
            ],  # fmt: skip
        ),
        "",
        "A claim is judged on the agents' exact figures (table `exact`) wherever each agent "
        "it compares has them, else on sampled rates with their 95% intervals; the last "
        "column gives the verdicts on the sampled rates alone, as sampling noise would have "
        "them. " + _changed(d),
        "",
        "## Goal rate across seeds",
        "",
        "Query `_seeds_success` over the studies' final evaluations: the mean of the seeds' "
        "goal rates and its 95% t-interval (the picked agent of each method may differ by seed).",
        "",
        _table(
            _order(d.summary),
            [
                "setting",
                "agent",
                "seeds",
                "goal_mean",
                "goal_lo",
                "goal_hi",
                "goal_worst",
                "goal_best",
                "crash_mean",
            ],
        ),
        "",
        *_per_setting_summary(d),
        "## Paired comparisons, pooled over the seeds",
        "",
        "In each seed both agents of a row meet the same initial states and noise; the "
        "episodes only one of them brings to the goal are summed over the seeds and tested "
        f"with McNemar's exact test; 'ahead' counts the seeds where p < {SIGNIFICANT} on "
        "that seed's episodes alone.",
        "",
        _table(
            [
                {
                    "a vs b": f"{r['a']} vs {r['b']}",
                    "setting": r["setting"],
                    "only a": r["only_a"],
                    "only b": r["only_b"],
                    "p (McNemar)": _p(r["p_value"]),
                    "seeds a ahead": f"{r['a_ahead']} of {r['seeds']}",
                    "seeds b ahead": f"{r['b_ahead']} of {r['seeds']}",
                }
                for r in d.paired
            ],
            [
                "a vs b",
                "setting",
                "only a",
                "only b",
                "p (McNemar)",
                "seeds a ahead",
                "seeds b ahead",
            ],
        ),
        "",
    ]
    return "\n".join(lines)


def _per_setting_summary(d: SeedsData) -> list[str]:
    if not d.summary_per_setting:
        return []
    rows = [r | {"goal_seeds": ", ".join(map(str, r["goal_seeds"]))} for r in d.summary_per_setting]
    return [
        "## Goal rate across seeds under the paper's selection",
        "",
        "Query `_seeds_success` over the studies' `eval-paper` runs: in each "
        "setting each method's best candidate for that setting (picked on the validation "
        "seed), its goal rate on the study's seed; goal_seeds lists the seeds in order.",
        "",
        _table(
            _order(rows),
            ["setting", "agent", "seeds", "goal_mean", "goal_lo", "goal_hi", "goal_seeds"],
        ),
        "",
    ]


def figure_seeds(d: SeedsData, path: Path) -> None:
    """Goal rate per setting and agent: the mean over seeds, its interval, each seed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from racelog.views.report.data import COLORS, LABELS

    settings = [s for s in EVAL_SETTINGS if any(r["setting"] == s for r in d.summary)]
    agents = [a for a in ORDER if any(r["agent"] == a for r in d.summary)]
    width = 0.8 / max(len(agents), 1)
    fig, ax = plt.subplots(figsize=(11, 4.5))
    for i, agent in enumerate(agents):
        rows = {r["setting"]: r for r in d.summary if r["agent"] == agent}
        x = np.arange(len(settings)) + (i - (len(agents) - 1) / 2) * width

        def column(name, rows=rows):  # NaN where a setting is missing or undefined
            return np.array(
                [np.nan if rows.get(s, {}).get(name) is None else rows[s][name] for s in settings]
            )

        mean, lo, hi = column("goal_mean"), column("goal_lo"), column("goal_hi")
        lo, hi = np.where(np.isnan(lo), mean, lo), np.where(np.isnan(hi), mean, hi)
        ax.bar(x, mean, width, color=COLORS.get(agent, "#888"), label=LABELS.get(agent, agent))
        ax.errorbar(x, mean, yerr=[mean - lo, hi - mean], fmt="none", ecolor="black", capsize=2)
    ax.set_xticks(np.arange(len(settings)), settings)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("goal rate (mean over seeds, 95% t-interval)")
    ax.set_title(f"Goal rate over {len(d.seeds)} seeds")
    ax.legend(fontsize=8, ncol=4, loc="upper center", bbox_to_anchor=(0.5, -0.08))
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)

"""`racelog report`: a study's figures and findings, every number from the SQL in queries/.

The report reads only recorded data: the study's final evaluation run (success,
returns, steps, action quality, start cells, traces) and its DQN runs (training
curves), each through a named query of ``queries/`` (``data``); the one number not
recorded is the ceiling, the exact maximal goal probability of ``optimal``, from
the exact oracle over the same initial states. ``findings`` tests the paper's
claims on them, ``figures`` draws them, ``markdown`` writes report.md.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from racelog.model.track import load_map
from racelog.store.studies import Study, study_dir
from racelog.views.report import figures
from racelog.views.report.data import LEARNERS, ReportData, collect
from racelog.views.report.findings import findings
from racelog.views.report.markdown import markdown
from racelog.views.report.seeds import SeedsData, collect_seeds, figure_seeds, markdown_seeds

__all__ = ["LEARNERS", "ReportData", "SeedsData", "build", "study_ids", "write_report"]


def build(root: str | os.PathLike, study_id: str) -> ReportData:
    """The numbers and findings of a finished study."""
    root = Path(root)
    data = collect(root, Study.load(root, study_id))
    data.findings = judged(data, "overall")
    if data.per_setting is not None:
        data.findings += judged(data.per_setting, "per setting")
    return data


def judged(data: ReportData, selection: str) -> list[dict]:
    """The findings on exact figures where the chains were solved, each with its verdict
    on sampled rates alone beside it (what sampling noise would have said)."""
    sampled = findings(data.sampled_view())
    return [
        f | {"selection": selection, "sampled_verdict": s["verdict"]}
        for f, s in zip(findings(data), sampled, strict=True)
    ]


def study_ids(root: str | os.PathLike, given: str | list[str]) -> list[str]:
    """The studies a report covers: the ids given, or for one name that is not a study
    but the name of a multi-seed study (``study --seeds``), its studies NAME-sSEED."""
    ids = [given] if isinstance(given, str) else list(given)
    if len(ids) == 1 and not study_dir(root, ids[0]).is_dir():
        found = sorted(
            p.name
            for p in Path(root).glob(f"studies/{ids[0]}-s*")
            if p.name[len(ids[0]) + 2 :].isdigit()
        )
        if found:
            return found
    return ids


def write_report(
    root: str | os.PathLike, study_id: str | list[str], out: str | os.PathLike
) -> tuple[Path, ReportData | SeedsData]:
    """report.md, report.json and the PNG figures of a finished study into out/ (of several
    studies, one per seed: the multi-seed report); the path of report.md and the numbers."""
    root, out = Path(root), Path(out)
    ids = study_ids(root, study_id)
    if len(ids) > 1:
        return _write_seeds(root, ids, out)
    data = build(root, ids[0])
    track = load_map(data.study["config"]["map"])
    out.mkdir(parents=True, exist_ok=True)
    figures.fig_success(data, out / "fig1_success.png")
    figures.fig_return_steps(data, out / "fig2_return_steps.png")
    figures.fig_action_quality(data, out / "fig3_action_quality.png")
    figures.fig_traces(data, track, out / "fig4_traces.png")
    figures.fig_training(data, out / "fig5_training.png")
    figures.fig_start_cells(data, track, out / "fig6_start_cells.png")
    if data.candidates:
        figures.fig_candidates(data, out / "fig7_candidates.png")
    if data.exact_cells:
        figures.fig_exact_cells(data, track, out / "fig8_exact_cells.png")
    skip = ("start_cells", "exact_cells", "traces", "training_curve", "per_setting")
    numbers = {k: v for k, v in vars(data).items() if k not in skip}
    if data.per_setting is not None:
        numbers["per_setting_success"] = data.per_setting.success
    (out / "report.json").write_text(json.dumps(numbers, indent=1, default=str))
    (out / "report.md").write_text(markdown(data, root))
    return out / "report.md", data


def _write_seeds(root: Path, ids: list[str], out: Path) -> tuple[Path, SeedsData]:
    data = collect_seeds(root, [build(root, i) for i in ids])
    out.mkdir(parents=True, exist_ok=True)
    figure_seeds(data, out / "fig_seeds_goal_rate.png")
    numbers = {k: v for k, v in vars(data).items() if k != "per_seed"}
    (out / "report.json").write_text(json.dumps(numbers, indent=1, default=str))
    text = markdown_seeds(data, root)
    text += "\n![Goal rate over the seeds](fig_seeds_goal_rate.png)\n"
    spreads = [(s, d) for s, d in zip(data.seeds, data.per_seed, strict=True) if d.candidates]
    if spreads:
        text += (
            "\n## The spread of the candidates, per seed\n\nEvery candidate's validation "
            "goal rate per method and setting (ring: the overall pick, star: the best "
            "candidate of the setting).\n"
        )
    for seed, d in spreads:
        figures.fig_candidates(d, out / f"fig_candidates_s{seed}.png")
        text += f"\n![Candidates of seed {seed}](fig_candidates_s{seed}.png)\n"
    (out / "report.md").write_text(text)
    return out / "report.md", data

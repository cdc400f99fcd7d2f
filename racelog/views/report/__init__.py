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
from racelog.store.studies import Study
from racelog.views.report import figures
from racelog.views.report.data import LEARNERS, ReportData, collect
from racelog.views.report.findings import findings
from racelog.views.report.markdown import markdown

__all__ = ["LEARNERS", "ReportData", "build", "write_report"]


def build(root: str | os.PathLike, study_id: str) -> ReportData:
    """The numbers and findings of a finished study."""
    root = Path(root)
    data = collect(root, Study.load(root, study_id))
    data.findings = findings(data)
    return data


def write_report(
    root: str | os.PathLike, study_id: str, out: str | os.PathLike
) -> tuple[Path, ReportData]:
    """report.md, report.json and the PNG figures of a finished study into out/; the path of
    report.md and the numbers."""
    root, out = Path(root), Path(out)
    data = build(root, study_id)
    track = load_map(data.study["config"]["map"])
    out.mkdir(parents=True, exist_ok=True)
    figures.fig_success(data, out / "fig1_success.png")
    figures.fig_return_steps(data, out / "fig2_return_steps.png")
    figures.fig_action_quality(data, out / "fig3_action_quality.png")
    figures.fig_traces(data, track, out / "fig4_traces.png")
    figures.fig_training(data, out / "fig5_training.png")
    figures.fig_start_cells(data, track, out / "fig6_start_cells.png")
    numbers = {
        k: v for k, v in vars(data).items() if k not in ("start_cells", "traces", "training_curve")
    }
    (out / "report.json").write_text(json.dumps(numbers, indent=1, default=str))
    (out / "report.md").write_text(markdown(data, root))
    return out / "report.md", data

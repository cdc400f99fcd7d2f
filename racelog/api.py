"""racelog's Python API: one function per thing racelog does, each a keyword call with the
command line's defaults that returns a result object (also re-exported from ``racelog``).

    import racelog
    r = racelog.record_dqn(map="barto-small", mode="RS-N", episodes=300, root="R")
    run = racelog.open_run(r.run_id, root="R")
    run.sql("SELECT agent, avg(steps) FROM episodes GROUP BY agent")

The command line (``racelog.cli``) parses arguments, calls these and prints
``result.text()``; a study job calls the same functions by name.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from racelog.agents.policy import Agent
from racelog.agents.saved import resolve_agent
from racelog.configs import flatten
from racelog.errors import RacelogError
from racelog.experiment.dqn import record_dqn
from racelog.experiment.imitation import DatasetResult, make_dataset, record_imitation
from racelog.experiment.protocols import SeedsRunResult, evaluate, record_seeds
from racelog.experiment.recording import SUCCESS_COLUMNS, RunResult
from racelog.experiment.sb3 import record_sb3
from racelog.experiment.study import StudyResult, study
from racelog.experiment.sweep import SweepResult, sweep
from racelog.integrations.record import RecordEpisodes, RecordVectorEpisodes
from racelog.model.oracles import map_facts
from racelog.model.physics import NOISE_PROB
from racelog.model.settings import DEFAULT_SPEED_BOUND
from racelog.model.track import map_summaries
from racelog.store import catalog
from racelog.store.queries import query_arrow
from racelog.store.repair import Repair, repair_run
from racelog.store.runs import (
    compact_runs,
    find_run,
    read_manifest,
    remove_run,
    run_track,
    tag_run,
)
from racelog.store.studies import find_runs

__all__ = [
    "Agent",
    "RecordEpisodes",
    "RecordVectorEpisodes",
    "RacelogError",
    "DatasetResult",
    "ReportResult",
    "Run",
    "RunResult",
    "StudyResult",
    "SeedsRunResult",
    "RunDiff",
    "compact",
    "refresh_catalog",
    "config_toml",
    "diff",
    "evaluate",
    "make_dataset",
    "map_facts",
    "maps",
    "open_run",
    "record_dqn",
    "record_imitation",
    "record_sb3",
    "record_seeds",
    "remove",
    "replay",
    "report",
    "runs",
    "study",
    "sweep",
    "SweepResult",
    "tag",
    "sql_shell",
    "ui",
    "views_file",
    "watch",
]


@dataclass
class Run:
    """A recorded run: its manifest, config and agents, and SQL over its rows."""

    run_id: str
    root: Path
    path: Path
    manifest: dict[str, Any]

    @property
    def kind(self) -> str:
        return self.manifest.get("kind", "")

    @property
    def status(self) -> str:
        return self.manifest.get("status", "")

    @property
    def config(self) -> dict[str, Any]:
        return self.manifest.get("config", {})

    @property
    def seed(self) -> int | None:
        return self.manifest.get("seed")

    @property
    def tags(self) -> dict[str, str]:
        return self.manifest.get("tags") or {}

    @property
    def agents(self) -> list[str]:
        """Names of the agents saved in the run (``best``, ``final``, ``epoch-03``, ...)."""
        return sorted(p.stem for p in (self.path / "agents").glob("*.json"))

    def agent(self, name: str) -> Agent:
        """A saved agent of the run, ready to evaluate."""
        track = run_track(self.manifest)
        cfg = self.config.get("dqn") or {}
        speed_bound = cfg.get("speed_bound", DEFAULT_SPEED_BOUND)
        noise = cfg.get("noise_prob", NOISE_PROB)
        return resolve_agent(f"{self.run_id}:{name}", track, self.root, speed_bound, noise, 0)

    def sql(self, query: str, params: dict[str, Any] | None = None):
        """A named query of queries/ or SQL text over this run's views (runs, episodes,
        steps, metrics), as a pyarrow Table."""
        return query_arrow(query, self.root, [self.run_id], params)

    def episodes(self):
        """One row per episode (pyarrow Table)."""
        return self.sql("SELECT * FROM episodes")

    def steps(self):
        """One row per step (pyarrow Table)."""
        return self.sql("SELECT * FROM steps")

    def metrics(self):
        """Training metrics in long format (pyarrow Table)."""
        return self.sql("SELECT * FROM metrics")

    def success(self) -> list[dict[str, Any]]:
        """The run's evaluation rows of ``success_rate`` (agent, setting, n and rates)."""
        rows = self.sql("success_rate").to_pylist()
        return [{c: r[c] for c in SUCCESS_COLUMNS} for r in rows if r["phase"] == "eval"]

    def settings(self) -> dict[str, Any]:
        """Seed and config as flat ``section.key`` entries (what ``diff`` compares)."""
        return {"seed": self.seed} | flatten(self.config)

    def disk_usage(self) -> tuple[int, int]:
        """Files and bytes in the run's folder."""
        sizes = [p.stat().st_size for p in self.path.rglob("*") if p.is_file()]
        return len(sizes), sum(sizes)


@dataclass
class RunDiff:
    """Two runs side by side: the settings that differ (key, a, b) and the goal rates of
    the agents and settings both evaluated (agent, setting, a, b, b - a)."""

    a: str
    b: str
    settings: list[tuple[str, Any, Any]]
    goal_rates: list[tuple[str, str, float, float, float]]


def diff(run_a: str, run_b: str, root: str | os.PathLike = "recordings") -> RunDiff:
    """Compare two runs; agents named ``RUN_ID:NAME`` are matched by NAME."""
    a, b = open_run(run_a, root), open_run(run_b, root)
    sa, sb = a.settings(), b.settings()
    changed = [
        (k, sa.get(k), sb.get(k)) for k in sorted(set(sa) | set(sb)) if sa.get(k) != sb.get(k)
    ]

    def rates(run: Run) -> dict[tuple[str, str], float]:
        prefix = f"{run.run_id}:"
        return {
            (r["agent"].removeprefix(prefix), r["setting"]): r["goal_rate"] for r in run.success()
        }

    ra, rb = rates(a), rates(b)
    both = sorted(set(ra) & set(rb))
    return RunDiff(a.run_id, b.run_id, changed, [(*k, ra[k], rb[k], rb[k] - ra[k]) for k in both])


def open_run(run_id: str, root: str | os.PathLike = "recordings") -> Run:
    """A recorded run by id; one clear error if there is none."""
    path = find_run(root, run_id)
    return Run(run_id, Path(root), path, read_manifest(path / "run.json"))


runs = find_runs  # the manifests of the runs under a root that match every filter


def tag(run_id: str, tags: dict[str, str], root: str | os.PathLike = "recordings") -> dict:
    """Add or change tags of a run that is not running; its tags afterwards."""
    tags = tag_run(root, run_id, tags)
    catalog.note(root, [run_id])
    return tags


def remove(run_id: str, root: str | os.PathLike = "recordings", purge: bool = False):
    """Move a run that is not running to ``root/trash/`` (``purge``: delete it); the new
    place, or None when purged."""
    where = remove_run(root, run_id, purge)
    catalog.note(root, [run_id])
    return where


def repair(run_id: str, root: str | os.PathLike = "recordings") -> Repair:
    """Repair a run whose processes died: write the parts it had handed over and never
    written, complete its ``run.mcap``, correct its counts and status."""
    return repair_run(find_run(root, run_id))


def compact(
    runs: list[str] | None = None, root: str | os.PathLike = "recordings"
) -> dict[str, Any]:
    """Compact finished runs' small Parquet parts into one file (every run under the root
    if none are named; a run compacts itself when it finishes): per run the files merged
    or removed, or the status of a run that has not finished (left as it is)."""
    done = compact_runs(root, runs)
    catalog.note(root, [r for r, n in done.items() if isinstance(n, int) and n > 0])
    return done


def refresh_catalog(
    root: str | os.PathLike = "recordings", rebuild: bool = False
) -> dict[str, Any]:
    """Bring the root's catalog of runs up to date (``rebuild``: make it anew from the run
    folders); where it is, and how many runs it holds by status."""
    held = catalog.refresh(root, rebuild)
    by_status: dict[str, int] = {}
    for entry in held.entries.values():
        by_status[entry.status] = by_status.get(entry.status, 0) + 1
    return {"path": Path(root) / catalog.CATALOG, "runs": len(held.entries), "by_status": by_status}


def maps() -> list[dict[str, Any]]:
    """The shipped maps with their sizes and cell counts."""
    return map_summaries()


@dataclass
class ReportResult:
    """A study's report: report.md, report.json and the figures beside it."""

    path: Path
    findings: list[dict[str, Any]]
    smoke: bool = False

    def text(self) -> str:
        from racelog.store.queries import format_table

        picks = {"overall": "one pick per method", "per setting": "best candidate per setting"}
        rows = [(f["verdict"], picks.get(f.get("selection"), f.get("selection") or ""), f["claim"])
                for f in self.findings]  # fmt: skip
        table = format_table(["verdict", "pick", "finding"], rows)
        note = "smoke scale: these verdicts say nothing about the methods\n" if self.smoke else ""
        return f"{note}{table}\nwrote {self.path} and its figures in {self.path.parent}"


def report(
    study_id: str | list[str],
    *,
    root: str | os.PathLike = "recordings",
    out: str | os.PathLike = "report",
) -> ReportResult:
    """Write a finished study's report (report.md, report.json, PNG figures) into ``out``;
    every number comes from the SQL in queries/ over its recorded runs. Several study ids
    (or the name given to ``study(seeds=...)``) make the multi-seed report."""
    from racelog.views.report import write_report

    path, data = write_report(root, study_id, out)
    if hasattr(data, "per_seed"):
        findings = [
            {"verdict": f["overall"], "claim": f["claim"], "selection": f.get("selection")}
            for f in data.findings
        ]
        return ReportResult(path, findings, data.smoke)
    return ReportResult(path, data.findings, data.smoke)


def config_sections(learner: str) -> dict[str, type]:
    """The config sections of a learner's runs (the first is the learner's own)."""
    from racelog.agents.evaluation import EvalOptions
    from racelog.experiment.study import study_sections

    if learner == "study":
        return study_sections()
    sections = study_sections()
    if learner == "eval":
        return {"eval": EvalOptions}
    if learner not in ("dqn", "mlp", "dagger", "lr", "lda"):
        raise RacelogError(
            f"unknown learner {learner!r}: use dqn, mlp, dagger, lr, lda, eval or study"
        )
    keep = {"dqn": ("dqn",), "mlp": ("bc",), "dagger": ("dagger", "bc"), "lr": ("linear",)}
    names = (*keep.get(learner, keep["lr"]), "eval")
    return {name: sections[name] for name in names}


def config_toml(learner: str) -> str:
    """A learner's settable config with its defaults and a description of each field."""
    from racelog import configs

    return configs.to_toml(config_sections(learner))


def replay(run: str | list[str], **options: Any):
    """Render recorded episodes to .rrd files: ``racelog.views.replay.replay`` (its
    keywords: root, phase, agent, setting, episode, where, limit, out, compare, training,
    progress), imported on first use so that commands without replays never load rerun."""
    from racelog.views.replay import replay as render

    return render(run, **options)


def views_file() -> Path:
    """The shipped views.sql: in a root's folder, any DuckDB client that reads it gets
    racelog's views (runs, episodes, steps, metrics, exact)."""
    from racelog.resources import QUERIES_DIR

    return (QUERIES_DIR / "views.sql").resolve()


def sql_shell(root: str | os.PathLike = "recordings") -> None:
    """Replace this process with DuckDB's shell (the duckdb command of racelog[cli]) in
    ``root`` with racelog's views loaded: plain DuckDB SQL, no sandbox."""
    import shutil
    import sys

    from racelog.store.runs import check_root

    check_root(root)
    duckdb = shutil.which("duckdb")
    if duckdb is None:
        raise RacelogError(
            "racelog sql opens DuckDB's shell, which is not installed; pip install "
            f"'racelog[cli]' (or `racelog sql --views` for the views' file: {views_file()})"
        )
    os.chdir(root)  # the views read the runs below the current directory
    sys.stdout.flush()
    os.execv(duckdb, [duckdb, "-cmd", f".read {views_file()}"])


def ui(root: str | os.PathLike = "recordings", host: str = "127.0.0.1", port: int = 8765) -> None:
    """Serve the web page over ``root`` until Ctrl-C (``racelog.views.ui.serve``,
    racelog[ui])."""
    from racelog.views.ui import serve

    serve(root, host=host, port=port)


def watch(
    run: str,
    *,
    root: str | os.PathLike = "recordings",
    connect: str | None = None,
    poll: float = 1.0,
) -> int:
    """Follow a run's recorded parts into a rerun viewer (spawned, or ``connect`` URL)
    until the run stops; the number of parts sent."""
    from racelog.views.live import watch as follow

    return follow(root, run, connect=connect, poll=poll)


def __getattr__(name: str):
    if name == "ReplayResult":  # loaded with rerun, on first use
        from racelog.views.replay import ReplayResult

        return ReplayResult
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

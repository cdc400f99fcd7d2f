"""What the pages of ``racelog ui`` show, as plain data: every figure from racelog's own
store and queries (the catalog, ``queries/*.sql`` through the query sandbox), so a page
shows the numbers ``racelog query`` prints."""

from __future__ import annotations

import math
import os
import threading
from dataclasses import dataclass, field
from typing import Any

from racelog.configs import flatten
from racelog.errors import RacelogError
from racelog.model.settings import EVAL_SETTINGS
from racelog.store.queries import query_rows, run_query, sql_text
from racelog.store.runs import (
    check_root,
    find_run,
    headline_goal,
    key_config,
    manifest_now,
    run_manifests,
    run_seconds,
)

PAGE_SIZE = 50  # runs per page of the runs table
CURVE_POINTS = 600  # buckets per curve the server sends (downsampled in SQL)
EPISODE_PAGE = 100  # episodes per page of a run's episode list
PAIRED_AGENTS = 10  # paired tests of every pair of a run's agents up to this many agents
SORT_KEYS = ("started", "run_id", "kind", "status", "map", "seed", "episodes", "goal",
             "exact_goal", "duration")  # fmt: skip


@dataclass
class RunRow:
    """One line of the runs table."""

    run_id: str
    kind: str
    status: str
    map: str
    mode: str
    seed: int | None
    tags: dict[str, str]
    train_episodes: int
    eval_episodes: int
    goal: float | None  # the run's own agent's sampled goal rate (mean over settings)
    exact_goal: float | None  # its exact goal probability (mean over settings)
    started: str
    duration: float | None  # seconds

    def value(self, sort: str):
        """The column ``sort`` names (None: the run has no such figure)."""
        return {
            "started": self.started, "run_id": self.run_id, "kind": self.kind,
            "status": self.status, "map": self.map, "seed": self.seed,
            "episodes": self.train_episodes + self.eval_episodes, "goal": self.goal,
            "exact_goal": self.exact_goal, "duration": self.duration,
        }[sort]  # fmt: skip


@dataclass
class RunsPage:
    rows: list[RunRow]
    total: int  # runs matching the filters
    page: int
    pages: int
    kinds: list[str]
    maps: list[str]
    statuses: list[str]


def run_row(m: dict[str, Any]) -> RunRow:
    """A manifest, as ``manifest_now`` gives it, as a line of the runs table."""
    phases = m.get("episodes_by_phase") or {}
    c = m.get("config") or {}
    learner = c.get("dqn") or c.get("sb3") or {}
    sampled, exact = headline_goal(m)
    return RunRow(
        run_id=m["run_id"],
        kind=m.get("kind", ""),
        status=m.get("status", ""),  # as manifest_now gives it: a dead writer's interrupted
        map=(m.get("map") or {}).get("name") or c.get("map") or "",
        mode=learner.get("mode") or key_config(m),
        seed=m.get("seed"),
        tags={str(k): str(v) for k, v in (m.get("tags") or {}).items()},
        train_episodes=int(phases.get("train", 0)),
        eval_episodes=int(phases.get("eval", 0)),
        goal=sampled,
        exact_goal=exact,
        started=(m.get("started_at") or "")[:19],
        duration=run_seconds(m),
    )


class RunIndex:
    """The runs table's rows of a root, kept between requests: a run's run.json is read
    again only when it changed (its stamp: modification time, size, inode) or while the
    run is running, so a page over 10,000 runs stats their manifests and reads none."""

    def __init__(self, root: str | os.PathLike) -> None:
        self.root = root
        self.kept: dict[str, tuple[str, RunRow]] = {}
        self.lock = threading.Lock()  # requests are served from a pool of threads

    def rows(self) -> list[RunRow]:
        with self.lock:
            return self._rows()

    def _rows(self) -> list[RunRow]:
        from racelog.store.catalog import stamp

        check_root(self.root)
        out, kept = [], {}
        for path in run_manifests(self.root):
            run_id, now = path.parent.name, stamp(path.parent)
            old = self.kept.get(run_id)
            if old and now and old[0] == now and old[1].status != "running":
                row = old[1]
            else:
                m = manifest_now(path)
                if m.get("status") == "corrupt":
                    continue
                row = run_row(m)
            kept[run_id] = (now, row)
            out.append(row)
        self.kept = kept
        return sorted(out, key=lambda r: (r.started, r.run_id))


def run_status(root: str | os.PathLike, run_id: str) -> RunRow:
    """A run's line as it is now (its manifest read anew: a live run's counts)."""
    return run_row(manifest_now(find_run(root, run_id) / "run.json"))


def _matches(row: RunRow, kind, status, map_, tag, text) -> bool:
    if kind and row.kind != kind or status and row.status != status or map_ and row.map != map_:
        return False
    if tag:
        k, _, v = tag.partition("=")
        if row.tags.get(k) != v if v else k not in row.tags:
            return False
    if text:
        hay = " ".join([row.run_id, row.kind, row.map, row.mode, *map(str, row.tags.items())])
        return text.lower() in hay.lower()
    return True


def runs_page(
    root: str | os.PathLike,
    *,
    kind: str = "",
    status: str = "",
    map: str = "",
    tag: str = "",
    q: str = "",
    sort: str = "started",
    desc: bool = True,
    page: int = 1,
    size: int = PAGE_SIZE,
    index: RunIndex | None = None,
) -> RunsPage:
    """One page of the root's runs that match every filter, sorted (``index``: the rows
    kept from an earlier call)."""
    if sort not in SORT_KEYS:
        raise RacelogError(f"unknown sort key {sort!r}: use {', '.join(SORT_KEYS)}")
    rows = (index or RunIndex(root)).rows()
    kinds = sorted({r.kind for r in rows})
    maps = sorted({r.map for r in rows if r.map})
    statuses = sorted({r.status for r in rows})
    chosen = [r for r in rows if _matches(r, kind, status, map, tag, q)]
    present = sorted((r for r in chosen if r.value(sort) is not None),
                     key=lambda r: r.value(sort), reverse=desc)  # fmt: skip
    chosen = present + [r for r in chosen if r.value(sort) is None]  # those last, either way
    pages = max(1, math.ceil(len(chosen) / size))
    page = min(max(1, page), pages)
    return RunsPage(
        chosen[(page - 1) * size : page * size], len(chosen), page, pages, kinds, maps, statuses
    )


# --- one run -------------------------------------------------------------------------


def _setting_order(s: str) -> int:
    return EVAL_SETTINGS.index(s) if s in EVAL_SETTINGS else len(EVAL_SETTINGS)


@dataclass
class SuccessRow:
    agent: str
    setting: str
    n: int
    goal_rate: float | None
    goal_lo: float | None
    goal_hi: float | None
    crash_rate: float | None
    timeout_rate: float | None
    p_goal: float | None  # exact, where racelog solved the agent's chain
    p_crash: float | None
    expected_steps: float | None


@dataclass
class RunView:
    run_id: str
    row: RunRow
    config: list[tuple[str, Any, str]]  # key, value, source (default / file / flag)
    success: list[SuccessRow]
    quality: list[dict[str, Any]]
    agents: list[str]
    settings: list[str]
    curves: list[str] = field(default_factory=list)  # metric names with a curve


def success_rows(root, run_id: str) -> list[SuccessRow]:
    """The run's evaluation rows of success_rate beside exact_success, the paper's order."""
    sampled = {
        (r["agent"], r["setting"]): r
        for r in query_rows("success_rate", root, [run_id])
        if r["phase"] == "eval"
    }
    exact = {(r["agent"], r["setting"]): r for r in query_rows("exact_success", root, [run_id])}
    out = []
    for key in sorted(set(sampled) | set(exact), key=lambda k: (k[0], _setting_order(k[1]))):
        s, e = sampled.get(key, {}), exact.get(key, {})
        out.append(
            SuccessRow(
                key[0],
                key[1],
                s.get("n", 0),
                s.get("goal_rate"),
                s.get("goal_lo"),
                s.get("goal_hi"),
                s.get("crash_rate"),
                s.get("timeout_rate"),
                e.get("p_goal"),
                e.get("p_crash"),
                e.get("expected_steps"),
            )  # fmt: skip
        )
    return out


def run_view(root: str | os.PathLike, run_id: str) -> RunView:
    """Everything a run's page shows but its curves and episodes (fetched apart)."""
    path = find_run(root, run_id)  # one clear error for an id that names no run
    m = manifest_now(path / "run.json")  # a dead writer's run shows as interrupted
    if m.get("status") == "corrupt":
        raise RacelogError(m["error"])
    sources = flatten(m.get("config_sources") or {})
    flat = sorted(flatten(m.get("config") or {}).items())
    config = [(k, v, sources.get(k, "")) for k, v in flat]
    success = success_rows(root, run_id)
    quality = query_rows("action_quality", root, [run_id])
    _, found = run_query(
        "SELECT DISTINCT agent, setting FROM episodes ORDER BY 1, 2", root, [run_id]
    )
    _, metrics = run_query("SELECT DISTINCT metric FROM metrics ORDER BY 1", root, [run_id])
    curves = [r[0] for r in metrics]
    if (m.get("episodes_by_phase") or {}).get("train"):
        curves.append("goal_rate_100")
    return RunView(
        run_id,
        run_row(m),
        config,
        success,
        quality,
        sorted({a for a, _ in found}),
        sorted({s for _, s in found}, key=_setting_order),
        curves,
    )


def curves(
    root: str | os.PathLike, run_ids: list[str], points: int = CURVE_POINTS
) -> dict[str, dict[str, dict[str, list]]]:
    """metric -> series name (``RUN`` or ``RUN:AGENT``) -> {index, value, lo, hi}, each curve
    at most ``points`` buckets (downsampled by the query ``_curves``)."""
    for run_id in run_ids:
        find_run(root, run_id)
    metrics = sql_text("_training_metrics").strip().rstrip(";")
    text = sql_text("_curves").replace("{training_metrics}", metrics)
    rows = query_rows(text, root, list(run_ids), params={"points": int(points)})
    agents: dict[str, set[str]] = {}
    for r in rows:
        agents.setdefault(r["run_id"], set()).add(r["agent"])
    out: dict[str, dict[str, dict[str, list]]] = {}
    for r in rows:
        many = len(agents[r["run_id"]]) > 1
        name = f"{r['run_id']}:{r['agent']}" if many else r["run_id"]
        series = out.setdefault(r["metric"], {}).setdefault(
            name, {"index": [], "value": [], "lo": [], "hi": []}
        )
        for k in ("index", "value", "lo", "hi"):
            series[k].append(float(r[k]))
    return out


@dataclass
class EpisodesPage:
    rows: list[dict[str, Any]]
    total: int
    page: int
    pages: int


def episodes_page(
    root: str | os.PathLike,
    run_id: str,
    *,
    phase: str = "eval",
    agent: str = "",
    setting: str = "",
    outcome: str = "",
    page: int = 1,
    size: int = EPISODE_PAGE,
) -> EpisodesPage:
    """One page of a run's episodes that match the filters (each a bound parameter)."""
    find_run(root, run_id)
    where, params = ["phase = $phase"], {"phase": phase}
    for col, value in (("agent", agent), ("setting", setting), ("outcome", outcome)):
        if value:
            where.append(f"{col} = ${col}")
            params[col] = value
    cond = " AND ".join(where)
    _, ((total,),) = run_query(
        f"SELECT count(*) FROM episodes WHERE {cond}", root, [run_id], params
    )
    pages = max(1, math.ceil(total / size))
    page = min(max(1, page), pages)
    rows = query_rows(
        "SELECT phase, agent, setting, episode, outcome, steps, total_reward, start_x, start_y, "
        f"start_vx, start_vy FROM episodes WHERE {cond} ORDER BY agent, setting, episode "
        f"LIMIT {size} OFFSET {(page - 1) * size}",
        root,
        [run_id],
        params,
    )
    return EpisodesPage(rows, total, page, pages)


# --- several runs --------------------------------------------------------------------


@dataclass
class CompareView:
    runs: list[RunView]
    # (agent, setting) -> [goal rate of each run or None]
    table: list[tuple[str, str, list[SuccessRow | None]]]
    paired: list[dict[str, Any]]  # paired tests of agents evaluated in one run (McNemar)


def compare_view(root: str | os.PathLike, run_ids: list[str]) -> CompareView:
    """Runs side by side: their success rows per (agent, setting) and, within each run,
    the paired McNemar tests racelog's report computes between its agents."""
    if not run_ids:
        raise RacelogError("compare: pick one or more runs")
    views = [run_view(root, r) for r in run_ids]
    keys: dict[tuple[str, str], list[SuccessRow | None]] = {}
    for i, v in enumerate(views):
        prefix = f"{v.run_id}:"
        for row in v.success:
            key = (row.agent.removeprefix(prefix), row.setting)
            keys.setdefault(key, [None] * len(views))[i] = row
    table = [
        (a, s, keys[a, s]) for a, s in sorted(keys, key=lambda k: (k[0], _setting_order(k[1])))
    ]
    return CompareView(views, table, paired_tests(root, run_ids))


def paired_tests(root: str | os.PathLike, run_ids: list[str]) -> list[dict[str, Any]]:
    """Per run and setting, each pair of its agents on shared episodes: the episodes only
    one of them finished and McNemar's exact p (as the report computes them)."""
    from racelog.views.report.paired import paired_goals

    out = []
    for run_id in run_ids:
        _, rows = run_query(
            "SELECT DISTINCT agent FROM episodes WHERE phase = 'eval' ORDER BY 1", root, [run_id]
        )
        agents = [r[0] for r in rows]
        if len(agents) > PAIRED_AGENTS:  # a validation run's candidates: the report's pairs
            continue
        for i, a in enumerate(agents):
            for b in agents[i + 1 :]:
                out += [{"run_id": run_id, **r} for r in paired_goals(root, run_id, a, b)]
    return out


# --- studies -------------------------------------------------------------------------


@dataclass
class StudyView:
    study_id: str
    studies: list[dict[str, Any]]  # the manifests of the study (one per seed)
    findings: list[dict[str, Any]]  # claim, selection, verdict(s), evidence, links
    summary: list[dict[str, Any]]  # goal rate per agent and setting (over the seeds)
    smoke: bool
    status: str


def studies(root: str | os.PathLike) -> list[dict[str, Any]]:
    """Every study under the root (its manifest), newest first."""
    from pathlib import Path

    from racelog.store.studies import Study

    out = []
    for p in sorted(Path(root, "studies").glob("*/study.json")):
        try:
            out.append(Study.load(root, p.parent.name).manifest)  # it holds its study_id
        except RacelogError:
            continue
    return sorted(out, key=lambda m: m.get("started_at") or "", reverse=True)


def study_view(root: str | os.PathLike, study_id: str) -> StudyView:
    """A study's (or a multi-seed group's) verdicts as its report computes them, each
    with the evaluation run behind it."""
    from pathlib import Path

    from racelog.store.studies import Study
    from racelog.views.report import build, study_ids
    from racelog.views.report.seeds import collect_seeds

    ids = study_ids(root, study_id)
    manifests = [Study.load(root, s).manifest for s in ids]
    unfinished = [m for m in manifests if m.get("status") != "finished"]
    if unfinished:
        return StudyView(study_id, manifests, [], [], False, unfinished[0].get("status", ""))
    per = [build(Path(root), s) for s in ids]

    def runs_of(selection: str) -> list[str]:
        key = "eval_run" if selection == "overall" else "eval_paper_run"
        return [m[key] for m in manifests if m.get(key)]

    if len(per) == 1:
        d = per[0]
        found = [f | {"verdicts": [f["verdict"]], "runs": runs_of(f["selection"])}
                 for f in d.findings]  # fmt: skip
        summary = [r | {"values": [r["goal_rate"]]} for r in d.success]
        return StudyView(study_id, manifests, found, summary, d.smoke, "finished")
    data = collect_seeds(Path(root), per)
    found = [f | {"verdict": f["overall"], "runs": runs_of(f["selection"])}
             for f in data.findings]  # fmt: skip
    summary = [r | {"goal_rate": r["goal_mean"], "values": r.get("goal_seeds")}
               for r in data.summary]  # fmt: skip
    return StudyView(study_id, manifests, found, summary, data.smoke, "finished")

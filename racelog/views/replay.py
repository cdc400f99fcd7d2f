"""Recorded episodes rendered offline to rerun .rrd files, opened later with the `rerun`
viewer: the entry point of `racelog replay` (a file per episode, ``episode_file``; one
file of several agents from one start, ``compare_file``; the training view,
``training_file``)."""

from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass
from pathlib import Path

from racelog.errors import RacelogError
from racelog.store.runs import find_run, read_manifest, run_track
from racelog.views.compare_file import write_compare
from racelog.views.episode_file import LAYOUT_FILE, write_episodes
from racelog.views.episodes import (
    episode_range,
    expert_episode,
    resolve_agent_name,
    select_episodes,
    select_matching,
)
from racelog.views.exact_map import HEATMAP_SETTING, write_exact_map
from racelog.views.training_file import write_training
from racelog.views.workers import (
    names_one_file,
    replay_pool,
    wants_pool,
)


@dataclass
class ReplayResult:
    """The .rrd files written, and how many matching episodes were left out."""

    paths: list[Path]
    what: str  # "episodes", "training" or "compare"
    left_out: int = 0
    limit: int | None = None
    layout: Path | None = None  # the folder's shared layout, if the files share one

    def text(self) -> str:
        if self.what != "episodes":
            return f"wrote {self.paths[0]}  (open with: rerun {self.paths[0]})"
        folder, first, layout = self.paths[0].parent, self.paths[0], self.layout
        files = f"{first} {layout}" if layout else str(first)
        where = first if len(self.paths) == 1 else folder
        lines = [f"wrote {len(self.paths)} replay file(s) to {where}  (open with: rerun {files})"]
        if len(self.paths) > 1 and layout:
            lines.append(f"  every episode at once: rerun {folder}/*.rrd {layout}")
        if self.left_out:
            lines.append(
                f"left out {self.left_out:,} more matching episode(s) (--limit {self.limit}; "
                "narrow with --agent, --setting, --episode, --where or raise --limit)"
            )
        return "\n".join(lines)


DEFAULT_LIMIT = 10  # episodes a replay writes unless --limit says otherwise


def replay(
    run: str | list[str],
    *,
    root: str | os.PathLike = "recordings",
    phase: str = "eval",
    agent: str | None = None,
    setting: str | None = None,
    episode: int | list[int] | None = None,
    where: str | None = None,
    limit: int | None = None,
    out: str | os.PathLike | None = None,
    compare: list[str] | None = None,
    training: bool = False,
    exact: bool = False,
    progress: bool = True,
    pool=None,
) -> ReplayResult:
    """Render recorded episodes of a run to .rrd files (default ``RUN/replays/``; at most
    ``limit`` of them, 10 unless given); with ``training`` the training curves of one or
    more runs in one file; with ``compare`` one episode of several runs or agents
    (``[LABEL=]RUN[:AGENT]``) overlaid with the expert's optimal path; with ``exact`` the
    heat maps of the run's exact goal probability per start cell in ``setting`` (default
    RS-ZV-N) beside the ceiling (``exact_map``). ``pool``: replay
    workers started earlier (``workers.replay_pool``), else started here if many files
    may be written."""
    runs = [run] if isinstance(run, str) else list(run)
    if not runs:
        raise RacelogError("replay needs a run")
    if len(runs) > 1 and not training:
        raise RacelogError("several runs go together only with --training (or use --compare)")
    episodes = [episode] if isinstance(episode, int) else list(episode or [])
    if limit is not None and limit < 1:
        raise RacelogError(f"--limit must be positive, got {limit}")
    if compare is not None:  # [] : the agents of the run alone
        return _replay_compare(runs[0], compare, root, setting, episodes, out)
    paths = [find_run(root, r) for r in runs]
    if training:
        # one run: RUN/replays/training.rrd; several: named by all of them, so another
        # pair never overwrites it
        others = "".join(f"-{r}" for r in runs[1:])
        target = Path(out) if out else paths[0] / "replays" / f"training{others}.rrd"
        target.parent.mkdir(parents=True, exist_ok=True)
        return ReplayResult([write_training(target, root, runs)], "training")
    run, path = runs[0], paths[0]
    track = run_track(read_manifest(path / "run.json"))
    if exact:
        setting = setting or HEATMAP_SETTING
        target = Path(out) if out else path / "replays" / f"exact-{setting}.rrd"
        target.parent.mkdir(parents=True, exist_ok=True)
        return ReplayResult([write_exact_map(target, root, run, track, setting)], "exact")
    limit = limit or max(DEFAULT_LIMIT, len(episodes))
    one_file = names_one_file(out)
    with contextlib.ExitStack() as stack:
        if pool is None and wants_pool(limit, out):  # they start while episodes are selected
            pool = stack.enter_context(replay_pool())
        return _replay_episodes(track, run, path, root, phase, agent, setting, episodes,
                                where, limit, out, one_file, progress, pool)  # fmt: skip


def _replay_episodes(
    track, run, path, root, phase, agent, setting, episodes, where, limit, out, one_file,
    progress, pool,
) -> ReplayResult:  # fmt: skip
    agent = resolve_agent_name(root, run, phase, agent)
    chosen, matching = select_matching(root, run, phase, agent, setting, episodes, where, limit)
    if not chosen:
        if episodes:
            have = episode_range(root, run, phase, agent, setting)
            raise RacelogError(
                f"no episode {', '.join(map(str, episodes))} of run {run} matches the "
                f"filters (episodes there: {have})"
            )
        raise RacelogError(f"no episode of run {run} matches the filters")
    if one_file and len(chosen) > 1:
        raise RacelogError(
            f"--out {out} names one file, but {matching:,} episodes match; give a folder, "
            "or narrow the choice to one episode (--episode N, --limit 1)"
        )
    if one_file:
        paths = [Path(out)]
    else:
        folder = Path(out) if out else path / "replays"
        paths = [folder / f"{ep.label}.rrd" for ep in chosen]
    for folder in {p.parent for p in paths}:
        folder.mkdir(parents=True, exist_ok=True)
    jobs = list(zip(paths, chosen, strict=True))
    write_episodes(track, jobs, progress=progress, pool=pool, shared_layout=not one_file)
    layout = None if one_file else paths[0].parent / LAYOUT_FILE
    return ReplayResult(paths, "episodes", matching - len(chosen), limit, layout)


def compare_spec(spec: str) -> tuple[str | None, str, str]:
    """[LABEL=]RUN[:AGENT] -> (label or None, run id, agent or '')."""
    label, _, rest = spec.rpartition("=")
    run_id, _, agent = rest.partition(":")
    return label or None, run_id, agent


def _model(manifest: dict) -> tuple:
    """The model a run's episodes were recorded in: map (name, sha256), speed bound, noise."""
    info = manifest.get("map") or {}

    def find(d: dict, key: str):
        if key in d:
            return d[key]
        return next((v[key] for v in d.values() if isinstance(v, dict) and key in v), None)

    config = manifest.get("config") or {}
    return (
        (info.get("name"), info.get("sha256")),
        find(config, "speed_bound"),
        find(config, "noise_prob"),
    )


def _model_text(model: tuple) -> str:
    (name, _), bound, noise = model
    return f"map {name} (speed bound {bound}, noise {noise})"


def _names(chosen) -> str:
    """The runs and agents of a compare file, as a file name part (a digest if too long)."""
    import hashlib
    import re

    text = "+".join(sorted({ep.agent if ":" in ep.agent else f"{ep.run_id}:{ep.agent}"
                            for ep in chosen}))  # fmt: skip
    text = re.sub(r"[^A-Za-z0-9_.+-]", "_", text.replace(":", "."))
    if len(text) > 120:
        text = text[:100] + "-" + hashlib.sha256(text.encode()).hexdigest()[:12]
    return text


def _replay_compare(run, compare, root, setting, episodes, out) -> ReplayResult:
    """Overlay one evaluation episode of several runs or agents, the expert's in black."""
    if not setting or len(episodes) != 1:
        raise RacelogError("--compare needs --setting S and exactly one --episode N")
    chosen, labels, track, first = [], [], None, None
    for spec in [run, *compare]:
        label, run_id, agent = compare_spec(spec)
        manifest = read_manifest(find_run(root, run_id) / "run.json")
        model = _model(manifest)
        if first is None:
            track, first = run_track(manifest), (run_id, model)
        elif model != first[1]:
            raise RacelogError(
                f"--compare {spec}: run {run_id} was recorded on {_model_text(model)}, run "
                f"{first[0]} on {_model_text(first[1])}: a compare file holds one model"
            )
        found = 0
        for ep in select_episodes(root, run_id, "eval", None, setting, episodes):
            wanted = not agent or ep.agent in (agent, f"{run_id}:{agent}")
            found += wanted
            if wanted and all((e.run_id, e.agent) != (ep.run_id, ep.agent) for e in chosen):
                chosen.append(ep)
                labels.append(label or ep.agent.rpartition(":")[2])
        if not found:
            have = episode_range(root, run_id, "eval", None, setting)
            raise RacelogError(
                f"--compare {spec}: no eval episode {episodes[0]} in setting {setting} "
                f"(episodes there: {have})"
            )
    for i, label in enumerate(labels):  # the same short label twice: tell the runs apart
        if labels.count(label) > 1:
            labels[i] = f"{label} ({chosen[i].run_id[-6:]})"
    start = tuple(int(chosen[0].cols[c][0]) for c in ("x", "y", "vx", "vy"))
    expert = expert_episode(track, start, setting, episodes[0])
    default = find_run(root, compare_spec(run)[1]) / "replays"
    name = f"compare-{setting}-ep{episodes[0]}-{_names(chosen)}.rrd"  # names what it holds
    target = Path(out) if out else default / name
    target.parent.mkdir(parents=True, exist_ok=True)
    write_compare(target, track, chosen, expert, labels)
    return ReplayResult([target], "compare")

"""The run protocols by name: what one racelog run does, from its keyword arguments to
its result, and the same protocol over several seeds.

Each function records one run (or writes one data set) and returns a result
object: the run id and folder, the summary as data (the evaluation's success
rows, training and selection facts) and notes for people. ``text()`` of a
result is what the command line prints. Defaults are the paper's budgets.

- ``record_dqn`` (racelog.experiment.dqn): train DQN in a mode, save `best` and
  `final`, evaluate them beside `expert` and `optimal`;
- ``record_imitation`` (racelog.experiment.imitation): LR / LDA / MLP / DAgger on an
  expert data set, every snapshot scored on the validation seed, the best one evaluated;
- ``evaluate`` (here): any agents on the evaluation settings, recorded;
- ``make_dataset`` (racelog.experiment.imitation): one of the paper's expert data sets.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from racelog.agents import external
from racelog.agents.evaluation import EvalOptions
from racelog.agents.policy import Agent
from racelog.agents.saved import resolve_agent
from racelog.agents.smc import Precision
from racelog.errors import RacelogError
from racelog.experiment.dqn import record_dqn
from racelog.experiment.imitation import make_dataset, record_imitation
from racelog.experiment.recording import (
    Config,
    RunResult,
    check_model,
    check_positive,
    eval_config,
    evaluate_into,
    run_configs,
    write_replays,
)
from racelog.experiment.sb3 import record_sb3
from racelog.model import limits
from racelog.model.physics import NOISE_PROB
from racelog.model.settings import (
    DEFAULT_SPEED_BOUND,
)
from racelog.model.track import Track, load_map
from racelog.store.queries import format_table, query_rows
from racelog.store.recorder import Recorder


def evaluate(
    agents: Sequence[Any] | str,
    *,
    map: str = "barto-big",
    episodes: int | None = None,
    settings: str | Sequence[str] | None = None,
    seed: int = 0,
    speed_bound: int = DEFAULT_SPEED_BOUND,
    noise: float = NOISE_PROB,
    replays: int = 0,
    root: str | Path = "recordings",
    name: str | None = None,
    tags: dict[str, str] | None = None,
    config: Config = None,
    config_file: str | Path | None = None,
    progress: bool = True,
    exact: bool | None = None,
    trust: bool = False,
    precision: float | None = None,
    confidence: float | None = None,
    per_cell: bool = False,
) -> RunResult:
    """Evaluate agents on the settings with shared initial states and noise, recorded.

    An agent is a spec (``random``, ``expert``, ``optimal``, ``RUN_ID:NAME``, a path,
    ``onnx:PATH``, ``sb3:PATH`` with ``trust``, or ``LABEL=AGENT``) or a Python object
    (``racelog.Agent``, a callable ``policy(features, states, t)``, a torch module, an
    SB3 model: ``racelog.agents.external``); outside agents are run on every state of
    the map before anything is recorded, and the manifest's ``agent_sources`` traces
    each agent to its kind, class and file.
    ``episodes`` and ``settings`` default to EvalOptions' (10,000, all six); ``exact``
    (default on) adds every deterministic agent's exact figures (table ``exact``), and
    with it ``episodes`` may be 0; ``config`` sets ``eval.*`` keys (a dict, or
    ``["key=value", ...]``). ``precision`` (with ``confidence``, default 0.95) sets the
    episodes per agent and setting by the Okamoto bound (``racelog.agents.smc``): each
    rate is then within ``precision`` of the true probability with probability at least
    ``confidence``; the manifest's ``smc`` and the query ``smc`` say so; ``per_cell``
    makes that many episodes from every start cell, each cell estimated alone. On a map too big
    for an oracle (``racelog.model.limits``) the exact figures are left out unless
    ``exact`` asks for them (then it is refused in one line)."""
    one = isinstance(agents, str) or not isinstance(agents, Sequence)
    agents = [agents] if one else list(agents)
    if not agents:
        raise RacelogError("evaluate needs at least one agent")
    smc = _precision(precision, confidence, episodes, per_cell)
    track = load_map(map)
    check_model(track, speed_bound, noise)
    notes = []
    if exact is None and not limits.fits(track, speed_bound):
        if episodes == 0:  # exact figures alone were asked for: say why there are none
            limits.check_fits(track, speed_bound)
        exact = False
        notes.append(f"exact figures left out: map {track.name} is too big for an oracle "
                     f"(up to {limits.closure_bound(track, speed_bound):,} states)")  # fmt: skip
    if smc is not None:
        episodes = smc.episodes
    given = {"eval.episodes": episodes, "eval.settings": settings, "eval.exact": exact}
    sections, sources = run_configs({"eval": EvalOptions}, given, config, config_file)
    opts = sections["eval"]
    if opts.exact:
        limits.check_fits(track, speed_bound)  # asked for: refused before any run
    cfg = eval_config(opts, seed, speed_bound, noise, zero=opts.exact)
    cfg = replace(cfg, per_cell=per_cell)
    check_positive("replays", replays, allow_zero=True)
    resolved = [_agent_of(a, track, Path(root), speed_bound, noise, seed, trust) for a in agents]
    labels = [a.name for a in resolved]
    twice = sorted({n for n in labels if labels.count(n) > 1})
    if twice:
        raise RacelogError(
            f"agent {twice[0]!r} is given twice; label each one (e.g. A={twice[0]} B={twice[0]})"
        )
    pairs = list(zip(agents, resolved, strict=True))
    resolved = [_probed(spec, a, track, speed_bound, noise) for spec, a in pairs]
    chance = [a.name for a in resolved if not a.deterministic]
    if opts.episodes == 0 and len(chance) == len(resolved):  # exact only: nothing to compute
        raise RacelogError(
            f"--episodes 0 records nothing here: {', '.join(chance)} "
            f"{'is' if len(chance) == 1 else 'are'} not deterministic, so there is no exact "
            "figure to compute; give --episodes N"
        )
    run_config = {
        "map": track.name,
        "agents": [a if isinstance(a, str) else r.name for a, r in pairs],
        "settings": list(cfg.settings),
        "episodes": opts.episodes,
        "max_steps": cfg.max_steps,
        "speed_bound": speed_bound,
        "noise_prob": noise,
    }
    with Recorder(root, "eval", run_config, seed, track, name=name, tags=tags) as rec:
        rec.note(config_sources=sources, trust=trust)
        rec.note(agent_sources=[external.describe(a, r) for a, r in pairs])
        if smc is not None:
            rec.note(smc=smc.manifest())
            where = "start cell, setting and agent" if per_cell else "agent and setting"
            notes.append(
                f"{smc.episodes:,} episodes per {where} (Okamoto bound): each rate is within "
                f"{smc.precision} of its probability with probability at least "
                f"{smc.confidence} (racelog query smc)"
            )
        result = RunResult(rec.run_id, rec.path, "eval", notes=notes)
        result.success, result.exact = evaluate_into(
            rec, track, resolved, cfg, progress, sampled=opts.episodes > 0
        )
        result.replays = write_replays(rec, track, replays)
    return result


def _precision(
    precision: float | None, confidence: float | None, episodes: int | None, per_cell: bool
) -> Precision | None:
    """Statistical model checking's precision and confidence, checked; None without them."""
    if precision is None:
        if confidence is not None:
            raise RacelogError("--confidence needs --precision EPS (the half-width it holds)")
        if per_cell:
            raise RacelogError("--per-cell needs --precision EPS (each cell's estimate)")
        return None
    if episodes is not None:
        raise RacelogError("--precision sets the episodes per setting: drop --episodes")
    return Precision(precision, 0.95 if confidence is None else confidence, per_cell)


def _agent_of(spec, track, root, speed_bound, noise, seed, trust) -> Agent:
    """An Agent from a spec string or a Python object (``external.from_object``)."""
    if isinstance(spec, str):
        return resolve_agent(spec, track, root, speed_bound, noise, seed, trust)
    return external.from_object(spec)


def _probed(spec, agent: Agent, track: Track, speed_bound: int, noise: float) -> Agent:
    """An outside agent run once on every state of the map (a broken one fails here, before
    anything is recorded), marked deterministic or not."""
    if not external.is_outside(spec):
        return agent
    deterministic = external.probe(agent, track, speed_bound, noise)
    return Agent(agent.name, agent.policy, agent.deterministic and deterministic)


PROTOCOLS = {
    "record_dqn": record_dqn,
    "record_imitation": record_imitation,
    "record_sb3": record_sb3,
    "evaluate": evaluate,
    "make_dataset": make_dataset,
}


def call(function: str, kwargs: dict[str, Any]):
    """Run a protocol by name (how a study job or a sweep trial runs one)."""
    if function not in PROTOCOLS:
        raise RacelogError(f"unknown protocol {function!r}: use {', '.join(PROTOCOLS)}")
    return PROTOCOLS[function](**kwargs)


SEED_COLUMNS = [
    "agent",
    "setting",
    "seeds",
    "goal_mean",
    "goal_lo",
    "goal_hi",
    "goal_worst",
    "goal_best",
]


@dataclass
class SeedsRunResult:
    """The same run at several seeds: one recorded run each, and the goal rates across them."""

    group: str
    runs: list[RunResult]
    across: list[dict[str, Any]] = field(default_factory=list)  # rows of _seeds_success

    def text(self) -> str:
        lines = [f"{len(self.runs)} runs of {self.group} (tag seeds={self.group}):"]
        for r in self.runs:
            lines.append(f"  {r.run_id}  {r.path}")
        if self.across:
            rows = [tuple(r[c] for c in SEED_COLUMNS) for r in self.across]
            lines.append("goal rate across the seeds (mean, 95% t-interval, worst and best seed):")
            lines.append(format_table(SEED_COLUMNS, rows))
        return "\n".join(lines)


def record_seeds(
    function: str,
    seeds: str | list[int],
    *args: Any,
    name: str | None = None,
    tags: dict[str, str] | None = None,
    **kwargs: Any,
) -> SeedsRunResult:
    """A protocol (``record_dqn``, ``record_imitation``, ``evaluate``) at each seed, one run
    after another: runs NAME-sSEED (or generated ids) tagged ``seeds=NAME``, then each
    agent's goal rate across the seeds (agents named by their label without the run id)."""
    from racelog.configs import parse_seeds
    from racelog.store.runs import new_run_id, validate_name

    if function not in PROTOCOLS:
        raise RacelogError(f"unknown protocol {function!r}: use {', '.join(PROTOCOLS)}")
    seeds = parse_seeds(seeds)
    group = validate_name(name) if name is not None else new_run_id("seeds")
    runs = []
    for seed in seeds:
        runs.append(
            PROTOCOLS[function](
                *args,
                seed=seed,
                name=f"{group}-s{seed}",
                tags=(tags or {}) | {"seeds": group},
                **kwargs,
            )
        )
    result = SeedsRunResult(group, runs)
    if any(r.success for r in runs):
        root = kwargs.get("root", "recordings")
        result.across = query_rows("_seeds_success", root, [r.run_id for r in runs])
    return result

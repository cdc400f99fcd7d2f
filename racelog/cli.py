"""The ``racelog`` command line: parses arguments, calls racelog.api, prints the results.

Every bad input ends as one line on stderr (``racelog: error: ...``) and exit code 2.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
from collections.abc import Sequence

from racelog import __version__, configs
from racelog.errors import RacelogError
from racelog.model.physics import NOISE_PROB
from racelog.model.settings import DEFAULT_SPEED_BOUND
from racelog.signals import Terminated, terminate_like_interrupt
from racelog.store import RUN_KINDS, RUN_STATUSES


def _api():
    from racelog import api  # torch and friends load only for the commands that need them

    return api


def cmd_maps(args: argparse.Namespace) -> int:
    """List the shipped maps."""
    print(f"{'name':<20} {'size':>7} {'start':>5} {'goal':>5} {'free':>5}")
    from racelog.model.track import map_summaries  # racelog.api.maps, without the learners

    for m in map_summaries():
        size = f"{m['height']:>3}x{m['width']:<3}"
        print(f"{m['name']:<20} {size} {m['start']:>5} {m['goal']:>5} {m['free']:>5}")
    return 0


def cmd_map(args: argparse.Namespace) -> int:
    """Show a map and what the exact oracle says about it."""
    from racelog.model.oracles import map_facts
    from racelog.model.track import load_map

    track = load_map(args.map)
    f = map_facts(track, args.setting, args.speed_bound, args.noise)  # a refusal prints alone
    print(f"{track.name}: {track.height} rows x {track.width} columns, sha256 {track.sha256[:12]}")
    print(track.render())
    print(f"\noracle over states reachable from {f['setting']} starts ({f['seconds']:.2f} s):")
    print(f"  reachable states           {f['reachable_states']:,}")
    print(f"  dead states                {f['dead_states']:,}")
    print(
        f"  initial states             {f['initial_states']:,} "
        f"({f['solvable_initial_states']:,} can reach goal)"
    )
    if "steps_min" in f:
        print(
            f"  optimal steps from starts  min {f['steps_min']}, "
            f"mean {f['steps_mean']:.2f}, max {f['steps_max']}"
        )
    print(
        f"  max goal probability (noise {args.noise}) mean {f['goal_probability_mean']:.6f}, "
        f"min {f['goal_probability_min']:.6f}"
    )
    return 0


def _given(**kwargs) -> dict:
    """The keyword arguments the user gave (a flag left out is None: the config decides)."""
    return {k: v for k, v in kwargs.items() if v is not None}


def _pick(args: argparse.Namespace, names: str) -> dict:
    """The named options of a command, as keyword arguments of its API call."""
    return {name: getattr(args, name) for name in names.split()}


def _run_kwargs(args: argparse.Namespace) -> dict:
    """The keyword arguments every recorded run takes."""
    from racelog.store.runs import parse_tags

    return _given(
        map=args.map,
        settings=args.settings,
        seed=args.seed,
        root=args.root,
        name=args.name,
        speed_bound=args.speed_bound,
        noise=args.noise,
        replays=args.replays,
        config=args.settings_,
        config_file=args.config,
        tags=parse_tags(args.tag) or None,
    )


def cmd_eval(args: argparse.Namespace) -> int:
    """Evaluate agents on the paper's settings with shared initial states and noise, recorded."""
    kwargs = _run_kwargs(args) | _given(
        episodes=args.episodes,
        exact=args.exact,
        precision=args.precision,
        confidence=args.confidence,
        per_cell=args.per_cell or None,
    )
    kwargs["trust"] = args.trust
    print(_api().evaluate(args.agent, **kwargs).text())
    return 0


def cmd_record_dqn(args: argparse.Namespace) -> int:
    """Train DQN as in the paper, record every episode, evaluate it beside expert and optimal."""
    if args.resume is not None:
        others = [k for k, v in vars(args).items() if k in _RESUME_CONFLICTS and v not in (None, 0)]
        if others or args.map != "barto-big":
            flags = ", ".join(f"--{k.rstrip('_').replace('_', '-')}" for k in others or ["map"])
            raise RacelogError(f"--resume continues a run with its own config; drop {flags}")
        print(_api().record_dqn(resume=args.resume, root=args.root).text())
        return 0
    given = _given(
        mode=args.mode,
        episodes=args.episodes,
        num_envs=args.num_envs,
        eval_episodes=args.eval_episodes,
    )
    if args.live:
        given["live"] = args.live
    if args.seeds is not None:
        print(_api().record_seeds("record_dqn", args.seeds, **given, **_seeds_kwargs(args)).text())
        return 0
    result = _api().record_dqn(**given, **_run_kwargs(args))
    print(result.text())
    return 0


def cmd_record_sb3(args: argparse.Namespace) -> int:
    """Train a Stable-Baselines3 algorithm on the map, record every episode through
    racelog.RecordEpisodes, save `best` (the paper's rule) and `final` as SB3 files, and
    evaluate them beside expert and optimal (then: --agent RUN:best --trust)."""
    if args.live:
        raise RacelogError(
            "record sb3 has no --live view (its curves: racelog replay RUN --training)"
        )
    given = _given(algo=args.algo, mode=args.mode, timesteps=args.timesteps)
    given |= _given(eval_episodes=args.eval_episodes)
    if args.seeds is not None:
        print(_api().record_seeds("record_sb3", args.seeds, **given, **_seeds_kwargs(args)).text())
        return 0
    print(_api().record_sb3(**given, **_run_kwargs(args)).text())
    return 0


def _seeds_kwargs(args: argparse.Namespace) -> dict:
    """A recording command's keyword arguments for ``record_seeds`` (which sets the seed)."""
    if args.seed is not None:
        raise RacelogError("give --seed or --seeds, not both")
    return _run_kwargs(args)


_RESUME_CONFLICTS = [
    "live",
    "seeds",
    "mode",
    "episodes",
    "num_envs",
    "eval_episodes",
    "settings",
    "seed",
    "name",
    "tag",
    "speed_bound",
    "noise",
    "settings_",
    "config",
    "replays",
]


def cmd_record_imitation(args: argparse.Namespace) -> int:
    """Train an imitation learner on an expert data set, record it, evaluate its best snapshot."""
    given = _given(
        size=args.size,
        epochs=args.epochs,
        iterations=args.iterations,
        dagger_states=args.dagger_states,
        val_episodes=args.val_episodes,
        eval_episodes=args.eval_episodes,
    )
    if args.velocities != "reachable":
        given["velocities"] = args.velocities
    if args.live:
        given["live"] = args.live
    if args.seeds is not None:
        kwargs = given | _seeds_kwargs(args)
        result = _api().record_seeds(
            "record_imitation", args.seeds, args.learner, args.dataset, **kwargs
        )
        print(result.text())
        return 0
    result = _api().record_imitation(args.learner, args.dataset, **given, **_run_kwargs(args))
    print(result.text())
    return 0


def _velocities_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--velocities",
        choices=("reachable", "start"),
        default="reachable",
        help="how the RV recipes sample states: reachable = uniform over every state the car "
        "can reach from any start, negative velocities included (the paper's 'all possible "
        "velocities'; default); start = the RS-RV start law, velocities in {0..B-1}",
    )


def cmd_dataset(args: argparse.Namespace) -> int:
    """Generate one of the paper's expert data sets (Table 2) as Parquet plus a JSON sidecar."""
    options = _pick(args, "map size seed speed_bound noise root out velocities")
    result = _api().make_dataset(args.recipe, **options)
    print(result.text())
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    """Render recorded episodes of a run to rerun .rrd files, with the folder's shared
    layout beside them (open them with `rerun FOLDER/*.rrd FOLDER/layout.rbl`; a file named
    by --out holds its own)."""
    from racelog.views.workers import replay_pool, wants_pool

    options = _pick(args, "root phase agent setting episode where limit out compare training exact")
    with contextlib.ExitStack() as stack:
        if wants_pool(args.limit, args.out, args.compare, args.training):
            # workers start before rerun is loaded here (about 0.4 s)
            options["pool"] = stack.enter_context(replay_pool())
        from racelog.views.replay import replay  # not through racelog.api: no torch

        print(replay(args.run, **options).text())
    return 0


def cmd_watch(args: argparse.Namespace) -> int:
    """Follow a run's recorded parts into a rerun viewer (spawned, or --connect URL) until
    the run stops: its training curves and goal rate as they are written."""
    parts = _api().watch(args.run, root=args.root, connect=args.connect, poll=args.poll)
    print(f"followed run {args.run}: {parts} parts sent to the viewer; the run has stopped")
    return 0


def cmd_sql(args: argparse.Namespace) -> int:
    """DuckDB's shell over a recordings root with racelog's views loaded (runs, episodes,
    steps, metrics, exact): plain DuckDB SQL, no sandbox (the duckdb command of
    racelog[cli]). SQL on standard input runs and exits. --views prints the path of the
    shipped views.sql instead, for DuckDB from any client: in the root's folder,
    `.read PATH` (or run its statements) defines the same views."""
    if args.views:
        print(_api().views_file())
        return 0
    _api().sql_shell(args.root)
    return 0


def cmd_ui(args: argparse.Namespace) -> int:
    """Serve a local web page over a recordings root (racelog[ui]), read-only: the runs
    with filters and sorting, a run's success table beside its exact figures, training
    curves, episodes and their replays in rerun's web viewer, runs side by side, studies'
    verdicts and a SQL console. It binds 127.0.0.1 unless --host says otherwise."""
    _api().ui(args.root, host=args.host, port=args.port)
    return 0


def cmd_study(args: argparse.Namespace) -> int:
    """Run the paper's whole study on a map as parallel jobs: train every method, pick one
    agent per method on a validation seed, evaluate the picks beside expert and optimal."""
    names = "map scale seed seeds root name jobs backend ray_address resume skip methods argv"
    options = _pick(args, names)
    result = _api().study(**options, config=args.settings_, config_file=args.config)
    print(result.text())
    return 0


def cmd_config(args: argparse.Namespace) -> int:
    """Print a learner's config (every settable field, its default and what it means) as
    TOML: a starting point for --config FILE.toml, or the keys for --set KEY=VALUE."""
    print(_api().config_toml(args.learner), end="")
    return 0


def cmd_sweep(args: argparse.Namespace) -> int:
    """Train a grid of config values at several seeds, each trial a recorded run evaluated on
    the metric's setting, then the table: per grid point the mean of the metric (the `best`
    agent's goal rate) over the seeds with its 95% t-interval."""
    options = "grid seeds episodes eval_episodes metric map mode root name jobs backend"
    result = _api().sweep(args.learner, **_pick(args, f"{options} ray_address resume argv"))
    print(result.text())
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    """Write a finished study's report: report.md, report.json and PNG figures, every number
    from the SQL in queries/ over its recorded runs. Over several studies that differ only
    in their seed: the mean and 95% interval across seeds, each finding's verdict per seed
    and overall, and paired (McNemar) comparisons."""
    print(_api().report(args.study, root=args.root, out=args.out).text())
    return 0


def _duration(m: dict) -> str:
    from racelog.store.runs import run_seconds

    seconds = run_seconds(m)
    return "" if seconds is None else f"{seconds:.0f} s"


def cmd_runs(args: argparse.Namespace) -> int:
    """List the runs under a recordings root: filter, sort, and the headline goal rate of the
    run's own agent, mean over the evaluated settings: sampled_goal over its evaluation
    episodes, exact_goal the exact probability (empty where the run has none)."""
    from racelog.store.runs import headline_goal, key_config, parse_tags, recorded_phases
    from racelog.store.studies import find_runs

    # racelog.api.runs without loading the learners (a quick answer over many runs)
    options = _pick(args, "kind status study sweep since sort limit")
    runs = find_runs(args.root, tags=parse_tags(args.tag), **options)
    if not runs:
        print(f"no runs under {args.root}" + (" match" if args.kind or args.tag else ""))
        return 0
    head = f"{'run_id':<40} {'kind':<7} {'status':<11} {'train_ep':>9} {'eval_ep':>9}"
    head += f" {'sampled_goal':>12} {'exact_goal':>10} {'config':<18} {'started':<19}"
    print(f"{head} duration  tags")
    for m in runs:
        phases = recorded_phases(args.root, m)
        train, evaluated = phases.get("train", 0), phases.get("eval", 0)
        goal, p_goal = ("" if g is None else f"{g:.4f}" for g in headline_goal(m))
        tags = " ".join(f"{k}={v}" for k, v in (m.get("tags") or {}).items())
        print(
            f"{m['run_id']:<40} {m.get('kind', ''):<7} {m.get('status', ''):<11} "
            f"{train:>9} {evaluated:>9} {goal:>12} {p_goal:>10} {key_config(m):<18} "
            f"{(m.get('started_at') or '')[:19]:<19} {_duration(m):>8}  {tags}".rstrip()
        )

    for m in runs:
        if m["status"] == "corrupt":
            print(f"corrupt: {m['error']}")
        if m.get("unwritten_parts"):
            print(
                f"{m['run_id']}: {m['unwritten_parts']} parts handed over and never written; "
                f"`racelog repair {m['run_id']}` writes them"
            )
    return 0


def cmd_show(args: argparse.Namespace) -> int:
    """Show one run: manifest, config, counts, agents, files and the success table."""
    from racelog.store.queries import format_table

    run = _api().open_run(args.run, root=args.root)
    m = run.manifest
    print(f"run {run.run_id}: {run.kind}, {m.get('status')}, seed {run.seed}")
    print(f"  map       {(m.get('map') or {}).get('name')}")
    print(f"  started   {m.get('started_at')}  finished {m.get('finished_at')}")
    print(f"  commit    {(m.get('versions') or {}).get('git_commit')}")
    print(f"  counts    {m.get('counts')}")
    print(f"  tags      {run.tags or '-'}")
    print(f"  agents    {', '.join(run.agents) or '-'}")
    files, size = run.disk_usage()
    print(f"  files     {files} in {run.path} ({size / 2**20:.1f} MiB)")
    print("config:")
    sources = m.get("config_sources") or {}
    for key, value in run.settings().items():
        if key != "seed":
            print(f"  {key} = {value}" + (f"  ({sources[key]})" if key in sources else ""))
    rows = run.success()
    if rows:
        print(format_table(list(rows[0]), [tuple(r.values()) for r in rows]))
    return 0


def cmd_diff(args: argparse.Namespace) -> int:
    """Two runs side by side: the config values that differ and the goal rates of the agents
    and settings both evaluated (agents named RUN:NAME are matched by NAME)."""
    from racelog.store.queries import format_table

    d = _api().diff(args.run_a, args.run_b, root=args.root)
    print(f"config ({d.a} vs {d.b}):")
    print(format_table(["key", d.a, d.b], d.settings) if d.settings else "  the same")
    if d.goal_rates:
        print("goal rate:")
        print(format_table(["agent", "setting", d.a, d.b, "difference"], d.goal_rates))
    return 0


def cmd_tag(args: argparse.Namespace) -> int:
    """Add or change tags (KEY=VALUE) of a run that is not running."""
    from racelog.store.runs import parse_tags

    tags = _api().tag(args.run, parse_tags(args.tags), root=args.root)
    print(f"run {args.run} tags: " + " ".join(f"{k}={v}" for k, v in tags.items()))
    return 0


def cmd_rm(args: argparse.Namespace) -> int:
    """Remove a run that is not running: moved to ROOT/trash/ (kept), or deleted with --purge."""
    where = _api().remove(args.run, root=args.root, purge=args.purge)
    print(f"deleted run {args.run}" if where is None else f"moved run {args.run} to {where}")
    return 0


def cmd_catalog(args: argparse.Namespace) -> int:
    """Bring the root's catalog up to date: ROOT/.catalog, what queries read instead of
    every run folder (each run.json's stamp tells which runs changed). Runs that are still
    running are not in it: queries read them from their folders. --rebuild makes it anew
    from the run folders (after a finished run's files were edited by hand)."""
    held = _api().refresh_catalog(args.root, rebuild=args.rebuild)
    counts = ", ".join(f"{n:,} {status}" for status, n in sorted(held["by_status"].items()))
    runs = f"{held['runs']:,} run{'' if held['runs'] == 1 else 's'}"
    print(f"catalog of {runs} ({counts or 'none'}) in {held['path']}")
    return 0


def cmd_compact(args: argparse.Namespace) -> int:
    """Compact the small Parquet parts of finished runs into one file, sorted, in row
    groups of DuckDB's size; parts of half a row group or more stay as they are (a run
    does this itself when it finishes; this is for
    runs whose compaction was cut, or that never had one). Every run under the root if none
    are named; runs that have not finished are left as they are."""
    done = _api().compact(args.runs or None, root=args.root)
    for run_id, n in done.items():
        if isinstance(n, str):
            print(f"left run {run_id} as it is: {n}")
        elif n:
            print(f"compacted run {run_id}: {n} files merged or removed")
    files = sum(n for n in done.values() if not isinstance(n, str))
    runs = f"{len(done):,} run{'' if len(done) == 1 else 's'}"
    print(f"compacted {files:,} files ({runs} under {args.root})")
    return 0


def cmd_repair(args: argparse.Namespace) -> int:
    """Repair a run whose processes were killed: write the parts it had handed to its
    writer process and that were never written (left as hidden .columns-* files), complete
    run.mcap with its summary and index, and correct the counts and status in run.json.
    Refused while the run or its writer process is alive."""
    done = _api().repair(args.run, root=args.root)
    for part in done.parts_written:
        print(f"wrote the Parquet files of part {part}")
    if done.parts_logged:
        print(f"added the messages of parts {', '.join(map(str, done.parts_logged))} to run.mcap")
    if done.mcap_completed:
        print("completed run.mcap (summary and index)")
    if done.dropped:
        print(f"removed {len(done.dropped)} unusable hidden files: {', '.join(done.dropped)}")
    counts = ", ".join(f"{v:,} {k}" for k, v in done.counts.items())
    verb = "repaired" if done.changed else "nothing to repair in"
    print(f"{verb} run {done.run_id} ({done.status}; {counts})")
    return 0


def cmd_query(args: argparse.Namespace) -> int:
    """Run a query from queries/ (or SELECT statements) over a recordings root. DuckDB
    reaches only the files under the root; an unreadable Parquet part is left out with a
    warning (or, with --run, named in the error)."""
    from racelog.store.queries import (
        format_csv,
        format_json,
        format_table,
        run_query,
        sweep_variables,
    )

    variables = sweep_variables(args.root, args.name, args.sweep)
    columns, rows = run_query(
        args.name, args.root, args.run, variables=variables, unsafe=args.unsafe
    )
    if args.format == "csv":
        sys.stdout.write(format_csv(columns, rows))
    elif args.format == "json":
        print(format_json(columns, rows))
    else:
        print(format_table(columns, rows))
    return 0


def _run_args(p: argparse.ArgumentParser) -> None:
    """Options every recorded run takes."""
    p.add_argument("--map", default="barto-big", help="shipped name or path (barto-big)")
    p.add_argument(
        "--settings",
        help="comma-separated evaluation settings (all six)",
    )
    p.add_argument("--seed", type=seed_value, help="seed of the run (0)")
    p.add_argument("--root", default="recordings", help="recordings root (recordings)")
    p.add_argument("--name", help="run id to use instead of a generated one")
    p.add_argument("--tag", action="append", metavar="KEY=VALUE", help="tag the run, repeatable")
    p.add_argument("--speed-bound", type=int, help=f"B of RV ({DEFAULT_SPEED_BOUND})")
    p.add_argument("--noise", type=float, help=f"noise probability ({NOISE_PROB})")
    _config_args(p)
    p.add_argument(
        "--replays",
        type=count_value,
        default=0,
        metavar="K",
        help="write .rrd replays of the first K eval episodes per agent and setting",
    )
    p.add_argument(
        "--max-states",
        type=positive_value,
        metavar="N",
        help="largest oracle (states) to build for the expert, optimal, exact figures and "
        "action classes (default: what 80%% of the memory available holds; a bigger map "
        "is refused in one line; env RACELOG_MAX_STATES)",
    )


def _config_args(p: argparse.ArgumentParser) -> None:
    """--set and --config: any field of the run's config (see 'racelog config')."""
    p.add_argument(
        "--set",
        action="append",
        metavar="KEY=VALUE",
        dest="settings_",
        help="set a config field, repeatable (e.g. learning_rate=1e-3, eval.max_steps=500; "
        "'racelog config LEARNER' lists them); flags such as --episodes win over it",
    )
    p.add_argument("--config", metavar="FILE.toml", help="config fields from a TOML file")


def _record_args(p: argparse.ArgumentParser) -> None:
    """Options of the record commands: the run's, plus its final evaluation size."""
    _run_args(p)
    p.add_argument(
        "--eval-episodes",
        type=int,
        help="evaluation episodes per setting (10000; 0 = train only, no evaluation)",
    )
    p.add_argument(
        "--seeds",
        help="one run per seed (0-4 or 0,2,5), named NAME-sSEED and tagged seeds=NAME, then "
        "each agent's goal rate across the seeds",
    )
    p.add_argument(
        "--live",
        nargs="?",
        const=True,
        default=False,
        metavar="URL",
        help="stream the training curves and every 100th training episode to a rerun viewer "
        "while the run records: spawns one, or connects to URL (rerun+http://HOST:PORT/proxy)",
    )


def seed_value(text: str) -> int:
    """A seed from the command line (configs.check_seed's range)."""
    try:
        return configs.check_seed(int(text))
    except ValueError:
        raise argparse.ArgumentTypeError(f"a seed is an integer, got {text!r}") from None
    except RacelogError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _integer(text: str, lowest: int, too_small: str) -> int:
    """An integer from the command line, at least ``lowest`` (``too_small`` says so)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"a count is an integer, got {text!r}") from None
    if value < lowest:
        raise argparse.ArgumentTypeError(f"{too_small}, got {value}")
    return value


def count_value(text: str) -> int:
    """A count from the command line: an integer >= 0."""
    return _integer(text, 0, "a count is at least 0")


def positive_value(text: str) -> int:
    """A count from the command line that must be at least 1."""
    return _integer(text, 1, "a positive integer")


def seconds_value(text: str) -> float:
    """A positive, finite number of seconds."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"seconds are a number, got {text!r}") from None
    if not 0 < value < float("inf"):
        raise argparse.ArgumentTypeError(f"seconds are positive and finite, got {text!r}")
    return value


def empty_argument(argv: Sequence[str]) -> str | None:
    """The complaint about an empty value in ``argv`` (no racelog option takes one)."""
    for i, arg in enumerate(argv):
        if arg == "":
            before = argv[i - 1] if i and argv[i - 1].startswith("-") else None
            return f"argument {before}: an empty value" if before else "an empty argument"
        if arg.startswith("--") and arg.endswith("="):
            return f"argument {arg[:-1]}: an empty value"
    return None


class Parser(argparse.ArgumentParser):
    """argparse with racelog's errors: one line and exit 2 (the usage is one --help away)."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    from racelog.learners.configs import LEARNER_OPTIONS
    from racelog.store.queries import available as available_queries

    parser = Parser(
        prog="racelog",
        description="Run, record, query and replay learning experiments on the Racetrack "
        "benchmark (deep Q-learning vs imitation of an optimal A* expert).",
        epilog="typical use:\n"
        "  racelog record dqn --mode RS-N            train, record, evaluate (recordings/RUN_ID)\n"
        "  racelog record dagger --dataset RS-RV     imitation of the A* expert\n"
        "  racelog runs                              what has been recorded\n"
        "  racelog query success_rate                SQL in queries/ over all runs\n"
        "  racelog replay RUN_ID --episode 0         .rrd files; open with: rerun FILE layout.rbl\n"
        "'racelog COMMAND --help' explains each command.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"racelog {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    p = sub.add_parser("maps", help="list the shipped maps", description=cmd_maps.__doc__)
    p.set_defaults(func=cmd_maps)

    p = sub.add_parser(
        "map", help="show a map and its exact oracle facts", description=cmd_map.__doc__
    )
    p.add_argument("map", nargs="?", default="barto-big", help="shipped name or path (barto-big)")
    p.add_argument(
        "--setting",
        default="NS-ZV-D",
        help="setting whose initial states seed the oracle (NS-ZV-D)",
    )
    p.add_argument(
        "--speed-bound",
        type=int,
        default=DEFAULT_SPEED_BOUND,
        help="B of RV starts: velocities in {0..B-1} (5)",
    )
    p.add_argument(
        "--noise",
        type=float,
        default=NOISE_PROB,
        help="probability that the acceleration is not applied (0.1)",
    )
    p.set_defaults(func=cmd_map)

    p = sub.add_parser(
        "eval", help="evaluate agents on the six settings, recorded", description=cmd_eval.__doc__
    )
    p.add_argument(
        "--agent",
        action="append",
        required=True,
        help="agent to evaluate, repeatable: random, expert, optimal, "
        "RUN_ID:NAME (e.g. RUN_ID:best), a path to a saved NAME.pt, onnx:PATH (an ONNX "
        "model from the 15 features to 9 action values; racelog[onnx]) or sb3:PATH.zip "
        "(a Stable-Baselines3 model; racelog[sb3], with --trust); LABEL=AGENT records it "
        "under the name LABEL (e.g. dqn=RUN_ID:best)",
    )
    p.add_argument(
        "--trust",
        action="store_true",
        help="load sb3: models, whose files SB3 unpickles (this can run code they hold); "
        "the run records it",
    )
    p.add_argument(
        "--episodes", type=int, help="sampled episodes per setting (10000; 0 with --exact: none)"
    )
    p.add_argument(
        "--exact",
        action=argparse.BooleanOptionalAction,
        help="also evaluate every deterministic agent exactly on the map's Markov chain: "
        "goal, crash and timeout probabilities, expected steps and return from every "
        "initial state (table exact, query exact_success; default: on, eval.exact; off "
        "on a map too big for an oracle)",
    )
    p.add_argument(
        "--precision",
        type=float,
        metavar="EPS",
        help="statistical model checking: as many episodes per setting as make each goal "
        "and crash rate lie within EPS of its probability with probability at least "
        "--confidence (Okamoto bound; e.g. 0.01: 18,445 episodes at 0.95; query smc)",
    )
    p.add_argument(
        "--confidence",
        type=float,
        metavar="KAPPA",
        help="confidence of --precision (0.95)",
    )
    p.add_argument(
        "--per-cell",
        action="store_true",
        help="with --precision: that many episodes from every start cell of each setting, "
        "each cell estimated alone (query smc, cell_x and cell_y)",
    )
    _run_args(p)
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser(
        "record",
        help="train an agent, record everything, evaluate it",
        description="Train, record and evaluate an agent.",
    )
    rsub = p.add_subparsers(dest="learner", metavar="LEARNER", required=True)
    p = rsub.add_parser(
        "dqn", help="deep Q-learning as in the paper", description=cmd_record_dqn.__doc__
    )
    p.add_argument(
        "--mode",
        help="training mode RS-N, RS-D, NS-D, NS-N (RS-N, random starts: learns the map in "
        "minutes); the paper trains all four; from the start line (NS) on barto-big the "
        "paper's setup never meets the goal and the agent learns to stand still, while "
        "--set explore_starts=0.5 (half the training episodes start on random cells) "
        "learns",
    )
    p.add_argument("--episodes", type=int, help="training episodes (100000)")
    p.add_argument("--num-envs", type=int, help="episodes stepped together (32)")
    _record_args(p)
    p.add_argument(
        "--resume",
        metavar="RUN_ID",
        help="continue a cut DQN run under --root from its last checkpoint (written every "
        "checkpoint_every episodes), with the config it was started with; the result is "
        "that of an uninterrupted run",
    )
    p.set_defaults(func=cmd_record_dqn)

    p = rsub.add_parser(
        "sb3",
        help="a Stable-Baselines3 algorithm (PPO, DQN, A2C; racelog[sb3])",
        description=cmd_record_sb3.__doc__,
    )
    p.add_argument("--algo", help="PPO, DQN or A2C (PPO), with SB3's defaults and gamma 0.99")
    p.add_argument("--mode", help="training mode RS-N, RS-D, NS-D, NS-N (RS-N)")
    p.add_argument("--timesteps", type=int, help="training moves, SB3's total_timesteps (1000000)")
    _record_args(p)
    p.set_defaults(func=cmd_record_sb3)

    for learner, text in (
        ("lr", "logistic regression (passive imitation)"),
        ("lda", "linear discriminant analysis (passive imitation)"),
        ("mlp", "the paper's MLP on expert labels (passive imitation)"),
        ("dagger", "DAgger with the MLP (active imitation)"),
    ):
        p = rsub.add_parser(learner, help=text, description=cmd_record_imitation.__doc__)
        p.add_argument(
            "--dataset",
            required=True,
            help="data set file, or a recipe (RS-RV, NS-ZV-T, ...) to generate",
        )
        p.add_argument(
            "--size", type=int, default=100_000, help="rows when generating a recipe (100000)"
        )
        _velocities_arg(p)
        uses = LEARNER_OPTIONS[learner]  # the others are refused in one line: not listed

        def shown(option: str, text: str, uses=uses) -> str:
            return text if option in uses else argparse.SUPPRESS

        p.add_argument(
            "--epochs", type=int, help=shown("epochs", "MLP epochs / DAgger pre-training (20)")
        )
        p.add_argument("--iterations", type=int, help=shown("iterations", "DAgger iterations (20)"))
        p.add_argument(
            "--dagger-states",
            type=int,
            help=shown("dagger_states", "states DAgger collects per iteration (5000)"),
        )
        p.add_argument(
            "--val-episodes",
            type=int,
            help="validation episodes per setting for picking a snapshot (1000)",
        )
        _record_args(p)
        p.set_defaults(func=cmd_record_imitation, learner=learner)

    p = sub.add_parser(
        "replay",
        help="render recorded episodes to rerun .rrd files",
        description=cmd_replay.__doc__,
    )
    p.add_argument("run", nargs="+", help="run id (see 'racelog runs'); several with --training")
    p.add_argument("--root", default="recordings", help="recordings root (recordings)")
    p.add_argument("--phase", default="eval", help="train or eval (eval)")
    p.add_argument("--agent", help="only this agent")
    p.add_argument("--setting", help="only this setting (or training mode)")
    p.add_argument(
        "--episode", type=count_value, action="append", help="episode number (repeatable)"
    )
    p.add_argument("--where", help="extra SQL condition on episodes, e.g. \"outcome = 'crash'\"")
    p.add_argument(
        "--limit",
        type=positive_value,
        help="at most this many episodes (10; the command says how many it left out)",
    )
    p.add_argument(
        "--out",
        help="output .rrd for one episode, or a folder for several (default RUN/replays)",
    )
    p.add_argument(
        "--compare",
        nargs="+",
        metavar="[LABEL=]RUN[:AGENT]",
        help="overlay these runs' (or agents') episode on RUN's, with the expert's optimal "
        "path; traces are labelled LABEL, else by the agent's name (best, final, expert)",
    )
    p.add_argument(
        "--training",
        action="store_true",
        help="write the training curves of the run(s) into one file: a panel per quantity "
        "(return, goal rate, epsilon, loss, Q, validation scores), a colour per run",
    )
    p.add_argument(
        "--exact",
        action="store_true",
        help="write heat maps of the run's exact goal probability from each start cell at "
        "zero velocity (--setting, default RS-ZV-N), per agent beside the ceiling and the "
        "difference from it",
    )
    p.set_defaults(func=cmd_replay)

    p = sub.add_parser(
        "watch", help="follow a running run in a rerun viewer", description=cmd_watch.__doc__
    )
    p.add_argument("run", help="run id (see 'racelog runs')")
    p.add_argument("--root", default="recordings", help="recordings root (recordings)")
    p.add_argument("--connect", metavar="URL", help="a running viewer (default: spawn one)")
    p.add_argument("--poll", type=seconds_value, default=1.0, help="seconds between looks (1.0)")
    p.set_defaults(func=cmd_watch)

    p = sub.add_parser(
        "sql", help="DuckDB's shell with racelog's views over a root", description=cmd_sql.__doc__
    )
    p.add_argument("--root", default="recordings", help="recordings root (recordings)")
    p.add_argument("--views", action="store_true", help="print the path of the shipped views.sql")
    p.set_defaults(func=cmd_sql)

    p = sub.add_parser("ui", help="a web page over a recordings root", description=cmd_ui.__doc__)
    p.add_argument("--root", default="recordings", help="recordings root (recordings)")
    p.add_argument("--port", type=int, default=8765, help="port (8765)")
    p.add_argument(
        "--host", default="127.0.0.1",
        help="address to listen on (127.0.0.1; another lets anyone who reaches it read the root)",
    )  # fmt: skip
    p.set_defaults(func=cmd_ui)

    p = sub.add_parser(
        "dataset",
        help="generate an expert data set (the paper's Table 2)",
        description=cmd_dataset.__doc__,
    )
    p.add_argument("recipe", help="RS-RV, NS-ZV-T, RS-ZV-T, RS-RV-T, RS-RV-E or RS-RV-U")
    p.add_argument("--map", default="barto-big", help="shipped name or path (barto-big)")
    p.add_argument("--size", type=int, default=100_000, help="rows (100000)")
    p.add_argument("--seed", type=seed_value, default=0, help="seed (0)")
    p.add_argument("--root", default="recordings", help="default output under ROOT/datasets")
    p.add_argument("--out", help="output .parquet file (a .json sidecar goes beside it)")
    p.add_argument("--speed-bound", type=int, default=DEFAULT_SPEED_BOUND, help="B of RV (5)")
    p.add_argument("--noise", type=float, default=NOISE_PROB, help=argparse.SUPPRESS)
    _velocities_arg(p)
    p.set_defaults(func=cmd_dataset)

    p = sub.add_parser(
        "study",
        help="the paper's whole study: every method trained, picked, evaluated",
        description=cmd_study.__doc__,
        epilog="scales: paper = the paper's budgets (1e5 DQN episodes, 1e5-row data sets, "
        "1e4 evaluation episodes), small = the same pipeline with smaller budgets, smoke = a "
        "quick check of the pipeline; docs/benchmarks.md has measured times. Then: "
        "racelog report STUDY_ID --out DIR",
    )
    p.add_argument("--map", default="barto-big", help="shipped name or path (barto-big)")
    p.add_argument("--scale", default="small", help="paper, small or smoke (small)")
    p.add_argument("--seed", type=seed_value, default=0, help="seed of every run in it (0)")
    p.add_argument(
        "--seeds",
        help="one study per seed (0-4 or 0,2,5), named NAME-s0, NAME-s1, ...; "
        "'racelog report NAME' reports over them",
    )
    p.add_argument("--root", default="recordings", help="recordings root (recordings)")
    p.add_argument("--name", help="study id to use instead of a generated one")
    p.add_argument("--jobs", type=int, help="jobs in parallel (local: CPU count; ray: its CPUs)")
    p.add_argument(
        "--backend",
        choices=("local", "ray"),
        default="local",
        help="local worker processes (default) or Ray tasks",
    )
    p.add_argument("--ray-address", help="Ray cluster address (default: start a local Ray)")
    p.add_argument("--resume", metavar="STUDY_ID", help="run the jobs a stopped study is missing")
    p.add_argument(
        "--skip",
        metavar="JOB[,JOB]",
        help="training jobs not to run, e.g. dqn-NS-D,dqn-NS-N (the paper's DQN from the start "
        "line: on barto-big its agents stand still, and they take half of a paper-scale study)",
    )
    p.add_argument(
        "--method",
        dest="methods",
        action="append",
        metavar="NAME=sb3:ALGO",
        help="a method beyond the paper's, repeatable (ppo=sb3:PPO; racelog[sb3]): trained "
        "like DQN in the four modes (the scale's sb3 timesteps), picked by the same rule, "
        "evaluated and reported beside the paper's methods; the paper's claims are still "
        "judged on the paper's methods",
    )
    _config_args(p)
    p.set_defaults(func=cmd_study)

    p = sub.add_parser(
        "sweep", help="a grid of config values x seeds, tabulated", description=cmd_sweep.__doc__
    )
    p.add_argument("learner", nargs="?", default="dqn", help="dqn (the one learner swept)")
    p.add_argument(
        "--grid",
        action="append",
        metavar="KEY=V1,V2",
        help="config values to try, repeatable (e.g. learning_rate=2.5e-4,5e-4); the grid's "
        "points times the seeds are at most 1,000 trials",
    )
    p.add_argument("--seeds", default="0", help="seeds of every grid point: 0-3 or 0,2,5 (0)")
    p.add_argument("--episodes", type=int, default=100_000, help="training episodes (100000)")
    p.add_argument(
        "--eval-episodes", type=int, default=2000, help="metric episodes per trial (2000)"
    )
    p.add_argument("--metric", default="NS-ZV-N", help="evaluation setting scored (NS-ZV-N)")
    p.add_argument("--mode", default="RS-N", help="training mode (RS-N)")
    p.add_argument("--map", default="barto-big", help="shipped name or path (barto-big)")
    p.add_argument("--root", default="recordings", help="recordings root (recordings)")
    p.add_argument("--name", help="sweep id to use instead of a generated one")
    p.add_argument("--jobs", type=int, help="trials in parallel (local: CPU count; ray: its CPUs)")
    p.add_argument(
        "--backend",
        choices=("local", "ray"),
        default="local",
        help="local worker processes (default) or Ray tasks",
    )
    p.add_argument("--ray-address", help="Ray cluster address (default: start a local Ray)")
    p.add_argument("--resume", metavar="SWEEP_ID", help="run the trials a stopped sweep misses")
    p.set_defaults(func=cmd_sweep)

    p = sub.add_parser(
        "config", help="a learner's settable config as TOML", description=cmd_config.__doc__
    )
    p.add_argument("learner", help="dqn, mlp, dagger, lr, lda, eval or study")
    p.set_defaults(func=cmd_config)

    p = sub.add_parser(
        "report", help="a study's report with the paper's figures", description=cmd_report.__doc__
    )
    p.add_argument(
        "study",
        nargs="+",
        help="study id (see ROOT/studies/); several ids, or the --name of 'study --seeds', "
        "make the multi-seed report",
    )
    p.add_argument("--root", default="recordings", help="recordings root (recordings)")
    p.add_argument("--out", required=True, help="output folder for report.md and the figures")
    p.set_defaults(func=cmd_report)

    p = sub.add_parser("runs", help="list recorded runs", description=cmd_runs.__doc__)
    p.add_argument("--root", default="recordings", help="recordings root (recordings)")
    p.add_argument("--kind", choices=RUN_KINDS, help="only runs of this kind")
    p.add_argument("--status", choices=RUN_STATUSES, help="only runs with this status")
    p.add_argument("--tag", action="append", metavar="KEY=VALUE", help="only runs tagged so")
    p.add_argument("--study", help="only the runs of this study")
    p.add_argument("--sweep", help="only the trials of this sweep")
    p.add_argument(
        "--since", metavar="DATE", help="only runs started since DATE (for example 2026-12-16)"
    )
    p.add_argument(
        "--sort", default="started", help="started, run_id, kind, status, episodes or goal"
    )
    p.add_argument("--limit", type=positive_value, help="at most this many runs")
    p.set_defaults(func=cmd_runs)

    p = sub.add_parser("show", help="one run in full", description=cmd_show.__doc__)
    p.add_argument("run", help="run id")
    p.add_argument("--root", default="recordings", help="recordings root (recordings)")
    p.set_defaults(func=cmd_show)

    p = sub.add_parser("diff", help="two runs side by side", description=cmd_diff.__doc__)
    p.add_argument("run_a", help="run id")
    p.add_argument("run_b", help="run id")
    p.add_argument("--root", default="recordings", help="recordings root (recordings)")
    p.set_defaults(func=cmd_diff)

    p = sub.add_parser("tag", help="tag a run", description=cmd_tag.__doc__)
    p.add_argument("run", help="run id")
    p.add_argument("tags", nargs="+", metavar="KEY=VALUE")
    p.add_argument("--root", default="recordings", help="recordings root (recordings)")
    p.set_defaults(func=cmd_tag)

    p = sub.add_parser("rm", help="remove a run (to ROOT/trash)", description=cmd_rm.__doc__)
    p.add_argument("run", help="run id")
    p.add_argument("--root", default="recordings", help="recordings root (recordings)")
    p.add_argument("--purge", action="store_true", help="delete it instead of moving it")
    p.set_defaults(func=cmd_rm)

    p = sub.add_parser(
        "catalog", help="bring the root's catalog of runs up to date",
        description=cmd_catalog.__doc__,
    )  # fmt: skip
    p.add_argument("--root", default="recordings", help="recordings root (recordings)")
    p.add_argument("--rebuild", action="store_true", help="make it anew from the run folders")
    p.set_defaults(func=cmd_catalog)

    p = sub.add_parser(
        "compact", help="merge finished runs' small parts into one file",
        description=cmd_compact.__doc__,
    )  # fmt: skip
    p.add_argument("runs", nargs="*", metavar="RUN", help="run ids (default: every run)")
    p.add_argument("--root", default="recordings", help="recordings root (recordings)")
    p.set_defaults(func=cmd_compact)

    p = sub.add_parser(
        "repair", help="finish the files of a run whose processes were killed",
        description=cmd_repair.__doc__,
    )  # fmt: skip
    p.add_argument("run", help="run id")
    p.add_argument("--root", default="recordings", help="recordings root (recordings)")
    p.set_defaults(func=cmd_repair)

    p = sub.add_parser(
        "query", help="run a DuckDB query over recorded runs", description=cmd_query.__doc__
    )
    p.add_argument(
        "name",
        help="a query of queries/ (" + ", ".join(available_queries()) + ") or SQL text",
    )
    p.add_argument(
        "--root", default="recordings",
        help="recordings root (recordings): a folder, or a URL pyarrow reads (file://, s3://)",
    )  # fmt: skip
    p.add_argument("--run", action="append", help="restrict to this run id (repeatable)")
    p.add_argument("--sweep", help="the sweep the query 'sweep' tabulates (default: all)")
    p.add_argument(
        "--format",
        choices=("table", "csv", "json"),
        default="table",
        help="table: aligned columns, numbers rounded for reading (default); csv and json: "
        "every value exact, json as a list of row objects in strict JSON (NaN and "
        "infinities as null)",
    )
    p.add_argument(
        "--unsafe",
        action="store_true",
        help="run any SQL with DuckDB's full access (files outside the root, COPY, "
        "ATTACH, extensions); without it SQL text is SELECT statements over the root only",
    )
    p.set_defaults(func=cmd_query)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    given = list(sys.argv[1:] if argv is None else argv)
    empty = empty_argument(given)
    if empty:
        parser.error(empty)
    args = parser.parse_args(given)
    args.argv = given
    terminate_like_interrupt()  # SIGTERM closes a run as Ctrl-C does
    code = _run(args)
    # The command line's own process: a replay's workers, or a query DuckDB is still
    # winding down after Ctrl-C or SIGTERM, need no interpreter teardown.
    if argv is None and (args.command == "replay" or code in (130, 143)):
        _exit_now(code)
    return code


# commands that write under --root (or list it as folders): a URL root is refused up front
WRITES = ("eval", "record", "dataset", "study", "sweep", "tag", "rm", "catalog", "compact",
          "repair", "runs", "show", "diff", "replay", "watch", "ui")  # fmt: skip


def _run(args: argparse.Namespace) -> int:
    """A parsed command, its failures as one line and an exit code."""
    if args.command in WRITES and getattr(args, "root", None) is not None:
        from racelog.store.runs import check_local_root

        try:
            check_local_root(str(args.root), f"racelog {args.command}")
        except RacelogError as exc:
            print(f"racelog: error: {exc}", file=sys.stderr)
            return exc.exit_code
    if getattr(args, "max_states", None) is not None:  # read where an oracle is built
        os.environ["RACELOG_MAX_STATES"] = str(args.max_states)
    try:
        return int(args.func(args) or 0)
    except RacelogError as exc:  # bad input 2, a write the disk refused 1 (WriteFailed)
        print(f"racelog: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except Terminated as exc:
        print("racelog: terminated" + _next_step(exc), file=sys.stderr)
        return 143
    except KeyboardInterrupt as exc:
        print("racelog: interrupted" + _next_step(exc), file=sys.stderr)
        return 130
    except BrokenPipeError:  # the reader went away (racelog runs | head): not an error
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except OSError as exc:  # a full or read-only disk, a missing folder: one line
        where = f": {exc.filename}" if exc.filename else ""
        print(f"racelog: error: {exc.strerror or exc}{where}", file=sys.stderr)
        return 1


def _next_step(exc: BaseException) -> str:
    """'; continue with: ...' where the interrupted command left a note how to go on."""
    notes = getattr(exc, "__notes__", None)
    return f"; {notes[-1]}" if notes else ""


def _exit_now(code: int) -> None:
    """End the command line's process now that its files are written and closed: tearing
    down rerun's modules at a normal interpreter exit costs about 0.1 s, and a DuckDB
    query still winding down would abort it."""
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


if __name__ == "__main__":
    sys.exit(main())

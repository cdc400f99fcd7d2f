"""The ``racelog`` command line. Every bad input ends as one line on stderr and exit code 2."""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence

import numpy as np

from racelog import __version__
from racelog.errors import RacelogError
from racelog.physics import NOISE_PROB
from racelog.settings import DEFAULT_SPEED_BOUND, parse_setting
from racelog.track import load_map, shipped_maps


def cmd_maps(args: argparse.Namespace) -> int:
    """List the shipped maps."""
    print(f"{'name':<20} {'size':>7} {'start':>5} {'goal':>5} {'free':>5}")
    for name in shipped_maps():
        t = load_map(name)
        print(f"{name:<20} {t.height:>3}x{t.width:<3} {len(t.start_cells):>5} "
              f"{len(t.goal_cells):>5} {len(t.spawn_cells):>5}")  # fmt: skip
    return 0


def cmd_map(args: argparse.Namespace) -> int:
    """Show a map and what the exact oracle says about it."""
    from racelog.planning import UNREACHABLE, Oracle

    track = load_map(args.map)
    setting = parse_setting(args.setting, args.speed_bound, args.noise)
    print(f"{track.name}: {track.height} rows x {track.width} columns, sha256 {track.sha256[:12]}")
    print(track.render())
    t0 = time.perf_counter()
    initial = setting.initial_states(track)
    oracle = Oracle.build(track, initial, noise_prob=args.noise)
    took = time.perf_counter() - t0
    steps = oracle.steps_to_goal(initial)
    solvable = steps < UNREACHABLE
    print(f"\noracle over states reachable from {setting.name} starts ({took:.2f} s):")
    print(f"  reachable states           {oracle.n_states:,}")
    print(f"  dead states                {int(oracle.dead.sum()):,}")
    print(f"  initial states             {len(initial):,} ({int(solvable.sum()):,} can reach goal)")
    if solvable.any():
        print(f"  optimal steps from starts  min {steps[solvable].min()}, "
              f"mean {steps[solvable].mean():.2f}, max {steps[solvable].max()}")  # fmt: skip
    prob = oracle.goal_probability(initial)
    print(
        f"  max goal probability (noise {args.noise}) mean {prob.mean():.6f}, min {prob.min():.6f}"
    )
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="racelog",
        description="Run, record, query and replay learning experiments on the Racetrack "
        "benchmark (deep Q-learning vs imitation of an optimal A* expert).",
    )
    parser.add_argument("--version", action="version", version=f"racelog {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    p = sub.add_parser("maps", help="list the shipped maps", description=cmd_maps.__doc__)
    p.set_defaults(func=cmd_maps)

    p = sub.add_parser("map", help="show a map and its exact oracle facts",
                       description=cmd_map.__doc__)  # fmt: skip
    p.add_argument("map", nargs="?", default="barto-big", help="shipped name or path (barto-big)")
    p.add_argument("--setting", default="NS-ZV-D",
                   help="setting whose initial states seed the oracle (NS-ZV-D)")  # fmt: skip
    p.add_argument("--speed-bound", type=int, default=DEFAULT_SPEED_BOUND,
                   help="B of RV starts: velocities in {0..B-1} (5)")  # fmt: skip
    p.add_argument("--noise", type=float, default=NOISE_PROB,
                   help="probability that the acceleration is not applied (0.1)")  # fmt: skip
    p.set_defaults(func=cmd_map)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    np.set_printoptions(linewidth=120)
    try:
        return int(args.func(args) or 0)
    except RacelogError as exc:
        print(f"racelog: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("racelog: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())

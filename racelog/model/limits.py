"""How big a map's oracle can be, known before building it.

The oracle holds every state (x, y, vx, vy) a car reaches from the evaluation starts.
A car's speed along an axis grows by at most 1 a step and every position it passes is
on the map, so from a start speed of at most B - 1 (the speed bound B of RV starts) it
reaches speed v only if (v (v + 1) - (B - 1) B) / 2 <= extent - 1. The oracle then
holds at most (cells a car can stand on) x (2 vx + 1) x (2 vy + 1) states. Its build
peaks at about BYTES_PER_STATE bytes a state (docs/benchmarks.md, "Exact evaluation
against the number of states"); past the memory available, or ``RACELOG_MAX_STATES``,
exact work is refused in one line before anything is built.
"""

from __future__ import annotations

import math
import os

from racelog.errors import RacelogError
from racelog.model.track import GOAL, WALL, Track

BYTES_PER_STATE = 600  # the build's peak RSS over its states: 520 measured on open maps
MEMORY_SHARE = 0.8  # of the memory available when the check runs
ENV = "RACELOG_MAX_STATES"


class TooBigError(RacelogError):
    """A map whose oracle would not fit: exact work is refused."""


def top_speed(extent: int, speed_bound: int) -> int:
    """The largest speed a car can have along an axis of ``extent`` cells."""
    start = speed_bound - 1
    room = 2 * (extent - 1) + start * (start + 1)  # v (v + 1) <= room
    v = int((math.isqrt(4 * room + 1) - 1) // 2)
    return max(v, start)


def closure_bound(track: Track, speed_bound: int) -> int:
    """At most this many states in the map's oracle (see the module docstring)."""
    cells = int(((track.grid != WALL) & (track.grid != GOAL)).sum())
    vx, vy = top_speed(track.width, speed_bound), top_speed(track.height, speed_bound)
    return cells * (2 * vx + 1) * (2 * vy + 1)


def memory_available() -> int:
    """Bytes of memory available now (MemAvailable; the physical memory elsewhere)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def max_states() -> tuple[int, str]:
    """The largest oracle allowed, and where that limit comes from."""
    given = os.environ.get(ENV)
    if given:
        try:
            return int(given), f"{ENV} / --max-states"
        except ValueError:
            raise RacelogError(f"{ENV} must be a whole number of states, got {given!r}") from None
    free = memory_available()
    return int(free * MEMORY_SHARE / BYTES_PER_STATE), f"{free / 1e9:.1f} GB available"


def fits(track: Track, speed_bound: int) -> bool:
    """Would the map's oracle fit within the limit?"""
    return closure_bound(track, speed_bound) <= max_states()[0]


def check_fits(track: Track, speed_bound: int) -> None:
    """Refuse, in one line that names the way on, an oracle past the limit."""
    bound = closure_bound(track, speed_bound)
    limit, source = max_states()
    if bound <= limit:
        return
    raise TooBigError(
        f"map {track.name} ({track.height} x {track.width}) is too big for exact work: its "
        f"oracle may hold {bound:,} states (about {bound * BYTES_PER_STATE / 1e9:.1f} GB), "
        f"over the limit of {limit:,} ({source}); the expert, optimal, exact figures and "
        "action classes need it. Estimate goal and crash probabilities with "
        "--precision EPS --confidence KAPPA and agents that need no oracle, or raise "
        "--max-states"
    )

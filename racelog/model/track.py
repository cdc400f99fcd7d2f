"""Racetrack maps: parsing, validation and lookup by shipped name.

Map format (the one of the existing Racetrack tools): a first line ``dim: H W``
(rows, columns), then H lines of W characters: ``x`` wall, ``.`` free, ``s``
start, ``g`` goal. x is the column (left to right), y the row (top to bottom,
the first grid line is y = 0). Everything off the map counts as wall.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from racelog.errors import RacelogError

# Cell codes of Track.grid.
FREE, WALL, START, GOAL = 0, 1, 2, 3
CHARS = {".": FREE, "x": WALL, "s": START, "g": GOAL}

from racelog.resources import MAPS_DIR  # noqa: E402

MAP_SUFFIX = ".track"


class MapError(RacelogError):
    """A map file that cannot be used; the message names file, line and column."""


@dataclass(frozen=True, eq=False)
class Track:
    """A parsed map. ``grid[y, x]`` holds one of FREE, WALL, START, GOAL."""

    name: str
    grid: np.ndarray
    text: str = field(repr=False)

    @property
    def height(self) -> int:
        return int(self.grid.shape[0])

    @property
    def width(self) -> int:
        return int(self.grid.shape[1])

    @cached_property
    def sha256(self) -> str:
        """Hash of the map text, so runs and agents can say which map they used."""
        return hashlib.sha256(self.text.encode()).hexdigest()

    @cached_property
    def start_cells(self) -> np.ndarray:
        """(k, 2) array of (x, y) start cells in row-major order."""
        return _cells(self.grid == START)

    @cached_property
    def goal_cells(self) -> np.ndarray:
        """(k, 2) array of (x, y) goal cells in row-major order."""
        return _cells(self.grid == GOAL)

    @cached_property
    def spawn_cells(self) -> np.ndarray:
        """(k, 2) array of (x, y) cells that are neither wall nor goal (the RS starts)."""
        return _cells((self.grid == FREE) | (self.grid == START))

    @cached_property
    def rows(self) -> tuple[tuple[int, ...], ...]:
        """The grid as plain tuples, for fast scalar lookups in single-car code."""
        return tuple(tuple(int(c) for c in row) for row in self.grid)

    def cell(self, x: int, y: int) -> int:
        """Cell code at (x, y); WALL off the map."""
        if 0 <= x < self.width and 0 <= y < self.height:
            return self.rows[y][x]
        return WALL

    def is_wall(self, x: int, y: int) -> bool:
        """Wall or off the map."""
        return self.cell(x, y) == WALL

    def render(self) -> str:
        inverse = {v: k for k, v in CHARS.items()}
        return "\n".join("".join(inverse[int(c)] for c in row) for row in self.grid)


def _cells(mask: np.ndarray) -> np.ndarray:
    ys, xs = np.nonzero(mask)
    return np.stack([xs, ys], axis=1).astype(np.int64)


def parse_map(text: str, name: str = "<map>") -> Track:
    """Parse map text; raise MapError naming ``name``, line and column on any defect."""
    lines = text.splitlines()
    if not lines:
        raise MapError(f"{name}:1:1: empty map file, expected a first line 'dim: H W'")
    header = lines[0].split()
    if len(header) != 3 or header[0] != "dim:" or not all(h.isdigit() for h in header[1:]):
        raise MapError(f"{name}:1:1: expected a first line 'dim: H W', got {lines[0]!r}")
    height, width = int(header[1]), int(header[2])
    if height < 1 or width < 1:
        raise MapError(f"{name}:1:1: dimensions must be positive, got {height} x {width}")
    rows = lines[1:]
    while len(rows) > height and rows[-1].strip() == "":
        rows.pop()  # tolerate trailing blank lines
    if len(rows) != height:
        raise MapError(
            f"{name}:{len(lines) + 1 if len(rows) < height else height + 2}:1: "
            f"'dim: {height} {width}' announces {height} rows, found {len(rows)}"
        )
    grid = np.empty((height, width), dtype=np.int8)
    for y, row in enumerate(rows):
        lineno = y + 2
        row = row.rstrip("\r")
        for x, ch in enumerate(row[:width]):
            if ch not in CHARS:
                raise MapError(
                    f"{name}:{lineno}:{x + 1}: unknown character {ch!r} (allowed: x . s g)"
                )
            grid[y, x] = CHARS[ch]
        if len(row) != width:
            raise MapError(
                f"{name}:{lineno}:{min(len(row), width) + 1}: row has {len(row)} "
                f"characters, 'dim' announces {width}"
            )
    if not (grid == START).any():
        raise MapError(f"{name}:2:1: map has no start cell 's'")
    if not (grid == GOAL).any():
        raise MapError(f"{name}:2:1: map has no goal cell 'g'")
    grid.setflags(write=False)
    return Track(name=name, grid=grid, text=text)


def shipped_maps() -> list[str]:
    """Names of the maps that ship in maps/."""
    return sorted(p.stem for p in map_dirs()[-1].glob(f"*{MAP_SUFFIX}"))


def map_dirs() -> list[Path]:
    """Where shipped names are looked up: $RACELOG_MAPS (if set), then maps/."""
    dirs = [Path(d) for d in os.environ.get("RACELOG_MAPS", "").split(os.pathsep) if d]
    return [*dirs, MAPS_DIR]


def resolve_map(name_or_path: str | os.PathLike) -> Path:
    """Turn a shipped name (``barto-big``) or a path into an existing file."""
    path = Path(name_or_path)
    if path.is_file():
        return path
    for d in map_dirs():
        candidate = d / f"{name_or_path}{MAP_SUFFIX}"
        if candidate.is_file():
            return candidate
    raise MapError(
        f"{name_or_path}: no such map file or shipped map (shipped: {', '.join(shipped_maps())})"
    )


def load_map(name_or_path: str | os.PathLike) -> Track:
    """Load a map by shipped name or path; the Track's name is the shipped name or the path."""
    path = resolve_map(name_or_path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise MapError(f"{path}:1:1: cannot read map: {exc}") from None
    name = path.stem if path.parent.resolve() in {d.resolve() for d in map_dirs()} else str(path)
    return parse_map(text, name=name)


def map_summaries() -> list[dict]:
    """The shipped maps with their sizes and cell counts."""
    out = []
    for name in shipped_maps():
        t = load_map(name)
        out.append(
            {
                "name": name,
                "height": t.height,
                "width": t.width,
                "start": len(t.start_cells),
                "goal": len(t.goal_cells),
                "free": len(t.spawn_cells),
            }
        )
    return out

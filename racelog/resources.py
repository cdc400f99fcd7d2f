"""Where racelog's shipped files live: the maps and the SQL queries.

In a source checkout they are the repository's top-level ``maps/`` and
``queries/``; an installed wheel carries the same files as the packages
``racelog._maps`` and ``racelog._queries`` (pyproject.toml maps them there).
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

_SOURCE_TREE = Path(__file__).resolve().parent.parent


def _shipped(folder: str, package: str) -> Path:
    """The installed package's folder, else (racelog run from a checkout) the source tree's."""
    try:
        spec = importlib.util.find_spec(package)
    except ImportError:
        spec = None
    if spec is not None and spec.submodule_search_locations:
        return Path(next(iter(spec.submodule_search_locations)))
    return _SOURCE_TREE / folder


MAPS_DIR = _shipped("maps", "racelog._maps")
QUERIES_DIR = _shipped("queries", "racelog._queries")

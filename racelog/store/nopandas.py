"""pandas kept out of pyarrow's way: pyarrow imports pandas, where it is installed, at its
first array conversion (and at exit, when no module may start a thread, that import
fails); racelog's writers never convert to pandas."""

from __future__ import annotations

import contextlib
import importlib.abc
import sys


class _NoPandas(importlib.abc.MetaPathFinder):
    """An import finder for which pandas is not installed."""

    def find_spec(self, name, path=None, target=None):
        if name == "pandas" or name.startswith("pandas."):
            raise ImportError("pandas is hidden while replays are written")
        return None


def hide_pandas() -> _NoPandas | None:
    """pyarrow imports pandas, where it is installed, at its first array conversion and
    tries again on later ones while it is missing (0.2 s a process here, with the ray
    extra); writing replays never converts to pandas. (Replay workers call this once.)"""
    if "pandas" in sys.modules:  # imported already: nothing to save
        return None
    finder = _NoPandas()
    sys.meta_path.insert(0, finder)
    return finder


@contextlib.contextmanager
def pandas_hidden():
    """pandas hidden from this process while it writes replays (see hide_pandas)."""
    finder = hide_pandas()
    try:
        yield
    finally:
        if finder is not None:
            sys.meta_path.remove(finder)

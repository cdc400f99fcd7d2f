"""racelog: run, record, query and replay learning experiments on the Racetrack benchmark.

The Python API (racelog.api) is re-exported here: ``racelog.record_dqn(...)``,
``racelog.evaluate(...)``, ``racelog.open_run(...)`` and the rest. It loads on first use,
so importing a part of racelog (``racelog.model.track``) stays light.
"""

import importlib
import importlib.util

__version__ = "0.1.0"


def __getattr__(name: str):
    # A submodule not imported yet is not an API name: the import system loads it.
    if not name.startswith("_") and importlib.util.find_spec(f"racelog.{name}") is None:
        api = importlib.import_module("racelog.api")
        if name in api.__all__:
            return getattr(api, name)
    raise AttributeError(f"module 'racelog' has no attribute {name!r}")

"""racelog: run, record, query and replay learning experiments on the Racetrack benchmark.

The Python API (racelog.api) is re-exported here: ``racelog.record_dqn(...)``,
``racelog.evaluate(...)``, ``racelog.open_run(...)`` and the rest. It loads on first use,
so importing a part of racelog (``racelog.model.track``) stays light.
"""

import importlib
import importlib.util
import os

__version__ = "0.1.0"

# RACELOG_PORTABLE=1: numeric kernels that every x86-64 CPU has (ATen without vector code,
# MKL's compatible path), for numbers that do not depend on the CPU's vector instructions
# (docs/repeatability.md). Set before torch computes anything: here, as racelog loads.
PORTABLE_KERNELS = {"ATEN_CPU_CAPABILITY": "default", "MKL_CBWR": "COMPATIBLE"}
if os.environ.get("RACELOG_PORTABLE") == "1":
    for _key, _value in PORTABLE_KERNELS.items():
        os.environ.setdefault(_key, _value)


def __getattr__(name: str):
    # A submodule not imported yet is not an API name: the import system loads it.
    if not name.startswith("_") and importlib.util.find_spec(f"racelog.{name}") is None:
        api = importlib.import_module("racelog.api")
        if name in api.__all__:
            return getattr(api, name)
    raise AttributeError(f"module 'racelog' has no attribute {name!r}")

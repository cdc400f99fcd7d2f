"""racelog: run, record, query and replay learning experiments on the Racetrack benchmark.

The Python API (racelog.api) is re-exported here: ``racelog.record_dqn(...)``,
``racelog.evaluate(...)``, ``racelog.open_run(...)`` and the rest. It loads on first use,
so importing a part of racelog (``racelog.model.track``) stays light.
"""

__version__ = "0.1.0"

_API = (
    "DatasetResult",
    "ReplayResult",
    "ReportResult",
    "Run",
    "RunResult",
    "StudyResult",
    "evaluate",
    "make_dataset",
    "map_facts",
    "maps",
    "open_run",
    "record_dqn",
    "record_imitation",
    "replay",
    "report",
    "runs",
    "study",
)
__all__ = ["__version__", *_API]


def __getattr__(name: str):
    if name in _API:
        from racelog import api

        return getattr(api, name)
    raise AttributeError(f"module 'racelog' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)

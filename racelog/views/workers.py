"""Replay worker processes: rerun's cost per file is Python-bound, so many files are
shared between the calling process and workers. This module imports neither rerun nor
the replay code, so the command line can start the workers before it loads them."""

from __future__ import annotations

import os
import sys

from racelog.store.nopandas import hide_pandas, pandas_hidden  # noqa: F401 - used by replays

MANY = 64  # files from which writing is shared with worker processes


def default_workers() -> int:
    """Replay worker processes: one less than the CPUs, as the calling process writes too."""
    return max(1, (os.cpu_count() or 2) - 1)


def names_one_file(out) -> bool:
    """Whether a replay's ``--out`` names one .rrd file rather than a folder."""
    return out is not None and str(out).endswith(".rrd")


def wants_pool(limit: int | None, out=None, compare=None, training: bool = False) -> bool:
    """Whether a replay request may write many files (so workers are worth starting)."""
    return (limit or 0) >= MANY and not names_one_file(out) and not compare and not training


REPLAY_CODE = "racelog.views.episode_file"  # what every worker task runs, loaded by name


def replay_pool(workers: int | None = None, preload: str = REPLAY_CODE):
    """Worker processes for ``write_episodes``, started now: a caller that will write many
    files starts them before it loads rerun and selects the episodes, so the workers'
    start (a fresh interpreter importing rerun and ``preload``, the module whose tasks
    they run, about 0.5 s) overlaps that work."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    workers = workers or default_workers()
    pool = ProcessPoolExecutor(
        max_workers=workers,
        mp_context=mp.get_context("spawn"),  # rerun's threads run from its import: no fork
        initializer=_start_worker,
        initargs=(preload,),
    )
    for _ in range(workers):
        pool.submit(_ready)
    return pool


def _ready() -> None:
    """A first task: starts a worker."""


def _start_worker(preload: str) -> None:
    """A replay worker: the replay code loaded, pandas hidden (see hide_pandas), and a
    quick exit once its work is done: every file is complete when its task ends, and
    tearing down rerun's modules at a normal interpreter exit costs about 0.1 s, which
    the pool's shutdown waits for."""
    import atexit
    import importlib

    importlib.import_module(preload)  # what every task needs, loaded while idle

    hide_pandas()
    atexit.register(_exit_now)


def _exit_now() -> None:
    """Every file a task wrote is complete (written whole from memory, see
    layout.write_file), so rerun's shutdown has nothing left to do."""
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)

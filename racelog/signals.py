"""How racelog processes end on a signal: SIGTERM is handled like Ctrl-C, so a run being
recorded is flushed and closed as interrupted; a study's workers die with their parent."""

from __future__ import annotations

import ctypes
import os
import signal
import sys
import threading


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where Ctrl-C would be: the same clean-up, exit code 143."""


def _raise_terminated(signum, frame) -> None:
    raise Terminated


def terminate_like_interrupt() -> None:
    """From now on SIGTERM raises Terminated in the main thread (SIGINT's path); a call
    from another thread changes nothing (only the main thread handles signals)."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _raise_terminated)


def die_with_parent(parent_pid: int) -> None:
    """In a worker process: SIGTERM when the parent dies (Linux), and exit at once if it
    already has; SIGTERM then closes the worker's run as interrupted."""
    terminate_like_interrupt()
    if sys.platform.startswith("linux"):
        pr_set_pdeathsig = 1
        ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, signal.SIGTERM, 0, 0, 0)
    if os.getppid() != parent_pid:  # the parent died before the call above
        os._exit(143)

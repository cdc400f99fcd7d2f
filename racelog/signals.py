"""How racelog processes end on a signal: SIGTERM is handled like Ctrl-C, so a run being
recorded is flushed and closed as interrupted; a study's workers die with their parent."""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import sys
import threading
import time
from pathlib import Path


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where Ctrl-C would be: the same clean-up, exit code 143."""


# After the first SIGTERM a process has this long to close its run and exit; then (or at
# a second SIGTERM) it exits at once, so a Terminated that some library code catches
# and drops can never leave it running. A killed run's writer process completes it.
GRACE_SECONDS = 10.0
_terminating = threading.Event()


def _raise_terminated(signum, frame) -> None:
    if _terminating.is_set():
        _exit_terminated()
    _terminating.set()
    timer = threading.Timer(GRACE_SECONDS, _exit_terminated)
    timer.daemon = True
    timer.start()
    raise Terminated


def _exit_terminated() -> None:
    try:
        sys.stderr.write("racelog: terminated\n")
        sys.stderr.flush()
    finally:
        os._exit(143)


def terminate_like_interrupt() -> None:
    """From now on SIGTERM raises Terminated in the main thread (SIGINT's path), and the
    process exits GRACE_SECONDS later at the latest; a call from another thread changes
    nothing (only the main thread handles signals)."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _raise_terminated)


@contextlib.contextmanager
def deferred(signums: tuple[int, ...] = (signal.SIGINT, signal.SIGTERM)):
    """Ctrl-C and SIGTERM held until the block ends, then handled as usual: for the few
    statements that must all happen or none (a part renamed into place and counted).
    Outside the main thread nothing changes (only the main thread handles signals)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught: list[int] = []
    previous = {s: signal.signal(s, lambda signum, frame: caught.append(signum)) for s in signums}
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
        if caught:
            handler = previous[caught[0]]
            if callable(handler):
                handler(caught[0], None)
            elif handler == signal.SIG_DFL:
                signal.raise_signal(caught[0])


def die_with_parent(parent_pid: int, grace: float = 10.0) -> None:
    """In a worker process: when the parent dies, SIGTERM to this process's main thread
    (which closes its run as interrupted), and exit ``grace`` seconds later in any case.

    The kernel's parent-death signal (Linux) may reach a thread other than the main one,
    which then never wakes from a blocking read; a watcher thread therefore sends the
    signal to the main thread itself."""
    terminate_like_interrupt()
    if sys.platform.startswith("linux"):
        pr_set_pdeathsig = 1
        ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, signal.SIGTERM, 0, 0, 0)
    if os.getppid() != parent_pid:  # the parent died before the call above
        os._exit(143)
    main = threading.main_thread().ident

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(0.2)
        signal.pthread_kill(main, signal.SIGTERM)
        time.sleep(grace)
        os._exit(143)

    threading.Thread(target=watch, name="racelog-parent-watch", daemon=True).start()


def live_in_group(pgid: int) -> set[int]:
    """Pids of the live (not zombie) processes of a process group, from /proc (Linux)."""
    from pathlib import Path

    out = set()
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        if int(fields[2]) == pgid and fields[0] not in ("Z", "X"):
            out.add(int(stat.parent.name))
    return out


def kill_group(pgid: int, timeout: float = 30.0) -> set[int]:
    """SIGKILL a process group and wait until none of it is alive; what is left after
    ``timeout`` seconds. A killed process takes a moment to die: a pid still counts as
    alive (and its run as being written) until the kernel has torn it down."""
    try:
        os.killpg(pgid, signal.SIGKILL)
    except ProcessLookupError:
        return set()
    deadline = time.monotonic() + timeout
    while (left := live_in_group(pgid)) and time.monotonic() < deadline:
        time.sleep(0.05)
    return left


def process_start(pid: int) -> str | None:
    """When process ``pid`` started: this boot's id and the clock ticks from boot to its
    start, or None where /proc cannot tell. A pid reused by a later process (or after a
    reboot) gives another value."""
    try:
        boot = Path("/proc/sys/kernel/random/boot_id").read_text().strip()
        ticks = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[19]
    except (OSError, IndexError):
        return None
    return f"{boot}:{ticks}"


def pid_alive(pid: int, started: str | None = None) -> bool:
    """Whether a process of this host with that pid exists (a zombie counts as gone) and,
    given ``started`` (its ``process_start`` when it was recorded), is that same process."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:  # a process whose parent died and that no one reaped
        if Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z":
            return False
    except (OSError, IndexError):
        return True
    now = process_start(pid) if started else None
    return now is None or now == started

"""The one exception type users see as a single line: what is wrong and where."""


class RacelogError(Exception):
    """Bad input or a failed precondition; the CLI prints it as one line and exits 2."""

    exit_code = 2


class Failed(RacelogError):
    """The input was fine but the work failed (a job of a study or sweep): exit 1."""

    exit_code = 1


class WriteFailed(Failed):
    """The disk refused a write (full, read-only, gone): one line naming the file, exit 1,
    as for any other OS error."""


def first_line(exc: BaseException) -> str:
    """The first non-empty line of an exception's message (or its type's name)."""
    lines = [ln for ln in str(exc).strip().splitlines() if ln.strip()]
    return lines[0] if lines else type(exc).__name__

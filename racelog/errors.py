"""The one exception type users see as a single line: what is wrong and where."""


class RacelogError(Exception):
    """Bad input or a failed precondition; the CLI prints it as one line and exits non-zero."""


def first_line(exc: BaseException) -> str:
    """The first non-empty line of an exception's message (or its type's name)."""
    lines = [ln for ln in str(exc).strip().splitlines() if ln.strip()]
    return lines[0] if lines else type(exc).__name__

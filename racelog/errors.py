"""The one exception type users see as a single line: what is wrong and where."""


class RacelogError(Exception):
    """Bad input or a failed precondition; the CLI prints it as one line and exits non-zero."""

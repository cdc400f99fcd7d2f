"""Progress bars with rate and ETA: redrawn in place on a terminal; in a file or a pipe
(a log), one plain line at most every LOG_SECONDS and one at the end."""

from __future__ import annotations

import sys
from typing import Any

LOG_SECONDS = 30.0


class _Lines:
    """A stream for tqdm that turns its redraws (``\\r`` + bar) into whole lines."""

    def __init__(self, stream) -> None:
        self.stream = stream

    def write(self, text: str) -> None:
        text = text.replace("\r", "").strip("\n")
        if text.strip():
            self.stream.write(text + "\n")

    def flush(self) -> None:
        self.stream.flush()


def progress_bar(total: int | None, desc: str, unit: str, enabled: bool = True, **options: Any):
    """A tqdm bar on stderr (``enabled`` False: none)."""
    from tqdm import tqdm

    stream = sys.stderr
    if enabled and not stream.isatty():
        options = {"file": _Lines(stream), "mininterval": LOG_SECONDS, "ascii": True,
                   "ncols": 100, "miniters": 1, **options}  # fmt: skip
    return tqdm(total=total, desc=desc, unit=unit, disable=not enabled, **options)

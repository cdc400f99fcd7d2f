"""Checkpoints of a DQN run: the whole training state every K episodes, so a cut run
continues to the same result as an uninterrupted one.

A checkpoint is one ``.npz`` file in RUN/checkpoints/ (arrays, plus the counters, the
random generator's state and the recorder's part and message counts as JSON), written
under a unique hidden name and renamed into place; only the newest is kept. Before it is
written the recorder is flushed, so every row of the episodes it covers is on disk and
the rows recorded after it (in parts numbered above ``parts``, MCAP messages after the
first ``messages``) can be dropped on resume.
"""

from __future__ import annotations

import json
import os
import secrets
import time
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from racelog.errors import RacelogError, first_line

FOLDER = "checkpoints"


class Checkpoints:
    """A DQNTrainer callback: a checkpoint every ``every`` finished episodes."""

    def __init__(self, folder: Path, every: int, recorder=None, first_after: int = 0):
        self.folder, self.every, self.recorder = Path(folder), every, recorder
        self._next = (first_after // every + 1) * every if every > 0 else None
        self.written = 0
        self.seconds = 0.0  # time spent writing checkpoints (flushes included)

    def __call__(self, trainer, loop) -> None:
        if self._next is None or loop.done < self._next or not loop.active.any():
            return
        self._next = (loop.done // self.every + 1) * self.every
        self.save(trainer, loop)

    def save(self, trainer, loop) -> Path:
        t0 = time.perf_counter()
        extra: dict[str, Any] = {}
        if self.recorder is not None:
            self.recorder.flush()
            rec = self.recorder
            extra = {"parts": rec.parts, "counts": dict(rec.counts), "messages": rec.messages}
        meta, arrays = trainer.state(loop)
        path = write(self.folder, loop.done, meta | {"recorder": extra}, arrays)
        self.written += 1
        self.seconds += time.perf_counter() - t0
        return path


def write(folder: Path, episodes: int, meta: dict[str, Any], arrays: dict[str, np.ndarray]):
    """Write a checkpoint atomically and remove the older ones; its path."""
    folder.mkdir(exist_ok=True)
    path = folder / f"ckpt-{episodes:09d}.npz"
    tmp = folder / f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp"
    try:
        with open(tmp, "wb") as fh:
            np.savez(fh, meta=np.array(json.dumps(meta)), **arrays)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    for old in folder.glob("ckpt-*.npz"):
        if old.name < path.name:
            old.unlink(missing_ok=True)
    return path


def latest(folder: Path) -> Path | None:
    """The newest checkpoint in a folder, or None."""
    found = sorted(Path(folder).glob("ckpt-*.npz"))
    return found[-1] if found else None


def read(path: Path) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """A checkpoint's facts and arrays (no pickles); one line naming the file if it is
    truncated, tampered with or not a checkpoint."""
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files if k != "meta"}
            meta = json.loads(str(data["meta"]))
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
        raise RacelogError(f"{path}: not a readable checkpoint ({first_line(exc)})") from None
    if not isinstance(meta, dict) or not isinstance(meta.get("config"), dict):
        raise RacelogError(f"{path}: not a racelog checkpoint (no 'config')")
    if not isinstance(meta.get("recorder", {}), dict):  # a recorded run's parts and counts
        raise RacelogError(f"{path}: not a racelog checkpoint ('recorder' is not an object)")
    return meta, arrays

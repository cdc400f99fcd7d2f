"""Columns for rerun as Arrow arrays, handed to rerun's bindings in one call per entity.

An episode file is about thirty small chunks. Through rerun's archetype API each one is
built component by component in Python (about 3 ms of a 7 ms file); here the Arrow arrays
are built straight from numpy with the component types rerun's archetypes declare, and the
static styles are converted once per process. The files are the same: rerun's own reader
and `rerun rrd verify` read them (tests/test_replay.py)."""

from __future__ import annotations

from functools import cache

import numpy as np
import pyarrow as pa
import rerun as rr
from rerun import bindings

VEC2 = pa.list_(pa.field("item", pa.float32(), nullable=False), 2)
STRIP2 = pa.list_(pa.field("item", VEC2, nullable=False))  # rerun's LineStrip2D


@cache
def descriptor(archetype: type, field: str):
    """The component descriptor of an archetype's field (``rr.Points2D``, "positions")."""
    return getattr(archetype, f"descriptor_{field}")()


def vec2(points: np.ndarray, counts: np.ndarray | None = None) -> pa.ListArray:
    """Rows of 2-D vectors: one per row, or ``counts[i]`` in row i (back to back)."""
    return _rows(_points(points), len(points) if counts is None else counts)


def strips2(points: np.ndarray, lengths: np.ndarray) -> pa.ListArray:
    """One line strip per row, of ``lengths[i]`` points, the points back to back."""
    strips = pa.ListArray.from_arrays(_offsets(lengths), _points(points), type=STRIP2)
    return _rows(strips, len(lengths))


def _points(points: np.ndarray) -> pa.FixedSizeListArray:
    flat = pa.array(np.ascontiguousarray(points, dtype=np.float32).reshape(-1))
    return pa.FixedSizeListArray.from_arrays(flat, type=VEC2)


def floats(values, dtype: str = "float64", counts: np.ndarray | None = None) -> pa.ListArray:
    """One number per row, or ``counts[i]`` in row i (scalars as float64, radii float32)."""
    rows = len(values) if counts is None else counts
    return _rows(pa.array(np.asarray(values, dtype=dtype)), rows)


def vectors(values: np.ndarray) -> pa.ListArray:
    """Rows of several numbers each (an (n, k) array: k scalars a row, float64)."""
    values = np.ascontiguousarray(values, dtype=np.float64)
    return _rows(pa.array(values.reshape(-1)), np.full(len(values), values.shape[1]))


def texts(values: list[str], counts: np.ndarray | None = None) -> pa.ListArray:
    """One text per row, or ``counts[i]`` in row i (back to back)."""
    return _rows(pa.array(values, type=pa.utf8()), len(values) if counts is None else counts)


def colors(
    rgb: list[tuple[int, ...]], counts: np.ndarray | None = None, repeat: bool = False
) -> pa.ListArray:
    """RGB(A) colours packed as rerun packs them (0xRRGGBBAA): one per row, or
    ``counts[i]`` in row i (back to back); ``repeat``: the colours given, repeated in
    order to fill every row."""
    packed = [(r << 24) | (g << 16) | (b << 8) | (a[0] if a else 255) for r, g, b, *a in rgb]
    if repeat:
        packed = np.resize(np.array(packed, dtype=np.uint32), int(np.sum(counts)))
    return _rows(pa.array(packed, type=pa.uint32()), len(packed) if counts is None else counts)


def _rows(values: pa.Array, counts: int | np.ndarray) -> pa.ListArray:
    """Rows of ``counts[i]`` values each (one each if ``counts`` is a number of rows)."""
    return pa.ListArray.from_arrays(_offsets(counts), values)


def _offsets(counts: int | np.ndarray) -> pa.Array:
    if isinstance(counts, int):
        return pa.array(np.arange(counts + 1, dtype=np.int32))
    return pa.array(np.concatenate([[0], np.cumsum(counts)]).astype(np.int32))


def send(rec: rr.RecordingStream, entity: str, steps: np.ndarray, columns: dict) -> None:
    """One chunk: rows at ``steps`` of the `step` timeline, ``columns`` by descriptor."""
    bindings.send_arrow_chunk(
        entity,
        timelines={"step": pa.array(np.asarray(steps, dtype=np.int64))},
        components=columns,
        recording=rec.to_native(),
    )


def log_static(rec: rr.RecordingStream, entity: str, components: dict) -> None:
    """Static components (from ``converted``: styles and maps are converted once)."""
    bindings.log_arrow_msg(entity, components=components, static_=True, recording=rec.to_native())


def converted(archetype) -> dict:
    """An archetype's components as Arrow arrays by descriptor."""
    return {b.component_descriptor(): b.as_arrow_array() for b in archetype.as_component_batches()}

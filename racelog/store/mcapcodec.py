"""Protobuf schemas of racelog's MCAP topics, and a numpy encoder for columnar batches.

One MCAP message holds a batch of rows as packed repeated fields, so a step
costs a few bytes of memcpy, not a Python call. The schemas are registered in
every MCAP file as a FileDescriptorSet, so any protobuf-aware MCAP reader
(mcap-protobuf-support, Foxglove) decodes the messages without racelog.
"""

from __future__ import annotations

import numpy as np
from google.protobuf import descriptor_pb2

PACKAGE = "racelog"
F = descriptor_pb2.FieldDescriptorProto

# (name, kind) in field-number order; kind: str, s32 (sint32: zigzag varint, 1 byte for
# |v| < 64), u32 (uint32 varint), f32, f64, or an enum name.
STEP_FIELDS = [
    ("run_id", "str"), ("phase", "str"), ("agent", "str"), ("setting", "str"),
    ("episode", "u32"), ("step", "u32"), ("x", "s32"), ("y", "s32"), ("vx", "s32"), ("vy", "s32"),
    ("action", "u32"), ("ax", "s32"), ("ay", "s32"), ("applied_ax", "s32"), ("applied_ay", "s32"),
    ("next_x", "s32"), ("next_y", "s32"), ("next_vx", "s32"), ("next_vy", "s32"),
    ("reward", "f32"), ("outcome", "MoveOutcome"), ("action_class", "ActionClass"),
]  # fmt: skip
EPISODE_FIELDS = [
    ("run_id", "str"), ("phase", "str"), ("agent", "str"), ("setting", "str"),
    ("episode", "u32"), ("start_x", "s32"), ("start_y", "s32"), ("start_vx", "s32"),
    ("start_vy", "s32"), ("outcome", "EpisodeOutcome"), ("steps", "u32"),
    ("total_reward", "f64"), ("discounted_return", "f64"),
]  # fmt: skip
METRIC_FIELDS = [
    ("run_id", "str"), ("agent", "str"), ("metric", "str"), ("index", "s32"), ("value", "f64"),
]  # fmt: skip
EXACT_FIELDS = [
    ("run_id", "str"), ("agent", "str"), ("setting", "str"), ("start_x", "s32"),
    ("start_y", "s32"), ("start_vx", "s32"), ("start_vy", "s32"), ("weight", "f64"),
    ("p_goal", "f64"), ("p_crash", "f64"), ("p_timeout", "f64"), ("expected_steps", "f64"),
    ("expected_return", "f64"), ("expected_optimal", "f64"), ("expected_secure", "f64"),
    ("expected_fatal", "f64"), ("expected_goal_steps", "f64"),
]  # fmt: skip
ENUMS = {
    "MoveOutcome": ["MOVE_RUNNING", "MOVE_GOAL", "MOVE_CRASH"],
    "EpisodeOutcome": ["EPISODE_TIMEOUT", "EPISODE_GOAL", "EPISODE_CRASH"],
    "ActionClass": ["CLASS_OPTIMAL", "CLASS_SECURE", "CLASS_FATAL", "CLASS_NOT_COMPUTED"],
}
MESSAGES = {
    "StepBatch": STEP_FIELDS,
    "EpisodeBatch": EPISODE_FIELDS,
    "MetricBatch": METRIC_FIELDS,
    "ExactBatch": EXACT_FIELDS,
}
TOPICS = {
    "StepBatch": "/steps",
    "EpisodeBatch": "/episodes",
    "MetricBatch": "/metrics",
    "ExactBatch": "/exact",
}


def file_descriptor_set() -> bytes:
    """Serialized FileDescriptorSet holding all racelog message types."""
    fdp = descriptor_pb2.FileDescriptorProto(name="racelog.proto", package=PACKAGE, syntax="proto3")
    for name, values in ENUMS.items():
        enum = fdp.enum_type.add(name=name)
        for number, value in enumerate(values):
            enum.value.add(name=value, number=number)
    for msg_name, fields in MESSAGES.items():
        msg = fdp.message_type.add(name=msg_name)
        for number, (fname, kind) in enumerate(fields, start=1):
            f = msg.field.add(name=fname, number=number, json_name=fname)
            if kind == "str":
                f.type, f.label = F.TYPE_STRING, F.LABEL_OPTIONAL
                continue
            f.label = F.LABEL_REPEATED
            if kind in ENUMS:
                f.type, f.type_name = F.TYPE_ENUM, f".{PACKAGE}.{kind}"
            else:
                f.type = {
                    "s32": F.TYPE_SINT32,
                    "u32": F.TYPE_UINT32,
                    "f32": F.TYPE_FLOAT,
                    "f64": F.TYPE_DOUBLE,
                }[kind]
    return descriptor_pb2.FileDescriptorSet(file=[fdp]).SerializeToString()


def _varint(value: int) -> bytes:
    out = bytearray()
    while True:
        byte = value & 0x7F
        value >>= 7
        if value:
            out.append(byte | 0x80)
        else:
            out.append(byte)
            return bytes(out)


def _length_delimited(number: int, payload: bytes) -> bytes:
    return _varint(number << 3 | 2) + _varint(len(payload)) + payload


_DTYPES = {"f32": "<f4", "f64": "<f8"}


def varints(values: np.ndarray) -> bytes:
    """Protobuf varints of non-negative integers (< 2**35), all at once."""
    u = np.asarray(values)
    if len(u) == 0:
        return b""
    top = int(u.max())
    if top < 0x80:
        return u.astype(np.uint8).tobytes()
    if top < 0x4000:  # one or two bytes (episode and step numbers)
        return _two_byte_varints(u.astype(np.uint16))
    kind = np.uint32 if top < 2**32 else np.uint64  # narrower arithmetic where it fits
    u = u.astype(kind, copy=False)
    n = (top.bit_length() + 6) // 7
    shifted = [u >> kind(7 * j) for j in range(n + 1)]
    groups = np.stack([(shifted[j] & kind(0x7F)).astype(np.uint8) for j in range(n)], axis=1)
    more = np.stack([shifted[j + 1] > 0 for j in range(n)], axis=1)
    groups |= more.astype(np.uint8) << 7
    keep = np.concatenate([np.ones((len(u), 1), dtype=bool), more[:, :-1]], axis=1)
    return np.compress(keep.ravel(), groups.ravel()).tobytes()


def _two_byte_varints(u: np.ndarray) -> bytes:
    """Varints of uint16 values < 2**14: the low 7 bits (and a continuation bit), then
    the high 7 bits where they are not zero."""
    high = (u >> 7).astype(np.uint8)
    more = high != 0
    groups = np.empty((len(u), 2), dtype=np.uint8)
    groups[:, 0] = (u & 0x7F).astype(np.uint8) | (more.view(np.uint8) << 7)
    groups[:, 1] = high
    keep = np.empty((len(u), 2), dtype=bool)
    keep[:, 0], keep[:, 1] = True, more
    return np.compress(keep.ravel(), groups.ravel()).tobytes()


def zigzag(values: np.ndarray) -> np.ndarray:
    """sint32's zigzag map: 0, -1, 1, -2, ... -> 0, 1, 2, 3, ..."""
    v = np.asarray(values)
    if v.dtype.kind in "iu" and v.dtype.itemsize <= 2:  # int8/int16 columns: 32-bit is exact
        v = v.astype(np.int32)
        return ((v << 1) ^ (v >> 31)).astype(np.uint32)
    v = v.astype(np.int64)
    return ((v << 1) ^ (v >> 63)).astype(np.uint64)


def encode(message: str, values: dict) -> bytes:
    """Encode one batch message; ``values`` maps field names to a str or a 1-d array."""
    parts = []
    for number, (name, kind) in enumerate(MESSAGES[message], start=1):
        value = values.get(name)
        if value is None:
            continue
        if kind == "str":
            if value:
                parts.append(_length_delimited(number, str(value).encode()))
            continue
        arr = np.asarray(value)
        if len(arr) == 0:
            continue
        if kind in ENUMS:
            # Packed enums are varints; every code is < 128, so one byte each.
            payload = arr.astype(np.uint8).tobytes()
        elif kind == "u32":
            payload = varints(arr)
        elif kind == "s32":
            payload = varints(zigzag(arr))
        else:
            payload = np.ascontiguousarray(arr, dtype=_DTYPES[kind]).tobytes()
        parts.append(_length_delimited(number, payload))
    return b"".join(parts)

"""Tensors of a ``torch.save`` file read as numpy arrays, without importing torch.

Importing torch takes about a second, most of a short ``racelog eval``; a saved agent's
weights are a few float tensors in a zip archive. What is accepted is what torch's own
``weights_only`` loader accepts for such a file and no more: a dict of tensors rebuilt
from typed storages in little-endian order. Any other class or callable in the pickle is
refused, so a file can carry no code."""

from __future__ import annotations

import collections
import pickle
import zipfile
from pathlib import Path

import numpy as np

STORAGES = {
    "FloatStorage": np.float32,
    "DoubleStorage": np.float64,
    "HalfStorage": np.float16,
    "LongStorage": np.int64,
    "IntStorage": np.int32,
    "ShortStorage": np.int16,
    "CharStorage": np.int8,
    "ByteStorage": np.uint8,
    "BoolStorage": np.bool_,
}


class NotATensorFile(ValueError):
    """The file is not a plain torch file of tensors (or is damaged)."""


def read_tensors(path: Path) -> dict[str, np.ndarray]:
    """The tensors of a torch state_dict file, by name, as numpy arrays (copies)."""
    try:
        with zipfile.ZipFile(path) as archive:
            names = archive.namelist()
            pickles = [n for n in names if n.endswith("/data.pkl") and n.count("/") == 1]
            if len(pickles) != 1:
                raise NotATensorFile("no data.pkl in the archive")
            prefix = pickles[0].rsplit("/", 1)[0]
            order = f"{prefix}/byteorder"
            if order in names and archive.read(order).strip() != b"little":
                raise NotATensorFile("not little-endian")
            with archive.open(pickles[0]) as data:
                state = _Unpickler(data, archive, prefix).load()
    except NotATensorFile:
        raise
    except Exception as exc:  # a damaged or crafted pickle fails in many ways
        raise NotATensorFile(f"{type(exc).__name__}: {exc}"[:200]) from None
    if not isinstance(state, dict) or not all(
        isinstance(k, str) and isinstance(v, np.ndarray) for k, v in state.items()
    ):
        raise NotATensorFile("not a dict of tensors")
    return dict(state)


class _Unpickler(pickle.Unpickler):
    def __init__(self, data, archive: zipfile.ZipFile, prefix: str):
        super().__init__(data)
        self.archive, self.prefix = archive, prefix
        self.storages: dict[str, np.ndarray] = {}

    def find_class(self, module: str, name: str):
        if (module, name) == ("collections", "OrderedDict"):
            return collections.OrderedDict
        if (module, name) == ("torch._utils", "_rebuild_tensor_v2"):
            return _rebuild_tensor
        if module == "torch" and name in STORAGES:
            return STORAGES[name]
        raise NotATensorFile(f"refuses {module}.{name}")

    def persistent_load(self, pid):
        if not (isinstance(pid, tuple) and len(pid) == 5 and pid[0] == "storage"):
            raise NotATensorFile("unknown persistent id")
        _, dtype, key, _location, numel = pid
        if dtype not in STORAGES.values() or not isinstance(key, str) or not key.isdigit():
            raise NotATensorFile("unknown storage")
        if key not in self.storages:
            raw = self.archive.read(f"{self.prefix}/data/{key}")
            array = np.frombuffer(raw, dtype=np.dtype(dtype).newbyteorder("<"))
            if len(array) < int(numel):
                raise NotATensorFile(f"storage {key} is shorter than it says")
            self.storages[key] = array
        return self.storages[key]


def _rebuild_tensor(storage, offset, size, stride, requires_grad, hooks, *metadata):
    """A tensor's elements from its storage, checked to lie inside it before reading."""
    if not isinstance(storage, np.ndarray):
        raise NotATensorFile("a tensor without a storage")
    size, stride, offset = tuple(size), tuple(stride), int(offset)
    if len(size) != len(stride) or min((*size, *stride, offset), default=0) < 0:
        raise NotATensorFile("a tensor of negative size or stride")
    if any(s == 0 for s in size):
        return np.zeros(size, dtype=storage.dtype)
    last = offset + sum((n - 1) * s for n, s in zip(size, stride, strict=True))
    if last >= len(storage) or int(np.prod(size, dtype=np.float64)) > len(storage):
        raise NotATensorFile("a tensor reaching outside its storage")
    items = storage.itemsize
    view = np.lib.stride_tricks.as_strided(
        storage[offset:], shape=size, strides=[s * items for s in stride], writeable=False
    )
    return np.array(view, dtype=storage.dtype.newbyteorder("="))

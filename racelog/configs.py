"""Settable configs: dataclasses whose fields each carry a one-line ``help``, filled from
their defaults, a TOML file and ``key=value`` settings, checked, with where each value
came from.

A config is a set of named sections, each a dataclass (``dqn``, ``bc``, ``eval``, ...);
keys are ``section.field``, and a bare ``field`` means the first (the learner's) section.
"""

from __future__ import annotations

import dataclasses
import math
import os
import tomllib
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from racelog.errors import RacelogError

DEFAULT, FILE, FLAG = "default", "file", "flag"


def setting(default: Any, help: str) -> Any:  # noqa: A002 - the word users read
    """A dataclass field with its one-line description."""
    if isinstance(default, (list, dict, set)):
        return dataclasses.field(
            default_factory=lambda: type(default)(default), metadata={"help": help}
        )
    return dataclasses.field(default=default, metadata={"help": help})


def in_range(
    config: Any,
    field: str,
    lo: float | None = None,
    hi: float | None = None,
    lo_open: bool = False,
    hi_open: bool = False,
) -> None:
    """One clear error if a config field is not a finite number in its range (an unset
    optional field passes): the checks of a config's ``check``."""
    value = getattr(config, field)
    if value is None:
        return
    ok = math.isfinite(value)
    if ok and lo is not None:
        ok = value > lo if lo_open else value >= lo
    if ok and hi is not None:
        ok = value < hi if hi_open else value <= hi
    if ok:
        return
    if lo is None and hi is None:
        want = "a finite number"
    elif hi is None:
        want = "positive" if (lo, lo_open) in ((1, False), (0, True)) else f">= {lo:g}"
    else:
        low = "-inf" if lo is None else f"{lo:g}"
        want = f"in {'(' if lo_open else '['}{low}, {hi:g}{')' if hi_open else ']'}"
    raise RacelogError(f"{field} must be {want}, got {value}")


# Documented maxima of counts that cost time rather than memory: a run past them would
# not end on any machine (100,000 episodes, the paper's budget, take minutes).
MAX_EPISODES = 10**9  # training episodes of a run
MAX_TIMESTEPS = 10**11  # training moves of a run
MAX_EPOCHS = 10**6  # epochs or iterations of a learner
MAX_CONFIG_BYTES = 1 << 20  # a TOML config file
# Memory of one car in flight (state, features, noise draws, outcome, counters): an
# evaluation's peak RSS grew by 329 bytes an episode from 100,000 to 1,000,000 episodes
# of one setting (barto-small, /usr/bin/time -f %M racelog eval --agent expert ...).
CAR_BYTES = 512


def physical_memory() -> int:
    """Bytes of memory of this machine."""
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def fits_in_memory(field: str, n: int | None, bytes_each: int, what: str) -> None:
    """One clear error if ``n`` items (of option ``field``) of ``bytes_each`` bytes
    (``what`` they are) would take more than half of this machine's memory."""
    if n is None:
        return
    need, have = n * bytes_each, physical_memory()
    if need > have // 2:
        raise RacelogError(
            f"{field} {n:,} needs {_size(need)} for {what}, more than half of this machine's "
            f"{_size(have)} of memory"
        )


def _size(n: float) -> str:
    for unit in ("bytes", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if n < 1024 or unit == "PiB":
            return f"{n:.0f} {unit}" if unit == "bytes" else f"{n:.1f} {unit}"
        n /= 1024
    raise AssertionError


def describe(cls: type) -> list[tuple[str, Any, str, str]]:
    """(name, default, type name, help) of every field of a config dataclass."""
    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        default = f.default
        out.append((f.name, default, _type_name(hints[f.name]), f.metadata.get("help", "")))
    return out


def to_toml(sections: Mapping[str, type]) -> str:
    """Config sections (dataclass types) as TOML: each default under its description."""
    lines = []
    for name, cls in sections.items():
        lines.append(f"[{name}]")
        for field, default, kind, help in describe(cls):
            lines.append(f"# {help} ({kind})")
            unset = default is None  # TOML has no null: an unset field stays a comment
            lines.append(f"# {field} = (unset)" if unset else f"{field} = {_toml_value(default)}")
        lines.append("")
    return "\n".join(lines)


def parse_settings(items: list[str] | None) -> dict[str, str]:
    """``["lr=1e-3", "eval.episodes=500"]`` as a dict; one clear error for a malformed one."""
    out = {}
    for item in items or []:
        key, eq, value = item.partition("=")
        if not eq or not key.strip():
            raise RacelogError(f"--set takes KEY=VALUE, got {item!r}")
        out[key.strip()] = value.strip()
    return out


def load_file(path: str | Path) -> dict[str, Any]:
    """A TOML config file as dotted keys (``[dqn]`` ``lr = 1`` -> ``dqn.lr``)."""
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            raw = fh.read(MAX_CONFIG_BYTES + 1)
        if len(raw) > MAX_CONFIG_BYTES:
            raise RacelogError(f"{path}: a config file is at most {MAX_CONFIG_BYTES:,} bytes")
        data = tomllib.loads(raw.decode())
    except FileNotFoundError:
        raise RacelogError(f"{path}: no such config file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise RacelogError(f"{path}: cannot read the config file ({exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise RacelogError(f"{path}: not valid TOML ({exc})") from None
    out = {}
    for key, value in data.items():
        if isinstance(value, dict):
            out |= {f"{key}.{k}": v for k, v in value.items()}
        else:
            out[key] = value
    return out


def resolve(
    sections: Mapping[str, type],
    given: Mapping[str, Any] | None = None,
    file: Mapping[str, Any] | None = None,
    settings: Mapping[str, Any] | None = None,
) -> tuple[dict[str, Any], dict[str, str]]:
    """Each section's config from its defaults, then ``file``, then ``settings`` (strings
    or values), then ``given`` (keyword arguments and dedicated flags; None = not given).
    Returns the instances and, per ``section.field``, where its value came from."""
    values: dict[str, dict[str, Any]] = {s: {} for s in sections}
    sources: dict[str, str] = {}
    for source, layer in ((FILE, file), (FLAG, settings), (FLAG, given)):
        for key, raw in (layer or {}).items():
            if raw is None and layer is given:
                continue
            section, field = _locate(sections, key)
            values[section][field] = _coerce(sections[section], section, field, raw)
            sources[f"{section}.{field}"] = source
    out = {}
    for section, cls in sections.items():
        out[section] = cls(**values[section])
        if hasattr(out[section], "check"):  # ranges, before any run folder exists
            try:
                out[section].check()
            except RacelogError as exc:
                raise RacelogError(f"{section}.{exc}") from None
        for f in dataclasses.fields(cls):
            sources.setdefault(f"{section}.{f.name}", DEFAULT)
    return out, dict(sorted(sources.items()))


def _locate(sections: Mapping[str, type], key: str) -> tuple[str, str]:
    section, dot, field = key.partition(".")
    if not dot:
        section, field = next(iter(sections)), key
    cls = sections.get(section)
    names = [f.name for f in dataclasses.fields(cls)] if cls else []
    if field not in names:
        valid = [f"{s}.{f.name}" for s, c in sections.items() for f in dataclasses.fields(c)]
        raise RacelogError(f"unknown config key {key!r}: valid keys are {', '.join(valid)}")
    return section, field


def _coerce(cls: type, section: str, field: str, raw: Any) -> Any:
    """``raw`` (a string from --set, or a TOML value) as the field's type."""
    kind = typing.get_type_hints(cls)[field]
    try:
        return _as(kind, raw)
    except (TypeError, ValueError):
        raise RacelogError(
            f"config key {section}.{field} takes {_type_name(kind)}, got {raw!r}"
        ) from None


def _as(kind: Any, raw: Any) -> Any:
    args = typing.get_args(kind)
    if typing.get_origin(kind) in (typing.Union, types.UnionType):
        empty = raw is None or (isinstance(raw, str) and raw.lower() in ("none", "null", ""))
        if empty and type(None) in args:
            return None
        for arg in (a for a in args if a is not type(None)):
            return _as(arg, raw)
    if kind is bool:
        if isinstance(raw, bool):
            return raw
        if isinstance(raw, str) and raw.lower() in ("true", "yes", "1", "false", "no", "0"):
            return raw.lower() in ("true", "yes", "1")
        raise ValueError(raw)
    if kind is int:
        if isinstance(raw, bool) or (isinstance(raw, float) and not raw.is_integer()):
            raise ValueError(raw)
        if isinstance(raw, str):
            value = float(raw.replace("_", "")) if any(c in raw for c in ".eE") else int(raw)
            if isinstance(value, float) and not value.is_integer():
                raise ValueError(raw)
            return int(value)
        return int(raw)
    if kind is float:
        if isinstance(raw, bool):
            raise ValueError(raw)
        return float(raw)
    if kind is str:
        if not isinstance(raw, str):
            raise ValueError(raw)
        return raw
    if typing.get_origin(kind) in (tuple, list):
        items = raw.split(",") if isinstance(raw, str) else list(raw)
        return tuple(str(i).strip() for i in items if str(i).strip())
    raise TypeError(kind)


def _type_name(kind: Any) -> str:
    if typing.get_origin(kind) in (typing.Union, types.UnionType):
        return " or ".join(_type_name(a) for a in typing.get_args(kind))
    if typing.get_origin(kind) in (tuple, list):
        return "a list of names"
    return {int: "an integer", float: "a number", str: "text", bool: "true or false"}.get(
        kind, "none" if kind is type(None) else str(kind)
    )


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return f'"{value}"'
    if isinstance(value, (tuple, list)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    return repr(value)


MAX_SEED = 2**31 - 1  # seeds derived from a run's seed (validation, per setting) stay in int64


def check_seed(value: int) -> int:
    """A run's seed: an integer in [0, MAX_SEED]."""
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= MAX_SEED:
        raise RacelogError(f"a seed is in [0, {MAX_SEED}], got {value}")
    return value


MAX_SEEDS = 100  # runs one command starts, one per seed


def parse_seeds(text: str | int | list[int]) -> list[int]:
    """Seeds from ``0-4``, ``0,2,5`` or a list: distinct, each a valid seed, at most
    MAX_SEEDS of them."""
    if isinstance(text, int):
        return [check_seed(text)]
    if not isinstance(text, str):
        seeds = [int(s) for s in text]
    else:
        seeds = []
        try:
            for part in text.split(","):
                lo, dash, hi = part.strip().partition("-")
                if dash and int(hi) < int(lo):
                    raise ValueError
                if dash and int(hi) - int(lo) >= MAX_SEEDS:
                    raise RacelogError(f"at most {MAX_SEEDS} seeds in one command, got {text!r}")
                seeds += list(range(int(lo), int(hi) + 1)) if dash else [int(lo)]
        except ValueError:
            raise RacelogError(f"seeds are like 0-4 or 0,2,5, got {text!r}") from None
    if not seeds or len(set(seeds)) != len(seeds):
        raise RacelogError(f"seeds are distinct, like 0-4 or 0,2,5, got {text!r}")
    if len(seeds) > MAX_SEEDS:
        raise RacelogError(f"at most {MAX_SEEDS} seeds in one command, got {len(seeds)}")
    for seed in seeds:
        check_seed(seed)
    return seeds


def flatten(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """A nested config as flat ``section.key`` entries."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out |= flatten(v, f"{prefix}{k}.")
        else:
            out[f"{prefix}{k}"] = v
    return out

"""A small declarative validator: TOML tables -> frozen dataclasses, with clear errors.

Every field of a config dataclass may carry ``metadata={"range": (lo, hi), ...}``; the
loader checks types, ranges and unknown keys and reports ``file: [table].key = value: why``.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from dataclasses import MISSING, fields, is_dataclass
from typing import Any, Mapping


class ConfigError(ValueError):
    """An invalid config or scenario file; the message names the file, field and rule."""


def spec(
    default: Any = MISSING,
    *,
    lo: float | None = None,
    hi: float | None = None,
    lo_open: bool = False,
    choices: tuple[Any, ...] | None = None,
    length: int | None = None,
    doc: str = "",
) -> Any:
    """A dataclass field with validation metadata (range, choices, vector length)."""
    meta = {"lo": lo, "hi": hi, "lo_open": lo_open, "choices": choices, "length": length, "doc": doc}
    if isinstance(default, (list, dict)):
        frozen = tuple(default) if isinstance(default, list) else default
        return dataclasses.field(default_factory=lambda: frozen, metadata=meta)
    if default is MISSING:
        return dataclasses.field(metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def _range_text(meta: Mapping[str, Any]) -> str:
    lo, hi = meta.get("lo"), meta.get("hi")
    left = "(" if meta.get("lo_open") else "["
    lo_s = "-inf" if lo is None else f"{lo:g}"
    hi_s = "inf" if hi is None else f"{hi:g}"
    return f"{left}{lo_s}, {hi_s}]"


def _check_number(value: Any, meta: Mapping[str, Any], where: str, want_int: bool) -> float | int:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{where} = {value!r}: expected a number")
    if want_int and not (isinstance(value, int) or float(value).is_integer()):
        raise ConfigError(f"{where} = {value!r}: expected a whole number")
    if not math.isfinite(float(value)):
        raise ConfigError(f"{where} = {value!r}: must be finite")
    lo, hi = meta.get("lo"), meta.get("hi")
    bad_lo = lo is not None and (value <= lo if meta.get("lo_open") else value < lo)
    bad_hi = hi is not None and value > hi
    if bad_lo or bad_hi:
        raise ConfigError(f"{where} = {value!r}: out of range, allowed {_range_text(meta)}")
    return int(value) if want_int else float(value)


def _convert(value: Any, tp: Any, meta: Mapping[str, Any], where: str) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin is typing.Union or origin is types.UnionType:
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        return _convert(value, inner[0], meta, where)
    if is_dataclass(tp):
        if not isinstance(value, Mapping):
            raise ConfigError(f"{where}: expected a table, got {value!r}")
        return build(tp, value, where)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where} = {value!r}: expected true or false")
        return value
    if tp is int or tp is float:
        return _check_number(value, meta, where, want_int=tp is int)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where} = {value!r}: expected a string")
        choices = meta.get("choices")
        if choices and value not in choices:
            raise ConfigError(f"{where} = {value!r}: must be one of {', '.join(map(str, choices))}")
        return value
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where} = {value!r}: expected a list")
        length = meta.get("length")
        if length is not None and len(value) != length:
            raise ConfigError(f"{where}: expected {length} values, got {len(value)}")
        item_tp = args[0]
        item_meta = meta if typing.get_origin(item_tp) is not tuple else {"length": None}
        return tuple(_convert(v, item_tp, item_meta, f"{where}[{k}]") for k, v in enumerate(value))
    raise TypeError(f"unsupported field type {tp!r} at {where}")


def build(cls: type, data: Mapping[str, Any], where: str = "") -> Any:
    """Build dataclass ``cls`` from a mapping, validating every field; unknown keys are errors."""
    hints = typing.get_type_hints(cls)
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ConfigError(
            f"{where or '[top]'}: unknown key(s) {', '.join(unknown)}; allowed: {', '.join(sorted(known))}"
        )
    kwargs = {}
    for f in fields(cls):
        key_where = f"{where}.{f.name}" if where else f.name
        if f.name in data:
            kwargs[f.name] = _convert(data[f.name], hints[f.name], f.metadata, key_where)
        elif f.default is MISSING and f.default_factory is MISSING:
            if is_dataclass(hints[f.name]):
                kwargs[f.name] = build(hints[f.name], {}, key_where)
            else:
                raise ConfigError(f"{key_where}: required field is missing")
    obj = cls(**kwargs)
    check = getattr(obj, "validate", None)
    if check is not None:
        check(where)
    return obj


def to_plain(obj: Any) -> Any:
    """Dataclass -> plain dict/list tree (for TOML/JSON output); None values are dropped."""
    if is_dataclass(obj):
        out = {}
        for f in fields(obj):
            value = to_plain(getattr(obj, f.name))
            if value is not None:
                out[f.name] = value
        return out
    if isinstance(obj, (list, tuple)):
        return [to_plain(v) for v in obj]
    if isinstance(obj, float) and obj.is_integer():
        return float(obj)
    return obj


def deep_merge(base: Mapping[str, Any], overlay: Mapping[str, Any]) -> dict[str, Any]:
    """Recursively merge ``overlay`` into a copy of ``base`` (tables merge, values replace)."""
    out = dict(base)
    for key, value in overlay.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = value
    return out

"""Typed, strict loading of plain mappings (parsed YAML) into frozen dataclasses.

Why: every config section (and every backend's options) is a dataclass with
typed fields and defaults.  :func:`build` turns a mapping into that dataclass,
rejecting unknown keys, wrong types and failed checks with a message that names
the key path.  A dataclass may define ``check(self)`` raising :class:`Invalid`
for value rules (ranges, cross-field constraints).

Supported field types: ``bool``, ``int`` (64-bit at most), ``float`` (ints
accepted; NaN and infinities refused, for every field of every section and
backend at once), ``str``, ``Literal[...]``, ``X | None``, ``list[X]``/
``tuple[X, ...]``, ``dict[str, X]`` and nested dataclasses.

Why not a library (msgspec, pydantic): measured in ``bench/bench_config_validation.py``
and explained in the README's "Bad input" section.  In short, pydantic's import
alone costs more than the rest of a robot's start-up, and msgspec, cheap as it is,
accepts NaN and ignores unknown keys of a dataclass, so the walkers that make this
module strict would stay anyway.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import re
import types
from collections.abc import Callable, Mapping
from typing import Any, Literal, TypeVar, Union, cast, get_args, get_origin, get_type_hints

T = TypeVar("T")


class Invalid(Exception):
    """A value is wrong.  ``key`` is relative to the dataclass being checked ("" = itself)."""

    def __init__(self, key: str, message: str) -> None:
        self.key = key
        self.message = message
        super().__init__(f"{key}: {message}" if key else message)


_PLAIN_KEY = re.compile(r"[A-Za-z0-9_-]{1,64}")

INT_MIN, INT_MAX = -(2**63), 2**63 - 1
"""Every integer field is a signed 64-bit value at most: no option needs more, and a
4000-digit integer would make even printing it in an error message fail."""


def join(path: str, key: str | int) -> str:
    """Join key paths: ``join("network", "k") == "network.k"``, lists use ``[i]``."""
    if isinstance(key, int):
        return f"{path}[{key}]"
    if not key:
        return path
    return f"{path}.{key}" if path else key


def join_user(path: str, key: Any) -> str:
    """:func:`join` for a key read from a file: one that is not a plain name (a newline,
    a dot, 10 kB of text) is quoted and shortened, so a key path stays one short line."""
    text = str(key)
    if _PLAIN_KEY.fullmatch(text):
        return join(path, text)
    return f"{path}[{describe(text)}]"


def check_seconds(name: str, value: float, high: float, *, zero: bool = False) -> None:
    """A duration option: ``value`` in (0, ``high``] s, or [0, ``high``] if ``zero`` is allowed.

    Every duration and timeout a backend waits on has an upper bound, so a value that
    validates cannot stall a robot's start-up for days (``open_wait: 1e9``)."""
    low_ok = value >= 0 if zero else value > 0
    if not (low_ok and value <= high):
        span = f"[0, {high:g}]" if zero else f"(0, {high:g}]"
        raise Invalid(name, f"must be a number of seconds in {span}, got {describe(value)}")


def describe(value: Any) -> str:
    """Short repr of a user value for error messages (never fails, never long)."""
    if isinstance(value, int) and not INT_MIN <= value <= INT_MAX:
        return f"an integer of {value.bit_length()} bits"
    try:
        text = repr(value)
    except Exception:  # a value whose repr fails (e.g. nested beyond the recursion limit)
        text = f"<{type(value).__name__}>"
    return text if len(text) <= 60 else text[:57] + "..."


_SCALAR_NAMES = {
    type(None): "null",
    bool: "true or false",
    int: "an integer",
    float: "a number",
    str: "a string",
}


def _type_name(tp: Any) -> str:
    origin = get_origin(tp)
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in get_args(tp))
    if origin in (Union, types.UnionType):
        return " or ".join(_type_name(a) for a in get_args(tp))
    if origin in (list, tuple):
        return "a list"
    if origin in (dict, Mapping) or dataclasses.is_dataclass(tp):
        return "a mapping"
    return _SCALAR_NAMES.get(tp) or getattr(tp, "__name__", str(tp))


# -- converters: one per kind of type, dispatched by _convert ------------------------------


def _wrong(tp: Any, value: Any, path: str) -> Invalid:
    return Invalid(path, f"must be {_type_name(tp)}, got {describe(value)}")


def _literal(tp: Any, value: Any, path: str) -> Any:
    allowed = get_args(tp)
    if value in allowed and type(value) in {type(a) for a in allowed}:
        return value
    raise _wrong(tp, value, path)


def _union(tp: Any, value: Any, path: str) -> Any:
    args = [a for a in get_args(tp) if a is not type(None)]
    if value is None and len(args) < len(get_args(tp)):
        return None
    errors = []
    for arg in args:
        try:
            return _convert(arg, value, path)
        except Invalid as err:
            errors.append(err)
    if len(errors) == 1:
        raise errors[0]
    raise _wrong(tp, value, path)


def _sequence(tp: Any, value: Any, path: str) -> Any:
    if not isinstance(value, (list, tuple)):
        raise _wrong(tp, value, path)
    (item_tp, *_rest) = get_args(tp) or (Any,)
    items = [_convert(item_tp, v, join(path, i)) for i, v in enumerate(value)]
    return tuple(items) if get_origin(tp) is tuple else items


def _mapping(tp: Any, value: Any, path: str) -> Any:
    if not isinstance(value, Mapping):
        raise _wrong(tp, value, path)
    _key_tp, val_tp = get_args(tp) or (str, Any)
    return {str(k): _convert(val_tp, v, join_user(path, k)) for k, v in value.items()}


def _bool(tp: Any, value: Any, path: str) -> bool:
    if isinstance(value, bool):
        return value
    raise _wrong(tp, value, path)


def _int(tp: Any, value: Any, path: str) -> int:
    if not isinstance(value, int) or isinstance(value, bool):
        raise _wrong(tp, value, path)
    if not INT_MIN <= value <= INT_MAX:
        raise Invalid(path, f"must be an integer of at most 64 bits, got {describe(value)}")
    return value


def _float(tp: Any, value: Any, path: str) -> float:
    """A finite number: NaN and infinities are refused here, for every float field at once."""
    if not isinstance(value, (int, float)) or isinstance(value, bool):
        raise _wrong(tp, value, path)
    number = float(_int(int, value, path)) if isinstance(value, int) else value
    if not math.isfinite(number):
        raise Invalid(path, f"must be a finite number, got {describe(value)}")
    return number


def _str(tp: Any, value: Any, path: str) -> str:
    if isinstance(value, str):
        return value
    raise _wrong(tp, value, path)


_BY_ORIGIN: dict[Any, Callable[[Any, Any, str], Any]] = {
    Literal: _literal,
    Union: _union,
    types.UnionType: _union,
    list: _sequence,
    tuple: _sequence,
    dict: _mapping,
    Mapping: _mapping,
}
_BY_TYPE: dict[Any, Callable[[Any, Any, str], Any]] = {
    bool: _bool,
    int: _int,
    float: _float,
    str: _str,
}


def _convert(tp: Any, value: Any, path: str) -> Any:
    """``value`` checked (and, for ``float``/``tuple``, converted) as type ``tp``."""
    if tp is Any:
        return value
    if dataclasses.is_dataclass(tp):
        return build(tp, value, path)  # type: ignore[arg-type]
    converter = _BY_ORIGIN.get(get_origin(tp)) or _BY_TYPE.get(tp)
    if converter is None:
        raise TypeError(f"unsupported schema type {tp!r} at {path}")
    return converter(tp, value, path)


@functools.cache
def _fields(cls: type) -> tuple[dict[str, Any], dict[str, dataclasses.Field[Any]]]:
    """Type hints and init fields of ``cls``, resolved once (string annotations are slow)."""
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    return get_type_hints(cls), fields


def _run_check(obj: Any, path: str) -> None:
    check = getattr(obj, "check", None)
    if callable(check):
        try:
            check()
        except Invalid as err:
            raise Invalid(join(path, err.key), err.message) from None


def build(cls: type[T], data: Any, path: str = "") -> T:
    """Build dataclass ``cls`` from mapping ``data``; :class:`Invalid` names the full key path.

    ``null`` is not a mapping: a section written as ``control:`` with nothing under it (or
    ``control: null``) is refused, not taken as the defaults, as a ``null`` number would
    be; a section left out is what gives the defaults."""
    if data is None:
        raise Invalid(path, "must be a mapping, got null (leave the key out for its defaults)")
    if not isinstance(data, Mapping):
        raise Invalid(path, f"must be a mapping, got {describe(data)}")
    hints, fields = _fields(cast(type, cls))  # type[T] is hashable; mypy cannot tell
    unknown = [k for k in data if k not in fields]
    if unknown:
        known = ", ".join(sorted(fields))
        what = f"known keys: {known}" if known else "it takes no keys"
        raise Invalid(join_user(path, unknown[0]), f"unknown key ({what})")
    kwargs: dict[str, Any] = {}
    for name, field in fields.items():
        if name in data:
            kwargs[name] = _convert(hints[name], data[name], join(path, name))
        elif field.default is dataclasses.MISSING and field.default_factory is dataclasses.MISSING:
            raise Invalid(join(path, name), f"is required ({_type_name(hints[name])})")
    obj = cls(**kwargs)
    _run_check(obj, path)
    return obj


def to_plain(obj: Any) -> Any:
    """Dataclass tree -> plain JSON/YAML-able data (for logs and the swarm launcher)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [to_plain(v) for v in obj]
    if isinstance(obj, dict):
        return {str(k): to_plain(v) for k, v in obj.items()}
    return obj


__all__ = ["Invalid", "build", "check_seconds", "describe", "join", "join_user", "to_plain"]

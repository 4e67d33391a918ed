"""Typed, strict loading of plain mappings (parsed YAML) into frozen dataclasses.

Why: every config section (and every backend's options) is a dataclass with
typed fields and defaults.  :func:`build` turns a mapping into that dataclass,
rejecting unknown keys, wrong types and failed checks with a message that names
the key path.  A dataclass may define ``check(self)`` raising :class:`Invalid`
for value rules (ranges, cross-field constraints).

Supported field types: ``bool``, ``int``, ``float`` (ints accepted), ``str``,
``Literal[...]``, ``X | None``, ``list[X]``/``tuple[X, ...]``, ``dict[str, X]``
and nested dataclasses.
"""

from __future__ import annotations

import dataclasses
import types
from collections.abc import Mapping
from typing import Any, Literal, TypeVar, Union, get_args, get_origin, get_type_hints

T = TypeVar("T")


class Invalid(Exception):
    """A value is wrong.  ``key`` is relative to the dataclass being checked ("" = itself)."""

    def __init__(self, key: str, message: str) -> None:
        self.key = key
        self.message = message
        super().__init__(f"{key}: {message}" if key else message)


def join(path: str, key: str | int) -> str:
    """Join key paths: ``join("network", "k") == "network.k"``, lists use ``[i]``."""
    if isinstance(key, int):
        return f"{path}[{key}]"
    if not key:
        return path
    return f"{path}.{key}" if path else key


def describe(value: Any) -> str:
    """Short repr of a user value for error messages."""
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _type_name(tp: Any) -> str:
    origin = get_origin(tp)
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in get_args(tp))
    if origin in (Union, types.UnionType):
        return " or ".join(_type_name(a) for a in get_args(tp))
    if origin in (list, tuple):
        return "a list"
    if origin in (dict, Mapping):
        return "a mapping"
    if dataclasses.is_dataclass(tp):
        return "a mapping"
    if tp is type(None):
        return "null"
    if tp is bool:
        return "true or false"
    if tp is int:
        return "an integer"
    if tp is float:
        return "a number"
    if tp is str:
        return "a string"
    return getattr(tp, "__name__", str(tp))


def _convert(tp: Any, value: Any, path: str) -> Any:
    origin = get_origin(tp)
    if tp is Any:
        return value
    if origin is Literal:
        if value in get_args(tp) and type(value) in {type(a) for a in get_args(tp)}:
            return value
        raise Invalid(path, f"must be {_type_name(tp)}, got {describe(value)}")
    if origin in (Union, types.UnionType):
        args = get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _convert(arg, value, path)
            except Invalid as err:
                errors.append(err)
        if len(errors) == 1:
            raise errors[0]
        raise Invalid(path, f"must be {_type_name(tp)}, got {describe(value)}")
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise Invalid(path, f"must be a list, got {describe(value)}")
        (item_tp, *_rest) = get_args(tp) or (Any,)
        items = [_convert(item_tp, v, join(path, i)) for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if origin in (dict, Mapping):
        if not isinstance(value, Mapping):
            raise Invalid(path, f"must be a mapping, got {describe(value)}")
        _key_tp, val_tp = get_args(tp) or (str, Any)
        return {str(k): _convert(val_tp, v, join(path, str(k))) for k, v in value.items()}
    if dataclasses.is_dataclass(tp):
        return build(tp, value, path)  # type: ignore[arg-type]
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise Invalid(path, f"must be true or false, got {describe(value)}")
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise Invalid(path, f"must be an integer, got {describe(value)}")
    if tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        raise Invalid(path, f"must be a number, got {describe(value)}")
    if tp is str:
        if isinstance(value, str):
            return value
        raise Invalid(path, f"must be a string, got {describe(value)}")
    raise TypeError(f"unsupported schema type {tp!r} at {path}")


def build(cls: type[T], data: Any, path: str = "") -> T:
    """Build dataclass ``cls`` from mapping ``data``; :class:`Invalid` names the full key path."""
    if data is None:
        data = {}
    if not isinstance(data, Mapping):
        raise Invalid(path, f"must be a mapping, got {describe(data)}")
    hints = get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}  # type: ignore[arg-type]
    unknown = [k for k in data if k not in fields]
    if unknown:
        known = ", ".join(sorted(fields))
        raise Invalid(join(path, str(unknown[0])), f"unknown key (known keys: {known})")
    kwargs: dict[str, Any] = {}
    for name, field in fields.items():
        if name in data:
            kwargs[name] = _convert(hints[name], data[name], join(path, name))
        elif field.default is dataclasses.MISSING and field.default_factory is dataclasses.MISSING:
            raise Invalid(join(path, name), f"is required ({_type_name(hints[name])})")
    obj = cls(**kwargs)
    check = getattr(obj, "check", None)
    if callable(check):
        try:
            check()
        except Invalid as err:
            raise Invalid(join(path, err.key), err.message) from None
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


__all__ = ["Invalid", "build", "describe", "join", "to_plain"]

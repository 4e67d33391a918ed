"""Pick a body backend by name from config, importing it lazily."""

from __future__ import annotations

import importlib
import time
from collections.abc import Callable, Mapping
from typing import Any

from marabunta import schema
from marabunta.body.base import Body
from marabunta.errors import DependencyError, UsageError

BODIES: dict[str, str] = {
    "sim": "marabunta.body.sim:SimBody",
}


def names() -> list[str]:
    return sorted(BODIES)


def get_body(name: str) -> type[Body]:
    """The Body class registered as ``name`` (imported on first use)."""
    try:
        target = BODIES[name]
    except KeyError:
        raise UsageError(f"unknown body backend {name!r} (known: {', '.join(names())})") from None
    module_name, _, attr = target.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as err:
        raise DependencyError(
            f"body backend {name!r} needs the missing module {err.name!r}; install it with pip"
        ) from err
    cls: type[Body] = getattr(module, attr)
    return cls


def options_class(name: str) -> type[Any]:
    """The settings dataclass of body backend ``name`` (as the comms registry has)."""
    return get_body(name).Options


def open_body(
    name: str,
    robot_id: int,
    options: Mapping[str, Any] | Any | None = None,
    clock: Callable[[], float] = time.monotonic,
) -> Body:
    cls = get_body(name)
    if options is None or isinstance(options, Mapping):
        options = schema.build(cls.Options, options or {}, "body.settings")
    return cls(robot_id, options, clock)

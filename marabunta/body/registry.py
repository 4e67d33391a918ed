"""Body backend names -> body classes, imported lazily (:mod:`marabunta.plugins`)."""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from typing import Any

from marabunta.body.base import Body
from marabunta.plugins import GROUPS, Registry

OPTIONS_PATH = "body.settings"

BODIES: Registry[Body] = Registry(
    "body backend",
    Body,
    {
        "sim": "marabunta.body.sim:SimBody",
        "ebot": "marabunta.body.ebot:EbotBody",
    },
    OPTIONS_PATH,
    GROUPS["body"],
)

names = BODIES.names
has = BODIES.has
register = BODIES.register
get_body = BODIES.get
options_class = BODIES.options_class


def open_body(
    name: str,
    robot_id: int,
    options: Mapping[str, Any] | Any | None = None,
    clock: Callable[[], float] = time.monotonic,
    *,
    file: str = "<body>",
) -> Body:
    """Open body ``name`` for ``robot_id``; ``options`` is its Options or a mapping."""
    cls = get_body(name)
    return cls(robot_id, BODIES.build_options(name, options, file), clock)


__all__ = ["BODIES", "get_body", "has", "names", "open_body", "options_class", "register"]

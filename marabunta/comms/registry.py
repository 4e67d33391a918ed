"""Comms backend names -> bus classes, imported only when asked for (:mod:`marabunta.plugins`).

Why lazy: a robot using the ``udp`` backend must not need (or pay for importing)
the libraries of other backends, e.g. the radio's ``digi-xbee``.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping
from typing import Any

from marabunta.comms.base import OPTIONS_FILE, OPTIONS_PATH, Bus
from marabunta.plugins import GROUPS, PIP_NAMES, Registry

log = logging.getLogger(__name__)

COMMS: Registry[Bus] = Registry(
    "comms backend",
    Bus,
    {
        "udp": "marabunta.comms.udp:UdpBus",
        "virtual": "marabunta.comms.virtual:VirtualBus",
        "xbee": "marabunta.comms.xbee:XBeeBus",
    },
    OPTIONS_PATH,
    GROUPS["comms"],
)
BACKENDS = COMMS.entries
"""Backend name -> ``"module:Class"`` of its :class:`Bus` subclass."""

names = COMMS.names
has = COMMS.has
register = COMMS.register
get_backend = COMMS.get
options_class = COMMS.options_class


def open_bus(
    backend: str,
    robot_id: int,
    options: Mapping[str, Any] | Any | None = None,
    *,
    file: str | os.PathLike[str] = OPTIONS_FILE,
) -> Bus:
    """Open a bus of ``backend`` for ``robot_id``; ``options`` is its Options or a mapping."""
    cls = get_backend(backend)
    bus = cls(robot_id, COMMS.build_options(backend, options, os.fspath(file)))
    log.info("opened %s comms bus for robot %d", backend, robot_id)
    return bus


__all__ = [
    "BACKENDS",
    "COMMS",
    "PIP_NAMES",
    "get_backend",
    "has",
    "names",
    "open_bus",
    "options_class",
    "register",
]

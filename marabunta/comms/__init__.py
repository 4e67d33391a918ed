"""Comms: the wire format, authenticated frames and pluggable buses.

Data flow on a robot: ``StateSender.next(...)`` -> ``bus.send(frame)`` ... on a
neighbour ``bus.recv()`` -> ``Decoder.decode(frame)`` -> ``NeighbourTable.update``.

Buses are opened by backend name, like ``can.Bus(interface=...)``::

    from marabunta.comms import open_bus
    with open_bus("udp", robot_id=3, options={"port": 47800}) as bus:
        bus.send(frame)

Importing this package imports no backend module and no optional library;
:func:`get_backend` imports a backend when it is first asked for.
"""

from __future__ import annotations

from marabunta.comms.base import Bus
from marabunta.comms.codec import (
    FRAME_SIZE,
    Decoder,
    Encoder,
    MsgType,
    StateMessage,
    StateSender,
    encode,
    parse,
)
from marabunta.comms.keys import generate_key, load_key
from marabunta.comms.neighbours import Entry, NeighbourTable
from marabunta.comms.registry import (
    BACKENDS,
    get_backend,
    has,
    names,
    open_bus,
    options_class,
    register,
)

__all__ = [
    "BACKENDS",
    "FRAME_SIZE",
    "Bus",
    "Decoder",
    "Encoder",
    "Entry",
    "MsgType",
    "NeighbourTable",
    "StateMessage",
    "StateSender",
    "encode",
    "generate_key",
    "get_backend",
    "has",
    "load_key",
    "names",
    "open_bus",
    "options_class",
    "parse",
    "register",
]

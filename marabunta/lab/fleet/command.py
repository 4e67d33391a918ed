"""Broadcast START/STOP commands to the swarm over its own comms (the lab's radio or LAN).

The laptop opens a bus of the swarm's backend (``comms:`` in the inventory), as
issuer ``issuer`` (not a robot id), and sends each command ``repeat`` times:
a lossy medium drops frames, and a robot treats repeats of one command as one.

Commands go where every robot hears them, idle or running (:func:`command_settings`):
with UDP per-sender groups, to the base group that every robot joins (the issuer has
no per-sender group: 0xFFFE is past any group's range); over XBee DigiMesh, as a
broadcast of the mesh's full radius (unless the inventory sets ``broadcast_radius``),
so robots out of the lab radio's direct range hear them too.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from marabunta.comms import registry
from marabunta.comms.codec import Command, CommandSender, Signer

log = logging.getLogger(__name__)

DEFAULT_ISSUER = 0xFFFE
REPEAT = 5
INTERVAL = 0.2  # s between repeats


def command_settings(backend: str, settings: Mapping[str, Any]) -> dict[str, Any]:
    """The lab's bus settings for commands: what reaches every robot (module docstring)."""
    if backend == "udp":
        from marabunta.comms.udp import command_options

        return command_options(dict(settings))
    if backend == "xbee":
        return {"broadcast_radius": 0, **settings}
    return dict(settings)


def broadcast(
    commands: Sequence[Command] | Callable[[], Sequence[Command]],
    *,
    key: bytes,
    signer: Signer,
    backend: str,
    settings: Mapping[str, Any],
    issuer: int = DEFAULT_ISSUER,
    repeat: int = REPEAT,
    interval: float = INTERVAL,
    sleep: Callable[[float], None] = time.sleep,
    wall_ns: Callable[[], int] = time.time_ns,
) -> int:
    """Send each command ``repeat`` times over a fresh bus; return the frames sent.

    ``commands`` may be a function that makes them once the bus is open: a start time
    "in 2 s" is then counted from when the frames can go out, not from before the
    imports and the bus's set-up (over a second on a busy machine).  ``signer`` is the lab
    key (:func:`marabunta.comms.labkey.load_lab_key`), ``key`` the swarm key; ``wall_ns``
    stamps the frames (the mock swarm's accelerated clock)."""
    sender = CommandSender(key, issuer, signer, wall_ns=wall_ns)
    sent = 0
    with registry.open_bus(backend, issuer, command_settings(backend, settings)) as bus:
        if callable(commands):
            commands = commands()
        for n in range(repeat):
            for cmd in commands:
                bus.send(sender.frame(cmd))
                sent += 1
            if n + 1 < repeat:
                sleep(interval)
        log.info("sent %d command frames (%s)", sent, bus.stats)
    return sent


__all__ = ["DEFAULT_ISSUER", "broadcast", "command_settings"]

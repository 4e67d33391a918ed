"""Test helpers: emulated XBee modules on real ptys, and what opens them, closed in order.

Devices and buses are closed before their emulator stops (otherwise digi-xbee's
reader thread is left on a dead port).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any

from marabunta.comms.xbee import XBeeBus, XBeeOptions
from marabunta.emulators.xbee import ChannelConfig, ModuleConfig, XBeeEmulator


class Lab:
    """Owns emulators and whatever was opened on them; :meth:`close` in the right order."""

    def __init__(self) -> None:
        self.emulators: list[XBeeEmulator] = []
        self._closers: list[Callable[[], None]] = []

    def radios(
        self,
        count: int = 0,
        module: ModuleConfig | None = None,
        channel: ChannelConfig | None = None,
        modules: Sequence[ModuleConfig] = (),
    ) -> XBeeEmulator:
        emu = XBeeEmulator(count, module, channel, modules=modules).start()
        self.emulators.append(emu)
        return emu

    def bus(self, robot_id: int, port: str, **settings: Any) -> XBeeBus:
        bus = XBeeBus(robot_id, XBeeOptions(port=port, **settings))
        self._closers.append(bus.close)
        return bus

    def device(self, port: str, kind: Any = None, baud: int = 115200, **kwargs: Any) -> Any:
        """An opened digi-xbee device (DigiMeshDevice unless ``kind`` says otherwise)."""
        if kind is None:
            from digi.xbee.devices import DigiMeshDevice as kind
        device = kind(port, baud, **kwargs)
        self._closers.append(device.close)
        device.open()
        return device

    def close(self) -> None:
        for closer in reversed(self._closers):
            closer()
        self._closers.clear()
        for emu in self.emulators:
            emu.stop()
        self.emulators.clear()

    def __enter__(self) -> Lab:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def wait_for(predicate: Callable[[], bool], timeout: float = 10.0, poll: float = 0.02) -> bool:
    """Poll ``predicate`` until true or ``timeout`` (generous: CI machines are busy)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(poll)
    return predicate()


def drain(bus: XBeeBus) -> list[tuple[bytes, float | None]]:
    """Every frame queued on ``bus`` now."""
    out = []
    while (got := bus.recv_timed(0.0)) is not None:
        out.append(got)
    return out


def reference_split(frame: bytes, np_: int, msg_id: int) -> list[bytes]:
    """The radio payloads of ``frame``, packed by hand from docs/xbee.md (not by the code
    under test): the frame itself if it fits NP, else fragments of 0xF1, msg_id (u16
    little-endian), index, count, then NP - 5 bytes of the frame (the last chunk shorter)."""
    if len(frame) <= np_:
        return [frame]
    size = np_ - 5
    count = -(-len(frame) // size)
    return [
        bytes([0xF1, msg_id & 0xFF, msg_id >> 8, i, count]) + frame[i * size : i * size + size]
        for i in range(count)
    ]

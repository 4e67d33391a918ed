"""The eBot link's bytes and its opening: the port, the handshake, the waits between them.

:class:`Link` moves an open port's bytes (through its file descriptor where it has one,
see ``driver``); :class:`LinkOpener` opens the port and does the eBot API's handshake
(``<<1?`` until the robot names itself, ``<<1E``, ``<<1O``, ``F``), which the driver does
once in ``connect`` and again on every reconnection.  Waits are on the driver's clock and
end early when the driver closes.
"""

from __future__ import annotations

import errno
import os
import select
import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

import serial

from marabunta import files
from marabunta.body.ebot import protocol
from marabunta.body.ebot.protocol import LineSplitter
from marabunta.errors import BodyError, DeviceUnavailable

if TYPE_CHECKING:
    from marabunta.body.ebot.driver import DriverConfig

ENABLE_ATTEMPTS = 3
"""Requests of ``<<1E`` before the start-up gives up, each waiting ``enable_wait``."""


class HandshakeError(DeviceUnavailable):
    """The device did not answer the eBot handshake."""


class Link:
    """An open port's bytes: its file descriptor if it has one, else pyserial's calls."""

    def __init__(self, ser: serial.Serial) -> None:
        self.ser = ser
        try:
            self.fd: int | None = ser.fileno()
        except (AttributeError, NotImplementedError, serial.SerialException, OSError):
            self.fd = None
        if self.fd is not None:
            self._poll = select.poll()  # registered once: cheaper per read than select()
            self._poll.register(self.fd, select.POLLIN)

    def read(self, timeout: float) -> bytes:
        """What arrives within ``timeout`` real seconds (b"" if nothing); OSError when the
        device is gone."""
        fd = self.fd
        if fd is None:
            data = self.ser.read(1)
            waiting = self.ser.in_waiting if data else 0
            return data + self.ser.read(waiting) if waiting else data
        if not self._poll.poll(timeout * 1e3):  # ms; POLLHUP/POLLERR wake it too
            return b""
        try:
            data = os.read(fd, 4096)
        except BlockingIOError:
            return b""
        if not data:  # readable but empty: the other end is gone
            raise OSError(errno.EIO, "device disconnected")
        return data

    def write(self, data: bytes) -> None:
        if self.fd is None:
            self.ser.write(data)
        elif os.write(self.fd, data) != len(data):
            raise OSError(errno.EAGAIN, "short write: the device is not reading")

    def close(self) -> None:
        self.ser.close()


class LinkOpener:
    """Opens a driver's port and shakes hands with the robot; ``closing`` cuts every wait short."""

    def __init__(
        self, config: DriverConfig, clock: Callable[[], float], closing: threading.Event
    ) -> None:
        self.config = config
        self.clock = clock
        self._closing = closing

    def sleep(self, seconds: float) -> None:
        """Wait ``seconds`` of clock time (in real slices of at most 5 ms: the clock may be
        accelerated)."""
        end = self.clock() + seconds
        while not self._closing.is_set() and (left := end - self.clock()) > 0:
            time.sleep(min(0.005, left))

    def open(self) -> serial.Serial:
        """Open the port: DeviceUnavailable (exit 75) if it is missing or busy, BodyError
        (exit 2) if what the path names is no serial device, which no retry can fix."""
        c = self.config
        if "://" not in c.port:  # a device path, not a pyserial URL
            try:
                files.check_serial_device(c.port)
            except files.FileProblem as err:
                raise BodyError(f"eBot port {c.port} {err}", key="port") from None
        try:
            ser = serial.serial_for_url(
                c.port, baudrate=c.baudrate, timeout=c.poll, write_timeout=c.write_timeout
            )
        except (serial.SerialException, OSError, ValueError) as err:
            if files.not_a_terminal(err):
                raise BodyError(
                    f"eBot port {c.port} is not a serial device (not a terminal)", key="port"
                ) from err
            inner = err.__context__ if isinstance(err.__context__, OSError) else err
            why = getattr(inner, "strerror", None) or (str(inner).splitlines() or ["?"])[0]
            raise DeviceUnavailable(
                f"eBot port {c.port} cannot be opened: {why}", key="port"
            ) from err
        return ser

    def read_until(
        self, link: Link, deadline: float, want: Callable[[bytes], bool]
    ) -> bytes | None:
        """Read lines until one satisfies ``want`` or the clock passes ``deadline``."""
        splitter = LineSplitter(self.config.max_line)
        while self.clock() < deadline and not self._closing.is_set():
            data = link.read(self.config.poll)
            for line in splitter.feed(data):
                if isinstance(line, bytes) and want(line):
                    return line
        return None

    def handshake(self, link: Link) -> str:
        """The eBot API's handshake; returns the robot's identity line."""
        c = self.config
        ident = None
        for _ in range(c.handshake_attempts):
            link.write(protocol.QUERY)
            deadline = self.clock() + c.handshake_interval
            ident = self.read_until(link, deadline, protocol.is_identity)
            if ident is not None or self._closing.is_set():
                break
        if ident is None:
            raise HandshakeError(
                f"eBot on {c.port} did not answer the handshake within "
                f"{c.handshake_limit:g} s ({c.handshake_attempts} queries)",
                key="port",
            )
        # <<1E is asked again if its reply is late, as the query is: the robot enables its
        # sensors once however often it is asked, and a reply lost on the link (or a firmware
        # slow to answer on a busy computer) would otherwise fail the start-up
        for _ in range(ENABLE_ATTEMPTS):
            link.write(protocol.ENABLE)
            deadline = self.clock() + c.enable_wait
            if self.read_until(link, deadline, protocol.is_enable_reply) is not None:
                break
            if self._closing.is_set():
                break
        else:
            raise HandshakeError(
                f"eBot on {c.port} did not confirm <<1E within {c.enable_wait} s "
                f"({ENABLE_ATTEMPTS} requests)",
                key="port",
            )
        link.write(protocol.OPEN)
        self.sleep(c.open_wait)
        link.write(protocol.FLUSH)
        self.sleep(c.flush_wait)
        link.ser.reset_input_buffer()
        link.ser.reset_output_buffer()
        return ident.decode("ascii", "replace").strip()

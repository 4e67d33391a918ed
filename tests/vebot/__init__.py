"""The emulated eBot on a virtual clock, served to the real driver through a pyserial URL.

The firmware emulator (:class:`~marabunta.emulators.ebot.EmulatedEbot`: its
protocol, physics and sensors, unmodified) runs without its pty and without its host's
thread.  The ``ebot`` body's driver, localiser and heading loop open ``vebot://NAME``
(:mod:`vebot.protocol_vebot`) as they would a device: what the driver writes reaches the
firmware at once, at the virtual instant it was written, and it reads the firmware's
output.  Both share one :class:`~marabunta.runtime.clock.ManualClock`.

Time moves in two ways.  While the body opens (handshake, gyro calibration), a thread
lets it run freely, a few times faster than real time (:meth:`VirtualEbot.free_running`).
Then :meth:`VirtualEbot.sample` moves it in lock step: to the next stream line, which
it hands to the driver, and it returns once the driver's reader has handled that line
(localised it, run the heading loop, written the wheel command) and waits for the next.
So a command sent in answer to a sample reaches the firmware at the sample's own instant
(the link adds no delay: the loop's delay is the firmware's documented latency), every
run is the same to the bit, and a 60 s drive takes as long as its computation.
"""

from __future__ import annotations

import contextlib
import itertools
import threading
import time
from collections.abc import Iterator
from typing import Any

import serial

from marabunta.emulators.ebot import EmulatedEbot, FirmwareOptions
from marabunta.runtime.clock import ManualClock

if __name__ not in serial.protocol_handler_packages:
    serial.protocol_handler_packages.append(__name__)  # vebot://NAME opens a VirtualEbot

LINKS: dict[str, VirtualEbot] = {}
_names = itertools.count(1)
STEP_TIMEOUT = 30.0  # real s for the reader to handle one line (a stuck reader fails)


class VirtualEbot:
    """One emulated eBot on a virtual clock; ``url`` is its port for the ``ebot`` body."""

    def __init__(self, options: FirmwareOptions, start: float = 100.0) -> None:
        self.clock = ManualClock(start=start)
        self.bot = EmulatedEbot(options, self.clock)
        self.bot.close_pty()  # its output stays in bot.outbuf, for read()
        self.cond = threading.Condition(self.bot.lock)
        self.idle = False  # the reader waits in read() with nothing left to read
        self.closed = False
        self.name = str(next(_names))
        self.url = f"vebot://{self.name}"
        LINKS[self.name] = self

    # -- the serial port's side (the driver's threads) -------------------------------------
    def read(self, size: int, timeout: float | None) -> bytes:
        end = None if timeout is None else time.monotonic() + timeout
        with self.cond:
            while not self.bot.outbuf:
                self.idle = True
                self.cond.notify_all()
                left = None if end is None else end - time.monotonic()
                if self.closed or (left is not None and left <= 0):
                    return b""
                self.cond.wait(left)
            self.idle = False
            data = bytes(self.bot.outbuf[:size])
            del self.bot.outbuf[:size]
            return data

    def pending(self) -> int:
        with self.cond:
            return len(self.bot.outbuf)

    def write(self, data: bytes) -> int:
        with self.cond:
            self.bot.feed(bytes(data), self.bot.now())  # received the instant it is sent
            self.cond.notify_all()
        return len(data)

    def reset_input(self) -> None:
        with self.cond:
            self.bot.outbuf.clear()

    # -- the test's side ----------------------------------------------------------------
    @contextlib.contextmanager
    def free_running(self, rate: float = 5.0, step: float = 0.005) -> Iterator[None]:
        """Let virtual time run at ``rate`` × real time (while the body opens)."""
        stop = threading.Event()

        def run() -> None:
            while not stop.is_set():
                with self.cond:
                    self.clock.advance(step)
                    self.bot.service(self.bot.now())
                    self.cond.notify_all()
                time.sleep(step / rate)

        thread = threading.Thread(target=run, name="vebot-free", daemon=True)
        thread.start()
        try:
            yield
        finally:
            stop.set()
            thread.join()

    def _await_idle(self) -> None:
        end = time.monotonic() + STEP_TIMEOUT
        while not (self.idle and not self.bot.outbuf):
            left = end - time.monotonic()
            assert left > 0, "the driver's reader did not come back for the next line"
            self.cond.wait(left)

    def step(self) -> float:
        """Move to the next stream line, hand it over, and return its firmware time once
        the reader has handled it (and whatever it wrote in answer has arrived)."""
        bot = self.bot
        with self.cond:
            self._await_idle()
            assert bot.fw.streaming, "the firmware is not streaming"
            t = bot.stream_start + bot.stream_k * bot.o.stream_period
            self.clock.t = bot.boot + t
            bot.service(t)
            self.idle = False
            self.cond.notify_all()
            self._await_idle()
        return t

    def sample(self, body: Any) -> tuple[float, Any]:
        """What ``body.wait_sample`` returns for the next line: its robot time (whole ms, as
        the line says) and the pose estimate after it."""
        t = self.step()
        return int(t * 1000.0) * 1e-3, body.pose()

    def close(self) -> None:
        with self.cond:
            self.closed = True
            self.cond.notify_all()
        LINKS.pop(self.name, None)


def open_virtual(options: FirmwareOptions) -> VirtualEbot:
    return VirtualEbot(options)


__all__ = ["LINKS", "VirtualEbot", "open_virtual"]

"""The eBot serial driver: handshake, stream reader, wheel commands, keepalive, reconnection.

The port is opened with ``serial.serial_for_url``, so a device path (``/dev/rfcomm0``, a
pty), ``loop://`` or ``socket://host:port`` all work.  One reader thread owns the link:
it parses every stream line (a bad line is counted by reason and skipped), re-sends the
last wheel command when nothing was sent for ``keepalive`` seconds (the firmware stops
the wheels after 0.5 s without one), and when the link drops (a read or write fails, or
the stream goes silent for ``stale_timeout``) it commands the motors to stop, closes the
port and reconnects with exponential backoff, re-sending the last wheel command and LED
state once the handshake is done again.  Everything else (samples, stats, the caller's
state) survives a drop.
Opening the port and the handshake (both at :meth:`EbotDriver.connect` and on every
reconnection) are in ``link``.

Timing is on the injected clock (the mock swarm's accelerated one), with real-time
waits of at most ``poll`` seconds, so the driver keeps step with an accelerated firmware.
Bytes go through the port's file descriptor where it has one (a device, a pty,
``socket://``): one ``poll`` per read and a bare ``write`` per command, where
pyserial's own ``write`` would ``select`` again after every write, which costs
milliseconds on a loaded machine.  ``loop://`` and other handlers without one use
pyserial's read and write.
``serial.SerialException`` never leaves this module: opening failures become
:class:`~marabunta.errors.DeviceUnavailable`, later ones a dropped link.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import serial

from marabunta.body.ebot import protocol
from marabunta.body.ebot.link import HandshakeError, Link, LinkOpener
from marabunta.body.ebot.protocol import LineSplitter, Rejected, Sample, StreamFormat
from marabunta.errors import BodyError, DeviceUnavailable

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DriverConfig:
    """Link settings; times are clock seconds except ``poll`` and ``write_timeout`` (real)."""

    port: str = "/dev/rfcomm0"
    baudrate: int = 115200
    handshake_interval: float = 0.5  # s between <<1? queries
    handshake_attempts: int = 40
    enable_wait: float = 1.0  # s to wait for >>1B after <<1E
    open_wait: float = 0.4  # s after <<1O
    flush_wait: float = 0.2  # s after F, before flushing the input
    keepalive: float = 0.2  # s: re-send the last wheel command after this long
    stale_timeout: float = 1.0  # s without a valid line: the link is down
    reconnect_min: float = 0.25  # s, first backoff
    reconnect_max: float = 5.0  # s, backoff cap
    max_line: int = 256  # bytes
    queue: int = 2048  # samples kept for the consumer (oldest dropped)
    # real s, longest blocking read: lines wake the reader while the stream flows, so this
    # only bounds how late a keepalive or a stale-link check can be when it stops
    poll: float = 0.05
    write_timeout: float = 0.5  # real s

    @property
    def handshake_limit(self) -> float:
        """Longest a handshake waits for the robot to answer ``<<1?`` (clock s)."""
        return self.handshake_interval * self.handshake_attempts


class EbotDriver:
    """An eBot over a serial link.  :meth:`connect` first, then :meth:`start` the reader."""

    def __init__(
        self,
        config: DriverConfig,
        clock: Callable[[], float] = time.monotonic,
        fmt: StreamFormat = protocol.DEFAULT_FORMAT,
    ) -> None:
        self.config = config
        self.clock = clock
        self.fmt = fmt
        self.samples: deque[tuple[Sample, float]] = deque(maxlen=config.queue)
        self.latest: Sample | None = None
        self.stats: dict[str, int] = {
            "lines": 0,
            "samples": 0,
            **{f"rejected_{r}": 0 for r in protocol.REASONS},
            "samples_overflowed": 0,
            "on_sample_errors": 0,
            "wheel_commands": 0,
            "wheel_commands_unchanged": 0,
            "keepalives": 0,
            "commands_dropped": 0,
            "link_drops": 0,
            "reconnects": 0,
            "handshakes": 0,
        }
        self._link: Link | None = None
        self._write_lock = threading.Lock()
        self._splitter = LineSplitter(config.max_line)
        self._wheels = protocol.STOP
        self._led: bool | None = None
        self._last_sent = -float("inf")
        self._last_valid = -float("inf")
        self._broken = ""
        self._closing = threading.Event()
        self._opener = LinkOpener(config, clock, self._closing)
        self._thread: threading.Thread | None = None
        self.connected = threading.Event()
        #: called in the reader thread with every valid sample, its clock time and whether
        #: it is the newest of the bytes read at once (False: more samples queued behind
        #: it, after a stall), instead of queueing it for drain() (the body's per-sample
        #: localiser and heading loop)
        self.on_sample: Callable[[Sample, float, bool], None] | None = None

    # -- link --------------------------------------------------------------------
    def _open(self) -> serial.Serial:
        """Open the port (see :meth:`LinkOpener.open`)."""
        return self._opener.open()

    def connect(self) -> str:
        """Open the port and do the handshake; raise DeviceUnavailable (one line) if not."""
        link = Link(self._open())
        try:
            ident = self._opener.handshake(link)
        except DeviceUnavailable:
            link.close()
            raise
        except (serial.SerialException, OSError) as err:
            link.close()
            raise DeviceUnavailable(
                f"eBot on {self.config.port}: link failed: {err}", key="port"
            ) from err
        self._attach(link)
        log.info("eBot on %s: %s", self.config.port, ident)
        return ident

    def _attach(self, link: Link) -> None:
        """Take over a link whose handshake just succeeded."""
        self.stats["handshakes"] += 1
        self._splitter.reset()
        self._broken = ""
        self._last_valid = self.clock()
        with self._write_lock:
            self._link = link
        self.connected.set()
        self._send(self._wheels, wheels=True)
        if self._led is not None:
            self._send(protocol.LED_ON if self._led else protocol.LED_OFF)

    def _link_down(self, reason: str) -> None:
        """Stop the motors if the link still takes it, close the port, count the drop."""
        self.connected.clear()
        with self._write_lock:
            link, self._link = self._link, None
        if link is None:
            return
        with contextlib.suppress(serial.SerialException, OSError):
            link.write(protocol.HALT + protocol.STOP)
            link.ser.flush()
        with contextlib.suppress(serial.SerialException, OSError):
            link.close()
        self.stats["link_drops"] += 1
        log.warning("eBot on %s: link down (%s); reconnecting", self.config.port, reason)

    def _reconnect(self) -> None:
        """Reopen and handshake with exponential backoff until it works or we close."""
        delay = self.config.reconnect_min
        while not self._closing.is_set():
            try:
                link = Link(self._open())
            except (DeviceUnavailable, BodyError) as err:  # mid-run: keep trying, motors stopped
                log.debug("%s", err)
            else:
                try:
                    self._opener.handshake(link)
                except (DeviceUnavailable, serial.SerialException, OSError) as err:
                    log.debug("eBot on %s: %s", self.config.port, err)
                    link.close()
                else:
                    self._attach(link)
                    self.stats["reconnects"] += 1
                    log.warning("eBot on %s: reconnected", self.config.port)
                    return
            self._opener.sleep(delay)
            delay = min(self.config.reconnect_max, 2.0 * delay)

    # -- reader ------------------------------------------------------------------
    def start(self) -> None:
        """Start the reader thread (after :meth:`connect`)."""
        self._thread = threading.Thread(target=self._run, name="ebot-reader", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        c = self.config
        while not self._closing.is_set():
            link = self._link
            if link is None:
                self._reconnect()
                continue
            try:
                data = link.read(c.poll)
            except (serial.SerialException, OSError) as err:
                if not self._closing.is_set():
                    self._link_down(f"read failed: {err}")
                continue
            now = self.clock()
            if data:
                self._on_data(data, now)
            if self._broken:
                self._link_down(self._broken)
            elif now - self._last_valid > c.stale_timeout:
                self._link_down(f"no valid line for {c.stale_timeout:g} s")
            elif now - self._last_sent >= c.keepalive:
                self.stats["keepalives"] += 1
                self._send(self._wheels, wheels=True)

    def _on_data(self, data: bytes, now: float) -> None:
        stats, fmt = self.stats, self.fmt
        valid = []
        for item in self._splitter.feed(data):
            stats["lines"] += 1
            got = item if isinstance(item, Rejected) else protocol.parse_line(item, fmt)
            if isinstance(got, Rejected):
                stats["rejected_" + got.reason] += 1
                continue
            stats["samples"] += 1
            self.latest = got
            self._last_valid = now
            valid.append(got)
        hook = self.on_sample
        if hook is None:
            for got in valid:
                if len(self.samples) == self.samples.maxlen:
                    stats["samples_overflowed"] += 1
                self.samples.append((got, now))
            return
        last = len(valid) - 1
        for i, got in enumerate(valid):
            try:
                hook(got, now, i == last)  # the newest of what was read at once?
            except Exception:  # a consumer's bug must not stop the reader
                stats["on_sample_errors"] += 1
                log.exception("eBot on %s: sample handler failed", self.config.port)

    # -- commands ------------------------------------------------------------------
    def _send(self, data: bytes, *, wheels: bool = False) -> bool:
        with self._write_lock:
            link = self._link
            if link is None:
                if wheels:
                    self.stats["commands_dropped"] += 1
                return False
            try:
                link.write(data)
            except (serial.SerialException, OSError) as err:
                self._broken = f"write failed: {err}"
                return False
            if wheels:
                self._last_sent = self.clock()
        return True

    def wheels(self, left: float, right: float) -> bool:
        """Command wheel fractions of top speed; returns whether it reached the link."""
        return self.wheel_codes(protocol.speed_code(left), protocol.speed_code(right))

    def wheel_codes(self, left: int, right: int) -> bool:
        """Command wheel codes (:func:`protocol.speed_code`: 200 stops); returns whether it
        reached the link.  An unchanged command sent less than half a keepalive ago is
        not sent again."""
        cmd = protocol.wheel_command(left, right)
        self.stats["wheel_commands"] += 1
        if cmd == self._wheels and self.clock() - self._last_sent < 0.5 * self.config.keepalive:
            self.stats["wheel_commands_unchanged"] += 1  # the firmware has it already
            return self._link is not None
        self._wheels = cmd
        return self._send(cmd, wheels=True)

    def halt(self) -> bool:
        """Stop the wheels (and the LED, as the firmware's halt does)."""
        self._wheels = protocol.STOP
        self._led = False
        return self._send(protocol.HALT) and self._send(protocol.STOP, wheels=True)

    def led(self, on: bool) -> bool:
        self._led = bool(on)
        return self._send(protocol.LED_ON if on else protocol.LED_OFF)

    def buzzer(self, ms: int, hz: int) -> bool:
        """Sound the buzzer (ValueError for a duration or pitch the protocol cannot carry)."""
        return self._send(protocol.buzzer(ms, hz))

    def light(self) -> tuple[float, float] | None:
        """(top, front) light sensor readings 0..1 of the latest sample."""
        s = self.latest
        return None if s is None else (s.ldr_top, s.ldr_front)

    def drain(self) -> list[tuple[Sample, float]]:
        """Every sample received since the last call, oldest first, with its clock time."""
        out = []
        pop = self.samples.popleft
        try:
            while True:
                out.append(pop())
        except IndexError:
            return out

    def close(self) -> None:
        """Stop the wheels, stop the reader and close the port."""
        if self._closing.is_set():
            return
        self.halt()
        self._closing.set()
        if self._thread is not None:
            self._thread.join(2.0)
        with self._write_lock:
            link, self._link = self._link, None
        if link is not None:
            with contextlib.suppress(serial.SerialException, OSError):
                link.ser.flush()
                link.close()
        self.connected.clear()


__all__ = ["DriverConfig", "EbotDriver", "HandshakeError"]

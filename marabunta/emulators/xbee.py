"""An emulator of XBee radio modules, each on its own pseudo-terminal (a hardware double:
robot-side code never imports it).

Why: the ``xbee`` comms backend must be proven with Digi's real ``digi-xbee``
code, unmodified, without radios.  Each virtual module is a pty pair: the robot
process opens the slave end (a stable symlink ``<dir>/xbee<i>``) as its serial
port; the emulator speaks the XBee API frame protocol on the master end.

What a module does (XBee 3 DigiMesh 2.4 or 802.15.4 firmware as seen from the host):

* API frames in mode 1 or 2 (escaping of 0x7E 0x7D 0x11 0x13 after the
  delimiter).  Bytes before a delimiter, bad checksums and frames cut short are
  counted and dropped, as a module does.
* AT Command (0x08/0x09) -> AT Response (0x88), for AP, HV, VR, SH, SL, NI, MY,
  CE, SS, NP, MT and the other registers digi-xbee may ask, after
  ``answer_delay`` (never at once: digi-xbee waits for a synchronous answer only
  after sending, and an answer that beats it costs a 4 s timeout).  Settings
  written are kept.
* Transmit Request (0x10; 0x00 on 802.15.4) -> the payload on the air, then
  Receive Packet 0x90 (0x80 on 802.15.4) on every other module of the same
  protocol, with the sender's 64-bit address and the broadcast option, or on the
  one addressed; Transmit Status 0x8B (0x89) to the sender.  A payload above NP
  gets status 0x74.

The model (times divide by ``time_scale``, so a swarm may run accelerated on
the swarm's clock):

* Serial line, each direction: a byte takes 10 bits / baud.  Host -> module
  bytes are read no faster (a host's write blocks as on a real UART); module ->
  host frames queue in a ``serial_buffer`` of bytes and a frame that does not
  fit is dropped (``serial_overflow``), so a line too slow loses frames.
* Air: one shared channel per protocol; a transmission holds it for
  ``marabunta.comms.xbee.air_time`` (250 kbit/s plus per-frame overhead) times
  MT+1 repeats; a broadcast with a radius other than 1 is re-flooded once by
  every receiver.  Frames wait for the channel in a ``tx_buffer`` of payload
  bytes; beyond it they are dropped (``tx_overflow``).
* Loss (seeded, per receiver), extra latency, and a Transmit Status delay.

A module can be unplugged (its pty closed, the symlink removed) and plugged back.
Close every device on a module before :meth:`XBeeEmulator.stop`, or digi-xbee's
reader thread is left reading a dead port.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import functools
import heapq
import itertools
import logging
import os
import random
import re
import selectors
import tempfile
import threading
import time
import tty
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

from marabunta.comms.xbee import BITS_PER_SERIAL_BYTE, DEFAULT_NP, Protocol, air_time

log = logging.getLogger(__name__)

START, ESCAPE, XON, XOFF = 0x7E, 0x7D, 0x11, 0x13
SPECIAL = frozenset((START, ESCAPE, XON, XOFF))
_SPECIAL_RE = re.compile(b"[\x7e\x7d\x11\x13]")
BROADCAST = 0x000000000000FFFF
OUI = 0x0013A200  # Digi's SH
LOOKAHEAD = 0.01  # s of host bytes read ahead of the serial clock
MAX_WAIT = 0.02  # s the loop sleeps at most (it measures its own lateness by waking)
MAX_FRAME = 1024
MAX_PENDING = 65536  # bytes kept for a host that does not read

# Transmit Status delivery codes (XBee API reference)
ST_SUCCESS = 0x00
ST_NO_ACK = 0x01
ST_NETWORK_ACK = 0x21
ST_ROUTE_NOT_FOUND = 0x25
ST_TOO_LARGE = 0x74
# AT Response status
AT_OK, AT_ERROR, AT_INVALID_COMMAND, AT_INVALID_PARAMETER = 0, 1, 2, 3

BAUD_CODE = {1200: 0, 2400: 1, 4800: 2, 9600: 3, 19200: 4, 38400: 5, 57600: 6, 115200: 7}


def checksum(data: bytes) -> int:
    """0xFF minus the low byte of the sum of the frame data."""
    return 0xFF - (sum(data) & 0xFF)


def encode_frame(data: bytes, api_mode: int = 2) -> bytes:
    """One API frame around ``data`` (type byte first), escaped in API mode 2."""
    body = len(data).to_bytes(2, "big") + bytes(data) + bytes((checksum(data),))
    if api_mode == 2:
        body = _SPECIAL_RE.sub(lambda m: bytes((ESCAPE, m[0][0] ^ 0x20)), body)
    return bytes((START,)) + body


class FrameParser:
    """Byte-at-a-time API frame parser of a module's serial input; counts what it drops."""

    def __init__(self, api_mode: int, stats: collections.Counter[str]) -> None:
        self.api_mode = api_mode
        self.stats = stats
        self._reset()

    def _reset(self) -> None:
        self._state = "hunt"
        self._escape = False
        self._length = 0
        self._data = bytearray()

    def feed(self, b: int) -> bytes | None:
        """Consume one byte; return the frame data (type first) when a frame completes."""
        if self.api_mode == 2:
            if b == START:
                if self._state != "hunt":
                    self.stats["cut_short"] += 1
                self._reset()
                self._state = "len1"
                return None
            if self._state == "hunt":
                self.stats["garbage_bytes"] += 1
                return None
            if b == ESCAPE and not self._escape:
                self._escape = True
                return None
            if self._escape:
                b ^= 0x20
                self._escape = False
        elif self._state == "hunt":
            if b == START:
                self._state = "len1"
            else:
                self.stats["garbage_bytes"] += 1
            return None
        if self._state == "len1":
            self._length = b << 8
            self._state = "len2"
        elif self._state == "len2":
            self._length |= b
            if not 0 < self._length <= MAX_FRAME:
                self.stats["bad_length"] += 1
                self._reset()
            else:
                self._state = "data"
        elif self._state == "data":
            self._data.append(b)
            if len(self._data) == self._length:
                self._state = "sum"
        elif self._state == "sum":
            data = bytes(self._data)
            self._reset()
            if checksum(data) != b:
                self.stats["bad_checksum"] += 1
                return None
            return data
        return None


@dataclasses.dataclass(frozen=True)
class ModuleConfig:
    """How one virtual module is set up."""

    protocol: Protocol = "digimesh"
    api_mode: int = 2
    baud: int = 115200
    max_payload: int | None = None
    """NP in bytes; ``None``: the firmware's (73 DigiMesh, 100 802.15.4)."""
    multi_transmit: int = 0
    """MT: extra transmissions of every broadcast (a real DigiMesh module ships with 3)."""
    status_delay: float = 0.0
    """s from the end of a transmission to its Transmit Status (a slow radio)."""
    answer_delay: float = 0.004
    """s before an AT answer; not scaled (see the module docstring)."""
    serial_buffer: int = 512
    """bytes the module holds for the host; a frame that does not fit is dropped."""
    tx_buffer: int = 512
    """payload bytes waiting for the air; beyond, a Transmit Request is dropped."""
    node_id: str | None = None
    """NI; ``None``: ``XBEE-<index>``."""
    mute: bool = False
    """Reads and answers nothing (a module at another baud rate, or off)."""

    def __post_init__(self) -> None:
        if self.api_mode not in (1, 2):
            raise ValueError(f"api_mode must be 1 or 2, got {self.api_mode!r}")
        if self.protocol not in DEFAULT_NP:
            raise ValueError(f"protocol must be one of {sorted(DEFAULT_NP)}, got {self.protocol!r}")
        if self.baud <= 0 or self.serial_buffer < 1 or self.tx_buffer < 1:
            raise ValueError("baud, serial_buffer and tx_buffer must be positive")

    @property
    def np(self) -> int:
        return DEFAULT_NP[self.protocol] if self.max_payload is None else self.max_payload


@dataclasses.dataclass(frozen=True)
class ChannelConfig:
    """The radio channel every module shares."""

    loss: float = 0.0
    """Probability that one receiver misses one transmission (seeded)."""
    latency: float = 0.0
    """s added between the end of a transmission and the receivers' serial output."""
    seed: int = 0
    time_scale: float = 1.0
    """Run the model this many times faster than real time (a swarm's speed-up)."""

    def __post_init__(self) -> None:
        if not 0.0 <= self.loss <= 1.0:
            raise ValueError(f"loss must be in [0, 1], got {self.loss!r}")
        if self.latency < 0 or self.time_scale <= 0:
            raise ValueError("latency must be >= 0 and time_scale > 0")


class Module:
    """One virtual module: its pty, settings and counters (see :class:`XBeeEmulator`)."""

    def __init__(self, index: int, config: ModuleConfig, link: Path) -> None:
        self.index = index
        self.config = config
        self.address = (OUI << 32) | (0x41B70000 + index)
        self.node_id = config.node_id if config.node_id is not None else f"XBEE-{index}"
        self.api_mode = config.api_mode
        self.link = link
        self.registers: dict[str, bytes] = {}
        self.stats: collections.Counter[str] = collections.Counter()
        self.plugged = False
        self.generation = 0
        self.master = -1
        self.slave = -1
        self.tty = ""
        self._fresh()

    def _fresh(self) -> None:
        self.parser = FrameParser(self.api_mode, self.stats)
        self.in_clock = 0.0  # when the host's last byte has fully arrived
        self.out_free = 0.0  # when the module's serial output is free again
        self.radio_free = 0.0
        self.tx_backlog: collections.deque[tuple[float, int]] = collections.deque()
        self.tx_backlog_bytes = 0
        self.pending = bytearray()  # bytes due to the host that the pty did not take yet
        self.reading = True

    @property
    def path(self) -> str:
        """The serial port to open: a symlink that survives unplug/replug."""
        return str(self.link)

    def byte_time(self, scale: float) -> float:
        return BITS_PER_SERIAL_BYTE / (self.config.baud * scale)


class XBeeEmulator:
    """Several virtual XBee modules on ptys sharing one emulated radio channel.

    ``with XBeeEmulator(3) as emu: DigiMeshDevice(emu.path(0), 115200).open() ...``
    (close the devices before leaving the block).
    """

    def __init__(
        self,
        count: int = 0,
        module: ModuleConfig | None = None,
        channel: ChannelConfig | None = None,
        *,
        modules: Sequence[ModuleConfig] = (),
        directory: str | os.PathLike[str] | None = None,
    ) -> None:
        self.channel = channel or ChannelConfig()
        self._tmp: tempfile.TemporaryDirectory[str] | None = None
        if directory is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="xbee-")
            directory = self._tmp.name
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.modules: list[Module] = []
        self._lock = threading.RLock()
        self._timers: list[tuple[float, int, Callable[[float], None]]] = []
        self._seq = itertools.count()
        self._rng = random.Random(self.channel.seed)
        self._air_free: dict[str, float] = collections.defaultdict(float)
        self.air_stats: collections.Counter[str] = collections.Counter()
        self._air_busy: dict[str, float] = collections.defaultdict(float)
        self._selector = selectors.DefaultSelector()
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)
        self._selector.register(self._wake_r, selectors.EVENT_READ, None)
        self._thread: threading.Thread | None = None
        self._stopping = False
        self._lag = 0.0
        for config in [*(module or ModuleConfig() for _ in range(count)), *modules]:
            self.add(config)

    # -- set-up -------------------------------------------------------------------------------

    def add(self, config: ModuleConfig | None = None) -> Module:
        """Add (and plug in) one more module."""
        with self._lock:
            index = len(self.modules)
            m = Module(index, config or ModuleConfig(), self.directory / f"xbee{index}")
            self.modules.append(m)
            self._plug(m)
        self._wake()
        return m

    def path(self, index: int) -> str:
        return self.modules[index].path

    @property
    def paths(self) -> list[str]:
        return [m.path for m in self.modules]

    def start(self) -> XBeeEmulator:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="xbee-emulator", daemon=True)
            self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the loop and close every pty (close the hosts' devices first)."""
        self._stopping = True
        self._wake()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        with self._lock:
            for m in self.modules:
                self._unplug(m)
        self._selector.close()
        for fd in (self._wake_r, self._wake_w):
            with contextlib.suppress(OSError):
                os.close(fd)
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None

    def __enter__(self) -> XBeeEmulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- control from other threads ----------------------------------------------------------

    def unplug(self, index: int) -> None:
        """Pull module ``index`` out: its pty closes, its port path disappears."""
        with self._lock:
            self._unplug(self.modules[index])
        self._wake()

    def replug(self, index: int) -> None:
        """Plug module ``index`` back in (a new pty behind the same path)."""
        with self._lock:
            m = self.modules[index]
            if not m.plugged:
                self._plug(m)
        self._wake()

    def inject(self, index: int, data: bytes) -> None:
        """Put raw bytes on module ``index``'s line to the host (noise, broken frames)."""
        with self._lock:
            m = self.modules[index]
            self._emit(m, bytes(data), time.monotonic(), raw=True)
        self._wake()

    def configure(self, index: int, **changes: Any) -> None:
        """Change a module's settings, e.g. ``configure(0, status_delay=0.1)``."""
        with self._lock:
            m = self.modules[index]
            m.config = dataclasses.replace(m.config, **changes)

    def stats(self, index: int) -> dict[str, int]:
        with self._lock:
            return dict(self.modules[index].stats)

    def total(self, key: str) -> int:
        """A counter summed over every module."""
        with self._lock:
            return sum(m.stats[key] for m in self.modules)

    # -- ptys ---------------------------------------------------------------------------------

    def _plug(self, m: Module) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)  # no echo or line editing before the host configures the port
        os.set_blocking(master, False)
        m.master, m.slave, m.tty = master, slave, os.ttyname(slave)
        with contextlib.suppress(FileNotFoundError):
            m.link.unlink()
        m.link.symlink_to(m.tty)
        m.api_mode = m.config.api_mode if m.generation == 0 else m.api_mode
        m._fresh()
        m.generation += 1
        m.plugged = True
        self._selector.register(master, selectors.EVENT_READ, m)

    def _unplug(self, m: Module) -> None:
        if not m.plugged:
            return
        m.plugged = False
        m.generation += 1
        with contextlib.suppress(KeyError, ValueError, OSError):
            self._selector.unregister(m.master)
        for fd in (m.master, m.slave):
            with contextlib.suppress(OSError):
                os.close(fd)
        m.master = m.slave = -1
        with contextlib.suppress(FileNotFoundError):
            m.link.unlink()

    def _interest(self, m: Module) -> None:
        if not m.plugged:
            return
        mask = (selectors.EVENT_READ if m.reading else 0) | (
            selectors.EVENT_WRITE if m.pending else 0
        )
        key = self._selector.get_map().get(m.master)
        if mask and key is None:
            self._selector.register(m.master, mask, m)
        elif mask and key is not None and key.events != mask:
            self._selector.modify(m.master, mask, m)
        elif not mask and key is not None:
            self._selector.unregister(m.master)

    # -- the loop -----------------------------------------------------------------------------

    def _wake(self) -> None:
        with contextlib.suppress(OSError):
            os.write(self._wake_w, b"x")

    def _later(self, m: Module, when: float, fn: Callable[[float], object]) -> None:
        """Run ``fn(when)`` at ``when`` unless ``m`` was unplugged (or replugged) meanwhile.

        Callbacks get their scheduled time, not the clock: the model stays exact when
        the emulator itself runs late on a busy machine (only the pty writes are late).
        """
        gen = m.generation

        def guarded(t: float) -> None:
            if m.plugged and m.generation == gen:
                fn(t)

        heapq.heappush(self._timers, (when, next(self._seq), guarded))

    def _run(self) -> None:
        while not self._stopping:
            with self._lock:
                now = time.monotonic()
                overdue = 0.0
                while self._timers and self._timers[0][0] <= now:
                    when, _, fn = heapq.heappop(self._timers)
                    overdue = max(overdue, now - when)
                    try:
                        fn(when)
                    except Exception:  # one bad event must not stop every module
                        log.exception("xbee emulator event failed")
                    now = time.monotonic()
                timeout = MAX_WAIT
                if self._timers:
                    timeout = min(timeout, max(0.0, self._timers[0][0] - now))
            called = time.monotonic()
            try:
                events = self._selector.select(timeout)
            except (OSError, ValueError):
                if self._stopping:
                    return
                continue
            with self._lock:
                now = time.monotonic()
                # how late this thread runs (a busy machine): timers fired late, or a
                # select that overslept its timeout
                woke_late = 0.0 if events else max(0.0, now - called - timeout)
                self._lag = max(overdue, woke_late)
                self.air_stats["max_lag_ms"] = max(
                    self.air_stats["max_lag_ms"], round(self._lag * 1e3)
                )
                for key, mask in events:
                    m = key.data
                    if m is None:
                        with contextlib.suppress(OSError):
                            os.read(self._wake_r, 4096)
                        continue
                    if not m.plugged or key.fd != m.master:
                        continue
                    if mask & selectors.EVENT_READ:
                        self._read(m, now)
                    if mask & selectors.EVENT_WRITE and m.plugged:
                        self._flush(m)

    # -- host -> module -----------------------------------------------------------------------

    def _read(self, m: Module, now: float) -> None:
        """Take the host's bytes at the line rate: byte k of a read arrives one byte time
        after byte k-1, the first when the line is free.  If this thread itself ran late
        (``_lag``, on a busy machine), bytes may have waited in the pty that long: they
        are dated back as far, else one late read would bunch many robots' frames onto
        the air at once.  (A pty has no line rate: a host's write lands at once.)"""
        bt = m.byte_time(self.channel.time_scale)
        m.in_clock = max(m.in_clock, now - self._lag)
        allowed = int((now + LOOKAHEAD - m.in_clock) / bt)
        if allowed > 0:
            try:
                data = os.read(m.master, min(allowed, 4096))
            except BlockingIOError:
                data = b""
            except OSError:  # EIO: nobody holds the slave end (cannot happen while plugged)
                data = b""
            m.stats["bytes_in"] += len(data)
            if not m.config.mute:
                for b in data:
                    m.in_clock += bt
                    frame = m.parser.feed(b)
                    if frame is not None:
                        self._later(m, m.in_clock, functools.partial(self._handle, m, frame))
            else:
                m.in_clock += bt * len(data)
        if m.in_clock > now + LOOKAHEAD:
            m.reading = False  # the host's bytes wait in the pty, as on a busy UART
            self._interest(m)

            def resume(_t: float) -> None:
                m.reading = True
                self._interest(m)

            self._later(m, m.in_clock - LOOKAHEAD / 2, resume)

    def _handle(self, m: Module, data: bytes, now: float) -> None:
        m.stats["frames_in"] += 1
        kind = data[0]
        if kind in (0x08, 0x09) and len(data) >= 4:
            self._at_command(m, data[1], data[2:4], data[4:], now)
        elif kind == 0x10 and len(data) >= 14:
            dest = int.from_bytes(data[2:10], "big")
            self._transmit(m, data[1], dest, data[12], data[14:], 0x8B, now)
        elif kind == 0x00 and m.config.protocol == "802.15.4" and len(data) >= 11:
            dest = int.from_bytes(data[2:10], "big")
            self._transmit(m, data[1], dest, 1, data[11:], 0x89, now)
        else:
            m.stats["unknown_frames"] += 1

    # -- AT commands --------------------------------------------------------------------------

    def _register(self, m: Module, cmd: str) -> bytes | None:
        cfg = m.config
        digimesh = cfg.protocol == "digimesh"
        values: dict[str, bytes] = {
            "AP": bytes((m.api_mode,)),
            "HV": b"\x42\x47",  # XBee 3 through-hole
            "VR": b"\x30\x0d" if digimesh else b"\x20\x12",
            "SH": (m.address >> 32).to_bytes(4, "big"),
            "SL": (m.address & 0xFFFFFFFF).to_bytes(4, "big"),
            "NI": m.node_id.encode(),
            "MY": b"\xff\xfe",
            "CE": b"\x00",
            "SS": b"\x00\x00",
            "NP": cfg.np.to_bytes(2, "big"),
            "MT": bytes((cfg.multi_transmit,)),
            "BD": bytes((BAUD_CODE.get(cfg.baud, 0x07),)),
            "ID": b"\x7f\xff" if digimesh else b"\x33\x32",
            "CH": b"\x0c",
            "AO": b"\x00",
            "EE": b"\x00",
            "NH": b"\x07",
            "BH": b"\x00",
            "DB": b"\x28",
            "D7": b"\x01",
            "D6": b"\x00",
        }
        if cmd in m.registers:
            return m.registers[cmd]
        return values.get(cmd)

    def _at_command(self, m: Module, fid: int, raw_cmd: bytes, value: bytes, now: float) -> None:
        m.stats["at_commands"] += 1
        cmd = raw_cmd.decode("ascii", "replace").upper()
        status, answer, new_mode = AT_OK, b"", None
        if cmd in ("AC", "WR", "FR", "RE", "CN") and not value:
            pass
        elif value:
            if cmd in ("HV", "VR", "SH", "SL", "NP", "DB"):
                status = AT_ERROR  # read-only
            elif cmd == "AP":
                if value[-1] in (1, 2):
                    new_mode = value[-1]
                else:
                    status = AT_INVALID_PARAMETER
            elif cmd == "NI":
                m.node_id = value.decode("ascii", "replace")[:20]
            else:
                m.registers[cmd] = bytes(value)
        else:
            got = self._register(m, cmd)
            if got is None:
                status = AT_INVALID_COMMAND
            else:
                answer = got
        if fid == 0:
            return
        frame = bytes((0x88, fid)) + raw_cmd + bytes((status,)) + answer

        def reply(t: float) -> None:
            self._emit(m, frame, t)
            if new_mode is not None:
                m.api_mode = new_mode
                m.parser.api_mode = new_mode

        self._later(m, now + m.config.answer_delay, reply)

    # -- the air ------------------------------------------------------------------------------

    def _transmit(
        self,
        m: Module,
        fid: int,
        dest: int,
        radius: int,
        payload: bytes,
        status_type: int,
        now: float,
    ) -> None:
        cfg, scale = m.config, self.channel.time_scale
        m.stats["tx_requests"] += 1
        if len(payload) > cfg.np:
            m.stats["too_large"] += 1
            self._status(m, fid, ST_TOO_LARGE, status_type, now)
            return
        while m.tx_backlog and m.tx_backlog[0][0] <= now:
            m.tx_backlog_bytes -= m.tx_backlog.popleft()[1]
        if m.tx_backlog_bytes + len(payload) > cfg.tx_buffer:
            m.stats["tx_overflow"] += 1
            return
        proto = cfg.protocol
        broadcast = dest == BROADCAST
        repeats = cfg.multi_transmit + 1 if broadcast else 1
        t_air = air_time(len(payload), proto) * repeats / scale
        start = max(now, m.radio_free, self._air_free[proto])
        end = start + t_air
        self._air_free[proto] = m.radio_free = end
        m.tx_backlog.append((end, len(payload)))
        m.tx_backlog_bytes += len(payload)
        self.air_stats["transmissions"] += 1
        self._air_busy[proto] += t_air
        self._later(m, end, lambda t: self._deliver(m, fid, dest, radius, payload, status_type, t))

    def air_time_used(self, protocol: str = "digimesh") -> float:
        """Seconds (of model time) the channel of ``protocol`` has been busy."""
        with self._lock:
            return self._air_busy[protocol] * self.channel.time_scale

    def _deliver(
        self,
        m: Module,
        fid: int,
        dest: int,
        radius: int,
        payload: bytes,
        status_type: int,
        t: float,
    ) -> None:
        ch, proto = self.channel, m.config.protocol
        peers = [p for p in self.modules if p is not m and p.plugged and p.config.protocol == proto]
        at = t + ch.latency / ch.time_scale
        if dest == BROADCAST:
            heard = 0
            for p in peers:
                if ch.loss and self._rng.random() < ch.loss:
                    p.stats["lost"] += 1
                    continue
                heard += 1
                self._later(p, at, functools.partial(self._receive, p, m.address, payload, True))
            if proto == "digimesh" and radius != 1 and heard:
                # every receiver repeats the broadcast once (duplicates are not output)
                t_air = air_time(len(payload), proto) * (m.config.multi_transmit + 1)
                t_air /= ch.time_scale
                for _ in range(heard):
                    self._air_free[proto] = max(self._air_free[proto], t) + t_air
                    self._air_busy[proto] += t_air
                    self.air_stats["reflooded"] += 1
            status = ST_SUCCESS  # broadcasts are never acknowledged
        else:
            target = next((p for p in peers if p.address == dest), None)
            if target is None:
                status = ST_ROUTE_NOT_FOUND if proto == "digimesh" else ST_NO_ACK
            elif ch.loss and self._rng.random() < ch.loss:
                target.stats["lost"] += 1
                status = ST_NETWORK_ACK if proto == "digimesh" else ST_NO_ACK
            else:
                self._later(
                    target, at, lambda t: self._receive(target, m.address, payload, False, t)
                )
                status = ST_SUCCESS
        self._status(m, fid, status, status_type, t + m.config.status_delay / ch.time_scale)

    def _receive(self, p: Module, source: int, payload: bytes, broadcast: bool, t: float) -> None:
        src = source.to_bytes(8, "big")
        if p.config.protocol == "digimesh":
            frame = b"\x90" + src + b"\xff\xfe" + bytes((0xC2 if broadcast else 0xC1,)) + payload
        else:
            frame = b"\x80" + src + b"\x28" + bytes((0x02 if broadcast else 0x00,)) + payload
        if self._emit(p, frame, t):
            p.stats["delivered"] += 1

    def _status(self, m: Module, fid: int, status: int, status_type: int, at: float) -> None:
        if fid == 0:
            return
        if status_type == 0x8B:
            frame = bytes((0x8B, fid, 0xFF, 0xFE, 0x00, status, 0x00))
        else:
            frame = bytes((0x89, fid, status))

        self._later(m, at, lambda t: self._emit(m, frame, t))

    # -- module -> host -----------------------------------------------------------------------

    def _emit(self, m: Module, data: bytes, now: float, raw: bool = False) -> bool:
        """Queue a frame on the serial line to the host; False if the module's buffer is full."""
        if not m.plugged or m.config.mute:
            return False
        wire = data if raw else encode_frame(data, m.api_mode)
        bt = m.byte_time(self.channel.time_scale)
        queued = max(0.0, m.out_free - now) / bt  # bytes still waiting in the module
        if queued + len(wire) > m.config.serial_buffer:
            m.stats["serial_overflow"] += 1
            return False
        start = max(now, m.out_free)
        m.out_free = start + len(wire) * bt
        self._later(m, m.out_free, lambda _t: self._write(m, wire))
        return True

    def _write(self, m: Module, wire: bytes) -> None:
        if len(m.pending) + len(wire) > MAX_PENDING:
            m.stats["host_overrun"] += 1  # the host is not reading its port
            return
        m.pending += wire
        m.stats["bytes_out"] += len(wire)
        self._flush(m)

    def _flush(self, m: Module) -> None:
        while m.pending:
            try:
                n = os.write(m.master, m.pending)
            except BlockingIOError:
                break
            except OSError:
                m.pending.clear()
                break
            del m.pending[:n]
        self._interest(m)


@contextlib.contextmanager
def emulator(count: int, **module: Any) -> Iterator[XBeeEmulator]:
    """``with emulator(3, baud=9600) as emu:`` -- modules of one config, started and stopped."""
    emu = XBeeEmulator(count, ModuleConfig(**module))
    emu.start()
    try:
        yield emu
    finally:
        emu.stop()


__all__ = [
    "ChannelConfig",
    "FrameParser",
    "Module",
    "ModuleConfig",
    "XBeeEmulator",
    "checksum",
    "emulator",
    "encode_frame",
]

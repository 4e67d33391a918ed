"""XBee radio bus: each 40-byte state frame is the payload of one DigiMesh or 802.15.4 broadcast.

A frame larger than the module's payload (NP: a 128-byte signed command) goes as
fragments, back to back, and is put back together on the receiving bus before
``recv`` (``fragment``): the codec sees the whole frame, as over UDP.

Built on Digi's official ``digi-xbee`` library, imported only when a bus opens
(a robot on ``udp`` never loads it; without it, opening gives a
:class:`~marabunta.errors.DependencyError` naming the pip package).

Start-up opens the module (``DigiMeshDevice`` or ``Raw802Device``), reads its
64-bit address, node id (``NI``), maximum payload (``NP``) and, on DigiMesh,
broadcast repeats (``MT``).  It refuses a module whose payload cannot hold a
state frame, or whose API mode differs from ``api_mode``.  A failed start-up
closes the device, so the port is never left locked.  (``xbee_device``: the same
opening runs again each time a lost port is reopened.)

Threads, so that a slow radio never stalls the control loop:

* ``send`` only appends the frame to a bounded queue (the oldest is dropped and
  counted in ``tx_dropped`` when full: a controller wants the newest state).
  ``close`` lets what was queued go out first (waiting at most ``timeout``).
  A sender thread writes Transmit Requests to the serial port, inside the TDMA
  slot if one is set, and never waits for the Transmit Status.  (digi-xbee's
  ``send_data_broadcast`` blocks until that status arrives.)  Statuses are
  counted as they pass through the framer (``tx_confirmed``, ``tx_failed``).
* Received frames come through the library's data-received callback into a
  locked queue, stamped with the library's arrival time; ``recv`` takes them.
  digi-xbee runs callbacks on a pool of 50 threads, so on a busy machine a
  frame's callback can run after the next frame's: the decoder would then
  reject the older one as a replay.  The framer therefore notes the order in
  which data frames came off the serial line, and frames are released to
  ``recv`` in that order (a frame whose callback never comes is given up after
  ``RELEASE_HOLD`` seconds and counted in ``rx_unclaimed``); fragments are
  reassembled per source address as they are released (``xbee_rx``).

The radio's addresses are never used for identity: the sender is whoever the
authenticated frame says it is (see ``codec``); they only keep apart the
fragments of different senders.

Serial input goes through :class:`ApiFramer` (the library's ``comm_iface``
extension point): it reads every byte waiting at once, bounds the frame length,
checks the checksum and resynchronises on the next start delimiter, counting
``rx_bad_frames`` and ``rx_garbage_bytes``.  A corrupted length field thus costs
one frame, not the next 64 KiB of the stream.  If the port goes away (a radio
unplugged), the bus reports it (a warning and ``disconnects``), drops sends
(``send_errors``) and reopens the port every ``reopen_interval`` seconds.

:func:`link_load` is the load check run at start-up (see ``docs/xbee.md``).
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import errno
import logging
import math
import secrets
import threading
import time
from collections.abc import Callable
from typing import Any, Literal

from marabunta.comms import fragment
from marabunta.comms.base import Bus
from marabunta.comms.codec import FRAME_SIZE
from marabunta.comms.xbee_device import DeviceOpener, RadioInfo, close_quietly
from marabunta.comms.xbee_rx import ReceiveQueue
from marabunta.errors import (
    CommsError,
    DependencyError,
    DeviceMismatch,
    DeviceUnavailable,
)
from marabunta.schema import Invalid, check_seconds

log = logging.getLogger(__name__)

Protocol = Literal["digimesh", "802.15.4"]

# -- the link model shared by the load check and the lab's emulator ----------------------

AIR_BIT_RATE = 250_000
"""bit/s of an IEEE 802.15.4 radio at 2.4 GHz (O-QPSK)."""
PHY_OVERHEAD = 6
"""Bytes sent before each MAC frame: preamble 4, start-of-frame delimiter 1, length 1."""
MAX_PSDU = 127
"""Largest 802.15.4 MAC frame in bytes; what NP leaves of it is header and checksum."""
CSMA_TIME = 2.08e-3
"""s of channel time per frame besides its bits: mean unslotted CSMA-CA backoff
3.5 × 320 µs, clear-channel assessment 128 µs, RX/TX turnaround 192 µs and the long
inter-frame space 640 µs (IEEE 802.15.4 2.4 GHz PHY constants)."""
DEFAULT_NP: dict[str, int] = {"digimesh": 73, "802.15.4": 100}
"""Maximum payload (NP) of a module without encryption: XBee 3 DigiMesh 2.4, 802.15.4."""
API_TX_OVERHEAD: dict[str, int] = {"digimesh": 18, "802.15.4": 15}
"""Serial bytes of a Transmit Request besides the payload: 0x10 (delimiter 1, length 2,
type 1, frame id 1, address 8 + 2, radius 1, options 1, checksum 1) or 0x00 (no 16-bit
address, no radius)."""
API_RX_OVERHEAD: dict[str, int] = {"digimesh": 16, "802.15.4": 15}
"""Serial bytes of a received frame besides the payload: 0x90 (delimiter, length, type,
64-bit source, 16-bit source, options, checksum) or 0x80 (RSSI instead of the 16-bit)."""
API_STATUS_SIZE: dict[str, int] = {"digimesh": 11, "802.15.4": 7}
"""Serial bytes of a Transmit Status frame: 0x8B or 0x89."""
ESCAPE_FACTOR = 1.0 + 4.0 / 256.0
"""Expected growth of random bytes under API mode 2 escaping (4 of 256 values take 2 bytes)."""
BITS_PER_SERIAL_BYTE = 10
"""8N1 framing: start bit, 8 data bits, stop bit."""
MAX_API_FRAME = 512
"""Longest API frame accepted from the module (a payload of NP ≤ 255 plus headers)."""
RELEASE_HOLD = 1.0
"""s a received frame may wait for an earlier one whose library callback is late."""
DATA_OFFSET = {0x90: 15, 0x80: 14, 0x81: 8}
"""Where the payload starts in a received-data frame (delimiter and length included):
Receive Packet, RX 64-bit, RX 16-bit."""


def air_time(payload: int, protocol: Protocol = "digimesh") -> float:
    """Seconds one transmission of ``payload`` bytes holds the shared channel.

    t = (payload + (MAX_PSDU − NP₀) + PHY_OVERHEAD)·8 / 250 kbit/s + CSMA_TIME,
    where MAX_PSDU − NP₀ is what a full-size frame spends on MAC (and mesh) header.
    """
    header = MAX_PSDU - DEFAULT_NP[protocol]
    return (payload + header + PHY_OVERHEAD) * 8 / AIR_BIT_RATE + CSMA_TIME


@dataclasses.dataclass(frozen=True)
class LinkLoad:
    """Utilisation (fraction of capacity) of each link one robot's radio depends on."""

    serial_in: float
    """host → module serial line (its own Transmit Requests)."""
    serial_out: float
    """module → host serial line (every other robot's frames plus its own statuses)."""
    air: float
    """the radio channel shared by the whole swarm."""

    @property
    def worst(self) -> tuple[str, float]:
        """The most loaded link and its utilisation."""
        links = {"serial in": self.serial_in, "serial out": self.serial_out, "air": self.air}
        name = max(links, key=links.__getitem__)
        return name, links[name]

    @property
    def overloaded(self) -> bool:
        """True if some link must lose frames (utilisation above 1)."""
        return self.worst[1] > 1.0


def link_load(
    robots: int,
    rate: float,
    *,
    baud: int,
    protocol: Protocol = "digimesh",
    api_mode: int = 2,
    frame: int = FRAME_SIZE,
    multi_transmit: int = 0,
    broadcast_radius: int = 1,
) -> LinkLoad:
    """Load of ``robots`` radios each broadcasting ``frame`` bytes ``rate`` times a second.

    Per module, with e the escape factor (API mode 2) and 10 bits per serial byte::

        serial out = e·[(N−1)·r·(F + h_rx) + r·h_status]·10 / baud
        serial in  = e·r·(F + h_tx)·10 / baud
        air        = N·r·(MT+1)·c·air_time(F),  c = 1 if radius is 1, else N

    (with a radius other than 1 every robot re-floods each broadcast once).
    """
    if robots < 1 or rate < 0 or baud <= 0:
        raise ValueError(f"need robots >= 1, rate >= 0, baud > 0; got {robots}, {rate}, {baud}")
    e = ESCAPE_FACTOR if api_mode == 2 else 1.0
    out_bytes = (robots - 1) * rate * (frame + API_RX_OVERHEAD[protocol]) + rate * API_STATUS_SIZE[
        protocol
    ]
    in_bytes = rate * (frame + API_TX_OVERHEAD[protocol])
    floods = 1 if broadcast_radius == 1 else robots
    air = robots * rate * (multi_transmit + 1) * floods * air_time(frame, protocol)
    return LinkLoad(
        serial_in=e * in_bytes * BITS_PER_SERIAL_BYTE / baud,
        serial_out=e * out_bytes * BITS_PER_SERIAL_BYTE / baud,
        air=air,
    )


def slot_wait(now: float, period: float, start: float, end: float) -> float:
    """Seconds from wall time ``now`` until a TDMA slot ``[start, end)`` of ``period`` opens.

    0 when inside the slot.  Slots repeat every ``period`` seconds of wall clock
    (robots share it through NTP), as in the original marabunta.
    """
    phase = now % period
    if start <= phase < end:
        return 0.0
    return (start - phase) % period


# -- options --------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class XBeeOptions:
    """Options of the ``xbee`` backend (``comms.settings``)."""

    port: str = "/dev/ttyUSB0"
    """Serial device (or a pyserial URL) of the module."""
    baud: int = 115200
    """Serial rate; must equal the module's BD setting (modules ship at 9600)."""
    api_mode: int = 2
    """1 or 2 (escaped); must equal the module's AP.  2 survives software flow control."""
    protocol: Protocol = "digimesh"
    flow_control: Literal["none", "hardware", "software"] = "none"
    broadcast_radius: int = 1
    """DigiMesh hops of a broadcast: 1 = neighbours only, never re-flooded; 0 = the maximum."""
    queue_depth: int = 4
    """Frames waiting for the serial line; beyond, the oldest is dropped (``tx_dropped``)."""
    rx_queue: int = 1024
    """Received frames waiting for ``recv``; beyond, the oldest is dropped (``rx_overflow``)."""
    slot_period: float = 0.0
    """TDMA period in s (0 = no slots): frames leave only in ``[slot_start, slot_end)``."""
    slot_start: float = 0.0
    slot_end: float = 0.0
    swarm_size: int | None = None
    """Robots sharing the channel, for the start-up load check (unset: no check)."""
    send_rate: float | None = None
    """Frames per second each robot sends, for the load check (unset: no check)."""
    timeout: float = 2.0
    """s to wait for each AT answer while opening the module."""
    reopen_interval: float = 1.0
    """s between attempts to reopen a port that went away."""

    def check(self) -> None:
        if not self.port:
            raise Invalid("port", "must name the module's serial device, e.g. /dev/ttyUSB0")
        if not 1200 <= self.baud <= 1_000_000:
            raise Invalid("baud", f"must be a serial rate from 1200 to 1000000, got {self.baud!r}")
        if self.api_mode not in (1, 2):
            raise Invalid("api_mode", f"must be 1 or 2, got {self.api_mode!r}")
        if self.api_mode == 1 and self.flow_control == "software":
            raise Invalid(
                "api_mode",
                "API mode 1 loses payload bytes 0x11/0x13 to software flow control; use 2",
            )
        if not 0 <= self.broadcast_radius <= 32:
            raise Invalid(
                "broadcast_radius",
                f"must be 0..32 (1 = no re-flood), got {self.broadcast_radius!r}",
            )
        if self.protocol == "802.15.4" and self.broadcast_radius not in (0, 1):
            raise Invalid("broadcast_radius", "802.15.4 has no mesh: leave it at 1")
        if self.queue_depth < 1:
            raise Invalid("queue_depth", f"must be at least 1, got {self.queue_depth!r}")
        if self.rx_queue < 1:
            raise Invalid("rx_queue", f"must be at least 1, got {self.rx_queue!r}")
        check_seconds("slot_period", self.slot_period, 60.0, zero=True)  # 0 = no slots
        if self.slot_period > 0 and not 0 <= self.slot_start < self.slot_end <= self.slot_period:
            raise Invalid(
                "slot_end",
                f"need 0 <= slot_start < slot_end <= slot_period ({self.slot_period:g}), got "
                f"{self.slot_start:g}..{self.slot_end:g}",
            )
        if self.swarm_size is not None and self.swarm_size < 1:
            raise Invalid("swarm_size", f"must be at least 1, got {self.swarm_size!r}")
        if self.send_rate is not None and not (
            math.isfinite(self.send_rate) and self.send_rate > 0
        ):
            raise Invalid("send_rate", f"must be a positive rate in Hz, got {self.send_rate!r}")
        check_seconds("timeout", self.timeout, 60.0)
        check_seconds("reopen_interval", self.reopen_interval, 600.0)


# -- serial framing ---------------------------------------------------------------------------

START, ESCAPE, XON, XOFF = 0x7E, 0x7D, 0x11, 0x13


class ApiFramer:
    """Cuts the byte stream from the module into API frames, dropping what is not one.

    :meth:`feed` raw bytes, then :meth:`pop` returns each complete frame
    (unescaped: delimiter, length, data, checksum), or ``None`` when more bytes
    are needed.  Bytes outside a valid frame are counted in ``garbage_bytes``;
    frames with a bad length or checksum, or cut short by a new delimiter (API
    mode 2) or by silence (:meth:`flush`), in ``bad_frames``.  After a bad frame
    the search resumes just after its delimiter, which may itself have been noise.
    """

    def __init__(self, escaped: bool = True, stats: dict[str, int] | None = None) -> None:
        self.escaped = escaped
        self.stats = stats if stats is not None else {}
        self.stats.setdefault("rx_bad_frames", 0)
        self.stats.setdefault("rx_garbage_bytes", 0)
        self._raw = bytearray()

    def feed(self, data: bytes) -> None:
        self._raw += data

    def _drop(self, n: int, bad: bool) -> None:
        self.stats["rx_garbage_bytes"] += n
        if bad:
            self.stats["rx_bad_frames"] += 1
        del self._raw[:n]

    def pop(self) -> bytes | None:
        raw = self._raw
        while True:
            start = raw.find(START)
            if start < 0:
                if raw:
                    self._drop(len(raw), bad=False)
                return None
            if start:
                self._drop(start, bad=False)
            frame = bytearray((START,))
            i, need = 1, 3  # delimiter + length first
            restart = False
            while len(frame) < need:
                if i >= len(raw):
                    return None  # incomplete: wait for more bytes
                b = raw[i]
                if self.escaped:
                    if b == START:  # a new frame began: this one was cut short
                        self._drop(i, bad=True)
                        restart = True
                        break
                    if b == ESCAPE:
                        if i + 1 >= len(raw):
                            return None
                        b = raw[i + 1] ^ 0x20
                        i += 1
                i += 1
                frame.append(b)
                if len(frame) == 3:
                    length = (frame[1] << 8) | frame[2]
                    if not 0 < length <= MAX_API_FRAME:
                        self._drop(1, bad=True)
                        restart = True
                        break
                    need = 3 + length + 1
            if restart:
                continue
            if (sum(frame[3:]) & 0xFF) != 0xFF:  # data bytes plus checksum sum to 0xFF
                self._drop(1, bad=True)
                continue
            del raw[:i]
            return bytes(frame)

    def flush(self) -> None:
        """The line went quiet: a frame still incomplete was cut short."""
        if self._raw:
            self._drop(len(self._raw), bad=self._raw.find(START) >= 0)


# -- the library, imported on first use -------------------------------------------------------


class _Library:
    """The parts of digi-xbee (and pyserial) the bus uses, imported once."""

    def __init__(self) -> None:
        from digi.xbee import devices, exception, serial
        from digi.xbee.models import address, mode
        from digi.xbee.packets import common, raw

        self.devices = devices
        self.exception = exception
        self.OperatingMode = mode.OperatingMode
        self.FlowControl = serial.FlowControl
        self.TransmitPacket = common.TransmitPacket
        self.TX64Packet = raw.TX64Packet
        self.BROADCAST_64 = address.XBee64BitAddress.BROADCAST_ADDRESS
        self.UNKNOWN_16 = address.XBee16BitAddress.UNKNOWN_ADDRESS
        self.RadioPort = _make_port_class(serial.XBeeSerialPort, mode.OperatingMode)


_LIBRARY: _Library | None = None
_LIBRARY_LOCK = threading.Lock()


def _library() -> _Library:
    global _LIBRARY
    with _LIBRARY_LOCK:
        if _LIBRARY is None:
            try:
                _LIBRARY = _Library()
            except ImportError as err:
                missing = err.name or "digi.xbee"
                raise DependencyError(
                    f"comms backend 'xbee' needs the digi-xbee library (No module named "
                    f"{missing!r}); install it with: pip install digi-xbee"
                ) from err
        return _LIBRARY


def data_payload(frame: bytes) -> bytes | None:
    """The payload of a received-data API frame (as :meth:`ApiFramer.pop` returns it)."""
    offset = DATA_OFFSET.get(frame[3])
    if offset is None or len(frame) <= offset + 1:
        return None
    return bytes(frame[offset:-1])


def data_source(frame: bytes) -> bytes:
    """The sender's radio address in a received-data API frame (64-bit, or 16 for 0x81)."""
    return bytes(frame[4:6] if frame[3] == 0x81 else frame[4:12])


def _count_status(frame: bytes, stats: dict[str, int]) -> None:
    """Count a Transmit Status (0x8B or 0x89) as it passes: cheaper than a library callback,
    which costs a thread hand-off for every frame received."""
    kind = frame[3]
    if kind == 0x8B and len(frame) >= 11:
        status = frame[8]
    elif kind == 0x89 and len(frame) >= 7:
        status = frame[5]
    else:
        return
    stats["tx_confirmed" if status == 0 else "tx_failed"] += 1


def _make_port_class(base: type, operating_mode: Any) -> type:
    """digi-xbee's serial port with :class:`ApiFramer` reading frames (see module doc)."""

    class RadioPort(base):
        def __init__(
            self,
            *args: Any,
            stats: dict[str, int],
            on_lost: Callable[[BaseException], None],
            on_data: Callable[[bytes, bytes], None],
            **kwargs: Any,
        ) -> None:
            super().__init__(*args, **kwargs)
            self._framer = ApiFramer(True, stats)
            self._on_lost = on_lost
            self._on_data = on_data
            self._failed = threading.Event()

        def wait_for_frame(self, mode: Any) -> bytearray | None:
            """The next valid frame, or ``None`` after the read timeout (library contract)."""
            if self._failed.is_set():  # the bus is replacing this port; do not spin
                time.sleep(0.05)
                return None
            self._is_reading = True  # quit_reading() clears it to make us return
            framer = self._framer
            framer.escaped = mode == operating_mode.ESCAPED_API_MODE
            try:
                while self._is_reading:
                    frame = framer.pop()
                    if frame is not None:
                        payload = data_payload(frame)
                        if payload is not None:
                            self._on_data(payload, data_source(frame))  # the order they came
                        else:
                            _count_status(frame, framer.stats)
                        return bytearray(frame)
                    data = self.read(self.in_waiting or 1)
                    if not data:
                        framer.flush()
                        return None
                    framer.feed(data)
            except OSError as err:  # serial.SerialException is an OSError
                if self.is_open:
                    self._failed.set()
                    self._on_lost(err)
            return None

    return RadioPort


# -- the bus ------------------------------------------------------------------------------------


class XBeeBus(Bus):
    """Bus over an XBee module on a serial port; see the module docstring."""

    Options = XBeeOptions
    options: XBeeOptions

    @classmethod
    def preload(cls, options: XBeeOptions) -> None:
        """digi-xbee (DependencyError if it is missing, as opening would raise)."""
        _library()

    def __init__(
        self,
        robot_id: int,
        options: XBeeOptions | None = None,
        *,
        wall: Callable[[], float] = time.time,
    ) -> None:
        super().__init__(robot_id, options)
        self.stats.update(
            tx_dropped=0,
            tx_written=0,
            tx_confirmed=0,
            tx_failed=0,
            rx_overflow=0,
            rx_unclaimed=0,
            rx_bad_frames=0,
            rx_garbage_bytes=0,
            disconnects=0,
            reconnects=0,
            tx_fragmented=0,
        )
        self._msg_id = secrets.randbits(16)  # a restarted sender does not reuse recent ids
        self._wall = wall
        self._lib = _library()
        self._tx: collections.deque[bytes] = collections.deque()
        self._tx_cond = threading.Condition()
        self._rx = ReceiveQueue(self.options.rx_queue, self.stats, RELEASE_HOLD)
        self._stop = threading.Event()
        self._busy = False  # the sender thread is writing a frame taken from the queue
        self._lost: BaseException | None = None
        self._device: Any = None
        self._port: Any = None
        self._opener = DeviceOpener(
            self._lib,
            self.options,
            robot_id,
            self.stats,
            on_lost=self._mark_lost,
            on_serial_data=self._on_serial_data,
            on_data=self._on_data,
        )
        self._device, self._port, self.info = self._opener.open()
        self.load = self._check_load()
        self._sender = threading.Thread(
            target=self._run_sender, name=f"xbee-tx-{robot_id}", daemon=True
        )
        self._sender.start()

    # -- start-up -------------------------------------------------------------------------

    def _check_load(self) -> LinkLoad | None:
        opts, info = self.options, self.info
        if opts.swarm_size is None or opts.send_rate is None:
            log.info("robot %d: no radio load check (set swarm_size, send_rate)", self.robot_id)
            return None
        load = link_load(
            opts.swarm_size,
            opts.send_rate,
            baud=opts.baud,
            protocol=opts.protocol,
            api_mode=opts.api_mode,
            multi_transmit=info.multi_transmit,
            broadcast_radius=opts.broadcast_radius,
        )
        link, value = load.worst
        text = (
            f"{opts.swarm_size} robots x {opts.send_rate:g} Hz x {FRAME_SIZE} B at {opts.baud} baud"
            f" ({opts.protocol}, MT {info.multi_transmit}, radius {opts.broadcast_radius}): "
            f"serial in {load.serial_in:.0%}, serial out {load.serial_out:.0%}, air {load.air:.0%}"
        )
        if load.overloaded:
            log.warning(
                "robot %d: radio link overloaded, the %s link needs %.0f%% of its capacity and "
                "will lose frames: %s",
                self.robot_id,
                link,
                value * 100,
                text,
            )
        else:
            log.info("robot %d: radio load: %s", self.robot_id, text)
        return load

    # -- sending ------------------------------------------------------------------------------

    def _send(self, data: bytes) -> None:
        """Queue one frame for the sender thread; never waits for the radio."""
        np_ = self.info.max_payload
        if len(data) > fragment.capacity(np_):
            raise OSError(
                errno.EMSGSIZE,
                f"{len(data)} bytes exceed the {fragment.capacity(np_)} that "
                f"{fragment.MAX_FRAGMENTS} fragments of the radio's maximum payload NP={np_} "
                f"carry",
            )
        with self._tx_cond:
            if self._lost is not None:
                raise OSError(errno.ENETDOWN, f"radio on {self.options.port} is gone; reopening")
            if len(self._tx) >= self.options.queue_depth:
                self._tx.popleft()
                self.stats["tx_dropped"] += 1
            self._tx.append(bytes(data))
            self._tx_cond.notify_all()  # the sender (a close may be waiting too)

    def _packet(self, data: bytes) -> Any:
        lib, device = self._lib, self._device
        if self.options.protocol == "802.15.4":
            return lib.TX64Packet(device.get_next_frame_id(), lib.BROADCAST_64, 0, rf_data=data)
        return lib.TransmitPacket(
            device.get_next_frame_id(),
            lib.BROADCAST_64,
            lib.UNKNOWN_16,
            self.options.broadcast_radius,
            0,
            rf_data=data,
        )

    def _payloads(self, data: bytes) -> list[bytes]:
        """``[data]`` if it fits one payload, else its fragments (see ``fragment``)."""
        np_ = self.info.max_payload
        if len(data) <= np_:
            return [data]
        self._msg_id = (self._msg_id + 1) & 0xFFFF
        self.stats["tx_fragmented"] += 1
        return fragment.split(data, np_, self._msg_id)

    def _run_sender(self) -> None:
        while True:
            with self._tx_cond:
                self._busy = False
                self._tx_cond.notify_all()  # a close waiting for the queue to drain
                while not self._tx and self._lost is None and not self._stop.is_set():
                    self._tx_cond.wait()
                if self._stop.is_set():
                    return
                lost = self._lost
                data = self._tx.popleft() if lost is None else None
                self._busy = data is not None
            if lost is not None:
                self._recover(lost)
                continue
            assert data is not None
            for payload in self._payloads(data):  # a frame's fragments go back to back
                if not self._transmit(payload):
                    break

    def _transmit(self, payload: bytes) -> bool:
        """Write one Transmit Request, in the TDMA slot if set; False if the radio failed."""
        opts = self.options
        if opts.slot_period > 0:
            wait = slot_wait(self._wall(), opts.slot_period, opts.slot_start, opts.slot_end)
            if wait > 0 and self._stop.wait(wait):
                return False
        try:
            self._device.send_packet(self._packet(payload), sync=False)
        except (self._lib.exception.XBeeException, OSError) as err:
            if not self._stop.is_set():
                self._mark_lost(err)
            return False
        self.stats["tx_written"] += 1
        return True

    # -- losing and regaining the radio ------------------------------------------------------

    def _mark_lost(self, err: BaseException) -> None:
        """Called from the reader or the sender thread when the port fails."""
        with self._tx_cond:
            if self._lost is None and not self._stop.is_set():
                self._lost = err
                self._tx.clear()
                self._tx_cond.notify_all()

    def _recover(self, err: BaseException) -> None:
        """Close the failed device, then reopen the port until it is back or the bus closes."""
        opts = self.options
        self.stats["disconnects"] += 1
        log.warning(
            "robot %d: radio on %s lost (%s); frames are dropped, reopening every %g s",
            self.robot_id,
            opts.port,
            err,
            opts.reopen_interval,
        )
        close_quietly(self._device)
        while not self._stop.wait(opts.reopen_interval):
            try:
                device, port, info = self._opener.open()
            except (DeviceUnavailable, DeviceMismatch, CommsError) as retry:
                log.debug("robot %d: radio still away: %s", self.robot_id, retry)
                continue
            with self._tx_cond:
                if self._stop.is_set():
                    close_quietly(device)
                    return
                self._device, self._port, self.info = device, port, info
                self._lost = None
            with self._rx.cond:  # frames of the old port will never be claimed
                self._rx.release()
            self.stats["reconnects"] += 1
            log.warning(
                "robot %d: radio on %s is back (%s)", self.robot_id, opts.port, info.address
            )
            return

    # -- receiving -----------------------------------------------------------------------------

    def _on_serial_data(self, payload: bytes, source: bytes = b"") -> None:
        """The reader thread saw a data frame (from radio address ``source``)."""
        self._rx.seen(payload, source)

    def _on_data(self, message: Any) -> None:
        """digi-xbee's data callback (one of its worker threads): queue the payload."""
        if not self._stop.is_set():
            data, stamp = bytes(message.data), float(message.timestamp)
            self._rx.arrived(data, stamp, lambda: _message_source(message))

    def _recv(self, timeout: float | None) -> tuple[bytes, float | None] | None:
        return self._rx.get(timeout, self._require_open)

    def pending(self) -> int:
        """Frames ready for :meth:`recv`."""
        return self._rx.pending()

    @property
    def connected(self) -> bool:
        """False while the port is gone and being reopened."""
        return self._lost is None

    def _close(self) -> None:
        with self._tx_cond:  # what was sent before close still goes out (a bounded wait)
            self._tx_cond.wait_for(
                lambda: (not self._tx and not self._busy) or self._lost is not None,
                timeout=self.options.timeout,
            )
        self._stop.set()
        with self._tx_cond:
            self._tx_cond.notify_all()
        port = self._port
        if port is not None:  # a write blocked on a full serial line returns at once
            with contextlib.suppress(OSError, AttributeError, TypeError, ValueError):
                port.cancel_write()
        self._sender.join(timeout=self.options.timeout + 5.0)
        with self._tx_cond:
            device = self._device
        close_quietly(device)
        self._rx.clear()


def _message_source(message: Any) -> bytes:
    """The sender's 64-bit radio address in a digi-xbee message, or ``b""`` if it has none."""
    try:
        return bytes(message.remote_device.get_64bit_addr().address)
    except Exception:  # no remote device, or an address the library could not make
        return b""


__all__ = [
    "AIR_BIT_RATE",
    "ApiFramer",
    "LinkLoad",
    "RadioInfo",
    "XBeeBus",
    "XBeeOptions",
    "air_time",
    "link_load",
    "slot_wait",
]

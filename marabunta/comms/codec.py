"""Wire format of marabunta frames: compact, authenticated, pure functions over bytes.

One STATE frame is 40 bytes, little-endian, no padding::

    offset size type  field      meaning
    0      1    u8    version    format version, 1
    1      1    u8    type       1 = STATE
    2      2    u16   sender     robot id of the sender
    4      4    u32   epoch      sender process start, whole seconds of wall clock
    8      4    u32   seq        per-epoch sequence number, starts at 1
    12     8    i64   t_wall_ns  sender wall clock at send, ns since the Unix epoch
    20     4    f32   heading    rad, in [-pi, pi]
    24     4    f32   x          m, |x| <= 1e5
    28     4    f32   y          m, |y| <= 1e5
    32     8    bytes tag        BLAKE2s(key, digest_size=8) over bytes 0..31

Why: a robot broadcasts its state ~10 times a second over links as small as an
XBee payload (~73 bytes), so the frame is fixed-size binary, and because the
medium is shared it carries a keyed tag plus an ``(epoch, seq)`` freshness pair
so forged, corrupted and replayed frames are dropped.  ``epoch`` lets a rebooted
robot (whose ``seq`` restarts at 1) be heard again: freshness is compared
lexicographically on ``(epoch, seq)``.

:func:`encode` and :func:`parse` are stateless and raise; :class:`Decoder` adds
the sender, own-frame and replay checks, never raises and counts why frames were
dropped.  :class:`StateSender` holds the sender's id, epoch and seq counter.
See ``docs/wire-format.md``.
"""

from __future__ import annotations

import dataclasses
import enum
import hashlib
import hmac
import logging
import math
import struct
import time
from collections.abc import Callable, Collection
from typing import Any

from marabunta.errors import CodecError, DecodeError

log = logging.getLogger(__name__)

VERSION = 1
TAG_SIZE = 8
_BODY = struct.Struct("<BBHIIqfff")
BODY_SIZE = _BODY.size  # 32
FRAME_SIZE = BODY_SIZE + TAG_SIZE  # 40
MAX_FRAME_SIZE = 48
"""Budget for a STATE frame (an XBee 802.15.4 payload holds ~73 bytes)."""

MIN_KEY_SIZE = 16
MAX_KEY_SIZE = 32  # BLAKE2s key limit

U16_MAX = 0xFFFF
U32_MAX = 0xFFFF_FFFF
I64_MIN = -(2**63)
I64_MAX = 2**63 - 1

POSITION_LIMIT = 1.0e5
"""Largest accepted ``|x|`` and ``|y|`` in metres (exactly representable in float32)."""


def _f32(value: float) -> float:
    return float(struct.unpack("<f", struct.pack("<f", value))[0])


HEADING_LIMIT = _f32(math.pi)
"""Largest ``|heading|`` a decoder accepts: float32(pi), slightly above ``math.pi``."""

FLOAT32_REL_ERROR = 2.0**-24
"""A round trip changes a normal float by at most this fraction of its magnitude."""

REASONS: tuple[str, ...] = (
    "truncated",
    "oversized",
    "version",
    "type",
    "tag",
    "value",
    "unknown_sender",
    "replay",
    "own",
    "internal",
)
"""Rejection reasons, in check order (``internal`` = a bug caught by :class:`Decoder`)."""


class MsgType(enum.IntEnum):
    """Frame types."""

    STATE = 1
    COMMAND = 2  # lab -> robots: start/stop a run (see the COMMAND section below)


@dataclasses.dataclass(frozen=True, slots=True)
class StateMessage:
    """One robot's state as broadcast to its neighbours."""

    sender: int
    epoch: int
    seq: int
    t_wall_ns: int
    heading: float
    x: float
    y: float
    type: MsgType = MsgType.STATE

    @property
    def freshness(self) -> tuple[int, int]:
        """``(epoch, seq)``: a larger pair is a newer frame from the same sender."""
        return (self.epoch, self.seq)


def _check_key(key: bytes) -> None:
    if not isinstance(key, (bytes, bytearray)):
        raise CodecError(f"key must be bytes, got {type(key).__name__}")
    if not MIN_KEY_SIZE <= len(key) <= MAX_KEY_SIZE:
        raise CodecError(f"key must be {MIN_KEY_SIZE}..{MAX_KEY_SIZE} bytes, got {len(key)}")


def _mac(key: bytes) -> Any:
    return hashlib.blake2s(key=bytes(key), digest_size=TAG_SIZE)


def _check_int(name: str, value: object, low: int, high: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise CodecError(f"{name} must be an integer, got {value!r}")
    if not low <= value <= high:
        raise CodecError(f"{name} must be in {low}..{high}, got {value}")
    return value


def _check_float(name: str, value: object, limit: float) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise CodecError(f"{name} must be a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise CodecError(f"{name} must be finite, got {value}")
    if abs(value) > limit:
        raise CodecError(f"{name} must be within ±{limit:g}, got {value}")
    return value


def _body(msg: StateMessage) -> bytes:
    if msg.type != MsgType.STATE:
        raise CodecError(f"cannot encode message type {msg.type!r}")
    return _BODY.pack(
        VERSION,
        int(MsgType.STATE),
        _check_int("sender", msg.sender, 0, U16_MAX),
        _check_int("epoch", msg.epoch, 0, U32_MAX),
        _check_int("seq", msg.seq, 0, U32_MAX),
        _check_int("t_wall_ns", msg.t_wall_ns, 0, I64_MAX),
        _check_float("heading", msg.heading, math.pi),
        _check_float("x", msg.x, POSITION_LIMIT),
        _check_float("y", msg.y, POSITION_LIMIT),
    )


def encode(msg: StateMessage, key: bytes) -> bytes:
    """Frame ``msg``; raise :class:`CodecError` on a non-finite or out-of-range field."""
    _check_key(key)
    body = _body(msg)
    mac = _mac(key)
    mac.update(body)
    return body + mac.digest()


def _parse(data: bytes, mac: Any) -> StateMessage:
    """Checks shared by :func:`parse` and :class:`Decoder`; ``mac`` is a fresh keyed hash."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise TypeError(f"frame must be bytes, got {type(data).__name__}")
    size = len(data)
    if size < FRAME_SIZE:
        raise DecodeError("truncated", f"frame of {size} bytes, need {FRAME_SIZE}")
    if size > FRAME_SIZE:
        raise DecodeError("oversized", f"frame of {size} bytes, expected {FRAME_SIZE}")
    if data[0] != VERSION:
        raise DecodeError("version", f"version {data[0]}, expected {VERSION}")
    if data[1] != MsgType.STATE:
        raise DecodeError("type", f"message type {data[1]} is unknown")
    body = bytes(data[:BODY_SIZE])
    mac.update(body)
    if not hmac.compare_digest(mac.digest(), bytes(data[BODY_SIZE:])):
        raise DecodeError("tag", "authentication tag mismatch")
    _v, _t, sender, epoch, seq, t_wall_ns, heading, x, y = _BODY.unpack(body)
    if not (
        math.isfinite(heading)
        and abs(heading) <= HEADING_LIMIT
        and math.isfinite(x)
        and abs(x) <= POSITION_LIMIT
        and math.isfinite(y)
        and abs(y) <= POSITION_LIMIT
        and t_wall_ns >= 0
    ):
        raise DecodeError(
            "value", f"field out of range: heading={heading} x={x} y={y} t_wall_ns={t_wall_ns}"
        )
    return StateMessage(sender, epoch, seq, t_wall_ns, heading, x, y)


def parse(data: bytes, key: bytes) -> StateMessage:
    """Check and unpack one frame without any state; raise :class:`DecodeError` with ``reason``.

    Checks, in order: length (``truncated``/``oversized``), ``version``, ``type``,
    ``tag``, ``value``.  Sender, own-frame and replay checks need state: see
    :class:`Decoder`.
    """
    _check_key(key)
    return _parse(data, _mac(key))


class Decoder:
    """Stateful receive-side checks; :meth:`decode` never raises.

    ``known_ids`` are the robots we accept frames from (``own_id`` is implicitly
    known so our own looped-back frames count as ``own``, not ``unknown_sender``).
    The newest accepted ``(epoch, seq)`` per sender is remembered; a frame that
    is not newer is a ``replay``.
    """

    def __init__(self, key: bytes, known_ids: Collection[int], own_id: int | None = None) -> None:
        _check_key(key)
        self._proto = _mac(key)
        self.own_id = own_id
        self.known_ids: frozenset[int] = frozenset(known_ids) | (
            frozenset() if own_id is None else frozenset({own_id})
        )
        self.stats: dict[str, int] = {"accepted": 0, **dict.fromkeys(REASONS, 0)}
        self._last: dict[int, tuple[int, int]] = {}

    def decode(self, data: bytes) -> StateMessage | None:
        """The frame's message, or ``None`` (reason counted in :attr:`stats`) if rejected."""
        try:
            msg = _parse(data, self._proto.copy())
            if msg.sender not in self.known_ids:
                raise DecodeError("unknown_sender", f"sender {msg.sender} is not a known robot")
            if msg.sender == self.own_id:
                raise DecodeError("own", "our own frame")
            fresh = (msg.epoch, msg.seq)
            last = self._last.get(msg.sender)
            if last is not None and fresh <= last:
                raise DecodeError("replay", f"sender {msg.sender}: {fresh} is not after {last}")
            self._last[msg.sender] = fresh
        except DecodeError as err:
            self.stats[err.reason] = self.stats.get(err.reason, 0) + 1
            if err.reason != "own":
                log.debug("frame dropped (%s): %s", err.reason, err)
            return None
        except Exception:
            self.stats["internal"] += 1
            log.debug("frame dropped (internal error)", exc_info=True)
            return None
        self.stats["accepted"] += 1
        return msg

    def last_seen(self, sender: int) -> tuple[int, int] | None:
        """Newest accepted ``(epoch, seq)`` of ``sender``, if any."""
        return self._last.get(sender)

    def forget(self, sender: int | None = None) -> None:
        """Drop the replay state of ``sender`` (of all if ``None``)."""
        if sender is None:
            self._last.clear()
        else:
            self._last.pop(sender, None)


class StateSender:
    """Builds successive STATE frames of one robot: holds its id, epoch and seq counter.

    ``epoch`` defaults to the wall clock's whole seconds now (the process start,
    in practice); ``seq`` of the first frame is 1.  When ``seq`` would overflow
    u32 the epoch is bumped and ``seq`` restarts, so freshness keeps increasing.
    """

    def __init__(
        self,
        key: bytes,
        sender: int,
        epoch: int | None = None,
        *,
        wall_ns: Callable[[], int] = time.time_ns,
    ) -> None:
        _check_key(key)
        self._proto = _mac(key)
        self.sender = _check_int("sender", sender, 0, U16_MAX)
        self._wall_ns = wall_ns
        if epoch is None:
            epoch = wall_ns() // 1_000_000_000
        self._epoch = _check_int("epoch", epoch, 0, U32_MAX)
        self._seq = 0

    @property
    def epoch(self) -> int:
        """Epoch of the next frame."""
        return self._epoch

    @property
    def seq(self) -> int:
        """``seq`` of the last frame built (0 before the first)."""
        return self._seq

    def message(
        self, heading: float, x: float, y: float, t_wall_ns: int | None = None
    ) -> StateMessage:
        """Next message (advances ``seq``); ``heading`` is wrapped to [-pi, pi]."""
        if self._seq >= U32_MAX:
            self._epoch = _check_int("epoch", self._epoch + 1, 0, U32_MAX)
            self._seq = 0
        self._seq += 1
        if isinstance(heading, (int, float)) and math.isfinite(heading):
            heading = math.remainder(heading, math.tau)
        return StateMessage(
            sender=self.sender,
            epoch=self._epoch,
            seq=self._seq,
            t_wall_ns=self._wall_ns() if t_wall_ns is None else t_wall_ns,
            heading=heading,
            x=x,
            y=y,
        )

    def next(self, heading: float, x: float, y: float, t_wall_ns: int | None = None) -> bytes:
        """Frame the next state; raise :class:`CodecError` on a bad value (seq still advances)."""
        body = _body(self.message(heading, x, y, t_wall_ns))
        mac = self._proto.copy()
        mac.update(body)
        return body + mac.digest()


Encoder = StateSender
"""Alias of :class:`StateSender`."""

__all__ = [
    "FLOAT32_REL_ERROR",
    "FRAME_SIZE",
    "HEADING_LIMIT",
    "MAX_FRAME_SIZE",
    "POSITION_LIMIT",
    "REASONS",
    "VERSION",
    "Decoder",
    "Encoder",
    "MsgType",
    "StateMessage",
    "StateSender",
    "encode",
    "parse",
]


# -- COMMAND frames: the lab tells the swarm to start or stop a run ----------------------------
#
# Kept apart from the STATE code above on purpose (it only reuses the key and tag helpers).
# One COMMAND frame is 64 bytes, little-endian, no padding::
#
#     offset size type  field      meaning
#     0      1    u8    version    format version, 1
#     1      1    u8    type       2 = COMMAND
#     2      2    u16   sender     issuer id (the lab laptop; not a robot id)
#     4      4    u32   seq        issuer's counter (for logs; freshness uses t_wall_ns)
#     8      8    i64   t_wall_ns  issuer wall clock at send, ns; strictly increasing per issuer
#     16     1    u8    op         1 = START, 2 = STOP
#     17     1    u8    k          START: ring degree for this run, 0 = as configured
#     18     2    u16   target     robot id, 0xFFFF = every robot
#     20     8    i64   t_at_ns    START: wall time of the run's origin T (ns); STOP: 0
#     28     4    f32   duration   START: s, 0 = until a STOP (read back to 7 digits)
#     32     4    f32   frequency  START: leader frequency (Hz), NaN = as configured (7 digits)
#     36     20   bytes run_id     ASCII [A-Za-z0-9._-], NUL-padded (STOP: empty = any run)
#     56     8    bytes tag        BLAKE2s(key, digest_size=8) over bytes 0..55
#
# Receivers drop (and count) a frame that is not authentic, is *stale* (issued more than
# ``max_age`` seconds away from the receiver's wall clock, which chrony keeps close to the
# lab's) or is a *replay* (``t_wall_ns`` not after the newest accepted from that issuer).
# The issuer repeats a command a few times (radio loss); each repeat is a new frame and the
# robot treats an identical (op, run_id, t_at_ns) as one command.

_CMD = struct.Struct("<BBHIqBBHqff20s")
CMD_BODY_SIZE = _CMD.size  # 56
CMD_FRAME_SIZE = CMD_BODY_SIZE + TAG_SIZE  # 64
ALL_ROBOTS = 0xFFFF
RUN_ID_MAX = 20
_RUN_ID_CHARS = frozenset("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789._-")
COMMAND_MAX_AGE = 10.0
"""Default staleness bound (s) between a command's issue time and its reception."""
DURATION_LIMIT = 7 * 86400.0
CMD_REASONS: tuple[str, ...] = (
    "truncated",
    "oversized",
    "version",
    "type",
    "tag",
    "value",
    "stale",
    "replay",
    "internal",
)


class CommandOp(enum.IntEnum):
    START = 1
    STOP = 2


def check_run_id(run_id: str, *, allow_empty: bool = False) -> str:
    """``run_id`` if it is 1..20 characters of ``[A-Za-z0-9._-]``; else :class:`CodecError`."""
    if not isinstance(run_id, str):
        raise CodecError(f"run id must be a string, got {run_id!r}")
    if not run_id and allow_empty:
        return run_id
    if not 1 <= len(run_id) <= RUN_ID_MAX or not set(run_id) <= _RUN_ID_CHARS or run_id[0] == ".":
        raise CodecError(
            f"run id must be 1..{RUN_ID_MAX} characters of A-Z a-z 0-9 . _ - "
            f"(not starting with '.'), got {run_id!r}"
        )
    return run_id


@dataclasses.dataclass(frozen=True, slots=True)
class Command:
    """A START or STOP command for the swarm (or one robot: ``target``)."""

    op: CommandOp
    run_id: str = ""
    t_at_ns: int = 0
    duration: float = 0.0
    frequency: float = math.nan
    k: int = 0
    target: int = ALL_ROBOTS
    sender: int = 0
    seq: int = 0
    t_wall_ns: int = 0

    @property
    def identity(self) -> tuple[int, str, int]:
        """What repeats of one command share: (op, run_id, t_at_ns)."""
        return (int(self.op), self.run_id, self.t_at_ns)

    def for_robot(self, robot_id: int) -> bool:
        return self.target in (ALL_ROBOTS, robot_id)

    def to_json(self) -> dict[str, Any]:
        """Plain data for logs (NaN frequency becomes ``None``)."""
        return {
            "op": self.op.name.lower(),
            "run_id": self.run_id,
            "t_at": self.t_at_ns * 1e-9,
            "duration": self.duration,
            "frequency": None if math.isnan(self.frequency) else self.frequency,
            "k": self.k,
            "target": self.target,
            "sender": self.sender,
            "seq": self.seq,
            "t_issued": self.t_wall_ns * 1e-9,
        }


def _command_body(cmd: Command) -> bytes:
    try:
        op = CommandOp(cmd.op)
    except ValueError:
        raise CodecError(f"unknown command op {cmd.op!r}") from None
    run_id = check_run_id(cmd.run_id, allow_empty=op == CommandOp.STOP)
    duration = _check_float("duration", cmd.duration, DURATION_LIMIT)
    if duration < 0:
        raise CodecError(f"duration must be >= 0, got {duration}")
    freq = cmd.frequency
    if not (isinstance(freq, float) and math.isnan(freq)):
        freq = _check_float("frequency", freq, 10.0)
        if freq < 0:
            raise CodecError(f"frequency must be >= 0 Hz, got {freq}")
    return _CMD.pack(
        VERSION,
        int(MsgType.COMMAND),
        _check_int("sender", cmd.sender, 0, U16_MAX),
        _check_int("seq", cmd.seq, 0, U32_MAX),
        _check_int("t_wall_ns", cmd.t_wall_ns, 0, I64_MAX),
        int(op),
        _check_int("k", cmd.k, 0, 255),
        _check_int("target", cmd.target, 0, U16_MAX),
        _check_int("t_at_ns", cmd.t_at_ns, 0, I64_MAX),
        duration,
        freq,
        run_id.encode("ascii"),
    )


def encode_command(cmd: Command, key: bytes) -> bytes:
    """Frame ``cmd``; raise :class:`CodecError` on a bad field."""
    _check_key(key)
    body = _command_body(cmd)
    mac = _mac(key)
    mac.update(body)
    return body + mac.digest()


def is_command_frame(data: bytes) -> bool:
    """Cheap routing test: does ``data`` claim to be a COMMAND frame (not yet verified)?"""
    return len(data) >= 2 and data[1] == MsgType.COMMAND


def parse_command(data: bytes, key: bytes) -> Command:
    """Check the length, version, type, tag and values of one COMMAND frame (no freshness)."""
    _check_key(key)
    return _parse_command(data, _mac(key))


def _parse_command(data: bytes, mac: Any) -> Command:
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise TypeError(f"frame must be bytes, got {type(data).__name__}")
    size = len(data)
    if size < CMD_FRAME_SIZE:
        raise DecodeError("truncated", f"command of {size} bytes, need {CMD_FRAME_SIZE}")
    if size > CMD_FRAME_SIZE:
        raise DecodeError("oversized", f"command of {size} bytes, expected {CMD_FRAME_SIZE}")
    if data[0] != VERSION:
        raise DecodeError("version", f"version {data[0]}, expected {VERSION}")
    if data[1] != MsgType.COMMAND:
        raise DecodeError("type", f"message type {data[1]} is not COMMAND")
    body = bytes(data[:CMD_BODY_SIZE])
    mac.update(body)
    if not hmac.compare_digest(mac.digest(), bytes(data[CMD_BODY_SIZE:])):
        raise DecodeError("tag", "authentication tag mismatch")
    fields = _CMD.unpack(body)
    sender, seq, t_wall_ns, op, k, target, t_at_ns, duration, freq, raw_id = fields[2:]
    run_id_bytes = raw_id.rstrip(b"\0")
    try:
        op = CommandOp(op)
        run_id = check_run_id(run_id_bytes.decode("ascii"), allow_empty=op == CommandOp.STOP)
    except (ValueError, CodecError) as err:
        raise DecodeError("value", f"bad op or run id: {err}") from None
    if not (
        t_wall_ns >= 0
        and t_at_ns >= 0
        and math.isfinite(duration)
        and 0 <= duration <= DURATION_LIMIT
        and (math.isnan(freq) or 0 <= freq <= 10.0)
        and (op == CommandOp.START or (t_at_ns == 0 and duration == 0))
        and (op == CommandOp.STOP or t_at_ns > 0)
    ):
        raise DecodeError("value", f"field out of range in command {op.name}")
    # f32 on the wire: back to the 7 significant digits float32 holds, so 0.04 stays 0.04
    duration, freq = float(f"{duration:.7g}"), float(f"{freq:.7g}")
    return Command(op, run_id, t_at_ns, duration, freq, k, target, sender, seq, t_wall_ns)


class CommandDecoder:
    """Receive-side checks of COMMAND frames; :meth:`decode` never raises.

    Rejects, in order: length, version, type, tag, values, ``stale`` (issued more
    than ``max_age`` s from our wall clock ``wall()``), ``replay`` (``t_wall_ns``
    not after the newest accepted from the same issuer).
    """

    def __init__(
        self,
        key: bytes,
        *,
        max_age: float = COMMAND_MAX_AGE,
        wall: Callable[[], float] = time.time,
    ) -> None:
        _check_key(key)
        self._proto = _mac(key)
        self.max_age = float(max_age)
        self._wall = wall
        self.stats: dict[str, int] = {"accepted": 0, **dict.fromkeys(CMD_REASONS, 0)}
        self._last: dict[int, int] = {}

    def decode(self, data: bytes, now: float | None = None) -> Command | None:
        """The command, or ``None`` (reason counted in :attr:`stats`)."""
        try:
            cmd = _parse_command(data, self._proto.copy())
            now = self._wall() if now is None else now
            age = now - cmd.t_wall_ns * 1e-9
            if not abs(age) <= self.max_age:
                raise DecodeError("stale", f"issued {age:.3f} s from our clock")
            last = self._last.get(cmd.sender)
            if last is not None and cmd.t_wall_ns <= last:
                raise DecodeError("replay", f"issuer {cmd.sender}: not after {last}")
            self._last[cmd.sender] = cmd.t_wall_ns
        except DecodeError as err:
            self.stats[err.reason] = self.stats.get(err.reason, 0) + 1
            log.info("command dropped (%s): %s", err.reason, err)
            return None
        except Exception:
            self.stats["internal"] += 1
            log.debug("command dropped (internal error)", exc_info=True)
            return None
        self.stats["accepted"] += 1
        return cmd


class CommandSender:
    """Builds successive COMMAND frames of one issuer with strictly increasing ``t_wall_ns``."""

    def __init__(
        self, key: bytes, sender: int, *, wall_ns: Callable[[], int] = time.time_ns
    ) -> None:
        _check_key(key)
        self._key = bytes(key)
        self.sender = _check_int("sender", sender, 0, U16_MAX)
        self._wall_ns = wall_ns
        self._seq = 0
        self._last_ns = 0

    def frame(self, cmd: Command) -> bytes:
        """Frame ``cmd`` as the next command of this issuer (sender, seq, t_wall_ns filled in)."""
        self._seq = self._seq + 1 if self._seq < U32_MAX else 1
        self._last_ns = max(self._wall_ns(), self._last_ns + 1)
        stamped = dataclasses.replace(
            cmd, sender=self.sender, seq=self._seq, t_wall_ns=self._last_ns
        )
        return encode_command(stamped, self._key)


__all__ += [
    "ALL_ROBOTS",
    "CMD_FRAME_SIZE",
    "CMD_REASONS",
    "Command",
    "CommandDecoder",
    "CommandOp",
    "CommandSender",
    "check_run_id",
    "encode_command",
    "is_command_frame",
    "parse_command",
]

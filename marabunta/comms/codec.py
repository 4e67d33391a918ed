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


def sender_of(data: bytes) -> int | None:
    """The sender id a frame *claims* (bytes 2..3), unauthenticated; ``None`` if too short.

    For filtering by sender before any MAC is computed: a frame from a robot we do
    not listen to is dropped for the price of a slice, whatever its tag.
    """
    if len(data) < 4:
        return None
    return data[2] | (data[3] << 8)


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
    "sender_of",
]

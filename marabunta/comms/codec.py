"""Wire format of marabunta frames: compact, authenticated, pure functions over bytes.

One STATE frame is 40 bytes, little-endian, no padding::

    offset size type  field      meaning
    0      1    u8    version    format version, 2
    1      1    u8    type       1 = STATE
    2      2    u16   sender     robot id of the sender
    4      4    u32   epoch      random id of the sender's incarnation, drawn at start
    8      4    u32   seq        per-epoch sequence number, starts at 1
    12     8    i64   t_wall_ns  sender wall clock at send, ns since the Unix epoch
    20     4    f32   heading    rad, in [-pi, pi]
    24     4    f32   x          m, |x| <= 1e5
    28     4    f32   y          m, |y| <= 1e5
    32     8    bytes tag        BLAKE2s(key, digest_size=8) over bytes 0..31

Why: a robot broadcasts its state ~10 times a second over links as small as an
XBee payload (~73 bytes), so the frame is fixed-size binary, and because the
medium is shared it carries a keyed tag, and a timestamp, epoch and seq that let
a receiver drop replayed frames and recognise restarts and duplicate ids (rules
in :mod:`marabunta.comms.freshness`).  Version 2 has version 1's layout; what
changed is the meaning of ``epoch`` (random, no longer the start second) and
freshness (a timestamp window and order instead of ``(epoch, seq)`` order).

:func:`encode` and :func:`parse` are stateless and raise; :class:`Decoder` adds
the sender, own-frame and freshness checks, never raises and counts why frames
were dropped.  :class:`StateSender` holds the sender's id, epoch and seq counter.
See ``docs/wire-format.md``.
"""

from __future__ import annotations

import bisect
import dataclasses
import enum
import hashlib
import hmac
import logging
import math
import secrets
import struct
import time
from collections.abc import Callable, Collection
from typing import Any, Protocol

from marabunta import geometry
from marabunta.comms.freshness import DEFAULT_WINDOW, Freshness, Note
from marabunta.comms.ratelimit import WARN_INTERVAL, WarnLimiter, held_note
from marabunta.errors import CodecError, DecodeError

log = logging.getLogger(__name__)

VERSION = 2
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

POSITION_LIMIT = geometry.POSITION_LIMIT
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
    "unknown_sender",
    "own",
    "clock_skew",
    "replay",
    "tag",
    "value",
    "duplicate_id",
    "internal",
)
"""Rejection reasons, in check order (``internal`` = a bug caught by :class:`Decoder`).

Everything before ``tag`` is checked on the unauthenticated header, so a frame
that cannot be valid costs no MAC; only ``value`` and ``duplicate_id`` are
counted for frames known to come from a key holder.
"""

NOTES: tuple[str, ...] = ("restarts", "id_clash")
"""Counters of accepted frames that showed a sender restart or two senders sharing an id."""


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
    def freshness(self) -> int:
        """Order key of one sender's frames: its timestamp (a larger one is newer)."""
        return self.t_wall_ns


def _check_key(key: bytes) -> None:
    if not isinstance(key, (bytes, bytearray)):
        raise CodecError(f"key must be bytes, got {type(key).__name__}")
    if not MIN_KEY_SIZE <= len(key) <= MAX_KEY_SIZE:
        raise CodecError(f"key must be {MIN_KEY_SIZE}..{MAX_KEY_SIZE} bytes, got {len(key)}")


def _mac(key: bytes) -> Any:
    return hashlib.blake2s(key=bytes(key), digest_size=TAG_SIZE)


_SHARED: dict[Any, Any] = {}
"""Keyed MAC states and id sets that every decoder and sender of a process with the same
key or swarm shares (``_shared``)."""


def _shared(kind: str, value: Any, make: Callable[[Any], Any]) -> Any:
    """One ``make(value)`` per ``(kind, value)`` in this process, never changed once made:
    the hundreds of robots of one process (a mock-swarm worker) each keep a reference
    instead of a copy, so the one they all read stays in the CPU's cache.  Bounded: a
    process that makes many (tests) starts over."""
    got = _SHARED.get((kind, value))
    if got is None:
        if len(_SHARED) >= 64:
            _SHARED.clear()
        got = _SHARED[(kind, value)] = make(value)
    return got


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


def _envelope(data: Any, size: int, mtype: MsgType) -> str | None:
    """Why ``data`` is not a frame of ``size`` bytes and type ``mtype``, or None.

    The first checks of every frame, STATE or COMMAND, in the documented order:
    ``truncated``/``oversized``, ``version``, ``type``."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise TypeError(f"frame must be bytes, got {type(data).__name__}")
    if len(data) != size:
        return "truncated" if len(data) < size else "oversized"
    if data[0] != VERSION:
        return "version"
    if data[1] != mtype:
        return "type"
    return None


def _open(data: Any, size: int, mtype: MsgType, tagged: int, mac: Any) -> bytes:
    """Check the envelope and the swarm tag over ``data[:tagged]``; return those bytes.

    Raises :class:`DecodeError` with the reason of :func:`_envelope` or ``tag``."""
    reason = _envelope(data, size, mtype)
    if reason is not None:
        if reason == "version":
            detail = f"version {data[0]}, expected {VERSION}"
        elif reason == "type":
            detail = f"message type {data[1]} is not {mtype.name}"
        else:
            need = "need" if reason == "truncated" else "expected"
            detail = f"{mtype.name.lower()} of {len(data)} bytes, {need} {size}"
        raise DecodeError(reason, detail)
    signed = bytes(data[:tagged])
    mac.update(signed)
    if not hmac.compare_digest(mac.digest(), bytes(data[tagged:])):
        raise DecodeError("tag", "authentication tag mismatch (not from this swarm)")
    return signed


def _state_values_ok(heading: float, x: float, y: float, t_wall_ns: int) -> bool:
    """A STATE frame's values within what the wire format carries (finite, in range)."""
    return (
        math.isfinite(heading)
        and abs(heading) <= HEADING_LIMIT
        and math.isfinite(x)
        and abs(x) <= POSITION_LIMIT
        and math.isfinite(y)
        and abs(y) <= POSITION_LIMIT
        and t_wall_ns >= 0
    )


def _parse(data: bytes, mac: Any) -> StateMessage:
    """Checks shared by :func:`parse` and :class:`Decoder`; ``mac`` is a fresh keyed hash."""
    body = _open(data, FRAME_SIZE, MsgType.STATE, BODY_SIZE, mac)
    _v, _t, sender, epoch, seq, t_wall_ns, heading, x, y = _BODY.unpack(body)
    if not _state_values_ok(heading, x, y, t_wall_ns):
        raise DecodeError(
            "value", f"field out of range: heading={heading} x={x} y={y} t_wall_ns={t_wall_ns}"
        )
    return StateMessage(sender, epoch, seq, t_wall_ns, heading, x, y)


def parse(data: bytes, key: bytes) -> StateMessage:
    """Check and unpack one frame without any state; raise :class:`DecodeError` with ``reason``.

    Checks, in order: length (``truncated``/``oversized``), ``version``, ``type``,
    ``tag``, ``value``.  Sender, own-frame and freshness checks need state and a
    clock: see
    :class:`Decoder`.
    """
    _check_key(key)
    return _parse(data, _mac(key))


_HEAD = struct.Struct("<HIIq")  # sender, epoch, seq, t_wall_ns at offset 2
_VALUES = struct.Struct("<fff")  # heading, x, y at offset 20
_STATE = int(MsgType.STATE)

PROBE_INTERVAL = 1.0
"""Seconds between tag checks of one sender's skewed frames (to report a wrong clock)."""

Report = Callable[[str, dict[str, Any]], None]
"""``report(event, fields)``: how a :class:`Decoder` tells its owner what it noticed."""


def _seconds(value: float) -> str:
    return f"{value:.0f}" if abs(value) >= 10 else f"{value:.2f}"


class Decoder:
    """Stateful receive-side checks; :meth:`decode` never raises.

    ``known_ids`` are the robots we accept frames from (``own_id`` is implicitly
    known so that frames carrying our id are recognised).  Checks run cheapest
    first, and everything up to the freshness window and order is read from the
    unauthenticated header, so a frame that cannot be valid costs no MAC (see
    :data:`REASONS` and docs/wire-format.md).  Freshness is
    :class:`~marabunta.comms.freshness.Freshness`: a ``window`` (s) around
    ``wall_ns()`` (the receiver's wall clock, ns; called only for frames that
    reach that check) and a strictly rising timestamp per sender.

    ``report(event, fields)`` is told, and the log warned, of: ``clock_skew``
    (once per sender until it is heard in the window again, only after its tag
    checked out, and at most once per sender per ``warn_interval`` s: a recorded
    frame replayed between good ones would otherwise be a warning each time; the
    next line says how many were held back), ``clock_ok`` (after a reported
    ``clock_skew``), ``restart`` and ``duplicate_id`` (once per sender).
    Call :meth:`note_sent` with every frame we send, so that our own frames are
    told apart from another robot's frames with our id.
    """

    def __init__(
        self,
        key: bytes,
        known_ids: Collection[int],
        own_id: int | None = None,
        *,
        window: float = DEFAULT_WINDOW,
        wall_ns: Callable[[], int] = time.time_ns,
        report: Report | None = None,
        warn_interval: float = WARN_INTERVAL,
    ) -> None:
        _check_key(key)
        self._proto = _shared("mac", bytes(key), _mac)  # (only ever copied)
        self.own_id = own_id
        ids = frozenset(known_ids) | (frozenset() if own_id is None else frozenset({own_id}))
        self.known_ids: frozenset[int] = _shared("ids", ids, frozenset)
        self.freshness = Freshness(window)
        self.wall_ns = wall_ns
        self._report_to = report
        self.stats: dict[str, int] = {
            "accepted": 0,
            **dict.fromkeys(REASONS, 0),
            **dict.fromkeys(NOTES, 0),
        }
        self._own_epochs: dict[int, int] = {}  # epoch -> highest seq we sent in it
        self._skewed: dict[int, float] = {}  # sender -> reported offset (s)
        self._probed: dict[int, int] = {}  # sender -> now_ns of the last skew tag check
        self._probe_ns = round(PROBE_INTERVAL * 1e9)
        self._clashed: set[int] = set()
        self._warn = WarnLimiter(warn_interval)
        self._quiet: set[int] = set()  # skewed senders whose warning was held back

    # -- the receive path --------------------------------------------------------------

    def decode(self, data: bytes, now_ns: int | None = None) -> StateMessage | None:
        """The frame's message, or ``None`` (reason counted in :attr:`stats`) if rejected.

        ``now_ns`` is the receiver's wall clock at arrival; default ``wall_ns()``.
        """
        try:
            out = self._decode(data, now_ns)
        except Exception:
            self.stats["internal"] += 1
            log.debug("frame dropped (internal error)", exc_info=True)
            return None
        if isinstance(out, str):
            self.stats[out] += 1
            return None
        self.stats["accepted"] += 1
        return out

    def _decode(self, data: bytes, now_ns: int | None) -> StateMessage | str:
        """The message, or the reason to reject it; the cheapest checks first."""
        # the common case in one line; anything else gets its reason from _envelope
        if (
            type(data) is not bytes
            or len(data) != FRAME_SIZE
            or data[1] != _STATE
            or data[0] != VERSION
        ):
            reason = _envelope(data, FRAME_SIZE, MsgType.STATE)
            if reason is not None:
                return reason
            data = bytes(data)
        sender, epoch, seq, t_ns = _HEAD.unpack_from(data, 2)
        if sender not in self.known_ids:
            return "unknown_sender"
        own = sender == self.own_id
        if own and seq <= self._own_epochs.get(epoch, -1):
            return "own"  # our frame looped back (or replayed to us)
        now = self.wall_ns() if now_ns is None else now_ns
        reason = self.freshness.check(sender, t_ns, now)
        if reason is not None:
            if reason == "clock_skew":
                self._probe_skew(data, sender, t_ns, now)
            return reason
        if not self._tag_ok(data):
            return "tag"
        heading, x, y = _VALUES.unpack_from(data, 20)
        if not _state_values_ok(heading, x, y, t_ns):
            return "value"
        if own:  # a key holder sends with our id, and it is not us
            self._clash(sender, f"another robot is sending frames with our id {sender}")
            return "duplicate_id"
        note = self.freshness.commit(sender, epoch, seq, t_ns)
        if note is not Note.SAME and note is not Note.FIRST:
            if note is Note.RESTART:
                self.stats["restarts"] += 1
                self._report("restart", logging.INFO, f"robot {sender} restarted", robot=sender)
            else:
                self.stats["id_clash"] += 1
                self._clash(sender, f"two robots are sending frames with id {sender}")
        if self._skewed and sender in self._skewed:
            del self._skewed[sender]
            self._probed.pop(sender, None)
            if sender in self._quiet:  # its skew was not logged: neither is the all-clear
                self._quiet.discard(sender)
                return StateMessage(sender, epoch, seq, t_ns, heading, x, y)
            self._report(
                "clock_ok",
                logging.INFO,
                f"robot {sender}'s clock is within ±{self.freshness.window:g} s again",
                robot=sender,
            )
        return StateMessage(sender, epoch, seq, t_ns, heading, x, y)

    def _tag_ok(self, data: bytes) -> bool:
        mac = self._proto.copy()
        mac.update(data[:BODY_SIZE])
        return hmac.compare_digest(mac.digest(), data[BODY_SIZE:])

    def _probe_skew(self, data: bytes, sender: int, t_ns: int, now_ns: int) -> None:
        """Report a sender's wrong clock once, if a skewed frame of it is authentic.

        At most one tag check per sender per :data:`PROBE_INTERVAL`, so a flood of
        skewed forgeries costs no more MACs than the swarm has robots.
        """
        if sender in self._skewed:
            return
        last = self._probed.get(sender)
        if last is not None and 0 <= now_ns - last < self._probe_ns:
            return
        self._probed[sender] = now_ns
        if not self._tag_ok(data):
            return
        offset = (t_ns - now_ns) / 1e9
        self._skewed[sender] = offset
        held = self._warn.allow(("clock_skew", sender), now_ns * 1e-9)
        if held is None:
            self._quiet.add(sender)
            return
        self._quiet.discard(sender)
        side = "ahead of" if offset > 0 else "behind"
        self._report(
            "clock_skew",
            logging.WARNING,
            f"robot {sender}'s clock is off by {_seconds(abs(offset))} s ({side} ours; "
            f"window ±{self.freshness.window:g} s), or a recording of it is replayed: "
            f"its frames are dropped{held_note(held, self._warn.interval)}",
            robot=sender,
            offset_s=offset,
            held_back=held,
        )

    def _clash(self, sender: int, message: str) -> None:
        if sender in self._clashed:
            return
        self._clashed.add(sender)
        self._report(
            "duplicate_id", logging.WARNING, f"{message}: is one id configured twice?", robot=sender
        )

    def _report(self, event: str, level: int, message: str, **fields: Any) -> None:
        log.log(level, "%s", message)
        if self._report_to is not None:
            self._report_to(event, {"message": message, **fields})

    # -- our own frames and the state ------------------------------------------------------

    def note_sent(self, frame: bytes) -> None:
        """Remember that we sent ``frame``: its echo, and replays of it, count as ``own``."""
        epoch, seq = _EPOCH_SEQ.unpack_from(frame, 4)
        self.note_own(epoch, seq)

    def own_epochs(self) -> dict[int, int]:
        """Our epochs, each with the highest seq we sent in it."""
        return dict(self._own_epochs)

    def note_own(self, epoch: int, seq: int) -> None:
        """Frames of ours up to ``seq`` in ``epoch`` (sent by another decoder's owner: a
        run of this robot's service) count as ``own``, not as a duplicate id."""
        if seq > self._own_epochs.get(epoch, -1):
            self._own_epochs[epoch] = seq
            if len(self._own_epochs) > 4:  # a new epoch only after 2**32 frames
                del self._own_epochs[next(iter(self._own_epochs))]

    def last_seen(self, sender: int) -> tuple[int, int] | None:
        """``(epoch, seq)`` of the newest accepted frame of ``sender``, if any."""
        state = self.freshness.last(sender)
        return None if state is None else (state.epoch, state.seq)

    def forget(self, sender: int | None = None) -> None:
        """Drop the freshness state of ``sender`` (of all if ``None``)."""
        self.freshness.forget(sender)


_EPOCH_SEQ = struct.Struct("<II")


def new_epoch(avoid: int | None = None) -> int:
    """A random epoch (u32) for a new incarnation of a sender, different from ``avoid``."""
    while True:
        epoch = secrets.randbits(32)
        if epoch != avoid:
            return epoch


class StateSender:
    """Builds successive STATE frames of one robot: holds its id, epoch and seq counter.

    ``epoch`` defaults to a random u32 drawn now (:func:`new_epoch`): it names
    this incarnation of the sender, so that receivers tell a restart from a replay
    and two robots that share an id from one.  ``seq`` of the first frame is 1.
    When ``seq`` would overflow u32 a new epoch is drawn and ``seq`` restarts.
    ``wall_ns`` is the clock of the frames' timestamps.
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
        self._proto = _shared("mac", bytes(key), _mac)  # (only ever copied)
        self.sender = _check_int("sender", sender, 0, U16_MAX)
        self._wall_ns = wall_ns
        if epoch is None:
            epoch = new_epoch()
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
            self._epoch = new_epoch(avoid=self._epoch)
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
        """Frame the next state; raise :class:`CodecError` on a bad value (seq still advances).

        A robot's every tick: plain floats and an int in range are packed at once, with
        the checks of :func:`_body` in a few comparisons; anything else goes through
        :meth:`message` and :func:`_body`, which name the field at fault."""
        t_ns = self._wall_ns() if t_wall_ns is None else t_wall_ns
        if (
            type(heading) is float
            and type(x) is float
            and type(y) is float
            and type(t_ns) is int
            and -POSITION_LIMIT <= x <= POSITION_LIMIT  # (False for NaN)
            and -POSITION_LIMIT <= y <= POSITION_LIMIT
            and math.isfinite(heading)
            and 0 <= t_ns <= I64_MAX
            and self._seq < U32_MAX
        ):
            self._seq = seq = self._seq + 1
            # (a wrapped heading is within ±pi, as _body checks)
            body = _BODY.pack(
                VERSION, _STATE, self.sender, self._epoch, seq, t_ns,
                math.remainder(heading, math.tau), x, y,
            )  # fmt: skip
        else:
            body = _body(self.message(heading, x, y, t_ns))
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
    "NOTES",
    "POSITION_LIMIT",
    "PROBE_INTERVAL",
    "REASONS",
    "VERSION",
    "Decoder",
    "Encoder",
    "MsgType",
    "StateMessage",
    "StateSender",
    "encode",
    "new_epoch",
    "parse",
    "sender_of",
]


# -- COMMAND frames: the lab tells the swarm to start or stop a run ----------------------------
#
# Kept apart from the STATE code above on purpose (it only reuses the key and tag helpers).
# One COMMAND frame is 128 bytes, little-endian, no padding::
#
#     offset size type  field      meaning
#     0      1    u8    version    format version (VERSION, as for STATE)
#     1      1    u8    type       2 = COMMAND
#     2      2    u16   sender     issuer id (the lab laptop; not a robot id)
#     4      4    u32   seq        issuer's counter (for logs)
#     8      8    i64   t_wall_ns  issuer wall clock at send, ns; distinct per issuer
#     16     1    u8    op         1 = START, 2 = STOP, 3 = OPERATOR (layout below)
#     17     1    u8    k          START: ring degree for this run, 0 = as configured
#     18     2    u16   target     robot id, 0xFFFF = every robot
#     20     8    i64   t_at_ns    START: wall time of the run's origin T (ns); STOP: 0
#     28     4    f32   duration   START: s, 0 = until a STOP (read back to 7 digits)
#     32     4    f32   frequency  START: leader frequency (Hz), NaN = as configured (7 digits)
#     36     20   bytes run_id     ASCII [A-Za-z0-9._-], NUL-padded (STOP: empty = any run)
#     56     64   bytes signature  Ed25519 of the lab key over COMMAND_CONTEXT + bytes 0..55
#     120    8    bytes tag        BLAKE2s(swarm key, digest_size=8) over bytes 0..119
#
# Two keys, two questions: the swarm tag says "from a member of this swarm" and costs one
# MAC, so a stranger's frames are dropped before any signature check; the signature says
# "from the lab", which no robot can say (a robot holds the lab key's public half only).
# Receivers drop (and count) a frame that is not authentic, is *stale* (issued more than
# ``max_age`` seconds away from the receiver's wall clock, which chrony keeps close to the
# lab's) or is a *replay* (see :class:`CommandReplay`).  The issuer repeats a command a few
# times (radio loss); each repeat is a new frame and the robot treats an identical
# (op, run_id, t_at_ns) as one command.
#
# An OPERATOR command (op 3: an order for the behaviour of the run in progress, such as
# ``goto x y``) has the same header, signature, tag and checks; bytes 17..55 say::
#
#     17     1    u8    nargs      number of arguments, 0..4
#     18     2    u16   target     robot id, 0xFFFF = every robot
#     20     4    u32   cmd_id     the lab's id of this command: its repeats share it
#     24     12   bytes name       ASCII [a-z][a-z0-9_]*, NUL-padded
#     36     20   4 ×   (u8 key, f32 value)  argument i: one letter a-z and a finite value,
#                                  |value| <= 1e5 (read back to 7 digits); unused: zeros

_CMD = struct.Struct("<BBHIqBBHqff20s")
CMD_BODY_SIZE = _CMD.size  # 56
SIGNATURE_SIZE = 64
CMD_SIGNED_SIZE = CMD_BODY_SIZE + SIGNATURE_SIZE  # 120
CMD_FRAME_SIZE = CMD_SIGNED_SIZE + TAG_SIZE  # 128
COMMAND_CONTEXT = b"marabunta command v1\0"
"""Prefix of what the lab signs: a lab-key signature over anything else is no command."""
ALL_ROBOTS = 0xFFFF
RUN_ID_MAX = 20
_RUN_ID_CHARS = frozenset("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789._-")
COMMAND_MAX_AGE = 10.0
"""Default staleness bound (s) between a command's issue time and its reception."""
DURATION_LIMIT = 7 * 86400.0
SEEN_MAX = 256
"""Accepted command stamps remembered per issuer (the lab sends 5 frames per command)."""
CMD_REASONS: tuple[str, ...] = (
    "truncated",
    "oversized",
    "version",
    "type",
    "tag",
    "value",
    "stale",
    "replay",
    "signature",
    "internal",
)
"""Rejection reasons, in check order: the signature, the costly check, comes last."""


class Signer(Protocol):
    """What signs commands (:class:`marabunta.comms.labkey.LabSigner`)."""

    def sign(self, data: bytes) -> bytes: ...


class Verifier(Protocol):
    """What checks them (:class:`marabunta.comms.labkey.LabVerifier`)."""

    def verify(self, signature: bytes, data: bytes) -> bool: ...


class CommandOp(enum.IntEnum):
    START = 1
    STOP = 2
    OPERATOR = 3


_OPCMD = struct.Struct("<BBHIqBBHI12s" + "Bf" * 4)
assert _OPCMD.size == CMD_BODY_SIZE
OPERATOR_NAME_MAX = 12
OPERATOR_ARGS_MAX = 4
_OP_NAME_CHARS = frozenset("abcdefghijklmnopqrstuvwxyz0123456789_")
_OP_KEY_CHARS = "abcdefghijklmnopqrstuvwxyz"


def check_operator(name: str, args: Any) -> tuple[str, tuple[tuple[str, float], ...]]:
    """``(name, args)`` of an OPERATOR command if the wire can carry them: a name of 1..12 of
    ``[a-z0-9_]`` starting with a letter, and at most 4 arguments, each a one-letter key
    ``a-z`` and a finite value within ±1e5; else :class:`CodecError`."""
    if not (
        isinstance(name, str)
        and 1 <= len(name) <= OPERATOR_NAME_MAX
        and set(name) <= _OP_NAME_CHARS
        and name[0] in _OP_KEY_CHARS
    ):
        raise CodecError(
            f"operator command name must be 1..{OPERATOR_NAME_MAX} of a-z 0-9 _ starting with a "
            f"letter, got {name!r}"
        )
    items = tuple(dict(args).items()) if not isinstance(args, tuple) else args
    if len(items) > OPERATOR_ARGS_MAX:
        raise CodecError(f"an operator command has at most {OPERATOR_ARGS_MAX} arguments")
    out: list[tuple[str, float]] = []
    for key, value in items:
        if not (isinstance(key, str) and len(key) == 1 and key in _OP_KEY_CHARS):
            raise CodecError(f"argument name must be one letter a-z, got {key!r}")
        if key in (k for k, _ in out):
            raise CodecError(f"argument {key!r} given twice")
        out.append((key, _check_float(key, value, POSITION_LIMIT)))
    return name, tuple(out)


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
    #: OPERATOR only: the order's name, its arguments and the lab's id of it
    name: str = ""
    args: tuple[tuple[str, float], ...] = ()
    cmd_id: int = 0

    @property
    def identity(self) -> tuple[int, str, int]:
        """What repeats of one command share: (op, run_id, t_at_ns)."""
        return (int(self.op), self.run_id, self.t_at_ns)

    def for_robot(self, robot_id: int) -> bool:
        return self.target in (ALL_ROBOTS, robot_id)

    def to_json(self) -> dict[str, Any]:
        """Plain data for logs (NaN frequency becomes ``None``)."""
        if self.op == CommandOp.OPERATOR:
            return {
                "op": "operator",
                "name": self.name,
                "args": dict(self.args),
                "cmd_id": self.cmd_id,
                "target": self.target,
                "sender": self.sender,
                "seq": self.seq,
                "t_issued": self.t_wall_ns * 1e-9,
            }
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


def _operator_body(cmd: Command) -> bytes:
    name, args = check_operator(cmd.name, cmd.args)
    packed: list[Any] = []
    for key, value in (*args, *[("", 0.0)] * (OPERATOR_ARGS_MAX - len(args))):
        packed += [ord(key) if key else 0, value]
    return _OPCMD.pack(
        VERSION,
        int(MsgType.COMMAND),
        _check_int("sender", cmd.sender, 0, U16_MAX),
        _check_int("seq", cmd.seq, 0, U32_MAX),
        _check_int("t_wall_ns", cmd.t_wall_ns, 0, I64_MAX),
        int(CommandOp.OPERATOR),
        len(args),
        _check_int("target", cmd.target, 0, U16_MAX),
        _check_int("cmd_id", cmd.cmd_id, 1, U32_MAX),
        name.encode("ascii"),
        *packed,
    )


def _check_operator(body: bytes) -> Command:
    """The OPERATOR command of an authenticated ``body``; ``value`` if a field is wrong."""
    fields = _OPCMD.unpack(body)
    sender, seq, t_wall_ns, _op, nargs, target, cmd_id, raw_name = fields[2:10]
    pairs = fields[10:]
    try:
        if not (t_wall_ns >= 0 and cmd_id > 0 and nargs <= OPERATOR_ARGS_MAX):
            raise CodecError("field out of range")
        name = raw_name.rstrip(b"\0").decode("ascii")
        used = [(chr(pairs[2 * i]), pairs[2 * i + 1]) for i in range(nargs)]
        if any(pairs[2 * i] or pairs[2 * i + 1] for i in range(nargs, OPERATOR_ARGS_MAX)):
            raise CodecError("unused argument slots are not zero")
        name, args = check_operator(name, tuple(used))
    except (CodecError, UnicodeDecodeError, ValueError) as err:
        raise DecodeError("value", f"bad operator command: {err}") from None
    # f32 on the wire: back to the 7 significant digits float32 holds, so 1.3 stays 1.3
    args = tuple((k, float(f"{v:.7g}")) for k, v in args)
    return Command(CommandOp.OPERATOR, target=target, sender=sender, seq=seq,
                   t_wall_ns=t_wall_ns, name=name, args=args, cmd_id=cmd_id)  # fmt: skip


def _command_body(cmd: Command) -> bytes:
    try:
        op = CommandOp(cmd.op)
    except ValueError:
        raise CodecError(f"unknown command op {cmd.op!r}") from None
    if op == CommandOp.OPERATOR:
        return _operator_body(cmd)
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


def _seal(body: bytes, signature: bytes, mac: Any) -> bytes:
    if len(signature) != SIGNATURE_SIZE:
        raise CodecError(f"a signature is {SIGNATURE_SIZE} bytes, got {len(signature)}")
    signed = body + bytes(signature)
    mac.update(signed)
    return signed + mac.digest()


def encode_command(cmd: Command, key: bytes, signer: Signer) -> bytes:
    """Frame ``cmd``: signed by ``signer`` (the lab key), tagged with the swarm ``key``."""
    _check_key(key)
    body = _command_body(cmd)
    return _seal(body, signer.sign(COMMAND_CONTEXT + body), _mac(key))


_COMMAND = int(MsgType.COMMAND)  # (an int: comparing with the enum member costs more)


def is_command_frame(data: bytes) -> bool:
    """Cheap routing test: does ``data`` claim to be a COMMAND frame (not yet verified)?"""
    return len(data) >= 2 and data[1] == _COMMAND


def _verifier(lab_key: bytes | Verifier) -> Verifier:
    key: Any = lab_key  # anything with a verify method is taken as the verifier
    if hasattr(key, "verify"):
        return key
    from marabunta.comms.labkey import LabVerifier

    return LabVerifier(bytes(key))


def parse_command(data: bytes, key: bytes, lab_key: bytes | Verifier) -> Command:
    """Check the length, version, type, tag, values and signature of one COMMAND frame
    (no freshness); ``lab_key`` is the lab's public key (32 bytes) or a verifier."""
    _check_key(key)
    cmd = _check_command(data, _mac(key))
    if not _signed(data, _verifier(lab_key)):
        raise DecodeError("signature", "not signed by the lab's key")
    return cmd


def _signed(data: bytes, verifier: Verifier) -> bool:
    body = bytes(data[:CMD_BODY_SIZE])
    return verifier.verify(bytes(data[CMD_BODY_SIZE:CMD_SIGNED_SIZE]), COMMAND_CONTEXT + body)


def _check_command(data: bytes, mac: Any) -> Command:
    """Everything but freshness and the signature (cheap checks; a bad frame costs a MAC)."""
    signed = _open(data, CMD_FRAME_SIZE, MsgType.COMMAND, CMD_SIGNED_SIZE, mac)
    if signed[16] == CommandOp.OPERATOR:
        return _check_operator(signed[:CMD_BODY_SIZE])
    fields = _CMD.unpack(signed[:CMD_BODY_SIZE])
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


class CommandReplay:
    """Which COMMAND frames were accepted, so that each one is obeyed once.

    A frame is a replay if its ``(issuer, t_wall_ns)`` was accepted before, if it is
    not newer than the newest stamp forgotten (only the newest :data:`SEEN_MAX`
    stamps per issuer are kept), or if it was issued before ``floor_ns()`` (for a
    service: its start, on the current wall clock, so that a recording made before a
    restart is refused even if the record of it was lost).  No order between frames
    is required, so a frame stamped in the future takes one place in the record and
    holds back no later command.  :meth:`to_json` / :meth:`from_json` let the record
    outlive the process (:mod:`marabunta.runtime.ledger`); ``on_accept`` is called
    after each change.
    """

    def __init__(
        self, floor_ns: Callable[[], int] | None = None, *, seen_max: int = SEEN_MAX
    ) -> None:
        self.floor_ns = floor_ns
        self.seen_max = seen_max
        self.seen: dict[int, list[int]] = {}  # issuer -> accepted stamps, ascending
        self.forgotten: dict[int, int] = {}  # issuer -> newest stamp dropped from ``seen``
        self.on_accept: Callable[[], None] | None = None

    def check(self, issuer: int, t_ns: int) -> str | None:
        """Why ``(issuer, t_ns)`` is a replay, or ``None``; changes nothing."""
        if self.floor_ns is not None and t_ns < (floor := self.floor_ns()):
            return f"issued {(floor - t_ns) / 1e9:.3f} s before this robot's service started"
        if t_ns <= self.forgotten.get(issuer, -1):
            return "older than the commands this robot remembers"
        stamps = self.seen.get(issuer)
        if stamps:
            i = bisect.bisect_left(stamps, t_ns)
            if i < len(stamps) and stamps[i] == t_ns:
                return "accepted before"
        return None

    def accept(self, issuer: int, t_ns: int) -> None:
        """Record an accepted frame (one that :meth:`check` passed)."""
        stamps = self.seen.setdefault(issuer, [])
        bisect.insort(stamps, t_ns)
        if len(stamps) > self.seen_max:
            dropped = stamps[: len(stamps) - self.seen_max]
            del stamps[: len(dropped)]
            self.forgotten[issuer] = max(self.forgotten.get(issuer, -1), dropped[-1])
        if self.on_accept is not None:
            self.on_accept()

    def to_json(self) -> dict[str, Any]:
        issuers = set(self.seen) | set(self.forgotten)
        return {
            str(i): {"seen": list(self.seen.get(i, [])), "forgotten": self.forgotten.get(i, -1)}
            for i in sorted(issuers)
        }

    def load_json(self, data: Any) -> None:
        """Replace the record by ``data`` (from :meth:`to_json`); :class:`ValueError` if it
        is not such a record (then nothing is changed)."""
        if not isinstance(data, dict):
            raise ValueError("issuers: not a mapping")
        seen: dict[int, list[int]] = {}
        forgotten: dict[int, int] = {}
        for name, entry in data.items():
            if not (isinstance(name, str) and name.isdigit() and int(name) <= U16_MAX):
                raise ValueError(f"issuers: {name!r} is not an issuer id")
            if not isinstance(entry, dict) or set(entry) != {"seen", "forgotten"}:
                raise ValueError(f"issuers.{name}: not a record")
            stamps, old = entry["seen"], entry["forgotten"]
            if not isinstance(stamps, list) or len(stamps) > self.seen_max:
                raise ValueError(f"issuers.{name}.seen: not a list of at most {self.seen_max}")
            for v in (*stamps, old):
                if isinstance(v, bool) or not isinstance(v, int) or not -1 <= v <= I64_MAX:
                    raise ValueError(f"issuers.{name}: {v!r} is not a stamp")
            seen[int(name)] = sorted(stamps)
            forgotten[int(name)] = old
        self.seen, self.forgotten = seen, forgotten


class CommandDecoder:
    """Receive-side checks of COMMAND frames; :meth:`decode` never raises.

    Rejects, in order (:data:`CMD_REASONS`): length, version, type, ``tag`` (the swarm
    key), values, ``stale`` (issued more than ``max_age`` s from our wall clock
    ``wall()``), ``replay`` (:class:`CommandReplay`), ``signature`` (not signed by the
    lab key ``lab_key``: its 32 public bytes, or a verifier).  A frame changes the
    replay record only once its signature checked out, so no robot can make a frame
    that holds back the lab's.  Drops are logged at most once per reason and issuer per
    ``warn_interval`` s (``stale`` and ``signature`` as warnings: a wrong clock or a
    wrong lab key), with the number held back; every drop is counted in :attr:`stats`.
    """

    def __init__(
        self,
        key: bytes,
        lab_key: bytes | Verifier,
        *,
        max_age: float = COMMAND_MAX_AGE,
        wall: Callable[[], float] = time.time,
        replay: CommandReplay | None = None,
        warn_interval: float = WARN_INTERVAL,
    ) -> None:
        _check_key(key)
        self._proto = _mac(key)
        self._verifier = _verifier(lab_key)
        self.max_age = float(max_age)
        self._wall = wall
        self.replay = replay if replay is not None else CommandReplay()
        self.stats: dict[str, int] = {"accepted": 0, **dict.fromkeys(CMD_REASONS, 0)}
        self._warn = WarnLimiter(warn_interval)

    def decode(self, data: bytes, now: float | None = None) -> Command | None:
        """The command, or ``None`` (reason counted in :attr:`stats`)."""
        sender: int | None = None
        try:
            cmd = _check_command(data, self._proto.copy())
            sender = cmd.sender
            now = self._wall() if now is None else now
            age = now - cmd.t_wall_ns * 1e-9
            if not abs(age) <= self.max_age:
                side = "old" if age > 0 else "ahead of our clock"
                raise DecodeError(
                    "stale",
                    f"issued {abs(age):.3f} s {side} (limit {self.max_age:g} s): is this robot's "
                    f"clock synchronised?",
                )
            why = self.replay.check(cmd.sender, cmd.t_wall_ns)
            if why is not None:
                raise DecodeError("replay", why)
            if not _signed(data, self._verifier):
                raise DecodeError(
                    "signature",
                    "not signed by the lab key of swarm.lab_public_key (a wrong lab key, or a "
                    "forgery by a holder of the swarm key)",
                )
            self.replay.accept(cmd.sender, cmd.t_wall_ns)
        except DecodeError as err:
            self.stats[err.reason] = self.stats.get(err.reason, 0) + 1
            self._log_drop(err, sender, now)
            return None
        except Exception:
            self.stats["internal"] += 1
            log.debug("command dropped (internal error)", exc_info=True)
            return None
        self.stats["accepted"] += 1
        return cmd

    def _log_drop(self, err: DecodeError, sender: int | None, now: float | None) -> None:
        held = self._warn.allow((err.reason, sender), self._wall() if now is None else now)
        if held is None:
            return
        level = logging.WARNING if err.reason in ("stale", "signature") else logging.INFO
        who = "" if sender is None else f" from issuer {sender}"
        log.log(
            level,
            "command%s dropped (%s): %s%s",
            who,
            err.reason,
            err,
            held_note(held, self._warn.interval),
        )


class CommandSender:
    """Builds successive COMMAND frames of one issuer with strictly increasing ``t_wall_ns``,
    signed by ``signer`` (the lab key) and tagged with the swarm ``key``."""

    def __init__(
        self,
        key: bytes,
        sender: int,
        signer: Signer,
        *,
        wall_ns: Callable[[], int] = time.time_ns,
    ) -> None:
        _check_key(key)
        self._proto = _mac(key)
        self._signer = signer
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
        body = _command_body(stamped)
        return _seal(body, self._signer.sign(COMMAND_CONTEXT + body), self._proto.copy())


__all__ += [
    "ALL_ROBOTS",
    "CMD_FRAME_SIZE",
    "CMD_REASONS",
    "COMMAND_CONTEXT",
    "Command",
    "CommandDecoder",
    "CommandOp",
    "CommandReplay",
    "CommandSender",
    "check_operator",
    "check_run_id",
    "encode_command",
    "is_command_frame",
    "parse_command",
]

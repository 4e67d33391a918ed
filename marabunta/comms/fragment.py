"""Fragments: a frame larger than one radio payload, cut into pieces and put back together.

Why: an XBee broadcast carries at most ``NP`` bytes (73 on DigiMesh, 100 on
802.15.4); a signed COMMAND frame is 128.  A frame that fits one payload (every
STATE frame) is sent as it is, with no header; a larger one is cut into
fragments of at most ``NP`` bytes, each with a 5-byte header::

    offset size type  field   meaning
    0      1    u8    magic   0xF1: a fragment (format 1); no marabunta frame starts so
    1      2    u16   msg_id  per sender, +1 for each fragmented frame (little-endian)
    3      1    u8    index   0 .. count-1
    4      1    u8    count   2 .. MAX_FRAGMENTS
    5      ...  bytes chunk   at least 1 byte

:func:`split` and :func:`parse` are pure functions over bytes.
:class:`Reassembler` puts fragments back together per source address: in
order, bounded (a few messages per source, a few hundred sources, a timeout),
and never raising; whatever cannot be used is counted and dropped.  It checks no
authenticity: the whole frame's tag does (``codec``).  See ``docs/xbee.md``.
"""

from __future__ import annotations

import collections
import dataclasses
import math
import struct
from collections.abc import Hashable

MAGIC = 0xF1
"""First byte of every fragment (0xF0 | format 1); frames start with the codec's version 2."""
_HEADER = struct.Struct("<BHBB")
HEADER_SIZE = _HEADER.size  # 5
MAX_FRAGMENTS = 8
"""Most fragments of one frame (a 73-byte payload then carries frames up to 544 bytes)."""
TIMEOUT = 2.0
"""s a message may take from its first fragment to its last before it is given up."""
PENDING_PER_SOURCE = 4
"""Messages of one source being reassembled at once; a fifth gives up the oldest."""
MAX_SOURCES = 256
"""Sources with state at once; one more gives up the source heard from longest ago."""
CLOSED_PER_SOURCE = 16
"""Recently finished message ids remembered per source (to tell late duplicates)."""

STATS: tuple[str, ...] = (
    "frag_received",
    "frag_reassembled",
    "frag_malformed",
    "frag_duplicate",
    "frag_out_of_order",
    "frag_incomplete",
)
"""Counters of :class:`Reassembler`.  Every fragment fed is ``frag_received``, and then
either ``frag_malformed`` (impossible header), ``frag_duplicate`` (repeats one already
taken), ``frag_out_of_order`` (not the next one of its message, or of a message given
up), or taken.  ``frag_reassembled`` counts whole frames delivered, ``frag_incomplete``
messages given up with fragments missing (a gap, the timeout, or no room)."""


@dataclasses.dataclass(frozen=True, slots=True)
class Fragment:
    """One parsed fragment."""

    msg_id: int
    index: int
    count: int
    chunk: bytes


def is_fragment(payload: bytes) -> bool:
    """Does ``payload`` claim to be a fragment (cheap test of the first byte)?"""
    return len(payload) > 0 and payload[0] == MAGIC


def capacity(max_payload: int) -> int:
    """Largest frame :func:`split` can carry in payloads of ``max_payload`` bytes."""
    if max_payload <= HEADER_SIZE:
        return max(0, max_payload)
    return max(max_payload, MAX_FRAGMENTS * (max_payload - HEADER_SIZE))


def split(frame: bytes, max_payload: int, msg_id: int) -> list[bytes]:
    """The radio payloads that carry ``frame``: ``[frame]`` if it fits ``max_payload``,
    else fragments of at most ``max_payload`` bytes, all full but the last.

    :class:`ValueError` if the frame is empty or more than :func:`capacity` bytes.
    """
    frame = bytes(frame)
    if not frame:
        raise ValueError("an empty frame is not sent")
    if len(frame) <= max_payload:
        return [frame]
    if len(frame) > capacity(max_payload):
        raise ValueError(
            f"{len(frame)} bytes exceed the {capacity(max_payload)} that {MAX_FRAGMENTS} "
            f"fragments of {max_payload} bytes carry"
        )
    chunk = max_payload - HEADER_SIZE
    count = -(-len(frame) // chunk)
    msg_id &= 0xFFFF
    return [
        _HEADER.pack(MAGIC, msg_id, i, count) + frame[i * chunk : (i + 1) * chunk]
        for i in range(count)
    ]


def parse(payload: bytes) -> Fragment | None:
    """The fragment in ``payload``, or ``None`` if its header is impossible."""
    if len(payload) <= HEADER_SIZE:
        return None
    magic, msg_id, index, count = _HEADER.unpack_from(payload)
    if magic != MAGIC or not 2 <= count <= MAX_FRAGMENTS or index >= count:
        return None
    return Fragment(msg_id, index, count, bytes(payload[HEADER_SIZE:]))


@dataclasses.dataclass(slots=True)
class _Partial:
    count: int
    started: float
    chunks: list[bytes]


@dataclasses.dataclass(slots=True)
class _Source:
    partial: collections.OrderedDict[int, _Partial]
    closed: collections.OrderedDict[int, tuple[bool, float]]  # id -> (completed?, when)
    heard: float


class Reassembler:
    """Whole frames from the fragments of many sources; :meth:`feed` never raises.

    Fragments of one message must come in order (a sender writes them back to back
    on one serial line, and the bus hands them over in serial-line order): a
    fragment that is not the next one gives its message up.  ``stats`` holds
    :data:`STATS`; ``now`` is any monotonic clock in s (the caller's).
    """

    def __init__(self, timeout: float = TIMEOUT, stats: dict[str, int] | None = None) -> None:
        self.timeout = float(timeout)
        self.stats = stats if stats is not None else {}
        for name in STATS:
            self.stats.setdefault(name, 0)
        self._sources: collections.OrderedDict[Hashable, _Source] = collections.OrderedDict()
        self._next_sweep = -math.inf

    def feed(self, source: Hashable, payload: bytes, now: float) -> bytes | None:
        """Take one fragment from ``source``; the whole frame if this one completes it."""
        stats = self.stats
        stats["frag_received"] += 1
        try:
            frag = parse(payload)
            if frag is None:
                stats["frag_malformed"] += 1
                return None
            if now >= self._next_sweep:  # other sources' old messages, now and then
                self.expire(now)
            return self._take(self._source(source, now), frag, now)
        except Exception:  # a bug must cost one fragment, never the receive loop
            stats["frag_malformed"] += 1
            return None

    def _source(self, source: Hashable, now: float) -> _Source:
        src = self._sources.get(source)
        if src is None:
            if len(self._sources) >= MAX_SOURCES:
                _, old = self._sources.popitem(last=False)
                self.stats["frag_incomplete"] += len(old.partial)
            src = _Source(collections.OrderedDict(), collections.OrderedDict(), now)
            self._sources[source] = src
        else:
            self._sources.move_to_end(source)
        src.heard = now
        return src

    def _take(self, src: _Source, frag: Fragment, now: float) -> bytes | None:
        stats = self.stats
        horizon = now - self.timeout
        part = src.partial.get(frag.msg_id)
        if part is not None and part.started < horizon:  # too late for its message
            del src.partial[frag.msg_id]
            stats["frag_incomplete"] += 1
            self._close(src, frag.msg_id, False, now)
            part = None
        if part is None:
            closed = src.closed.get(frag.msg_id)
            if closed is not None and closed[1] < horizon:  # long ago: a new message
                del src.closed[frag.msg_id]
                closed = None
            if closed is not None:
                stats["frag_duplicate" if closed[0] else "frag_out_of_order"] += 1
                return None
            if frag.index != 0:  # its first fragment was lost (or comes later)
                stats["frag_out_of_order"] += 1
                stats["frag_incomplete"] += 1
                self._close(src, frag.msg_id, False, now)
                return None
            if len(src.partial) >= PENDING_PER_SOURCE:
                old_id, _ = src.partial.popitem(last=False)
                stats["frag_incomplete"] += 1
                self._close(src, old_id, False, now)
            src.partial[frag.msg_id] = _Partial(frag.count, now, [frag.chunk])
            return None
        if frag.count != part.count:
            stats["frag_malformed"] += 1
            return None
        have = len(part.chunks)
        if frag.index < have:
            stats["frag_duplicate"] += 1
            return None
        if frag.index > have:  # a gap: a fragment between was lost
            stats["frag_out_of_order"] += 1
            stats["frag_incomplete"] += 1
            del src.partial[frag.msg_id]
            self._close(src, frag.msg_id, False, now)
            return None
        part.chunks.append(frag.chunk)
        if len(part.chunks) < part.count:
            return None
        del src.partial[frag.msg_id]
        self._close(src, frag.msg_id, True, now)
        stats["frag_reassembled"] += 1
        return b"".join(part.chunks)

    def _close(self, src: _Source, msg_id: int, completed: bool, now: float) -> None:
        src.closed[msg_id] = (completed, now)
        src.closed.move_to_end(msg_id)
        while len(src.closed) > CLOSED_PER_SOURCE:
            src.closed.popitem(last=False)

    def expire(self, now: float) -> None:
        """Give up messages older than the timeout; forget sources long silent."""
        horizon = now - self.timeout
        self._next_sweep = now + self.timeout / 4
        for key in list(self._sources):
            src = self._sources[key]
            for msg_id in [i for i, p in src.partial.items() if p.started < horizon]:
                del src.partial[msg_id]
                self.stats["frag_incomplete"] += 1
                self._close(src, msg_id, False, now)
            for msg_id in [i for i, (_, t) in src.closed.items() if t < horizon]:
                del src.closed[msg_id]
            if not src.partial and not src.closed and src.heard < horizon:
                del self._sources[key]

    def held(self) -> int:
        """Messages being reassembled now (for tests and status)."""
        return sum(len(s.partial) for s in self._sources.values())

    def sources(self) -> int:
        """Sources with state now."""
        return len(self._sources)


__all__ = [
    "HEADER_SIZE",
    "MAGIC",
    "MAX_FRAGMENTS",
    "STATS",
    "TIMEOUT",
    "Fragment",
    "Reassembler",
    "capacity",
    "is_fragment",
    "parse",
    "split",
]

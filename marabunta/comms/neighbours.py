"""Latest state heard from each neighbour, with the local time it arrived.

Why: the consensus update averages the headings of neighbours heard *recently*;
a robot that went silent (out of range, crashed) must stop counting after
``ttl`` seconds.  Ages use the receiver's monotonic clock, never the sender's
wall clock, so they are immune to clock offsets between robots.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from collections.abc import Callable

from marabunta import defaults
from marabunta.comms.codec import StateMessage
from marabunta.geometry import Pose


@dataclasses.dataclass(frozen=True, slots=True)
class Entry:
    """A neighbour's newest state and the local monotonic time it was received."""

    state: StateMessage
    t_rx: float

    def age(self, now: float) -> float:
        """Seconds since reception at local time ``now``."""
        return now - self.t_rx


class NeighbourTable:
    """Newest :class:`Entry` per sender; thread-safe (a receive thread may update it)."""

    def __init__(
        self, ttl: float = defaults.TTL, clock: Callable[[], float] = time.monotonic
    ) -> None:
        if not (isinstance(ttl, (int, float)) and math.isfinite(ttl) and ttl > 0):
            raise ValueError(f"ttl must be a positive number of seconds, got {ttl!r}")
        self.ttl = float(ttl)
        self._clock = clock
        self._entries: dict[int, Entry] = {}
        self._lock = threading.Lock()

    def update(self, msg: StateMessage, t_rx: float | None = None) -> bool:
        """Store ``msg`` received at ``t_rx`` (default: now); False if it is not newer.

        "Newer" is a later sender timestamp than the stored entry's (the decoder's
        order, see ``freshness``), so a frame delivered out of order never
        overwrites a fresher one, and a restarted sender is taken whatever its epoch.
        """
        if t_rx is None:
            t_rx = self._clock()
        with self._lock:
            old = self._entries.get(msg.sender)
            if old is not None and msg.freshness <= old.state.freshness:
                return False
            self._entries[msg.sender] = Entry(msg, t_rx)
            return True

    def receive(self, msg: StateMessage, t_rx: float) -> bool:
        """:meth:`update` with ``msg`` received at ``t_rx``; True if its sender was not in
        the table before (it joined), under one lock for the receive path."""
        with self._lock:
            entries = self._entries
            old = entries.get(msg.sender)
            if old is None:
                entries[msg.sender] = Entry(msg, t_rx)
                return True
            if msg.freshness > old.state.freshness:
                entries[msg.sender] = Entry(msg, t_rx)
            return False

    def fresh(self, now: float | None = None) -> dict[int, Entry]:
        """Entries whose age is at most ``ttl`` at ``now`` (default: the clock)."""
        if now is None:
            now = self._clock()
        with self._lock:
            return {k: e for k, e in self._entries.items() if now - e.t_rx <= self.ttl}

    def fresh_poses(self, now: float) -> dict[int, Pose]:
        """The fresh entries' states as poses, by sender (what a behaviour steers by)."""
        ttl = self.ttl
        with self._lock:
            return {
                k: Pose(e.state.x, e.state.y, e.state.heading)
                for k, e in self._entries.items()
                if now - e.t_rx <= ttl
            }

    def expire(self, now: float | None = None) -> list[int]:
        """Remove entries older than ``ttl`` and return their sender ids, sorted."""
        if now is None:
            now = self._clock()
        ttl = self.ttl
        with self._lock:
            entries = self._entries
            stale = [k for k, e in entries.items() if now - e.t_rx > ttl]
            if stale:
                stale.sort()
                for k in stale:
                    del entries[k]
        return stale

    def get(self, sender: int) -> Entry | None:
        """The stored entry of ``sender`` (fresh or not), if any."""
        with self._lock:
            return self._entries.get(sender)

    def __contains__(self, sender: object) -> bool:
        with self._lock:
            return sender in self._entries

    def __len__(self) -> int:
        with self._lock:
            return len(self._entries)

    def __repr__(self) -> str:
        return f"<NeighbourTable ttl={self.ttl} entries={len(self)}>"


__all__ = ["Entry", "NeighbourTable"]

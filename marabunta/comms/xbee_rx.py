"""The xbee bus's receive queue: payloads in serial-line order, fragments made whole.

Why a queue of its own: digi-xbee hands each received payload to a callback on
one of its 50 worker threads, so on a busy machine a frame's callback can run
after the next frame's (and the decoder would then reject the older one as a
replay).  The bus's serial framer therefore tells :meth:`ReceiveQueue.seen` the
order in which data frames came off the line, and :meth:`ReceiveQueue.arrived`
(the callback) is released to ``recv`` in that order; a frame whose callback
never comes is given up after ``hold`` seconds (``rx_unclaimed``).  Released
payloads that are fragments go to a :class:`~marabunta.comms.fragment.Reassembler`
first, so ``recv`` only ever sees whole frames.
"""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Callable

from marabunta.comms import fragment


class ReceiveQueue:
    """Received frames for ``recv``; thread-safe (one condition guards everything).

    ``stats`` gets ``rx_overflow`` (the oldest ready frame dropped when ``capacity`` are
    waiting), ``rx_unclaimed`` and the fragment counters (:data:`fragment.STATS`).
    """

    def __init__(self, capacity: int, stats: dict[str, int], hold: float) -> None:
        self.capacity = capacity
        self.hold = hold
        self.stats = stats
        self.cond = threading.Condition()
        self._rx: collections.deque[tuple[bytes, float]] = collections.deque()
        self._expected: collections.deque[tuple[float, bytes, bytes]] = collections.deque()
        self._arrived: dict[bytes, collections.deque[float]] = {}
        self._reassembler = fragment.Reassembler(stats=stats)

    def seen(self, payload: bytes, source: bytes = b"") -> None:
        """The serial framer read a data frame from radio address ``source``: its place."""
        with self.cond:
            if len(self._expected) >= self.capacity:
                self._expected.popleft()
            self._expected.append((time.monotonic(), source, payload))

    def arrived(self, data: bytes, stamp: float, source: Callable[[], bytes]) -> None:
        """The library's callback delivered ``data`` (arrival wall time ``stamp``);
        ``source()`` is its sender's address, asked only if the framer did not see it."""
        with self.cond:
            if any(p == data for _, _, p in self._expected):
                self._arrived.setdefault(data, collections.deque()).append(stamp)
            else:  # came by a path the framer does not order (or given up on): as it is
                self._ready(data, stamp, source())
            self.release()
            self.cond.notify()

    def _ready(self, data: bytes, stamp: float, source: bytes) -> None:
        """Queue one payload; a fragment goes to the reassembler instead, and the frame it
        completes (if any) is queued, stamped with its last fragment's arrival."""
        if fragment.is_fragment(data):
            whole = self._reassembler.feed(source, data, time.monotonic())
            if whole is None:
                return
            data = whole
        if len(self._rx) >= self.capacity:
            self._rx.popleft()
            self.stats["rx_overflow"] += 1
        self._rx.append((data, stamp))

    def release(self) -> None:
        """Move payloads whose callbacks came to the ready queue, in serial-line order
        (the caller holds :attr:`cond`)."""
        expected, arrived = self._expected, self._arrived
        now = time.monotonic()
        while expected:
            seen, source, payload = expected[0]
            stamps = arrived.get(payload)
            if stamps:
                stamp = stamps.popleft()
                if not stamps:
                    del arrived[payload]
                self._ready(payload, stamp, source)
            elif now - seen > self.hold:  # the library dropped it: stop waiting
                self.stats["rx_unclaimed"] += 1
            else:
                break
            expected.popleft()

    def get(
        self, timeout: float | None, check: Callable[[], None]
    ) -> tuple[bytes, float | None] | None:
        """The next frame, waiting up to ``timeout`` s (``None``: for ever); ``check()``
        raises if the bus closed meanwhile."""
        deadline = None if timeout is None else time.monotonic() + max(0.0, timeout)
        with self.cond:
            while True:
                check()
                if self._expected:
                    self.release()
                if self._rx:
                    return self._rx.popleft()
                if deadline is None:
                    self.cond.wait(self.hold if self._expected else None)
                    continue
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return None
                self.cond.wait(min(remaining, self.hold) if self._expected else remaining)

    def pending(self) -> int:
        """Frames ready now."""
        with self.cond:
            self.release()
            return len(self._rx)

    def clear(self) -> None:
        """Drop everything ready and wake every waiter (the bus closed)."""
        with self.cond:
            self._rx.clear()
            self.cond.notify_all()


__all__ = ["ReceiveQueue"]

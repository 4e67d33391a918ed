"""In-process bus: robots in one Python process talk over named channels.

Why: the mock swarm and the tests need a medium with no sockets, controllable
loss and deterministic behaviour.  Every bus on a channel receives every frame
sent by every *other* bus on that channel (never its own).  Each receiving bus
drops frames at its own ``drop_rate`` with its own seeded generator (seeded by
``seed`` and the robot id, so a run is repeatable) and keeps at most
``max_queue`` frames: when full, the *oldest* is discarded (a controller wants
the newest state) and counted in ``stats["overflow"]``.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import math
import random
import threading
import time

from marabunta.comms.base import Bus, RxQueue
from marabunta.schema import Invalid

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class VirtualOptions:
    """Options of the ``virtual`` backend."""

    channel: str = "default"
    drop_rate: float = 0.0
    seed: int = 0
    max_queue: int = 10000

    def check(self) -> None:
        if not self.channel:
            raise Invalid("channel", "must be a non-empty string")
        if not (math.isfinite(self.drop_rate) and 0.0 <= self.drop_rate <= 1.0):
            raise Invalid("drop_rate", f"must be in [0, 1], got {self.drop_rate!r}")
        if not 1 <= self.max_queue <= 1_000_000:
            raise Invalid("max_queue", f"must be from 1 to 1000000, got {self.max_queue!r}")
        if not 0 <= self.seed <= 2**63 - 1:
            raise Invalid("seed", f"must be from 0 to 2**63-1, got {self.seed!r}")


_channels: dict[str, list[VirtualBus]] = {}
_channels_lock = threading.Lock()


def channel_size(channel: str) -> int:
    """Number of open buses on ``channel``."""
    with _channels_lock:
        return len(_channels.get(channel, ()))


class VirtualBus(Bus):
    """Bus over an in-process channel; thread-safe."""

    Options = VirtualOptions
    options: VirtualOptions

    def __init__(self, robot_id: int, options: VirtualOptions | None = None) -> None:
        super().__init__(robot_id, options)
        self.stats.update(dropped=0, overflow=0)
        self._queue: collections.deque[bytes] = collections.deque()
        self._cond = threading.Condition()
        self._rng = random.Random(f"{self.options.seed}:{robot_id}")
        with _channels_lock:
            _channels.setdefault(self.options.channel, []).append(self)

    def _send(self, data: bytes) -> None:
        """Deliver ``data`` to every other open bus on the channel."""
        frame = bytes(data)
        with _channels_lock:
            peers = [b for b in _channels.get(self.options.channel, ()) if b is not self]
        for peer in peers:
            peer._deliver(frame)

    def _deliver(self, frame: bytes) -> None:
        with self._cond:
            if self._closed:
                return
            if self.options.drop_rate and self._rng.random() < self.options.drop_rate:
                self.stats["dropped"] += 1
                return
            if len(self._queue) >= self.options.max_queue:
                self._queue.popleft()
                self.stats["overflow"] += 1
            self._queue.append(frame)
            self._cond.notify()

    def _recv(self, timeout: float | None) -> tuple[bytes, float | None] | None:
        """Next queued frame; wait up to ``timeout`` seconds (``None`` = forever)."""
        deadline = None if timeout is None else time.monotonic() + max(0.0, timeout)
        with self._cond:
            while True:
                self._require_open()
                if self._queue:
                    return self._queue.popleft(), None
                if deadline is None:
                    self._cond.wait()
                    continue
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return None
                self._cond.wait(remaining)

    def _recv_nowait(self) -> bytes | None:
        with self._cond:
            self._require_open()
            return self._queue.popleft() if self._queue else None

    def rx_queue(self) -> RxQueue:
        """Queue fill (frames / ``max_queue``) and overflow drops (not ``drop_rate`` losses)."""
        with self._cond:
            return RxQueue(len(self._queue) / self.options.max_queue, self.stats["overflow"])

    def pending(self) -> int:
        """Frames waiting in this bus's queue."""
        with self._cond:
            return len(self._queue)

    def _close(self) -> None:
        with _channels_lock:
            members = _channels.get(self.options.channel, [])
            if self in members:
                members.remove(self)
            if not members:
                _channels.pop(self.options.channel, None)
        with self._cond:
            self._queue.clear()
            self._cond.notify_all()


__all__ = ["VirtualBus", "VirtualOptions", "channel_size"]

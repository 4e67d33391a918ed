"""The watcher's ear: a passive bus and the swarm's own decoder, feeding :class:`SwarmState`.

It opens the swarm's bus as the robots do (:func:`marabunta.comms.open_bus`, the
same backend and settings) under an id that no robot has, never sends on it, and
checks every frame with :class:`marabunta.comms.codec.Decoder` and the swarm's key
(or a run's key, :func:`marabunta.comms.keys.run_key`): what the page shows is only
what a key holder sent.  With per-sender multicast groups it joins every robot's
group.  Frames are read in batches (the first one waited for, the rest drained
without waiting) and stored by :meth:`SwarmState.ingest` in one vectorised step per
batch; nothing the page does ever waits on this thread.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Iterable, Mapping
from typing import Any

from marabunta.comms import open_bus
from marabunta.comms.base import MAX_ROBOT_ID, Bus
from marabunta.comms.codec import Decoder
from marabunta.errors import CommsError
from marabunta.lab.watch.state import SwarmState
from marabunta.runtime.clock import Clock

log = logging.getLogger(__name__)

BATCH = 1024
"""Most frames read before they are handed to the state at once."""


def listener_id(robots: int) -> int:
    """The id the watcher's bus opens under: one past the swarm's ids, never a robot's."""
    return min(robots, MAX_ROBOT_ID)


def open_passive_bus(backend: str, settings: Mapping[str, Any], robots: int) -> Bus:
    """The swarm's bus, opened to listen: per-sender groups joined for every robot."""
    bus = open_bus(backend, listener_id(robots), dict(settings))
    try:
        bus.subscribe(range(robots))
    except BaseException:
        bus.close()
        raise
    return bus


class Listener:
    """Decode what ``bus`` hears into ``state`` on a thread of its own (:meth:`start`)."""

    def __init__(
        self,
        bus: Bus,
        key: bytes,
        state: SwarmState,
        *,
        robots: int,
        clock: Clock,
    ) -> None:
        self.bus = bus
        self.state = state
        self.clock = clock
        self.decoder = Decoder(key, range(robots), wall_ns=lambda: int(clock.wall() * 1e9))
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.error: BaseException | None = None

    def process(self, frames: Iterable[bytes], stamp: float | None = None) -> int:
        """Decode ``frames`` and store the good ones.  ``stamp``: the kernel's arrival time
        (real wall clock) of the batch's first frame, the oldest: the decoder's freshness
        window is judged there on the swarm's clock, so a batch read late is not taken
        for clock skew (default: now).  One stamp a batch: one ioctl, not one per frame."""
        clock = self.clock
        if stamp is None:
            mono, wall = clock.monotonic(), clock.wall()
        else:
            mono, wall = clock.at_real_wall(stamp)
        now_ns = int(wall * 1e9)
        decode = self.decoder.decode
        good = [msg for msg in (decode(data, now_ns) for data in frames) if msg is not None]
        self.state.ingest(good, mono)
        return len(good)

    def _read_batch(self, wait: float) -> tuple[list[bytes], float | None]:
        bus = self.bus
        first = bus.recv_timed(wait)
        if first is None:
            return [], None
        batch = [first[0]]
        nowait = bus.recv_nowait
        while len(batch) < BATCH:
            data = nowait()
            if data is None:
                break
            batch.append(data)
        return batch, first[1]

    def run(self) -> None:
        """Listen until :meth:`stop`."""
        try:
            while not self._stop.is_set():
                batch, stamp = self._read_batch(0.2)
                if batch:
                    self.process(batch, stamp)
        except CommsError as err:
            if not self._stop.is_set():
                self.error = err
                log.error("watch: the bus failed: %s", err)
        except BaseException as err:  # pragma: no cover - a bug: say so rather than go quiet
            self.error = err
            log.exception("watch: the listener stopped")

    def start(self) -> Listener:
        self._thread = threading.Thread(target=self.run, name="watch-listener", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self.bus.close()
        if self._thread is not None:
            self._thread.join(5.0)

    def stats(self) -> dict[str, Any]:
        """The decoder's counters and the bus's (what was heard and what was dropped)."""
        queue = self.bus.rx_queue()  # (refreshes the kernel's drop counter in bus.stats)
        out: dict[str, Any] = {"decoder": dict(self.decoder.stats), "bus": dict(self.bus.stats)}
        out["bus"]["queue_fill"] = None if queue is None else queue.fill
        return out


__all__ = ["BATCH", "Listener", "listener_id", "open_passive_bus"]

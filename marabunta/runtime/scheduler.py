"""One fixed-rate scheduler for one robot or many: a heap of every robot's next deadline.

``marabunta run`` drives its single robot with it; the mock swarm's workers drive
hundreds of robots per OS process with the very same code.  Each robot keeps its
own deadlines ``t0 + phase + n·ΔT`` (:meth:`RobotRuntime.due` drains its bus, does
the deadline arithmetic and the tick, so lateness and overruns keep their
per-robot meaning); the scheduler only decides *which* robot is due next and
sleeps until then: one wake-up per deadline, whatever the number of robots.

Why no ``select`` over the robots' sockets: frames carry their kernel arrival
time, so a robot that reads its k frames in one go at its deadline hears exactly
what it would have heard reading each frame on arrival, while reading frames as
they come costs the bus's bookkeeping and two ``epoll`` calls per frame instead of
per tick (measured: 20 % more CPU per robot-tick in a 200-robot worker, k = 2).  A
robot that must read between its deadlines (a flood filling its socket) asks for
it: :meth:`RobotRuntime.wake` gives the heap an earlier time, and the scheduler
then calls its ``read``.

Waiting goes through the clock (:meth:`Clock.sleep`), so tests on a
:class:`ManualClock` never sleep.
"""

from __future__ import annotations

import gc
import heapq
import logging
import os
import time
from collections.abc import Iterable
from typing import Any, Protocol

from marabunta.runtime.clock import Clock

log = logging.getLogger(__name__)

#: longest single wait (clock seconds): the loop looks at stop requests this often
MAX_SLEEP = 0.1
#: middle-generation collections between two full ones in the loop (CPython's default: 10)
FULL_COLLECTION_EVERY = 1000


class Schedulable(Protocol):
    """What the scheduler needs of a robot (:class:`~marabunta.runtime.robot.RobotRuntime`)."""

    @property
    def stopping(self) -> bool: ...
    @property
    def deadline(self) -> float: ...

    def begin(self, duration: float | None, start: float | None) -> float: ...
    def due(self) -> float | None: ...
    def wake(self) -> float: ...
    def read(self) -> None: ...
    def finish(self, process: dict[str, Any]) -> Any: ...
    def request_stop(self, reason: str = ...) -> None: ...


class Scheduler:
    """Drive robots sharing one clock, each on its own deadline grid, in one thread."""

    def __init__(self, clock: Clock, robots: Iterable[Schedulable] = ()) -> None:
        self.clock = clock
        self._robots: list[tuple[Schedulable, float | None, float | None]] = []
        for rt in robots:
            self.add(rt)

    def add(
        self, robot: Schedulable, duration: float | None = None, start: float | None = None
    ) -> None:
        """Schedule ``robot`` for ``duration`` clock seconds from ``start`` (see ``begin``)."""
        self._robots.append((robot, duration, start))

    def request_stop(self, reason: str = "stop requested") -> None:
        """Stop every robot at its next deadline (signal-handler safe)."""
        for rt, _d, _s in self._robots:
            rt.request_stop(reason)

    def run(self) -> list[Any]:
        """Run every robot until each one's duration or stop request; their summaries.

        The heap holds each robot's next wake-up: its deadline, or an earlier read
        it asked for (:meth:`RobotRuntime.wake`).  Call it before a shared origin in
        the future: every robot's header is written and the garbage settled before
        the first deadline, not in the first ticks' time.
        """
        robots = [rt for rt, _d, _s in self._robots]
        heap: list[tuple[float, int]] = []
        done: dict[int, Any] = {}
        started: list[int] = []

        def finish(i: int) -> None:
            process = {
                "pid": os.getpid(),
                "robots": len(robots),
                "cpu_s": time.process_time() - cpu0,
                "vm_hwm_kb": peak_rss_kb(),
            }
            done[i] = robots[i].finish(process)

        cpu0 = time.process_time()
        settle_garbage()  # before the first deadline is laid out
        try:
            for i, (rt, duration, start) in enumerate(self._robots):
                heapq.heappush(heap, (rt.begin(duration, start), i))
                started.append(i)
            cpu0 = time.process_time()  # the loop's CPU, without the one-off headers
            clock = self.clock
            ended: list[int] = []  # finished after the last tick: a footer is slow
            while heap:
                when, i = heap[0]
                rt = robots[i]
                if rt.stopping:
                    heapq.heappop(heap)
                    ended.append(i)
                    continue
                wait = when - clock.monotonic()
                if wait > 1e-9:  # (a float step of an injected clock is not worth a wait)
                    # in steps, so that a stop asked for before a distant origin is seen
                    clock.sleep(min(wait, MAX_SLEEP))
                    continue
                # (the robot stays on top while it runs: one sift when it is put back)
                if when < rt.deadline - 1e-9:  # a read between ticks
                    rt.read()
                elif rt.due() is None:
                    heapq.heappop(heap)
                    ended.append(i)
                    continue
                heapq.heapreplace(heap, (rt.wake(), i))
            # Robots sharing a process end at their own phases; writing one's footer,
            # manifest and last segment while others still tick would make them late.
            for i in ended:
                finish(i)
        finally:
            for i in started:
                if i not in done:
                    try:
                        finish(i)
                    except Exception:  # keep shutting the others down; the first error wins
                        log.exception("shutting down a robot after an error failed")
        return [done[i] for i in range(len(robots)) if i in done]


def settle_garbage() -> None:
    """Collect once and freeze what survives, just before the loop starts.

    Everything allocated while opening the robots (configs, modules, sockets, log
    writers) lives as long as the process.  Left in the collector's oldest
    generation, every full collection walks it again, a pause that makes a late tick
    for every robot due meanwhile in a worker hosting hundreds.  Frozen, a full
    collection sees only what the loop itself allocated.  Even those find nothing to
    free (the loop's garbage is acyclic and refcounting frees it), so they run
    :data:`FULL_COLLECTION_EVERY` / 10 times less often than CPython's default (young
    collections unchanged).
    """
    gc.collect()
    gc.freeze()
    young, middle, _full = gc.get_threshold()
    gc.set_threshold(young, middle, FULL_COLLECTION_EVERY)


def peak_rss_kb() -> int:
    """This process's own peak resident set (kB): ``VmHWM`` from ``/proc/self/status``.

    Unlike ``getrusage().ru_maxrss``, which Linux carries over from the parent
    across fork and exec, ``VmHWM`` belongs to this process's address space only.
    0 where ``/proc`` is not available.
    """
    try:
        with open("/proc/self/status", "rb") as f:
            for line in f:
                if line.startswith(b"VmHWM:"):
                    return int(line.split()[1])
    except OSError:
        pass
    return 0


__all__ = ["FULL_COLLECTION_EVERY", "Schedulable", "Scheduler", "peak_rss_kb", "settle_garbage"]

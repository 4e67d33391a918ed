"""One fixed-rate scheduler for one robot or many: a deadline heap and one selector.

``marabunta run`` drives its single robot with it; the mock swarm's workers drive
hundreds of robots per OS process with the very same code.  Each robot keeps its
own deadlines ``t0 + phase + n·ΔT`` (:meth:`RobotRuntime.due` does the tick and
the deadline arithmetic, so lateness and overruns keep their per-robot meaning);
the scheduler only decides *which* robot is due next:

* the heap holds every robot's next deadline; the earliest is run when due;
* at every deadline one ``select(0)`` over every robot's sockets (``Bus.filenos``)
  finds what arrived, and each robot with a readable socket drains it: one
  system call per deadline for the whole process however many robots, and a
  process hosting hundreds of robots (a deadline every fraction of a
  millisecond) keeps every socket drained.  Between deadlines the thread
  sleeps: one wake-up per deadline, never one per frame.  Frames carry their
  kernel arrival time, so reading them late changes nothing in what a robot
  hears.  Buses without a pollable descriptor (the in-process ``virtual`` bus)
  are drained at their robot's deadlines only.

Waiting goes through the clock (:meth:`Clock.sleep`), so tests on a
:class:`ManualClock` never sleep.
"""

from __future__ import annotations

import heapq
import logging
import os
import selectors
import time
from collections.abc import Iterable
from typing import Any, Protocol

from marabunta.runtime.clock import Clock

log = logging.getLogger(__name__)


class Schedulable(Protocol):
    """What the scheduler needs of a robot (:class:`~marabunta.runtime.robot.RobotRuntime`)."""

    stopping: bool

    def begin(self, duration: float | None, start: float | None) -> float: ...
    def due(self, deadline: float, drained: bool = ...) -> float | None: ...
    def poll(self) -> int: ...
    def finish(self, process: dict[str, Any]) -> Any: ...
    def request_stop(self, reason: str = ...) -> None: ...
    def filenos(self) -> tuple[int, ...]: ...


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
        """Run every robot until each one's duration or stop request; their summaries."""
        robots = [rt for rt, _d, _s in self._robots]
        heap: list[tuple[float, int]] = []
        selector = selectors.DefaultSelector()
        done: dict[int, Any] = {}
        started: list[int] = []

        def finish(i: int) -> None:
            rt = robots[i]
            for fd in rt.filenos():
                selector.unregister(fd)
            process = {
                "pid": os.getpid(),
                "robots": len(robots),
                "cpu_s": time.process_time() - cpu0,
                "vm_hwm_kb": peak_rss_kb(),
            }
            done[i] = rt.finish(process)

        cpu0 = time.process_time()
        selectable: list[bool] = []
        try:
            for i, (rt, duration, start) in enumerate(self._robots):
                heapq.heappush(heap, (rt.begin(duration, start), i))
                started.append(i)
                fds = rt.filenos()
                selectable.append(bool(fds))
                for fd in fds:
                    selector.register(fd, selectors.EVENT_READ, rt)
            polled = bool(selector.get_map())
            cpu0 = time.process_time()  # the loop's CPU, without the one-off headers
            clock = self.clock
            while heap:
                deadline, i = heap[0]
                rt = robots[i]
                if rt.stopping:
                    heapq.heappop(heap)
                    finish(i)
                    continue
                wait = deadline - clock.monotonic()
                if wait > 1e-9:  # (a float step of an injected clock is not worth a wait)
                    clock.sleep(wait)
                    continue
                if polled:  # what arrived up to now, by one call for all robots
                    for key, _events in selector.select(0):
                        key.data.poll()
                heapq.heappop(heap)
                nxt = rt.due(deadline, drained=selectable[i])
                if nxt is None:
                    finish(i)
                else:
                    heapq.heappush(heap, (nxt, i))
        finally:
            for i in started:
                if i not in done:
                    try:
                        finish(i)
                    except Exception:  # keep shutting the others down; the first error wins
                        log.exception("shutting down a robot after an error failed")
            selector.close()
        return [done[i] for i in range(len(robots)) if i in done]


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


__all__ = ["Schedulable", "Scheduler", "peak_rss_kb"]

"""The robot's receive path: one frame dispatch, and the flood-adaptive drain that calls it.

At each deadline the loop drains the frames queued on the bus, stamped with their
arrival time (the kernel's on UDP), so ``rx`` records and TTLs are exact with one
wake-up per tick.  Malformed frames are counted by the decoder and dropped; frames
of robots outside the configured network are dropped by sender id before any MAC
when ``log.rx: neighbours`` (and not even delivered with per-sender multicast
groups, see ``comms/udp.py``).

Under a flood one read per tick is not enough: the socket's buffer fills and the
kernel drops real frames with the junk.  So before each read the receiver looks at
how full the receive queue is (:meth:`Bus.rx_queue`) and how fast it filled since
the last read, and wakes that much more often in the next periods, so that a read
finds the queue at most :data:`TARGET_FILL` full (never more often than every
:data:`MIN_GAP` of a period; back to one read per tick when the flood stops; the
scheduler wakes the robot for these reads, :meth:`Receiver.wake`).  Reads are
bounded by time, not by frame count: a read between ticks stops at the next
deadline, the reads of one period together use at most :data:`DRAIN_SHARE` of it
in CPU time, and the read just before a tick at most :data:`FINAL_SHARE` (under a
flood only :data:`CHECK_EVERY` frames: the reads between ticks do the work), so
ticks stay on time.  A read cut short is counted (``rx.cut_short`` in the footer)
and the next one follows at once.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Collection

from marabunta.comms.base import Bus
from marabunta.comms.codec import StateMessage, is_command_frame
from marabunta.runtime.clock import Clock

DRAIN_SHARE = 0.5
"""Most CPU time reads may take, as a share of each period (a flood cannot starve the robot)."""
FINAL_SHARE = 0.02
"""Most of a period the read just before a tick may take (so that the tick is on time)."""
MIN_GAP = 1 / 50
"""Shortest time between two reads, as a share of the period."""
TARGET_FILL = 0.1
"""Read often enough that the receive queue is at most this full when read."""
CHECK_EVERY = 32
"""Frames read between two looks at the clock while draining."""

CommandHandler = Callable[[bytes, "float | None"], None]


class Receiver:
    """One robot's frames from its bus: :meth:`dispatch` handles them, the reads drain the queue.

    ``accept`` gets every frame the decoder accepted (:meth:`frame_times` says when it
    arrived); ``accept_ids``: the senders listened to (None: all, dropped by id before
    any MAC otherwise); ``on_command``: receives COMMAND frames.  Set :attr:`decode`
    (the decoder's, which asks :meth:`arrival_wall_ns`) before the first read.
    """

    def __init__(
        self,
        bus: Bus,
        clock: Clock,
        period: float,
        accept: Callable[[StateMessage], None],
        *,
        accept_ids: Collection[int] | None,
        on_command: CommandHandler | None = None,
    ) -> None:
        self.bus = bus
        self.clock = clock
        self.period = period
        self.accept = accept
        self.accept_ids = accept_ids
        self.on_command = on_command
        self.decode: Callable[[bytes], StateMessage | None] = _unbound
        self.stats: dict[str, float] = {
            "not_a_neighbour": 0,
            "reads": 0,
            "cut_short": 0,
            "max_fill": 0.0,
        }
        self.gap = period  # clock seconds between reads (shorter under a flood)
        self._drained_at: float | None = None  # when the last read emptied the queue
        self._drops = 0
        self._backlog = False  # the last read was cut short: frames are waiting
        self._times: tuple[float, float] | None = None  # the frame being handled: (mono, wall)
        self._cpu_left = 0.0  # this period's read budget (thread CPU seconds)

    # -- the frames ---------------------------------------------------------------------
    def dispatch(self, recv: Callable[[], bytes | None], limit: int) -> int:
        """Handle up to ``limit`` frames from ``recv`` (None: the queue is empty); return how
        many were read.

        The per-frame path, the one place it is written: a COMMAND frame to
        ``on_command``; a frame of a robot not listened to counted and dropped by its
        sender id (:func:`~marabunta.comms.codec.sender_of`, inline), before any MAC; the
        rest decoded and, if accepted, to ``accept``.  It
        takes a batch (the drain's :data:`CHECK_EVERY` frames between two looks at the
        clock) rather than one frame so that a flood's junk costs no call per frame.
        """
        on_command, ids, stats = self.on_command, self.accept_ids, self.stats
        decode, accept = self.decode, self.accept
        n = 0
        while n < limit and (data := recv()) is not None:
            n += 1
            if on_command is not None and is_command_frame(data):
                on_command(data, None)  # a STOP from the lab during the run
            elif ids is not None and (len(data) < 4 or (data[2] | data[3] << 8) not in ids):
                stats["not_a_neighbour"] += 1  # before any MAC: not our network
            else:
                self._times = None  # its arrival is asked for only if needed
                msg = decode(data)
                if msg is not None:
                    accept(msg)
        return n

    def frame_times(self) -> tuple[float, float]:
        """(monotonic, wall) clock times of the frame being handled: its arrival if known.

        Asked lazily: the kernel's arrival time costs a system call, which junk that
        fails the cheap header checks never pays.
        """
        times = self._times
        if times is None:
            stamp = self.bus.arrival()
            if stamp is None:
                times = self.clock.monotonic(), self.clock.wall()
            else:
                times = self.clock.at_real_wall(stamp)
            self._times = times
        return times

    def arrival_wall_ns(self) -> int:
        return int(self.frame_times()[1] * 1e9)

    # -- the reads of a period ------------------------------------------------------------
    def new_period(self) -> None:
        """A tick was done (or the run begins): the next period's read budget."""
        self._cpu_left = DRAIN_SHARE * self.period / self.clock.speedup

    def poll(self) -> int:
        """Handle the frames queued on the bus, for at most :data:`DRAIN_SHARE` of a period."""
        share = DRAIN_SHARE * self.period
        return self.drain(self.clock.monotonic() + share, share / self.clock.speedup)

    def wake(self, deadline: float, stopping: bool) -> float:
        """When the robot next needs the CPU (clock time): its ``deadline``, or before it
        a read of the bus when a flood makes one read per tick too few."""
        if stopping or self._cpu_left <= 0:
            return deadline
        now = self.clock.monotonic()
        if self._backlog:  # the last read was cut short: at once
            return min(now, deadline)
        nxt = now + self.gap
        return nxt if nxt < deadline else deadline

    def read(self, deadline: float) -> None:
        """A read between ticks: it stops at ``deadline`` and, with the others of this
        period, uses at most :data:`DRAIN_SHARE` of it in CPU time."""
        start = time.thread_time()
        self.drain(deadline, self._cpu_left)
        self._cpu_left -= time.thread_time() - start

    def before_tick(self, deadline: float) -> None:
        """The read just before the tick of ``deadline``: everything (but at most
        :data:`FINAL_SHARE` of a period) when one read per period suffices; under a flood
        the reads between ticks did the work, so only a glance (:data:`CHECK_EVERY`
        frames) and the tick is on time."""
        period = self.period
        final = FINAL_SHARE * period if self.gap >= period else 0.0
        self.drain(max(self.clock.monotonic(), deadline) + final, final / self.clock.speedup)

    def drain(self, until: float, cpu: float) -> int:
        """Handle queued frames until the queue is empty, the clock passes ``until`` or
        ``cpu`` seconds of this thread's CPU time are spent; return how many."""
        mono = self.clock.monotonic
        start = mono()
        # The thread's CPU clock is a system call (the vDSO serves only the wall and
        # monotonic clocks): it is first read at the first check, after a full batch, so a
        # calm read never pays it; the batch before it is charged its elapsed real time,
        # which bounds the CPU time it took (one thread: never more CPU than real time).
        cpu_end: float | None = None
        # The queue's fill costs system calls (one per socket): measured before the read
        # only while the reads are adapting to a flood; otherwise at the first check of the
        # clock (CHECK_EVERY frames: a flood's first read) and never in a calm read, which
        # empties a queue far too short to drop frames.
        flooded = self.gap < self.period or self._backlog
        queue = self.bus.rx_queue() if flooded else None
        recv, dispatch = self.bus.recv_nowait, self.dispatch
        n = 0
        # after a read cut short, the queue holds leftovers: its fill says nothing of the rate
        measured = not self._backlog
        self._backlog = False
        while (got := dispatch(recv, CHECK_EVERY)) == CHECK_EVERY:
            n += got
            if queue is None:
                queue = self.bus.rx_queue()
            now, cpu_now = mono(), time.thread_time()
            if cpu_end is None:
                cpu_end = cpu_now + cpu - (now - start) / self.clock.speedup
            if now >= until or cpu_now >= cpu_end:
                self.stats["cut_short"] += 1
                self._backlog = True
                break
        else:
            n += got  # the queue is empty
        self.stats["reads"] += 1
        end = mono()
        # (a calm read after calm reads: _adapt would change nothing)
        if self._drained_at is not None and (queue is not None or self.gap < self.period):
            # a calm read (queue not probed): as if the queue had been found empty
            fill, drops = (0.0, self._drops) if queue is None else (queue.fill, queue.drops)
            self._adapt(fill, drops, start - self._drained_at if measured else 0.0)
        self._drained_at = end
        return n

    def _adapt(self, fill: float, drops: int, idle: float) -> None:
        """Choose the gap to the next read from the last one, which found the queue
        ``fill`` full, with ``drops`` kernel drops so far, after ``idle`` s (0: not a
        measure of the rate).

        The fill rate is fill / idle, so a read finds the queue at most TARGET_FILL
        full if  gap <= TARGET_FILL · idle / fill,  within [MIN_GAP·ΔT, ΔT], growing
        at most 2× per read.  New kernel drops mean the gap was too long: the
        shortest gap.
        """
        if fill > self.stats["max_fill"]:
            self.stats["max_fill"] = fill
        low, high = MIN_GAP * self.period, self.period
        if drops > self._drops:
            self._drops = drops
            self.gap = low
            return
        if idle <= 0:
            return
        wanted = high if fill <= 0 else TARGET_FILL * idle / fill
        self.gap = min(high, max(low, min(wanted, 2.0 * self.gap)))


def _unbound(data: bytes) -> StateMessage | None:
    raise RuntimeError("Receiver.decode was not set")


__all__ = ["CHECK_EVERY", "DRAIN_SHARE", "FINAL_SHARE", "MIN_GAP", "TARGET_FILL", "Receiver"]

"""The robot process: a fixed-rate loop from network and sensors to actuators and logs.

Each tick (period ΔT on the monotonic clock, deadlines ``t0 + phase + n·ΔT`` so
the loop never drifts; a tick that is more than one period late skips the missed
deadlines instead of bursting):

1. read the body's pose estimate and broadcast our own state;
2. take the fresh neighbour states (received between ticks, see below);
3. the behaviour computes the target; the body is commanded;
4. one ``tick`` record is logged and the tick's records are written.

Between ticks the loop sleeps in :class:`~marabunta.runtime.scheduler.Scheduler`
(the same code drives one robot in ``marabunta run`` and hundreds in a mock-swarm
worker); at each deadline it drains the frames queued on the bus, stamped with
their arrival time (the kernel's on UDP), so ``rx`` records and TTLs are exact
with one wake-up per tick.  Malformed frames are counted by the decoder and
dropped; frames of robots outside the configured network are dropped by sender
id before any MAC when ``log.rx: neighbours`` (and not even delivered with
per-sender multicast groups, see ``comms/udp.py``).

Under a flood one read per tick is not enough: the socket's buffer fills and the
kernel drops real frames with the junk.  So before each read the loop looks at
how full the receive queue is (:meth:`Bus.rx_queue`) and how fast it filled
since the last read, and wakes that much more often in the next periods, so
that a read finds the queue at most :data:`TARGET_FILL` full (never more often
than every :data:`MIN_GAP` of a period; back to one read per tick when the
flood stops; the scheduler wakes the robot for these reads, :meth:`RobotRuntime.wake`).
Reads are bounded by time, not by frame count: a read between
ticks stops at the next deadline, the reads of one period together use at most
:data:`DRAIN_SHARE` of it in CPU time, and the read just before a tick at most
:data:`FINAL_SHARE` (under a flood only :data:`CHECK_EVERY` frames: the reads
between ticks do the work), so ticks stay on time.  A read cut short is counted
(``rx.cut_short`` in the footer) and the next one follows at once.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import platform
import resource
import tempfile
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from marabunta import __version__
from marabunta.behaviour import Behaviour, HeadingConsensus, LeaderRotation
from marabunta.body import Body, get_body, open_body
from marabunta.comms import keys, registry
from marabunta.comms.base import Bus
from marabunta.comms.codec import (
    REASONS,
    Decoder,
    StateMessage,
    StateSender,
    is_command_frame,
    sender_of,
)
from marabunta.comms.neighbours import NeighbourTable
from marabunta.config import RobotConfig
from marabunta.errors import (
    BodyError,
    CommsError,
    ConfigError,
    LogWriteError,
    MarabuntaError,
    RetryableError,
)
from marabunta.geometry import Pose
from marabunta.logs.jsonl import LOG_FORMAT, JsonlWriter, wait_for_compression
from marabunta.logs.manifest import write_manifest
from marabunta.logs.records import RxLog, tick_line
from marabunta.runtime.clock import Clock
from marabunta.runtime.notify import Notifier
from marabunta.runtime.scheduler import Scheduler, peak_rss_kb
from marabunta.schema import join

log = logging.getLogger(__name__)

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
LATENESS_WINDOW = 100_000  # ticks kept for the footer's lateness percentiles
GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0  # phase spread of robots sharing a clock origin
PHASE_SLOTS = 50
"""Tick phases are multiples of ΔT / PHASE_SLOTS (2 ms at ΔT = 0.1 s).  Robots of one
process whose phases share a slot tick back to back after one wake-up: every sleep
costs ~30 µs of CPU and overshoots ~0.1 ms on a VM, which at 2,500 distinct deadlines a
second (250 robots in a worker) was a quarter of the worker's time.  Eleven robots
still get eleven slots (their golden-ratio phases are ≥ 0.056 ΔT apart)."""


def phase_offset(robot_id: int, period: float) -> float:
    """The tick phase (s after the origin, in [0, ΔT)) of robot ``robot_id``."""
    return round((robot_id * GOLDEN) % 1.0 * PHASE_SLOTS) % PHASE_SLOTS / PHASE_SLOTS * period


def make_behaviour(cfg: RobotConfig) -> Behaviour:
    """The behaviour a config asks for: leader rotation or heading consensus."""
    if cfg.is_leader:
        assert cfg.leader is not None  # guaranteed by config validation
        return LeaderRotation(
            cfg.leader.frequency, math.radians(cfg.leader.initial_heading), cfg.control.cruise_speed
        )
    return HeadingConsensus(cfg.neighbours, cfg.control.cruise_speed)


def default_run_id(clock: Clock) -> str:
    return time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(clock.wall()))


@dataclass
class RunSummary:
    """What a finished run reports (also written as the log's footer)."""

    ticks: int = 0
    overruns: int = 0
    cpu_s: float = 0.0
    #: lateness of the most recent ticks (bounded: a robot may run for weeks)
    lateness: deque[float] = field(default_factory=lambda: deque(maxlen=LATENESS_WINDOW))
    stop_reason: str = ""
    log_path: Path | None = None
    #: frames the decoder rejected, and the receive queue's drops (None: not known)
    rejected: int = 0
    kernel_drops: int | None = None

    def lateness_stats(self, speedup: float) -> dict[str, float]:
        """Tick lateness in *real* seconds over the last ticks kept: p50, p99, max."""
        if not self.lateness:
            return {"p50": 0.0, "p99": 0.0, "max": 0.0}
        late = np.asarray(self.lateness) / speedup
        return {
            "p50": float(np.percentile(late, 50)),
            "p99": float(np.percentile(late, 99)),
            "max": float(late.max()),
        }


class RobotRuntime:
    """One robot: its bus, body, behaviour, neighbour table and log, driven by :meth:`run`."""

    def __init__(
        self,
        cfg: RobotConfig,
        *,
        clock: Clock,
        bus: Bus,
        body: Body,
        key: bytes,
        run_id: str,
        log_path: Path | None = None,
        notifier: Notifier | None = None,
        owns_devices: bool = True,
        header_extra: dict[str, Any] | None = None,
        on_command: Callable[[bytes, float | None], None] | None = None,
    ) -> None:
        """``notifier``: systemd's notify socket (watchdog, status, stopping);
        ``owns_devices``: close bus and body at the end of the run and send STOPPING=1
        (False when a service keeps them open across runs); ``header_extra``: more
        header fields (the start command); ``on_command``: receives COMMAND frames."""
        self.cfg = cfg
        self.clock = clock
        self.bus = bus
        self.body = body
        self.run_id = run_id
        self.behaviour = make_behaviour(cfg)
        self.decoder = Decoder(
            key,
            known_ids=cfg.ids,
            own_id=cfg.robot.id,
            window=cfg.network.clock_window,
            wall_ns=self._arrival_wall_ns,
            report=self._on_report,
        )
        self.sender = StateSender(key, cfg.robot.id)  # a random epoch: this incarnation
        self.table = NeighbourTable(ttl=cfg.network.ttl, clock=clock.monotonic)
        self.period = cfg.control.period
        path = log_path or cfg.log_dir / run_id / f"robot-{cfg.robot.id}.jsonl"
        root = cfg.log_dir if log_path is None else path.parent
        try:
            self.writer = JsonlWriter(
                path, fsync_interval=cfg.log.fsync_interval, segments=cfg.log.segment_policy(root)
            )
        except LogWriteError as err:
            key = "log.dir" if log_path is None else ""
            raise ConfigError(cfg.source, key, str(err)) from err
        self.summary = RunSummary(log_path=path)
        self._stop = False
        self._stop_reason = ""
        self._t0 = 0.0
        self.log_all_rx = cfg.log.rx == "all"
        self.rx_stats: dict[str, float] = {
            "not_a_neighbour": 0,
            "reads": 0,
            "cut_short": 0,
            "max_fill": 0.0,
        }
        self._gap = self.period  # clock seconds between reads (shorter under a flood)
        self._drained_at: float | None = None  # when the last read emptied the queue
        self._drops = 0
        self._backlog = False  # the last read was cut short: frames are waiting
        self._times: tuple[float, float] | None = None  # the frame being handled: (mono, wall)
        self.notifier = notifier
        self.owns_devices = owns_devices
        self.header_extra = dict(header_extra or {})
        self.on_command = on_command
        self.rxlog = RxLog(self.writer, cfg.log.rx_records, cfg.log.rx_interval)
        # the configured network: heard and logged (the leader uses none of it, but its
        # rx records give the clock-offset estimate its two-way pairs)
        self.graph = cfg.neighbours
        self._accept_ids = None if self.log_all_rx else self.graph
        heard = self.graph if self._accept_ids is not None else set(cfg.ids) - {cfg.robot.id}
        self.bus_filters = self.bus.subscribe(heard)
        self._process: dict[str, Any] = {}
        # the deadline grid t0 + offset + n·ΔT (see begin) and this period's read budget
        self._n = 0
        self._offset = 0.0
        self._end: float | None = None
        self._deadline = 0.0
        self._cpu_left = 0.0

    # -- control ---------------------------------------------------------------
    def request_stop(self, reason: str = "stop requested") -> None:
        """Ask the loop to finish after the current wait (signal-handler safe)."""
        self._stop = True
        self._stop_reason = reason

    @property
    def stopping(self) -> bool:
        return self._stop

    def _header(self) -> dict[str, Any]:
        c = self.clock
        return {
            "type": "header",
            "format": LOG_FORMAT,
            "run_id": self.run_id,
            "robot_id": self.cfg.robot.id,
            "role": self.cfg.robot.role,
            "version": __version__,
            "config": self.cfg.to_dict(),
            "config_file": self.cfg.source,
            "neighbours": sorted(self.cfg.neighbours),
            "rx_filter": "bus" if self.bus_filters else ("sender" if self._accept_ids else "none"),
            "k": self.cfg.k_resolved,
            "k_auto": self.cfg.k_auto,
            "period": self.period,
            "t_mono": c.monotonic(),
            "t_wall": c.wall(),
            "speedup": c.speedup,
            "clock_origin_wall": c.origin_wall,
            "real_t_wall": time.time(),
            "real_t_mono": time.monotonic(),
            "host": platform.node(),
            "pid": os.getpid(),
            "python": platform.python_version(),
            **self.header_extra,
        }

    def _frame_times(self) -> tuple[float, float]:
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

    def _arrival_wall_ns(self) -> int:
        return int(self._frame_times()[1] * 1e9)

    def _on_frame(self, data: bytes, stamp: float | None = None) -> None:
        """Handle one frame; ``stamp`` is its kernel arrival time (real wall clock) if known."""
        if self.on_command is not None and is_command_frame(data):
            self.on_command(data, stamp)
            return
        if self._accept_ids is not None and sender_of(data) not in self._accept_ids:
            self.rx_stats["not_a_neighbour"] += 1  # before any MAC: we do not listen to it
            return
        self._times = None if stamp is None else self.clock.at_real_wall(stamp)
        msg = self.decoder.decode(data)
        if msg is not None:
            self._accept(msg)

    def _accept(self, msg: StateMessage) -> None:
        """An accepted frame: into the neighbour table (if a neighbour) and the log."""
        t_mono, t_wall = self._frame_times()
        if msg.sender in self.behaviour.neighbours:
            joined = msg.sender not in self.table
            self.table.update(msg, t_rx=t_mono)
            if joined:
                self._event("neighbour_joined", t_mono, robot=msg.sender)
        in_graph = msg.sender in self.graph
        if not in_graph:
            self.rx_stats["not_a_neighbour"] += 1
        if in_graph or self.log_all_rx:
            self.rxlog.frame(
                msg.sender, msg.seq, msg.epoch, msg.t_wall_ns * 1e-9, t_wall, t_mono, msg.heading
            )

    def _event(self, name: str, t_mono: float, **fields: Any) -> None:
        self.writer.write(
            {
                "type": "event",
                "event": name,
                # to the tick records' resolution (1 µs), so that times compare across them
                "t_mono": round(t_mono, 6),
                "t_wall": round(self.clock.wall(), 6),
                **fields,
            }
        )

    def _on_report(self, event: str, fields: dict[str, Any]) -> None:
        """The decoder noticed something about a sender (a wrong clock, a duplicate id)."""
        self._event(event, self.clock.monotonic(), **fields)

    def poll(self) -> int:
        """Handle the frames queued on the bus, for at most :data:`DRAIN_SHARE` of a period."""
        share = DRAIN_SHARE * self.period
        return self._drain(self.clock.monotonic() + share, share / self.clock.speedup)

    def _drain(self, until: float, cpu: float) -> int:
        """Handle queued frames until the queue is empty, the clock passes ``until`` or
        ``cpu`` seconds of this thread's CPU time are spent; return how many."""
        mono, cpu_time = self.clock.monotonic, time.thread_time
        start, cpu_end = mono(), cpu_time() + cpu
        # The queue's fill costs system calls (one per socket): measured before the read
        # only while the reads are adapting to a flood; otherwise at the first check of the
        # clock (CHECK_EVERY frames: a flood's first read) and never in a calm read, which
        # empties a queue far too short to drop frames.
        flooded = self._gap < self.period or self._backlog
        queue = self.bus.rx_queue() if flooded else None
        recv, decode, accept = self.bus.recv_nowait, self.decoder.decode, self._accept
        ids = self._accept_ids
        n = 0
        # after a read cut short, the queue holds leftovers: its fill says nothing of the rate
        measured = not self._backlog
        self._backlog = False
        on_command = self.on_command
        while (data := recv()) is not None:
            if on_command is not None and is_command_frame(data):
                on_command(data, None)  # a STOP from the lab during the run
                n += 1
                continue
            if ids is not None and sender_of(data) not in ids:
                self.rx_stats["not_a_neighbour"] += 1  # before any MAC: not our network
            else:
                self._times = None
                msg = decode(data)
                if msg is not None:
                    accept(msg)
            n += 1
            if n % CHECK_EVERY == 0:
                if queue is None:
                    queue = self.bus.rx_queue()
                if mono() >= until or cpu_time() >= cpu_end:
                    self.rx_stats["cut_short"] += 1
                    self._backlog = True
                    break
        self.rx_stats["reads"] += 1
        end = mono()
        if self._drained_at is not None:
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
        if fill > self.rx_stats["max_fill"]:
            self.rx_stats["max_fill"] = fill
        low, high = MIN_GAP * self.period, self.period
        if drops > self._drops:
            self._drops = drops
            self._gap = low
            return
        if idle <= 0:
            return
        wanted = high if fill <= 0 else TARGET_FILL * idle / fill
        self._gap = min(high, max(low, min(wanted, 2.0 * self._gap)))

    def wake(self) -> float:
        """When this robot next needs the CPU (clock time): its deadline, or before it a
        read of the bus when a flood makes one read per tick too few (``_gap``)."""
        deadline = self._deadline
        if self._stop or self._cpu_left <= 0:
            return deadline
        now = self.clock.monotonic()
        if self._backlog:  # the last read was cut short: at once
            return min(now, deadline)
        nxt = now + self._gap
        return nxt if nxt < deadline else deadline

    def read(self) -> None:
        """A read between ticks (the scheduler calls it at :meth:`wake`'s time): it stops
        at the deadline and, with the others of this period, uses at most
        :data:`DRAIN_SHARE` of it in CPU time."""
        start = time.thread_time()
        self._drain(self._deadline, self._cpu_left)
        self._cpu_left -= time.thread_time() - start

    def tick(self, now: float, lateness: float) -> None:
        """One control step at monotonic time ``now``."""
        t = now - self._t0
        pose = self.body.pose()
        t_wall = self.clock.wall()
        frame = self.sender.next(pose.heading, pose.x, pose.y, int(t_wall * 1e9))
        self.decoder.note_sent(frame)  # so that its echo is ours, not a duplicate id's
        self.bus.send(frame)
        for lost in self.table.expire(now):
            self._event("neighbour_lost", now, robot=lost)
        fresh: dict[int, Pose] = {
            rid: Pose(e.state.x, e.state.y, e.state.heading)
            for rid, e in self.table.fresh(now).items()
        }
        used = self.behaviour.used(fresh)
        cmd = self.behaviour.step(t, pose, fresh)
        self.body.command(cmd.heading, cmd.speed)
        self.rxlog.tick(now)
        self.writer.write_line(
            tick_line(
                self.summary.ticks, t_wall, now, t, pose.heading, pose.x, pose.y,
                cmd.heading, cmd.speed, used, lateness,
            )
        )  # fmt: skip
        self.writer.flush()
        self.summary.ticks += 1
        self.summary.lateness.append(lateness)
        self._heartbeat(len(fresh))

    def _heartbeat(self, fresh: int) -> None:
        """Watchdog ping and status line, from the loop itself (a hung loop stops both)."""
        n = self.notifier
        if n is None or not n.enabled:
            return
        n.watchdog()
        if n.status_due():
            rate = n.rate(self.summary.ticks)
            n.status(
                f"run {self.run_id}: {rate:.1f} ticks/s, {fresh}/{len(self.behaviour.neighbours)} "
                f"neighbours fresh, tick {self.summary.ticks}"
            )

    def run(
        self,
        duration: float | None = None,
        *,
        start: float | None = None,
    ) -> RunSummary:
        """Run until ``duration`` clock seconds after ``start`` or :meth:`request_stop`.

        ``start`` (monotonic clock time, default now) is the run's time origin:
        the leader's rotation and every tick deadline count from it, so robots
        that share it share their schedule even if some started late.  The loop is
        the :class:`Scheduler` driving this one robot.
        """
        scheduler = Scheduler(self.clock)
        scheduler.add(self, duration, start)
        try:
            scheduler.run()
        finally:
            wait_for_compression()
        return self.summary

    # -- the steps the scheduler drives ----------------------------------------------
    def begin(self, duration: float | None = None, start: float | None = None) -> float:
        """Write the header and lay out the deadline grid; return the first deadline."""
        self.writer.write_header(self._header())
        self.writer.flush()
        period = self.period
        now = self.clock.monotonic()
        self._t0 = t0 = now if start is None else start
        # Robots sharing an origin tick asynchronously, as in the paper: each at its own
        # phase (golden-ratio spread of the robot id, on a grid of PHASE_SLOTS per period).
        self._offset = 0.0 if start is None else phase_offset(self.cfg.robot.id, period)
        # a late starter joins the schedule
        self._n = max(0, math.ceil((now - t0 - self._offset) / period))
        self._end = None if duration is None else t0 + duration
        self._deadline = t0 + self._offset + self._n * period
        self._cpu_left = DRAIN_SHARE * period / self.clock.speedup
        return self._deadline

    @property
    def deadline(self) -> float:
        """The next tick's deadline (monotonic clock)."""
        return self._deadline

    def due(self) -> float | None:
        """The tick for the current deadline (now or past): the read before it, then the
        tick; the next deadline, or None when the run is over.  A tick more than one
        period late skips the missed deadlines (each counted as an overrun) instead of
        bursting through them."""
        period, deadline = self.period, self._deadline
        # the read before the tick: everything (but at most FINAL_SHARE of a period) when
        # one read per period suffices; under a flood the reads between ticks did the work,
        # so only a glance (CHECK_EVERY frames) and the tick is on time
        final = FINAL_SHARE * period if self._gap >= period else 0.0
        self._drain(max(self.clock.monotonic(), deadline) + final, final / self.clock.speedup)
        now = self.clock.monotonic()
        lateness = now - deadline
        if lateness > period:
            missed = int(lateness // period)
            self.summary.overruns += missed
            self._n += missed
            deadline += missed * period
            lateness -= missed * period
        self.tick(now, lateness)
        self._n += 1
        self._cpu_left = DRAIN_SHARE * period / self.clock.speedup
        if self._end is not None and deadline + period > self._end + 1e-9:
            self._stop_reason = self._stop_reason or "duration reached"
            return None
        self._deadline = self._t0 + self._offset + self._n * period
        return self._deadline

    def finish(self, process: dict[str, Any]) -> RunSummary:
        """Stop the body, write the footer and close; ``process``: the hosting process's
        robots, CPU time and peak memory (several robots may share it)."""
        self._process = process
        self.summary.cpu_s = process["cpu_s"] / max(1, process["robots"])
        self.summary.stop_reason = self._stop_reason or "error"
        self._shutdown()
        return self.summary

    def _shutdown(self) -> None:
        try:
            self.body.stop()
        except MarabuntaError as err:
            log.error("robot %d: body stop failed: %s", self.cfg.robot.id, err)
        else:
            self._event("motors_stopped", self.clock.monotonic())
            self.writer.flush()
        if self.owns_devices and self.notifier is not None:
            self.notifier.stopping(f"stopping: {self._stop_reason or 'error'}")
        s = self.summary
        queue = self.bus.rx_queue() if not self.bus.closed else None
        s.kernel_drops = None if queue is None else queue.drops
        s.rejected = sum(v for k, v in self.decoder.stats.items() if k in REASONS and k != "own")
        self.rxlog.flush()
        self.writer.write(
            {
                "type": "footer",
                "t_mono": self.clock.monotonic(),
                "t_wall": self.clock.wall(),
                "ticks": s.ticks,
                "overruns": s.overruns,
                "cpu_s": s.cpu_s,
                # ru_maxrss includes the parent's peak (Linux keeps it across fork and exec)
                "maxrss_kb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss,
                "vm_hwm_kb": self._process.get("vm_hwm_kb") or peak_rss_kb(),
                "process": {"robots": 1, "cpu_s": s.cpu_s, **self._process},
                "lateness_real_s": s.lateness_stats(self.clock.speedup),
                "stop_reason": s.stop_reason,
                "decoder": dict(self.decoder.stats),
                "rx": dict(self.rx_stats),
                "bus": dict(self.bus.stats),
                "body": dict(self.body.stats),
            }
        )
        self.writer.close()
        if s.log_path is not None:
            wait_for_compression()  # the manifest lists the segments as they will stay
            write_manifest(
                s.log_path,
                run_id=self.run_id,
                robot_id=self.cfg.robot.id,
                extra={"ticks": s.ticks, "stop_reason": s.stop_reason},
            )
        if self.owns_devices:
            self.body.close()
            self.bus.close()


def _startup_error(cfg: RobotConfig, section: str, err: MarabuntaError) -> MarabuntaError:
    """A bus or body that failed to open, as the error the CLI reports: the file and key
    named, exit 75 if a restart may fix it (:class:`RetryableError`), else exit 2."""
    key = join(f"{section}.settings", getattr(err, "key", ""))
    if isinstance(err, RetryableError):
        return type(err)(f"{cfg.source}: {key}: {err}", key=key)
    return ConfigError(cfg.source, key, str(err))


def preload_parts(cfg: RobotConfig) -> None:
    """Import now every module opening ``cfg``'s bus and body will import.

    A robot started by the mock swarm calls this before it prints ``ready``: the
    launcher then sets the clock origin a short, fixed lead ahead, which only covers
    opening the parts, not importing a library as big as filterpy's scipy.  The errors
    are those :func:`open_parts` gives.
    """
    try:
        registry.get_backend(cfg.comms.backend).preload(cfg.comms_options)
    except (CommsError, RetryableError) as err:
        raise _startup_error(cfg, "comms", err) from err
    try:
        get_body(cfg.body.backend).preload(cfg.body_options)
    except (BodyError, RetryableError) as err:
        raise _startup_error(cfg, "body", err) from err


def open_parts(cfg: RobotConfig, clock: Clock) -> tuple[bytes, Bus, Body]:
    """Open what a robot needs at start-up, in the order ``run`` does: key, bus, body.

    ``run`` and ``check`` share this, so whatever ``run`` refuses here ``check`` refuses
    with the same message and exit status.
    """
    key = cfg.load_key()
    try:
        bus = registry.open_bus(cfg.comms.backend, cfg.robot.id, cfg.comms_options)
    except (CommsError, RetryableError) as err:
        raise _startup_error(cfg, "comms", err) from err
    try:
        body = open_body(cfg.body.backend, cfg.robot.id, cfg.body_options, clock=clock.monotonic)
    except (BodyError, RetryableError) as err:
        bus.close()
        raise _startup_error(cfg, "body", err) from err
    except BaseException:
        bus.close()
        raise
    return key, bus, body


def probe_log_dir(cfg: RobotConfig) -> None:
    """Check a run could write its log under ``log.dir``, then leave no trace.

    Creates the missing folders of ``log.dir``, a run folder in it and a file in that
    (what ``run`` creates), writes and syncs the file, then removes all it created.
    """
    target = cfg.log_dir
    created: list[Path] = []
    try:
        missing = [target, *target.parents]
        for folder in reversed(missing[: next(i for i, p in enumerate(missing) if p.exists())]):
            folder.mkdir()
            created.append(folder)
        run_dir = Path(tempfile.mkdtemp(prefix=".marabunta-check-", dir=target))
        created.append(run_dir)
        probe = run_dir / f"robot-{cfg.robot.id}.jsonl"
        fd = os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_APPEND | os.O_CLOEXEC)
        try:
            os.write(fd, b"{}\n")
            os.fsync(fd)
        finally:
            os.close(fd)
            probe.unlink()
    except OSError as err:
        raise ConfigError(
            cfg.source, "log.dir", f"cannot write logs in {target}: {err.strerror or err}"
        ) from err
    finally:
        for folder in reversed(created):
            with contextlib.suppress(OSError):
                folder.rmdir()


def check_startup(cfg: RobotConfig) -> None:
    """Everything ``run`` checks before its first tick, without running: open the key,
    the bus and the body (then release them) and probe the log folder."""
    clock = Clock()
    _key, bus, body = open_parts(cfg, clock)
    try:
        probe_log_dir(cfg)
    finally:
        body.close()
        bus.close()


def open_runtime(
    cfg: RobotConfig,
    *,
    clock: Clock,
    run_id: str | None = None,
    log_path: Path | None = None,
    notifier: Notifier | None = None,
) -> RobotRuntime:
    """Open the key, the bus and the body a config names, and build the runtime.

    With a ``run_id`` given (every robot of a mock swarm shares it), the frames are tagged
    with that run's key (:func:`~marabunta.comms.keys.run_key`), as a service's runs are:
    robots of another run are not neighbours.  Without, each robot names its run by its
    own start time, so the swarm key itself tags the frames."""
    key, bus, body = open_parts(cfg, clock)
    frame_key = "swarm" if run_id is None else "run"
    try:
        return RobotRuntime(
            cfg,
            clock=clock,
            bus=bus,
            body=body,
            key=key if run_id is None else keys.run_key(key, run_id),
            run_id=run_id or default_run_id(clock),
            log_path=log_path,
            notifier=notifier,
            header_extra={"frame_key": frame_key},
        )
    except BaseException:
        body.close()
        bus.close()
        raise

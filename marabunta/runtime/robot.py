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
worker); at each deadline, and more often under a flood, it drains the frames
queued on the bus (:mod:`marabunta.runtime.receive`: one frame dispatch and the
flood-adaptive reads).
"""

from __future__ import annotations

import logging
import math
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from marabunta.behaviour import Behaviour
from marabunta.body import Body
from marabunta.comms.base import Bus
from marabunta.comms.codec import (
    REASONS,
    Decoder,
    StateMessage,
    StateSender,
)
from marabunta.comms.neighbours import NeighbourTable
from marabunta.config import RobotConfig
from marabunta.errors import (
    ConfigError,
    LogWriteError,
    MarabuntaError,
)
from marabunta.logs.jsonl import JsonlWriter, wait_for_compression
from marabunta.logs.records import (
    RxLog,
    close_log,
    event_record,
    footer_record,
    header_record,
    tick_line,
)
from marabunta.runtime.clock import Clock
from marabunta.runtime.notify import Notifier
from marabunta.runtime.receive import TARGET_FILL, Receiver
from marabunta.runtime.rewire import Rewiring
from marabunta.runtime.scheduler import Scheduler, peak_rss_kb

log = logging.getLogger(__name__)

__all__ = ["GOLDEN", "TARGET_FILL", "RobotRuntime", "RunSummary", "make_behaviour", "phase_offset"]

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
    """The behaviour a config asks for (``behaviour.name``, by default leader rotation for
    the leader and heading consensus for a follower), from the behaviour registry."""
    from marabunta.behaviour.registry import build_behaviour
    from marabunta.config import behaviour_context

    return build_behaviour(cfg.behaviour_name, behaviour_context(cfg), cfg.behaviour_options)


def behaviour_record(cfg: RobotConfig) -> dict[str, Any]:
    """What the log header records of the behaviour: its name and every setting it ran with."""
    from marabunta.schema import to_plain

    return {"name": cfg.behaviour_name, "settings": to_plain(cfg.behaviour_options)}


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

    def counts(self, speedup: float) -> dict[str, Any]:
        """What the footer reports of the run (:func:`~marabunta.logs.records.footer_record`)."""
        return {
            "ticks": self.ticks,
            "overruns": self.overruns,
            "cpu_s": self.cpu_s,
            "lateness_real_s": self.lateness_stats(speedup),
            "stop_reason": self.stop_reason,
        }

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
        # the configured network: heard and logged (the leader uses none of it, but its
        # rx records give the clock-offset estimate its two-way pairs)
        self.graph = cfg.neighbours
        self.rewiring = Rewiring.for_config(cfg)  # k: adaptive (runtime/rewire.py)
        self.log_all_rx = cfg.log.rx == "all"
        self.receiver = Receiver(
            bus,
            clock,
            cfg.control.period,
            self._accept,
            accept_ids=None if self.log_all_rx else self.graph,
            on_command=on_command,
        )
        self.rx_stats = self.receiver.stats
        self.decoder = Decoder(
            key,
            known_ids=cfg.ids,
            own_id=cfg.robot.id,
            window=cfg.network.clock_window,
            wall_ns=self.receiver.arrival_wall_ns,
            report=self._on_report,
        )
        self.receiver.decode = self.decoder.decode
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
            where = "log.dir" if log_path is None else ""
            raise ConfigError(cfg.source, where, str(err)) from err
        self.summary = RunSummary(log_path=path)
        self._stop = False
        self._stop_reason = ""
        self._t0 = 0.0
        self.notifier = notifier
        self.owns_devices = owns_devices
        self.header_extra = dict(header_extra or {})
        self.on_command = on_command
        self.extra_stats: dict[str, Mapping[str, Any]] = {}  # more footer stats (commands)
        self.rxlog = RxLog(self.writer, cfg.log.rx_records, cfg.log.rx_interval)
        accept_ids = self.receiver.accept_ids
        heard = self.graph if accept_ids is not None else set(cfg.ids) - {cfg.robot.id}
        self.bus_filters = self.bus.subscribe(heard)
        if self.rewiring is not None:  # it hears every robot; only the ring's enter the table
            self.rewiring.attach(self)
        self._process: dict[str, Any] = {}
        # the deadline grid t0 + offset + n·ΔT (see begin) and this period's read budget
        self._n = 0
        self._offset = 0.0
        self._end: float | None = None
        self._deadline = 0.0

    # -- control ---------------------------------------------------------------
    def request_stop(self, reason: str = "stop requested") -> None:
        """Ask the loop to finish after the current wait (signal-handler safe)."""
        self._stop = True
        self._stop_reason = reason

    @property
    def stopping(self) -> bool:
        return self._stop

    def _header(self) -> dict[str, Any]:
        cfg = self.cfg
        accepting = self.receiver.accept_ids
        run = {
            "run_id": self.run_id,
            "robot_id": cfg.robot.id,
            "role": cfg.robot.role,
            "config": cfg.to_dict(),
            "config_file": cfg.source,
            "neighbours": sorted(cfg.neighbours),
            "rx_filter": "bus" if self.bus_filters else ("sender" if accepting else "none"),
            "k": cfg.k_resolved,
            "k_auto": cfg.k_auto,
            "k_adaptive": cfg.k_adaptive,
            "period": self.period,
            "behaviour": behaviour_record(cfg),
        }
        return header_record(run, self.clock, self.header_extra)

    def _accept(self, msg: StateMessage) -> None:
        """An accepted frame: into the neighbour table (if a neighbour) and the log."""
        t_mono, t_wall = self.receiver.frame_times()
        sender = msg.sender
        if sender in self.behaviour.neighbours and self.table.receive(msg, t_mono):
            self._event("neighbour_joined", t_mono, robot=sender)
        in_graph = sender in self.graph
        if not in_graph:
            self.rx_stats["not_a_neighbour"] += 1
        if in_graph or self.log_all_rx:
            self.rxlog.frame(
                sender, msg.seq, msg.epoch, msg.t_wall_ns * 1e-9, t_wall, t_mono, msg.heading
            )

    def _event(self, name: str, t_mono: float, **fields: Any) -> None:
        self.writer.write(event_record(name, t_mono, self.clock.wall(), fields))

    def _on_report(self, event: str, fields: dict[str, Any]) -> None:
        """The decoder noticed something about a sender (a wrong clock, a duplicate id)."""
        self._event(event, self.clock.monotonic(), **fields)

    def poll(self) -> int:
        """Handle the frames queued on the bus, for at most a share of a period (receive.py)."""
        return self.receiver.poll()

    def wake(self) -> float:
        """When this robot next needs the CPU (clock time): its deadline, or before it a
        read of the bus when a flood makes one read per tick too few."""
        return self.receiver.wake(self._deadline, self._stop)

    def read(self) -> None:
        """A read between ticks (the scheduler calls it at :meth:`wake`'s time)."""
        self.receiver.read(self._deadline)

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
        fresh = self.table.fresh_poses(now)
        used = self.behaviour.used(fresh)
        cmd = self.behaviour.step(t, pose, fresh, self.body.ranges())
        self.body.command(cmd.heading, cmd.speed)
        if self.rewiring is not None:  # rewires the ring from the next tick
            self.rewiring.step(self, now, fresh)
        self.rxlog.tick(now)
        self.writer.write_line(
            tick_line(
                self.summary.ticks, t_wall, now, t, pose.heading, pose.x, pose.y,
                cmd.heading, cmd.speed, used, lateness,
            )
        )  # fmt: skip
        self.writer.flush()
        summary = self.summary
        summary.ticks += 1
        summary.lateness.append(lateness)
        if self.notifier is not None:
            self._heartbeat(len(fresh))

    def _heartbeat(self, fresh: int) -> None:
        """Watchdog ping and status line, from the loop itself (a hung loop stops both)."""
        if self.notifier is not None:
            ticks, nbrs = self.summary.ticks, len(self.behaviour.neighbours)
            self.notifier.loop_alive(
                ticks,
                lambda rate: (
                    f"run {self.run_id}: {rate:.1f} ticks/s, {fresh}/{nbrs} "
                    f"neighbours fresh, tick {ticks}"
                ),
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
        self.receiver.new_period()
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
        self.receiver.before_tick(deadline)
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
        self.receiver.new_period()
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
        stats: dict[str, Mapping[str, Any]] = {
            "decoder": self.decoder.stats,
            "rx": self.rx_stats,
            "bus": self.bus.stats,
            "body": self.body.stats,
            **self.extra_stats,
        }
        hwm = self._process.get("vm_hwm_kb") or peak_rss_kb()
        footer = footer_record(
            self.clock, s.counts(self.clock.speedup), self._process, vm_hwm_kb=hwm, stats=stats
        )
        close_log(self.writer, footer, s.log_path, run_id=self.run_id, robot_id=self.cfg.robot.id)
        if self.owns_devices:
            self.body.close()
            self.bus.close()

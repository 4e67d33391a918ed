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
worker); at each deadline the frames queued on the bus are drained, stamped with
their arrival time (the kernel's on UDP), so ``rx`` records and TTLs are exact
with one wake-up per tick.  Malformed frames are
counted by the decoder and dropped; frames of robots outside the configured
network are dropped by sender id before any MAC when ``log.rx: neighbours``
(and not even delivered with per-sender multicast groups, see ``comms/udp.py``).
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
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from marabunta import __version__
from marabunta.behaviour import Behaviour, HeadingConsensus, LeaderRotation
from marabunta.body import Body, open_body
from marabunta.comms import registry
from marabunta.comms.base import Bus
from marabunta.comms.codec import Decoder, StateSender, sender_of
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
from marabunta.logs.records import RxLog, tick_line
from marabunta.runtime.clock import Clock
from marabunta.runtime.scheduler import Scheduler, peak_rss_kb
from marabunta.schema import join

log = logging.getLogger(__name__)

#: Most frames handled per tick (a flood cannot stall the loop).
MAX_FRAMES_PER_WAIT = 4096
LATENESS_WINDOW = 100_000  # ticks kept for the footer's lateness percentiles
GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0  # phase spread of robots sharing a clock origin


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
    ) -> None:
        self.cfg = cfg
        self.clock = clock
        self.bus = bus
        self.body = body
        self.run_id = run_id
        self.behaviour = make_behaviour(cfg)
        self.decoder = Decoder(key, known_ids=cfg.ids, own_id=cfg.robot.id)
        self.sender = StateSender(key, cfg.robot.id, epoch=int(clock.wall()))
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
        self.rx_stats = {"not_a_neighbour": 0}
        self.rxlog = RxLog(self.writer, cfg.log.rx_records, cfg.log.rx_interval)
        # the configured network: heard and logged (the leader uses none of it, but its
        # rx records give the clock-offset estimate its two-way pairs)
        self.graph = cfg.neighbours
        self._accept = None if self.log_all_rx else self.graph
        heard = self.graph if self._accept is not None else set(cfg.ids) - {cfg.robot.id}
        self.bus_filters = self.bus.subscribe(heard)
        self._process: dict[str, Any] = {}
        self._n = 0
        self._offset = 0.0
        self._end: float | None = None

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
            "rx_filter": "bus" if self.bus_filters else ("sender" if self._accept else "none"),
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
        }

    def _on_frame(self, data: bytes, stamp: float | None = None) -> None:
        """Handle one frame; ``stamp`` is its kernel arrival time (real wall clock) if known."""
        if self._accept is not None and sender_of(data) not in self._accept:
            self.rx_stats["not_a_neighbour"] += 1  # before any MAC: we do not listen to it
            return
        msg = self.decoder.decode(data)
        if msg is None:
            return
        if stamp is None:
            t_mono, t_wall = self.clock.monotonic(), self.clock.wall()
        else:
            t_mono, t_wall = self.clock.at_real_wall(stamp)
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
                "t_mono": t_mono,
                "t_wall": self.clock.wall(),
                **fields,
            }
        )

    def poll(self) -> int:
        """Handle the frames queued on the bus (bounded); return how many."""
        for n in range(MAX_FRAMES_PER_WAIT):
            got = self.bus.recv_timed(0.0)
            if got is None:
                return n
            self._on_frame(*got)
        return MAX_FRAMES_PER_WAIT

    def tick(self, now: float, lateness: float) -> None:
        """One control step at monotonic time ``now``."""
        t = now - self._t0
        pose = self.body.pose()
        t_wall = self.clock.wall()
        self.bus.send(self.sender.next(pose.heading, pose.x, pose.y, int(t_wall * 1e9)))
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
        # phase (golden-ratio spread of the robot id), never all at the same instant.
        self._offset = 0.0 if start is None else (self.cfg.robot.id * GOLDEN) % 1.0 * period
        # a late starter joins the schedule
        self._n = max(0, math.ceil((now - t0 - self._offset) / period))
        self._end = None if duration is None else t0 + duration
        return t0 + self._offset + self._n * period

    def due(self, deadline: float) -> float | None:
        """Drain the bus and tick for ``deadline`` (now or past); the next deadline, or
        None when done.  A tick more than one period late skips the missed deadlines
        (each counted as an overrun) instead of bursting through them."""
        self.poll()
        period = self.period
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
        if self._end is not None and deadline + period > self._end + 1e-9:
            self._stop_reason = self._stop_reason or "duration reached"
            return None
        return self._t0 + self._offset + self._n * period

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
        s = self.summary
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
        self.body.close()
        self.bus.close()


def _startup_error(cfg: RobotConfig, section: str, err: MarabuntaError) -> MarabuntaError:
    """A bus or body that failed to open, as the error the CLI reports: the file and key
    named, exit 75 if a restart may fix it (:class:`RetryableError`), else exit 2."""
    key = join(f"{section}.settings", getattr(err, "key", ""))
    if isinstance(err, RetryableError):
        return type(err)(f"{cfg.source}: {key}: {err}", key=key)
    return ConfigError(cfg.source, key, str(err))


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
) -> RobotRuntime:
    """Open the key, the bus and the body a config names, and build the runtime."""
    key, bus, body = open_parts(cfg, clock)
    try:
        return RobotRuntime(
            cfg,
            clock=clock,
            bus=bus,
            body=body,
            key=key,
            run_id=run_id or default_run_id(clock),
            log_path=log_path,
        )
    except BaseException:
        body.close()
        bus.close()
        raise

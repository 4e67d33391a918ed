"""The robot as a service (``marabunta serve``): idle with comms and body up, runs on command.

The service opens the key, the bus and the body once, tells systemd ``READY=1``
and waits.  A START command signed by the lab's key ("start run R at wall time T
with these parameters", :mod:`marabunta.comms.codec`) schedules run R; at
T the fixed-rate loop of :class:`~marabunta.runtime.robot.RobotRuntime` runs it,
on the same bus and body, until its duration or a STOP command; then the robot
writes the run's manifest and waits again.  Every robot that heard the command
starts at the same T (their clocks are kept together by chrony), so the swarm
starts synchronously, like the wake-up of the original marabunta.

Ignored, and counted in :attr:`RobotService.stats` / the decoder's stats:
unauthenticated, unsigned, stale or replayed frames (:class:`CommandDecoder`; what
was accepted, and which runs ended, is kept across restarts in
``<log dir>/commands.json``, :mod:`marabunta.runtime.ledger`); a START of a run
that ended here (``ended``: cancelled, stopped or finished); a START while
another run is scheduled or running (``busy``); a repeat of the command already
accepted (``duplicate``); a run whose log already exists here (``exists``: a
replay after a restart cannot overwrite a run); a run already over (``late``);
parameters the config rejects (``invalid``).  OPERATOR commands (``goto``, ``light``, ...)
pass the same checks and go to the behaviour of the run in progress
(:mod:`marabunta.runtime.operator`).

The idle loop pings systemd's watchdog, and so does the control loop during a
run.  ``<log dir>/status.json`` says what the service is doing, for
``marabunta status`` and ``marabunta fleet status`` (and, when ``fleet start``
cannot start a robot, why: the last refusal and its reason, the commands dropped,
the clock).

Each run's state frames are tagged with the run's own key, derived from the swarm
key and the run id (:func:`~marabunta.comms.keys.run_key`): robots still in another
run fail the tag check, counted and dropped, never neighbours.  A service restarted
mid-run (kill -9, the watchdog) rejoins its run if it has not ended
(:mod:`marabunta.runtime.rejoin`).  The journal gets, at the default level, a line
when the robot is ready, when a run starts (run id, origin) and ends (ticks, reason),
and about the clock (:mod:`marabunta.runtime.timesync`).
"""

from __future__ import annotations

import json
import logging
import math
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from marabunta import __version__, config
from marabunta.body import Body
from marabunta.comms.base import Bus
from marabunta.comms.codec import (
    COMMAND_MAX_AGE,
    Command,
    CommandDecoder,
    CommandOp,
    CommandReplay,
    Decoder,
    is_command_frame,
)
from marabunta.config import RobotConfig
from marabunta.errors import ConfigError, MarabuntaError
from marabunta.logs.manifest import log_files
from marabunta.runtime import journal
from marabunta.runtime.clock import Clock
from marabunta.runtime.ledger import STATE_FILE as LEDGER_FILE
from marabunta.runtime.ledger import CommandLedger, started_floor
from marabunta.runtime.notify import Notifier
from marabunta.runtime.operator import OperatorDesk
from marabunta.runtime.rejoin import Rejoin, find_rejoin
from marabunta.runtime.robot import RobotRuntime
from marabunta.runtime.scheduler import settle_garbage
from marabunta.runtime.startup import build_runtime, open_parts, probe_log_dir
from marabunta.runtime.timesync import ClockState, ClockWatch, clock_state

log = logging.getLogger(__name__)

IDLE_POLL = 0.2
"""Longest wait (s) of the idle loop between two looks at the clock and the watchdog."""
PREPARE = 1.0
"""Seconds before a run's start that its runtime is built (log opened, header written), so
that a busy machine still makes the first tick.  One period ahead, robots beside two CPU
hogs and a real-time swarm started a 5 s run up to 0.55 s late; 0.5 s ahead, still up
to 0.4 s (a process starved to an eighth of a core, on cold caches)."""
MAX_LEAD = 86400.0
"""A START more than this many seconds ahead is refused (a typo in the lab, not a plan)."""
STATUS_FILE = "status.json"
STATUS_DROP_INTERVAL = 0.15
"""Least time (s) between two rewrites of status.json for dropped commands: the lab's five
repeats, 0.2 s apart, each show in it (what `fleet start` reads), a flood does not."""


class RobotService:
    """Waits for START/STOP commands on the swarm's bus and runs the robot accordingly."""

    def __init__(
        self,
        cfg: RobotConfig,
        *,
        clock: Clock,
        bus: Bus,
        body: Body,
        key: bytes,
        notifier: Notifier | None = None,
        max_age: float = COMMAND_MAX_AGE,
        clock_probe: Callable[[], ClockState] = clock_state,
    ) -> None:
        self.cfg = cfg
        self.clock = clock
        self.bus = bus
        self.body = body
        self.key = key
        self.notifier = notifier or Notifier(None)
        self.ledger = CommandLedger.open(
            cfg.log_dir / LEDGER_FILE, CommandReplay(started_floor(clock))
        )
        self.commands = CommandDecoder(
            key, lab_public_key(cfg), max_age=max_age, wall=clock.wall, replay=self.ledger.replay
        )
        # idle: state frames heard are checked and counted (each run has its own decoder and
        # sender: a new incarnation with a new random epoch, as after a restart)
        self.decoder = Decoder(key, known_ids=cfg.ids, own_id=cfg.robot.id)
        self.stats: dict[str, int] = dict.fromkeys(
            ("scheduled", "stopped", "duplicate", "busy", "exists", "late", "invalid", "failed"),
            0,
        ) | {"other_robot": 0, "no_run": 0, "ended": 0}
        self._refused: tuple[int, str, int] | None = None  # the last refused START, warned once
        self._status_at = -math.inf  # wall clock of the last status.json
        self.pending: Command | None = None
        self.pending_cfg: RobotConfig | None = None
        self._scheduled_at: float | None = None  # wall clock of the pending START's acceptance
        self.active: Command | None = None
        self.runtime: RobotRuntime | None = None
        self.last_run: dict[str, Any] | None = None
        self.state = "starting"
        self.since = clock.wall()
        self._stop = False
        self._stop_reason = ""
        self.clock_watch = ClockWatch(cfg.robot.id, clock_probe)
        #: the last START refused: run id, reason (late, exists, invalid, busy) and why
        self.refusal: dict[str, Any] | None = None
        self.last_command: dict[str, Any] | None = None  # the last authentic one heard
        self.rejoin: Rejoin | None = None
        self.operator = OperatorDesk(cfg.robot.id, clock)  # orders for the run's behaviour

    # -- control -----------------------------------------------------------------------
    def request_stop(self, reason: str = "stop requested") -> None:
        """Stop the service (and a run in progress) soon; signal-handler safe."""
        self._stop = True
        self._stop_reason = reason
        if self.runtime is not None:
            self.runtime.request_stop(reason)

    @property
    def status_path(self) -> Path:
        return self.cfg.log_dir / STATUS_FILE

    def serve(self) -> None:
        """Idle, run when commanded, until :meth:`request_stop`; then stop the motors."""
        self.clock_watch.check("at start-up:")
        self._set_state("idle")
        self._find_rejoin()
        self.notifier.ready(self._idle_status())
        journal.ready(
            self.cfg.robot.id, f"{self.cfg.comms.backend} bus, {self.cfg.body.backend} body"
        )
        try:
            while not self._stop:
                cmd = self.pending
                lead = max(PREPARE, self.cfg.control.period)
                if cmd is not None and self.clock.wall() >= cmd.t_at_ns * 1e-9 - lead:
                    self._run(cmd)
                    continue
                timeout = IDLE_POLL
                if cmd is not None:
                    timeout = min(timeout, max(0.0, cmd.t_at_ns * 1e-9 - lead - self.clock.wall()))
                got = self.bus.recv_timed(timeout)
                if got is not None:
                    self._on_frame(*got)
                self.notifier.watchdog()
                if self.notifier.status_due():
                    self.notifier.status(self._idle_status())
        finally:
            self._shutdown()

    # -- frames and commands -------------------------------------------------------------
    def _on_frame(self, data: bytes, stamp: float | None = None) -> None:
        if is_command_frame(data):
            self.on_command(data, stamp)
        else:
            self.decoder.decode(data)  # idle: keep the replay state, count what is heard

    def on_command(self, data: bytes, stamp: float | None = None) -> None:
        """Handle one COMMAND frame (idle, scheduled or during a run)."""
        now = self.clock.wall() if stamp is None else stamp
        stale = self.commands.stats.get("stale", 0)
        cmd = self.commands.decode(data, now=now)
        if cmd is None:
            if self.commands.stats.get("stale", 0) > stale:
                self.clock_watch.stale_frame(data, now)
            if not 0 <= self.clock.wall() - self._status_at < STATUS_DROP_INTERVAL:
                self._write_status()
            return
        self.last_command = {"op": cmd.op.name.lower(), "run_id": cmd.run_id, "t": now}
        if cmd.op == CommandOp.OPERATOR:  # on the run's loop, between ticks (operator.py)
            if self.operator.deliver(cmd, self.runtime) not in ("repeats", "other_robot"):
                self._write_status()
            return
        if not cmd.for_robot(self.cfg.robot.id):
            self.stats["other_robot"] += 1
            return
        if cmd.op == CommandOp.START:
            self._on_start(cmd)
        else:
            self._on_stop(cmd)

    def _on_start(self, cmd: Command) -> None:
        rid = self.cfg.robot.id
        current = self.pending or self.active
        if current is not None:
            reason = "duplicate" if current.identity == cmd.identity else "busy"
            self.stats[reason] += 1
            if reason == "busy":
                self._note_refusal("busy", cmd, f"run {current.run_id} is {self.state}")
                log.warning(
                    "robot %d: start of run %s ignored: run %s is %s",
                    rid,
                    cmd.run_id,
                    current.run_id,
                    self.state,
                )
            return
        now, t_at = self.clock.wall(), cmd.t_at_ns * 1e-9
        ended = self.ledger.ended(cmd.run_id)
        if ended is not None:
            self._refuse("ended", cmd, f"it was {ended} here (start it under a new run id)")
            return
        if cmd.duration > 0 and now >= t_at + cmd.duration:
            self._refuse("late", cmd, f"the run ended {now - t_at - cmd.duration:.1f} s ago")
            return
        if t_at > now + MAX_LEAD:
            self._refuse("invalid", cmd, f"starts {t_at - now:.0f} s from now")
            return
        if log_files(self.cfg.log_dir / cmd.run_id / f"robot-{rid}.jsonl"):
            self._refuse("exists", cmd, "this robot already has a log for it")
            return
        try:
            run_cfg = run_config(self.cfg, cmd)
        except MarabuntaError as err:
            self._refuse("invalid", cmd, str(err))
            return
        self.pending, self.pending_cfg = cmd, run_cfg
        self._scheduled_at = now
        self.stats["scheduled"] += 1
        self._set_state("scheduled")
        self.clock_watch.check(f"run {cmd.run_id}:")
        # the run's loop collects and freezes the heap before its first deadline (15 ms
        # idle here, many times that on a starved machine): done now, that is nearly free
        settle_garbage()
        log.info("robot %d: run %s at %.3f (in %.2f s)", rid, cmd.run_id, t_at, t_at - now)
        self.notifier.status(self._idle_status())

    def _refuse(self, reason: str, cmd: Command, why: str) -> None:
        self.stats[reason] += 1
        if self._refused == cmd.identity:  # a repeat of the command just refused
            return
        self._refused = cmd.identity
        self._note_refusal(reason, cmd, why)
        rid = self.cfg.robot.id
        log.warning("robot %d: start of run %s refused (%s): %s", rid, cmd.run_id, reason, why)

    def _note_refusal(self, reason: str, cmd: Command, why: str) -> None:
        self.refusal = {"run_id": cmd.run_id, "reason": reason, "why": why, "t": self.clock.wall()}
        self._write_status()

    def _find_rejoin(self) -> None:
        """At start-up: a run this robot was in when it died, still going, is rejoined."""
        found = find_rejoin(self.cfg, self.clock.wall(), run_config, self.ledger.ended)
        if found is not None:
            self.rejoin, (self.pending, self.pending_cfg) = found, (found.command, found.cfg)
            self._scheduled_at = self.clock.wall()
            self._set_state("scheduled")

    def _on_stop(self, cmd: Command) -> None:
        self.ledger.end_run(cmd.run_id, "stopped")  # for good, even a run never heard to start
        if self.pending is not None and cmd.run_id in ("", self.pending.run_id):
            log.info("robot %d: scheduled run %s cancelled", self.cfg.robot.id, self.pending.run_id)
            self.ledger.end_run(self.pending.run_id, "cancelled")
            self.pending = self.pending_cfg = None
            self.stats["stopped"] += 1
            self._set_state("idle")
        elif self.runtime is not None and cmd.run_id in ("", self.runtime.run_id):
            self.ledger.end_run(self.runtime.run_id, "stopped")
            if not self.runtime.stopping:
                self.stats["stopped"] += 1
            self.runtime.request_stop("stop command")
        else:
            self.stats["no_run"] += 1

    # -- a run -----------------------------------------------------------------------------
    def _run(self, cmd: Command) -> None:
        prepared_at = self.clock.wall()
        cfg = self.pending_cfg or self.cfg
        self.pending = self.pending_cfg = None
        rejoin, self.rejoin = self.rejoin, None
        t_at = cmd.t_at_ns * 1e-9
        start = self.clock.monotonic() + (t_at - self.clock.wall())
        try:
            rt = build_runtime(
                cfg,
                (self.key, self.bus, self.body),
                clock=self.clock,
                run_id=cmd.run_id,  # this run's key: its frames only (module docstring)
                notifier=self.notifier,
                owns_devices=False,
                header_extra=run_header(self, cmd, prepared_at, rejoin),
                on_command=self.on_command,
            )
        except MarabuntaError as err:
            self.stats["failed"] += 1
            log.error("robot %d: run %s cannot start: %s", self.cfg.robot.id, cmd.run_id, err)
            self.last_run = {"run_id": cmd.run_id, "error": str(err)}
            self._set_state("idle")
            return
        self.runtime, self.active = rt, cmd
        self._set_state("running")
        if rejoin is None:
            journal.run_started(self.cfg.robot.id, cmd)
        else:
            journal.run_rejoined(self.cfg.robot.id, cmd, rejoin.last_tick, self.clock.wall())
        summary = None
        try:
            summary = rt.run(cmd.duration or None, start=start)
        finally:
            # the run's frames still on the bus (our own echo) are ours, not a twin's
            for epoch, seq in rt.decoder.own_epochs().items():
                self.decoder.note_own(epoch, seq)
            self.runtime = self.active = None
            if summary is not None and summary.stop_reason == "duration reached":
                self.ledger.end_run(cmd.run_id, "finished")
            self.last_run = {
                "run_id": cmd.run_id,
                "ticks": summary.ticks if summary else None,
                "stop_reason": summary.stop_reason if summary else "error",
                "log": str(rt.summary.log_path),
                "t_end": self.clock.wall(),
            }
            self._set_state("idle")
            self.notifier.status(self._idle_status())
        journal.run_ended(self.cfg.robot.id, cmd.run_id, summary.ticks, summary.stop_reason)

    # -- status ------------------------------------------------------------------------------
    def _idle_status(self) -> str:
        if self.pending is not None:
            dt = self.pending.t_at_ns * 1e-9 - self.clock.wall()
            return f"scheduled: run {self.pending.run_id} starts in {dt:.1f} s"
        last = f"; last run {self.last_run['run_id']}" if self.last_run else ""
        return f"idle: waiting for a start command{last}"

    def _set_state(self, state: str) -> None:
        self.state = state
        self.since = self.clock.wall()
        self._write_status()

    def status(self) -> dict[str, Any]:
        return service_status(self)

    def _write_status(self) -> None:
        """``status.json`` in the log folder, replaced atomically."""
        path = self.status_path
        self._status_at = self.clock.wall()
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp.write_text(json.dumps(self.status(), sort_keys=True) + "\n")
            os.replace(tmp, path)
        except OSError as err:
            log.warning("cannot write %s: %s", path, err)

    def _shutdown(self) -> None:
        try:
            self.body.stop()
        except MarabuntaError as err:
            log.error("robot %d: body stop failed: %s", self.cfg.robot.id, err)
        self.notifier.stopping(f"stopping: {self._stop_reason or 'error'}")
        self._set_state("stopped")
        self.body.close()
        self.bus.close()


def service_status(svc: RobotService) -> dict[str, Any]:
    """What ``status.json`` holds: the state, the run, the counters, the last command heard,
    the last START refused and why, the clock."""
    cmd = svc.pending or svc.active
    return {
        "robot_id": svc.cfg.robot.id,
        "role": svc.cfg.robot.role,
        "state": svc.state,
        "since": svc.since,
        "run_id": cmd.run_id if cmd else None,
        "command": cmd.to_json() if cmd else None,
        "last_run": svc.last_run,
        "pid": os.getpid(),
        "version": __version__,
        "stats": dict(svc.stats),
        "commands": dict(svc.commands.stats),
        "refusal": svc.refusal,
        "last_command": svc.last_command,
        "clock": svc.clock_watch.status(),
        "ledger": dict(svc.ledger.stats),
        "operator": svc.operator.status(),
        "t_wall": time.time(),
    }


def run_header(
    svc: RobotService, cmd: Command, prepared_at: float, rejoin: Rejoin | None
) -> dict[str, Any]:
    """The header fields a service's run adds to its log (docs/log-format.md)."""
    return {
        "command": cmd.to_json(),
        "service": True,
        # wall clock (s) when the START was accepted and when the run's set-up
        # began: a late first tick can be traced to one or the other
        "scheduled_at": svc._scheduled_at,
        "prepared_at": prepared_at,
        "t_at_ns": cmd.t_at_ns,
        "clock": svc.clock_watch.status(),
        **({} if rejoin is None else {"rejoin": rejoin.header()}),
    }


def run_config(cfg: RobotConfig, cmd: Command) -> RobotConfig:
    """The robot's config with a START command's parameters, validated like the file."""
    data = cfg.to_dict()
    if not math.isnan(cmd.frequency):
        # a START's frequency replaces the file's pace, schedule included
        leader = {**(data.get("leader") or {}), "frequency": cmd.frequency}
        data["leader"] = leader | {"schedule": None, "schedule_end": None}
    if cmd.k:
        data["network"] = {**data["network"], "k": cmd.k}
    return config.from_mapping(
        data, source=f"{cfg.source} (run {cmd.run_id})", base_dir=cfg.base_dir
    )


def lab_public_key(cfg: RobotConfig) -> bytes:
    """The lab's public key a config names; a config without one cannot serve."""
    from marabunta.comms.labkey import parse_public_key

    if cfg.swarm.lab_public_key is None:
        raise ConfigError(
            cfg.source,
            "swarm.lab_public_key",
            "is required to serve: the robot obeys only commands signed by the lab's key; "
            "make a pair with 'marabunta keygen --lab lab.key' and put the line of lab.pub "
            "here (docs/fleet.md)",
        )
    return parse_public_key(cfg.swarm.lab_public_key)


def open_service(
    cfg: RobotConfig, *, clock: Clock, notifier: Notifier | None = None
) -> RobotService:
    """Open the key, the bus and the body a config names (as ``run`` and ``check`` do, with
    the same errors and exit statuses), check the log folder, and build the service."""
    lab_public_key(cfg)  # before any device is opened: a config that cannot serve is exit 2
    key, bus, body = open_parts(cfg, clock)
    try:
        probe_log_dir(cfg)
        return RobotService(cfg, clock=clock, bus=bus, body=body, key=key, notifier=notifier)
    except BaseException:
        body.close()
        bus.close()
        raise


__all__ = [
    "IDLE_POLL",
    "MAX_LEAD",
    "PREPARE",
    "STATUS_FILE",
    "RobotService",
    "open_service",
    "run_config",
]

"""Rejoining a run after a restart: which run this robot's service was in when it died.

A run's log starts with a header that holds the accepted START command (the service
writes it before the first tick, see :mod:`marabunta.runtime.service`), and a run
that ended (its duration, a STOP, a signal) has a manifest beside its log.  So a
log with a service header and no manifest is a run this robot was in when it was
killed (kill -9, the watchdog, a power cut).  If that run has not ended yet
(``t_at + duration`` still ahead), the restarted service runs it again from where
the swarm now is: the same origin T, so the same tick grid and leader phase.  The
log goes on in the same file family: a second header (with ``rejoin``: when the
previous incarnation's last tick was) follows what was written before, nothing is
overwritten.  The time between the two incarnations is a gap in the robot's
ticks, which ``fleet collect`` reports (robot, from, to, seconds).

Nor is a run the service recorded as ended (a STOP heard before the crash: the
replay record, :mod:`marabunta.runtime.ledger`).  A run without a duration (until a
STOP) is not rejoined: a STOP sent while this robot was down would never reach it,
and it would run alone until the next STOP.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from marabunta.comms.codec import ALL_ROBOTS, Command, CommandOp
from marabunta.config import RobotConfig
from marabunta.errors import LogFormatError, MarabuntaError
from marabunta.logs.jsonl import read_records
from marabunta.logs.manifest import log_files, manifest_path

log = logging.getLogger(__name__)

MAX_RUNS_LOOKED_AT = 5
"""The newest run folders looked at (a robot is in at most one run at a time)."""


@dataclass(frozen=True)
class Rejoin:
    """A run to rejoin: its START command and config, the previous incarnation's last tick."""

    command: Command
    cfg: RobotConfig
    log_path: Path
    last_tick: float | None  # wall clock (s) of the last tick logged before the restart
    incarnation: int  # 1 for the first rejoin (the headers already in the log)

    def header(self) -> dict[str, Any]:
        return {"last_tick": self.last_tick, "incarnation": self.incarnation}


def _command(header: dict[str, Any]) -> Command | None:
    data = header.get("command")
    if not header.get("service") or not isinstance(data, dict) or data.get("op") != "start":
        return None
    t_at_ns = header.get("t_at_ns")
    if not isinstance(t_at_ns, int):
        t_at_ns = round(float(data["t_at"]) * 1e9)
    freq = data.get("frequency")
    return Command(
        CommandOp.START,
        str(data["run_id"]),
        t_at_ns,
        float(data.get("duration") or 0.0),
        math.nan if freq is None else float(freq),
        int(data.get("k") or 0),
        int(data.get("target", ALL_ROBOTS)),
        int(data.get("sender") or 0),
        int(data.get("seq") or 0),
        round(float(data.get("t_issued") or 0.0) * 1e9),
    )


def _scan(lp: Path) -> tuple[dict[str, Any] | None, float | None, int]:
    """The log's first header, its last tick's wall time and how many headers it holds."""
    first: dict[str, Any] | None = None
    last_tick: float | None = None
    headers = 0
    for rec in read_records(lp):
        kind = rec["type"]
        if kind == "tick":
            last_tick = float(rec["t_wall"])
        elif kind == "header":
            headers += 1
            first = first or rec
    return first, last_tick, headers


def find_rejoin(
    cfg: RobotConfig,
    now: float,
    run_config: Callable[[RobotConfig, Command], RobotConfig],
    ended: Callable[[str], str | None] = lambda _run_id: None,
) -> Rejoin | None:
    """The robot's unfinished run in its log folder that has not ended by ``now``, if any,
    with its config (``run_config``: the robot's config with the command's parameters);
    ``ended(run_id)`` says how a run ended if the service recorded it (a STOP heard
    before the crash): such a run is not rejoined."""
    log_dir, robot_id = cfg.log_dir, cfg.robot.id
    try:
        folders = [p for p in log_dir.iterdir() if p.is_dir() and not p.name.startswith(".")]
    except OSError:
        return None
    folders.sort(key=lambda p: p.stat().st_mtime)
    for folder in reversed(folders[-MAX_RUNS_LOOKED_AT:]):
        lp = folder / f"robot-{robot_id}.jsonl"
        if not log_files(lp) or manifest_path(lp).exists():
            continue
        try:
            header, last_tick, headers = _scan(lp)
        except (LogFormatError, OSError, ValueError, KeyError) as err:
            log.warning("robot %d: cannot read %s to rejoin its run: %s", robot_id, lp, err)
            continue
        cmd = None if header is None else _command(header)
        if cmd is None:
            continue
        how = ended(cmd.run_id)
        if how is not None:
            log.warning("robot %d: run %s was %s before a restart; not rejoined",
                        robot_id, cmd.run_id, how)  # fmt: skip
            return None
        if cmd.duration <= 0:
            log.warning(
                "robot %d: run %s was cut short by a restart; not rejoined (it has no "
                "duration: a STOP sent meanwhile was missed)",
                robot_id,
                cmd.run_id,
            )
            return None
        end = cmd.t_at_ns * 1e-9 + cmd.duration
        if now >= end:
            log.warning(
                "robot %d: run %s was cut short by a restart and ended %.1f s ago",
                robot_id,
                cmd.run_id,
                now - end,
            )
            return None
        try:
            run_cfg = run_config(cfg, cmd)
        except MarabuntaError as err:
            log.warning("robot %d: run %s not rejoined: %s", robot_id, cmd.run_id, err)
            return None
        return Rejoin(cmd, run_cfg, lp, last_tick, headers)
    return None


__all__ = ["Rejoin", "find_rejoin"]

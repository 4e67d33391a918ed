"""The service's journal lines at the default log level: ready, run started, run ended,
operator commands.

``marabunta serve`` logs warnings only by default (``marabunta -v`` for more), but
these few lines say what a robot did and when, so :data:`JOURNAL_LOGGER` is set to
INFO by ``serve`` (:func:`enable`): one line each when the robot is ready, when a run
starts (run id, origin T, length; a rejoin after a restart says so) and when it ends
(ticks, stop reason), and for each operator command (taken or ignored, and by which
behaviour).
"""

from __future__ import annotations

import logging
import time

from marabunta.comms.codec import Command

JOURNAL_LOGGER = "marabunta.runtime.journal"
log = logging.getLogger(JOURNAL_LOGGER)


def enable() -> None:
    """Let these lines through at the default level (unless logging is already verbose)."""
    logger = logging.getLogger(JOURNAL_LOGGER)
    if logger.getEffectiveLevel() > logging.INFO:
        logger.setLevel(logging.INFO)


def ready(robot_id: int, what: str) -> None:
    log.info("robot %d: ready (%s), waiting for a start command", robot_id, what)


def run_started(robot_id: int, cmd: Command) -> None:
    """A run's first tick is due."""
    t_at = cmd.t_at_ns * 1e-9
    origin = time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime(t_at))
    length = f"{cmd.duration:g} s" if cmd.duration else "until stopped"
    log.info("robot %d: run %s started: origin T=%.3f (%s UTC), %s",
             robot_id, cmd.run_id, t_at, origin, length)  # fmt: skip


def run_rejoined(robot_id: int, cmd: Command, last_tick: float | None, now: float) -> None:
    """A restarted robot runs its run again; ``last_tick``: its last tick before (wall s)."""
    t_at = cmd.t_at_ns * 1e-9
    gap = "" if last_tick is None else f"; {now - last_tick:.1f} s since its last tick"
    log.warning("robot %d: run %s rejoined after a restart: origin T=%.3f, %.1f s into it%s",
                robot_id, cmd.run_id, t_at, now - t_at, gap)  # fmt: skip


def operator_command(robot_id: int, what: str, outcome: str, behaviour: str) -> None:
    """An operator command from the lab: taken or ignored by the behaviour, or no run."""
    if outcome == "no_run":
        log.info("robot %d: operator command %s ignored: no run in progress", robot_id, what)
    elif outcome == "failed":
        log.info("robot %d: operator command %s failed in %s", robot_id, what, behaviour)
    else:
        log.info("robot %d: operator command %s %s by %s", robot_id, what, outcome, behaviour)


def run_ended(robot_id: int, run_id: str, ticks: int | None, reason: str) -> None:
    log.info("robot %d: run %s ended: %s ticks, %s", robot_id, run_id, ticks, reason)


__all__ = [
    "JOURNAL_LOGGER",
    "enable",
    "operator_command",
    "ready",
    "run_ended",
    "run_rejoined",
    "run_started",
]

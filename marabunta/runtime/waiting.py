"""The service waits for a device that is not there yet, instead of exiting.

A robot whose eBot link (RFCOMM), XBee adapter or LAN address appears minutes after
boot must come up by itself.  Exiting 75 and letting systemd restart the unit would
spend the unit's start-limit allowance (which watchdog restarts share) and give up
after a few tries; so ``marabunta serve`` retries in its own process instead: it
tells systemd ``READY=1`` with a ``STATUS=`` line saying what it waits for, keeps
feeding the watchdog, writes ``status.json`` with state ``waiting``, and opens the
parts again every :data:`RETRY_INTERVAL` seconds until they open or it is stopped.
Only :class:`~marabunta.errors.RetryableError` is waited for; a config mistake
(:class:`~marabunta.errors.UserError`) still ends the service with exit 2.
"""

from __future__ import annotations

import json
import logging
import os
import time
from collections.abc import Callable
from typing import TypeVar

from marabunta import __version__
from marabunta.config import RobotConfig
from marabunta.errors import RetryableError
from marabunta.runtime.notify import Notifier

log = logging.getLogger(__name__)

RETRY_INTERVAL = 2.0
"""Seconds between two attempts to open a robot's parts while one is missing."""
POLL = 0.5
"""Longest sleep between two looks at the stop flag and the watchdog."""

T = TypeVar("T")


def write_waiting_status(cfg: RobotConfig, why: str, since: float) -> None:
    """``status.json`` (the schema of :meth:`RobotService.status`) with state ``waiting``."""
    path = cfg.log_dir / "status.json"
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    data = {
        "robot_id": cfg.robot.id,
        "role": cfg.robot.role,
        "state": "waiting",
        "since": since,
        "waiting_for": why,
        "run_id": None,
        "command": None,
        "last_run": None,
        "pid": os.getpid(),
        "version": __version__,
        "t_wall": time.time(),
    }
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp.write_text(json.dumps(data, sort_keys=True) + "\n")
        os.replace(tmp, path)
    except OSError as err:
        log.warning("cannot write %s: %s", path, err)


def open_when_available(
    cfg: RobotConfig,
    open_parts: Callable[[], T],
    notifier: Notifier,
    stopped: Callable[[], bool],
    *,
    retry_interval: float = RETRY_INTERVAL,
    monotonic: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
) -> T | None:
    """``open_parts()``, retried while it raises :class:`RetryableError`; None if stopped.

    The first failure is logged as a warning (and each new reason once); every attempt
    updates ``STATUS=`` and ``status.json``; the watchdog is fed while waiting.
    """
    rid = cfg.robot.id
    last_why = ""
    attempts = 0
    first = monotonic()
    since = time.time()
    while not stopped():
        try:
            parts = open_parts()
        except RetryableError as err:
            attempts += 1
            why = str(err)
            if why != last_why:
                log.warning("robot %d: waiting for its devices: %s", rid, why)
                last_why = why
                if attempts == 1:
                    notifier.ready(f"waiting: {why}")
            waited = monotonic() - first
            notifier.status(f"waiting {waited:.0f} s (try {attempts}): {why}")
            write_waiting_status(cfg, why, since)
            end = monotonic() + retry_interval
            while not stopped() and monotonic() < end:
                notifier.watchdog()
                sleep(min(POLL, max(0.0, end - monotonic())))
            continue
        if attempts:
            log.info(
                "robot %d: its devices opened after %.1f s (%d tries)",
                rid,
                monotonic() - first,
                attempts + 1,
            )
        return parts
    return None


__all__ = ["POLL", "RETRY_INTERVAL", "open_when_available", "write_waiting_status"]

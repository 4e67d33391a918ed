"""Each robot's service state, as ``marabunta fleet status`` reports it, polled in the background.

Why a thread of its own: ``fleet status`` asks each robot over ssh, which takes
seconds (and a robot that is off takes its connect timeout); the listener and the
page must never wait for that.  The poller asks every robot of the inventory with
:func:`marabunta.lab.fleet.ops.status_one` (the command's own code), a few at once,
then sleeps ``interval`` s; the page shows the newest answer of each robot.
"""

from __future__ import annotations

import logging
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any

from marabunta.lab.fleet.inventory import Inventory

log = logging.getLogger(__name__)

DEFAULT_INTERVAL = 10.0
"""Seconds between two rounds of ``fleet status``."""


class ServicePoller:
    """``fleet status`` of every robot of ``inventory``, every ``interval`` s."""

    def __init__(self, inventory: Inventory, interval: float = DEFAULT_INTERVAL) -> None:
        self.inventory = inventory
        self.interval = interval
        self._states: dict[int, dict[str, Any]] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="watch-services", daemon=True)
        self.rounds = 0

    def states(self) -> dict[int, dict[str, Any]]:
        """robot id -> {status, state, detail, t} of its newest answer."""
        with self._lock:
            return dict(self._states)

    def _one(self, robot: Any) -> None:
        from marabunta.lab.fleet.ops import status_one

        try:
            out = status_one(robot, lambda line: None)
            entry = {
                "status": out.status,
                "state": (out.data or {}).get("state", out.status),
                "detail": out.detail,
            }
        except Exception as err:  # one robot's odd answer must not stop the others
            entry = {"status": "failed", "state": "failed", "detail": str(err)}
        entry["t"] = time.time()
        with self._lock:
            self._states[robot.id] = entry

    def _run(self) -> None:
        robots = self.inventory.select(None)
        with ThreadPoolExecutor(max(1, min(self.inventory.lab.jobs, len(robots)))) as pool:
            while not self._stop.is_set():
                list(pool.map(self._one, robots))
                self.rounds += 1
                self._stop.wait(self.interval)

    def start(self) -> ServicePoller:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()


__all__ = ["DEFAULT_INTERVAL", "ServicePoller"]

"""systemd's notify protocol (``sd_notify``), in the standard library only.

Why not python-systemd: it is a C extension that a robot's venv would need built,
and the protocol is one datagram of ``KEY=value`` lines on the ``AF_UNIX`` socket
named by ``$NOTIFY_SOCKET`` (a path, or ``@name`` for an abstract socket).

What the runtime sends (``Type=notify`` in ``systemd/marabunta@.service``):

* ``READY=1`` once comms and body are open;
* ``WATCHDOG=1`` from the control loop itself (never from a helper thread), at
  least every half ``$WATCHDOG_USEC``, so a hung loop stops pinging and systemd
  restarts the service;
* ``STATUS=...`` (neighbour count, tick rate), at most once a second;
* ``STOPPING=1`` on shutdown, after the motors have stopped.

Without ``$NOTIFY_SOCKET`` (run by hand, by the mock swarm, by tests) every call
is a cheap no-op.  A failed send is logged once and never raised: the robot must
not stop because its supervisor went away.
"""

from __future__ import annotations

import logging
import os
import socket
import time
from collections.abc import Callable, Mapping

log = logging.getLogger(__name__)

STATUS_INTERVAL = 1.0
"""Seconds between two ``STATUS=`` updates sent from the loop."""


def _address(path: str) -> str | bytes:
    """``$NOTIFY_SOCKET`` as a socket address: ``@name`` is Linux's abstract namespace."""
    return b"\0" + path[1:].encode() if path.startswith("@") else path


class Notifier:
    """Sends notify messages to systemd (or to a test's socket); no-op when not supervised."""

    def __init__(
        self,
        socket_path: str | None,
        watchdog_usec: int | None = None,
        *,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.socket_path = socket_path or None
        self.clock = clock
        # ping at half the timeout, as sd_watchdog_enabled(3) recommends
        self.watchdog_interval = watchdog_usec / 2e6 if watchdog_usec else None
        self._sock: socket.socket | None = None
        self._last_ping = -float("inf")
        self._last_status = -float("inf")
        self._rate_mark: tuple[float, int] | None = None
        self._failed = False
        self.sent: dict[str, int] = {"READY": 0, "WATCHDOG": 0, "STATUS": 0, "STOPPING": 0}

    @classmethod
    def from_env(
        cls,
        environ: Mapping[str, str] | None = None,
        *,
        clock: Callable[[], float] = time.monotonic,
    ) -> Notifier:
        """The notifier systemd asked for in the environment (``NOTIFY_SOCKET``,
        ``WATCHDOG_USEC``, ``WATCHDOG_PID``)."""
        env = os.environ if environ is None else environ
        usec: int | None = None
        text = env.get("WATCHDOG_USEC", "")
        pid = env.get("WATCHDOG_PID", "")
        if text.isdigit() and int(text) > 0 and (not pid or pid == str(os.getpid())):
            usec = int(text)
        return cls(env.get("NOTIFY_SOCKET") or None, usec, clock=clock)

    @property
    def enabled(self) -> bool:
        return self.socket_path is not None

    @property
    def watchdog_enabled(self) -> bool:
        return self.enabled and self.watchdog_interval is not None

    def send(self, **fields: str | int) -> bool:
        """Send one datagram of ``KEY=value`` lines; True if it went out."""
        if self.socket_path is None:
            return False
        text = "\n".join(f"{k}={v}" for k, v in fields.items()) + "\n"
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                # never block the control loop: a datagram the manager cannot take is dropped
                self._sock.setblocking(False)
            self._sock.sendto(text.encode(), _address(self.socket_path))
        except OSError as err:
            if not self._failed:
                log.warning("cannot notify systemd at %s: %s", self.socket_path, err)
                self._failed = True
            return False
        for k in fields:
            if k in self.sent:
                self.sent[k] += 1
        return True

    def ready(self, status: str | None = None) -> bool:
        """``READY=1`` (with a first status line)."""
        fields: dict[str, str | int] = {"READY": 1}
        if status is not None:
            fields["STATUS"] = status
        return self.send(**fields)

    def status(self, text: str) -> bool:
        """``STATUS=text`` now (see :meth:`status_due` for the loop's rate limit)."""
        self._last_status = self.clock()
        return self.send(STATUS=text.replace("\n", " "))

    def status_due(self) -> bool:
        """True when the loop's periodic ``STATUS=`` update is due."""
        return self.enabled and self.clock() - self._last_status >= STATUS_INTERVAL

    def watchdog(self) -> bool:
        """``WATCHDOG=1`` if half the watchdog timeout passed since the last ping."""
        if self.watchdog_interval is None or self.socket_path is None:
            return False
        now = self.clock()
        if now - self._last_ping < self.watchdog_interval:
            return False
        self._last_ping = now
        return self.send(WATCHDOG=1)

    def loop_alive(self, ticks: int, describe: Callable[[float], str]) -> None:
        """From a control loop itself (a hung loop stops both): the watchdog ping and, when
        due, the status line ``describe(ticks per second)``."""
        if not self.enabled:
            return
        self.watchdog()
        if self.status_due():
            self.status(describe(self.rate(ticks)))

    def rate(self, count: int) -> float:
        """Events per second (on :attr:`clock`) since the previous call, ``count`` cumulative."""
        now = self.clock()
        mark, self._rate_mark = self._rate_mark, (now, count)
        if mark is None or now <= mark[0]:
            return 0.0
        return (count - mark[1]) / (now - mark[0])

    def stopping(self, status: str | None = None) -> bool:
        """``STOPPING=1``: the service is shutting down (send after the motors stopped)."""
        fields: dict[str, str | int] = {"STOPPING": 1}
        if status is not None:
            fields["STATUS"] = status
        return self.send(**fields)

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


__all__ = ["STATUS_INTERVAL", "Notifier"]

"""The bus interface every comms backend implements.

A :class:`Bus` moves opaque frames (``bytes``) between the robots of one swarm:
``send`` broadcasts one frame to every other robot, ``recv`` returns the next
frame heard.  A bus knows nothing about the wire format (see ``codec``), so a
backend is only transport: UDP sockets, an in-process channel, later a radio.

Error policy, shared by all backends:

* ``OSError`` and library errors are converted at the boundary with
  ``raise CommsError(...) from err``.
* A *transient* send failure (full buffers, network momentarily down) is counted
  in ``stats["send_errors"]`` (once per ``send()`` call), logged at debug level
  and swallowed, so a control loop never dies from one lost frame (see
  :data:`TRANSIENT_SEND_ERRNOS`).
* ``send``/``recv`` on a closed bus raise :class:`CommsError`; ``close`` is
  idempotent and also wakes a ``recv`` blocked in another thread.

The receive path of a robot loop is :meth:`Bus.recv_nowait` (the next queued
frame, no waiting, no timestamp) with :meth:`Bus.arrival` (the arrival time of
that frame, asked only for frames worth it) and :meth:`Bus.rx_queue` (how full
the receive queue is and how many frames it dropped): under a flood, reading a
frame must cost as little as possible, and the loop must see the queue filling.
"""

from __future__ import annotations

import dataclasses
import errno
import logging
from abc import ABC, abstractmethod
from collections.abc import Collection
from typing import Any, ClassVar

from marabunta.closeable import Closeable
from marabunta.errors import CommsError, ConfigError, UsageError
from marabunta.schema import Invalid, join

log = logging.getLogger(__name__)

MAX_ROBOT_ID = 0xFFFF
"""Robot ids travel as ``u16`` on the wire."""

TRANSIENT_SEND_ERRNOS: frozenset[int] = frozenset(
    code
    for code in (
        getattr(errno, name, None)
        for name in (
            "ENOBUFS",
            "EAGAIN",
            "EWOULDBLOCK",
            "ENOMEM",
            "ECONNREFUSED",
            "EHOSTUNREACH",
            "ENETUNREACH",
            "EHOSTDOWN",
            "ENETDOWN",
            "EINTR",
        )
    )
    if code is not None
)
"""errno values after which a send is dropped and counted instead of raised."""

OPTIONS_FILE = "<comms>"
"""File name used in :class:`ConfigError` when the real config file is not known."""

OPTIONS_PATH = "comms.settings"
"""Key path of backend options inside a robot config."""


@dataclasses.dataclass(frozen=True, slots=True)
class RxQueue:
    """A receive queue's state: the share of its capacity in use, and frames it dropped."""

    fill: float
    """Share of the queue's capacity in use now, 0..1 (for UDP: bytes queued / SO_RCVBUF)."""
    drops: int
    """Frames the queue dropped since the bus opened because it was full."""


@dataclasses.dataclass(frozen=True)
class NoOptions:
    """Options of a backend that has none."""


def check_options(options: Any, file: str = OPTIONS_FILE) -> None:
    """Run ``options.check()`` if defined, turning :class:`Invalid` into :class:`ConfigError`."""
    check = getattr(options, "check", None)
    if callable(check):
        try:
            check()
        except Invalid as err:
            raise ConfigError(file, join(OPTIONS_PATH, err.key), err.message) from None


def is_transient(err: OSError) -> bool:
    """True if a failed send should be counted and dropped rather than raised."""
    return isinstance(err, (BlockingIOError, InterruptedError)) or (
        err.errno in TRANSIENT_SEND_ERRNOS
    )


class Bus(Closeable, ABC):
    """Broadcast medium shared by the robots of one swarm.

    A backend sets ``Options`` (a frozen dataclass, the schema of
    ``comms.settings``), opens its resources in ``__init__`` after
    ``super().__init__``, and implements three hooks:

    * ``_send(data)``: transmit one frame; raise ``OSError`` on failure (the base
      counts it and drops transient ones, see the module docstring);
    * ``_recv(timeout)``: the next frame as ``(bytes, arrival wall time or None)``,
      or ``None`` on timeout;
    * ``_close()``: release resources; called once.

    The base owns the bookkeeping every backend would otherwise repeat: the closed
    check and the ``stats`` counters; :class:`~marabunta.closeable.Closeable` gives
    the idempotent, thread-safe :meth:`close` and the context manager.
    """

    Options: ClassVar[type[Any]] = NoOptions
    """Frozen dataclass of this backend's options."""

    @classmethod
    def preload(cls, options: Any) -> None:
        """Import now what opening this backend with ``options`` would import later
        (see :meth:`marabunta.body.base.Body.preload`); the errors of opening it."""

    def __init__(self, robot_id: int, options: Any = None) -> None:
        if isinstance(robot_id, bool) or not isinstance(robot_id, int):
            raise UsageError(f"robot id must be an integer, got {robot_id!r}")
        if not 0 <= robot_id <= MAX_ROBOT_ID:
            raise UsageError(f"robot id must be in 0..{MAX_ROBOT_ID}, got {robot_id}")
        if options is None:
            options = self.Options()
        if not isinstance(options, self.Options):
            raise TypeError(
                f"{type(self).__name__} needs {self.Options.__name__} options, "
                f"got {type(options).__name__}"
            )
        check_options(options)
        super().__init__()
        self.robot_id: int = robot_id
        self.options = options
        self.stats: dict[str, int] = {"sent": 0, "received": 0, "send_errors": 0, "recv_errors": 0}
        self._arrival: float | None = None

    # -- the public interface ------------------------------------------------------

    def send(self, data: bytes) -> None:
        """Broadcast one frame to the swarm.  Transient failures are counted, not raised."""
        self._require_open()
        try:
            self._send(data)
        except OSError as err:
            self._require_open()  # closed under us: say so rather than blame the network
            if not is_transient(err):
                raise CommsError(f"{type(self).__name__}: send failed: {err}") from err
            log.debug("robot %d: send dropped: %s", self.robot_id, err)
            self.stats["send_errors"] += 1
        else:
            self.stats["sent"] += 1

    def recv(self, timeout: float | None = None) -> bytes | None:
        """Next frame heard; ``None`` blocks, ``0`` polls; ``None`` is returned on timeout."""
        got = self.recv_timed(timeout)
        return None if got is None else got[0]

    def recv_timed(self, timeout: float | None = None) -> tuple[bytes, float | None] | None:
        """Like :meth:`recv`, with the frame's arrival time on the wall clock (s) if the
        backend knows it (kernel timestamps), else ``None``: the caller then stamps it."""
        self._require_open()
        got = self._recv(timeout)
        if got is not None:
            self.stats["received"] += 1
        return got

    def subscribe(self, senders: Collection[int]) -> bool:
        """Hint that only frames of ``senders`` are wanted; True if the backend now filters
        them (e.g. in the kernel), False if it still delivers everything (the default)."""
        return False

    def recv_nowait(self) -> bytes | None:
        """The next queued frame, or ``None`` at once: the fast path of a drain loop.

        No arrival time is read (see :meth:`arrival`).  For the thread that drains
        the bus; a concurrent :meth:`close` makes it raise :class:`CommsError`.
        """
        if self._closed:
            self._require_open()
        data = self._recv_nowait()
        if data is not None:
            self.stats["received"] += 1
        return data

    def arrival(self) -> float | None:
        """Arrival time (real wall clock, s) of the frame :meth:`recv_nowait` returned last,
        if the backend knows it (kernel timestamps), else ``None``: the caller stamps it."""
        return self._arrival

    def rx_queue(self) -> RxQueue | None:
        """The receive queue's fill and drops, if the backend can tell (else ``None``)."""
        return None

    def __repr__(self) -> str:
        state = "closed" if self._closed else "open"
        return f"<{type(self).__name__} robot={self.robot_id} {state}>"

    # -- what a backend implements ---------------------------------------------------

    @abstractmethod
    def _send(self, data: bytes) -> None:
        """Transmit one frame; raise ``OSError`` on failure."""

    @abstractmethod
    def _recv(self, timeout: float | None) -> tuple[bytes, float | None] | None:
        """The next frame and its arrival wall time (or ``None``), or ``None`` on timeout."""

    @abstractmethod
    def _close(self) -> None:
        """Release the backend's resources; called once by :meth:`close`."""

    def _recv_nowait(self) -> bytes | None:
        """Next queued frame or ``None``; backends with a cheaper read override this."""
        got = self._recv(0.0)
        if got is None:
            return None
        self._arrival = got[1]
        return got[0]

    def _require_open(self) -> None:
        """Raise :class:`CommsError` if the bus is closed."""
        if self._closed:
            raise CommsError(f"{type(self).__name__} of robot {self.robot_id} is closed")


__all__ = [
    "MAX_ROBOT_ID",
    "TRANSIENT_SEND_ERRNOS",
    "Bus",
    "NoOptions",
    "RxQueue",
    "check_options",
    "is_transient",
]

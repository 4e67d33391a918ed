"""What a bus and a body share about ending: one :meth:`Closeable.close`, idempotent and
safe from another thread, the ``closed`` flag, and the context manager (robot side).

A subclass releases its resources in ``_close`` (called once); one that still has work
to do while open, such as a body stopping its wheels, does it in ``_before_close``.
"""

from __future__ import annotations

import logging
import threading
from types import TracebackType
from typing import TypeVar

log = logging.getLogger(__name__)

_C = TypeVar("_C", bound="Closeable")


class Closeable:
    """close() runs ``_before_close`` then ``_close`` once, whoever calls it first."""

    def __init__(self) -> None:
        self._closed = False  # True from the end of _before_close on
        self._closing = False  # claimed by the first close()
        self._close_lock = threading.Lock()

    def _before_close(self) -> None:
        """Last work while still open (the default: none); ``_close`` runs even if it raises."""

    def _close(self) -> None:
        """Release resources; called once by :meth:`close`."""

    def close(self) -> None:
        """Close; safe to call twice and from another thread than the one using it."""
        with self._close_lock:
            if self._closing:
                return
            self._closing = True
        try:
            self._before_close()
        finally:
            self._closed = True
            log.debug("closing %r", self)
            self._close()

    @property
    def closed(self) -> bool:
        """True once :meth:`close` was called (and any last work before it done)."""
        return self._closed

    def __enter__(self: _C) -> _C:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


__all__ = ["Closeable"]

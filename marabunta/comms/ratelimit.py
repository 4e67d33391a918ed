"""At most one warning per sender per interval, with a count of the ones held back.

Why: a replayed or forged frame costs its sender nothing, and a receiver that
logs a line for each one turns a replay flood into a flood of the journal (and of
the SD card).  Every frame is still counted in the decoders' stats; only the log
lines are limited.
"""

from __future__ import annotations

from collections.abc import Hashable

WARN_INTERVAL = 60.0
"""Seconds between two log lines about one sender (and one kind of event)."""
MAX_KEYS = 256
"""Senders tracked at once; past that, all new ones share one budget (a sender id is
unauthenticated, so a flood could claim every id)."""
_OTHERS = ("others",)


class WarnLimiter:
    """``allow(key, now)``: ``None`` to hold a line back, else how many were held back before it."""

    def __init__(self, interval: float = WARN_INTERVAL, max_keys: int = MAX_KEYS) -> None:
        self.interval = float(interval)
        self.max_keys = max_keys
        self._last: dict[Hashable, float] = {}
        self._held: dict[Hashable, int] = {}
        self.suppressed = 0
        """Lines held back in all, ever."""

    def allow(self, key: Hashable, now: float) -> int | None:
        """Whether a line about ``key`` may be logged at ``now`` (s, any clock)."""
        if key not in self._last and len(self._last) >= self.max_keys:
            key = _OTHERS
        last = self._last.get(key)
        if last is not None and 0 <= now - last < self.interval:
            self._held[key] = self._held.get(key, 0) + 1
            self.suppressed += 1
            return None
        self._last[key] = now
        return self._held.pop(key, 0)

    def held(self, key: Hashable) -> int:
        """Lines about ``key`` held back since the last one logged."""
        return self._held.get(key, 0)


def held_note(count: int, interval: float) -> str:
    """The suffix a line gets for the ones held back before it ("" if none)."""
    if not count:
        return ""
    return f" ({count} more like it in the last {interval:g} s not logged)"


__all__ = ["MAX_KEYS", "WARN_INTERVAL", "WarnLimiter", "held_note"]

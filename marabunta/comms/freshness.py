"""Freshness of authenticated frames: a timestamp window, per-sender order, incarnations.

Why: a tag proves who sent a frame, not when.  A frame recorded an hour ago, a
frame from a robot whose clock is an hour off, or one stamped far in the future
must neither be used nor lock its sender out.  These rules hold for any message
type that carries ``(sender, epoch, seq, t_sent)`` (see docs/wire-format.md):

1. **window**: ``|t_sent - t_now| <= window`` on the receiver's wall clock, else
   ``clock_skew``.  This needs no state, so it also protects a receiver that has
   just restarted: recordings older than the window are rejected.
2. **order**: per sender, ``t_sent`` strictly increases, else ``replay``.  The
   newest accepted ``t_sent`` is never more than ``window`` ahead of the
   receiver's clock (rule 1), so no frame can silence a sender for longer than
   ``window``.
3. **incarnations**: ``epoch`` is a random number a sender draws when it starts.
   A new epoch is a restart, whatever the sender's clock said before.  A frame of
   an epoch that the sender had left, yet newer than everything heard since, means
   two live senders share one id: a *clash*.  Within one epoch ``seq`` rises by
   one per frame, so a ``seq`` that goes back while ``t_sent`` goes forward is a
   clash too.

:meth:`Freshness.check` is pure (it can run before the tag is checked, to reject
cheaply); :meth:`Freshness.commit` records a frame whose tag was good.
"""

from __future__ import annotations

import dataclasses
import enum
import math

DEFAULT_WINDOW = 1.0
"""Seconds a timestamp may differ from the receiver's clock (robots synced by NTP/chrony)."""

RETIRED_EPOCHS = 8
"""Epochs remembered per sender after it left them (restarts), to recognise a clash."""


class Note(enum.Enum):
    """What :meth:`Freshness.commit` learned from an accepted frame."""

    FIRST = "first"  # first frame heard from this sender
    SAME = "same"  # the next frame of the incarnation we know
    RESTART = "restart"  # a new epoch: the sender restarted
    CLASH = "clash"  # two live senders use this id


@dataclasses.dataclass(slots=True)
class SenderState:
    """What is known of one sender: its newest accepted frame and the epochs it left."""

    epoch: int
    seq: int
    t_ns: int
    retired: list[int] = dataclasses.field(default_factory=list)


class Freshness:
    """Per-sender freshness state for one message type (see the module docstring)."""

    def __init__(self, window: float = DEFAULT_WINDOW) -> None:
        if not (isinstance(window, (int, float)) and math.isfinite(window) and window > 0):
            raise ValueError(f"window must be a positive number of seconds, got {window!r}")
        self.window = float(window)
        self.window_ns = round(window * 1e9)
        self._senders: dict[int, SenderState] = {}

    def check(self, sender: int, t_ns: int, now_ns: int) -> str | None:
        """``"clock_skew"``, ``"replay"`` or ``None`` (fresh); changes nothing."""
        if abs(t_ns - now_ns) > self.window_ns:
            return "clock_skew"
        state = self._senders.get(sender)
        if state is not None and t_ns <= state.t_ns:
            return "replay"
        return None

    def commit(self, sender: int, epoch: int, seq: int, t_ns: int) -> Note:
        """Record an authenticated frame that passed :meth:`check`; say what it shows."""
        state = self._senders.get(sender)
        if state is None:
            self._senders[sender] = SenderState(epoch, seq, t_ns)
            return Note.FIRST
        note = Note.SAME
        if epoch != state.epoch:
            if epoch in state.retired:  # back to an epoch it had left: a second sender
                state.retired.remove(epoch)
                note = Note.CLASH
            else:
                note = Note.RESTART
            state.retired.append(state.epoch)
            del state.retired[:-RETIRED_EPOCHS]
            state.epoch = epoch
        elif seq <= state.seq:  # same incarnation, seq back, time forward
            note = Note.CLASH
        state.seq = seq
        state.t_ns = t_ns
        return note

    def last(self, sender: int) -> SenderState | None:
        """The state of ``sender``, if any frame of it was accepted."""
        return self._senders.get(sender)

    def forget(self, sender: int | None = None) -> None:
        """Drop the state of ``sender`` (of all if ``None``)."""
        if sender is None:
            self._senders.clear()
        else:
            self._senders.pop(sender, None)


__all__ = ["DEFAULT_WINDOW", "RETIRED_EPOCHS", "Freshness", "Note", "SenderState"]

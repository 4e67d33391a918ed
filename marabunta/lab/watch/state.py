"""What the watcher knows of a swarm: the latest state of each robot and one window of samples.

Why this shape: the page must keep up with thousands of robots sending ten frames a
second, so the listener only *stores* what it hears (the newest state per robot, and
the last samples of each robot in a ring), and everything the page shows is computed
at the page's own rate, vectorised with numpy, from a copy of those arrays.

H_i is the paper's experimental measure, computed as
:func:`marabunta.lab.analysis.experiment.response` computes it from logs: the time
average of cos(θ_i − θ_L) over a window, the leader's unwrapped heading interpolated
at the follower's sample times, integrated by the trapezoid rule over those samples and
divided by the span they cover; H² = Σ H_i² and H²/N with N the followers that have
samples in the window.  Here the samples are the frames heard, on their senders' clock
(``t_wall_ns``, the time base of the logs), and the window is the last leader period
ending at the leader's newest frame: so when a run ends the figures stay those of its
last period.  The period is ``2π / |ω|`` with ω the slope of the leader's unwrapped
heading over the samples held (the leader rotates at a constant rate), unless a fixed
window is asked for.

Times are in seconds of the swarm's clock (a mock swarm's clock runs ``speedup``
times faster than real time); ages and frame rates too, so a robot is *silent* when it
was last heard more than the config's TTL ago, as its neighbours' tables see it.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from marabunta.comms.codec import StateMessage

MAX_ID = 0x10000
"""Robot ids are u16 on the wire."""

DEFAULT_SAMPLES = 256
"""Samples held per robot at first; the ring grows to hold a whole window."""

MAX_SAMPLES = 4096
"""Most samples held per robot (one period of a 0.025 Hz leader at 10 frames/s is 400)."""

FALLBACK_WINDOW = 25.0
"""Window (clock s) used until the leader's rotation rate is known."""

RATE_SPAN = 1.0
"""Clock seconds over which a robot's frame rate is counted."""


@dataclass(frozen=True)
class Window:
    """The sliding window H_i is measured over."""

    seconds: float
    source: str  # "leader" (one observed period), "option" (--window) or "fallback"
    t_start: float
    t_end: float


class SwarmState:
    """Newest state per robot and a ring of recent samples; thread-safe.

    ``ingest`` is the listener's (called with a batch of decoded frames);
    ``snapshot`` is the page's (called at its own rate from another thread).
    """

    def __init__(
        self,
        *,
        ttl: float,
        leader: int = 0,
        window: float | None = None,
        samples: int = DEFAULT_SAMPLES,
    ) -> None:
        self.ttl = float(ttl)
        self.leader = int(leader)
        self.fixed_window = window
        self._lock = threading.Lock()
        self._row_of = np.full(MAX_ID, -1, dtype=np.int64)
        self.ids: list[int] = []
        self._m = int(samples)
        self._alloc(16)
        self.frames = 0

    # -- storage -------------------------------------------------------------------

    def _alloc(self, rows: int) -> None:
        self._cap = rows
        self.t_sent = np.full(rows, np.nan)  # newest frame's sender time (clock s)
        self.t_rx = np.full(rows, np.nan)  # its arrival (the watcher's clock, s)
        self.heading = np.zeros(rows)
        self.x = np.zeros(rows)
        self.y = np.zeros(rows)
        self.count = np.zeros(rows, dtype=np.int64)
        self.ring_t = np.full((rows, self._m), np.nan)
        self.ring_h = np.zeros((rows, self._m))
        self.ring_rx = np.full((rows, self._m), np.nan)
        self.pos = np.zeros(rows, dtype=np.int64)  # next slot of each ring

    def _grow_rows(self, rows: int) -> None:
        old = (self.t_sent, self.t_rx, self.heading, self.x, self.y, self.count)
        rings = (self.ring_t, self.ring_h, self.ring_rx, self.pos)
        n = self._cap
        self._alloc(rows)
        for new, prev in zip(
            (self.t_sent, self.t_rx, self.heading, self.x, self.y, self.count), old, strict=True
        ):
            new[:n] = prev
        self.ring_t[:n], self.ring_h[:n], self.ring_rx[:n], self.pos[:n] = rings

    def _grow_samples(self, m: int) -> None:
        """Re-lay every ring chronologically in ``m`` slots (the newest ``m`` kept)."""
        order = self._chronological()
        keep = min(m, self._m)
        t, h, rx = (np.take_along_axis(a, order, axis=1)[:, -keep:] for a in
                    (self.ring_t, self.ring_h, self.ring_rx))  # fmt: skip
        self._m = m
        self.ring_t = np.full((self._cap, m), np.nan)
        self.ring_h = np.zeros((self._cap, m))
        self.ring_rx = np.full((self._cap, m), np.nan)
        self.ring_t[:, :keep], self.ring_h[:, :keep], self.ring_rx[:, :keep] = t, h, rx
        self.pos[:] = keep % m

    def _chronological(self) -> np.ndarray:
        """Per row, the ring's slot indices oldest first."""
        return (self.pos[:, None] + np.arange(self._m)[None, :]) % self._m

    def _rows(self, senders: np.ndarray) -> np.ndarray:
        rows = self._row_of[senders]
        if (rows < 0).any():
            for sender in np.unique(senders[rows < 0]).tolist():
                if len(self.ids) == self._cap:
                    self._grow_rows(2 * self._cap)
                self._row_of[sender] = len(self.ids)
                self.ids.append(int(sender))
            rows = self._row_of[senders]
        return rows

    def ingest(self, msgs: Sequence[StateMessage], t_rx: float | Sequence[float]) -> None:
        """Store a batch of decoded frames heard at ``t_rx`` (the watcher's clock, s)."""
        n = len(msgs)
        if not n:
            return
        senders = np.fromiter((m.sender for m in msgs), dtype=np.int64, count=n)
        t = np.fromiter((m.t_wall_ns for m in msgs), dtype=np.float64, count=n) * 1e-9
        h = np.fromiter((m.heading for m in msgs), dtype=np.float64, count=n)
        x = np.fromiter((m.x for m in msgs), dtype=np.float64, count=n)
        y = np.fromiter((m.y for m in msgs), dtype=np.float64, count=n)
        rx = np.broadcast_to(np.asarray(t_rx, dtype=np.float64), (n,))
        with self._lock:
            rows = self._rows(senders)
            # group the batch by robot, arrival order kept: each frame's rank in its group
            order = np.argsort(rows, kind="stable")
            srows = rows[order]
            first = np.r_[True, srows[1:] != srows[:-1]]
            starts = np.flatnonzero(first)
            group = np.cumsum(first) - 1
            rank = np.arange(n) - starts[group]
            slot = (self.pos[srows] + rank) % self._m
            self.ring_t[srows, slot] = t[order]
            self.ring_h[srows, slot] = h[order]
            self.ring_rx[srows, slot] = rx[order]
            ends = np.r_[starts[1:], n] - 1
            urows, counts = srows[starts], ends - starts + 1
            self.pos[urows] = (self.pos[urows] + counts) % self._m
            self.count[urows] += counts
            last = order[ends]
            self.t_sent[urows] = t[last]
            self.t_rx[urows] = rx[last]
            self.heading[urows] = h[last]
            self.x[urows] = x[last]
            self.y[urows] = y[last]
            self.frames += n

    # -- what the page shows ---------------------------------------------------------

    def snapshot(self, now: float) -> dict[str, Any]:
        """Everything the page and ``/api/state`` show, at the watcher's clock ``now``."""
        with self._lock:
            k = len(self.ids)
            ids = np.array(self.ids, dtype=np.int64)
            t_rx, heading = self.t_rx[:k].copy(), self.heading[:k].copy()
            x, y, count = self.x[:k].copy(), self.y[:k].copy(), self.count[:k].copy()
            order = self._chronological()[:k]
            ring_t = np.take_along_axis(self.ring_t[:k], order, axis=1)
            ring_h = np.take_along_axis(self.ring_h[:k], order, axis=1)
            ring_rx = np.take_along_axis(self.ring_rx[:k], order, axis=1)
            frames = self.frames
        age = now - t_rx
        seen = age <= self.ttl
        with np.errstate(invalid="ignore"):
            recent = np.sum(ring_rx > now - RATE_SPAN, axis=1)
        span = np.minimum(RATE_SPAN, np.maximum(now - np.nanmin(ring_rx, axis=1), 1e-9))
        rate = np.where(count > 0, recent / span, 0.0)
        lead = self._row_of[self.leader] if 0 <= self.leader < MAX_ID else -1
        lead = int(lead) if 0 <= lead < k else -1
        h_i, window, needed = self._response(ids, ring_t, ring_h, lead)
        if needed > self._m and self._m < MAX_SAMPLES:
            with self._lock:
                self._grow_samples(min(MAX_SAMPLES, 1 << (needed - 1).bit_length()))
        rel = None if lead < 0 else _wrap(heading - heading[lead])
        robots = []
        for j in np.argsort(ids).tolist():
            rid = int(ids[j])
            robots.append(
                {
                    "id": rid,
                    "heading": float(heading[j]),
                    "x": float(x[j]),
                    "y": float(y[j]),
                    "age": float(age[j]),
                    "rate": float(rate[j]),
                    "silent": not bool(seen[j]),
                    "leader": rid == self.leader,
                    "relative": None if rel is None or rid == self.leader else float(rel[j]),
                    "H": h_i.get(rid),
                }
            )
        values = list(h_i.values())
        h2 = float(sum(v * v for v in values))
        return {
            "t": now,
            "ttl": self.ttl,
            "leader": self.leader,
            "robots_seen": int(seen.sum()),
            "robots_known": k,
            "frames": frames,
            "H_i": {str(r): v for r, v in sorted(h_i.items())},
            "H2": h2 if values else None,
            "N": len(values),
            "h2n": h2 / len(values) if values else None,
            "window": None if window is None else window.__dict__,
            "robots": robots,
        }

    def period(self, t: np.ndarray, h: np.ndarray) -> float | None:
        """The leader's period from its samples (clock s), or None if not known yet."""
        ok = ~np.isnan(t)
        if ok.sum() < 3:
            return None
        tt, hh = t[ok], np.unwrap(h[ok])
        if tt[-1] - tt[0] <= 0:
            return None
        omega = float(np.polyfit(tt - tt[-1], hh, 1)[0])
        return 2 * math.pi / abs(omega) if abs(omega) > 1e-6 else None

    def _response(
        self, ids: np.ndarray, ring_t: np.ndarray, ring_h: np.ndarray, lead: int
    ) -> tuple[dict[int, float], Window | None, int]:
        """H_i of every follower over the window, the window, and the samples it needs."""
        if lead < 0:
            return {}, None, 0
        lt, lh = ring_t[lead], ring_h[lead]
        ok = ~np.isnan(lt)
        if ok.sum() < 2:
            return {}, None, 0
        lt, lh = lt[ok], np.unwrap(lh[ok])
        if self.fixed_window is not None:
            seconds, source = float(self.fixed_window), "option"
        else:
            found = self.period(lt, lh)
            seconds, source = (found, "leader") if found else (FALLBACK_WINDOW, "fallback")
        t1 = float(lt[-1])
        t0 = t1 - seconds
        # samples a window holds at the leader's rate (plus a margin), for the ring's size
        rate = (len(lt) - 1) / max(lt[-1] - lt[0], 1e-9)
        needed = math.ceil(1.25 * seconds * rate) + 2
        rows = np.array([j for j in range(len(ids)) if j != lead], dtype=np.int64)
        if not len(rows):
            return {}, Window(seconds, source, t0, t1), needed
        ft, fh = ring_t[rows], ring_h[rows]
        # inside the window, and where the leader's heading is known (no extrapolation)
        with np.errstate(invalid="ignore"):
            inside = (ft >= max(t0, float(lt[0]))) & (ft <= t1)
        lead_at = np.interp(np.where(inside, ft, t1), lt, lh)
        c = np.cos(fh - lead_at)
        pair = inside[:, 1:] & inside[:, :-1]
        dt = np.where(pair, np.diff(np.where(inside, ft, 0.0), axis=1), 0.0)
        integral = np.sum(0.5 * (c[:, 1:] + c[:, :-1]) * dt, axis=1)
        span = np.sum(dt, axis=1)
        h_i = {
            int(ids[r]): float(integral[j] / span[j])
            for j, r in enumerate(rows.tolist())
            if span[j] > 0
        }
        return h_i, Window(seconds, source, t0, t1), needed


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


__all__ = ["FALLBACK_WINDOW", "SwarmState", "Window"]

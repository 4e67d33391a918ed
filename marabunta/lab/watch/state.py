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
    coverage: float = 0.0
    """The least share of the window any follower's samples span (below 1 while the
    watcher has heard less than a window, or a follower was silent in it)."""


class SwarmState:
    """Newest state per robot and a ring of recent samples; thread-safe.

    ``ingest`` is the listener's (called with a batch of decoded frames);
    ``snapshot`` is the page's (called at its own rate from another thread).  Each
    follower sample's cos(θ_i − θ_L) and its trapezoid segment (from the robot's
    previous sample) are computed once, at the first snapshot after the leader has been
    heard past it; a snapshot then sums the segments inside the window.
    """

    # per robot (one row each), allocated by _alloc
    t_rx: np.ndarray
    heading: np.ndarray
    x: np.ndarray
    y: np.ndarray
    last_c: np.ndarray
    last_t: np.ndarray
    tot_int: np.ndarray
    tot_span: np.ndarray
    count: np.ndarray
    done: np.ndarray
    # per robot and sample slot
    ring_t: np.ndarray
    ring_h: np.ndarray
    ring_tprev: np.ndarray
    ring_int0: np.ndarray
    ring_int1: np.ndarray
    ring_span0: np.ndarray
    ring_span1: np.ndarray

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
        self._cap = 0
        self._alloc(16)
        self.frames = 0
        self._counts: list[tuple[float, np.ndarray]] = []  # (now, count) of recent snapshots

    # -- storage -------------------------------------------------------------------

    _RING = ("ring_t", "ring_h", "ring_tprev", "ring_int0", "ring_int1", "ring_span0",
             "ring_span1")  # fmt: skip

    def _alloc(self, rows: int) -> None:
        """Room for ``rows`` robots (what is stored is kept)."""
        old = self._cap
        fresh: dict[str, np.ndarray] = {
            "t_rx": np.full(rows, np.nan),  # newest frame's arrival (the watcher's clock, s)
            "heading": np.zeros(rows),
            "x": np.zeros(rows),
            "y": np.zeros(rows),
            "last_c": np.full(rows, np.nan),  # cos(θ_i − θ_L) of the last sample computed
            "last_t": np.full(rows, np.nan),  # and its time
            "tot_int": np.zeros(rows),  # sum of every segment computed (the integral)
            "tot_span": np.zeros(rows),  # and of their lengths
            "count": np.zeros(rows, dtype=np.int64),  # samples ever stored (slot = i % m)
            "done": np.zeros(rows, dtype=np.int64),  # samples whose segment is computed
            "ring_t": np.full((rows, self._m), np.nan),  # sender time (clock s)
            "ring_h": np.zeros((rows, self._m)),
            # the trapezoid segment ending at each sample: where it begins, and the running
            # sums of the integral and the span before and after it (a window's sum is then
            # the difference of two of them, found by bisection: no pass over the rings)
            "ring_tprev": np.full((rows, self._m), np.nan),
            "ring_int0": np.zeros((rows, self._m)),
            "ring_int1": np.zeros((rows, self._m)),
            "ring_span0": np.zeros((rows, self._m)),
            "ring_span1": np.zeros((rows, self._m)),
        }
        for name, array in fresh.items():
            if old:
                array[:old] = getattr(self, name)
            setattr(self, name, array)
        self._cap = rows

    def _grow_samples(self, m: int) -> None:
        """Re-lay every ring in ``m`` slots: sample i stays at slot i % m (newest kept)."""
        old_m, rows = self._m, self._cap
        idx = self.count[:, None] - min(old_m, m) + np.arange(min(old_m, m))[None, :]
        ok = idx >= 0
        r = np.broadcast_to(np.arange(rows)[:, None], idx.shape)[ok]
        src, dst = idx[ok] % old_m, idx[ok] % m
        for name in self._RING:
            old = getattr(self, name)
            new = (
                np.full((rows, m), np.nan)
                if name in ("ring_t", "ring_tprev")
                else np.zeros((rows, m))
            )
            new[r, dst] = old[r, src]
            setattr(self, name, new)
        self._m = m
        self.done = np.maximum(self.done, self.count - m)

    def _rows(self, senders: np.ndarray) -> np.ndarray:
        rows = self._row_of[senders]
        if (rows < 0).any():
            for sender in np.unique(senders[rows < 0]).tolist():
                if len(self.ids) == self._cap:
                    self._alloc(2 * self._cap)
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
            rank = np.arange(n) - starts[np.cumsum(first) - 1]
            slot = (self.count[srows] + rank) % self._m
            self.ring_t[srows, slot] = t[order]
            self.ring_h[srows, slot] = h[order]
            ends = np.r_[starts[1:], n] - 1
            urows = srows[starts]
            self.count[urows] += ends - starts + 1
            last = order[ends]
            self.t_rx[urows] = rx[last]
            self.heading[urows] = h[last]
            self.x[urows] = x[last]
            self.y[urows] = y[last]
            self.frames += n

    # -- what the page shows ---------------------------------------------------------

    def _leader_samples(self, lead: int) -> tuple[np.ndarray, np.ndarray]:
        """The leader's samples held, oldest first, heading unwrapped."""
        k = min(int(self.count[lead]), self._m)
        idx = (self.count[lead] - k + np.arange(k)) % self._m
        return self.ring_t[lead, idx], np.unwrap(self.ring_h[lead, idx])

    def _advance(self, lead: int, lt: np.ndarray, lh: np.ndarray) -> None:
        """cos(θ_i − θ_L) and the trapezoid segment of every follower sample not yet done
        that the leader's samples reach (interpolated, never extrapolated)."""
        rows = np.flatnonzero(self.count[: len(self.ids)] > self.done[: len(self.ids)])
        rows = rows[rows != lead]
        if not len(rows):
            return
        self.done[rows] = np.maximum(self.done[rows], self.count[rows] - self._m)
        pend = self.count[rows] - self.done[rows]
        r = np.repeat(rows, pend)
        starts = np.r_[0, np.cumsum(pend)[:-1]]
        i = self.done[r] + np.arange(len(r)) - np.repeat(starts, pend)
        slot = i % self._m
        t = self.ring_t[r, slot]
        ready = t <= lt[-1]  # a prefix of each robot's pending samples (times rise)
        r, slot, t, i = r[ready], slot[ready], t[ready], i[ready]
        if not len(r):
            return
        c = np.where(t >= lt[0], np.cos(self.ring_h[r, slot] - np.interp(t, lt, lh)), np.nan)
        same = np.r_[False, r[1:] == r[:-1]]  # the previous sample is in this batch
        prev_c = np.where(same, np.r_[np.nan, c[:-1]], self.last_c[r])
        prev_t = np.where(same, np.r_[np.nan, t[:-1]], self.last_t[r])
        seg = 0.5 * (c + prev_c) * (t - prev_t)  # NaN if either end is unknown
        good = ~np.isnan(seg)
        seg = np.where(good, seg, 0.0)
        length = np.where(good, t - prev_t, 0.0)
        first = ~same
        base_int = np.repeat(self.tot_int[r[first]], np.diff(np.r_[np.flatnonzero(first), len(r)]))
        base_span = np.repeat(
            self.tot_span[r[first]], np.diff(np.r_[np.flatnonzero(first), len(r)])
        )
        cum_int, cum_span = _group_cumsum(seg, first), _group_cumsum(length, first)
        self.ring_tprev[r, slot] = prev_t
        self.ring_int1[r, slot] = base_int + cum_int
        self.ring_int0[r, slot] = base_int + cum_int - seg
        self.ring_span1[r, slot] = base_span + cum_span
        self.ring_span0[r, slot] = base_span + cum_span - length
        end = np.r_[r[1:] != r[:-1], True]
        self.last_c[r[end]], self.last_t[r[end]] = c[end], t[end]
        self.tot_int[r[end]] = base_int[end] + cum_int[end]
        self.tot_span[r[end]] = base_span[end] + cum_span[end]
        self.done[r[end]] = i[end] + 1

    def snapshot(self, now: float) -> dict[str, Any]:
        """Everything the page and ``/api/state`` show, at the watcher's clock ``now``."""
        with self._lock:
            k = len(self.ids)
            ids = np.array(self.ids, dtype=np.int64)
            lead = int(self._row_of[self.leader]) if 0 <= self.leader < MAX_ID else -1
            h_i, window, needed = self._response(ids, lead)
            if needed > self._m and self._m < MAX_SAMPLES:
                self._grow_samples(min(MAX_SAMPLES, 1 << (needed - 1).bit_length()))
            t_rx, heading = self.t_rx[:k].copy(), self.heading[:k].copy()
            x, y = self.x[:k].copy(), self.y[:k].copy()
            count = self.count[:k].copy()
            frames = self.frames
        age = now - t_rx
        seen = age <= self.ttl
        rate = self._rates(now, count)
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

    def _rates(self, now: float, count: np.ndarray) -> np.ndarray:
        """Frames a second of each robot over the last :data:`RATE_SPAN` s (from the counts
        of earlier snapshots; 0 until there is one)."""
        hist = self._counts
        hist.append((now, count))
        while len(hist) > 2 and hist[1][0] <= now - RATE_SPAN:
            hist.pop(0)
        then, old = hist[0]
        if now <= then:
            return np.zeros(len(count))
        before = np.zeros(len(count), dtype=np.int64)
        before[: len(old)] = old[: len(count)]
        return (count - before) / (now - then)

    def period(self, t: np.ndarray, h: np.ndarray) -> float | None:
        """The leader's period (clock s) from its samples (heading unwrapped), if known."""
        if len(t) < 3 or t[-1] - t[0] <= 0:
            return None
        omega = float(np.polyfit(t - t[-1], h, 1)[0])
        return 2 * math.pi / abs(omega) if abs(omega) > 1e-6 else None

    def _response(self, ids: np.ndarray, lead: int) -> tuple[dict[int, float], Window | None, int]:
        """H_i of every follower over the window, the window, and the samples it needs."""
        if lead < 0 or self.count[lead] < 2:
            return {}, None, 0
        lt, lh = self._leader_samples(lead)
        self._advance(lead, lt, lh)
        if self.fixed_window is not None:
            seconds, source = float(self.fixed_window), "option"
        else:
            found = self.period(lt, lh)
            seconds, source = (found, "leader") if found else (FALLBACK_WINDOW, "fallback")
        t1 = float(lt[-1])
        t0 = t1 - seconds
        # samples a window holds at the leader's rate (plus a margin), for the ring's size
        rate = (len(lt) - 1) / max(float(lt[-1] - lt[0]), 1e-9)
        needed = math.ceil(1.25 * seconds * rate) + 2
        k = len(ids)
        lo = np.maximum(self.count[:k] - self._m, 0)
        done = np.maximum(self.done[:k], lo)
        m = self._m
        rows = np.arange(k)
        # the first computed segment of each robot that begins inside the window
        a, b = lo.copy(), done.copy()
        while (open_ := a < b).any():
            mid = (a + b) // 2
            tp = self.ring_tprev[rows, mid % m]
            inside = open_ & (tp >= t0)  # a NaN (a robot's first sample) is outside
            b = np.where(inside, mid, b)
            a = np.where(open_ & ~inside, mid + 1, a)
        has = a < done
        j, last = a[has] % m, (done[has] - 1) % m
        r = rows[has]
        integral = self.ring_int1[r, last] - self.ring_int0[r, j]
        span = self.ring_span1[r, last] - self.ring_span0[r, j]
        h_i = {
            int(ids[q]): float(integral[n] / span[n])
            for n, q in enumerate(r.tolist())
            if span[n] > 0 and q != lead
        }
        spans = [float(span[n]) for n, q in enumerate(r.tolist()) if q != lead]
        coverage = min(spans) / seconds if spans and seconds > 0 else 0.0
        return h_i, Window(seconds, source, t0, t1, coverage), needed


def _group_cumsum(values: np.ndarray, first: np.ndarray) -> np.ndarray:
    """Running sums of ``values`` that restart wherever ``first`` is True."""
    total = np.cumsum(values)
    starts = np.flatnonzero(first)
    offset = np.r_[0.0, total[starts[1:] - 1]] if len(starts) else np.zeros(0)
    return total - np.repeat(offset, np.diff(np.r_[starts, len(values)]))


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


__all__ = ["FALLBACK_WINDOW", "SwarmState", "Window"]

"""Clock offsets between robots, estimated from their logs (NTP-style, no extra traffic).

Every ``rx`` record pairs the sender's wall clock at send (``t_sent``) with the
receiver's wall clock at arrival (``t_wall``).  With o_i the offset of robot i's
clock from the reference and d ≥ 0 the transmission delay,

    t_wall − t_sent = o_i − o_j + d        (robot i hearing robot j).

The smallest difference over many frames, m_ij = min(t_wall − t_sent), sheds the
queueing and leaves the minimal delay d_min.  Assuming the minimal delay is the
same both ways, o_i − o_j = (m_ij − m_ji) / 2 for every pair that heard each
other, and the offsets follow by least squares over all such pairs, with the
leader's clock as the reference (o_leader = 0).  The residual of that fit bounds
how asymmetric the links were.

Clocks also drift (crystals differ by tens of ppm; a board between two chrony
updates drifts more).  :func:`estimate_clock_models` fits o_i(t) = a_i + b_i (t − t0)
instead: the minima are taken per time window (``window`` seconds), and for a
pair whose minimum frames arrived at t₁ (i hearing j) and t₂ (j hearing i),

    (m_ij − m_ji) / 2 = o_i(t̄) − o_j(t̄),   t̄ = (t₁ + t₂) / 2,

exactly for linear drift; the a_i and b_i follow by least squares over every
pair and window, with the reference's a = b = 0.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Offsets:
    """Estimated clock offsets (s, robot clock minus reference) and their quality."""

    offsets: dict[int, float]
    reference: int
    pairs: int  # robot pairs that heard each other both ways
    rms_residual: float  # s; how well one offset per robot explains every pair
    unresolved: tuple[int, ...] = ()  # robots with no two-way pair to the reference
    drift: dict[int, float] = field(default_factory=dict)  # b_i, s/s (empty: constant model)
    t0: float = 0.0  # the time the offsets are quoted at (o_i(t0) = offsets[i])
    windows: int = 0  # pair-windows used by the drift model

    def at(self, robot: int, t: np.ndarray | float) -> np.ndarray | float:
        """o_i(t): robot ``robot``'s clock minus the reference's at time ``t``."""
        return self.offsets[robot] + self.drift.get(robot, 0.0) * (np.asarray(t) - self.t0)

    def to_reference(self, robot: int, t_local: np.ndarray) -> np.ndarray:
        """Times read on ``robot``'s clock, on the reference clock (t = t_local − o(t))."""
        t = np.asarray(t_local, dtype=float)
        first = t - self.at(robot, t)
        return t - self.at(robot, first)  # o evaluated at the reference time


def min_delays(
    rx: Mapping[int, Mapping[int, tuple[np.ndarray, np.ndarray]]],
) -> dict[tuple[int, int], float]:
    """m_ij = min(t_wall − t_sent), receiver i, sender j, from ``rx[i][j] = (t_sent, t_wall)``."""
    out: dict[tuple[int, int], float] = {}
    for i, by_sender in rx.items():
        for j, (t_sent, t_wall) in by_sender.items():
            if len(t_sent):
                out[(i, j)] = float(np.min(np.asarray(t_wall) - np.asarray(t_sent)))
    return out


def estimate_offsets(
    rx: Mapping[int, Mapping[int, tuple[np.ndarray, np.ndarray]]],
    robots: list[int],
    reference: int,
) -> Offsets:
    """Least-squares clock offsets of ``robots`` from their received-frame timings."""
    m = min_delays(rx)
    pairs = sorted({tuple(sorted(p)) for p in m if (p[1], p[0]) in m and p[0] != p[1]})
    index = {r: n for n, r in enumerate(robots)}
    rows, rhs = [], []
    for i, j in pairs:
        row = np.zeros(len(robots))
        row[index[i]], row[index[j]] = 1.0, -1.0
        rows.append(row)
        rhs.append(0.5 * (m[(i, j)] - m[(j, i)]))
    # reachability of the reference through two-way pairs
    linked = {reference}
    grew = True
    while grew:
        grew = False
        for i, j in pairs:
            if (i in linked) != (j in linked):
                linked |= {i, j}
                grew = True
    unresolved = tuple(r for r in robots if r not in linked)
    anchor = np.zeros(len(robots))
    anchor[index[reference]] = 1.0
    a = np.array([*rows, anchor]) if rows else anchor[None, :]
    b = np.array([*rhs, 0.0])
    sol, *_ = np.linalg.lstsq(a, b, rcond=None)
    resid = a[:-1] @ sol - b[:-1] if rows else np.zeros(0)
    offsets = {r: (0.0 if r in unresolved else float(sol[index[r]])) for r in robots}
    if unresolved:
        log.warning(
            "no two-way frames link robots %s to the reference; offsets left at 0", list(unresolved)
        )
    rms = float(np.sqrt(np.mean(resid**2))) if resid.size else 0.0
    return Offsets(offsets, reference, len(pairs), rms, unresolved)


def _linked(pairs: list[tuple[int, int]], reference: int) -> set[int]:
    linked = {reference}
    grew = True
    while grew:
        grew = False
        for i, j in pairs:
            if (i in linked) != (j in linked):
                linked |= {i, j}
                grew = True
    return linked


def windowed_minima(
    t_sent: np.ndarray, t_wall: np.ndarray, edges: np.ndarray
) -> dict[int, tuple[float, float]]:
    """Per window b of ``edges``: (min(t_wall − t_sent), t_wall of that frame)."""
    t_sent, t_wall = np.asarray(t_sent, float), np.asarray(t_wall, float)
    which = np.searchsorted(edges, t_wall, side="right") - 1
    diff = t_wall - t_sent
    out: dict[int, tuple[float, float]] = {}
    for b in np.unique(which):
        if b < 0 or b >= len(edges) - 1:
            continue
        sel = np.flatnonzero(which == b)
        k = sel[np.argmin(diff[sel])]
        out[int(b)] = (float(diff[k]), float(t_wall[k]))
    return out


def estimate_clock_models(
    rx: Mapping[int, Mapping[int, tuple[np.ndarray, np.ndarray]]],
    robots: list[int],
    reference: int,
    window: float = 10.0,
    min_frames: int = 5,
    frames: Mapping[int, Mapping[int, np.ndarray]] | None = None,
) -> Offsets:
    """Offsets and drifts o_i(t) = a_i + b_i (t − t0) of ``robots`` (module docstring).

    ``window``: seconds per minimum (long enough for several frames per pair, short
    enough that drift within it is small); windows with fewer than ``min_frames``
    frames are skipped.  ``frames[i][j]``, if given, says how many frames each entry
    of ``rx[i][j]`` stands for: a log's ``rxs`` summary is one entry (its frame of
    least delay) for ``n`` frames, and counting it as one would skip windows that
    hold hundreds of frames.  With fewer than two windows the drift is not
    identifiable and this falls back to :func:`estimate_offsets`.
    """
    times = [np.asarray(tw, float) for by in rx.values() for (_ts, tw) in by.values() if len(tw)]
    if not times:
        return estimate_offsets(rx, robots, reference)
    lo = min(float(t.min()) for t in times)
    hi = max(float(t.max()) for t in times)
    n_win = max(1, math.ceil((hi - lo) / window))
    if n_win < 2:
        return estimate_offsets(rx, robots, reference)
    edges = lo + window * np.arange(n_win + 1)
    edges[-1] = max(edges[-1], hi) + 1e-9
    minima: dict[tuple[int, int], dict[int, tuple[float, float]]] = {}
    for i, by_sender in rx.items():
        for j, (t_sent, t_wall) in by_sender.items():
            if i == j or len(t_sent) == 0:
                continue
            weights = (frames or {}).get(i, {}).get(j)
            if weights is not None and len(weights) != len(t_wall):
                raise ValueError(
                    f"frames[{i}][{j}] has {len(weights)} counts for {len(t_wall)} entries"
                )
            counts = np.bincount(
                np.clip(np.searchsorted(edges, np.asarray(t_wall), side="right") - 1, 0, n_win - 1),
                weights=weights,
                minlength=n_win,
            )
            m = windowed_minima(t_sent, t_wall, edges)
            minima[(i, j)] = {b: v for b, v in m.items() if counts[b] >= min_frames}
    t0 = 0.5 * (lo + hi)
    index = {r: n for n, r in enumerate(robots)}
    n = len(robots)
    rows, rhs = [], []
    pairs = sorted({tuple(sorted(p)) for p in minima if (p[1], p[0]) in minima})
    used_pairs = []
    for i, j in pairs:
        common = set(minima[(i, j)]) & set(minima[(j, i)])
        if common:
            used_pairs.append((i, j))
        for b in sorted(common):
            (m_ij, t1), (m_ji, t2) = minima[(i, j)][b], minima[(j, i)][b]
            tc = 0.5 * (t1 + t2) - t0
            row = np.zeros(2 * n)
            row[index[i]], row[index[j]] = 1.0, -1.0
            row[n + index[i]], row[n + index[j]] = tc, -tc
            rows.append(row)
            rhs.append(0.5 * (m_ij - m_ji))
    linked = _linked(used_pairs, reference)
    unresolved = tuple(r for r in robots if r not in linked)
    anchor_a, anchor_b = np.zeros(2 * n), np.zeros(2 * n)
    anchor_a[index[reference]] = 1.0
    anchor_b[n + index[reference]] = 1.0
    a = np.array([*rows, anchor_a, anchor_b])
    y = np.array([*rhs, 0.0, 0.0])
    sol, *_ = np.linalg.lstsq(a, y, rcond=None)
    resid = a[:-2] @ sol - y[:-2] if rows else np.zeros(0)
    offsets = {r: (0.0 if r in unresolved else float(sol[index[r]])) for r in robots}
    drift = {r: (0.0 if r in unresolved else float(sol[n + index[r]])) for r in robots}
    if unresolved:
        log.warning(
            "no two-way frames link robots %s to the reference; left at 0", list(unresolved)
        )
    rms = float(np.sqrt(np.mean(resid**2))) if resid.size else 0.0
    return Offsets(offsets, reference, len(used_pairs), rms, unresolved, drift, t0, len(rows))

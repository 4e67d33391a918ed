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
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass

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

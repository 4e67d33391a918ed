"""H²/N of a ring that follows a leader whose pace changes (a schedule), numpy only.

The leader turns at f_j Hz for d_j s, step after step (``leader.schedule``,
docs/schedule.md).  The ring's degree is fixed, or changes per step (the adaptive rule,
k*(f_j) of each step); a change of degree takes effect ``switch_delay`` s after the
change of pace it answers, so the degree in force at time t is the one of the step
that was running at t − delay (the first step's before the window: the settle ran
there).  Cutting the window at every change of pace and of degree gives *pieces*
p of (frequency f_p, degree k_p, duration d_p).

The measured H_i = (1/T) ∫ cos φ_i dt is linear in time, so it is the
duration-weighted mean of its value over each piece:

    H_i = Σ_p (d_p / T) H_i^p,        H²/N = (1/N) Σ_i H_i²,

and H²/N is **not** the weighted mean of each piece's H²/N (squares of means are not
means of squares: a follower that is ahead in one piece and behind in the next loses
more).  Two readings of H_i^p:

* ``transient=False`` (the steady combination): H_i^p is the settled response of the
  ring k_p at f_p over d_p (:func:`phase_lock.phase_locked`, metric "phase"; the
  linearisation cos(x τ̂_i), metric "ramp").  Each switch's transient is neglected:
  it lasts a few 1/λ_min of model time (λ_min the slowest rate of I − P_F), short
  against the steps this is meant for.
* ``transient=True``: the lags are integrated through the pieces one after another,
  from the settled lags of the first piece, so each switch's transient is in H_i^p.
  The same Dormand–Prince integrator as :mod:`phase_lock`; checked against a direct
  simulation of the consensus ODE in tests/test_schedule_theory.py.

Model time is s = t / (1/ω0 + τ) and x_p = 2π f_p (1/ω0 + τ), as for one frequency
(:func:`predict.model_frequency`).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from marabunta.model import phase_lock, predict, ring_response

FloatArray = NDArray[np.float64]

METRICS = ("phase", "ramp")

__all__ = [
    "METRICS",
    "Piece",
    "SchedulePrediction",
    "adaptive_ks",
    "pieces",
    "predict_schedule",
]


@dataclass(frozen=True)
class Piece:
    """A stretch of the window at one leader frequency (Hz) and one ring degree."""

    frequency: float
    k: int
    duration: float  # s
    step: int = 0  # which step of the window (0, 1, ... over every cycle) it belongs to


@dataclass
class SchedulePrediction:
    """Predicted H_i (followers in ring order from the leader) and H²/N over the window."""

    h2n: float
    H_i: FloatArray
    pieces: list[Piece]
    #: each piece's own H²/N (its H_i^p alone), for the record
    piece_h2n: list[float] = field(default_factory=list)
    #: the duration-weighted mean over the steps of each step's own H²/N (each step
    #: measured as a window of its own: what a change of k can win, docs/schedule.md)
    h2n_steps: float = math.nan
    transient: bool = False
    metric: str = "phase"

    def to_json(self) -> dict[str, Any]:
        return {
            "H2_over_N": self.h2n,
            "H2_over_N_steps": self.h2n_steps,
            "H_i": [float(v) for v in self.H_i],
            "metric": self.metric,
            "transient": self.transient,
            "pieces": [
                {"frequency_hz": p.frequency, "k": p.k, "duration": p.duration, "H2_over_N": h}
                for p, h in zip(self.pieces, self.piece_h2n, strict=True)
            ],
        }


def _steps(schedule: Any) -> list[tuple[float, float]]:
    """(frequency, duration) pairs from pairs or a :class:`LeaderSchedule`."""
    steps = getattr(schedule, "steps", schedule)
    out = [(float(f), float(d)) for f, d in steps]
    if not out:
        raise ValueError("a schedule needs at least one step")
    for f, d in out:
        if not (f > 0 and d > 0 and math.isfinite(f) and math.isfinite(d)):
            raise ValueError(f"every step needs frequency > 0 and duration > 0, got {f}, {d}")
    return out


def pieces(
    schedule: Any, ks: int | Sequence[int], switch_delay: float = 0.0, cycles: int = 1
) -> list[Piece]:
    """The window's pieces: ``cycles`` passes of ``schedule``, the degree of step j
    (``ks[j]``, or one int for every step) in force from ``switch_delay`` s after step j
    begins until the same delay after the next begins; before the window, the first
    step's degree (the settle ran at the first step)."""
    steps = _steps(schedule)
    k_list = [int(ks)] * len(steps) if isinstance(ks, (int, np.integer)) else [int(k) for k in ks]
    if len(k_list) != len(steps):
        raise ValueError(f"need one k per step ({len(steps)}), got {len(k_list)}")
    if not switch_delay >= 0:
        raise ValueError(f"switch_delay must be >= 0, got {switch_delay}")
    if int(cycles) != cycles or cycles < 1:
        raise ValueError(f"cycles must be a positive integer, got {cycles}")
    freqs, degrees, starts = [], [], [0.0]
    for _ in range(int(cycles)):
        for (f, d), k in zip(steps, k_list, strict=True):
            freqs.append(f)
            degrees.append(k)
            starts.append(starts[-1] + d)
    total = starts[-1]

    def step_at(t: float) -> int:
        return max(0, min(int(np.searchsorted(starts, t, side="right")) - 1, len(freqs) - 1))

    cuts = sorted({*starts, *(s + switch_delay for s in starts[1:-1] if s + switch_delay < total)})
    out: list[Piece] = []
    for a, b in itertools.pairwise(cuts):
        if b - a <= 1e-12 * total:
            continue
        mid = 0.5 * (a + b)
        j = step_at(mid)
        k = degrees[step_at(mid - switch_delay)] if mid - switch_delay >= 0 else degrees[0]
        if out and out[-1].step == j and out[-1].k == k:
            out[-1] = Piece(freqs[j], k, out[-1].duration + (b - a), j)
        else:
            out.append(Piece(freqs[j], k, b - a, j))
    return out


def adaptive_ks(
    n_followers: int,
    frequencies: Sequence[float],
    omega0: float,
    latency: float = 0.0,
    metric: str = "phase",
    ks: Sequence[int] | None = None,
) -> list[int]:
    """k*(f) for each frequency: the even degree of ``ks`` (default 2..N) with the
    largest predicted H²/N (:func:`predict.ring_h2n_by_degree`, settled; ties: the
    smallest k)."""
    cand = np.asarray(ks if ks is not None else range(2, n_followers + 1, 2), dtype=np.int64)
    out = []
    memo: dict[float, int] = {}
    for f in frequencies:
        if f not in memo:
            h = predict.ring_h2n_by_degree(n_followers, cand, f, omega0, metric, latency)
            memo[f] = int(cand[int(np.argmax(h))])
        out.append(memo[f])
    return out


def _network(n_followers: int, k: int) -> FloatArray:
    return ring_response.ring_adjacency(n_followers, int(k))


def _steady(n_followers: int, piece: Piece, scale: float, metric: str) -> FloatArray:
    a = _network(n_followers, piece.k)
    x = 2.0 * math.pi * piece.frequency * scale
    if metric == "ramp":
        tau_hat = phase_lock.lag_profile(a, 0)[0]
        return np.asarray(np.cos(x * tau_hat), dtype=np.float64)
    return phase_lock.phase_locked(a, 0, x, piece.duration / scale)


def _rhs(n_followers: int, k: int, x: float, metric: str) -> Any:
    """dφ/ds of the followers' lags (leader's lag 0) for ring k at model frequency x."""
    a = _network(n_followers, k)
    if metric == "ramp":
        deg = a.sum(axis=1)
        p = a / deg[:, None]
        lap = np.eye(n_followers) - p[1:, 1:]
        return lambda phi: x - lap @ phi
    drive = phase_lock._Drive(a[None], np.arange(1, n_followers + 1))
    return lambda phi: x - drive(phi[None])[0]


def _settled_lags(n_followers: int, piece: Piece, scale: float, metric: str) -> FloatArray:
    """The lags after a long settle at the first piece, from aligned headings."""
    a = _network(n_followers, piece.k)
    x = 2.0 * math.pi * piece.frequency * scale
    tau_hat, lam, _ = phase_lock.lag_profile(a, 0)
    if metric == "ramp":
        return np.asarray(x * tau_hat, dtype=np.float64)
    f = _rhs(n_followers, piece.k, x, metric)
    return phase_lock.dopri5(f, np.zeros(n_followers), phase_lock.RELAX_TIMES / float(np.min(lam)))


def predict_schedule(
    n_followers: int,
    schedule: Any,
    k: int | Sequence[int] | str,
    omega0: float,
    latency: float = 0.0,
    switch_delay: float = 0.0,
    *,
    cycles: int = 1,
    metric: str = "phase",
    transient: bool = False,
    adaptive_metric: str = "phase",
) -> SchedulePrediction:
    """Predicted H²/N of a ring of ``n_followers`` over ``cycles`` passes of ``schedule``.

    ``schedule``: (frequency Hz, duration s) pairs or a
    :class:`~marabunta.behaviour.leader.LeaderSchedule`; ``k``: one even degree, one per
    step, or ``"adaptive"`` (:func:`adaptive_ks` of each step's frequency, by
    ``adaptive_metric``); ``omega0`` (rad/s) and ``latency`` τ (s) as for one frequency
    (:func:`predict.ring_h2n_by_degree`); ``switch_delay`` (s): how long after a change
    of pace the old degree still applies.  See the module docstring for the
    combination and ``transient``.
    """
    if metric not in METRICS:
        raise ValueError(f"metric must be one of {', '.join(METRICS)}, got {metric!r}")
    if not omega0 > 0 or not latency >= 0:
        raise ValueError(f"need omega0 > 0 and latency >= 0, got {omega0}, {latency}")
    steps = _steps(schedule)
    if isinstance(k, str):
        if k != "adaptive":
            raise ValueError(f"k must be an even integer, a list of them or adaptive, got {k!r}")
        ks: int | list[int] = adaptive_ks(
            n_followers, [f for f, _ in steps], omega0, latency, adaptive_metric
        )
    else:
        ks = k if isinstance(k, (int, np.integer)) else list(k)
    for kk in [ks] if isinstance(ks, (int, np.integer)) else ks:
        ring_response.check_ring(n_followers, kk)
    parts = pieces(steps, ks, switch_delay, cycles)
    scale = 1.0 / omega0 + latency
    total = sum(p.duration for p in parts)
    per_piece: list[FloatArray] = []
    if not transient:
        memo: dict[tuple[float, int, float], FloatArray] = {}
        for p in parts:
            key = (p.frequency, p.k, p.duration)
            if key not in memo:
                memo[key] = _steady(n_followers, p, scale, metric)
            per_piece.append(memo[key])
    else:
        phi = _settled_lags(n_followers, Piece(steps[0][0], parts[0].k, 1.0), scale, metric)
        m = n_followers
        for p in parts:
            x = 2.0 * math.pi * p.frequency * scale
            f = _rhs(n_followers, p.k, x, metric)

            def aug(y: FloatArray, f: Any = f) -> FloatArray:
                return np.concatenate([f(y[:m]), np.cos(y[:m])])

            span = p.duration / scale
            y = phase_lock.dopri5(aug, np.concatenate([phi, np.zeros(m)]), span)
            phi = y[:m]
            per_piece.append(y[m:] / span)
    h = np.zeros(n_followers)
    by_step: dict[int, tuple[float, FloatArray]] = {}
    for p, hp in zip(parts, per_piece, strict=True):
        h += (p.duration / total) * hp
        d, acc = by_step.get(p.step, (0.0, np.zeros(n_followers)))
        by_step[p.step] = (d + p.duration, acc + p.duration * hp)
    steps_h2n = sum(d / total * float((a / d) @ (a / d)) / n_followers for d, a in by_step.values())
    return SchedulePrediction(
        h2n_steps=steps_h2n,
        h2n=float(h @ h) / n_followers,
        H_i=h,
        pieces=parts,
        piece_h2n=[float(hp @ hp) / n_followers for hp in per_piece],
        transient=transient,
        metric=metric,
    )

"""``network: {kind: ring, k: adaptive}``: a follower rewires its ring to the time-scale it sees.

Three pieces, robot side, numpy only (the theory is :mod:`marabunta.model.predict`):

* :class:`RateEstimator`: the frequency f̂ (Hz) of what a follower follows, from the
  headings of every robot it hears (the radio is a broadcast medium: the leader's among
  them whenever it is in range, ring neighbour or not; no follower is told the leader's
  frequency or schedule);
* :func:`ring_k_bands`: the theory's k*(f) for this swarm as bands of frequency, computed
  once at start-up (the per-tick decision is then a table look-up);
* :class:`DegreeSwitch`: the hysteresis that turns f̂ into a new degree only when f̂ has
  left the current degree's band by a margin, for a hold time.

Time is always passed in (the robot loop's monotonic clock; tests pass virtual times),
and nothing here draws random numbers.  docs/adaptive.md explains the choices.
"""

from __future__ import annotations

import bisect
import functools
import itertools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from marabunta.model.predict import model_frequency, ring_h2n_by_degree

__all__ = [
    "MODEL_RANGE",
    "Band",
    "DegreeSwitch",
    "RateEstimator",
    "band_k",
    "ring_k_bands",
]

TWO_PI = 2.0 * math.pi
MIN_SAMPLES = 5
"""Fewest samples in the window for an estimate."""
FULL = 0.9
"""Share of the window the samples must span before an estimate is given."""
MODEL_RANGE = (0.01, 0.25)
"""The model frequencies x = 2πf(1/ω0 + τ) the band table spans: below it every ring
follows (k* is the densest), above it none does (k* stays the sparsest), and the
prediction's cost grows with x."""
JUMP_SLACK = 1.5
"""A heading change larger than this many times the fastest turn the body can make over
the time since the track's heading last changed is a jump of the estimate (a localiser's
correction), not a turn (room for the jitter between a sender's sampling and our ticks)."""
TURN_SMOOTH = 1.0
"""s over which a track's rate of turn is smoothed: what stands in for the turn a jump
hides (one increment's rate carries twice the heading noise over a tick)."""
TIE = 0.005
"""H²/N by which another degree must beat the band's degree to start a new band: the
theory's near-ties (k = 8 against 10 at a slow leader) are not worth a rewiring."""


def _wrap(a: float) -> float:
    return (a + math.pi) % TWO_PI - math.pi


class RateEstimator:
    """f̂: the fastest rotation among the headings a follower observes, fitted over a window.

    The heading of each fresh robot j heard is unwrapped tick by tick into its phase::

        φ_j(t_n) = φ_j(t_{n−1}) + wrap(θ_j(t_n) − θ_j(t_{n−1}))

    (a robot that was not fresh at the last tick starts a new track).  Over its
    samples of the last W seconds, least squares φ_j ≈ a_j + ω_j t gives::

        ω̂_j = Σ_n (t_n − t̄)(φ_j,n − φ̄_j) / Σ_n (t_n − t̄)²,     f̂ = max_j |ω̂_j| / 2π

    over the robots whose track spans :data:`FULL` of the window.  A phase-locked
    ring turns at the leader's ω, so every ω̂_j is the leader's; a follower that slips
    behind a fast leader turns slower, but the leader itself, heard by every robot in
    its range, still shows its own ω: hence the maximum, not the mean.  The sign (the turning
    direction) is not a time-scale and is dropped.  No estimate (None) until some
    track spans the window.

    ``max_rate`` (rad/s, None: no check): the fastest the robots can turn.  A change of
    heading larger than :data:`JUMP_SLACK` · max_rate · (time since the track's heading
    last changed) cannot be a turn: it is a jump of the sender's estimate, left out of
    its phase (the track goes on from the new heading, as if turning meanwhile at its
    recent rate; :attr:`jumps` counts them), so a localiser's correction never reads as a
    fast leader.

    ``leader`` (None: not known): the leader's id.  While its track spans the window, f̂
    is its rate alone: after the leader slows down, the followers that lag behind it
    still turn faster for a while, catching up, and the maximum would be theirs.
    """

    def __init__(
        self,
        window: float,
        period: float,
        ids: Sequence[int],
        max_rate: float | None = None,
        leader: int | None = None,
    ) -> None:
        if not window > 0 or not period > 0:
            raise ValueError(f"window and period must be > 0, got {window}, {period}")
        if max_rate is not None and not max_rate > 0:
            raise ValueError(f"max_rate must be > 0 rad/s, got {max_rate}")
        self.window = window
        self.leader = leader
        self._jump = None if max_rate is None else JUMP_SLACK * max_rate
        self.jumps = 0
        self._changed: dict[int, float] = {}  # when each track's heading last changed
        self._turn: dict[int, float] = {}  # and its smoothed rate of turn (rad/s)
        self._col = {rid: c for c, rid in enumerate(sorted(ids))}
        size = math.ceil(window / period) + 8  # one row a tick, with room
        self._t = np.full(size, -math.inf)
        self._phi = np.full((size, len(self._col)), math.nan)
        self._i = 0
        self._last: dict[int, float] = {}  # heading at the last tick, per fresh robot
        self._phase: dict[int, float] = {}  # unwrapped phase, per fresh robot
        self._start: dict[int, float] = {}  # when each fresh robot's track began

    def observe(self, t: float, headings: Mapping[int, float]) -> None:
        """The headings (rad) of the fresh robots heard at time ``t`` (s)."""
        last, phase, col, start = self._last, self._phase, self._col, self._start
        changed, turn, jump = self._changed, self._turn, self._jump
        i = self._i
        row = self._phi[i]
        row[:] = math.nan
        for j, theta in headings.items():
            c = col.get(j)
            if c is None:
                continue
            if j in last:
                d = _wrap(theta - last[j])
                if d != 0.0:
                    dt = t - changed[j]
                    if jump is not None and abs(d) > jump * dt:
                        self.jumps += 1  # no body turns that fast: the estimate jumped
                        d = turn[j] * dt  # the turn it made meanwhile: as before the jump
                    elif dt > 0:  # its rate of turn, smoothed over TURN_SMOOTH s
                        turn[j] += (d / dt - turn[j]) * dt / (dt + TURN_SMOOTH)
                    changed[j] = t
                phase[j] += d
            else:  # a new track: its earlier samples belong to another one
                phase[j] = theta
                start[j] = changed[j] = t
                turn[j] = 0.0
                self._phi[:, c] = math.nan
            row[c] = phase[j]
        self._last = {j: headings[j] for j in headings if j in col}
        for j in [j for j in phase if j not in self._last]:
            del phase[j], start[j], changed[j], turn[j]
        self._t[i] = t
        self._i = (i + 1) % len(self._t)

    def rates(self, t: float) -> dict[int, float]:
        """|ω̂_j|/2π (Hz) of every robot whose track spans the window ending at ``t``.

        A track is unbroken from its start (a robot missing one tick starts a new
        one), so the tracks that started at least :data:`FULL` of a window ago all have
        a sample in every row since the latest of their starts: one plain least-squares
        fit over those rows, no masks.
        """
        full = t - FULL * self.window
        ids = [j for j, t0 in self._start.items() if t0 <= full]
        if not ids:
            return {}
        since = max(t - self.window, max(self._start[j] for j in ids))
        keep = self._t >= since
        tw = self._t[keep]
        n = len(tw)
        if n < MIN_SAMPLES:
            return {}
        dt = tw - tw.sum() / n
        # Σ dt = 0, so Σ dt (φ − φ̄) = Σ dt φ: one product for every column (NaN where a
        # column has no track over these rows; only the full tracks are read)
        slopes = (dt @ self._phi[keep]) / (dt @ dt)
        omega = [slopes[self._col[j]] for j in ids]
        return {j: abs(float(w)) / TWO_PI for j, w in zip(ids, omega, strict=True)}

    def rate(self, t: float) -> float | None:
        """f̂ (Hz) over the window ending at ``t``, or None while no track spans it: the
        leader's track when it is known and spans the window, else the fastest."""
        rates = self.rates(t)
        if self.leader in rates:
            return rates[self.leader]
        return max(rates.values()) if rates else None


@dataclass(frozen=True)
class Band:
    """Frequencies [f_lo, f_hi) (Hz) where the theory's optimal ring degree is ``k``."""

    f_lo: float
    f_hi: float
    k: int

    def to_json(self) -> list[float | int]:
        return [self.f_lo, self.f_hi if math.isfinite(self.f_hi) else None, self.k]  # type: ignore[list-item]


def band_k(bands: tuple[Band, ...], f: float) -> int:
    """k*(f) from the band table (the first band below it, the last above it)."""
    edges = [b.f_lo for b in bands[1:]]
    return bands[bisect.bisect_right(edges, f)].k


@functools.lru_cache(maxsize=16)
def ring_k_bands(
    n_followers: int,
    omega0: float,
    latency: float = 0.0,
    metric: str = "phase",
    resolution: float = 0.03,
) -> tuple[Band, ...]:
    """The theory's k*(f) for a ring of ``n_followers`` as bands of leader frequency (Hz).

    k*(f) = argmax_k H²/N(k, f) (:func:`ring_h2n_by_degree`, what ``k: auto`` maximises),
    sampled at model frequencies doubling over :data:`MODEL_RANGE`, each change of k*
    between two samples then located by bisection in log f to ``resolution`` (relative).
    A degree keeps its band while it is within :data:`TIE` of the best.  Computed once
    per process and set of inputs (the "phase" metric costs a fraction of a second per
    frequency).
    """
    ks = np.arange(2, n_followers + 1, 2)
    scale = model_frequency(1.0, omega0, latency)  # x per Hz

    def best(f: float, keep: int | None) -> int:
        h2n = ring_h2n_by_degree(n_followers, ks, f, omega0, metric, latency)
        top = int(np.argmax(h2n))
        if keep is not None and h2n[int(np.searchsorted(ks, keep))] >= h2n[top] - TIE:
            return keep
        return int(ks[top])

    x_lo, x_hi = MODEL_RANGE
    steps = math.ceil(math.log2(x_hi / x_lo))
    grid = [x_lo * 2.0**i / scale for i in range(steps)] + [x_hi / scale]
    edges: list[tuple[float, int]] = []  # (frequency where a band starts, its k)
    k_prev = best(grid[0], None)
    first = k_prev
    for lo, hi in itertools.pairwise(grid):
        k_hi = best(hi, k_prev)
        while k_hi != k_prev:
            # k* changes in (lo, hi]: narrow it to the first change
            a, b, kb = lo, hi, k_hi
            while b / a > 1.0 + resolution:
                m = math.sqrt(a * b)
                km = best(m, k_prev)
                if km == k_prev:
                    a = m
                else:
                    b, kb = m, km
            edges.append((math.sqrt(a * b), kb))
            k_prev, lo = kb, b
            k_hi = best(hi, k_prev) if b < hi else kb
    bands = []
    start, k = 0.0, first
    for f_edge, k_next in edges:
        bands.append(Band(start, f_edge, k))
        start, k = f_edge, k_next
    bands.append(Band(start, math.inf, k))
    return tuple(bands)


class DegreeSwitch:
    """Hysteresis from f̂ to the ring degree: switch only when f̂ has stayed outside the
    current degree's band, widened by ``margin`` on each side, for ``hold`` seconds, and
    never sooner than ``dwell`` seconds after the last switch.

    With bands [f_lo, f_hi) of k, the current degree k stays while
    f_lo / (1 + m) ≤ f̂ ≤ f_hi · (1 + m) for one of its bands; past that for ``hold`` s
    the degree becomes k*(f̂) (:func:`band_k`).  Noise around a band edge smaller than
    the margin, or shorter than the hold, never switches; the dwell lets the rewired
    ring settle (its neighbours' headings rearrange their lags, and turn slower or
    faster meanwhile) before its own transient can switch it back.  No estimate (None)
    resets the hold.
    """

    def __init__(
        self, bands: tuple[Band, ...], k0: int, margin: float, hold: float, dwell: float = 0.0
    ) -> None:
        if not bands:
            raise ValueError("the band table is empty")
        self.bands = bands
        self.k = k0
        self.margin = margin
        self.hold = hold
        self.dwell = dwell
        self._since: float | None = None
        self._switched = -math.inf

    def inside(self, f: float) -> bool:
        """Whether ``f`` is within the current degree's widened bands."""
        m = 1.0 + self.margin
        return any(b.k == self.k and b.f_lo / m <= f <= b.f_hi * m for b in self.bands)

    def update(self, t: float, f_hat: float | None) -> int | None:
        """The new degree if the ring is to switch at time ``t`` (s), else None."""
        if f_hat is None or self.inside(f_hat):
            self._since = None
            return None
        if self._since is None:
            self._since = t
        if t - self._since < self.hold or t - self._switched < self.dwell:
            return None
        self._since = None
        target = band_k(self.bands, f_hat)
        if target == self.k:
            return None
        self.k = target
        self._switched = t
        return target

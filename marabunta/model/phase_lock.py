"""Steady phase lags of heading consensus under a rotating leader, with numpy only.

What ``network: {k: auto, auto_metric: phase}`` maximises (robot side, so no scipy),
and what the lab's "phase" mapping predicts (:mod:`marabunta.lab.theory.simulate`,
:mod:`marabunta.lab.analysis.compare` use these functions: one implementation).
The derivation is in docs/experiment-vs-theory.md, section 2.

The leader turns at Ω = 2πf.  In its rotating frame, with s = t / (1/ω0 + τ) (τ the
mean age of the information a heading reacts to), a follower's lag φ_i obeys::

    dφ_i/ds = x − arg Σ_j a_ij e^{i(φ_i − φ_j)},     x = Ω (1/ω0 + τ),  φ_leader = 0

and the experiment's metric is H_i = time average of cos φ_i.  Starting aligned
(φ = 0, as robots do), the lags relax for 10/λ_min (λ_min the slowest linear rate,
of I − P_F with P = D⁻¹A), then Newton's method polishes the locked state; if no
stable locked state is near, the followers slip and cos φ is averaged along the
trajectory over the measurement window.  :func:`phase_averaged_batch` is the same
protocol over a finite run instead, from the lags the robots started at: what a ring
of hundreds measures long before its 10/λ_min (the lab's "run" mapping).

The integrator is the Dormand–Prince 5(4) pair with the usual error control
(the method of scipy's ``solve_ivp(method="RK45")``), written out here so that a
robot need not import scipy.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
IndexArray = NDArray[np.intp]

RTOL = 1e-8
ATOL = 1e-10
#: slowest relaxation times integrated before the locked state is polished
RELAX_TIMES = 10.0

__all__ = [
    "dopri5",
    "information_age",
    "lag_profile",
    "phase_averaged_batch",
    "phase_locked",
    "phase_locked_batch",
    "reaches_leader",
    "window_in_model_time",
]


def information_age(period: float) -> float:
    """Mean age τ (s) of the neighbour information that drives a robot's heading.

    The runtime broadcasts each heading once per control period ΔT and a receiver
    uses the newest one at its own next tick (mean age ΔT/2, the ticks of different
    robots being unsynchronised); the target it computes is then held for ΔT (mean
    ΔT/2 more).  So τ = ΔT.  (The lab's discrete simulation, which updates on a grid
    of ΔT/substeps, has ΔT − dt/2: ``lab.theory.simulate.effective_latency``.)
    """
    return float(period)


def reaches_leader(a: FloatArray, leader: int) -> NDArray[np.bool_]:
    """Agents with a directed path ``i → … → ℓ`` along ``a_ij > 0`` (ℓ included)."""
    linked = a > 0
    seen = np.zeros(a.shape[0], dtype=bool)
    seen[leader] = True
    frontier = seen.copy()
    while frontier.any():
        new = linked[:, frontier].any(axis=1) & ~seen
        seen |= new
        frontier = new
    return seen


def lag_profile(a: FloatArray, leader: int) -> tuple[FloatArray, FloatArray, IndexArray]:
    """τ̂ = (I − P_F)⁻¹ 1 on followers linked to the leader, the eigenvalues of I − P_F, and
    those followers' agent indices.

    τ̂_i is follower i's lag per unit x in the linearised protocol ("ramp" mapping);
    followers cut off from the leader (in either direction) get τ̂ = 0.
    """
    n = a.shape[0]
    followers = np.delete(np.arange(n), leader)
    reach = reaches_leader(a + a.T, leader)[followers]
    deg = a.sum(axis=1)
    p = a / np.where(deg > 0, deg, 1.0)[:, None]
    sub = followers[reach]
    lap = np.eye(sub.size) - p[np.ix_(sub, sub)]
    tau_hat = np.zeros(followers.size)
    if sub.size:
        tau_hat[reach] = np.linalg.solve(lap, np.ones(sub.size))
        lam = np.asarray(np.linalg.eigvals(lap).real, dtype=np.float64)
    else:
        lam = np.array([np.inf])
    return tau_hat, lam, sub


# --------------------------------------------------------------------------- integrator

# Dormand–Prince 5(4): nodes C, stages A, 5th-order weights B, error weights E = B − B̂.
_C = np.array([0.0, 1 / 5, 3 / 10, 4 / 5, 8 / 9, 1.0])
_A = [
    np.array([]),
    np.array([1 / 5]),
    np.array([3 / 40, 9 / 40]),
    np.array([44 / 45, -56 / 15, 32 / 9]),
    np.array([19372 / 6561, -25360 / 2187, 64448 / 6561, -212 / 729]),
    np.array([9017 / 3168, -355 / 33, 46732 / 5247, 49 / 176, -5103 / 18656]),
]
_B = np.array([35 / 384, 0.0, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84])
_E = np.array([-71 / 57600, 0.0, 71 / 16695, -71 / 1920, 17253 / 339200, -22 / 525, 1 / 40])


def _rms_max(v: FloatArray, groups: int) -> float:
    """max over ``groups`` equal blocks of the rms of each block (one block per system)."""
    blocks = v.reshape(groups, -1)
    return float(np.max(np.sqrt(np.mean(blocks * blocks, axis=1))))


def _first_step(
    f: Callable[[FloatArray], FloatArray],
    y0: FloatArray,
    f0: FloatArray,
    span: float,
    groups: int,
) -> float:
    """Hairer, Nørsett & Wanner's starting step (II.4) for an order-5 method."""
    scale = ATOL + RTOL * np.abs(y0)
    d0, d1 = _rms_max(y0 / scale, groups), _rms_max(f0 / scale, groups)
    h0 = 1e-6 if d0 < 1e-5 or d1 < 1e-5 else 0.01 * d0 / d1
    h0 = min(h0, span)
    f1 = f(y0 + h0 * f0)
    d2 = _rms_max((f1 - f0) / scale, groups) / h0
    h1 = max(1e-6, h0 * 1e-3) if max(d1, d2) <= 1e-15 else (0.01 / max(d1, d2)) ** (1 / 5)
    return min(100 * h0, h1, span)


def dopri5(
    f: Callable[[FloatArray], FloatArray],
    y0: FloatArray,
    span: float,
    *,
    groups: int = 1,
    max_steps: int = 1_000_000,
) -> FloatArray:
    """y(span) of the autonomous ODE y' = f(y), y(0) = y0, by adaptive Dormand–Prince 5(4).

    Local error control ``‖err / (ATOL + RTOL·max(|y|, |y_new|))‖ ≤ 1``, the norm being
    the largest rms over ``groups`` equal blocks of y (independent systems integrated
    together are each held to the tolerance); step factor 0.9·err^(−1/5) in [0.2, 10].
    """
    y = np.asarray(y0, dtype=float).copy()
    if span <= 0:
        return y
    k = np.empty((7, y.size))
    k[0] = f(y)
    h = _first_step(f, y, k[0], span, groups)
    t = 0.0
    for _ in range(max_steps):
        if t >= span:
            return y
        h = min(h, span - t)
        for i in range(1, 6):
            k[i] = f(y + h * (_A[i] @ k[:i]))
        y_new = y + h * (_B @ k[:6])
        k[6] = f(y_new)
        scale = ATOL + RTOL * np.maximum(np.abs(y), np.abs(y_new))
        err = _rms_max(h * (_E @ k) / scale, groups)
        if err <= 1.0:
            t += h
            y = y_new
            k[0] = k[6]  # first same as last
            h *= 10.0 if err == 0 else min(10.0, max(0.2, 0.9 * err**-0.2))
        else:
            h *= max(0.2, 0.9 * err**-0.2)
    raise RuntimeError(f"dopri5: {max_steps} steps did not reach s = {span}")


# --------------------------------------------------------------------------- phase locking


class _Drive:
    """arg Σ_j a_ij e^{i(φ_i − φ_j)} of the followers ``sub`` of B networks (others' φ = 0)."""

    def __init__(self, a: FloatArray, sub: IndexArray) -> None:
        self.a = np.ascontiguousarray(a[:, sub, :])  # (B, m, n): rows the linked followers
        self.sub = sub
        self.full = np.zeros((a.shape[0], a.shape[2]))

    def __call__(self, phi: FloatArray) -> FloatArray:
        """``phi`` (B, m) -> (B, m)."""
        self.full[:, self.sub] = phi
        z = np.matmul(self.a, np.exp(-1j * self.full)[..., None])[..., 0]
        return np.angle(z * np.exp(1j * phi))

    def single(self, b: int, phi: FloatArray) -> FloatArray:
        """The drive of network ``b`` alone, ``phi`` (m,) -> (m,)."""
        full = np.zeros(self.full.shape[1])
        full[self.sub] = phi
        z = self.a[b] @ np.exp(-1j * full)
        return np.angle(z * np.exp(1j * phi))

    def jacobian(self, b: int, phi: FloatArray) -> FloatArray:
        """∂/∂φ_l of arg z_i = Im((∂z_i/∂φ_l) / z_i) for network ``b``, ``phi`` (m,)."""
        full = np.zeros(self.full.shape[1])
        full[self.sub] = phi
        e = self.a[b] * np.exp(1j * (phi[:, None] - full[None, :]))
        z = e.sum(axis=1)
        dz = -1j * e[:, self.sub]
        dz[np.diag_indices(phi.size)] += 1j * z
        return np.imag(dz / z[:, None])


def _newton(drive: _Drive, b: int, x: float, phi: FloatArray, iterations: int = 50) -> FloatArray:
    """Root of drive_b(φ) = x by Newton's method with step halving, from ``phi``."""
    res = drive.single(b, phi) - x
    for _ in range(iterations):
        norm = float(np.max(np.abs(res)))
        if norm < 1e-13:
            break
        try:
            step = np.linalg.solve(drive.jacobian(b, phi), -res)
        except np.linalg.LinAlgError:
            break
        for _ in range(30):
            trial = phi + step
            res_t = drive.single(b, trial) - x
            if float(np.max(np.abs(res_t))) < norm:
                phi, res = trial, res_t
                break
            step = 0.5 * step
        else:
            break
    return phi


def phase_locked(a: FloatArray, leader: int, x: float, s_window: float) -> FloatArray:
    """H_i (followers in agent order, the leader removed) of the noise-free protocol.

    ``x = Ω (1/ω0 + τ)``; ``s_window`` is the measurement window in units of
    1/ω0 + τ, over which a slipping follower's cos φ is averaged.  Followers cut off
    from the leader get 0.
    """
    return phase_locked_batch(np.asarray(a, dtype=float)[None], leader, x, s_window)[0]


def phase_locked_batch(a: FloatArray, leader: int, x: float, s_window: float) -> FloatArray:
    """:func:`phase_locked` of B networks ``a`` (B, n, n) at once: shape (B, n − 1).

    The networks' lags are integrated as one system (each held to the tolerance, each
    relaxing for its own 10/λ_min), which shares the interpreter's overhead.
    """
    a = np.asarray(a, dtype=float)
    n_b, n, _ = a.shape
    followers = np.delete(np.arange(n), leader)
    profiles = [lag_profile(ai, leader) for ai in a]
    sub = profiles[0][2]
    if any(not np.array_equal(p[2], sub) for p in profiles[1:]):
        return np.stack([phase_locked_batch(ai[None], leader, x, s_window)[0] for ai in a])
    h = np.zeros((n_b, followers.size))
    if sub.size == 0:
        return h
    pos = np.searchsorted(followers, sub)
    drive = _Drive(a, sub)
    m = sub.size
    # relax from aligned headings, each network for RELAX_TIMES of its slowest time
    horizons = np.array([RELAX_TIMES / float(np.min(p[1])) for p in profiles])
    phi = np.zeros((n_b, m))
    active = np.ones((n_b, 1))
    t = 0.0
    for b in np.argsort(horizons, kind="stable"):
        if horizons[b] > t:
            mask = active.copy()

            def rhs(y: FloatArray, mask: FloatArray = mask) -> FloatArray:
                return ((x - drive(y.reshape(n_b, m))) * mask).ravel()

            phi = dopri5(rhs, phi.ravel(), horizons[b] - t, groups=n_b).reshape(n_b, m)
            t = float(horizons[b])
        active[b] = 0.0
    slipping = []
    for b in range(n_b):
        fix = _newton(drive, b, x, phi[b])
        residual = float(np.max(np.abs(drive.single(b, fix) - x)))
        stable = residual < 1e-9 and float(np.max(np.abs(fix - phi[b]))) < 0.05
        if stable and np.all(np.linalg.eigvals(drive.jacobian(b, fix)).real > 0):
            h[b, pos] = np.cos(fix)
        else:
            slipping.append(b)
    if slipping:
        idx = np.array(slipping)
        h[idx[:, None], pos[None, :]] = _mean_cos(_Drive(a[idx], sub), x, phi[idx], s_window)
    return h


def _mean_cos(drive: _Drive, x: float, phi: FloatArray, span: float) -> FloatArray:
    """(1/span) ∫ cos φ ds over [0, span] of the lags ``phi`` (B, m) as they evolve: the
    augmented system [φ, ∫cos φ] integrated as one, so the average is as accurate as φ."""
    n_b, m = phi.shape

    def rhs(y: FloatArray) -> FloatArray:
        yy = y.reshape(n_b, 2 * m)
        p = yy[:, :m]
        return np.concatenate([x - drive(p), np.cos(p)], axis=1).ravel()

    y0 = np.concatenate([phi, np.zeros((n_b, m))], axis=1).ravel()
    y = dopri5(rhs, y0, span, groups=n_b).reshape(n_b, 2 * m)
    return y[:, m:] / span


def phase_averaged_batch(
    a: FloatArray, leader: int, x: float, phi0: FloatArray, s_start: float, s_end: float
) -> FloatArray:
    """H_i of a finite run: mean cos φ_i over [s_start, s_end] from the lags ``phi0`` at s = 0.

    ``a`` (B, n, n) networks sharing one set of followers linked to the leader, ``phi0``
    (B, n − 1) the followers' lags θ_L − θ_i at the start (agent order, leader removed);
    shape (B, n − 1).  Where :func:`phase_locked_batch` is the run that has settled, this
    is the run as it went: a ring of hundreds with few neighbours relaxes over hours of
    model time (10/λ_min), far beyond any run, and its measured H_i is still the transient
    from where the robots started.  Followers cut off from the leader get 0.
    """
    a = np.asarray(a, dtype=float)
    phi0 = np.asarray(phi0, dtype=float)
    n_b, n, _ = a.shape
    if phi0.shape != (n_b, n - 1):
        raise ValueError(f"phi0 must have shape {(n_b, n - 1)}, got {phi0.shape}")
    if not 0.0 <= s_start < s_end:
        raise ValueError(f"need 0 <= s_start < s_end, got [{s_start}, {s_end}]")
    followers = np.delete(np.arange(n), leader)
    sub = lag_profile(a[0], leader)[2]
    for ai in a[1:]:
        if not np.array_equal(lag_profile(ai, leader)[2], sub):
            raise ValueError("the networks of one batch must link the same followers")
    h = np.zeros((n_b, followers.size))
    if sub.size == 0:
        return h
    pos = np.searchsorted(followers, sub)
    drive = _Drive(a, sub)
    m = sub.size

    def rhs(y: FloatArray) -> FloatArray:
        return (x - drive(y.reshape(n_b, m))).ravel()

    phi = dopri5(rhs, phi0[:, pos].ravel(), s_start, groups=n_b).reshape(n_b, m)
    h[:, pos] = _mean_cos(drive, x, phi, s_end - s_start)
    return h


def window_in_model_time(
    periods: float, frequency_hz: float, omega0: float, latency: float
) -> float:
    """``periods`` leader periods in units of s = t / (1/ω0 + τ)."""
    return float(periods) / float(frequency_hz) / (1.0 / float(omega0) + float(latency))

"""Collective frequency response H²(ω) of the ring in closed form, with numpy only.

Robot side: ``network: {k: auto}`` (:mod:`marabunta.behaviour.autok`) picks its ring
degree from this at start-up, so it must load nothing heavier than numpy.  The lab's
theory (:mod:`marabunta.lab.theory`) uses these same functions for its ring paths and
its spectral kernel: there is one implementation.

Model (paper, Methods, Eqs. local-consensus … gain): N followers and a leader, M = N + 1
agents on a ring in id order, each linked to its k/2 closest agents on each side
(k = N is all-to-all)::

    w_ij = ω0 (a_ij / k − δ_ij),   H(ω) = (iω − W_F)⁻¹ W_L,   H²(ω) = Σ_i |h_i(ω)|²

**Spectrum.**  W is circulant, so its eigenvectors are the Fourier modes, every agent
has weight p_m = |V_ℓm|² = 1/M in each, and with x = πm/M, n = k + 1::

    μ_m = (2/k) Σ_{d=1}^{k/2} cos(2dx) − 1 = −(4/k) Σ_{d=1}^{k/2} sin²(dx)
        = −[n − sin(nx)/sin(x)] / k            (the Dirichlet kernel)

O(1) per mode and degree.  sin(nx) is evaluated as sin(π r/M) with the exact integer
reduction r = n·m mod 2M.  Where nx < 2 the closed form would subtract two nearly
equal numbers (μ ~ 1e-9 for the slow modes of a large ring), so there the sum of
positive terms is used instead; those modes are few (m < 2M/(πn)), so the cost stays
O(M) per degree and the result keeps full relative precision everywhere.

**Response.**  Forcing the leader's row of the resolvent G = (iω − W)⁻¹ (a Schur
complement) gives h_i = G_iℓ/G_ℓℓ, so with g_m = 1/(iω − μ_m)::

    H² = (G†G)_ℓℓ / |G_ℓℓ|² − 1 = Var_p(g) / |E_p(g)|²

evaluated by :func:`h2_spectral` in a cancellation-free form.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from marabunta.errors import AnalysisError

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
Progress = Callable[[float, str], None]

#: memory budget (bytes) of one block of ring spectra (degrees × modes)
BLOCK_BYTES = 16 * 2**20
#: size of the q = 1/(ω² + μ²) buffer of a sweep (about a core's L2 cache)
CHUNK_BYTES = 128 * 2**10

__all__ = [
    "RowSweep",
    "check_omega",
    "check_ring",
    "h2_ring",
    "h2_ring_sweep",
    "h2_spectral",
    "int_param",
    "ring_adjacency",
    "ring_eigenvalues",
    "ring_mu",
    "ring_weights",
    "spectral_features",
]


# --------------------------------------------------------------------------- inputs


def int_param(name: str, value: Any, minimum: int) -> int:
    """An integer parameter (integral floats accepted) of at least ``minimum``."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        if isinstance(value, (float, np.floating)) and float(value).is_integer():
            value = int(value)
        else:
            raise AnalysisError(f"{name} must be an integer, got {value!r}")
    value = int(value)
    if value < minimum:
        raise AnalysisError(f"{name} must be >= {minimum}, got {value}")
    return value


def check_ring(n_followers: Any, k: Any) -> tuple[int, int]:
    """(N, k) of a valid ring: k even from 2 to N, or k = N (all-to-all, also for odd N)."""
    n = int_param("n_followers", n_followers, 1)
    k = int_param("k", k, 1)
    if k > n:
        raise AnalysisError(f"k must be <= N = {n} (k = N is all-to-all), got k = {k}")
    if k != n and k % 2:
        raise AnalysisError(f"ring degree k must be even (or k = N = {n}), got k = {k}")
    return n, k


def check_omega(omega: ArrayLike, omega0: float = 1.0) -> tuple[FloatArray, tuple[int, ...]]:
    """Flattened ω/ω0 and the original shape; ω must be finite and >= 0, ω0 > 0."""
    try:
        w0 = float(omega0)
    except (TypeError, ValueError) as err:
        raise AnalysisError(f"omega0 must be a positive finite number, got {omega0!r}") from err
    if not math.isfinite(w0) or w0 <= 0:
        raise AnalysisError(f"omega0 must be a positive finite number, got {omega0!r}")
    try:
        arr = np.asarray(omega, dtype=float)
    except (TypeError, ValueError) as err:
        raise AnalysisError(f"omega must be numeric, got {omega!r}") from err
    if not np.all(np.isfinite(arr)) or np.any(arr < 0):
        raise AnalysisError("omega must be finite and >= 0")
    return arr.ravel() / w0, arr.shape


def _checked_ks(n_followers: Any, ks: ArrayLike) -> tuple[int, IntArray]:
    arr = np.atleast_1d(np.asarray(ks))
    if arr.ndim != 1 or arr.size == 0:
        raise AnalysisError("ks must be a non-empty 1-D list of degrees")
    checked = [check_ring(n_followers, k) for k in arr.tolist()]
    return checked[0][0], np.array([k for _, k in checked], dtype=np.int64)


# --------------------------------------------------------------------------- ring


def ring_adjacency(n_followers: int, k: int) -> FloatArray:
    """The ring's (N + 1)×(N + 1) adjacency: agent i linked to i ± 1 … i ± k/2 (mod N + 1)."""
    n, k = check_ring(n_followers, k)
    m = n + 1
    if k == n:
        return np.ones((m, m)) - np.eye(m)
    c = np.zeros(m)
    d = np.arange(1, k // 2 + 1)
    c[d] = 1.0
    c[m - d] = 1.0
    idx = (np.arange(m)[None, :] - np.arange(m)[:, None]) % m  # A[i, j] = c[(j − i) mod M]
    return np.ascontiguousarray(c[idx])


def ring_weights(n_followers: int) -> FloatArray:
    """Weights p_m·mult of the folded modes m = 1 … ⌊M/2⌋ (μ_m = μ_{M−m}): 2/M, or 1/M at M/2."""
    m = int(n_followers) + 1
    half = np.arange(1, m // 2 + 1)
    return np.where(2 * half == m, 1.0, 2.0) / m


def ring_mu(n_followers: int, ks: ArrayLike) -> FloatArray:
    """Non-zero eigenvalues of ``W = D⁻¹A − I`` (ω0 = 1), modes m = 1 … ⌊M/2⌋, for each k.

    Shape (len(ks), ⌊M/2⌋); the mode m = 0 (μ = 0) is left out and μ_m = μ_{M−m} is
    folded (:func:`ring_weights` counts the pair).  Memory is len(ks) × M/2: callers
    with many degrees block over k (:func:`h2_ring_sweep` does).
    """
    n, ks_arr = _checked_ks(n_followers, ks)
    m_agents = n + 1
    modes = np.arange(1, m_agents // 2 + 1, dtype=np.int64)
    out = np.empty((ks_arr.size, modes.size))
    complete_odd = ks_arr % 2 == 1  # k = N odd: the complete graph on an even M
    out[complete_odd] = -(1.0 + 1.0 / n)
    rows = np.flatnonzero(~complete_odd)
    if rows.size == 0 or modes.size == 0:
        return out
    kb = ks_arr[rows]
    nn = kb + 1
    # closed form, with sin(n·x) reduced exactly: n·x = π (n·m mod 2M) / M
    r = (nn[:, None] * modes[None, :]) % (2 * m_agents)
    ratio = np.sin(np.pi / m_agents * r) / np.sin(np.pi / m_agents * modes)[None, :]
    out[rows] = -(nn[:, None] - ratio) / kb[:, None]
    # slow modes (n·x < 2): the sum of positive terms −(4/k) Σ_d sin²(d·x)
    slow_r, slow_m = np.nonzero(nn[:, None] * modes[None, :] < (2.0 / np.pi) * m_agents)
    if slow_r.size:
        half = kb[slow_r] // 2
        starts = np.cumsum(half) - half
        d = np.arange(int(half.sum()), dtype=np.int64) - np.repeat(starts, half) + 1
        s = np.sin(np.pi / m_agents * (d * np.repeat(modes[slow_m], half)))
        sums = np.add.reduceat(s * s, starts)
        out[rows[slow_r], slow_m] = -(4.0 / kb[slow_r]) * sums
    return out


def ring_eigenvalues(n_followers: int, k: int) -> tuple[FloatArray, FloatArray]:
    """``(mu, mult)`` of one ring: μ_m for m = 1 … ⌊M/2⌋ and the multiplicity of each (2, or 1)."""
    n, k = check_ring(n_followers, k)
    mu = ring_mu(n, [k])[0]
    return mu, ring_weights(n) * (n + 1)


# --------------------------------------------------------------------------- spectral kernel


def spectral_features(mu: FloatArray, p: FloatArray, s: float) -> FloatArray:
    """Columns ``[p, pμ, pν, pνμ, pν²]`` with ``ν = μ − s``: shape (..., K, 5)."""
    nu = mu - s
    return np.stack([p, p * mu, p * nu, p * nu * mu, p * nu * nu], axis=-1)


def _assemble(x: FloatArray, r: FloatArray, p0: Any, s: float) -> FloatArray:
    """H² from the five sums ``r = q @ features`` (last axis), see :func:`h2_spectral`."""
    x2 = x * x
    a0 = p0 + x2 * r[..., 0]
    b0 = x * r[..., 1]
    a1 = p0 * (-s) + x2 * r[..., 2]
    b1 = x * r[..., 3]
    a2 = p0 * s * s + x2 * r[..., 4]
    num = a2 - a1 * a1 - b1 * b1
    den = (x2 + s * s) * (a0 * a0 + b0 * b0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.maximum(num, 0.0) / den


def h2_spectral(
    mu: ArrayLike,
    weights: ArrayLike,
    omega: ArrayLike,
    *,
    zero_weight: ArrayLike = 0.0,
    shift: float = -1.0,
) -> FloatArray:
    """H² from the leader's spectral measure of a normal ``W`` (units of ω0 = 1).

    ``mu`` (..., K) are the non-zero eigenvalues, ``weights`` (..., K) their weights
    ``p_m = V_ℓm²`` (times any multiplicity), ``zero_weight`` (...) the total weight of
    the μ = 0 modes, ``shift`` = ``w_ℓℓ`` (−1 without self-loop).  Returns (..., n_ω).

    With ``z_m = iω g_m = iω/(iω − μ_m) = a_m − i b_m``, ``a = ω²q``, ``b = ωμq``,
    ``q = 1/(ω² + μ²)`` (bounded, and the zero modes are ``z = 1`` even at ω = 0), and
    the variance shifted by ``c = 1/(iω − s)``, ``ν = μ − s`` (exact: Σp = 1)::

        H² = [Σ p ν² a − |Σ p ν z|²] / [(ω² + s²) |Σ p z|²]

    All five sums are one GEMM ``q @ [p, pμ, pν, pνμ, pν²]``.  Near ω → ∞ the mean of
    ``ν z`` vanishes, so the subtraction keeps full relative accuracy where H² → 0.
    """
    x = np.asarray(omega, dtype=float)
    mu = np.asarray(mu, dtype=float)
    p = np.broadcast_to(np.asarray(weights, dtype=float), mu.shape)
    s = float(shift)
    feats = spectral_features(mu, p, s)  # (..., K, 5)
    q = (x * x)[:, None] + (mu * mu)[..., None, :]  # (..., n_ω, K)
    np.reciprocal(q, out=q)
    return _assemble(x, q @ feats, np.asarray(zero_weight, dtype=float)[..., None], s)


class RowSweep:
    """H² of many spectra on one ω grid, with q = 1/(ω² + μ²) in a reused buffer.

    The buffer holds one spectrum × a chunk of ω (:data:`CHUNK_BYTES`, about a core's
    L2 cache); the five spectral sums are one small GEMM per chunk.
    """

    def __init__(self, x: FloatArray, n_modes: int) -> None:
        self.x = x
        self.x2 = x * x
        self.chunk = int(max(1, min(x.size, CHUNK_BYTES // (8 * max(1, n_modes)))))
        self.buf = np.empty((self.chunk, n_modes))
        self.sums = np.empty((x.size, 5))

    def h2(self, mu: FloatArray, feats: FloatArray, p0: float, s: float) -> FloatArray:
        mu2 = mu * mu
        for ws in range(0, self.x.size, self.chunk):
            we = min(ws + self.chunk, self.x.size)
            q = self.buf[: we - ws]
            np.add(self.x2[ws:we, None], mu2, out=q)
            np.reciprocal(q, out=q)
            np.matmul(q, feats, out=self.sums[ws:we])
        return _assemble(self.x, self.sums, p0, s)


# --------------------------------------------------------------------------- ring response


def h2_ring_sweep(
    n_followers: int,
    ks: ArrayLike,
    omega: ArrayLike,
    omega0: float = 1.0,
    *,
    progress: Progress | None = None,
) -> FloatArray:
    """H² of the ring for every k in ``ks`` and ω in ``omega``: shape (len(ks), len(ω)).

    Vectorised over k in blocks of :data:`BLOCK_BYTES` (memory O(N) per degree, never
    O(N²) for one degree); for each k, q = 1/(ω² + μ²) is formed chunk by chunk of ω in
    a reused buffer and contracted by a small GEMM (:class:`RowSweep`).
    """
    x, _ = check_omega(omega, omega0)
    n, ks_arr = _checked_ks(n_followers, ks)
    m = n + 1
    p = ring_weights(n)
    out = np.empty((ks_arr.size, x.size))
    sweep = RowSweep(x, p.size)
    block = max(1, BLOCK_BYTES // (8 * 8 * max(1, p.size)))  # mu, r, ratio, 5 features
    for start in range(0, ks_arr.size, block):
        stop = min(start + block, ks_arr.size)
        mu = ring_mu(n, ks_arr[start:stop])
        for row in range(stop - start):
            feats = spectral_features(mu[row], p, -1.0)
            out[start + row] = sweep.h2(mu[row], feats, 1.0 / m, -1.0)
        if progress is not None:
            progress(stop / ks_arr.size, f"ring N={n}: {stop}/{ks_arr.size} degrees")
    return out


def h2_ring(n_followers: int, k: int, omega: ArrayLike, omega0: float = 1.0) -> FloatArray:
    """Closed-form H² of the ring of N followers and degree k, shape of ``omega`` (O(N) per ω)."""
    x, shape = check_omega(omega, omega0)
    return h2_ring_sweep(n_followers, [k], x)[0].reshape(shape)

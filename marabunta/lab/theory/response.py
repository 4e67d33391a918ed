"""Collective frequency response of leader-follower linear consensus.

Model (paper, Methods, Eqs. local-consensus … gain), ``N + 1`` agents, leader ``ℓ``::

    W   = ω0 (D⁻¹A − I)                    w_ij = ω0 (a_ij / k_i − δ_ij)
    H(ω) = (iω I − W_F)⁻¹ W_L              W_F = W without row/column ℓ, W_L = W[F, ℓ]
    H²(ω) = Σ_i |h_i(ω)|²

An agent without neighbours keeps ``w_ii = −ω0`` (its degree is taken as 1).  Since
``W`` is linear in ω0, ``H(ω; ω0) = H(ω/ω0; 1)``: every path works in units of ω0.

Paths
-----
dense (:func:`response_dense`, :func:`h2_dense`)
    The reference: one complex LU solve per ω, O(N³) per ω, any graph (directed,
    weighted).  Batched over ω in chunks of bounded memory.
spectral / eigen (:func:`h2_eig`, :func:`h2_spectral`)
    Schur complement of the full resolvent ``G = (iω − W)⁻¹``: forcing row ℓ gives
    ``h_i = G_iℓ / G_ℓℓ``, so ``H² = (G†G)_ℓℓ / |G_ℓℓ|² − 1``.  When ``W`` is symmetric
    (regular graphs), ``W = V diag(μ) Vᵀ`` and with ``p_m = V_ℓm²`` (Σ p_m = 1),
    ``g_m = 1/(iω − μ_m)``::

        G_ℓℓ = Σ p_m g_m,   (G†G)_ℓℓ = Σ p_m |g_m|²,   H² = Var_p(g) / |E_p(g)|²

    evaluated in a cancellation-free form (see :func:`h2_spectral`): O(N) per ω after
    one eigendecomposition.  For non-regular undirected graphs ``W`` is only similar to
    the symmetric ``S = D^{-1/2} A D^{-1/2} − I``; then ``G_W = D^{-1/2} G_S D^{1/2}`` and
    ``(G_W†G_W)_ℓℓ = d_ℓ Σ_i |(G_S)_iℓ|²/d_i`` is not diagonal in the eigenbasis, so each
    ω needs the column ``u = V (V_ℓ ∘ z)``: O(N²) per ω (a GEMM over a block of ω),
    still much cheaper than the O(N³) dense solve.
ring (:func:`h2_ring`, :func:`h2_ring_sweep`)
    The ring is circulant: ``p_m = 1/M``, μ_m in closed form for every k, folded by
    ``μ_m = μ_{M−m}``; O(N) per (k, ω) in real arithmetic and O(N) memory per k,
    blocked over k.  The ring closed form and the spectral kernel live on the robot
    side, :mod:`marabunta.model.ring_response` (``k: auto`` needs them without
    scipy); this module uses them, so there is one implementation.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np
import scipy.linalg
import scipy.linalg.lapack
from numpy.typing import ArrayLike, NDArray

from marabunta.errors import AnalysisError
from marabunta.lab.theory import graphs
from marabunta.model import phase_lock, ring_response
from marabunta.model.ring_response import RowSweep, h2_spectral
from marabunta.model.ring_response import spectral_features as _features

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
ComplexArray = NDArray[np.complex128]
Progress = Callable[[float, str], None]

#: eigenvalues with |μ| below this (units of ω0) are taken as exact zero modes
ZERO_MODE_TOL = 1e-12
#: memory budget (bytes) of one batched block in the dense / eigen paths
BLOCK_BYTES = 32 * 2**20

METHODS = ("auto", "dense", "eig")

__all__ = [
    "DEFAULT_SAMPLES",
    "METHODS",
    "NormalSpectrum",
    "SampleAverage",
    "SymmetrisedSpectrum",
    "consensus_matrix",
    "eig_spectrum",
    "h2",
    "h2_circulant",
    "h2_dense",
    "h2_eig",
    "h2_mesh_sweep",
    "h2_model",
    "h2_model_sweep",
    "h2_ring",
    "h2_ring_sweep",
    "h2_spectral",
    "leader_spectral_measure",
    "model_spectrum",
    "response_dense",
]


# --------------------------------------------------------------------------- inputs


def _omega(omega: ArrayLike, omega0: float = 1.0) -> tuple[FloatArray, tuple[int, ...]]:
    """Flattened ω/ω0 and the original shape; ω must be finite and >= 0, ω0 > 0."""
    return ring_response.check_omega(omega, omega0)


def _leader(leader: int, n_agents: int) -> int:
    if isinstance(leader, bool) or not isinstance(leader, (int, np.integer)):
        raise AnalysisError(f"leader must be an integer index, got {leader!r}")
    if not 0 <= int(leader) < n_agents:
        raise AnalysisError(f"leader must be in [0, {n_agents - 1}], got {leader}")
    return int(leader)


def _degrees(a: FloatArray) -> FloatArray:
    k = a.sum(axis=1)
    return np.where(k > 0, k, 1.0)


def consensus_matrix(adjacency: Any, omega0: float = 1.0) -> FloatArray:
    """``W = ω0 (D⁻¹A − I)`` (isolated agents keep ``w_ii = −ω0``)."""
    a = graphs.as_adjacency(adjacency)
    return float(omega0) * (a / _degrees(a)[:, None] - np.eye(a.shape[0]))


def _split(w: FloatArray, leader: int) -> tuple[FloatArray, FloatArray, NDArray[np.intp]]:
    followers = np.delete(np.arange(w.shape[0]), leader)
    return w[np.ix_(followers, followers)], w[followers, leader], followers


_reaches_leader = phase_lock.reaches_leader


# --------------------------------------------------------------------------- dense


def response_dense(
    adjacency: Any, omega: ArrayLike, leader: int = 0, omega0: float = 1.0
) -> ComplexArray:
    """Reference ``H(ω) = (iω − W_F)⁻¹ W_L``: complex, shape ``omega.shape + (N,)``.

    Followers are in agent order with the leader removed.  ω = 0 is the limit
    ω → 0⁺: ``h_i = 1`` on agents that reach the leader (hitting probability for
    directed/weighted graphs), 0 on agents the leader cannot influence.
    """
    a = graphs.as_adjacency(adjacency)
    x, shape = _omega(omega, omega0)
    ell = _leader(leader, a.shape[0])
    w_f, w_l, followers = _split(consensus_matrix(a), ell)
    n = w_f.shape[0]
    out = np.empty((x.size, n), dtype=complex)
    positive = np.flatnonzero(x > 0)
    chunk = max(1, BLOCK_BYTES // (16 * n * n))
    eye = np.eye(n)
    for start in range(0, positive.size, chunk):
        idx = positive[start : start + chunk]
        lhs = 1j * x[idx, None, None] * eye - w_f
        rhs = np.broadcast_to(w_l.astype(complex), (idx.size, n))[..., None]
        out[idx] = np.linalg.solve(lhs, rhs)[..., 0]
    if positive.size < x.size:
        h0 = np.zeros(n, dtype=complex)
        reach = _reaches_leader(a, ell)[followers]
        if reach.any():
            sub = np.ix_(reach, reach)
            h0[reach] = np.linalg.solve(-w_f[sub], w_l[reach])
        out[x == 0] = h0
    return out.reshape(*shape, n)


def h2_dense(adjacency: Any, omega: ArrayLike, leader: int = 0, omega0: float = 1.0) -> FloatArray:
    """``H²(ω) = Σ|h_i|²`` by the dense reference path; shape of ``omega``."""
    h = response_dense(adjacency, omega, leader=leader, omega0=omega0)
    return np.asarray((h.real**2 + h.imag**2).sum(axis=-1))


# --------------------------------------------------------------------------- spectral kernel


def _split_zero_modes(mu: FloatArray, p: FloatArray) -> tuple[FloatArray, FloatArray, float]:
    zero = np.abs(mu) <= ZERO_MODE_TOL
    return mu[~zero], p[~zero], float(p[zero].sum())


# --------------------------------------------------------------------------- eigen path


def _is_symmetric(m: FloatArray) -> bool:
    scale = float(np.max(np.abs(m))) or 1.0
    return bool(np.allclose(m, m.T, rtol=0.0, atol=1e-13 * scale))


@dataclass(frozen=True)
class NormalSpectrum:
    """Leader's spectral measure of a normal ``W`` (units of ω0): O(N) per ω."""

    mu: FloatArray  # non-zero eigenvalues
    p: FloatArray  # their weights V_ℓm²
    p0: float  # weight of the μ = 0 modes
    shift: float  # w_ℓℓ

    def h2(self, x: FloatArray) -> FloatArray:
        return h2_spectral(self.mu, self.p, x, zero_weight=self.p0, shift=self.shift)


@dataclass(frozen=True)
class SymmetrisedSpectrum:
    """Eigen-data of ``S = D^{-1/2} A D^{-1/2} − I`` for a non-regular graph: O(N²) per ω."""

    mu: FloatArray
    v: FloatArray
    ratio: FloatArray  # d_ℓ / d_i, 0 at the leader
    leader: int

    def h2(self, x: FloatArray) -> FloatArray:
        mu, v, ell = self.mu, self.v, self.leader
        vl = v[ell]
        out = np.empty(x.size)
        chunk = max(1, BLOCK_BYTES // (32 * mu.size))
        for start in range(0, x.size, chunk):
            xs = x[start : start + chunk]
            # z_m = iω/(iω − μ_m) = (ω² − iωμ)/(ω² + μ²); z = 1 on zero modes, also at ω = 0
            den = xs[None, :] ** 2 + mu[:, None] ** 2
            zero = den == 0
            den[zero] = 1.0
            zr = np.where(zero, 1.0, xs[None, :] ** 2 / den) * vl[:, None]
            zi = np.where(zero, 0.0, -xs[None, :] * mu[:, None] / den) * vl[:, None]
            ur = v @ zr  # iω·(G_S)_{:,ℓ}, one column per ω
            ui = v @ zi
            u2 = ur * ur + ui * ui
            with np.errstate(invalid="ignore", divide="ignore"):
                # h_i = sqrt(d_ℓ/d_i) (G_S)_iℓ / (G_S)_ℓℓ
                out[start : start + chunk] = (self.ratio @ u2) / u2[ell]
        return out


def leader_spectral_measure(w_sym: FloatArray, leader: int = 0) -> tuple[FloatArray, FloatArray]:
    """Eigenvalues μ_m of a symmetric matrix and the weights ``p_m = V_ℓm²`` of node ℓ.

    Only the leader's row of the eigenvectors is needed, so instead of a full
    eigendecomposition: Householder tridiagonalisation ``W = Q T Qᵀ`` (LAPACK
    ``sytrd``, lower, leader permuted to index 0, whose reflectors leave ``e_0``
    fixed, so ``V_0m = U_0m``), then the tridiagonal eigenproblem ``T = U Λ Uᵀ``
    (``stemr``, O(N²)).  About 3× faster than ``eigh`` with eigenvectors.
    """
    m = w_sym.shape[0]
    order = np.concatenate([[leader], np.delete(np.arange(m), leader)])
    a = np.asfortranarray(w_sym[np.ix_(order, order)])
    if m == 1:
        return a[0].copy(), np.ones(1)
    _, d, e, _, info = scipy.linalg.lapack.dsytrd(a, lower=1, overwrite_a=1)
    if info != 0:  # pragma: no cover - LAPACK failure
        raise AnalysisError(f"tridiagonalisation failed (LAPACK info {info})")
    mu, u = scipy.linalg.eigh_tridiagonal(d, e)
    return mu, u[0] ** 2


def eig_spectrum(adjacency: Any, leader: int = 0) -> NormalSpectrum | SymmetrisedSpectrum:
    """One symmetric eigendecomposition of an undirected graph, ready for many ω."""
    a = graphs.as_adjacency(adjacency)
    ell = _leader(leader, a.shape[0])
    if not _is_symmetric(a):
        raise AnalysisError("the eigen path needs an undirected (symmetric) adjacency")
    a = 0.5 * (a + a.T)
    w = consensus_matrix(a)
    if _is_symmetric(w):
        mu, p = leader_spectral_measure(0.5 * (w + w.T), ell)
        mu_nz, p_nz, p0 = _split_zero_modes(mu, p)
        return NormalSpectrum(mu_nz, p_nz, p0, float(w[ell, ell]))
    d = _degrees(a)
    r = 1.0 / np.sqrt(d)
    s_mat = r[:, None] * a * r[None, :] - np.eye(a.shape[0])
    mu, v = scipy.linalg.eigh(0.5 * (s_mat + s_mat.T), driver="evd")
    mu = np.where(np.abs(mu) <= ZERO_MODE_TOL, 0.0, mu)
    ratio = d[ell] / d
    ratio[ell] = 0.0
    return SymmetrisedSpectrum(mu, np.ascontiguousarray(v), ratio, ell)


def h2_eig(adjacency: Any, omega: ArrayLike, leader: int = 0, omega0: float = 1.0) -> FloatArray:
    """H² from one symmetric eigendecomposition (undirected graphs only).

    O(N) per ω when ``W`` is symmetric (every component regular), else O(N²) per ω
    through ``S = D^{-1/2} A D^{-1/2} − I``; O(N³) once for the decomposition.
    """
    x, shape = _omega(omega, omega0)
    return eig_spectrum(adjacency, leader).h2(x).reshape(shape)


def h2(
    adjacency: Any,
    omega: ArrayLike,
    leader: int = 0,
    omega0: float = 1.0,
    method: str = "auto",
) -> FloatArray:
    """H²(ω) for any graph, by the fastest valid path (``method`` in :data:`METHODS`).

    ``auto``: the eigen path for undirected graphs with at least 4 frequencies and
    more than 32 agents (one eigendecomposition costs about three dense solves),
    otherwise the dense reference.
    """
    if method not in METHODS:
        raise AnalysisError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    a = graphs.as_adjacency(adjacency)
    if method == "auto":
        n_omega = np.size(omega)
        method = "eig" if n_omega >= 4 and a.shape[0] > 32 and _is_symmetric(a) else "dense"
    if method == "eig":
        return h2_eig(a, omega, leader=leader, omega0=omega0)
    return h2_dense(a, omega, leader=leader, omega0=omega0)


# --------------------------------------------------------------------------- circulant


def h2_circulant(first_row: ArrayLike, omega: ArrayLike, omega0: float = 1.0) -> FloatArray:
    """H² of a circulant (weighted ring) graph from the first row of its adjacency.

    ``c_j`` is the weight between agents 0 and j (``c_j = c_{M−j}``, ``c_0`` a
    self-weight, usually 0).  ``μ_m = Σ_j (c_j/Σc) cos(2πjm/M) − 1`` via the FFT,
    ``p_m = 1/M``; the leader can be any agent.
    """
    c = np.asarray(first_row, dtype=float)
    if c.ndim != 1 or c.size < 2:
        raise AnalysisError("first_row must be a 1-D array of at least 2 weights")
    if np.any(c < 0) or not np.all(np.isfinite(c)):
        raise AnalysisError("circulant weights must be finite and non-negative")
    if not np.allclose(c[1:], c[1:][::-1], rtol=0, atol=1e-14 * max(1.0, float(c.max()))):
        raise AnalysisError("circulant weights must be symmetric, c_j = c_{M-j}")
    x, shape = _omega(omega, omega0)
    total = c.sum()
    if total <= 0:
        return np.zeros(shape)
    chat = c / total
    mu = np.fft.rfft(chat).real - 1.0  # modes 0 … ⌊M/2⌋
    m = c.size
    mult = np.full(mu.size, 2.0)
    mult[0] = 1.0
    if m % 2 == 0:
        mult[-1] = 1.0
    mu_nz, p_nz, p0 = _split_zero_modes(mu, mult / m)
    out = h2_spectral(mu_nz, p_nz, x, zero_weight=p0, shift=chat[0] - 1.0)
    return out.reshape(shape)


# --------------------------------------------------------------------------- ring


def h2_ring(n_followers: int, k: int, omega: ArrayLike, omega0: float = 1.0) -> FloatArray:
    """Closed-form H² of the ring of N followers and degree k (O(N) per ω, O(N) memory)."""
    return ring_response.h2_ring(n_followers, k, omega, omega0)


def h2_ring_sweep(
    n_followers: int,
    ks: ArrayLike,
    omega: ArrayLike,
    omega0: float = 1.0,
    *,
    progress: Progress | None = None,
) -> FloatArray:
    """H² of the ring for every k in ``ks`` and ω in ``omega``: shape (len(ks), len(ω)).

    :func:`marabunta.model.ring_response.h2_ring_sweep`: the eigenvalues in closed
    form a block of degrees at a time (bounded memory); for each k, q = 1/(ω² + μ²)
    is formed chunk by chunk of ω in a reused buffer (in cache) and contracted at once
    by a small GEMM.
    """
    ks_arr = np.atleast_1d(np.asarray(ks, dtype=np.int64))
    for k in np.unique(ks_arr):
        graphs.validate_model_k("ring", n_followers, int(k))
    return ring_response.h2_ring_sweep(n_followers, ks_arr, omega, omega0, progress=progress)


# --------------------------------------------------------------------------- models


def h2_mesh_sweep(
    n_followers: int, ks: ArrayLike, omega: ArrayLike, omega0: float = 1.0
) -> FloatArray:
    """H² of the 2D torus (N + 1 = L²) for every k: shape (len(ks), len(ω)).

    The spectra come from one running orbit sum over the degrees in ascending order
    (:func:`~marabunta.lab.theory.graphs.mesh_mu_blocks`), O(N²) for all k together.
    """
    x, _ = _omega(omega, omega0)
    m = int(n_followers) + 1
    ks_arr = np.atleast_1d(np.asarray(ks, dtype=np.int64))
    out = np.empty((ks_arr.size, x.size))
    sweep = RowSweep(x, m - 1)
    p = np.full(m - 1, 1.0 / m)
    for idx, mu in graphs.mesh_mu_blocks(m, ks_arr):
        for row, i in enumerate(idx):
            spec = mu[row, 1:]  # drop the μ = 0 mode (0, 0)
            out[i] = sweep.h2(spec, _features(spec, p, -1.0), 1.0 / m, -1.0)
    return out


DEFAULT_SAMPLES = 10


@dataclass(frozen=True)
class SampleAverage:
    """H² averaged over several graphs (the random regular model)."""

    members: tuple[NormalSpectrum | SymmetrisedSpectrum, ...]

    def h2(self, x: FloatArray) -> FloatArray:
        return np.mean([m.h2(x) for m in self.members], axis=0)


ModelSpectrum = NormalSpectrum | SymmetrisedSpectrum | SampleAverage


@lru_cache(maxsize=16)
def model_spectrum(
    model: str, n: int, k: int, seed: int = 0, samples: int = DEFAULT_SAMPLES
) -> ModelSpectrum:
    """Spectral data of a paper model (N = ``n`` followers, leader 0), cached.

    ``.h2(x)`` evaluates H² at ``x = ω/ω0`` (1-D array): O(N) per ω for ring, mesh and
    random regular graphs, O(N²) per ω for the caveman graph.
    """
    graphs.validate_model_k(model, n, k)
    m = int(n) + 1
    if model == "ring":
        mu, mult = graphs.ring_eigenvalues(n, k)
        return NormalSpectrum(mu, mult / m, 1.0 / m, -1.0)
    if model == "mesh":
        mu = graphs.mesh_eigenvalues(m, [k])[0, 1:]
        return NormalSpectrum(mu, np.full(mu.size, 1.0 / m), 1.0 / m, -1.0)
    if model == "caveman":
        return eig_spectrum(graphs.caveman(m, k))
    if isinstance(samples, bool) or int(samples) < 1:
        raise AnalysisError(f"samples must be a positive integer, got {samples!r}")
    members = tuple(
        eig_spectrum(graphs.random_regular(m, k, seed=int(seed) + j)) for j in range(int(samples))
    )
    return SampleAverage(members)


def h2_model(
    model: str,
    n: int,
    k: int,
    omega: ArrayLike,
    seed: int = 0,
    samples: int = DEFAULT_SAMPLES,
    omega0: float = 1.0,
) -> FloatArray:
    """H²(ω) of a paper model with N = ``n`` followers (``n + 1`` agents), leader 0.

    ``model`` in ``ring, mesh, caveman, random``; ``random`` averages H² over
    ``samples`` graphs seeded ``seed, seed + 1, …``.  Sizes: the mesh needs
    ``n + 1 = L²``, the caveman ``(k + 1) | (n + 1)``, random ``(n + 1)·k`` even.
    """
    if model not in graphs.MODELS:
        raise AnalysisError(f"model must be one of {', '.join(graphs.MODELS)}, got {model!r}")
    x, shape = _omega(omega, omega0)
    return model_spectrum(model, int(n), int(k), int(seed), int(samples)).h2(x).reshape(shape)


def h2_model_sweep(
    model: str,
    n: int,
    ks: Sequence[int] | ArrayLike,
    omega: ArrayLike,
    seed: int = 0,
    samples: int = DEFAULT_SAMPLES,
    omega0: float = 1.0,
    progress: Progress | None = None,
) -> FloatArray:
    """H² of ``model`` for every k in ``ks``: shape (len(ks), len(ω))."""
    if model not in graphs.MODELS:
        raise AnalysisError(f"model must be one of {', '.join(graphs.MODELS)}, got {model!r}")
    x, _ = _omega(omega, omega0)
    ks_arr = np.atleast_1d(np.asarray(ks, dtype=np.int64))
    for k in np.unique(ks_arr):
        graphs.validate_model_k(model, n, int(k))
    if model == "ring":
        return h2_ring_sweep(n, ks_arr, x, progress=progress)
    if model == "mesh":
        out = h2_mesh_sweep(n, ks_arr, x)
        if progress is not None:
            progress(1.0, f"mesh N={n}: {ks_arr.size} degrees")
        return out
    out = np.empty((ks_arr.size, x.size))
    for i, k in enumerate(ks_arr):
        out[i] = model_spectrum(model, int(n), int(k), int(seed), int(samples)).h2(x)
        if progress is not None:
            progress((i + 1) / ks_arr.size, f"{model} N={n}: k={k} ({i + 1}/{ks_arr.size})")
    return out

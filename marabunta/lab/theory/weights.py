"""Optimal distance-dependent weights on a ring (Methods, "Weight Optimization").

The N+1 agents (leader = agent 0) sit on a ring and the coupling depends only on
the ring distance d(i, j) = min(|i-j|, N+1-|i-j|) (Methods, Eq. linear_parametrization)::

    w_ij = sum_d c_d m^d_ij,   m^d_ij = 1 if d(i, j) = d else 0,   w_ii = -omega0,

with d = 1 .. D, D = floor((N+1)/2).  Every row holds n_d agents at distance d
(n_d = 2, except n_D = 1 when N+1 is even), so the normalisation of the Methods,
sum_j w_ij = 0 for every row, collapses to the single linear constraint

    sum_d n_d c_d = omega0,                     c_d >= 0.                      (1)

Fast path.  The full (N+1)x(N+1) matrix W is a symmetric circulant.  Its
eigenvalues are a cosine transform of its first row (one real FFT)::

    mu_m = -omega0 + sum_{j=1}^{N} w_{0j} cos(2 pi m j / (N+1)),  m = 0..N,

and the Schur complement of the full resolvent G = (i omega - W)^{-1} gives
h_i = G_{i0} / G_{00}, hence, for *any* symmetric circulant W,

    H^2 = (N+1) P / |Q|^2 - 1,   P = sum_m 1/(omega^2 + mu_m^2),  Q = sum_m 1/(i omega - mu_m).

Its gradient is dH^2/dc_d = sum_m (dH^2/dmu_m) (dmu_m/dc_d), and dmu_m/dc_d is the
same cosine kernel, so the chain rule is a second FFT: H^2(c) and its gradient
cost O(N log N) (N = 4096 takes well under a millisecond per evaluation).

Dense reference.  For a general W the gradient (Methods) follows from
H = R W_L with R = (i omega - W_F)^{-1}:  dH = R (dW_F H + dW_L), so::

    dH^2/dw_ij = [H^dag R]_i H_j + c.c.   (i, j followers),
    dH^2/dw_i0 = [H^dag R]_i + c.c.       (leader column),  dH^2/dw_0j = 0.

With H = R W_L the first line reads [W_L^dag R^dag R]_i [R W_L]_j + c.c.  The
Methods print [W_L^dag R^dag R^2]_i (W_L)_j, which equals this only when the
perturbation commutes with R; the finite-difference test pins down the form above.

Constrained maximisation.  The Methods add a quadratic penalty on the row sums
(a Lagrange term).  Because (1) is one linear equality plus bounds, the feasible
set is a (scaled) simplex and we impose it *exactly* by the change of variables

    c = omega0 q / S(q),    S(q) = sum_d n_d q_d,    q >= 0,

which maps the nonnegative orthant onto the simplex.  The chain rule gives
dH^2/dq = (omega0 g - n (g . c)) / S with g = dH^2/dc: the term n (g.c)/omega0 is
exactly the Lagrange-multiplier correction of the Methods with
lambda = (g . c) / omega0.  L-BFGS-B then handles the bounds q >= 0.  H^2 is
invariant under q -> s q, so a harmless term (S - 1)^2 / 2 (zero on the simplex,
invisible to c) pins the scale.  A result is "converged" when the KKT conditions
hold: g_d - lambda n_d ~ 0 where c_d > 0 and <= 0 where c_d = 0.

All-to-all (c_d = omega0/N) is always a KKT point (its gradient is parallel to n
by symmetry), so starting there would never leave it.  The optimiser uses a
small set of starts (uniform plus exponential profiles exp(-d/L)) and keeps the
best; none of them is built from the unweighted k*.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.fft as sfft
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import minimize

from marabunta.errors import AnalysisError
from marabunta.lab.theory import response

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
Progress = Callable[[float, str], None]

__all__ = [
    "WeightResult",
    "circulant_eigenvalues",
    "distance_multiplicities",
    "figure_2_top_right",
    "h2_circulant",
    "h2_circulant_grad",
    "h2_gradient_dense",
    "heaviside_fit",
    "heaviside_profile",
    "optimise_ring_weights",
    "ring_distance_gradient_dense",
    "ring_weight_matrix",
    "unweighted_k_star",
]


@dataclass(frozen=True)
class WeightResult:
    """Optimal distance profile.

    ``c[d-1]`` is the weight w_ij of a pair at ring distance d (absolute, i.e.
    it includes omega0: sum_d n_d c_d = omega0).  ``k_eff`` is the effective
    number of neighbours from :func:`heaviside_fit`.  ``kkt_residual`` is the
    relative violation of the first-order optimality conditions.
    """

    c: FloatArray
    h2: float
    k_eff: int
    iterations: int
    converged: bool
    kkt_residual: float = float("nan")


# --------------------------------------------------------------------------- ring geometry


def _check_n(n_followers: int) -> int:
    if int(n_followers) != n_followers or n_followers < 2:
        raise AnalysisError(f"n_followers must be an integer >= 2, got {n_followers!r}")
    return int(n_followers)


def _check_omega(omega: float) -> float:
    omega = float(omega)
    if not np.isfinite(omega) or omega <= 0.0:
        raise AnalysisError(f"omega must be a finite positive frequency, got {omega!r}")
    return omega


def _ring_offsets(n_followers: int) -> NDArray[np.intp]:
    """d(0, j) for j = 0..N on a ring of N+1 agents."""
    n = n_followers + 1
    j = np.arange(n)
    return np.minimum(j, n - j)


def distance_multiplicities(n_followers: int) -> NDArray[np.intp]:
    """n_d: how many agents sit at ring distance d = 1..D from any agent."""
    n_followers = _check_n(n_followers)
    d = _ring_offsets(n_followers)
    return np.bincount(d, minlength=(n_followers + 1) // 2 + 1)[1:]


def _check_c(c: ArrayLike, n_followers: int) -> FloatArray:
    c = np.asarray(c, dtype=float)
    n_dist = (n_followers + 1) // 2
    if c.shape != (n_dist,):
        raise AnalysisError(f"c must have length D = {n_dist} for N = {n_followers}, got {c.shape}")
    return c


def ring_weight_matrix(c: ArrayLike, n_followers: int, omega0: float = 1.0) -> FloatArray:
    """Dense W, w_ij = c_{d(i,j)} off the diagonal and w_ii = -omega0."""
    n_followers = _check_n(n_followers)
    c = _check_c(c, n_followers)
    n = n_followers + 1
    i = np.arange(n)
    dist = np.abs(i[:, None] - i[None, :])
    dist = np.minimum(dist, n - dist)
    return np.where(dist > 0, c[np.maximum(dist, 1) - 1], -float(omega0))


def circulant_eigenvalues(c: ArrayLike, n_followers: int, omega0: float = 1.0) -> FloatArray:
    """mu_m, m = 0..N: eigenvalues of the symmetric circulant W (one FFT of its first row)."""
    n_followers = _check_n(n_followers)
    c = _check_c(c, n_followers)
    d = _ring_offsets(n_followers)
    row = np.empty(n_followers + 1)
    row[0] = -float(omega0)
    row[1:] = c[d[1:] - 1]
    # The row is symmetric (row[j] = row[n-j]) so its DFT is real: a cosine transform.
    return sfft.fft(row).real


# --------------------------------------------------------------------------- fast H^2(c)


def _h2_from_mu(mu: FloatArray, omega: float) -> tuple[float, complex, float]:
    z = 1j * omega - mu
    p = float(np.sum(1.0 / (omega**2 + mu**2)))
    q = complex(np.sum(1.0 / z))
    return mu.size * p / abs(q) ** 2 - 1.0, q, p


def h2_circulant(c: ArrayLike, n_followers: int, omega: float, omega0: float = 1.0) -> float:
    """H^2 of the distance-weighted ring, O(N log N).

    H^2 = (N+1) sum 1/(omega^2+mu^2) / |sum 1/(i omega - mu)|^2 - 1  (Schur complement).
    """
    omega = _check_omega(omega)
    mu = circulant_eigenvalues(c, n_followers, omega0)
    return _h2_from_mu(mu, omega)[0]


def h2_circulant_grad(
    c: ArrayLike, n_followers: int, omega: float, omega0: float = 1.0
) -> tuple[float, FloatArray]:
    """H^2 and dH^2/dc_d (unconstrained partial derivatives), both O(N log N).

    With P, Q as in :func:`h2_circulant` and n = N+1::

        dH^2/dmu_m = n [ dP_m / |Q|^2 - P d|Q|^2_m / |Q|^4 ],
        dP_m = -2 mu_m / (omega^2 + mu_m^2)^2,   d|Q|^2_m = 2 Re[ conj(Q) / (i omega - mu_m)^2 ],
        dH^2/dw_{0j} = sum_m dH^2/dmu_m cos(2 pi m j / n)        (an FFT),
        dH^2/dc_d = sum_{j : d(0,j) = d} dH^2/dw_{0j}.
    """
    n_followers = _check_n(n_followers)
    omega = _check_omega(omega)
    mu = circulant_eigenvalues(c, n_followers, omega0)
    h2, q, p = _h2_from_mu(mu, omega)
    z = 1j * omega - mu
    q2 = abs(q) ** 2
    dp = -2.0 * mu / (omega**2 + mu**2) ** 2
    dq2 = 2.0 * np.real(np.conj(q) / z**2)
    g_mu = mu.size * (dp / q2 - p * dq2 / q2**2)
    g_row = sfft.fft(g_mu).real
    d = _ring_offsets(n_followers)
    grad = np.bincount(d[1:] - 1, weights=g_row[1:], minlength=(n_followers + 1) // 2)
    return h2, np.asarray(grad, dtype=np.float64)  # weighted: floats (the stubs say ints)


# --------------------------------------------------------------------------- dense reference


def h2_gradient_dense(W: ArrayLike, omega: float, leader: int = 0) -> tuple[float, FloatArray]:
    """H^2 and dH^2/dw_ij for a general (dense) W, the gradient of the Methods.

    Returns ``(h2, G)`` with ``G[i, j] = dH^2/dw_ij`` in the agents' indexing;
    the leader's row is zero (it does not follow the dynamics).  R = (i omega - W_F)^{-1},
    H = R W_L, y^dag = H^dag R::

        G_ij = 2 Re[conj(y_i) H_j]  (i, j followers),   G_i,leader = 2 Re[conj(y_i)].
    """
    W = np.asarray(W, dtype=float)
    omega = _check_omega(omega)
    n = W.shape[0]
    if W.shape != (n, n) or not 0 <= leader < n:
        raise AnalysisError(f"W must be square with the leader inside it, got {W.shape}")
    f = np.array([i for i in range(n) if i != leader])
    wf = W[np.ix_(f, f)]
    wl = W[f, leader]
    m = 1j * omega * np.eye(f.size) - wf
    h = np.linalg.solve(m, wl)
    # y = R^dag H solves (i omega - W_F)^dag y = H.
    y = np.linalg.solve(m.conj().T, h)
    grad = np.zeros((n, n))
    grad[np.ix_(f, f)] = 2.0 * np.real(np.conj(y)[:, None] * h[None, :])
    grad[f, leader] = 2.0 * np.real(np.conj(y))
    return float(np.sum(np.abs(h) ** 2)), grad


def ring_distance_gradient_dense(
    c: ArrayLike, n_followers: int, omega: float, omega0: float = 1.0
) -> tuple[float, FloatArray]:
    """Dense reference for :func:`h2_circulant_grad`: sum_ij dH^2/dw_ij m^d_ij (O(N^3))."""
    n_followers = _check_n(n_followers)
    W = ring_weight_matrix(c, n_followers, omega0)
    h2, g = h2_gradient_dense(W, omega)
    n = n_followers + 1
    i = np.arange(n)
    dist = np.abs(i[:, None] - i[None, :])
    dist = np.minimum(dist, n - dist)
    off = dist > 0
    grad = np.bincount(dist[off] - 1, weights=g[off], minlength=(n_followers + 1) // 2)
    return h2, np.asarray(grad, dtype=np.float64)  # weighted: floats (the stubs say ints)


# --------------------------------------------------------------------------- profiles


def heaviside_profile(n_followers: int, k: int, omega0: float = 1.0) -> FloatArray:
    """Unweighted ring with k neighbours (k/2 each side) as a distance profile."""
    n_followers = _check_n(n_followers)
    nd = distance_multiplicities(n_followers)
    if k == n_followers:
        return np.full(nd.size, omega0 / n_followers)
    if k < 2 or k % 2 or k > n_followers:
        raise AnalysisError(f"k must be even in [2, N] or N, got k={k} for N={n_followers}")
    c = np.zeros(nd.size)
    c[: k // 2] = omega0 / k
    return c


def heaviside_fit(c: ArrayLike, n_followers: int | None = None) -> int:
    """Effective number of neighbours k_eff of a distance profile.

    Least-squares fit of a step a * 1[d <= d0] to c_d with weights n_d (every pair
    counted once), over the cutoff d0 and the height a (a = mean of c_d for d <= d0):

        min_{d0, a}  sum_d n_d (c_d - a 1[d <= d0])^2,    k_eff = sum_{d <= d0} n_d.

    ``n_followers`` fixes the multiplicities n_d (needed only when N+1 is even, where
    the antipodal distance occurs once); by default N = 2 len(c).
    """
    c = np.asarray(c, dtype=float)
    if c.ndim != 1 or c.size == 0:
        raise AnalysisError("c must be a non-empty 1-D profile")
    if n_followers is None:
        n_followers = 2 * c.size
    nd = distance_multiplicities(n_followers).astype(float)
    if nd.size != c.size:
        raise AnalysisError(f"profile of length {c.size} does not fit N = {n_followers}")
    sw = np.cumsum(nd)
    swc = np.cumsum(nd * c)
    # Residual of the best step with cutoff d0 (index d0-1):
    #   sum n c^2 - (sum_{d<=d0} n c)^2 / sum_{d<=d0} n.
    sse = float(np.sum(nd * c**2)) - swc**2 / sw
    i0 = int(np.argmin(sse))
    return int(sw[i0])


def unweighted_k_star(
    n_followers: int, omega: float, omega0: float = 1.0, k_max: int | None = None
) -> int:
    """k*(omega) of the unweighted ring (even k <= k_max, and k = N).

    Uses the response engine's ring sweep (``response.h2_ring_sweep``).
    """
    n_followers = _check_n(n_followers)
    omega = _check_omega(omega)
    if k_max is None:
        k_max = n_followers
    ks = [k for k in range(2, min(k_max, n_followers) + 1, 2)]
    if n_followers not in ks:
        ks.append(n_followers)
    h2 = _ring_sweep(n_followers, ks, omega, omega0)
    return int(ks[int(np.argmax(h2))])


def _ring_sweep(n_followers: int, ks: Sequence[int], omega: float, omega0: float) -> FloatArray:
    """Unweighted ring H^2 for each k, from the response engine's blocked ring sweep."""
    return response.h2_ring_sweep(n_followers, list(ks), np.array([omega]), omega0)[:, 0]


# --------------------------------------------------------------------------- optimiser


def _kkt_residual(c: FloatArray, grad: FloatArray, nd: FloatArray, omega0: float) -> float:
    lam = float(grad @ c) / omega0
    r = grad - lam * nd
    active = c > 1e-12 * omega0
    viol = np.where(active, np.abs(r), np.maximum(r, 0.0))
    scale = max(abs(lam) * 2.0, float(np.max(np.abs(grad))), 1e-300)
    return float(np.max(viol) / scale)


def _optimise_from(
    q0: FloatArray,
    n_followers: int,
    omega: float,
    omega0: float,
    nd: FloatArray,
    max_iter: int,
) -> tuple[FloatArray, float, int]:
    def objective(q: FloatArray) -> tuple[float, FloatArray]:
        s = float(q @ nd)
        if s <= 0.0:
            # c -> 0 is the uncoupled limit, H^2 = 0; push back towards the simplex.
            return 0.5 * (s - 1.0) ** 2, (s - 1.0) * nd
        c = omega0 * q / s
        h2, g = h2_circulant_grad(c, n_followers, omega, omega0)
        gq = (omega0 * g - nd * float(g @ c)) / s
        return -h2 + 0.5 * (s - 1.0) ** 2, -gq + (s - 1.0) * nd

    res = minimize(
        objective,
        q0 / float(q0 @ nd),
        jac=True,
        method="L-BFGS-B",
        bounds=[(0.0, None)] * q0.size,
        options={"maxiter": max_iter, "ftol": 1e-15, "gtol": 1e-13, "maxcor": 20},
    )
    c = omega0 * res.x / float(res.x @ nd)
    return c, h2_circulant(c, n_followers, omega, omega0), int(res.nit)


def optimise_ring_weights(
    n_followers: int,
    omega: float,
    omega0: float = 1.0,
    *,
    starts: Sequence[ArrayLike] | None = None,
    lengths: Sequence[float] = (1.0, 4.0, 16.0, 64.0, 256.0),
    max_iter: int = 5000,
    tol: float = 1e-5,
) -> WeightResult:
    """Maximise H^2(omega) over nonnegative distance profiles c with sum_d n_d c_d = omega0.

    Starts: the uniform (all-to-all) profile, exp(-d/L) for each L in ``lengths``
    (clipped to the ring), and any extra ``starts`` (profiles or q vectors, rescaled).
    The best local optimum is returned; ``converged`` reports its KKT check (< tol).
    """
    n_followers = _check_n(n_followers)
    omega = _check_omega(omega)
    if omega0 <= 0:
        raise AnalysisError(f"omega0 must be positive, got {omega0!r}")
    nd = distance_multiplicities(n_followers).astype(float)
    d = np.arange(1, nd.size + 1, dtype=float)
    candidates: list[FloatArray] = [np.ones(nd.size)]
    candidates += [np.exp(-d / length) for length in lengths if length < nd.size]
    for s in starts or ():
        s = _check_c(s, n_followers)
        if np.any(s < 0) or not np.any(s > 0):
            raise AnalysisError("a start profile must be nonnegative and not all zero")
        candidates.append(s)

    best: tuple[FloatArray, float, int] | None = None
    total_iter = 0
    for q0 in candidates:
        c, h2, nit = _optimise_from(q0, n_followers, omega, omega0, nd, max_iter)
        total_iter += nit
        if best is None or h2 > best[1]:
            best = (c, h2, nit)
    assert best is not None
    c, h2, nit = best
    _, grad = h2_circulant_grad(c, n_followers, omega, omega0)
    kkt = _kkt_residual(c, grad, nd, omega0)
    k_eff = heaviside_fit(c, n_followers)
    log.debug(
        "weights N=%d omega=%g: H2=%.6g k_eff=%d kkt=%.2e (%d starts, %d iterations)",
        n_followers,
        omega,
        h2,
        k_eff,
        kkt,
        len(candidates),
        total_iter,
    )
    return WeightResult(
        c=c, h2=float(h2), k_eff=k_eff, iterations=total_iter, converged=kkt < tol, kkt_residual=kkt
    )


# --------------------------------------------------------------------------- figure


def figure_2_top_right(
    out: Path,
    progress: Progress,
    *,
    n_followers: int = 4096,
    profile_omegas: Sequence[float] = (1e-3, 3e-3, 1e-2, 3e-2, 0.1, 0.3, 1.0),
    k_omegas: ArrayLike | None = None,
) -> list[Path]:
    """Optimal weight profiles w(d) for N = 4096 at several omega, and k_eff(omega).

    Writes ``fig2_top_right_profiles.csv`` (omega, d, w/omega0), ``fig2_top_right_keff.csv``
    (omega, k_eff, unweighted k*, H^2 weighted and unweighted) and a two-panel PNG.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    k_grid = np.logspace(-3, 0, 19) if k_omegas is None else np.asarray(k_omegas, dtype=float)
    omegas = sorted(set(map(float, profile_omegas)) | set(map(float, k_grid)))
    results: dict[float, WeightResult] = {}
    kstar: dict[float, int] = {}
    h2_unw: dict[float, float] = {}
    for i, om in enumerate(omegas):
        progress(i / len(omegas), f"optimising weights N={n_followers} omega={om:.3g}")
        results[om] = optimise_ring_weights(n_followers, om)
        kstar[om] = unweighted_k_star(n_followers, om)
        h2_unw[om] = h2_circulant(heaviside_profile(n_followers, kstar[om]), n_followers, om)
    progress(1.0, "writing figure 2 top right")

    prof_csv = out / "fig2_top_right_profiles.csv"
    with prof_csv.open("w") as fh:
        fh.write("omega,d,w\n")
        for om in profile_omegas:
            for d, w in enumerate(results[float(om)].c, start=1):
                fh.write(f"{om:.6g},{d},{w:.10g}\n")
    keff_csv = out / "fig2_top_right_keff.csv"
    with keff_csv.open("w") as fh:
        fh.write("omega,k_eff,k_star_unweighted,h2_weighted,h2_unweighted,converged\n")
        for om in k_grid:
            r = results[float(om)]
            fh.write(
                f"{om:.6g},{r.k_eff},{kstar[float(om)]},{r.h2:.10g},{h2_unw[float(om)]:.10g},"
                f"{int(r.converged)}\n"
            )

    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(10, 4))
    distances = np.arange(1, (n_followers + 1) // 2 + 1)
    cmap = plt.get_cmap("viridis")
    for j, om in enumerate(profile_omegas):
        ax.step(
            distances,
            results[float(om)].c,
            where="mid",
            color=cmap(j / max(1, len(profile_omegas) - 1)),
            label=f"ω={om:g}",
        )
    ax.set(
        xscale="log",
        yscale="log",
        xlabel="ring distance d",
        ylabel="optimal weight $w_d/\\omega_0$",
        title=f"Optimal weights, N={n_followers}",
    )
    ax.set_ylim(0.5 / n_followers, 1.0)
    ax.legend(fontsize=7)
    ax2.plot(
        k_grid, [results[float(o)].k_eff for o in k_grid], "o-", label="weighted, Heaviside fit"
    )
    ax2.plot(k_grid, [kstar[float(o)] for o in k_grid], "k--", label="unweighted k*")
    ax2.set(
        xscale="log", yscale="log", xlabel="ω", ylabel="$k_{eff}$, $k^*$", title="Effective degree"
    )
    ax2.legend(fontsize=8)
    fig.tight_layout()
    png = out / "fig2_top_right.png"
    fig.savefig(png, dpi=120)
    plt.close(fig)
    return [prof_csv, keff_csv, png]

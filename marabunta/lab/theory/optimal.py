"""Optimal degree k*(ω), its power-law fit, and the characteristic frequencies.

- :func:`k_star` — the degree maximising H²(ω) over the valid degrees of a model.
- :func:`fit_power_law` — least squares of ``log k* = log K0 − γ log ω`` over the
  *bulk*: points with ``k_floor < k* < k_all``, i.e. without the all-to-all plateau
  below the finite-size jump and without the minimal-degree floor (k = 2, or 4 for
  the mesh) at high ω.  The quoted errors are the standard errors of ordinary least
  squares in log-log space; k* is an even integer (a staircase in ω), so they measure
  the scatter of the staircase around the line, not a statistical uncertainty.
- :func:`crossover` — the ω above which ``k_a`` beats ``k_b``, a root of
  ``log H²(k_a) − log H²(k_b)`` bracketed on a log grid and refined with brentq.
- :func:`finite_size_jump` — the ω at which k* leaves the all-to-all value: the
  smallest crossover of any k < k_all against all-to-all.
- :func:`floor_frequency` — the ω above which the minimal degree is optimal.
- :func:`paper_frequencies` — the three frequencies of the Results (ring, N = 2048).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Literal, NamedTuple, overload

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import stats
from scipy.optimize import brentq

from marabunta.errors import AnalysisError
from marabunta.lab.theory import graphs, response

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: the paper's ω grid of Figure 1: 200 log-spaced frequencies from 1e-4 to 10
FIG1_OMEGA: FloatArray = np.logspace(-4.0, 1.0, 200)
#: the paper's values (Results, ring of N = 2048 followers)
PAPER_FREQUENCIES = {"k30_beats_all": 2.24e-3, "k10_beats_k30": 1.38e-2, "k2_optimal": 0.278}
PAPER_FIT = {"K0": 1.56, "gamma": 0.56}

#: log-grid used to bracket roots before brentq
_GRID_RANGE = (1e-6, 1e3)
_GRID_POINTS = 361

__all__ = [
    "FIG1_OMEGA",
    "PAPER_FIT",
    "PAPER_FREQUENCIES",
    "PaperFrequencies",
    "PowerLawFit",
    "crossover",
    "default_ks",
    "finite_size_jump",
    "fit_model",
    "fit_power_law",
    "floor_frequency",
    "k_star",
    "paper_frequencies",
]


class PowerLawFit(NamedTuple):
    """``k* = K0 ω^−γ`` with standard errors."""

    K0: float
    gamma: float
    K0_err: float
    gamma_err: float


class PaperFrequencies(NamedTuple):
    """The three frequencies of the paper's Results for a ring of N followers."""

    k30_beats_all: float  # ω above which k = 30 beats all-to-all (k = N)
    k10_beats_k30: float  # ω above which k = 10 beats k = 30
    k2_optimal: float  # ω above which k = 2 is the optimal degree


# --------------------------------------------------------------------------- k*


def default_ks(model: str, n: int) -> IntArray:
    """The degrees scanned for ``model``: all valid ones, except for ``random``.

    Every random-regular degree costs ``samples`` graph generations and
    eigendecompositions, so there the scan is every valid k up to 32, then about 16
    log-spaced valid degrees, plus k = N (all-to-all).
    """
    ks = graphs.model_ks(model, n)
    if model != "random" or ks.size <= 48:
        return ks
    low = ks[ks <= 32]
    high = ks[ks > 32]
    targets = np.geomspace(high[0], high[-1], 16)
    picked = {int(high[np.abs(np.log(high) - np.log(t)).argmin()]) for t in targets}
    picked.add(int(ks[-1]))
    return np.array(sorted({*map(int, low), *picked}), dtype=np.int64)


def _positive_omega(omega: ArrayLike, omega0: float) -> tuple[FloatArray, tuple[int, ...]]:
    arr = np.asarray(omega, dtype=float)
    if not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        raise AnalysisError("k* needs finite frequencies omega > 0")
    if not np.isfinite(omega0) or omega0 <= 0:
        raise AnalysisError(f"omega0 must be a positive finite number, got {omega0!r}")
    return arr.ravel() / float(omega0), arr.shape


def k_star(
    model: str,
    n: int,
    omega: ArrayLike,
    ks: ArrayLike | None = None,
    *,
    seed: int = 0,
    samples: int = response.DEFAULT_SAMPLES,
    omega0: float = 1.0,
    progress: response.Progress | None = None,
) -> IntArray:
    """Optimal degree k*(ω) of ``model`` with N = ``n`` followers; shape of ``omega``.

    ``ks`` defaults to :func:`default_ks`.  Ties (only possible to rounding) go to the
    smaller degree.
    """
    x, shape = _positive_omega(omega, omega0)
    ks_arr = default_ks(model, n) if ks is None else np.atleast_1d(np.asarray(ks, np.int64))
    if ks_arr.size == 0:
        raise AnalysisError("ks must not be empty")
    h = response.h2_model_sweep(model, n, ks_arr, x, seed=seed, samples=samples, progress=progress)
    return ks_arr[np.argmax(h, axis=0)].reshape(shape)


def fit_power_law(
    omega: ArrayLike,
    k_star: ArrayLike,
    *,
    k_floor: float | None = None,
    k_all: float | None = None,
) -> PowerLawFit:
    """Fit ``k* = K0 ω^−γ`` over the bulk ``k_floor < k* < k_all``.

    ``k_floor`` defaults to the smallest and ``k_all`` to the largest k* given (the
    minimal degree and all-to-all when the ω range covers both ends).
    """
    w = np.asarray(omega, dtype=float).ravel()
    k = np.asarray(k_star, dtype=float).ravel()
    if w.size != k.size:
        raise AnalysisError(f"omega and k_star differ in length: {w.size} vs {k.size}")
    if np.any(w <= 0) or np.any(k <= 0):
        raise AnalysisError("fit_power_law needs omega > 0 and k_star > 0")
    lo = float(k.min()) if k_floor is None else float(k_floor)
    hi = float(k.max()) if k_all is None else float(k_all)
    bulk = (k > lo) & (k < hi)
    if np.count_nonzero(bulk) < 3 or np.unique(k[bulk]).size < 2:
        raise AnalysisError(
            f"too few bulk points for a power-law fit ({np.count_nonzero(bulk)} with"
            f" {lo:g} < k* < {hi:g}); widen the omega range"
        )
    res = stats.linregress(np.log(w[bulk]), np.log(k[bulk]))
    k0 = float(np.exp(res.intercept))
    log.info("power-law fit over %d bulk points", np.count_nonzero(bulk))
    return PowerLawFit(k0, -float(res.slope), k0 * float(res.intercept_stderr), float(res.stderr))


def fit_model(
    model: str,
    n: int,
    omega: ArrayLike | None = None,
    *,
    seed: int = 0,
    samples: int = response.DEFAULT_SAMPLES,
    progress: response.Progress | None = None,
) -> tuple[PowerLawFit, FloatArray, IntArray]:
    """k* of ``model`` on ``omega`` (default :data:`FIG1_OMEGA`) and its bulk fit.

    The floor and all-to-all bounds are the model's smallest and largest valid degree.
    Returns ``(fit, omega, k_star)``.
    """
    w = FIG1_OMEGA if omega is None else np.asarray(omega, dtype=float).ravel()
    ks = default_ks(model, n)
    ksw = k_star(model, n, w, ks, seed=seed, samples=samples, progress=progress)
    fit = fit_power_law(w, ksw, k_floor=int(ks[0]), k_all=int(ks[-1]))
    return fit, w, ksw


# --------------------------------------------------------------------------- crossings


def _h2_function(
    model: str, n: int, k: int, seed: int, samples: int
) -> Callable[[FloatArray], FloatArray]:
    return response.model_spectrum(model, int(n), int(k), int(seed), int(samples)).h2


def _refine(f: Callable[[float], float], lo: float, hi: float) -> float:
    """Root of ``f(log ω)`` in ``[log lo, log hi]``; returns ω."""
    t = brentq(f, np.log(lo), np.log(hi), xtol=1e-13, rtol=4 * np.finfo(float).eps)
    return float(np.exp(t))


def crossover(
    n: int,
    k_a: int,
    k_b: int,
    *,
    model: str = "ring",
    omega_range: tuple[float, float] = _GRID_RANGE,
    n_grid: int = _GRID_POINTS,
    seed: int = 0,
    samples: int = response.DEFAULT_SAMPLES,
    omega0: float = 1.0,
) -> float:
    """The ω above which degree ``k_a`` gives a higher H² than ``k_b``.

    ``f(ω) = log H²(k_a) − log H²(k_b)`` is sampled on a log grid over
    ``omega_range``; the last change from ``f <= 0`` to ``f > 0`` (after which k_a
    wins up to the end of the range) is refined with brentq.  AnalysisError if k_a does
    not beat k_b at the top of the range or already wins at its bottom.
    """
    if k_a == k_b:
        raise AnalysisError("crossover needs two different degrees")
    lo, hi = omega_range
    if not (0 < lo < hi and np.isfinite(hi)):
        raise AnalysisError(f"omega_range must satisfy 0 < lo < hi, got {omega_range}")
    fa = _h2_function(model, n, k_a, seed, samples)
    fb = _h2_function(model, n, k_b, seed, samples)
    grid = np.geomspace(lo, hi, int(n_grid)) / float(omega0)

    def f(t: float) -> float:
        x = np.array([np.exp(t)])
        return float(np.log(fa(x)[0]) - np.log(fb(x)[0]))

    diff = np.log(fa(grid)) - np.log(fb(grid))
    if not diff[-1] > 0:
        raise AnalysisError(
            f"k={k_a} does not beat k={k_b} at omega={hi:g}; no crossover in {omega_range}"
        )
    losing = np.flatnonzero(diff <= 0)
    if losing.size == 0:
        raise AnalysisError(f"k={k_a} beats k={k_b} over the whole range {omega_range}")
    i = int(losing[-1])
    return _refine(f, grid[i], grid[i + 1]) * float(omega0)


def _jump(
    model: str, n: int, ks: IntArray, grid: FloatArray, seed: int, samples: int
) -> tuple[float, int]:
    """Smallest crossover against all-to-all near the first grid point where it loses."""
    k_all = int(ks[-1])
    h = response.h2_model_sweep(model, n, ks, grid, seed=seed, samples=samples)
    off = np.flatnonzero(ks[np.argmax(h, axis=0)] != k_all)
    if off.size == 0 or off[0] == 0:
        raise AnalysisError("the all-to-all plateau does not end inside the frequency range")
    i = int(off[0])
    lo, hi = grid[i - 1], grid[i]
    candidates = [int(ks[j]) for j in np.argsort(h[:, i])[::-1] if ks[j] != k_all][:8]
    f_all = _h2_function(model, n, k_all, seed, samples)
    roots: list[tuple[float, int]] = []
    for k in candidates:
        fk = _h2_function(model, n, k, seed, samples)

        def g(t: float, fk: Callable[[FloatArray], FloatArray] = fk) -> float:
            x = np.array([np.exp(t)])
            return float(np.log(fk(x)[0]) - np.log(f_all(x)[0]))

        if g(np.log(lo)) <= 0 < g(np.log(hi)):
            roots.append((_refine(g, lo, hi), k))
    return min(roots) if roots else (float(hi), candidates[0])


@overload
def finite_size_jump(
    model: str,
    n: int,
    *,
    ks: ArrayLike | None = ...,
    omega_range: tuple[float, float] = ...,
    n_grid: int = ...,
    seed: int = ...,
    samples: int = ...,
    omega0: float = ...,
    with_k: Literal[False] = ...,
) -> float: ...
@overload
def finite_size_jump(
    model: str,
    n: int,
    *,
    ks: ArrayLike | None = ...,
    omega_range: tuple[float, float] = ...,
    n_grid: int = ...,
    seed: int = ...,
    samples: int = ...,
    omega0: float = ...,
    with_k: Literal[True],
) -> tuple[float, int]: ...
def finite_size_jump(
    model: str,
    n: int,
    *,
    ks: ArrayLike | None = None,
    omega_range: tuple[float, float] = (1e-6, 10.0),
    n_grid: int = _GRID_POINTS,
    seed: int = 0,
    samples: int = response.DEFAULT_SAMPLES,
    omega0: float = 1.0,
    with_k: bool = False,
) -> float | tuple[float, int]:
    """The ω where k* jumps from all-to-all to the bulk (``(ω, k)`` if ``with_k``).

    It is the smallest ω at which any k < k_all beats all-to-all; ``k`` is that degree.
    """
    ks_arr = default_ks(model, n) if ks is None else np.atleast_1d(np.asarray(ks, np.int64))
    ks_arr = np.unique(ks_arr)
    grid = np.geomspace(*omega_range, int(n_grid)) / float(omega0)
    w, k = _jump(model, n, ks_arr, grid, seed, samples)
    w *= float(omega0)
    return (w, k) if with_k else w


def floor_frequency(
    model: str,
    n: int,
    *,
    ks: ArrayLike | None = None,
    omega_range: tuple[float, float] = (1e-4, 1e3),
    n_grid: int = _GRID_POINTS,
    seed: int = 0,
    samples: int = response.DEFAULT_SAMPLES,
    omega0: float = 1.0,
) -> float:
    """The ω above which the minimal degree (k = 2; 4 for the mesh) is optimal.

    The largest crossover of the minimal degree against the runner-up degrees near the
    last grid point where it is not yet optimal.
    """
    ks_arr = default_ks(model, n) if ks is None else np.atleast_1d(np.asarray(ks, np.int64))
    ks_arr = np.unique(ks_arr)
    grid = np.geomspace(*omega_range, int(n_grid)) / float(omega0)
    k_min = int(ks_arr[0])
    # roots of log H²(k) − log H²(k_min) where k_min takes over
    h = response.h2_model_sweep(model, n, ks_arr, grid, seed=seed, samples=samples)
    best = ks_arr[np.argmax(h, axis=0)]
    off = np.flatnonzero(best != k_min)
    if off.size == 0 or off[-1] == grid.size - 1:
        raise AnalysisError("the minimal-degree regime is not inside the frequency range")
    i = int(off[-1])
    candidates = [int(ks_arr[j]) for j in np.argsort(h[:, i])[::-1] if ks_arr[j] != k_min][:8]
    roots = []
    for k in candidates:
        try:
            roots.append(
                crossover(
                    n,
                    k_min,
                    k,
                    model=model,
                    omega_range=(grid[i], grid[i + 1]),
                    n_grid=3,
                    seed=seed,
                    samples=samples,
                )
            )
        except AnalysisError:
            continue
    if not roots:
        return float(grid[i + 1]) * float(omega0)
    return max(roots) * float(omega0)


def paper_frequencies(n: int = 2048, omega0: float = 1.0) -> PaperFrequencies:
    """The Results' three frequencies for a ring of ``n`` followers (paper: N = 2048).

    ``k30_beats_all`` = crossover(n, 30, n); ``k10_beats_k30`` = crossover(n, 10, 30);
    ``k2_optimal`` = :func:`floor_frequency` of the ring over all even k.
    """
    if n < 30:
        raise AnalysisError(f"paper_frequencies needs N >= 30 followers, got {n}")
    return PaperFrequencies(
        crossover(n, 30, n, omega0=omega0),
        crossover(n, 10, 30, omega0=omega0),
        floor_frequency("ring", n, omega0=omega0),
    )

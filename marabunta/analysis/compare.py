"""Experiment against theory: H²/N of logged runs beside the linear prediction, and ω0 fitted.

A run's experimental H_i is the time average of cos(θ_i − θ_L) under a
continuously rotating leader: the phase lag of a unit phasor, not the gain
|h_i| of a sinusoid.  The prediction therefore maps the LTI response through
:func:`marabunta.analysis.theory.simulate.predicted_H_i` (see
docs/experiment-vs-theory.md), with the experiment's f in Hz mapped to the
model's ω = 2πf/ω0.  ω0, the agents' effective response frequency (rad/s), is
the one free parameter, fitted by least squares on log ω0; its 1σ uncertainty
comes from the Jacobian at the optimum, σ² = s²/(JᵀJ), s² = RSS/(n − 1).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from marabunta.analysis.choose import model_frequency
from marabunta.analysis.experiment import Response, load_run, response
from marabunta.errors import AnalysisError, LogFormatError

log = logging.getLogger(__name__)

MAPPINGS = ("phase", "lti")


@dataclass
class RunResult:
    """One run's parameters and measured response."""

    path: Path
    run_id: str
    k: int
    frequency: float
    n_followers: int
    response: Response

    @property
    def h2n(self) -> float:
        return self.response.H2_over_N


@dataclass
class Fit:
    """The fitted effective agent frequency."""

    omega0: float
    sigma: float  # 1σ, rad/s
    rss: float
    n_runs: int
    mapping: str

    def to_json(self) -> dict[str, Any]:
        return {
            "omega0": self.omega0,
            "omega0_sigma": self.sigma,
            "rss": self.rss,
            "n_runs": self.n_runs,
            "mapping": self.mapping,
        }


def find_run_dirs(paths: Iterable[str | Path]) -> list[Path]:
    """Every folder below ``paths`` that directly holds robot logs (``*.jsonl``)."""
    found: set[Path] = set()
    for item in paths:
        p = Path(item)
        if not p.exists():
            raise LogFormatError(f"{p}: no such file or directory")
        if p.is_file():
            found.add(p.parent)
            continue
        found.update(f.parent for f in p.rglob("*.jsonl"))
    if not found:
        raise LogFormatError("no run logs (*.jsonl) found in " + ", ".join(map(str, paths)))
    return sorted(found)


def analyse_runs(paths: Iterable[str | Path], transient: float = 0.0) -> list[RunResult]:
    """Load and measure every run found below ``paths``."""
    out = []
    for d in find_run_dirs(paths):
        run = load_run(d)
        if run.network not in ("ring", "all") or run.k is None:
            log.warning("%s: not a ring run (network %r); skipped", d, run.network)
            continue
        if not run.frequency > 0:
            log.warning("%s: leader frequency is %r; skipped", d, run.frequency)
            continue
        out.append(
            RunResult(
                d,
                run.run_id,
                int(run.k),
                run.frequency,
                run.n_followers,
                response(run, transient=transient),
            )
        )
    if not out:
        raise LogFormatError("no analysable ring runs found")
    return out


def predict_h2n(
    n_followers: int, k: int, frequency_hz: float, omega0: float, mapping: str = "phase"
) -> float:
    """Predicted experimental H²/N of a ring of N followers with degree k."""
    from marabunta.analysis.theory import graphs
    from marabunta.analysis.theory import response as lti

    if mapping not in MAPPINGS:
        raise AnalysisError(f"unknown mapping {mapping!r} (known: {', '.join(MAPPINGS)})")
    if mapping == "lti":
        w = model_frequency(frequency_hz, omega0)
        return float(lti.h2_ring(n_followers, k, np.array([w]))[0]) / n_followers
    from marabunta.analysis.theory.simulate import predicted_H_i

    h = np.asarray(predicted_H_i(graphs.ring(n_followers, k), frequency_hz, omega0, mapping))
    return float(np.sum(h * h)) / n_followers


def fit_omega0(
    results: Sequence[RunResult],
    mapping: str = "phase",
    bounds: tuple[float, float] = (0.05, 500.0),
) -> Fit:
    """Least-squares ω0 (rad/s) matching predicted to measured H²/N over the runs."""
    from scipy.optimize import least_squares

    if not results:
        raise AnalysisError("fitting omega0 needs at least one run")
    measured = np.array([r.h2n for r in results])

    def residuals(p: np.ndarray) -> np.ndarray:
        w0 = math.exp(float(p[0]))
        pred = [predict_h2n(r.n_followers, r.k, r.frequency, w0, mapping) for r in results]
        return np.asarray(pred) - measured

    lo, hi = (math.log(b) for b in bounds)
    # coarse scan first: the residual is not convex in ω0 across the lock/slip transition
    grid = np.linspace(lo, hi, 61)
    costs = [float(np.sum(residuals(np.array([g])) ** 2)) for g in grid]
    start = float(grid[int(np.argmin(costs))])
    sol = least_squares(residuals, x0=[start], bounds=([lo], [hi]), x_scale=[1.0], diff_step=1e-4)
    omega0 = math.exp(float(sol.x[0]))
    rss = float(np.sum(sol.fun**2))
    n = len(results)
    jtj = float(sol.jac[:, 0] @ sol.jac[:, 0])
    if n > 1 and jtj > 0:
        sigma_log = math.sqrt(rss / (n - 1) / jtj)
        sigma = omega0 * sigma_log
    else:
        sigma = math.inf
    return Fit(omega0, sigma, rss, n, mapping)


def plot_comparison(
    results: Sequence[RunResult], fit: Fit | None, path: str | Path, n_grid: int = 0
) -> Path:
    """Measured H²/N against k for each leader frequency, beside the predictions."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 5), constrained_layout=True)
    freqs = sorted({r.frequency for r in results})
    cmap = plt.get_cmap("plasma")
    for j, f in enumerate(freqs):
        colour = cmap(j / max(1, len(freqs) - 1) * 0.85)
        runs = sorted((r for r in results if r.frequency == f), key=lambda r: r.k)
        ax.plot(
            [r.k for r in runs],
            [r.h2n for r in runs],
            "o",
            color=colour,
            ms=7,
            label=f"{f:g} Hz measured",
        )
        if fit is not None:
            n = runs[0].n_followers
            ks = np.arange(2, n + 1, 2)
            pred = [predict_h2n(n, int(k), f, fit.omega0, fit.mapping) for k in ks]
            lti = [predict_h2n(n, int(k), f, fit.omega0, "lti") for k in ks]
            ax.plot(ks, pred, "-", color=colour, lw=1.5)
            ax.plot(ks, lti, ":", color=colour, lw=1.2)
    ax.set_xlabel("k (ring neighbours)")
    ax.set_ylabel("H²/N")
    ax.set_ylim(-0.02, 1.02)
    title = "experiment (dots)"
    if fit is not None:
        title += (
            f", {fit.mapping}-mapped theory (lines), LTI |h|² (dotted); "
            f"ω0 = {fit.omega0:.3g} ± {fit.sigma:.2g} rad/s"
        )
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8)
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out

"""Experiment against theory: H²/N of logged runs beside the linear prediction, and ω0 fitted.

A run's experimental H_i is the time average of cos(θ_i − θ_L) under a
continuously rotating leader: the phase lag of a unit phasor, not the gain
|h_i| of a sinusoid.  The prediction therefore maps the LTI response through
:func:`marabunta.lab.theory.simulate.predicted_H_i` (see
docs/experiment-vs-theory.md), with the experiment's f in Hz mapped to the
model's ω = 2πf (1/ω0 + τ).  τ is the mean age of the information the robots act
on, :func:`marabunta.behaviour.phase_lock.information_age` of the control period
ΔT that each run's log headers record (never an assumed 0.1 s), so runs at
different periods share one ω0.  ω0, the agents' own response rate (rad/s), is
the one free parameter, fitted by least squares on log ω0; its 1σ uncertainty
comes from the Jacobian at the optimum, σ² = s²/(JᵀJ), s² = RSS/(n − 1).
"""

from __future__ import annotations

import functools
import logging
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from marabunta.errors import AnalysisError, LogFormatError
from marabunta.lab.analysis import metrics
from marabunta.lab.analysis.experiment import Response, load_run, response, run_start
from marabunta.lab.analysis.validity import Verdict, judge_run_dir
from marabunta.logs.segments import find_logs
from marabunta.model import phase_lock
from marabunta.model.phase_lock import information_age
from marabunta.model.predict import model_frequency

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]

#: "phase" (default), "ramp", "phasor", "real": see theory.simulate.predicted_H_i;
#: "run": the phase-locking protocol integrated over each run's own span, from the
#: headings its robots started at (:func:`predict_runs`);
#: "lti": the paper's |h_i|² read at ω = 2πf/ω0, for comparison.
MAPPINGS = ("phase", "ramp", "phasor", "real", "run", "lti")


@dataclass
class RunResult:
    """One run's parameters and measured response."""

    path: Path
    run_id: str
    k: int
    frequency: float
    n_followers: int
    response: Response
    clock_offsets: dict[int, float] | None = None  # s, removed before measuring
    period: float = math.nan  # ΔT (s) from the log headers
    speedup: float = 1.0  # clock acceleration from the log headers
    leader_id: int = 0
    origin: float = math.nan  # clock s at which the run started (run_start)
    start_lags: dict[int, float] = field(default_factory=dict)  # θ_L − θ_i there (rad)
    verdict: Verdict | None = None  # did the run hold its clock (validity.judge)
    motion: dict[str, Any] = field(default_factory=dict)  # metrics.compute of the run

    @property
    def valid(self) -> bool:
        return self.verdict is None or self.verdict.valid

    @property
    def h2n(self) -> float:
        return self.response.H2_over_N

    @property
    def latency(self) -> float:
        """τ (s), the mean age of the information the followers act on."""
        return information_age(self.period)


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
    """Every folder below ``paths`` that directly holds robot logs (``*.jsonl[.gz]``)."""
    found: set[Path] = set()
    for item in paths:
        p = Path(item)
        if not p.exists():
            raise LogFormatError(f"{p}: no such file or directory")
        if p.is_file():
            found.add(p.parent)
            continue
        found.update(f.parent for f in find_logs(p))
    if not found:
        where = ", ".join(map(str, paths))
        raise LogFormatError(f"no run logs (*.jsonl, *.jsonl.gz) found in {where}")
    return sorted(found)


def analyse_runs(
    paths: Iterable[str | Path], transient: float = 0.0, align: str = "auto"
) -> list[RunResult]:
    """Load, measure and judge (:func:`validity.judge`, over the measured window) every
    run found below ``paths`` (``align``: see :func:`load_run`)."""
    out = []
    for d in find_run_dirs(paths):
        run = load_run(d, align=align)
        if run.network not in ("ring", "all") or run.k is None:
            why = "its ring rewired itself (k: adaptive)" if run.network == "ring" else ""
            log.warning("%s: not a fixed ring (%s); skipped", d, why or f"network {run.network!r}")
            continue
        if run.schedule is not None:  # one frequency per run is what the fit predicts
            log.warning(
                "%s: the leader followed a schedule; skipped (its prediction: marabunta "
                "swarm --schedule prints it, marabunta theory schedule computes it)",
                d,
            )
            continue
        if not run.frequency > 0:
            log.warning("%s: leader frequency is %r; skipped", d, run.frequency)
            continue
        origin, lags = run_start(run)
        if run.period is None:
            raise LogFormatError(
                f"{d}: the follower logs' headers give no control period (period or "
                "config.control.period); the prediction needs each run's ΔT"
            )
        resp = response(run, transient=transient)
        out.append(
            RunResult(
                d,
                run.run_id,
                int(run.k),
                run.frequency,
                run.n_followers,
                resp,
                None if run.offsets is None else run.offsets.offsets,
                run.period,
                1.0 if run.speedup is None else run.speedup,
                run.leader_id,
                origin,
                lags,
                judge_run_dir(run, resp.t_start, resp.t_end, d),
                metrics.compute(run, metrics.run_arena(run)),
            )
        )
    if not out:
        raise LogFormatError("no analysable ring runs found")
    return out


@functools.lru_cache(maxsize=4096)
def predict_h2n(
    n_followers: int,
    k: int,
    frequency_hz: float,
    omega0: float,
    mapping: str = "phase",
    latency: float = 0.0,
) -> float:
    """Predicted experimental H²/N of a ring of N followers with degree k.

    ``latency`` τ (s): the agents respond at ω0 to information τ old, i.e. at the
    effective rate ω0 / (1 + ω0 τ).  Memoised: the ω0 fit, the plot and the report
    ask for the same points, and repeated runs of one (k, f) share them.
    """
    from marabunta.lab.theory import graphs
    from marabunta.lab.theory import response as lti

    if mapping not in MAPPINGS:
        raise AnalysisError(f"unknown mapping {mapping!r} (known: {', '.join(MAPPINGS)})")
    if mapping == "run":
        raise AnalysisError("the run mapping predicts logged runs: use predict_runs")
    if mapping == "lti":
        w = model_frequency(frequency_hz, omega0, latency)
        return float(lti.h2_ring(n_followers, k, np.array([w]))[0]) / n_followers
    from marabunta.lab.theory.simulate import predicted_H_i

    h = np.asarray(
        predicted_H_i(graphs.ring(n_followers, k), frequency_hz, omega0, mapping, latency=latency)
    )
    return float(np.sum(h * h)) / n_followers


#: (run path, run id, window, ω0) -> predicted H²/N of the "run" mapping
_RUN_PREDICTIONS: dict[tuple[str, str, float, float, float], float] = {}


def predict_runs(results: Sequence[RunResult], omega0: float, mapping: str = "phase") -> FloatArray:
    """Predicted H²/N of each run: :func:`predict_h2n` at its (N, k, f, τ), or for
    ``mapping="run"`` the phase-locking protocol integrated from the run's start lags
    over its own span and averaged over its measured window.

    "run" is what a run that has not settled measures: a ring of hundreds of robots
    with few neighbours relaxes over 10/λ_min, hours of model time.  Model time is
    s = t / (1/ω0 + τ) from the run's origin (:func:`run_start`).  Runs that share
    N, f, τ and window are integrated as one batch, one network per run.
    """
    if mapping != "run":
        return np.array(
            [
                predict_h2n(r.n_followers, r.k, r.frequency, omega0, mapping, r.latency)
                for r in results
            ]
        )
    out = np.empty(len(results))
    groups: dict[tuple[int, float, float, float, float], list[int]] = {}
    for i, r in enumerate(results):
        key = (str(r.path), r.run_id, r.response.t_start, r.response.t_end, omega0)
        if key in _RUN_PREDICTIONS:
            out[i] = _RUN_PREDICTIONS[key]
            continue
        if sorted([r.leader_id, *r.start_lags]) != list(range(r.n_followers + 1)):
            raise AnalysisError(
                f"{r.path}: the run mapping needs robot ids 0..{r.n_followers} (the ring's "
                f"order), got {sorted([r.leader_id, *r.start_lags])}"
            )
        scale = 1.0 / omega0 + r.latency
        s0 = (r.response.t_start - r.origin) / scale
        s1 = (r.response.t_end - r.origin) / scale
        if not 0.0 <= s0 < s1:
            raise AnalysisError(f"{r.path}: the window starts before the run's origin")
        gkey = (r.n_followers, r.frequency, r.latency, round(s0, 9), round(s1, 9))
        groups.setdefault(gkey, []).append(i)
    from marabunta.lab.theory import graphs

    for (n, f, tau, s0, s1), idx in groups.items():
        runs = [results[i] for i in idx]
        nets = np.stack([graphs.ring(n, r.k) for r in runs])
        # the ring is the same from every robot: agent j is robot (leader + j) mod (N + 1)
        phi0 = np.array(
            [[r.start_lags[(r.leader_id + j) % (n + 1)] for j in range(1, n + 1)] for r in runs]
        )
        x = 2.0 * math.pi * f * (1.0 / omega0 + tau)
        h = phase_lock.phase_averaged_batch(nets, 0, x, phi0, s0, s1)
        for i, r, hi in zip(idx, runs, h, strict=True):
            out[i] = float(np.sum(hi * hi)) / n
            key = (str(r.path), r.run_id, r.response.t_start, r.response.t_end, omega0)
            _RUN_PREDICTIONS[key] = out[i]
    return out


def fit_omega0(
    results: Sequence[RunResult],
    mapping: str = "phase",
    bounds: tuple[float, float] = (0.2, 200.0),
) -> Fit:
    """Least-squares ω0 (rad/s) matching predicted to measured H²/N over the runs.

    The cost is one-dimensional and, across the lock/slip transition, neither convex
    nor smooth: a log-spaced scan finds the basin, a bounded Brent search refines it
    between the scan's neighbours, and the Jacobian for σ is a central difference
    of 1% in ω0 (wider than the cost's small-scale roughness).
    """
    from scipy.optimize import minimize_scalar

    if not results:
        raise AnalysisError("fitting omega0 needs at least one run")
    measured = np.array([r.h2n for r in results])

    def residuals(log_w0: float) -> np.ndarray:
        return predict_runs(results, math.exp(log_w0), mapping) - measured

    def cost(log_w0: float) -> float:
        return float(np.sum(residuals(log_w0) ** 2))

    lo, hi = (math.log(b) for b in bounds)
    grid = np.linspace(lo, hi, 31)  # 26% steps in ω0
    costs = [cost(float(g)) for g in grid]
    i = int(np.argmin(costs))
    a, b = float(grid[max(i - 1, 0)]), float(grid[min(i + 1, grid.size - 1)])
    best = minimize_scalar(cost, bounds=(a, b), method="bounded", options={"xatol": 1e-4})
    x = float(best.x) if best.fun <= costs[i] else float(grid[i])
    omega0 = math.exp(x)
    rss = cost(x)
    n = len(results)
    h = 0.01
    jac = (residuals(x + h) - residuals(x - h)) / (2 * h)
    jtj = float(jac @ jac)
    sigma = omega0 * math.sqrt(rss / (n - 1) / jtj) if n > 1 and jtj > 0 else math.inf
    return Fit(omega0, sigma, rss, n, mapping)


def plot_comparison(results: Sequence[RunResult], fit: Fit | None, path: str | Path) -> Path:
    """Measured H²/N against k for each leader frequency, beside the predictions."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 5), constrained_layout=True)
    groups = sorted({(r.frequency, r.period) for r in results})
    several_periods = len({p for _, p in groups}) > 1
    cmap = plt.get_cmap("plasma")
    for j, (f, period) in enumerate(groups):
        colour = cmap(j / max(1, len(groups) - 1) * 0.85)
        runs = sorted(
            (r for r in results if (r.frequency, r.period) == (f, period)), key=lambda r: r.k
        )
        dt = f", ΔT {period:g} s" if several_periods else ""
        ax.plot(
            [r.k for r in runs],
            [r.h2n for r in runs],
            "o",
            color=colour,
            ms=7,
            label=f"{f:g} Hz{dt} measured",
        )
        if fit is not None:
            n = runs[0].n_followers
            tau = runs[0].latency
            ks = np.arange(2, n + 1, 2)
            if fit.mapping == "run":  # a prediction per run, from its own start
                pred_k = [r.k for r in runs]
                pred = list(predict_runs(runs, fit.omega0, "run"))
            else:
                # beyond 40 followers, at the measured k only: a settled prediction of a
                # sparse ring of hundreds relaxes over hours of model time
                pred_k = list(ks) if n <= 40 else sorted({r.k for r in runs})
                pred = [predict_h2n(n, int(k), f, fit.omega0, fit.mapping, tau) for k in pred_k]
            lti = [predict_h2n(n, int(k), f, fit.omega0, "lti", tau) for k in ks]
            ax.plot(pred_k, pred, "x-" if fit.mapping == "run" else "-", color=colour, lw=1.5)
            ax.plot(ks, lti, ":", color=colour, lw=1.2)
    ax.set_xlabel("k (ring neighbours)")
    ax.set_ylabel("H²/N")
    ax.set_ylim(-0.02, 1.02)
    title = "experiment (dots)"
    if fit is not None:
        each = ", x: each run" if fit.mapping == "run" else ""
        title += (
            f", {fit.mapping}-mapped theory (lines{each}), "
            "LTI |h|² (dotted); "
            f"ω0 = {fit.omega0:.3g} ± {fit.sigma:.2g} rad/s"
        )
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8)
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out

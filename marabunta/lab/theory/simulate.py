"""Nonlinear heading consensus with a rotating leader (Methods, "Heading Consensus Experiments").

Protocol (Eq. heading_consensus), for robots 0..N on a ring network in robot-id
order (k/2 neighbours each side, robot 0 the leader, k = N all-to-all):

* the leader turns at a constant rate, theta_L(t) = theta0 + 2 pi f t;
* every link (i <- j) refreshes i's copy of theta_j once per Delta T, each link at
  its own random phase ("not concurrently"), with an optional extra delay;
* every follower recomputes its target once per Delta T, at its own random phase,
  as the angular average of its copies, theta_bar_i = atan2(sum sin, sum cos);
* in between, the heading relaxes to the held target at rate omega0,
  d theta_i/dt = omega0 wrap(theta_bar_i - theta_i)  (integrated exactly per step),
  plus heading diffusion of strength ``noise`` (rad / sqrt(s)).

Time advances in steps dt = Delta T / substeps; phases are multiples of dt.  The
metric is H_i = (1/T) int cos(theta_i - theta_L) dt over ``periods`` whole leader
periods after a transient, and H^2 = sum_i H_i^2 (Eq. experimental_gain).

Mapping to the linear theory (derivation in docs/theory-optimisation.md).  The
leader's heading is a ramp, not a sinusoid.  Linearised in theta, the protocol is
the paper's consensus with u(t) = Omega t, whose steady state is a rotation at
Omega with constant lags phi = Omega (1/omega0 + tau) (-W_F/omega0)^{-1} 1, so
H_i = cos(phi_i) ("ramp").  The information is on average tau = Delta T - dt/2 + delay
old (half a refresh interval of age, half an update interval of hold); in the
rotating steady state this adds exactly Omega tau to every lag, i.e. it replaces
1/omega0 by 1/omega0 + tau.  The full nonlinear steady state ("phase") solves
arg(sum_j a_ij e^{i(phi_i - phi_j)}) = x = Omega (1/omega0 + tau) for every follower;
for all-to-all it exists only for x <= arcsin(1/(N-1)) (beyond it the followers
slip and H_i averages to ~0).  "phasor" = cos(arg h_i) and "real" = Re h_i read
the sinusoidal response at omega = Omega / omega0_eff instead; they are kept for
comparison and fit the simulation worse.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from marabunta import defaults
from marabunta.errors import AnalysisError
from marabunta.lab.theory import graphs, response
from marabunta.model import phase_lock

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
Progress = Callable[[float, str], None]

TWO_PI = 2.0 * np.pi
#: Agent rate (rad/s) used for Figure 4: puts the all-to-all locking threshold of
#: N = 10 at 0.0514 Hz with the default latency (paper: omega_c ~ 0.05 Hz).
DEFAULT_OMEGA0 = 4.0
DEFAULT_DT_UPDATE = defaults.PERIOD
DEFAULT_SUBSTEPS = 10
DEFAULT_NOISE = 0.05
FIG4_FREQUENCIES_HZ: tuple[float, ...] = (0.01, 0.02, 0.03, 0.04, 0.05, 0.06, 0.08, 0.1)
MAPPINGS: tuple[str, ...] = ("phase", "ramp", "phasor", "real")

__all__ = [
    "DEFAULT_OMEGA0",
    "FIG4_FREQUENCIES_HZ",
    "MAPPINGS",
    "SimResult",
    "SweepResult",
    "default_transient",
    "effective_latency",
    "figure_4b",
    "figure_4c",
    "lock_threshold_hz",
    "predicted_H2_per_n",
    "predicted_H_i",
    "ring_network",
    "simulate_heading_consensus",
    "sweep",
    "wrap",
]


def wrap(x: ArrayLike) -> FloatArray:
    """Angle difference wrapped into [-pi, pi)."""
    return (np.asarray(x) + np.pi) % TWO_PI - np.pi


@dataclass(frozen=True)
class SimResult:
    """One run: recorded times (every Delta T), headings (column 0 = leader), H_i, H^2."""

    t: FloatArray
    theta: FloatArray
    H_i: FloatArray
    H2: float
    frequency_hz: float = float("nan")
    k: int = 0

    @property
    def h2_per_n(self) -> float:
        """H^2 / N, the normalised collective response of Figure 4."""
        return self.H2 / self.H_i.size


@dataclass(frozen=True)
class SweepResult:
    """``h2_per_n[f, k, s]``: H^2/N per frequency, degree and seed."""

    ks: tuple[int, ...]
    frequencies_hz: tuple[float, ...]
    seeds: tuple[int, ...]
    h2_per_n: FloatArray = field(repr=False)

    @property
    def mean(self) -> FloatArray:
        return self.h2_per_n.mean(axis=-1)

    @property
    def std(self) -> FloatArray:
        return self.h2_per_n.std(axis=-1, ddof=1) if len(self.seeds) > 1 else 0 * self.mean


# --------------------------------------------------------------------------- parameters


def ring_network(n_followers: int, k: int) -> FloatArray:
    """Ring in robot-id order, k/2 neighbours each side; robot 0 (the leader) is on it."""
    return graphs.ring(n_followers, k)


def effective_latency(
    dt_update: float = DEFAULT_DT_UPDATE, substeps: int = DEFAULT_SUBSTEPS, delay: float = 0.0
) -> float:
    """Mean age tau of the information that drives a heading.

    Age at the target update: uniform over {0, .., substeps-1} dt, mean (Delta T - dt)/2;
    the target is then held for Delta T, mean Delta T/2; plus the extra delay.
    """
    return float(dt_update) - 0.5 * float(dt_update) / int(substeps) + float(delay)


def lock_threshold_hz(n_followers: int, omega0: float, latency: float = 0.0) -> float:
    """Highest leader frequency at which all-to-all followers can phase-lock.

    All followers share one lag phi; each averages N-1 copies of itself and the
    leader, so the target leads by arg((N-1) + e^{i phi}) = atan2(sin phi, N-1+cos phi),
    whose maximum is arcsin(1/(N-1)) (at cos phi = -1/(N-1)).  Locking needs
    Omega (1/omega0 + latency) <= arcsin(1/(N-1)).
    """
    n = int(n_followers)
    if n < 1 or omega0 <= 0:
        raise AnalysisError("need n_followers >= 1 and omega0 > 0")
    x_c = np.pi if n == 1 else float(np.arcsin(1.0 / (n - 1)))
    return x_c / (TWO_PI * (1.0 / omega0 + latency))


_lag_profile = phase_lock.lag_profile


def default_transient(
    a: ArrayLike, frequency_hz: float, omega0: float, latency: float = 0.0, leader: int = 0
) -> float:
    """max(one leader period, 8 slowest relaxation times (1/omega0 + tau)/lambda_min)."""
    a = graphs.as_adjacency(a)
    _, lam, _ = _lag_profile(a, leader)
    slow = (1.0 / omega0 + latency) / float(np.min(lam)) if np.isfinite(lam).all() else 0.0
    return max(1.0 / frequency_hz, 8.0 * slow)


# --------------------------------------------------------------------------- simulation


def _check_sim(
    frequency_hz: float, omega0: float, dt_update: float, periods: int, substeps: int
) -> None:
    if not np.isfinite(frequency_hz) or frequency_hz <= 0:
        raise AnalysisError(f"frequency_hz must be positive, got {frequency_hz!r}")
    if omega0 <= 0 or dt_update <= 0:
        raise AnalysisError("omega0 and dt_update must be positive")
    if int(periods) != periods or periods < 1 or int(substeps) != substeps or substeps < 1:
        raise AnalysisError("periods and substeps must be positive integers")


def _run(
    adjacency: FloatArray,
    seeds: Sequence[int],
    frequency_hz: float,
    omega0: float,
    dt_update: float,
    periods: int,
    noise: float,
    delay: float,
    substeps: int,
    transient: float,
    record: bool,
) -> tuple[FloatArray, FloatArray, FloatArray | None]:
    """Vectorised over R replicas: adjacency (R, n, n), one Generator per replica."""
    R, n, _ = adjacency.shape
    nf = n - 1
    dt = dt_update / substeps
    omega_l = TWO_PI * frequency_hz
    n_tr = round(transient / dt)
    n_win = round(periods / (frequency_hz * dt))
    n_steps = n_tr + n_win
    d_steps = round(delay / dt)
    rngs = [np.random.default_rng(s) for s in seeds]
    a = adjacency[:, 1:, :] > 0  # receivers are the followers
    # Phases (in steps) of each link refresh and of each follower's target update.
    link_phase = np.stack([g.integers(substeps, size=(nf, n)) for g in rngs])
    update_phase = np.stack([g.integers(substeps, size=nf) for g in rngs])
    theta = np.zeros((R, n))
    hist = np.zeros((d_steps + 1, R, n))
    known = np.zeros((R, nf, n))
    target = np.zeros((R, nf))
    relax = 1.0 - np.exp(-omega0 * dt)  # exact first-order relaxation over one step
    sigma = noise * np.sqrt(dt)
    acc = np.zeros((R, nf))
    rec_t: list[float] = []
    rec_theta: list[FloatArray] = []
    chunk = 2048
    kicks = np.zeros((R, chunk, nf))
    for s in range(n_steps):
        t = s * dt
        theta[:, 0] = omega_l * t
        hist[s % (d_steps + 1)] = theta
        source = hist[(s - d_steps) % (d_steps + 1)] if s >= d_steps else np.zeros((R, n))
        m = s % substeps
        fresh = a & (link_phase == m)
        known = np.where(fresh, source[:, None, :], known)
        due = update_phase == m
        if due.any():
            avg = np.arctan2(
                np.where(a, np.sin(known), 0.0).sum(-1), np.where(a, np.cos(known), 0.0).sum(-1)
            )
            target = np.where(due, avg, target)
        if record and m == 0:
            rec_t.append(t)
            rec_theta.append(theta.copy())
        if s >= n_tr:
            acc += np.cos(theta[:, 1:] - theta[:, :1])
        follower = theta[:, 1:]
        follower += relax * wrap(target - follower)
        if sigma > 0:
            c = s % chunk
            if c == 0:
                kicks = np.stack([g.standard_normal((chunk, nf)) for g in rngs])
            follower += sigma * kicks[:, c]
    h = acc / n_win
    theta_rec = np.stack(rec_theta, axis=1) if record else None
    return h, np.asarray(rec_t), theta_rec


def simulate_heading_consensus(
    n_followers: int,
    k: int,
    frequency_hz: float,
    omega0: float = DEFAULT_OMEGA0,
    dt_update: float = DEFAULT_DT_UPDATE,
    periods: int = 4,
    noise: float = DEFAULT_NOISE,
    seed: int = 0,
    *,
    delay: float = 0.0,
    substeps: int = DEFAULT_SUBSTEPS,
    transient: float | None = None,
    adjacency: ArrayLike | None = None,
) -> SimResult:
    """Simulate N followers and a leader at ``frequency_hz`` on the k-ring (or ``adjacency``).

    ``transient`` defaults to :func:`default_transient`; the result's ``theta`` is
    sampled every Delta T (unwrapped, column 0 the leader).
    """
    _check_sim(frequency_hz, omega0, dt_update, periods, substeps)
    a = ring_network(n_followers, k) if adjacency is None else graphs.as_adjacency(adjacency)
    tau = effective_latency(dt_update, substeps, delay)
    if transient is None:
        transient = default_transient(a, frequency_hz, omega0, tau)
    h, t, theta = _run(
        a[None], [seed], frequency_hz, omega0, dt_update, periods, noise, delay, substeps,
        transient, record=True,
    )  # fmt: skip
    assert theta is not None
    return SimResult(
        t=t,
        theta=theta[0],
        H_i=h[0],
        H2=float(np.sum(h[0] ** 2)),
        frequency_hz=float(frequency_hz),
        k=int(k),
    )


def sweep(
    n_followers: int,
    ks: Sequence[int],
    frequencies_hz: Sequence[float],
    omega0: float = DEFAULT_OMEGA0,
    *,
    seeds: Sequence[int] = (0, 1, 2),
    progress: Progress | None = None,
    dt_update: float = DEFAULT_DT_UPDATE,
    periods: int = 4,
    noise: float = DEFAULT_NOISE,
    delay: float = 0.0,
    substeps: int = DEFAULT_SUBSTEPS,
) -> SweepResult:
    """H^2/N for every (frequency, k, seed); all (k, seed) of a frequency run as one batch.

    Every replica has its own Generator, so an entry equals the single run
    ``simulate_heading_consensus(n_followers, k, f, seed=s, ...)`` with the transient
    of the slowest k in the batch (the longest one, which can only help).
    """
    ks = tuple(int(k) for k in ks)
    freqs = tuple(float(f) for f in frequencies_hz)
    seeds = tuple(int(s) for s in seeds)
    tau = effective_latency(dt_update, substeps, delay)
    nets = [ring_network(n_followers, k) for k in ks]
    batch = np.stack([nets[i] for i in range(len(ks)) for _ in seeds])
    batch_seeds = [s for _ in ks for s in seeds]
    out = np.empty((len(freqs), len(ks), len(seeds)))
    for i, f in enumerate(freqs):
        _check_sim(f, omega0, dt_update, periods, substeps)
        if progress is not None:
            progress(i / len(freqs), f"heading consensus N={n_followers} f={f:g} Hz")
        transient = max(default_transient(a, f, omega0, tau) for a in nets)
        h, _, _ = _run(
            batch, batch_seeds, f, omega0, dt_update, periods, noise, delay, substeps,
            transient, record=False,
        )  # fmt: skip
        out[i] = (np.sum(h**2, axis=-1) / n_followers).reshape(len(ks), len(seeds))
    if progress is not None:
        progress(1.0, "heading consensus sweep done")
    return SweepResult(ks=ks, frequencies_hz=freqs, seeds=seeds, h2_per_n=out)


# --------------------------------------------------------------------------- linear prediction


def predicted_H_i(
    A: Any,
    frequency_hz: ArrayLike,
    omega0: float,
    mapping: str = "phase",
    *,
    latency: float = 0.0,
    leader: int = 0,
    periods: int = 4,
) -> FloatArray:
    """Predicted experimental H_i (time average of cos(theta_i - theta_L)), shape f.shape + (N,).

    ``mapping``:

    * ``"phase"`` (default, best): steady phase lag of the nonlinear protocol,
      exact phase locking with x = 2 pi f (1/omega0 + latency), slip-averaged over
      ``periods`` leader periods beyond it (:func:`marabunta.model.phase_lock.phase_locked`,
      the robot side's implementation, numpy only);
    * ``"ramp"``: its linearisation, cos(x tau_hat_i), tau_hat = (I - P_F)^{-1} 1;
    * ``"phasor"``: cos(arg h_i(omega)), omega = 2 pi f / omega0_eff;
    * ``"real"``: Re h_i(omega).

    omega0_eff = omega0 / (1 + omega0 latency).  With latency = 0, a fitted omega0 is
    that effective rate.  Followers cut off from the leader get 0.
    """
    if mapping not in MAPPINGS:
        raise AnalysisError(f"mapping must be one of {MAPPINGS}, got {mapping!r}")
    a = graphs.as_adjacency(A)
    if not 0 <= leader < a.shape[0]:
        raise AnalysisError(f"leader must be an agent index, got {leader!r}")
    f = np.asarray(frequency_hz, dtype=float)
    if np.any(~np.isfinite(f)) or np.any(f < 0) or omega0 <= 0 or latency < 0:
        raise AnalysisError("need frequencies >= 0, omega0 > 0 and latency >= 0")
    flat = f.ravel()
    scale = 1.0 / omega0 + latency  # 1/omega0_eff
    n_f = a.shape[0] - 1
    out = np.empty((flat.size, n_f))
    if mapping in ("phasor", "real"):
        h = response.response_dense(a, TWO_PI * flat, leader=leader, omega0=1.0 / scale)
        out[:] = np.cos(np.angle(h)) * (np.abs(h) > 0) if mapping == "phasor" else h.real
        return out.reshape(*f.shape, n_f)
    tau_hat, _, sub = _lag_profile(a, leader)
    followers = np.delete(np.arange(a.shape[0]), leader)
    reach = np.isin(followers, sub)
    for i, fi in enumerate(flat):
        x = TWO_PI * fi * scale
        if fi == 0.0:
            out[i] = reach.astype(float)
        elif mapping == "ramp":
            out[i] = np.where(reach, np.cos(x * tau_hat), 0.0)
        else:
            window = phase_lock.window_in_model_time(periods, fi, omega0, latency)
            out[i] = phase_lock.phase_locked(a, leader, x, window)
    return out.reshape(*f.shape, n_f)


def predicted_H2_per_n(
    A: Any, frequency_hz: ArrayLike, omega0: float, mapping: str = "phase", **kw: Any
) -> FloatArray:
    """sum_i H_i^2 / N of :func:`predicted_H_i`, shape of ``frequency_hz``."""
    h = predicted_H_i(A, frequency_hz, omega0, mapping, **kw)
    return np.sum(h**2, axis=-1) / h.shape[-1]


# --------------------------------------------------------------------------- figures


def _legend_right(ax: Any, title: str) -> None:
    """A small legend titled ``title`` outside the axes, on their right, top-aligned."""
    ax.legend(
        fontsize=7,
        title=title,
        title_fontsize=7,
        loc="upper left",
        bbox_to_anchor=(1.02, 1.0),
        borderaxespad=0.0,
    )


def _figure_ks(n_followers: int) -> list[int]:
    return sorted({*range(2, n_followers + 1, 2), n_followers})


def figure_4c(
    out: Path,
    progress: Progress,
    *,
    n_followers: int = 10,
    frequencies_hz: Sequence[float] = FIG4_FREQUENCIES_HZ,
    omega0: float = DEFAULT_OMEGA0,
    seeds: Sequence[int] = (0, 1, 2),
    noise: float = DEFAULT_NOISE,
) -> list[Path]:
    """Simulated H^2/N vs k (nonlinear protocol), with the "phase" prediction dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ks = _figure_ks(n_followers)
    res = sweep(
        n_followers, ks, frequencies_hz, omega0, seeds=seeds, noise=noise,
        progress=lambda f, m: progress(0.9 * f, m),
    )  # fmt: skip
    tau = effective_latency()
    pred = np.array(
        [
            [predicted_H2_per_n(ring_network(n_followers, k), f, omega0, latency=tau) for k in ks]
            for f in res.frequencies_hz
        ]
    )
    progress(1.0, "writing figure 4c")
    csv = out / "fig4c_simulation.csv"
    with csv.open("w") as fh:
        fh.write("frequency_hz,k,h2_per_n_mean,h2_per_n_std,n_seeds,h2_per_n_phase_mapping\n")
        for i, f in enumerate(res.frequencies_hz):
            for j, k in enumerate(ks):
                fh.write(
                    f"{f:g},{k},{res.mean[i, j]:.6f},{res.std[i, j]:.6f},{len(seeds)},"
                    f"{pred[i, j]:.6f}\n"
                )
    fig, ax = plt.subplots(figsize=(7.2, 4.5))
    cmap = plt.get_cmap("plasma")
    for i, f in enumerate(res.frequencies_hz):
        color = cmap(0.85 * i / max(1, len(res.frequencies_hz) - 1))
        ax.errorbar(ks, res.mean[i], yerr=res.std[i], fmt="o-", color=color, label=f"{f:g} Hz")
        ax.plot(ks, pred[i], "--", color=color, lw=0.8)
    ax.set(
        xlabel="k",
        ylabel="$H^2/N$",
        ylim=(0, 1),
        title=f"Heading consensus simulation, N={n_followers}, ω0={omega0:g} rad/s",
    )
    # outside the axes, on the right: inside it covered the fast-leader curves
    _legend_right(ax, "leader f\n(dashed: phase\nmapping)")
    fig.tight_layout()
    png = out / "fig4c.png"
    fig.savefig(png, dpi=120)
    plt.close(fig)
    return [csv, png]


def figure_4b(
    out: Path,
    progress: Progress,
    *,
    n_followers: int = 10,
    frequencies_hz: Sequence[float] = FIG4_FREQUENCIES_HZ,
    omega0: float = DEFAULT_OMEGA0,
) -> list[Path]:
    """Linear (LTI) prediction for N = 10 at the simulation's frequencies.

    Left: the paper's LTI H^2/N = sum |h_i|^2 / N at omega = 2 pi f / omega0_eff.
    Right: the metric the experiment measures, sum cos^2(phi_i) / N, from the linear
    ramp lags ("ramp") and from the nonlinear phase locking ("phase").
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ks = _figure_ks(n_followers)
    tau = effective_latency()
    w0_eff = omega0 / (1.0 + omega0 * tau)
    freqs = np.asarray(frequencies_hz, dtype=float)
    lti = np.empty((freqs.size, len(ks)))
    ramp = np.empty_like(lti)
    phase = np.empty_like(lti)
    for j, k in enumerate(ks):
        progress(j / len(ks), f"LTI prediction N={n_followers} k={k}")
        a = ring_network(n_followers, k)
        lti[:, j] = response.h2(a, TWO_PI * freqs, omega0=w0_eff) / n_followers
        ramp[:, j] = predicted_H2_per_n(a, freqs, omega0, "ramp", latency=tau)
        phase[:, j] = predicted_H2_per_n(a, freqs, omega0, "phase", latency=tau)
    progress(1.0, "writing figure 4b")
    csv = out / "fig4b_lti.csv"
    with csv.open("w") as fh:
        fh.write("frequency_hz,k,omega_model,h2_per_n_lti,h2_per_n_ramp,h2_per_n_phase\n")
        for i, f in enumerate(freqs):
            for j, k in enumerate(ks):
                fh.write(
                    f"{f:g},{k},{TWO_PI * f / w0_eff:.6g},{lti[i, j]:.6f},{ramp[i, j]:.6f},"
                    f"{phase[i, j]:.6f}\n"
                )
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(12.5, 4.5), sharey=True)
    cmap = plt.get_cmap("plasma")
    for i, f in enumerate(freqs):
        color = cmap(0.85 * i / max(1, freqs.size - 1))
        ax.plot(ks, lti[i], "o-", color=color, label=f"{f:g} Hz")
        ax2.plot(ks, phase[i], "o-", color=color, label=f"{f:g} Hz")
        ax2.plot(ks, ramp[i], ":", color=color, lw=0.9)
    ax.set(
        xlabel="k",
        ylabel="$H^2/N$",
        ylim=(0, 1),
        title=f"LTI $\\sum|h_i|^2/N$, ω = 2πf/ω0_eff (ω0_eff={w0_eff:.3g} rad/s)",
    )
    ax2.set(xlabel="k", title="Mapped: $\\sum\\cos^2\\phi_i/N$ (solid phase, dotted ramp)")
    # one legend for both panels, outside on the right: inside it covered the 0.1 Hz curve
    _legend_right(ax2, "leader f")
    fig.tight_layout()
    png = out / "fig4b.png"
    fig.savefig(png, dpi=120)
    plt.close(fig)
    return [csv, png]

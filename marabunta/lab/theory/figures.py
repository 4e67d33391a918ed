"""One function per paper figure: each writes CSV data and a PNG into ``out``.

The registry maps a figure name to ``"module:function"``, imported lazily; every
function has the signature ``(out: Path, progress: Callable[[float, str], None])
-> list[Path]`` and reports its progress as a fraction in [0, 1] and a message.
"""

from __future__ import annotations

import csv
import importlib
import logging
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from marabunta.errors import AnalysisError, MarabuntaError
from marabunta.lab.theory import graphs, optimal, response

log = logging.getLogger(__name__)

Progress = Callable[[float, str], None]

FIGURES: dict[str, str] = {
    "1-left": "marabunta.lab.theory.figures:figure_1_left",
    "1-right": "marabunta.lab.theory.figures:figure_1_right",
    "2-top-left": "marabunta.lab.theory.figures:figure_2_top_left",
    "2-top-right": "marabunta.lab.theory.weights:figure_2_top_right",
    "2-bottom": "marabunta.lab.theory.anneal:figure_2_bottom",
    "4b": "marabunta.lab.theory.simulate:figure_4b",
    "4c": "marabunta.lab.theory.simulate:figure_4c",
}

DESCRIPTIONS: dict[str, str] = {
    "1-left": "ring response H²/N vs ω, N = 2048, several k",
    "1-right": "ring k*(ω) for several N with the power-law fit",
    "2-top-left": "k*(ω) for ring, mesh, caveman (N+1 = 840) and random regular, N ≈ 1024",
    "2-top-right": "optimal distance-weight profiles, N = 4096",
    "2-bottom": "simulated-annealing networks of 11 agents at six ω",
    "4b": "linear prediction H²/N vs k for the heading experiment",
    "4c": "nonlinear heading-consensus simulation H²/N vs k",
}

__all__ = [
    "DESCRIPTIONS",
    "FIGURES",
    "figure_1_left",
    "figure_1_right",
    "figure_2_top_left",
    "resolve",
    "run_figure",
]


# --------------------------------------------------------------------------- registry


def resolve(name: str) -> Callable[[Path, Progress], list[Path]]:
    """The figure function registered as ``name`` (AnalysisError if unknown/unavailable)."""
    try:
        target = FIGURES[name]
    except KeyError:
        raise AnalysisError(
            f"unknown figure {name!r}; known: {', '.join(FIGURES)} (see figure --list)"
        ) from None
    module_name, func_name = target.split(":")
    try:
        module = importlib.import_module(module_name)
    except Exception as err:
        log.debug("importing %s failed", module_name, exc_info=True)
        raise AnalysisError(
            f"figure {name} is not available: its module {module_name} cannot be imported"
            f" ({type(err).__name__}: {err})"
        ) from err
    func = getattr(module, func_name, None)
    if not callable(func):
        raise AnalysisError(
            f"figure {name} is not available: {module_name} has no function {func_name}"
        )
    return func


def run_figure(name: str, out: Path, progress: Progress | None = None) -> list[Path]:
    """Make figure ``name`` in directory ``out``; returns the files written."""
    func = resolve(name)
    out = Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise AnalysisError(f"cannot create output directory {out}: {err}") from err
    try:
        return list(func(out, progress or (lambda _f, _m: None)))
    except MarabuntaError:
        raise
    except Exception as err:
        log.debug("figure %s failed", name, exc_info=True)
        raise AnalysisError(f"figure {name} failed: {type(err).__name__}: {err}") from err


# --------------------------------------------------------------------------- helpers


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _write_csv(path: Path, header: Sequence[str], rows: Sequence[Sequence[object]]) -> Path:
    with path.open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(header)
        writer.writerows(rows)
    return path


def _scaled(progress: Progress, lo: float, hi: float) -> Progress:
    return lambda f, msg: progress(lo + (hi - lo) * f, msg)


# --------------------------------------------------------------------------- Figure 1


FIG1_N = 2048
FIG1_KS = (2, 4, 10, 30, 100, 300, 1000, 2048)


def figure_1_left(out: Path, progress: Progress) -> list[Path]:
    """Ring of N = 2048 followers: H²(ω)/N for several k (closed form)."""
    omega = np.logspace(-4, 1, 400)
    progress(0.0, "ring N=2048 response curves")
    h = response.h2_ring_sweep(FIG1_N, FIG1_KS, omega, progress=_scaled(progress, 0.0, 0.8))
    csv_path = _write_csv(
        out / "figure_1_left.csv",
        ["omega", *(f"H2_k{k}" for k in FIG1_KS)],
        [[f"{w:.8g}", *(f"{v:.12g}" for v in col)] for w, col in zip(omega, h.T, strict=True)],
    )
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5, 4))
    colors = plt.cm.viridis(np.linspace(0, 0.9, len(FIG1_KS)))
    for k, row, c in zip(FIG1_KS, h, colors, strict=True):
        ax.loglog(omega, row / FIG1_N, color=c, label=f"k={k}" + (" (all)" if k == FIG1_N else ""))
    ax.set_xlabel(r"$\omega / \omega_0$")
    ax.set_ylabel(r"$H^2 / N$")
    ax.set_title(f"Ring, N = {FIG1_N}")
    ax.legend(fontsize=7)
    fig.tight_layout()
    png = out / "figure_1_left.png"
    fig.savefig(png, dpi=150)
    plt.close(fig)
    progress(1.0, "figure 1-left written")
    return [csv_path, png]


FIG1_RIGHT_NS = (256, 512, 1024, 2048, 4096)


def figure_1_right(out: Path, progress: Progress) -> list[Path]:
    """k*(ω) of the ring for several N, with the bulk power-law fit (pooled over N)."""
    omega = optimal.FIG1_OMEGA
    weights = np.array([n * n for n in FIG1_RIGHT_NS], dtype=float)
    edges = np.concatenate([[0.0], np.cumsum(weights) / weights.sum()])
    rows: list[list[object]] = []
    fits: list[list[object]] = []
    pooled_w: list[np.ndarray] = []
    pooled_k: list[np.ndarray] = []
    curves = {}
    for i, n in enumerate(FIG1_RIGHT_NS):
        ks = graphs.model_ks("ring", n)
        sub = _scaled(progress, edges[i], edges[i + 1])
        kst = optimal.k_star("ring", n, omega, ks, progress=sub)
        curves[n] = kst
        rows += [[n, f"{w:.8g}", int(k)] for w, k in zip(omega, kst, strict=True)]
        fit = optimal.fit_power_law(omega, kst, k_floor=int(ks[0]), k_all=int(ks[-1]))
        jump = optimal.finite_size_jump("ring", n, ks=ks, omega_range=(1e-5, 1.0), n_grid=121)
        fits.append([n, *(f"{v:.6g}" for v in fit), f"{jump:.6g}"])
        bulk = (kst > ks[0]) & (kst < ks[-1])
        pooled_w.append(omega[bulk])
        pooled_k.append(kst[bulk])
    pooled = optimal.fit_power_law(
        np.concatenate(pooled_w), np.concatenate(pooled_k), k_floor=0, k_all=np.inf
    )
    fits.append(["pooled", *(f"{v:.6g}" for v in pooled), ""])
    data = _write_csv(out / "figure_1_right.csv", ["N", "omega", "k_star"], rows)
    fit_csv = _write_csv(
        out / "figure_1_right_fit.csv",
        ["N", "K0", "gamma", "K0_err", "gamma_err", "omega_jump"],
        fits,
    )
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5.5, 4))
    # the fit as a wide translucent band under the data, the k* staircases as thin step
    # lines with their own dash patterns: where the sizes agree (the bulk) every one of
    # them stays visible, and nothing covers the fit
    ax.loglog(
        omega,
        pooled.K0 * omega ** (-pooled.gamma),
        "-",
        color="0.55",
        lw=5,
        alpha=0.45,
        solid_capstyle="butt",
        label=rf"fit ${pooled.K0:.2f}\,\omega^{{-{pooled.gamma:.2f}}}$",
        zorder=1,
    )
    colors = plt.cm.plasma(np.linspace(0, 0.85, len(FIG1_RIGHT_NS)))
    dashes = ["-", (0, (5, 2)), (0, (3, 1, 1, 1)), (0, (1, 1)), (0, (6, 1, 1, 1, 1, 1))]
    for j, ((n, kst), c) in enumerate(zip(curves.items(), colors, strict=True)):
        ax.loglog(omega, kst, drawstyle="steps-mid", ls=dashes[j % len(dashes)], lw=1.1,
                  color=c, label=f"N={n}", zorder=2)  # fmt: skip
    ax.set_ylim(1, 2 * max(FIG1_RIGHT_NS))
    ax.set_xlabel(r"$\omega / \omega_0$")
    ax.set_ylabel(r"$k^*$")
    ax.set_title("Ring: optimal degree")
    ax.legend(fontsize=7, loc="upper right", framealpha=0.9)
    fig.tight_layout()
    png = out / "figure_1_right.png"
    fig.savefig(png, dpi=150)
    plt.close(fig)
    progress(1.0, "figure 1-right written")
    return [data, fit_csv, png]


# --------------------------------------------------------------------------- Figure 2


FIG2_RANDOM_SAMPLES = 4


def fig2_models() -> list[tuple[str, str, int]]:
    """(label, model, N followers) of Figure 2 top left.

    The paper's "N = 1024" for the ring and the random graphs is the follower count;
    the mesh needs ``N + 1 = L²`` (L = 32, N + 1 = 1024 agents) and the caveman graph
    ``N + 1 = 840`` agents, the paper's highly composite size.
    """
    return [
        ("ring N=1024", "ring", 1024),
        ("mesh 32x32", "mesh", 1023),
        ("caveman N+1=840", "caveman", 839),
        (f"random regular N=1024 ({FIG2_RANDOM_SAMPLES} samples)", "random", 1024),
    ]


def figure_2_top_left(out: Path, progress: Progress) -> list[Path]:
    """k*(ω) for the ring, mesh, caveman and random regular models."""
    omega = optimal.FIG1_OMEGA
    models = fig2_models()
    spans = [0.02, 0.03, 0.25, 0.70]  # rough share of the run time
    edges = np.concatenate([[0.0], np.cumsum(spans)])
    results: dict[str, np.ndarray] = {}
    rows: list[list[object]] = []
    for i, (label, model, n) in enumerate(models):
        sub = _scaled(progress, edges[i], edges[i + 1])
        ks = optimal.default_ks(model, n)
        kst = optimal.k_star(model, n, omega, ks, samples=FIG2_RANDOM_SAMPLES, progress=sub)
        results[label] = kst
        rows += [[model, n, f"{w:.8g}", int(k)] for w, k in zip(omega, kst, strict=True)]
    data = _write_csv(out / "figure_2_top_left.csv", ["model", "N", "omega", "k_star"], rows)
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7.5, 4))
    # step lines, each model with its own colour, dash pattern and width (widest drawn
    # first): where two models share a plateau (all-to-all, the floor) both stay visible
    colors = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd"]
    styles = [("-", 2.6), ((0, (5, 2)), 1.8), ((0, (3, 1, 1, 1)), 1.4), ((0, (1, 1)), 1.4)]
    for (label, kst), c, (ls, lw) in zip(results.items(), colors, styles, strict=True):
        ax.loglog(omega, kst, drawstyle="steps-mid", ls=ls, lw=lw, color=c, label=label)
    ax.set_xlabel(r"$\omega / \omega_0$")
    ax.set_ylabel(r"$k^*$")
    ax.set_title("Optimal degree by network model")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0)
    fig.tight_layout()
    png = out / "figure_2_top_left.png"
    fig.savefig(png, dpi=150)
    plt.close(fig)
    progress(1.0, "figure 2-top-left written")
    return [data, png]

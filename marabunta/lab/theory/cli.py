"""``marabunta theory ...``: the linear-theory design tool.

Sub-commands::

    response     H²(ω) of a model network          --model ring --n 2048 --k 30 --omega 0.01 0.1
    optimal-k    the optimal degree k*(ω)          --model ring --n 2048 --omega 0.01
    frequencies  the paper's three frequencies     --n 2048
    fit          k* = K0 ω^−γ fit and the jump     --model ring --n 2048
    figure       CSV + PNG of a paper figure       NAME --out DIR | --list
    schedule     H²/N under a leader schedule      --schedule 0.02:100,0.08:50 --omega0 6.67

``--n`` is always N, the number of followers (the network has N + 1 agents).
Argument mistakes are a one-line error and exit status 2.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

from marabunta.errors import AnalysisError, UsageError


def add_parser(sub: argparse._SubParsersAction) -> None:
    from marabunta.cli_base import ArgumentParser

    theory = sub.add_parser(
        "theory",
        help="linear consensus theory: collective frequency response, optimal degree, figures",
        description=__doc__.split("\n\n")[0] if __doc__ else None,
    )
    tsub = theory.add_subparsers(
        dest="theory_command", metavar="SUBCOMMAND", parser_class=ArgumentParser
    )
    tsub.required = True

    def model_args(p: argparse.ArgumentParser, k: bool) -> None:
        p.add_argument(
            "--model", default="ring", help="ring, mesh, caveman or random (default ring)"
        )
        p.add_argument("--n", type=int, required=True, help="N, the number of followers")
        if k:
            p.add_argument("--k", type=int, required=True, help="degree k")
        p.add_argument("--seed", type=int, default=0, help="first seed of the random model")
        p.add_argument(
            "--samples", type=int, default=None, help="random graphs averaged (default 10)"
        )
        p.add_argument("--omega0", type=float, default=1.0, help="agent frequency ω0 (default 1)")
        p.add_argument("--json", action="store_true", help="machine-readable output")

    p = tsub.add_parser("response", help="H²(ω) for a model network")
    model_args(p, k=True)
    p.add_argument("--omega", type=float, nargs="+", required=True, help="frequencies ω > 0")
    p.set_defaults(handler=cmd_response)

    p = tsub.add_parser("optimal-k", help="optimal degree k*(ω)")
    model_args(p, k=False)
    p.add_argument("--omega", type=float, nargs="+", required=True, help="frequencies ω > 0")
    p.set_defaults(handler=cmd_optimal_k)

    p = tsub.add_parser("frequencies", help="the paper's three characteristic frequencies (ring)")
    p.add_argument("--n", type=int, default=2048, help="N followers (default 2048)")
    p.add_argument("--omega0", type=float, default=1.0, help="agent frequency ω0 (default 1)")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(handler=cmd_frequencies)

    p = tsub.add_parser("fit", help="power-law fit of k*(ω) over the bulk, and the jump")
    model_args(p, k=False)
    p.add_argument("--omega-min", type=float, default=1e-4, help="grid start (default 1e-4)")
    p.add_argument("--omega-max", type=float, default=10.0, help="grid end (default 10)")
    p.add_argument("--points", type=int, default=200, help="log-spaced ω (default 200)")
    p.set_defaults(handler=cmd_fit)

    p = tsub.add_parser("figure", help="write CSV + PNG of a paper figure")
    p.add_argument("name", nargs="?", help="figure name (see --list)")
    p.add_argument("--out", type=Path, default=Path("."), help="output directory (default .)")
    p.add_argument("--list", action="store_true", help="list the figures and exit")
    p.set_defaults(handler=cmd_figure)

    from marabunta.lab.theory import schedule_cli

    schedule_cli.add_parser(tsub)


# --------------------------------------------------------------------------- validation


def _check_model(args: argparse.Namespace, k: int | None = None) -> None:
    from marabunta.lab.theory import graphs

    if args.model not in graphs.MODELS:
        raise UsageError(f"--model must be one of {', '.join(graphs.MODELS)}, got {args.model!r}")
    if args.n < 1:
        raise UsageError(f"--n must be >= 1, got {args.n}")
    _check_omega0(args.omega0)
    if args.samples is not None and args.samples < 1:
        raise UsageError(f"--samples must be >= 1, got {args.samples}")
    if args.model == "mesh":
        side = math.isqrt(args.n + 1)
        if side * side != args.n + 1:
            raise UsageError(f"--model mesh needs N + 1 = L² agents, got --n {args.n}")
    if k is not None:
        try:
            graphs.validate_model_k(args.model, args.n, k)
        except AnalysisError as err:
            raise UsageError(f"--k: {err}") from None


def _check_omega0(omega0: float) -> None:
    if not math.isfinite(omega0) or omega0 <= 0:
        raise UsageError(f"--omega0 must be > 0, got {omega0:g}")


def _check_omega(values: list[float], flag: str = "--omega") -> None:
    for w in values:
        if not math.isfinite(w) or w <= 0:
            raise UsageError(f"{flag} values must be finite and > 0, got {w:g}")


def _samples(args: argparse.Namespace) -> int:
    from marabunta.lab.theory import response

    return response.DEFAULT_SAMPLES if args.samples is None else args.samples


def _model_params(args: argparse.Namespace) -> dict[str, Any]:
    params: dict[str, Any] = {"model": args.model, "n": args.n, "omega0": args.omega0}
    if getattr(args, "k", None) is not None:
        params["k"] = args.k
    if args.model == "random":
        params.update(seed=args.seed, samples=_samples(args))
    return params


def _emit(obj: dict[str, Any]) -> None:
    print(json.dumps(obj, indent=None))


# --------------------------------------------------------------------------- commands


def cmd_response(args: argparse.Namespace) -> int:
    from marabunta.lab.theory import response

    _check_model(args, args.k)
    _check_omega(args.omega)
    h2 = response.h2_model(
        args.model,
        args.n,
        args.k,
        args.omega,
        seed=args.seed,
        samples=_samples(args),
        omega0=args.omega0,
    )
    values = [float(v) for v in h2]
    if args.json:
        _emit({**_model_params(args), "omega": list(args.omega), "H2": values})
        return 0
    print(f"# {args.model} N={args.n} k={args.k} omega0={args.omega0:g}")
    print(f"{'omega':>14} {'H2':>14} {'H2/N':>12}")
    for w, v in zip(args.omega, values, strict=True):
        print(f"{w:14.6g} {v:14.8g} {v / args.n:12.6g}")
    return 0


def cmd_optimal_k(args: argparse.Namespace) -> int:
    from marabunta.lab.theory import optimal

    _check_model(args)
    _check_omega(args.omega)
    ks = optimal.default_ks(args.model, args.n)
    kst = optimal.k_star(
        args.model,
        args.n,
        args.omega,
        ks,
        seed=args.seed,
        samples=_samples(args),
        omega0=args.omega0,
    )
    values = [int(k) for k in kst]
    if args.json:
        _emit(
            {
                **_model_params(args),
                "omega": list(args.omega),
                "k_star": values,
                "ks_scanned": len(ks),
            }
        )
        return 0
    print(f"# {args.model} N={args.n} omega0={args.omega0:g} ({len(ks)} degrees scanned)")
    print(f"{'omega':>14} {'k*':>8}")
    for w, k in zip(args.omega, values, strict=True):
        print(f"{w:14.6g} {k:8d}")
    return 0


FREQUENCY_LABELS = {
    "k30_beats_all": "k=30 beats all-to-all above",
    "k10_beats_k30": "k=10 beats k=30 above",
    "k2_optimal": "k=2 is optimal above",
}


def cmd_frequencies(args: argparse.Namespace) -> int:
    from marabunta.lab.theory import optimal

    if args.n < 30:
        raise UsageError(f"--n must be >= 30 (k = 30 is compared), got {args.n}")
    _check_omega0(args.omega0)
    freqs = optimal.paper_frequencies(args.n, omega0=args.omega0)._asdict()
    paper = optimal.PAPER_FREQUENCIES if args.n == 2048 and args.omega0 == 1.0 else {}
    if args.json:
        _emit({"model": "ring", "n": args.n, "omega0": args.omega0, **freqs, "paper": paper})
        return 0
    print(f"# ring N={args.n} omega0={args.omega0:g}")
    for key, value in freqs.items():
        ref = f"   (paper {paper[key]:g})" if key in paper else ""
        print(f"{FREQUENCY_LABELS[key]:<30} omega = {value:.6g}{ref}")
    return 0


def cmd_fit(args: argparse.Namespace) -> int:
    import numpy as np

    from marabunta.lab.theory import optimal

    _check_model(args)
    _check_omega([args.omega_min, args.omega_max], "--omega-min/--omega-max")
    if args.omega_min >= args.omega_max:
        raise UsageError("--omega-min must be < --omega-max")
    if args.points < 5:
        raise UsageError(f"--points must be >= 5, got {args.points}")
    omega = np.geomspace(args.omega_min, args.omega_max, args.points) / args.omega0
    samples = _samples(args)
    fit, _, kst = optimal.fit_model(args.model, args.n, omega, seed=args.seed, samples=samples)
    ks = optimal.default_ks(args.model, args.n)
    try:
        jump, k_jump = optimal.finite_size_jump(
            args.model,
            args.n,
            ks=ks,
            omega_range=(args.omega_min / args.omega0, args.omega_max / args.omega0),
            seed=args.seed,
            samples=samples,
            with_k=True,
        )
        jump *= args.omega0
    except AnalysisError:
        jump, k_jump = None, None
    n_bulk = int(np.count_nonzero((kst > ks[0]) & (kst < ks[-1])))
    result = {
        **_model_params(args),
        **fit._asdict(),
        "bulk_points": n_bulk,
        "omega_range": [args.omega_min, args.omega_max],
        "points": args.points,
        "omega_jump": jump,
        "k_after_jump": k_jump,
        "paper": optimal.PAPER_FIT if args.model == "ring" else {},
    }
    if args.json:
        _emit(result)
        return 0
    print(f"# {args.model} N={args.n}: k* = K0 omega^-gamma over {n_bulk} bulk points")
    print(f"K0    = {fit.K0:.4f} ± {fit.K0_err:.4f}")
    print(f"gamma = {fit.gamma:.4f} ± {fit.gamma_err:.4f}")
    if args.model == "ring":
        print(f"(paper: K0 = {optimal.PAPER_FIT['K0']}, gamma = {optimal.PAPER_FIT['gamma']})")
    if jump is not None:
        print(f"finite-size jump: k* leaves all-to-all at omega = {jump:.6g} (to k = {k_jump})")
    return 0


def _progress_printer() -> Any:
    state: dict[str, Any] = {"last": -100.0, "msg": "", "t0": time.monotonic()}

    def progress(frac: float, msg: str) -> None:
        pct = 100.0 * min(max(frac, 0.0), 1.0)
        if pct - state["last"] >= 5.0 or (pct >= 100.0 and msg != state["msg"]):
            state["last"], state["msg"] = pct, msg
            elapsed = time.monotonic() - state["t0"]
            print(f"[{pct:5.1f}% {elapsed:6.1f}s] {msg}", file=sys.stderr, flush=True)

    return progress


def cmd_figure(args: argparse.Namespace) -> int:
    from marabunta.lab.theory import figures

    if args.list:
        for name, target in figures.FIGURES.items():
            print(f"{name:<12} {figures.DESCRIPTIONS.get(name, ''):<72} [{target}]")
        return 0
    if not args.name:
        raise UsageError("figure needs a NAME (see marabunta theory figure --list)")
    if args.name not in figures.FIGURES:
        raise UsageError(f"unknown figure {args.name!r}; known: {', '.join(figures.FIGURES)}")
    paths = figures.run_figure(args.name, args.out, _progress_printer())
    for path in paths:
        print(path)
    return 0

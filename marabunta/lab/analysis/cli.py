"""``marabunta analyse``: the collective response of logged runs, compared with the theory."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from marabunta.errors import EXIT_INVALID, UsageError


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "analyse",
        help="H_i and H² of logged runs, beside the theory, with omega0 fitted",
        description=(
            "Read the logs of one or more runs (mock or real robots), compute H_i, H² and H²/N "
            "for each, fit the agents' response rate omega0 by least squares (each run's "
            "control period ΔT, read from its logs, sets the age of the information the "
            "robots act on) and plot H²/N against k for each leader frequency beside the "
            "prediction."
        ),
    )
    p.add_argument("paths", nargs="+", type=Path, help="run folders, or folders holding runs")
    p.add_argument(
        "--mapping",
        choices=["phase", "ramp", "phasor", "real", "run", "lti"],
        default="phase",
        help="how the theory maps to the measured H_i (docs/experiment-vs-theory.md); run: "
        "the phase-locking protocol integrated over each run from its robots' start headings, "
        "for runs that have not settled (rings of hundreds)",
    )
    p.add_argument("--omega0", type=float, help="use this omega0 (rad/s) instead of fitting it")
    p.add_argument(
        "--transient",
        type=float,
        default=0.0,
        metavar="S",
        help="seconds dropped at the start of each run before whole periods are cut",
    )
    p.add_argument(
        "--align",
        choices=["auto", "clocks", "none"],
        default="auto",
        help="remove clock offsets estimated from rx records (auto: when robots ran on "
        "several hosts)",
    )
    p.add_argument(
        "--include-invalid",
        action="store_true",
        help="fit omega0 over runs that did not hold their clock too (by default they are "
        "named and left out; docs/experiment-vs-theory.md, Valid runs)",
    )
    p.add_argument("--out", type=Path, help="folder for compare.png and analysis.json")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(handler=cmd_analyse)


def cmd_analyse(args: argparse.Namespace) -> int:
    from marabunta.lab.analysis import compare

    if args.omega0 is not None and not args.omega0 > 0:
        raise UsageError(f"--omega0 must be positive, got {args.omega0}")
    if args.transient < 0:
        raise UsageError(f"--transient must be >= 0, got {args.transient}")
    for path in args.paths:
        if not path.exists():
            raise UsageError(f"{path}: no such run folder or log file")
    measured = compare.analyse_runs(args.paths, transient=args.transient, align=args.align)
    invalid = [r for r in measured if not r.valid]
    for r in invalid:
        use = "fitted anyway (--include-invalid)" if args.include_invalid else "left out of the fit"
        print(
            f"analyse: warning: run {r.run_id} ({r.path}) is not valid, {use}: "
            f"{'; '.join(r.verdict.problems if r.verdict else [])}",
            file=sys.stderr,
        )
    results = measured if args.include_invalid else [r for r in measured if r.valid]
    if not results:
        print(
            f"analyse: none of the {len(measured)} run(s) is valid: nothing to fit "
            "(--include-invalid fits them anyway)",
            file=sys.stderr,
        )
        return EXIT_INVALID
    if args.omega0 is None:
        print(
            f"analyse: fitting omega0 to {len(results)} run(s), {args.mapping} mapping ...",
            file=sys.stderr,
        )
        fit = compare.fit_omega0(results, mapping=args.mapping)
    else:
        fit = compare.Fit(args.omega0, math.nan, math.nan, len(results), args.mapping)
    out = args.out or (args.paths[0] if args.paths[0].is_dir() else args.paths[0].parent)
    png = compare.plot_comparison(results, fit, out / "compare.png")
    runs = []
    predicted = compare.predict_runs(results, fit.omega0, fit.mapping)
    for r, pred in zip(results, predicted, strict=True):
        tau = r.latency
        lti = compare.predict_h2n(r.n_followers, r.k, r.frequency, fit.omega0, "lti", tau)
        runs.append(
            {
                "path": str(r.path),
                "run_id": r.run_id,
                "k": r.k,
                "frequency_hz": r.frequency,
                "N": r.n_followers,
                "period": r.period,
                "speedup": r.speedup,
                "latency": tau,
                "omega0_eff": fit.omega0 / (1.0 + fit.omega0 * tau),
                **r.response.to_json(),
                "predicted_H2_over_N": float(pred),
                "lti_H2_over_N": lti,
                "clock_offsets": None
                if r.clock_offsets is None
                else {str(i): o for i, o in sorted(r.clock_offsets.items())},
                **(r.verdict.to_json() if r.verdict else {"valid": True, "problems": []}),
                "metrics": r.motion,
                "fitted": True,
            }
        )
    left_out = [
        {
            "path": str(r.path),
            "run_id": r.run_id,
            "k": r.k,
            "frequency_hz": r.frequency,
            **r.response.to_json(),
            **(r.verdict.to_json() if r.verdict else {}),
            "metrics": r.motion,
            "fitted": False,
        }
        for r in measured
        if r not in results
    ]
    result = {"runs": runs, "left_out": left_out, "fit": fit.to_json(), "plot": str(png)}
    (out / "analysis.json").write_text(json.dumps(result, indent=2) + "\n")
    if args.json:
        print(json.dumps(result))
        return 0
    print(
        f"{'run':<28} {'k':>3} {'f (Hz)':>8} {'ΔT (s)':>7} {'H^2':>7} {'H^2/N':>7} "
        f"{'pred':>7} {'LTI':>7}"
    )
    for row in runs:
        print(
            f"{row['run_id'][:28]:<28} {row['k']:>3} {row['frequency_hz']:>8g} "
            f"{row['period']:>7g} "
            f"{row['H2']:>7.3f} {row['H2_over_N']:>7.3f} {row['predicted_H2_over_N']:>7.3f} "
            f"{row['lti_H2_over_N']:>7.3f}" + ("" if row["valid"] else "  NOT VALID")
        )
    for row in left_out:
        print(
            f"{row['run_id'][:28]:<28} {row['k']:>3} {row['frequency_hz']:>8g} {'':>7} "
            f"{row['H2']:>7.3f} {row['H2_over_N']:>7.3f}  NOT VALID, left out of the fit"
        )
    from marabunta.lab.analysis.metrics import summary_lines

    for r in measured:
        if r.motion:
            print(f"{r.run_id[:28]:<28} " + "; ".join(summary_lines(r.motion)))
    if args.omega0 is None:
        print(
            f"fitted omega0 = {fit.omega0:.4g} ± {fit.sigma:.2g} rad/s "
            f"({fit.mapping} mapping, {fit.n_runs} runs, RSS {fit.rss:.3g}; information "
            "age τ = ΔT of each run)"
        )
    print(f"plot: {png}", file=sys.stdout)
    return 0

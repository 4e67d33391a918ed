"""``marabunta theory schedule``: H²/N of a ring following a leader that changes pace.

The model is :func:`marabunta.model.schedule.predict_schedule` (robot side, numpy
only); this is its command line.  docs/schedule.md derives the prediction.
"""

from __future__ import annotations

import argparse
import json
import math
from typing import Any

from marabunta import defaults
from marabunta.errors import AnalysisError, UsageError


def _k_arg(text: str) -> int | str:
    if text == "adaptive":
        return text
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected an even integer or adaptive, got {text!r}"
        ) from None


def add_parser(tsub: Any) -> None:
    """Register ``schedule`` under ``marabunta theory``."""
    from marabunta.lab.swarm.cli import schedule_arg

    p = tsub.add_parser(
        "schedule",
        help="H²/N of a ring following a leader whose pace changes (fixed or adaptive k)",
        description="Predict H²/N of a ring of N followers over a leader schedule "
        "(docs/schedule.md): over the whole window (the swarm's H²/N) and as the "
        "duration-weighted mean of each step's own H²/N.",
    )
    p.add_argument("--n", type=int, default=defaults.SWARM_SIZE - 1, help="N followers")
    p.add_argument(
        "--schedule", type=schedule_arg, required=True, metavar="HZ:S,...", help="the steps"
    )
    p.add_argument(
        "--k",
        type=_k_arg,
        nargs="+",
        default=None,
        help="ring degrees, and/or adaptive (k*(f) of each step); default every even k "
        "and adaptive",
    )
    p.add_argument("--omega0", type=float, required=True, help="agents' response rate (rad/s)")
    p.add_argument(
        "--period", type=float, default=defaults.PERIOD, help="control period ΔT (s); τ = ΔT"
    )
    p.add_argument(
        "--switch-delay",
        type=float,
        default=0.0,
        metavar="S",
        help="s after a change of pace during which the old k still applies (adaptive)",
    )
    p.add_argument("--cycles", type=int, default=1, help="passes of the schedule measured")
    p.add_argument(
        "--metric",
        choices=["phase", "ramp"],
        default="phase",
        help="phase: the phase-locking mapping of marabunta analyse; ramp: its linearisation",
    )
    p.add_argument(
        "--settled",
        action="store_true",
        help="each step settled (the duration-weighted combination alone); default: the "
        "transient after each switch integrated",
    )
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(handler=cmd_schedule)


def _check(args: argparse.Namespace) -> list[int | str]:
    n = args.n
    if not 1 <= n <= 200:
        raise UsageError(f"--n must be from 1 to 200, got {n}")
    if not (math.isfinite(args.omega0) and 0 < args.omega0 <= 1000):
        raise UsageError(f"--omega0 must be in (0, 1000] rad/s, got {args.omega0:g}")
    if not (math.isfinite(args.period) and 0 <= args.period <= 10):
        raise UsageError(f"--period must be from 0 to 10 s, got {args.period:g}")
    if not (math.isfinite(args.switch_delay) and args.switch_delay >= 0):
        raise UsageError(f"--switch-delay must be >= 0 s, got {args.switch_delay:g}")
    if not 1 <= args.cycles <= 1000:
        raise UsageError(f"--cycles must be from 1 to 1000, got {args.cycles}")
    ks: list[int | str] = args.k or [*range(2, n + 1, 2), "adaptive"]
    for k in ks:
        if k != "adaptive" and (not isinstance(k, int) or not 2 <= k <= n or (k % 2 and k != n)):
            raise UsageError(f"--k must be even from 2 to {n} (or {n}) or adaptive, got {k}")
    return ks


def cmd_schedule(args: argparse.Namespace) -> int:
    from marabunta.model.phase_lock import information_age
    from marabunta.model.schedule import adaptive_ks, predict_schedule

    ks = _check(args)
    latency = information_age(args.period)
    rows = []
    for k in ks:
        try:
            pred = predict_schedule(
                args.n,
                args.schedule,
                k,
                args.omega0,
                latency,
                args.switch_delay,
                cycles=args.cycles,
                metric=args.metric,
                transient=not args.settled,
            )
        except (ValueError, AnalysisError) as err:
            raise UsageError(f"--k {k}: {err}") from None
        row: dict[str, Any] = {"k": k, **pred.to_json()}
        if k == "adaptive":
            row["k_per_step"] = adaptive_ks(
                args.n, [f for f, _ in args.schedule], args.omega0, latency
            )
        rows.append(row)
    params = {
        "n": args.n,
        "schedule": [list(s) for s in args.schedule],
        "omega0": args.omega0,
        "period": args.period,
        "latency": latency,
        "switch_delay": args.switch_delay,
        "cycles": args.cycles,
        "metric": args.metric,
        "transient": not args.settled,
    }
    if args.json:
        print(json.dumps({**params, "predictions": rows}))
        return 0
    steps = ",".join(f"{f:g}:{d:g}" for f, d in args.schedule)
    how = "settled steps" if args.settled else "switch transients integrated"
    print(
        f"# ring N={args.n}, schedule {steps} x{args.cycles}, omega0={args.omega0:g} rad/s, "
        f"tau={latency:g} s, {args.metric} mapping, {how}, switch delay {args.switch_delay:g} s"
    )
    print(f"{'k':>9} {'H2/N window':>12} {'H2/N steps':>11}  per step")
    for r in rows:
        per = " ".join(f"{p['H2_over_N']:.3f}@k{p['k']}" for p in r["pieces"])
        print(f"{r['k']!s:>9} {r['H2_over_N']:12.3f} {r['H2_over_N_steps']:11.3f}  {per}")
    return 0

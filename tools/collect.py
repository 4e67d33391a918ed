#!/usr/bin/env python3
"""Collect a run's logs from every robot, verify and merge them, and write a report.

    tools/collect.py --inventory fleet.yaml --run R [--out collected/]   # same as
                                                   # marabunta fleet collect
    tools/collect.py --local runs/paper/logs --run R [--robots 0 1 2]    # logs already here

With ``--local`` nothing is pulled: the logs in DIR/R (``robot-<id>/`` folders or the mock
swarm's flat ``robot-<id>.jsonl`` files) are verified, clock-aligned and measured, and the
report goes to DIR/R/report.md.  ``--robots`` names the robots the run should have: one
without a log is reported missing.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from marabunta import cli
from marabunta.errors import MarabuntaError, UserError


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--local" not in argv:
        return cli.main(["fleet", "collect", *argv])
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--local", type=Path, required=True, metavar="DIR")
    p.add_argument("--run", required=True)
    p.add_argument("--robots", type=int, nargs="+", metavar="ID")
    p.add_argument("--transient", type=float, default=0.0)
    p.add_argument("--no-plot", action="store_true")
    args = p.parse_args(argv)
    from marabunta.lab.fleet import collect
    from marabunta.lab.fleet.runner import table

    try:
        if not (args.local / args.run).is_dir():
            raise UserError(f"--local: no run folder {args.local / args.run}")
        outcomes = collect.local_outcomes(args.local, args.run, args.robots)
        an = collect.analyse(args.local, args.run, outcomes, transient=args.transient)
        report = collect.write_report(an, args.local, plot=not args.no_plot)
    except UserError as err:
        print(f"collect: error: {err}", file=sys.stderr)
        return 2
    except MarabuntaError as err:
        print(f"collect: {type(err).__name__}: {err}", file=sys.stderr)
        return 1
    print(table(list(outcomes.values()), ("ticks", "offset_ms", "H_i")))
    for problem in an.problems:
        print(f"problem: {problem}")
    print(f"report: {report}")
    return 0 if all(o.ok for o in outcomes.values()) else 1


if __name__ == "__main__":
    raise SystemExit(main())

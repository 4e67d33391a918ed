#!/usr/bin/env python3
"""Log volume of a mock-swarm run: bytes on disk in all, and per robot-second.

The issue's case is the paper's experiment run for 30 minutes: 11 robots,
all-to-all (k = 10), 10 Hz.  Time is accelerated (``--speedup``), so the run
takes ``minutes·60/speedup`` real seconds; the logs cover the full clock time,
exactly as a real-time run would (ticks, frames and records count clock time).

It prints the bytes of every robot log file of the run (after the run: closed
segments compressed), per robot-second, and checks that the analysis still reads
the run: H²/N, and the clock offsets from the rx records.

Works with older checkouts too (``PYTHONPATH=/path/to/old/tree``), so "before"
and "after" come from the same script:

    python3 bench/bench_logs.py [--minutes 30] [--robots 11] [--k 10] [--speedup 10]
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import tempfile
import time
from pathlib import Path

from marabunta.lab.analysis.experiment import load_run, response
from marabunta.lab.swarm.launcher import Swarm, SwarmSpec


def main() -> None:
    # a SIGTERM unwinds like ^C, so the robots' processes are stopped too
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=float, default=30.0, help="clock minutes of the run")
    ap.add_argument("--robots", type=int, default=11)
    ap.add_argument("--k", type=int, default=10)
    ap.add_argument("--frequency", type=float, default=0.04)
    ap.add_argument("--speedup", type=float, default=10.0)
    ap.add_argument("--keep", type=Path, default=None, help="keep the run in this folder")
    args = ap.parse_args()
    seconds = args.minutes * 60.0
    import marabunta

    print(
        f"marabunta {marabunta.__version__} from {Path(marabunta.__file__).parent}; "
        f"load average {os.getloadavg()[0]:.2f}"
    )
    with tempfile.TemporaryDirectory() as d:
        out = args.keep or Path(d)
        spec = SwarmSpec(
            out=out,
            robots=args.robots,
            k=args.k,
            frequency=args.frequency,
            periods=seconds * args.frequency - 1.0,
            settle=1.0 / args.frequency,
            speedup=args.speedup,
        )
        swarm = Swarm(spec)
        swarm.prepare()
        t0 = time.time()
        try:
            swarm.start(ready_timeout=600)
            swarm.wait()
        except BaseException:
            swarm.terminate()
            raise
        real = time.time() - t0
        files = sorted(p for p in swarm.log_dir.iterdir() if p.name.startswith("robot-"))
        files = [p for p in files if ".jsonl" in p.name]
        total = sum(p.stat().st_size for p in files)
        run = load_run(swarm.log_dir, align="clocks")
        ticks = sum(tr.footer["ticks"] for tr in run.tracks.values() if tr.footer)
        overruns = sum(tr.footer["overruns"] for tr in run.tracks.values() if tr.footer)
        resp = response(run, *swarm.window())
        assert run.offsets is not None
        print(
            f"{args.robots} robots, k = {args.k}, {spec.duration / 60:.1f} clock minutes at "
            f"x{args.speedup:g} ({real:.0f} s real): {ticks} ticks, {overruns} overruns, "
            f"load average after {os.getloadavg()[0]:.2f}"
        )
        print(
            f"logs: {len(files)} files, {total / 1e6:.2f} MB in all, "
            f"{total / (args.robots * spec.duration):.0f} bytes per robot-second, "
            f"{total / max(1, ticks):.0f} bytes per tick"
        )
        print(
            f"analysis from these logs: H²/N = {resp.H2_over_N:.3f}; clock offsets from "
            f"{run.offsets.pairs} two-way pairs, largest |offset| "
            f"{max(abs(o) for o in run.offsets.offsets.values()) * 1e3:.2f} ms, "
            f"unresolved {list(run.offsets.unresolved)}"
        )
    sys.stdout.flush()


if __name__ == "__main__":
    main()

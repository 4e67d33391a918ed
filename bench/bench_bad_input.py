#!/usr/bin/env python3
"""How long ``marabunta check`` takes to refuse each hostile input: prints, asserts nothing.

The README claims every class of bad input (tests/test_hostile_config.py, whose cases
this reuses) is refused "within a second".  This measures, for each case, the wall time
from spawning ``python -m marabunta check --config FILE`` to its exit (time.monotonic
around the subprocess, so interpreter start-up is included), median and max over
``--repeats`` runs, beside a valid config and a bare ``python -c pass`` for scale.

    python3 bench/bench_bad_input.py [--repeats 5] [--command check|run]
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "tests"))

from conftest import base_config  # noqa: E402
from test_hostile_config import CASES  # noqa: E402  (the tests' cases, not a copy)


def timed(args: list[str], cwd: Path) -> tuple[float, int]:
    t0 = time.monotonic()
    proc = subprocess.run(args, cwd=cwd, capture_output=True, timeout=120, stdin=subprocess.DEVNULL)
    return time.monotonic() - t0, proc.returncode


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--command", choices=["check", "run"], default="check")
    args = ap.parse_args()
    extra = ["--duration", "1"] if args.command == "run" else []
    rows: list[tuple[str, list[float], set[int]]] = []

    def measure(name: str, make_args, build) -> None:
        times, codes = [], set()
        for _ in range(args.repeats):
            with tempfile.TemporaryDirectory() as tmp:
                folder = Path(tmp)
                target = build(folder)
                elapsed, code = timed(make_args(target), folder)
                times.append(elapsed)
                codes.add(code)
        rows.append((name, times, codes))

    py = [sys.executable]
    measure("(python -c pass)", lambda _t: [*py, "-c", "pass"], lambda f: None)

    def valid(folder: Path) -> Path:
        import yaml

        from marabunta.comms import keys

        keys.generate_key(folder / "swarm.key")
        path = folder / "robot.yaml"
        path.write_text(yaml.safe_dump(base_config(3)))
        return path

    cli = [*py, "-m", "marabunta", args.command, "--config"]
    measure("(valid config)", lambda t: [*cli, str(t), *extra], valid)
    for name in sorted(CASES):
        case = CASES[name][0]
        measure(name, lambda t: [*cli, str(t), *extra], lambda f, c=case: c(f)[0])

    print(f"marabunta {args.command}: wall time from spawn to exit, {args.repeats} runs each")
    width = max(len(name) for name, _t, _c in rows)
    print(f"{'case':{width}} {'median':>8} {'max':>8}  exit")
    for name, times, codes in rows:
        print(
            f"{name:{width}} {statistics.median(times):7.3f}s {max(times):7.3f}s  "
            f"{','.join(map(str, sorted(codes)))}"
        )
    hostile = [t for n, t, _ in rows if not n.startswith("(")]
    worst = max(max(t) for t in hostile)
    typical = statistics.median(statistics.median(t) for t in hostile)
    print(f"slowest hostile run: {worst:.3f} s; median of the cases' medians: {typical:.3f} s")


if __name__ == "__main__":
    main()

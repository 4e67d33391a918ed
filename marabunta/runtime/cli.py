"""``marabunta run``, ``marabunta swarm`` and ``marabunta keygen``."""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import time
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING

from marabunta.errors import UsageError

if TYPE_CHECKING:
    from marabunta.runtime.swarm import SwarmSpec


def add_parsers(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "run",
        help="run one robot (the process each robot's computer runs)",
        description="Run one robot from its YAML config until SIGINT/SIGTERM or --duration.",
    )
    p.add_argument("--config", required=True, metavar="FILE", help="the robot's YAML config")
    p.add_argument("--run-id", help="run id (default: UTC start time)")
    p.add_argument("--duration", type=float, help="stop after this many seconds (clock time)")
    p.add_argument(
        "--speedup", type=float, default=1.0, help="time acceleration (mock robots only)"
    )
    p.add_argument(
        "--start-at", type=float, metavar="WALL", help="common clock origin, unix time (swarm use)"
    )
    p.add_argument(
        "--start-from-stdin",
        action="store_true",
        help="print 'ready', then read the clock origin (unix time) from stdin (swarm use)",
    )
    p.add_argument("--log", type=Path, metavar="FILE", help="log file (default under log.dir)")
    p.set_defaults(handler=cmd_run)

    s = sub.add_parser(
        "swarm",
        help="run a mock swarm of robot processes over loopback UDP",
        description="Start N robot processes (robot 0 leads), then print the collective response.",
    )
    s.add_argument("--robots", type=int, default=11, metavar="N", help="robots incl. the leader")
    s.add_argument(
        "--k",
        type=int,
        nargs="+",
        default=None,
        help="ring neighbours (default: the largest even k, all-to-all for odd N; k = N-1 is all)",
    )
    s.add_argument(
        "--frequency",
        type=float,
        nargs="+",
        default=[0.04],
        metavar="HZ",
        help="leader frequency; several k and frequencies run the whole grid",
    )
    s.add_argument(
        "--periods", type=float, default=4.0, metavar="P", help="leader periods measured"
    )
    s.add_argument("--settle", type=float, default=20.0, metavar="S", help="s run before measuring")
    s.add_argument("--speedup", type=float, default=10.0, metavar="S", help="time acceleration")
    s.add_argument("--seed", type=int, default=0, help="seed of the simulated bodies")
    s.add_argument("--out", type=Path, default=None, metavar="DIR", help="output folder")
    s.add_argument("--json", action="store_true", help="print the result as one JSON object")
    s.set_defaults(handler=cmd_swarm)

    c = sub.add_parser(
        "check",
        help="validate a robot's config and swarm key without running it",
    )
    c.add_argument("--config", required=True, metavar="FILE")
    c.set_defaults(handler=cmd_check)

    g = sub.add_parser("keygen", help="write a new random swarm key file")
    g.add_argument("path", type=Path)
    g.add_argument("--force", action="store_true", help="overwrite an existing key")
    g.set_defaults(handler=cmd_keygen)


def cmd_run(args: argparse.Namespace) -> int:
    from marabunta import config
    from marabunta.runtime.clock import Clock
    from marabunta.runtime.robot import open_runtime

    if args.duration is not None and not args.duration > 0:
        raise UsageError(f"--duration must be positive, got {args.duration}")
    if not 0 < args.speedup <= 1000:
        raise UsageError(f"--speedup must be in (0, 1000], got {args.speedup}")
    cfg = config.load(args.config)
    start_at = args.start_at
    if args.start_from_stdin:
        print("ready", flush=True)
        line = sys.stdin.readline()
        try:
            start_at = float(line)
        except ValueError:
            raise UsageError(f"expected a unix time on stdin, got {line.strip()!r}") from None
    clock = Clock(args.speedup, origin=start_at)
    runtime = open_runtime(cfg, clock=clock, run_id=args.run_id, log_path=args.log)

    def on_signal(signum: int, _frame: FrameType | None) -> None:
        runtime.request_stop(signal.Signals(signum).name)

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    if start_at is not None:
        while not runtime.stopping and (remaining := start_at - time.time()) > 0:
            time.sleep(min(0.05, remaining))
    start = clock.origin_mono if start_at is not None else None
    summary = runtime.run(args.duration, start=start)
    late = summary.lateness_stats(clock.speedup)
    print(
        f"robot {cfg.robot.id}: {summary.ticks} ticks, {summary.overruns} overruns, "
        f"p99 lateness {late['p99'] * 1e3:.2f} ms, {summary.stop_reason}; log {summary.log_path}"
    )
    return 0


def _progress_printer() -> object:
    tty = sys.stderr.isatty()
    state = {"last": -1.0}

    def show(frac: float, running: int) -> None:
        step = math.floor(frac * 20)
        if tty:
            bar = "#" * step + "-" * (20 - step)
            print(
                f"\r[{bar}] {frac * 100:5.1f}%  {running} robots running", end="", file=sys.stderr
            )
            if frac >= 1.0:
                print(file=sys.stderr)
        elif step > state["last"]:
            state["last"] = step
            print(f"swarm: {frac * 100:5.1f}%  {running} robots running", file=sys.stderr)

    return show


def _swarm_spec(args: argparse.Namespace, out: Path, k: int, frequency: float) -> SwarmSpec:
    """The validated spec of one swarm run of the command line's grid."""
    from marabunta.runtime.swarm import SwarmSpec

    spec = SwarmSpec(
        out=out,
        robots=args.robots,
        k=k,
        frequency=frequency,
        periods=args.periods,
        settle=args.settle,
        speedup=args.speedup,
        seed=args.seed,
    )
    spec.check()
    return spec


def _swarm_once(args: argparse.Namespace, out: Path, k: int, frequency: float) -> dict:
    from marabunta.analysis.plots import plot_headings
    from marabunta.runtime.swarm import run_swarm

    spec = _swarm_spec(args, out, k, frequency)
    if not args.json:
        print(
            f"mock swarm: {spec.robots} robots (leader 0), ring k = {spec.k}, leader "
            f"{spec.frequency:g} Hz, {spec.periods:g} periods + {spec.settle:g} s settle, "
            f"x{spec.speedup:g} -> about {spec.duration / spec.speedup:.0f} s",
            file=sys.stderr,
        )
    swarm, run, resp = run_swarm(spec, progress=_progress_printer())  # type: ignore[arg-type]
    png = plot_headings(run, resp, out / "headings.png")
    result = {
        "run_id": swarm.run_id,
        "robots": spec.robots,
        "k": spec.k,
        "frequency_hz": spec.frequency,
        "periods": spec.periods,
        "speedup": spec.speedup,
        **resp.to_json(),
        "logs": str(swarm.log_dir),
        "plot": str(png),
    }
    (out / "response.json").write_text(json.dumps(result, indent=2) + "\n")
    return result


def cmd_swarm(args: argparse.Namespace) -> int:
    out = args.out or Path("runs") / time.strftime("swarm-%Y%m%dT%H%M%S")
    ks = args.k or [max(2, (args.robots - 1) // 2 * 2)]
    grid = [(k, f) for f in args.frequency for k in ks]
    for k, f in grid:  # validate the whole grid before running any of it
        _swarm_spec(args, out, k, f)
    if len(grid) == 1:
        result = _swarm_once(args, out, *grid[0])
        if args.json:
            print(json.dumps(result))
            return 0
        print(f"run {result['run_id']}: logs in {result['logs']}")
        print("follower   H_i")
        for rid, h in result["H_i"].items():
            print(f"{rid:>8}   {h:+.3f}")
        print(
            f"H^2 = {result['H2']:.3f}   H^2/N = {result['H2_over_N']:.3f}   "
            f"(N = {result['N']} followers)"
        )
        print(f"plot: {result['plot']}")
        return 0
    results = [_swarm_once(args, out / f"k{k}-f{f:g}", k, f) for k, f in grid]
    summary = {"runs": results, "out": str(out)}
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    if args.json:
        print(json.dumps(summary))
        return 0
    ks = sorted(set(ks))
    print("H^2/N      " + "".join(f"  k={k:<5}" for k in ks))
    for f in args.frequency:
        row = {r["k"]: r["H2_over_N"] for r in results if r["frequency_hz"] == f}
        print(f"{f:>7g} Hz" + "".join(f"  {row[k]:<7.3f}" for k in ks))
    print(f"runs in {out}; compare with the theory: marabunta analyse {out}")
    return 0


def cmd_keygen(args: argparse.Namespace) -> int:
    from marabunta.comms import keys

    keys.generate_key(args.path, overwrite=args.force)
    print(f"wrote a new swarm key to {args.path}")
    return 0


def cmd_check(args: argparse.Namespace) -> int:
    from marabunta import config

    cfg = config.load(args.config)
    cfg.load_key()
    role = cfg.robot.role
    extra = f", leader at {cfg.leader.frequency:g} Hz" if cfg.is_leader and cfg.leader else ""
    k = f" k={cfg.k_resolved}" if cfg.k_resolved is not None else ""
    print(
        f"{args.config}: ok: robot {cfg.robot.id} ({role}{extra}), {cfg.network.kind}{k}, "
        f"neighbours {sorted(cfg.neighbours)}, comms {cfg.comms.backend}, body {cfg.body.backend}, "
        f"logs in {cfg.log_dir}"
    )
    return 0

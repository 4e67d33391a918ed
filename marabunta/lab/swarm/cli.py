"""``marabunta swarm``: the mock-swarm launcher's command line (lab side)."""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

from marabunta import defaults
from marabunta.errors import EXIT_INVALID

#: the default k: the paper's all-to-all for 11 robots, and a ring of 10 for big swarms
#: (all-to-all among hundreds would make every robot handle hundreds of frames a tick)
DEFAULT_MAX_K = 10

if TYPE_CHECKING:
    from marabunta.lab.swarm.launcher import SwarmSpec


SPEEDUP = {"udp": defaults.SWARM_SPEEDUP, "xbee": 2.0}
"""Default time acceleration per comms backend."""


def add_parser(sub: argparse._SubParsersAction) -> None:
    s = sub.add_parser(
        "swarm",
        help="run a mock swarm of robots over loopback UDP or emulated XBee radios",
        description="Run N robots (robot 0 leads), several per worker process (one per core) "
        "on the robot runtime's own code, then print the collective response and whether "
        "the robots held their clock (exit status 3 when a run did not: see "
        "docs/experiment-vs-theory.md, Valid runs).",
    )
    s.add_argument(
        "--robots",
        type=int,
        default=defaults.SWARM_SIZE,
        metavar="N",
        help="robots incl. the leader",
    )
    s.add_argument(
        "--k",
        type=int,
        nargs="+",
        default=None,
        help="ring neighbours (default: the largest even k up to 10: all-to-all for the "
        "paper's 11 robots; k = N-1 is all)",
    )
    s.add_argument(
        "--frequency",
        type=float,
        nargs="+",
        default=[defaults.FREQUENCY],
        metavar="HZ",
        help="leader frequency; several k and frequencies run the whole grid",
    )
    s.add_argument(
        "--periods",
        type=float,
        default=defaults.PERIODS,
        metavar="P",
        help="leader periods measured",
    )
    s.add_argument(
        "--settle", type=float, default=defaults.SETTLE, metavar="S", help="s run before measuring"
    )
    s.add_argument(
        "--period",
        type=float,
        default=defaults.PERIOD,
        metavar="DT",
        help="control period ΔT of every robot (s)",
    )
    s.add_argument(
        "--speedup",
        type=_speedup_arg,
        default=None,
        metavar="S",
        help="time acceleration (default 10; 2 with --comms xbee, whose library costs a robot "
        "~0.5 ms of CPU per frame); auto: the fastest this machine holds for this swarm, "
        "found by short probes and by backing off when a run is not valid",
    )
    s.add_argument("--seed", type=int, default=0, help="seed of the simulated bodies")
    s.add_argument(
        "--start",
        choices=["random", "aligned"],
        default="random",
        help="headings at the start: random (seeded, uniform) or aligned (every robot at the "
        "leader's initial heading, the phase-locking theory's own start; see README)",
    )
    s.add_argument(
        "--workers",
        type=int,
        default=None,
        metavar="W",
        help="worker processes sharing the robots (default: one `marabunta run` process per "
        "robot up to 32 robots, one worker per core beyond; 0: one process per robot)",
    )
    s.add_argument(
        "--body",
        choices=["sim", "ebot"],
        default="sim",
        help="sim: simulated heading response; ebot: the real eBot driver, Kalman localiser "
        "and PID against emulated eBot firmware on ptys (see README)",
    )
    s.add_argument(
        "--ebot-localiser",
        choices=["structured", "filterpy"],
        default=None,
        metavar="ENGINE",
        help="ebot: the Kalman localiser's engine, structured (the default: plain floats) or "
        "filterpy (the reference; imports scipy, about twice the CPU)",
    )
    s.add_argument(
        "--comms",
        choices=["udp", "xbee"],
        default="udp",
        help="udp: loopback multicast; xbee: digi-xbee over emulated radio modules on ptys",
    )
    s.add_argument(
        "--xbee-baud",
        type=int,
        default=None,
        metavar="BAUD",
        help="xbee: serial rate of every module (default 115200)",
    )
    s.add_argument(
        "--xbee-loss",
        type=float,
        default=None,
        metavar="P",
        help="xbee: probability that a receiver misses a frame (seeded; default 0)",
    )
    s.add_argument(
        "--hosts",
        type=Path,
        default=None,
        metavar="FILE",
        help="run the robots on the machines of this hosts file, over ssh (docs/hosts.md)",
    )
    s.add_argument(
        "--arena",
        type=Path,
        default=None,
        metavar="FILE",
        help="arena file (walls and obstacles, docs/arena.md): every body senses it on its "
        "sonars and cannot pass through it, and the robots start in its free area",
    )
    s.add_argument("--out", type=Path, default=None, metavar="DIR", help="output folder")
    s.add_argument("--json", action="store_true", help="print the result as one JSON object")
    s.set_defaults(handler=cmd_swarm)


def _speedup_arg(text: str) -> float | str:
    """``--speedup``: a number, or ``auto``."""
    if text == "auto":
        return "auto"
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number or auto, got {text!r}") from None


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
    from marabunta.lab.swarm.launcher import SwarmSpec

    spec = SwarmSpec(
        out=out,
        robots=args.robots,
        k=k,
        frequency=frequency,
        periods=args.periods,
        settle=args.settle,
        speedup=_fixed_speedup(args),
        period=args.period,
        seed=args.seed,
        workers=args.workers,
        body=args.body,
        start=args.start,
        backend=args.comms,
        radio=_radio_settings(args),
        body_settings=_body_settings(args),
        arena_file=getattr(args, "arena", None),
    )
    if args.hosts is not None:
        from marabunta.lab.swarm.hosts import load_hosts

        spec.hosts = load_hosts(args.hosts)
    spec.check()
    return spec


def _fixed_speedup(args: argparse.Namespace) -> float:
    """The speed-up asked for (``auto``: the first of its ladder, replaced when it runs)."""
    if args.speedup == "auto":
        from marabunta.lab.swarm.launcher import AUTO_LADDER

        return AUTO_LADDER[0]
    return args.speedup if args.speedup is not None else SPEEDUP[args.comms]


def _body_settings(args: argparse.Namespace) -> dict[str, object]:
    """The body settings the command line asks for (ebot only)."""
    if args.ebot_localiser is None:
        return {}
    if args.body != "ebot":
        from marabunta.errors import UsageError

        raise UsageError("--ebot-localiser needs --body ebot")
    return {"localiser": {"engine": args.ebot_localiser}}


def _receive_summary(run: object) -> dict[str, int]:
    """Frames rejected and kernel receive drops over every robot's footer."""
    from marabunta.comms.codec import REASONS

    total = {"rejected": 0, "kernel_drops": 0, "overruns": 0}
    for track in getattr(run, "tracks", {}).values():
        footer = track.footer or {}
        decoder = footer.get("decoder", {})
        total["rejected"] += sum(decoder.get(r, 0) for r in REASONS if r != "own")
        total["kernel_drops"] += footer.get("bus", {}).get("kernel_drops", 0)
        total["overruns"] += footer.get("overruns", 0)
    return total


def _radio_settings(args: argparse.Namespace) -> dict[str, float]:
    """The emulator settings the command line asks for (xbee only)."""
    radio: dict[str, float] = {}
    if args.xbee_baud is not None:
        radio["baud"] = args.xbee_baud
    if args.xbee_loss is not None:
        radio["loss"] = args.xbee_loss
    if radio and args.comms != "xbee":
        from marabunta.errors import UsageError

        raise UsageError("--xbee-baud and --xbee-loss need --comms xbee")
    return radio


def _swarm_once(
    args: argparse.Namespace, out: Path, k: int, frequency: float, held: dict[int, float]
) -> dict:
    """One run of the grid; ``held``: the speed-up ``auto`` settled on for each k so far."""
    from marabunta.lab.analysis.plots import plot_headings
    from marabunta.lab.analysis.validity import swarm_fix
    from marabunta.lab.swarm.launcher import auto_ladder, run_swarm, run_swarm_auto

    spec = _swarm_spec(args, out, k, frequency)
    auto = args.speedup == "auto"
    if not args.json:
        pace = (
            "speed-up auto"
            if auto
            else (f"x{spec.speedup:g} -> about {spec.duration / spec.speedup:.0f} s")
        )
        print(
            f"mock swarm: {spec.robots} robots (leader 0, body {spec.body}) over {spec.backend}, "
            f"ring k = {spec.k}, leader "
            f"{spec.frequency:g} Hz, {spec.periods:g} periods + {spec.settle:g} s settle, {pace}",
            file=sys.stderr,
        )
    attempts = None
    if auto:
        ladder = auto_ladder(spec)
        if k in held:  # another frequency of this k: start where the last one held
            ladder = [s for s in ladder if s <= held[k]]
        swarm, run, resp, attempts = run_swarm_auto(
            spec,
            progress=_progress_printer(),  # type: ignore[arg-type]
            say=lambda line: print(line, file=sys.stderr),
            ladder=ladder,
        )
        spec = swarm.spec
        held[k] = spec.speedup
    else:
        swarm, run, resp = run_swarm(spec, progress=_progress_printer())  # type: ignore[arg-type]
    host_lines = getattr(swarm, "host_lines", None)
    if host_lines is not None and not args.json:
        for line in host_lines():
            print(f"swarm: {line}", file=sys.stderr)
    png = plot_headings(run, resp, out / "headings.png")
    from marabunta.lab.analysis.trajectories import motion_report

    motion = motion_report(run, out)
    verdict = swarm.verdict
    result = {
        "run_id": swarm.run_id,
        "robots": spec.robots,
        "k": spec.k,
        "frequency_hz": spec.frequency,
        "periods": spec.periods,
        "speedup": spec.speedup,
        "period": spec.period,
        **resp.to_json(),
        "receive": _receive_summary(run),
        **verdict.to_json(),
        "logs": str(swarm.log_dir),
        "plot": str(png),
        **motion,
    }
    if attempts is not None:
        result["speedup_auto"] = {
            "chosen": spec.speedup,
            "attempts": [a.to_json() for a in attempts],
        }
    if not verdict.valid:
        result["fix"] = swarm_fix(verdict.kinds, spec.speedup, spec.backend)
        print(
            f"swarm: warning: run {swarm.run_id} (k = {spec.k}, {spec.frequency:g} Hz) is not "
            f"valid: {'; '.join(verdict.problems)}; its H^2/N is not the swarm's response. "
            f"Fix: {result['fix']}",
            file=sys.stderr,
        )
    (out / "response.json").write_text(json.dumps(result, indent=2) + "\n")
    return result


def cmd_swarm(args: argparse.Namespace) -> int:
    out = args.out or Path("runs") / time.strftime("swarm-%Y%m%dT%H%M%S")
    ks = args.k or [max(2, min(DEFAULT_MAX_K, (args.robots - 1) // 2 * 2))]
    grid = [(k, f) for f in args.frequency for k in ks]
    for k, f in grid:  # validate the whole grid before running any of it
        _swarm_spec(args, out, k, f)
    held: dict[int, float] = {}
    if len(grid) == 1:
        result = _swarm_once(args, out, *grid[0], held)
        code = 0 if result["valid"] else EXIT_INVALID
        if args.json:
            print(json.dumps(result))
            return code
        print(f"run {result['run_id']}: logs in {result['logs']}")
        print("follower   H_i")
        for rid, h in result["H_i"].items():
            print(f"{rid:>8}   {h:+.3f}")
        print(
            f"H^2 = {result['H2']:.3f}   H^2/N = {result['H2_over_N']:.3f}   "
            f"(N = {result['N']} followers)"
        )
        rx = result["receive"]
        print(
            f"receive: {rx['rejected']} frames rejected, {rx['kernel_drops']} kernel drops, "
            f"{rx['overruns']} overruns over {result['robots']} robots"
        )
        from marabunta.lab.analysis.metrics import summary_lines

        for line in summary_lines(result["metrics"]):
            print(line)
        if "speedup_auto" in result:
            print(f"speedup auto: x{result['speedup']:g} ({_attempts_line(result)})")
        if result["valid"]:
            print("valid: the robots held their clock")
        else:
            print(f"NOT VALID: {'; '.join(result['problems'])}")
            print(f"fix: {result['fix']}")
        print(f"plot: {result['plot']}")
        print(f"paths: {result['trajectories']}   animation: {result['animation']}")
        return code
    results = [_swarm_once(args, out / f"k{k}-f{f:g}", k, f, held) for k, f in grid]
    bad = [r for r in results if not r["valid"]]
    summary = {"runs": results, "out": str(out), "valid": not bad}
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    code = EXIT_INVALID if bad else 0
    if args.json:
        print(json.dumps(summary))
        return code
    ks = sorted(set(ks))
    print("H^2/N      " + "".join(f"  k={k:<14}" for k in ks))
    for f in args.frequency:
        row = {r["k"]: r for r in results if r["frequency_hz"] == f}
        print(f"{f:>7g} Hz" + "".join(f"  {_cell(row[k]):<16}" for k in ks))
    print(
        "cell: H^2/N, ok or NOT VALID, worst robot's overrun % / frames rejected % / "
        "window coverage %"
    )
    if bad:
        print(
            f"{len(bad)} of {len(results)} runs NOT VALID (their figures are not the swarm's "
            f"response): {'; '.join(bad[0]['problems'])}. Fix: {bad[0]['fix']}"
        )
    print(f"runs in {out}; compare with the theory: marabunta analyse {out}")
    return code


def _cell(r: dict) -> str:
    """One grid cell: H²/N, the flag and the key counters (worst robot)."""
    c = r["checks"]
    flag = "ok" if r["valid"] else "NOT VALID"
    return (
        f"{r['H2_over_N']:.3f} {flag} {c['overrun_share']['worst']:.0%}/"
        f"{c['rejected_share']['worst']:.0%}/{c['coverage']['worst']:.0%}"
    )


def _attempts_line(result: dict) -> str:
    return ", ".join(
        f"{a['kind']} x{a['speedup']:g} {'valid' if a['valid'] else 'not valid'}"
        for a in result["speedup_auto"]["attempts"]
    )

"""``marabunta swarm``: the mock-swarm launcher's command line (lab side)."""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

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
        type=_k_arg,
        nargs="+",
        default=None,
        help="ring neighbours (default: the largest even k up to 10: all-to-all for the "
        "paper's 11 robots; k = N-1 is all); adaptive: every follower rewires its ring to "
        "the leader's time-scale it estimates (docs/adaptive.md)",
    )
    pace = s.add_mutually_exclusive_group()
    pace.add_argument(
        "--frequency",
        type=float,
        nargs="+",
        default=None,
        metavar="HZ",
        help=f"leader frequency (default {defaults.FREQUENCY}); several k and frequencies run "
        "the whole grid",
    )
    pace.add_argument(
        "--schedule",
        type=schedule_arg,
        default=None,
        metavar="HZ:S,...",
        help="a leader that changes pace: HZ for S seconds, step after step (e.g. "
        "0.02:100,0.08:50); the settle runs at the first step, the window is --periods "
        "passes of the schedule (docs/schedule.md)",
    )
    s.add_argument(
        "--periods",
        type=float,
        default=None,
        metavar="P",
        help=f"leader periods measured (default {defaults.PERIODS:g}); with --schedule, "
        "whole passes of the schedule (default 1)",
    )
    s.add_argument(
        "--omega0",
        type=float,
        default=None,
        metavar="W",
        help="with --schedule: the agents' response rate (rad/s) of the printed prediction "
        "(default: the body's, docs/schedule.md)",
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
        "--command",
        dest="orders",
        action="append",
        default=[],
        metavar="T:NAME[:ARG...]",
        help="an operator command the lab sends T clock s after the origin, e.g. 20:light:1:2 "
        "(repeatable; docs/fleet.md)",
    )
    s.add_argument(
        "--behaviour",
        default=None,
        metavar="NAME",
        help="run this behaviour on every robot, with no leader (built in: marching, "
        "area_coverage, perimeter_defence, go_to, or a plug-in's name; docs/behaviours.md); "
        "default: robot 0 leads the rest in heading consensus",
    )
    s.add_argument(
        "--behaviour-setting",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="one of the behaviour's settings (VALUE in YAML: 0.5, [1, 2]; KEY may be "
        "dotted: avoidance.near=0.4); repeatable",
    )
    s.add_argument(
        "--duration",
        type=float,
        default=None,
        metavar="S",
        help="clock seconds a --behaviour run lasts (default 120)",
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
    s.add_argument(
        "--watch",
        type=int,
        default=None,
        metavar="PORT",
        help="serve the live page (marabunta watch) on 127.0.0.1:PORT while the swarm runs",
    )
    s.add_argument(
        "--watch-linger",
        type=float,
        default=0.0,
        metavar="S",
        help="keep the page up S s after the result is printed (default 0)",
    )
    s.set_defaults(handler=cmd_swarm)


def _k_arg(text: str) -> int | str:
    """``--k``: an integer, or ``adaptive``."""
    if text == "adaptive":
        return text
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer or adaptive, got {text!r}") from None


def schedule_arg(text: str) -> tuple[tuple[float, float], ...]:
    """``--schedule HZ:S,HZ:S,...``: (frequency, duration) steps, each positive."""
    steps = []
    for i, item in enumerate(text.split(","), start=1):
        parts = item.strip().split(":")
        if len(parts) != 2:
            raise argparse.ArgumentTypeError(f"step {i}: expected HZ:S, got {item.strip()!r}")
        try:
            f, d = float(parts[0]), float(parts[1])
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"step {i}: expected two numbers HZ:S, got {item.strip()!r}"
            ) from None
        if not (math.isfinite(f) and 0 < f <= 10):
            raise argparse.ArgumentTypeError(f"step {i}: frequency must be in (0, 10] Hz, got {f}")
        if not (math.isfinite(d) and 0 < d <= 1e7):
            raise argparse.ArgumentTypeError(f"step {i}: duration must be in (0, 1e7] s, got {d}")
        steps.append((f, d))
    return tuple(steps)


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


def _swarm_spec(args: argparse.Namespace, out: Path, k: int | str, frequency: float) -> SwarmSpec:
    """The validated spec of one swarm run of the command line's grid."""
    from marabunta.lab.swarm.launcher import SwarmSpec
    from marabunta.lab.swarm.orders import parse_order

    periods = args.periods
    if periods is None:
        periods = 1.0 if args.schedule is not None else defaults.PERIODS
    spec = SwarmSpec(
        out=out,
        robots=args.robots,
        k=k,  # type: ignore[arg-type]  # an int or "adaptive" (_k_arg)
        frequency=frequency,
        schedule=args.schedule,
        periods=periods,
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
        orders=tuple(parse_order(text) for text in args.orders),
        behaviour=args.behaviour,
        behaviour_settings=_behaviour_settings(args),
        run_duration=args.duration,
        arena_file=getattr(args, "arena", None),
    )
    if args.hosts is not None:
        from marabunta.lab.swarm.hosts import load_hosts

        spec.hosts = load_hosts(args.hosts)
    spec.check()
    if not spec.consensus:
        from marabunta.behaviour.registry import BEHAVIOURS

        assert spec.behaviour is not None
        BEHAVIOURS.build_options(spec.behaviour, spec.behaviour_settings, "--behaviour-setting")
    return spec


def _behaviour_settings(args: argparse.Namespace) -> dict[str, object]:
    """``--behaviour-setting KEY=VALUE`` as a mapping (dotted keys nest)."""
    import yaml

    from marabunta.errors import UsageError

    if args.behaviour_setting and args.behaviour is None:
        raise UsageError("--behaviour-setting needs --behaviour")
    out: dict[str, object] = {}
    for item in args.behaviour_setting:
        key, sep, text = item.partition("=")
        if not (sep and key and all(key.split("."))):
            raise UsageError(f"--behaviour-setting must look like KEY=VALUE, got {item!r}")
        try:
            value = yaml.safe_load(text)
        except yaml.YAMLError:
            raise UsageError(f"--behaviour-setting {key}: {text!r} is not a YAML value") from None
        *parents, last = key.split(".")
        node = out
        for part in parents:
            child = node.setdefault(part, {})
            if not isinstance(child, dict):
                raise UsageError(f"--behaviour-setting {key}: {part} is already a value")
            node = child
        node[last] = value
    return out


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
    args: argparse.Namespace,
    out: Path,
    k: int | str,
    frequency: float,
    held: dict[int | str, float],
) -> dict:
    """One run of the grid; ``held``: the speed-up ``auto`` settled on for each k so far."""
    from marabunta.lab.analysis.plots import plot_headings
    from marabunta.lab.analysis.validity import swarm_fix
    from marabunta.lab.swarm.launcher import auto_ladder, run_swarm, run_swarm_auto

    spec = _swarm_spec(args, out, k, frequency)
    auto = args.speedup == "auto"
    if not args.json and not spec.consensus:
        print(
            f"mock swarm: {spec.robots} robots running {spec.behaviour} (no leader, body "
            f"{spec.body}) over {spec.backend}, ring k = {spec.k}, {spec.duration:g} s at "
            f"x{spec.speedup:g}",
            file=sys.stderr,
        )
    elif not args.json:
        pace = (
            "speed-up auto"
            if auto
            else (f"x{spec.speedup:g} -> about {spec.duration / spec.speedup:.0f} s")
        )
        lead = (
            f"{spec.frequency:g} Hz, {spec.periods:g} periods"
            if spec.schedule is None
            else f"schedule {_schedule_text(spec.schedule)} x{spec.periods:g}"
        )
        print(
            f"mock swarm: {spec.robots} robots (leader 0, body {spec.body}) over {spec.backend}, "
            f"ring k = {spec.k}, leader {lead} + {spec.settle:g} s settle, {pace}",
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
        swarm, run, resp = run_swarm(
            spec,
            progress=_progress_printer(),  # type: ignore[arg-type]
            on_start=_watcher(args),
        )
    host_lines = getattr(swarm, "host_lines", None)
    if host_lines is not None and not args.json:
        for line in host_lines():
            print(f"swarm: {line}", file=sys.stderr)
    from marabunta.lab.analysis.trajectories import motion_report

    pictures = _can_draw()
    motion = motion_report(run, out, pictures=pictures)
    verdict = swarm.verdict
    if resp is None:  # a behaviour with no leader: no collective response to report
        result = {**_behaviour_result(spec, swarm, run), **motion}
        if not verdict.valid:
            result["fix"] = swarm_fix(verdict.kinds, spec.speedup, spec.backend)
        (out / "response.json").write_text(json.dumps(result, indent=2) + "\n")
        return result
    png = plot_headings(run, resp, out / "headings.png") if pictures else None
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
        "plot": None if png is None else str(png),
        **motion,
    }
    if spec.schedule is not None:
        result.update(_schedule_result(args, spec, swarm, run))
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


def _behaviour_result(spec: SwarmSpec, swarm: Any, run: object) -> dict:
    """The result of a ``--behaviour`` run: what ran, the receive counters and validity."""
    verdict = swarm.verdict
    return {
        "run_id": swarm.run_id,
        "robots": spec.robots,
        "behaviour": spec.behaviour,
        "behaviour_settings": spec.behaviour_settings,
        "duration": spec.duration,
        "k": spec.k,
        "speedup": spec.speedup,
        "period": spec.period,
        "receive": _receive_summary(run),
        **verdict.to_json(),
        "logs": str(swarm.log_dir),
    }


def _print_behaviour(result: dict) -> None:
    print(f"run {result['run_id']}: logs in {result['logs']}")
    print(
        f"behaviour {result['behaviour']} on {result['robots']} robots for "
        f"{result['duration']:g} s: no H_i or H^2 (they measure heading consensus's response "
        "to a leader, and this run has none)"
    )
    rx = result["receive"]
    print(
        f"receive: {rx['rejected']} frames rejected, {rx['kernel_drops']} kernel drops, "
        f"{rx['overruns']} overruns over {result['robots']} robots"
    )
    from marabunta.lab.analysis.metrics import summary_lines

    for line in summary_lines(result["metrics"]):
        print(line)
    if result["valid"]:
        print("valid: the robots held their clock")
    else:
        print(f"NOT VALID: {'; '.join(result['problems'])}")
        print(f"fix: {result['fix']}")
    print(_pictures_line(result))


def _can_draw() -> bool:
    """Whether matplotlib (the ``lab`` extra) is here to draw the run's pictures: a swarm
    runs and measures without it, and says what it did not draw."""
    import importlib.util

    return importlib.util.find_spec("matplotlib") is not None


def _pictures_line(result: dict) -> str:
    if result.get("trajectories") is None:
        return "pictures: not drawn (matplotlib is not installed: pip install 'marabunta[lab]')"
    heading = f"plot: {result['plot']}\n" if result.get("plot") else ""
    return f"{heading}paths: {result['trajectories']}   animation: {result['animation']}"


def _adaptive_delay() -> float:
    """s after a change of pace before a follower that hears the leader has switched
    (``k: adaptive`` defaults: the window and the hold, docs/adaptive.md section 3)."""
    from marabunta.config import AdaptiveSection

    ad = AdaptiveSection()
    return ad.window + ad.hold


def _schedule_text(schedule: tuple[tuple[float, float], ...]) -> str:
    return ",".join(f"{f:g}:{d:g}" for f, d in schedule)


def _schedule_result(args: argparse.Namespace, spec: SwarmSpec, swarm: object, run: object) -> dict:
    """A scheduled run's extra figures: H²/N of each step measured on its own, their
    duration-weighted mean, and the theory's prediction of both (settled steps)."""
    from marabunta.lab.analysis.experiment import response
    from marabunta.model.phase_lock import information_age
    from marabunta.model.schedule import predict_schedule

    assert spec.schedule is not None
    origin = swarm.start_at  # type: ignore[attr-defined]
    steps = []
    for a, b, f in spec.step_windows():
        r = response(run, origin + a, origin + b)  # type: ignore[arg-type]
        steps.append({"frequency_hz": f, "duration": b - a, "H2_over_N": r.H2_over_N})
    total = sum(s["duration"] for s in steps)
    measured_steps = sum(s["duration"] / total * s["H2_over_N"] for s in steps)
    from marabunta.lab.swarm.launcher import OMEGA0  # the one table, also the band table's

    omega0 = args.omega0 if args.omega0 is not None else OMEGA0[spec.body]
    predicted = {}
    for name, transient in (("predicted", True), ("predicted_settled", False)):
        pred = predict_schedule(
            spec.robots - 1,
            spec.schedule,
            spec.k,
            omega0,
            information_age(spec.period),
            switch_delay=_adaptive_delay() if spec.k == "adaptive" else 0.0,
            cycles=int(spec.periods),
            transient=transient,
        )
        predicted[name] = {
            "omega0": omega0,
            "H2_over_N": pred.h2n,
            "H2_over_N_steps": pred.h2n_steps,
            "mapping": "phase, " + ("transients integrated" if transient else "settled steps"),
        }
    return {
        "schedule": [list(s) for s in spec.schedule],
        "steps": steps,
        "H2_over_N_steps": measured_steps,
        **predicted,
    }


_WATCHES: list = []  # the pages --watch opened (closed when the command returns)


def _watcher(args: argparse.Namespace):  # -> Callable[[Swarm], None] | None
    """``--watch PORT``: open the page once the swarm has its origin (marabunta watch)."""
    if args.watch is None:
        return None

    def start(swarm: object) -> None:
        from marabunta.lab.watch.cli import start_for_swarm

        for old in _WATCHES:  # a grid: one page at a time, on the same port
            old.stop()
        _WATCHES.clear()
        watch = start_for_swarm(swarm, args.watch)
        _WATCHES.append(watch)
        print(f"watch: {watch.url}", file=sys.stderr, flush=True)

    return start


def cmd_swarm(args: argparse.Namespace) -> int:
    if args.watch is not None:
        from marabunta.errors import UsageError

        if args.speedup == "auto":
            raise UsageError("--watch needs a fixed --speedup (auto reruns the swarm)")
        if args.comms != "udp":
            raise UsageError("--watch needs --comms udp (the emulated radios have no spare module)")
        if args.hosts is not None:
            raise UsageError(
                "--watch runs on one machine: not with --hosts (marabunta watch "
                "--config on a machine of the swarm's network hears them all)"
            )
        from marabunta.lab.watch.cli import check_port

        check_port(args.watch)
    try:
        return _cmd_swarm(args)
    finally:
        if _WATCHES:
            sys.stdout.flush()
            time.sleep(max(0.0, args.watch_linger))
        for watch in _WATCHES:
            watch.stop()
        _WATCHES.clear()


def _cmd_swarm(args: argparse.Namespace) -> int:
    out = args.out or Path("runs") / time.strftime("swarm-%Y%m%dT%H%M%S")
    ks = args.k or [max(2, min(DEFAULT_MAX_K, (args.robots - 1) // 2 * 2))]
    if args.omega0 is not None and args.schedule is None:
        from marabunta.errors import UsageError

        raise UsageError("--omega0 needs --schedule (it sets the schedule's prediction)")
    if args.omega0 is not None and not 0 < args.omega0 <= 1000:
        from marabunta.errors import UsageError

        raise UsageError(f"--omega0 must be in (0, 1000] rad/s, got {args.omega0}")
    if args.schedule is not None:
        frequencies = [args.schedule[0][0]]
    else:
        frequencies = args.frequency or [defaults.FREQUENCY]
    grid = [(k, f) for f in frequencies for k in ks]
    if args.behaviour is not None and len(grid) > 1:
        from marabunta.errors import UsageError

        raise UsageError("a --behaviour run takes one --k and one --frequency (no grid)")
    for k, f in grid:  # validate the whole grid before running any of it
        _swarm_spec(args, out, k, f)
    held: dict[int | str, float] = {}
    if len(grid) == 1:
        result = _swarm_once(args, out, *grid[0], held)
        code = 0 if result["valid"] else EXIT_INVALID
        if args.json:
            print(json.dumps(result))
            return code
        if "H_i" not in result:
            _print_behaviour(result)
            return code
        print(f"run {result['run_id']}: logs in {result['logs']}")
        print("follower   H_i")
        for rid, h in result["H_i"].items():
            print(f"{rid:>8}   {h:+.3f}")
        print(
            f"H^2 = {result['H2']:.3f}   H^2/N = {result['H2_over_N']:.3f}   "
            f"(N = {result['N']} followers)"
        )
        if "steps" in result:
            _print_schedule(result)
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
        print(_pictures_line(result))
        return code
    results = [_swarm_once(args, out / _cell_dir(args, k, f), k, f, held) for k, f in grid]
    bad = [r for r in results if not r["valid"]]
    summary = {"runs": results, "out": str(out), "valid": not bad}
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    code = EXIT_INVALID if bad else 0
    if args.json:
        print(json.dumps(summary))
        return code
    ks = sorted(set(ks), key=lambda k: (isinstance(k, str), k if isinstance(k, int) else 0))
    if args.schedule is not None:
        _print_schedule_grid(results, ks)
        if bad:
            print(
                f"{len(bad)} of {len(results)} runs NOT VALID (their figures are not the "
                f"swarm's response): {'; '.join(bad[0]['problems'])}. Fix: {bad[0]['fix']}"
            )
        print(f"runs in {out}")
        return code
    print("H^2/N      " + "".join(f"  k={k:<14}" for k in ks))
    for f in frequencies:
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


def _cell_dir(args: argparse.Namespace, k: int, f: float) -> str:
    return f"k{k}-schedule" if args.schedule is not None else f"k{k}-f{f:g}"


def _print_schedule(result: dict) -> None:
    """A scheduled run's steps and its prediction, beside the measurement."""
    print("step   Hz        s       H^2/N")
    for i, st in enumerate(result["steps"], start=1):
        print(f"{i:>4}   {st['frequency_hz']:<8g}  {st['duration']:<7g} {st['H2_over_N']:.3f}")
    print(
        f"measured  H^2/N {result['H2_over_N']:.3f} (whole window), "
        f"{result['H2_over_N_steps']:.3f} (steps' duration-weighted mean)"
    )
    for key in ("predicted", "predicted_settled"):
        pred = result[key]
        print(
            f"predicted H^2/N {pred['H2_over_N']:.3f} (whole window), "
            f"{pred['H2_over_N_steps']:.3f} (steps) [{pred['mapping']}, "
            f"omega0 {pred['omega0']:.3g} rad/s]"
        )


def _print_schedule_grid(results: list[dict], ks: list[int]) -> None:
    """One line per k: measured and predicted H²/N, whole window and per step."""
    print("k     measured window / steps    predicted window / steps    run")
    for k in ks:
        for r in (r for r in results if r["k"] == k):
            p = r["predicted"]
            flag = "ok" if r["valid"] else "NOT VALID"
            print(
                f"{k:<5} {r['H2_over_N']:.3f} / {r['H2_over_N_steps']:.3f}"
                f"              {p['H2_over_N']:.3f} / {p['H2_over_N_steps']:.3f}"
                f"               {flag}"
            )
    print(
        f"prediction: {results[0]['predicted']['mapping']}, omega0 "
        f"{results[0]['predicted']['omega0']:.3g} rad/s (docs/schedule.md)"
    )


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

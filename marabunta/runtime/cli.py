"""The robot-side commands: ``run``, ``serve`` (the systemd service), ``check``, ``status``,
``keygen``."""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import time
from pathlib import Path
from types import FrameType

from marabunta import defaults
from marabunta.errors import EXIT_RETRY, EXIT_USER, RetryableError, UsageError

EXIT_STATUSES = f"""exit statuses:
  0    the run ended as asked (--duration reached, SIGINT or SIGTERM)
  1    the run failed after start-up (the bus, body or log failed); a restart may help
  {EXIT_USER}    a mistake a restart cannot fix: a bad config, a file it names (key, gains,
       log folder), a serial port that is no device (a folder, a file, /dev/null) or
       an argument; one line on stderr names the file and the key
  {EXIT_RETRY}   start-up failed for a reason a restart may fix: the bus's port is in use,
       its interface address or a device is not there (yet); systemd restarts it
  130  interrupted before the run started
"""

MAX_START_OFFSET = 86_400.0
"""--start-at (or the origin read from stdin) must be within a day of now: a typo
such as an origin in the year 2500 would otherwise wait silently for ever."""


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "run",
        help="run one robot (the process each robot's computer runs)",
        description="Run one robot from its YAML config until SIGINT/SIGTERM or --duration.",
        epilog=EXIT_STATUSES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--config", required=True, metavar="FILE", help="the robot's YAML config")
    p.add_argument("--run-id", help="run id (default: UTC start time)")
    p.add_argument("--duration", type=float, help="stop after this many seconds (clock time)")
    p.add_argument(
        "--speedup",
        type=float,
        default=defaults.RUN_SPEEDUP,
        help="time acceleration (mock robots only)",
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
        "serve",
        help="the robot's service: wait for start/stop commands from the lab, run on command",
        description="Open comms and body, notify systemd READY, then run each run the lab "
        "starts with 'marabunta fleet start' (at its start time) until SIGTERM.  A device "
        "that is not there yet (what run and check exit 75 for) is waited for: READY with "
        "a 'waiting' status, the watchdog fed, another try every 2 s.",
    )
    s.add_argument("--config", required=True, metavar="FILE", help="the robot's YAML config")
    s.add_argument(
        "--max-age",
        type=float,
        default=None,
        metavar="S",
        help="staleness bound of commands, seconds between issue and reception (default 10)",
    )
    s.set_defaults(handler=cmd_serve)

    c = sub.add_parser(
        "check",
        help="validate a robot's config, swarm key, bus, body and log folder, then exit",
        description="Check everything `run` checks at start-up, then exit: the config, the "
        "swarm key, the bus (bound, then released), the body (opened, then closed) and the "
        "log folder (written, then cleaned up).  Exit statuses as for `run`.",
        epilog=EXIT_STATUSES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    c.add_argument("--config", required=True, metavar="FILE")
    c.add_argument("--json", action="store_true", help="one JSON object (for installers)")
    c.set_defaults(handler=cmd_check)

    st = sub.add_parser("status", help="what this robot's service is doing, and its runs")
    st.add_argument("--config", required=True, metavar="FILE")
    st.add_argument("--json", action="store_true", help="one JSON object")
    st.set_defaults(handler=cmd_status)

    g = sub.add_parser(
        "keygen",
        help="write a new random swarm key file (or, with --lab, the lab's command key pair)",
        description="keygen swarm.key: the swarm key every robot and the lab share.  "
        "keygen --lab lab.key: the lab's command key, private (lab.key, stays on the lab "
        "laptop) and public (lab.pub, its line goes into every robot's swarm.lab_public_key).",
    )
    g.add_argument("path", type=Path, nargs="?", help="the swarm key file to write")
    g.add_argument("--lab", type=Path, metavar="FILE", help="write the lab key pair instead")
    g.add_argument("--force", action="store_true", help="overwrite an existing key")
    g.set_defaults(handler=cmd_keygen)


def cmd_run(args: argparse.Namespace) -> int:
    from marabunta import config
    from marabunta.runtime.clock import Clock
    from marabunta.runtime.notify import Notifier
    from marabunta.runtime.scheduler import settle_garbage
    from marabunta.runtime.startup import open_runtime, preload_parts

    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise UsageError(f"--duration must be a positive number of seconds, got {args.duration}")
    if not 0 < args.speedup <= 1000:
        raise UsageError(f"--speedup must be in (0, 1000], got {args.speedup}")
    start_at = None if args.start_at is None else _start_time(args.start_at, "--start-at")
    cfg = config.load(args.config)
    if args.start_from_stdin:
        preload_parts(cfg)  # "ready" means imported: the origin's lead covers opening only
        print("ready", flush=True)
        line = sys.stdin.readline(100)
        try:
            start_at = float(line)
        except ValueError:
            raise UsageError(f"expected a unix time on stdin, got {line.strip()!r}") from None
        start_at = _start_time(start_at, "the start time on stdin")
    clock = Clock(args.speedup, origin=start_at)
    notifier = Notifier.from_env()
    runtime = open_runtime(
        cfg, clock=clock, run_id=args.run_id, log_path=args.log, notifier=notifier
    )
    notifier.ready(f"run {runtime.run_id}: comms and body up")

    def on_signal(signum: int, _frame: FrameType | None) -> None:
        runtime.request_stop(signal.Signals(signum).name)

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    if start_at is not None:
        # the one-off garbage collection now, not in the first ticks' time (the
        # scheduler's own, after the origin, then finds nothing left to do)
        settle_garbage()
        while not runtime.stopping and (remaining := start_at - time.time()) > 0:
            notifier.watchdog()
            time.sleep(min(0.05, remaining))
    start = clock.origin_mono if start_at is not None else None
    summary = runtime.run(args.duration, start=start)
    late = summary.lateness_stats(clock.speedup)
    drops = "" if summary.kernel_drops is None else f", {summary.kernel_drops} kernel drops"
    print(
        f"robot {cfg.robot.id}: {summary.ticks} ticks, {summary.overruns} overruns, "
        f"p99 lateness {late['p99'] * 1e3:.2f} ms, {summary.rejected} frames rejected{drops}, "
        f"{summary.stop_reason}; log {summary.log_path}"
    )
    return 0


def cmd_serve(args: argparse.Namespace) -> int:
    from marabunta import config
    from marabunta.runtime import journal
    from marabunta.runtime.clock import Clock
    from marabunta.runtime.notify import Notifier
    from marabunta.runtime.service import RobotService, open_service
    from marabunta.runtime.waiting import open_when_available

    journal.enable()  # ready, run started, run ended: in the journal at the default level
    cfg = config.load(args.config)
    if args.max_age is not None and not args.max_age > 0:
        raise UsageError(f"--max-age must be positive, got {args.max_age}")
    notifier = Notifier.from_env()
    stop: list[str] = []
    service: RobotService | None = None

    def on_signal(signum: int, _frame: FrameType | None) -> None:
        stop.append(signal.Signals(signum).name)
        if service is not None:
            service.request_stop(stop[-1])

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    # a device that is not there yet (exit 75 for run and check) is waited for here
    service = open_when_available(
        cfg,
        lambda: open_service(cfg, clock=Clock(), notifier=notifier),
        notifier,
        lambda: bool(stop),
    )
    if service is None:
        notifier.stopping(f"stopping: {stop[-1]}")
        print(f"robot {cfg.robot.id}: service stopped while waiting for its devices ({stop[-1]})")
        return 0
    if args.max_age is not None:
        service.commands.max_age = args.max_age
    if stop:
        service.request_stop(stop[-1])
    service.serve()
    print(f"robot {cfg.robot.id}: service stopped ({service._stop_reason or 'done'})")
    return 0


def cmd_status(args: argparse.Namespace) -> int:
    from marabunta import config
    from marabunta.runtime.status import robot_status

    st = robot_status(config.load(args.config))
    if args.json:
        print(json.dumps(st, sort_keys=True))
        return 0
    svc = st["service"] or {}
    print(f"robot {st['robot_id']} ({st['role']}), marabunta {st['version']}")
    print(f"  service: {svc.get('state', 'never started')}  run: {svc.get('run_id') or '-'}")
    if st["unit"]:
        print(f"  unit: {st['unit'].get('ActiveState')} ({st['unit'].get('StatusText', '')})")
    if st["clock_offset"] is not None:
        print(f"  clock: {st['clock_offset'] * 1e3:+.3f} ms from its NTP source")
    for r in st["runs"]:
        print(f"  run {r['run_id']}: {r['bytes']} bytes, {'complete' if r['complete'] else 'open'}")
    return 0


def _start_time(value: float, what: str) -> float:
    """A common clock origin: a finite unix time within :data:`MAX_START_OFFSET` of now."""
    if not (math.isfinite(value) and abs(value - time.time()) <= MAX_START_OFFSET):
        raise UsageError(f"{what} must be a unix time within a day of now, got {value!r}")
    return value


def cmd_keygen(args: argparse.Namespace) -> int:
    from marabunta.comms import keys, labkey

    if (args.path is None) == (args.lab is None):
        raise UsageError("keygen: give a swarm key file, or --lab FILE for the lab key pair")
    if args.lab is not None:
        signer = labkey.generate_lab_key(args.lab, overwrite=args.force)
        pub = labkey.public_path(args.lab)
        print(f"wrote the lab's private key to {args.lab} (keep it on the lab laptop, 0600)")
        print(f"and its public half to {pub}; every robot's config needs:")
        print(f"  swarm: {{lab_public_key: {signer.public_text}}}")
        return 0
    keys.generate_key(args.path, overwrite=args.force)
    print(f"wrote a new swarm key to {args.path}")
    return 0


def cmd_check(args: argparse.Namespace) -> int:
    from marabunta import config
    from marabunta.runtime.startup import check_startup

    cfg = config.load(args.config)
    summary = {
        "robot_id": cfg.robot.id,
        "role": cfg.robot.role,
        "comms": cfg.comms.backend,
        "body": cfg.body.backend,
        "key_file": str(cfg.key_path),
        # what `serve` needs besides: the lab's public key (None: serve refuses)
        "lab_public_key": cfg.swarm.lab_public_key,
        "log_dir": str(cfg.log_dir),
        "devices": sorted(_device_paths(cfg)),
    }
    try:
        check_startup(cfg)
    except RetryableError as err:
        # a device not there yet: the config itself is good (the installer goes on, and
        # the service waits for the device); exit 75 all the same
        if args.json:
            print(json.dumps(summary | {"not_there_yet": str(err)}, sort_keys=True))
        raise
    if args.json:
        print(json.dumps(summary, sort_keys=True))
        return 0
    role = cfg.robot.role
    extra = ""
    if cfg.is_leader and cfg.leader:
        sched = cfg.leader.schedule
        extra = (
            f", leader at {cfg.leader.start_frequency:g} Hz"
            if sched is None
            else f", leader on a {len(sched)}-step schedule ({cfg.leader.schedule_end or 'repeat'})"
        )
    k = f" k={cfg.k_resolved}" if cfg.k_resolved is not None else ""
    print(
        f"{args.config}: ok: robot {cfg.robot.id} ({role}{extra}), {cfg.network.kind}{k}, "
        f"neighbours {sorted(cfg.neighbours)}, comms {cfg.comms.backend}, body {cfg.body.backend}, "
        f"logs in {cfg.log_dir} (key read, bus bound, body opened, log folder written)"
    )
    if cfg.swarm.lab_public_key is None:
        print(
            f"{args.config}: note: no swarm.lab_public_key: 'marabunta serve' (the service) "
            "refuses to start without the lab's public key; 'run' does not need it"
        )
    return 0


def _device_paths(cfg: object) -> set[str]:
    """Every ``/dev/...`` path in the comms and body options (the installer orders the unit
    after these devices)."""
    found: set[str] = set()

    def walk(value: object) -> None:
        if isinstance(value, str) and value.startswith("/dev/"):
            found.add(value)
        elif isinstance(value, dict):
            for v in value.values():
                walk(v)
        elif isinstance(value, (list, tuple)):
            for v in value:
                walk(v)

    import dataclasses

    for options in (getattr(cfg, "comms_options", None), getattr(cfg, "body_options", None)):
        # the resolved options: defaults included (e.g. xbee's port when the file omits it)
        if dataclasses.is_dataclass(options) and not isinstance(options, type):
            walk(dataclasses.asdict(options))
    return found

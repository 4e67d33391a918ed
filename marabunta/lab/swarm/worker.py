"""A mock-swarm worker: many robots in one OS process, on the robot runtime's own code.

Each robot is exactly what ``marabunta run`` builds from its config
(:func:`~marabunta.runtime.startup.open_runtime`, the composition root: bus, body,
codec, neighbour table, behaviour, log writer); one
:class:`~marabunta.runtime.scheduler.Scheduler`, the loop ``marabunta run`` uses for
its one robot, drives them all.  Only the number
of robots per process differs, which is what removes the per-process wake-up
cost that capped the mock swarm at about 100 robots.

Protocol with the launcher (as ``marabunta run --start-from-stdin``): load and
check every config, import what opening them needs, print ``ready``, read the clock
origin (unix time) from stdin, open the robots, run them from the origin for
``--duration`` clock seconds, print one summary line.

    python -m marabunta.lab.swarm.worker --config a.yaml --config b.yaml \\
        --run-id R --duration 60 --speedup 10
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import resource
import signal
import sys
import time
from collections.abc import Sequence
from types import FrameType

from marabunta import config
from marabunta.errors import MarabuntaError, UsageError, UserError
from marabunta.logs.jsonl import wait_for_compression
from marabunta.runtime.clock import Clock
from marabunta.runtime.robot import RobotRuntime
from marabunta.runtime.scheduler import Scheduler
from marabunta.runtime.startup import open_runtime, preload_parts

log = logging.getLogger(__name__)


def raise_fd_limit() -> int:
    """Lift the soft limit on open files to the hard one (a robot holds k + 3 sockets)."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if hard == resource.RLIM_INFINITY or hard > soft:
        with contextlib.suppress(ValueError, OSError):
            resource.setrlimit(resource.RLIMIT_NOFILE, (hard, hard))
            return hard
    return soft


def run_worker(
    paths: Sequence[str],
    *,
    run_id: str,
    duration: float,
    speedup: float,
    start_at: float | None,
    ready: bool = False,
) -> list[RobotRuntime]:
    """Run the robots of ``paths`` in this process; with ``ready``, sync with the launcher."""
    cfgs = [config.load(p) for p in paths]  # every config error before anything opens
    raise_fd_limit()
    if ready:
        for cfg in cfgs:  # "ready" means imported: the origin's lead covers opening only
            preload_parts(cfg)
        print("ready", flush=True)
        line = sys.stdin.readline()
        try:
            start_at = float(line)
        except ValueError:
            raise UsageError(f"expected a unix time on stdin, got {line.strip()!r}") from None
    clock = Clock(speedup, origin=start_at)
    scheduler = Scheduler(clock)
    runtimes: list[RobotRuntime] = []

    def on_signal(signum: int, _frame: FrameType | None) -> None:
        scheduler.request_stop(signal.Signals(signum).name)

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    try:
        for cfg in cfgs:
            runtimes.append(open_runtime(cfg, clock=clock, run_id=run_id))
    except BaseException:
        for rt in runtimes:
            rt.finish({"robots": len(runtimes), "cpu_s": 0.0})
        raise
    for rt in runtimes:
        scheduler.add(rt, duration, start=clock.origin_mono if start_at is not None else None)
    if start_at is not None:
        late = time.time() - start_at
        if late > 0:
            log.warning("robots opened %.3f s after the origin; they join the schedule late", late)
    try:  # (the scheduler writes the headers, then waits for the origin)
        scheduler.run()
    finally:
        wait_for_compression()
    return runtimes


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m marabunta.lab.swarm.worker")
    ap.add_argument("--config", action="append", required=True, metavar="FILE")
    ap.add_argument("--run-id", required=True)
    ap.add_argument("--duration", type=float, required=True)
    ap.add_argument("--speedup", type=float, default=1.0)
    ap.add_argument("--start-at", type=float, default=None, metavar="WALL")
    ap.add_argument("--start-from-stdin", action="store_true")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(name)s %(levelname)s: %(message)s")
    try:
        runtimes = run_worker(
            args.config,
            run_id=args.run_id,
            duration=args.duration,
            speedup=args.speedup,
            start_at=args.start_at,
            ready=args.start_from_stdin,
        )
    except UserError as err:
        print(f"marabunta: error: {err}", file=sys.stderr)
        return 2
    except MarabuntaError as err:
        print(f"marabunta: {type(err).__name__}: {err}", file=sys.stderr)
        return 1
    ticks = sum(rt.summary.ticks for rt in runtimes)
    overruns = sum(rt.summary.overruns for rt in runtimes)
    print(f"worker: {len(runtimes)} robots, {ticks} ticks, {overruns} overruns", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

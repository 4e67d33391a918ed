#!/usr/bin/env python3
"""Capacity of one machine: mock swarms on a ring (k = 2) in real time at 10 Hz.

For each size it prints, from the robots' own logs:

* CPU per robot-tick: the worker processes' CPU time (loop only) over all ticks;
* p50/p99/max tick lateness over every tick of every robot (real ms);
* overruns (deadlines skipped because a tick was more than a period late), also as a
  fraction of all deadlines;
* peak memory per robot: each process's own VmHWM (/proc/PID/status) divided by the
  robots it hosts.  Beside it, today's figure: the largest ``ru_maxrss``, which Linux
  carries over from the parent across fork and exec, so it is the launcher's memory;
* log bytes per robot-second: every log file of the run, after compression;
* the 1-minute load average, sampled every second during the run (mean and max), and the
  machine's busy share of CPU time over the run (/proc/stat): the load average lags, so a
  run after a heavy one shows some of its load;
* the speed index (``machine.py``) measured just before the size ran, so that each row
  can be compared with others at equal machine speed;

A size is sustained when its p99 lateness is under 10 ms and under 0.1 % of its
deadlines overran.  The capacity is the largest size such that it and every smaller
one tried are sustained (never larger than one that failed).  Today's rule (p99 only,
overruns ignored, the largest passing size even after a failure) is printed beside it.

``--virtual N`` first measures the robots' CPU per robot-tick without real time: the
robots one worker would host in an N-robot ring (N / 2, on their real UDP sockets and
logs, in this process), driven by the scheduler on a virtual clock, every tick back to back.
The figure leaves out the wake-ups and the cache a real-time run loses between them, and
depends little on what else the machine runs, so code can be compared with code on a
busy machine (run each alternately).

``--baseline`` first runs the same ring the way the mock swarm did before: one
``marabunta run`` process per robot, one shared multicast group (every robot receives
every frame) — the named alternative for the CPU-per-robot-tick ratio.

    python3 bench/bench_capacity.py [--sizes 100 250 500 1000] [--seconds 20] [--baseline 100]
                                    [--workers W] [--virtual 1000]
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import tempfile
import threading
import time
from pathlib import Path

import machine
import numpy as np

from marabunta import config
from marabunta.lab.swarm.launcher import Swarm, SwarmSpec
from marabunta.lab.swarm.worker import raise_fd_limit
from marabunta.logs.jsonl import read_records
from marabunta.logs.segments import find_logs

P99_LIMIT_MS = 10.0
OVERRUN_LIMIT = 0.001


class LoadSampler(threading.Thread):
    """The 1-minute load average, once a second, while a run lasts."""

    def __init__(self) -> None:
        super().__init__(daemon=True)
        self.samples: list[float] = []
        self._done = threading.Event()

    def run(self) -> None:
        while not self._done.wait(1.0):
            self.samples.append(os.getloadavg()[0])

    def stop(self) -> tuple[float, float]:
        self._done.set()
        self.join()
        s = self.samples or [os.getloadavg()[0]]
        return float(np.mean(s)), float(max(s))


def cpu_times() -> tuple[int, int]:
    """(busy, total) jiffies of the whole machine from /proc/stat (idle and iowait not busy)."""
    with open("/proc/stat") as f:
        v = [int(x) for x in f.readline().split()[1:]]
    return sum(v) - v[3] - v[4], sum(v)


#: how the mock swarm ran before: every frame decoded and logged, one JSON line each
TODAY_LOGS = {"rx": "all", "rx_records": "frames", "compress": False}


def run_size(
    tmp: Path,
    robots: int,
    seconds: float,
    workers: int | None,
    groups: str,
    log_settings: dict | None = None,
) -> dict[str, float]:
    spec = SwarmSpec(
        out=tmp / f"n{robots}-{groups}-{workers}",
        robots=robots,
        k=2,
        frequency=1.0 / seconds,
        periods=1.0,
        settle=0.0,
        speedup=1.0,
        workers=workers,
        groups=groups,
        log_settings=dict(log_settings or {}),
    )
    swarm = Swarm(spec)
    swarm.prepare()
    speed = machine.speed_ms()
    load0 = os.getloadavg()[0]
    sampler = LoadSampler()
    busy0 = busy1 = (0, 0)
    try:
        swarm.start(ready_timeout=600)
        busy0 = cpu_times()
        sampler.start()
        swarm.wait()
        busy1 = cpu_times()
    except BaseException:
        swarm.terminate()
        raise
    finally:
        load_mean, load_max = sampler.stop() if sampler.is_alive() else (load0, load0)
    late: list[np.ndarray] = []
    overruns = ticks = 0
    procs: dict[int, dict] = {}
    maxrss = 0
    for f in find_logs(swarm.log_dir):
        recs = list(read_records(f))
        late.append(np.array([r["late"] for r in recs if r["type"] == "tick"]))
        foot = recs[-1]
        assert foot["type"] == "footer", f
        overruns += foot["overruns"]
        ticks += foot["ticks"]
        proc = foot["process"]
        procs[proc["pid"]] = proc
        maxrss = max(maxrss, foot["maxrss_kb"])
    lat = np.concatenate(late) * 1e3
    log_bytes = sum(p.stat().st_size for p in swarm.log_dir.glob("robot-*.jsonl*"))
    return {
        "robots": robots,
        "processes": len(procs),
        "ticks": ticks,
        "p50_ms": float(np.percentile(lat, 50)),
        "p99_ms": float(np.percentile(lat, 99)),
        "max_ms": float(lat.max()),
        "overruns": overruns,
        "overrun_frac": overruns / max(1, ticks + overruns),
        "cpu_us_per_tick": sum(p["cpu_s"] for p in procs.values()) / max(1, ticks) * 1e6,
        "mem_mb_per_robot": sum(p["vm_hwm_kb"] for p in procs.values()) / robots / 1024,
        "mem_mb_per_process": max(p["vm_hwm_kb"] for p in procs.values()) / 1024,
        "maxrss_mb": maxrss / 1024,
        "log_bytes_per_robot_s": log_bytes / (robots * spec.duration),
        "load_before": load0,
        "load_mean": load_mean,
        "load_max": load_max,
        # the 1-minute load average lags (a previous run's load shows in the next one):
        # the machine's busy share during this run is the direct figure
        "cpu_busy": (busy1[0] - busy0[0]) / max(1, busy1[1] - busy0[1]),
        "speed_ms": speed,
    }


def virtual_cpu(tmp: Path, robots: int, seconds: float) -> dict[str, float]:
    """CPU per robot-tick of one worker's share of a ``robots`` ring on a virtual clock."""
    from marabunta.runtime.clock import ManualClock
    from marabunta.runtime.scheduler import Scheduler
    from marabunta.runtime.startup import open_runtime

    spec = SwarmSpec(
        out=tmp / f"virtual-{robots}", robots=robots, k=2, frequency=1.0 / seconds,
        periods=1.0, settle=0.0, groups="per_sender",
    )  # fmt: skip
    swarm = Swarm(spec)
    swarm.prepare()
    raise_fd_limit()
    clock = ManualClock(start=100.0, wall_start=time.time())
    scheduler = Scheduler(clock)
    share = [config.load(swarm.config_paths[r]) for r in range(robots // 2)]
    runtimes = [open_runtime(cfg, clock=clock, run_id=swarm.run_id) for cfg in share]
    for rt in runtimes:
        scheduler.add(rt, spec.duration, start=clock.monotonic() + 0.5)
    t0 = os.times()
    scheduler.run()
    t1 = os.times()
    ticks = sum(rt.summary.ticks for rt in runtimes)
    accepted = sum(rt.decoder.stats["accepted"] for rt in runtimes)
    return {
        "robots": len(runtimes),
        "ticks": ticks,
        "frames_per_tick": accepted / max(1, ticks),
        # the scheduler's own figure, the loop's CPU time (headers left out), as the first
        # robot to finish took it (later ones include the footers written before theirs)
        "cpu_us_per_tick": min(rt.summary.cpu_s for rt in runtimes)
        * len(runtimes)
        / max(1, ticks)
        * 1e6,
        "user_us": (t1.user - t0.user) / max(1, ticks) * 1e6,
        "sys_us": (t1.system - t0.system) / max(1, ticks) * 1e6,
    }


HEAD = (
    "robots procs   ticks  p50 ms  p99 ms  max ms  overruns (frac)   CPU µs/tick  "
    "MB/robot (VmHWM; per process)  [ru_maxrss MB]  log B/robot-s  load mean/max  CPU busy  "
    "speed ms"
)


def row(r: dict[str, float], verdict: str) -> str:
    return (
        f"{r['robots']:>6} {r['processes']:>5} {r['ticks']:>7} {r['p50_ms']:>7.2f} "
        f"{r['p99_ms']:>7.2f} {r['max_ms']:>7.1f} {r['overruns']:>9} ({r['overrun_frac']:.2%})"
        f" {r['cpu_us_per_tick']:>11.1f}  {r['mem_mb_per_robot']:>12.2f}"
        f" ({r['mem_mb_per_process']:>6.1f} MB)   "
        f"[{r['maxrss_mb']:>12.1f}]  {r['log_bytes_per_robot_s']:>13.0f}  "
        f"{r['load_mean']:.2f}/{r['load_max']:.2f}  {r['cpu_busy']:>6.0%}  "
        f"{r['speed_ms']:>8.2f}  {verdict}"
    )


def sustained(r: dict[str, float]) -> bool:
    return r["p99_ms"] < P99_LIMIT_MS and r["overrun_frac"] < OVERRUN_LIMIT


def main() -> None:
    # a SIGTERM unwinds like ^C, so the robots' processes are stopped too
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="*", default=[100, 250, 500, 1000])
    ap.add_argument("--seconds", type=float, default=20.0, help="real seconds per run")
    ap.add_argument("--workers", type=int, default=None, help="default: one per core")
    ap.add_argument(
        "--baseline",
        type=int,
        nargs="*",
        default=[],
        metavar="N",
        help="also run N robots one process per robot on a shared group (today's design)",
    )
    ap.add_argument(
        "--virtual",
        type=int,
        nargs="*",
        default=[],
        metavar="N",
        help="also measure CPU per robot-tick of N/2 robots of an N ring on a virtual clock",
    )
    args = ap.parse_args()
    print(f"{machine.describe()}; ring k = 2, 10 Hz, real time, {args.seconds:g} s per run")
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        for n in args.virtual:
            v = virtual_cpu(tmp, n, args.seconds)
            print(
                f"virtual clock, {v['robots']} robots of a {n}-robot ring in one process, "
                f"{v['ticks']} ticks back to back, {v['frames_per_tick']:.2f} frames "
                f"received per tick: CPU per robot-tick {v['cpu_us_per_tick']:.1f} µs "
                f"(user {v['user_us']:.1f}, system {v['sys_us']:.1f}, with the footers); "
                f"speed index {machine.speed_ms():.2f} ms",
                flush=True,
            )
        if args.baseline:
            print(
                "\nbaseline (today's design): one `marabunta run` process per robot, one shared "
                "group, every frame decoded and logged as JSON"
            )
            print(HEAD)
            base = {}
            for n in args.baseline:
                r = run_size(tmp, n, args.seconds, 0, "shared", TODAY_LOGS)
                base[n] = r
                print(row(r, "ok" if sustained(r) else "not sustained"), flush=True)
        w = args.workers or os.cpu_count()
        results = []
        if args.sizes:
            print(f"\nmulti-robot workers ({w} per machine), per-sender groups, log format 2")
            print(HEAD)
        for n in args.sizes:
            r = run_size(tmp, n, args.seconds, args.workers, "per_sender")
            results.append(r)
            print(row(r, "ok" if sustained(r) else "not sustained"), flush=True)
            time.sleep(2.0)
    if not results:
        print(f"speed index at the end: {machine.speed_ms():.2f} ms (see the machine line)")
        return
    capacity = 0
    for r in results:
        if not sustained(r):
            break
        capacity = int(r["robots"])
    old_rule = max((int(r["robots"]) for r in results if r["p99_ms"] < P99_LIMIT_MS), default=0)
    print(
        f"\ncapacity (p99 < {P99_LIMIT_MS:g} ms and overruns < {OVERRUN_LIMIT:.1%}, "
        f"no smaller size failing): {capacity} robots"
    )
    print(f"[today's rule, p99 only, overruns ignored: {old_rule} robots]")
    for n, b in base.items() if args.baseline else ():
        same = next((r for r in results if r["robots"] == n), None)
        if same is not None:
            print(
                f"CPU per robot-tick at {n} robots: {same['cpu_us_per_tick']:.1f} µs in workers "
                f"vs {b['cpu_us_per_tick']:.1f} µs one process per robot "
                f"({b['cpu_us_per_tick'] / same['cpu_us_per_tick']:.1f}x)"
            )
    print(f"speed index at the end: {machine.speed_ms():.2f} ms (see the machine line)")


if __name__ == "__main__":
    main()

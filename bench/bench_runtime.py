#!/usr/bin/env python3
"""Robot runtime benchmarks: they print figures and assert nothing.

1. Start-up: time from spawning ``marabunta run`` to its first tick (median of 3).
2. One robot in an 11-robot real-time swarm at 10 Hz: CPU per tick (sleep excluded,
   i.e. process CPU time / ticks, including receiving and logging the 10 neighbours'
   frames) and peak RSS of one robot process.
3. Capacity: how many loopback robots one machine sustains at 10 Hz in real time
   with p99 tick lateness under 10 ms (lateness over every tick of every robot).

Goals on a 2-core machine: < 1 ms per tick, < 80 MB RSS, >= 50 robots.

    python3 bench/bench_runtime.py [--sizes 25 50 75 100] [--seconds 15]
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from marabunta.lab.swarm.launcher import Swarm, SwarmSpec
from marabunta.logs.jsonl import read_records


def startup(tmp: Path, repeats: int = 3) -> list[float]:
    spec = SwarmSpec(out=tmp / "startup", robots=3, k=2, frequency=0.05)
    swarm = Swarm(spec)
    swarm.prepare()
    out = []
    for i in range(repeats):
        log = tmp / f"startup-{i}.jsonl"
        t_spawn = time.time()
        subprocess.run(
            [
                sys.executable,
                "-m",
                "marabunta",
                "run",
                "--config",
                str(swarm.config_paths[1]),
                "--duration",
                "1",
                "--log",
                str(log),
            ],
            check=True,
            stdout=subprocess.DEVNULL,
        )
        first = next(r for r in read_records(log) if r["type"] == "tick")
        out.append(first["t_wall"] - t_spawn)
    return out


def swarm_run(tmp: Path, robots: int, seconds: float) -> dict[str, float]:
    spec = SwarmSpec(
        out=tmp / f"n{robots}",
        robots=robots,
        k=2,
        frequency=1.0 / seconds,
        periods=1.0,
        settle=0.0,
        speedup=1.0,
    )
    swarm = Swarm(spec)
    swarm.prepare()
    swarm.start(ready_timeout=600)
    swarm.wait()
    late: list[float] = []
    cpu_per_tick: list[float] = []
    rss: list[float] = []
    overruns = 0
    for f in sorted(swarm.log_dir.glob("robot-*.jsonl")):
        recs = list(read_records(f))
        late.extend(r["late"] for r in recs if r["type"] == "tick")
        foot = recs[-1]
        cpu_per_tick.append(foot["cpu_s"] / max(1, foot["ticks"]))
        rss.append(foot["maxrss_kb"] / 1024)
        overruns += foot["overruns"]
    lat = np.asarray(late)
    return {
        "robots": robots,
        "ticks": len(lat),
        "p50_ms": float(np.percentile(lat, 50) * 1e3),
        "p99_ms": float(np.percentile(lat, 99) * 1e3),
        "max_ms": float(lat.max() * 1e3),
        "overruns": overruns,
        "cpu_ms_per_tick": statistics.median(cpu_per_tick) * 1e3,
        "rss_mb": max(rss),
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="+", default=[25, 50, 75, 100])
    ap.add_argument("--seconds", type=float, default=15.0)
    args = ap.parse_args()
    print(f"machine: {os.cpu_count()} cores, python {sys.version.split()[0]}")
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        st = startup(tmp)
        print(
            f"start-up to first tick: median {statistics.median(st):.3f} s "
            f"(runs: {', '.join(f'{s:.3f}' for s in st)})"
        )
        r = swarm_run(tmp, 11, args.seconds)
        print(
            f"11 robots, 10 Hz, real time: CPU per tick {r['cpu_ms_per_tick']:.3f} ms "
            f"(goal < 1 ms), peak RSS {r['rss_mb']:.1f} MB (goal < 80 MB), "
            f"p99 lateness {r['p99_ms']:.2f} ms"
        )
        print("robots  ticks   p50 ms  p99 ms  max ms  overruns  cpu ms/tick  rss MB")
        best = 0
        for n in args.sizes:
            r = swarm_run(tmp, n, args.seconds)
            ok = r["p99_ms"] < 10.0
            best = n if ok else best
            print(
                f"{n:>6} {r['ticks']:>6} {r['p50_ms']:>8.2f} {r['p99_ms']:>7.2f} "
                f"{r['max_ms']:>7.1f} {r['overruns']:>9} {r['cpu_ms_per_tick']:>12.3f} "
                f"{r['rss_mb']:>7.1f}  {'ok' if ok else 'p99 >= 10 ms'}"
            )
        print(
            f"largest swarm sustained at 10 Hz with p99 lateness < 10 ms: {best} robots "
            "(goal >= 50)"
        )


if __name__ == "__main__":
    main()

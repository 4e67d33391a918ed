#!/usr/bin/env python3
"""Robot runtime benchmarks: they print figures and assert nothing.

1. Start-up: time from spawning ``marabunta run`` to its first tick (median of 3).
2. One robot in an 11-robot real-time swarm at 10 Hz, one ``marabunta run`` process per
   robot as on real robots: CPU per tick (sleep excluded, i.e. process CPU time / ticks,
   including receiving and logging the 10 neighbours' frames) and the peak memory of
   one robot process (its own VmHWM; ``ru_maxrss`` beside it includes the launcher's).

Goals on a 2-core machine: < 1 ms per tick, < 80 MB per robot process.  How many
robots one machine holds: ``bench/bench_capacity.py``.

    python3 bench/bench_runtime.py [--seconds 15]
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

import machine
import numpy as np

from marabunta.lab.swarm.launcher import Swarm, SwarmSpec
from marabunta.logs.jsonl import read_records
from marabunta.logs.segments import find_logs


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
        k=robots - 1,
        frequency=1.0 / seconds,
        periods=1.0,
        settle=0.0,
        speedup=1.0,
        workers=0,
    )
    swarm = Swarm(spec)
    swarm.prepare()
    swarm.start(ready_timeout=600)
    swarm.wait()
    late: list[float] = []
    cpu_per_tick: list[float] = []
    hwm: list[float] = []
    rss: list[float] = []
    for f in find_logs(swarm.log_dir):
        recs = list(read_records(f))
        late.extend(r["late"] for r in recs if r["type"] == "tick")
        foot = recs[-1]
        cpu_per_tick.append(foot["cpu_s"] / max(1, foot["ticks"]))
        hwm.append(foot["vm_hwm_kb"] / 1024)
        rss.append(foot["maxrss_kb"] / 1024)
    lat = np.asarray(late)
    return {
        "p99_ms": float(np.percentile(lat, 99) * 1e3),
        "cpu_ms_per_tick": statistics.median(cpu_per_tick) * 1e3,
        "hwm_mb": max(hwm),
        "rss_mb": max(rss),
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=15.0)
    args = ap.parse_args()
    print(machine.describe())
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
            f"(goal < 1 ms), peak memory of a robot process {r['hwm_mb']:.1f} MB (VmHWM; "
            f"goal < 80 MB) [ru_maxrss {r['rss_mb']:.1f} MB], p99 lateness {r['p99_ms']:.2f} ms; "
            f"load average {os.getloadavg()[0]:.2f}"
        )


if __name__ == "__main__":
    main()

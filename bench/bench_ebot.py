#!/usr/bin/env python3
"""eBot body benchmarks against the emulated firmware: they print figures, assert nothing.

1. Per tick at 10 Hz, real time: the wall time of ``pose()`` + ``command()`` (driver
   drain, Kalman predict/update of the samples since the last tick, PID, wheel command)
   and the process CPU per tick including the stream reader thread; beside the ``sim``
   body's ``pose()`` + ``command()``, and the ``ebot`` body with the ``filterpy``
   localiser engine (the default is ``structured``).  Goal: the whole robot loop under
   1 ms per tick.
2. The stream reader alone at 20 Hz: process CPU while only the driver runs.
3. Start-up to the first tick of ``marabunta run`` (median of 3): ``sim``; ``ebot``
   against a running emulator (handshake and gyro calibration included); ``ebot`` with
   ``emulate: true`` (the body also starts the emulator); ``ebot`` with the filterpy
   engine (filterpy and scipy imported); and the import cost of filterpy.
4. Mock-swarm capacity at 10 Hz in real time, ``--body ebot`` beside ``--body sim`` in the
   same run: p99 tick lateness < 10 ms over every tick of every robot (as
   bench_runtime.py measures ``sim``), and the CPU of the launcher's firmware thread.

    python3 bench/bench_ebot.py [--sizes 11 25 50] [--seconds 15] [--skip-capacity]
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import machine
import numpy as np
import yaml

from marabunta.body import open_body
from marabunta.body.ebot.driver import DriverConfig, EbotDriver
from marabunta.comms import keys
from marabunta.lab.swarm.launcher import Swarm, SwarmSpec
from marabunta.logs.jsonl import read_records
from marabunta.logs.segments import find_logs
from marabunta.runtime.clock import Clock

EMULATOR = [sys.executable, "-m", "marabunta.emulators.ebot"]


def start_emulator(link: Path) -> subprocess.Popen[bytes]:
    proc = subprocess.Popen([*EMULATOR, "--pty-link", str(link)], stdout=subprocess.PIPE)
    assert proc.stdout is not None and proc.stdout.readline().startswith(b"ready")
    return proc


def per_tick(port: str, seconds: float) -> dict[str, float]:
    clock = Clock()
    out: dict[str, float] = {}
    variants = (
        ("ebot", "ebot", {"port": port}),
        ("ebotf", "ebot", {"port": port, "localiser": {"engine": "filterpy"}}),
        ("sim", "sim", {}),
    )
    for name, backend, settings in variants:
        body = open_body(backend, 1, settings, clock.monotonic)
        costs, thread_cpu = [], []
        cpu0, n = time.process_time(), 0
        next_t = clock.monotonic()
        end = next_t + seconds
        while next_t < end:
            t, c = time.perf_counter(), time.thread_time()
            p = body.pose()
            body.command(p.heading + 0.5, 0.05)
            costs.append(time.perf_counter() - t)
            thread_cpu.append(time.thread_time() - c)
            n += 1
            next_t += 0.1
            clock.sleep(max(0.0, next_t - clock.monotonic()))
        cpu = time.process_time() - cpu0
        body.close()
        c = np.asarray(costs) * 1e6
        out[f"{name}_median_us"] = float(np.median(c))
        out[f"{name}_p99_us"] = float(np.percentile(c, 99))
        out[f"{name}_thread_cpu_us"] = float(np.median(thread_cpu) * 1e6)
        out[f"{name}_cpu_us_per_tick"] = cpu / n * 1e6
    return out


def reader_cpu(port: str, seconds: float) -> tuple[float, int]:
    d = EbotDriver(DriverConfig(port=port))
    d.connect()
    d.start()
    cpu0 = time.process_time()
    time.sleep(seconds)
    cpu = time.process_time() - cpu0
    lines = d.stats["lines"]
    d.close()
    return cpu / seconds, lines


def _config(tmp: Path, name: str, body: dict) -> Path:
    keys.generate_key(tmp / "swarm.key", overwrite=True)
    cfg = {
        "robot": {"id": 1},
        "swarm": {"size": 2, "key_file": "swarm.key"},
        "network": {"kind": "all"},
        "comms": {"backend": "udp", "settings": {"port": 47000 + os.getpid() % 1000}},
        "body": body,
        "log": {"dir": "logs"},
    }
    path = tmp / f"{name}.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


def startup(tmp: Path, port: str, repeats: int = 3) -> dict[str, list[float]]:
    variants = {
        "sim": {"backend": "sim"},
        "ebot (emulator running)": {"backend": "ebot", "settings": {"port": port}},
        "ebot (emulate: true)": {"backend": "ebot", "settings": {"emulate": True}},
        "ebot (emulator running, engine filterpy)": {
            "backend": "ebot",
            "settings": {"port": port, "localiser": {"engine": "filterpy"}},
        },
    }
    out: dict[str, list[float]] = {}
    for name, body in variants.items():
        path = _config(tmp, name.split()[0] + str(len(out)), body)
        times = []
        for i in range(repeats):
            log = tmp / f"startup-{len(out)}-{i}.jsonl"
            t_spawn = time.time()
            subprocess.run(
                [sys.executable, "-m", "marabunta", "run", "--config", str(path),
                 "--duration", "1", "--log", str(log)],
                check=True, stdout=subprocess.DEVNULL,
            )  # fmt: skip
            first = next(r for r in read_records(log) if r["type"] == "tick")
            times.append(first["t_wall"] - t_spawn)
        out[name] = times
    return out


def import_cost(module: str, repeats: int = 3) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        subprocess.run([sys.executable, "-c", f"import {module}"], check=True)
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def swarm_run(tmp: Path, robots: int, seconds: float, body: str) -> dict[str, float]:
    spec = SwarmSpec(
        out=tmp / f"{body}-n{robots}",
        robots=robots,
        k=2,
        frequency=1.0 / seconds,
        periods=1.0,
        settle=0.0,
        speedup=1.0,
        body=body,  # type: ignore[arg-type]
    )
    swarm = Swarm(spec)
    swarm.prepare()
    ru0 = resource.getrusage(resource.RUSAGE_SELF)
    swarm.start(ready_timeout=900)
    t_origin = swarm.start_at
    swarm.wait()
    ru1 = resource.getrusage(resource.RUSAGE_SELF)
    host_cpu = (ru1.ru_utime + ru1.ru_stime) - (ru0.ru_utime + ru0.ru_stime)
    wall = max(1e-9, time.time() - t_origin)
    late: list[float] = []
    cpu_per_tick: list[float] = []
    overruns = drops = 0
    for f in find_logs(swarm.log_dir):
        recs = list(read_records(f))
        late.extend(r["late"] for r in recs if r["type"] == "tick")
        foot = recs[-1]
        cpu_per_tick.append(foot["cpu_s"] / max(1, foot["ticks"]))
        overruns += foot["overruns"]
        drops += foot["body"].get("link_drops", 0)
    lat = np.asarray(late)
    return {
        "ticks": len(lat),
        "p50_ms": float(np.percentile(lat, 50) * 1e3),
        "p99_ms": float(np.percentile(lat, 99) * 1e3),
        "overruns": overruns,
        "link_drops": drops,
        "cpu_ms_per_tick": statistics.median(cpu_per_tick) * 1e3,
        "host_cpu_pct": 100.0 * host_cpu / wall,
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="+", default=[11, 25, 50])
    ap.add_argument("--seconds", type=float, default=15.0)
    ap.add_argument("--skip-capacity", action="store_true")
    args = ap.parse_args()
    print(machine.describe())
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        emu = start_emulator(tmp / "ebot")
        try:
            port = str(tmp / "ebot")
            t = per_tick(port, args.seconds)
            print(
                f"per tick at 10 Hz (pose + command): ebot median {t['ebot_median_us']:.0f} us, "
                f"p99 {t['ebot_p99_us']:.0f} us; sim median {t['sim_median_us']:.0f} us "
                f"(ebot/sim {t['ebot_median_us'] / t['sim_median_us']:.0f}x)"
            )
            print(
                f"CPU of pose + command (main thread, median): ebot {t['ebot_thread_cpu_us']:.0f}"
                f" us, sim {t['sim_thread_cpu_us']:.0f} us"
            )
            print(
                f"process CPU per tick incl. the stream reader: ebot "
                f"{t['ebot_cpu_us_per_tick']:.0f} us, sim {t['sim_cpu_us_per_tick']:.0f} us "
                "(goal: the whole loop < 1000 us)"
            )
            print(
                f"  ebot with localiser engine filterpy: {t['ebotf_cpu_us_per_tick']:.0f} us "
                f"(filterpy / structured, the default = "
                f"{t['ebotf_cpu_us_per_tick'] / t['ebot_cpu_us_per_tick']:.2f})"
            )
            frac, lines = reader_cpu(port, args.seconds)
            print(
                f"stream reader at 20 Hz: {frac * 100:.2f} % of a core "
                f"({frac * args.seconds / max(1, lines) * 1e6:.0f} us per line, {lines} lines)"
            )
            st = startup(tmp, port)
            for name, times in st.items():
                runs = ", ".join(f"{s:.2f}" for s in times)
                print(f"start-up to first tick, {name}: median {statistics.median(times):.2f} s "
                      f"({runs})")  # fmt: skip
        finally:
            emu.terminate()
            emu.wait()
        base = import_cost("marabunta.body.sim")
        kal = import_cost("marabunta.localisation.kalman")
        fast = import_cost("marabunta.localisation.structured")
        print(f"import cost: marabunta.body.sim {base:.2f} s, the Kalman localiser (filterpy, "
              f"scipy) {kal:.2f} s: +{kal - base:.2f} s; the structured engine {fast:.2f} s: "
              f"+{fast - base:.2f} s")  # fmt: skip
        if args.skip_capacity:
            return
        print(f"capacity at 10 Hz, real time, {args.seconds:g} s per run (same machine, same run):")
        print("body  robots  ticks  p50 ms  p99 ms  overruns  drops  cpu ms/tick  firmware CPU")
        best = {"sim": 0, "ebot": 0}
        for n in args.sizes:
            for body in ("sim", "ebot"):
                r = swarm_run(tmp, n, args.seconds, body)
                ok = r["p99_ms"] < 10.0
                best[body] = n if ok else best[body]
                fw = f"{r['host_cpu_pct']:.1f} %" if body == "ebot" else "-"
                print(
                    f"{body:<5} {n:>6} {r['ticks']:>6} {r['p50_ms']:>7.2f} {r['p99_ms']:>7.2f} "
                    f"{r['overruns']:>9} {r['link_drops']:>6} {r['cpu_ms_per_tick']:>12.3f} "
                    f"{fw:>13}  {'ok' if ok else 'p99 >= 10 ms'}"
                )
        print(
            f"largest swarm at 10 Hz with p99 lateness < 10 ms: sim {best['sim']}, "
            f"ebot {best['ebot']} robots (of the sizes tried)"
        )


if __name__ == "__main__":
    main()

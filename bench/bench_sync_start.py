#!/usr/bin/env python3
"""Synchronous start: how closely N ``marabunta serve`` robots share the origin T of a run.

Starts N robot services on loopback UDP, broadcasts one START ("run at T = now + 2 s"),
lets them run a few seconds, stops them, and prints from their logs:

* the origin error: max |(t_mono − t) − T| over every tick, T taken to each robot's
  monotonic clock through its header's (t_mono, t_wall) pair: the run's origin as each
  robot holds it, against the commanded T;
* the first tick of each robot after T, against its own phase slot (id · golden · ΔT);
* the cost of the watchdog/status heartbeat per tick (the notifier, against a socket).

    python3 bench/bench_sync_start.py [--robots 5]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

import yaml

from marabunta.comms import keys, labkey
from marabunta.comms.codec import Command, CommandOp
from marabunta.lab.fleet.command import broadcast
from marabunta.logs.jsonl import read_records
from marabunta.runtime.notify import Notifier
from marabunta.runtime.robot import GOLDEN


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--robots", type=int, default=5)
    p.add_argument("--seconds", type=float, default=4.0)
    args = p.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench-sync-"))
    key = keys.generate_key(tmp / "swarm.key")
    lab = labkey.generate_lab_key(tmp / "lab.key")
    port = 20000 + os.getpid() % 30000
    settings = {"port": port, "group": "239.255.94.9"}
    procs = []
    for rid in range(args.robots):
        cfg = {
            "robot": {"id": rid, "role": "leader" if rid == 0 else "follower"},
            "swarm": {
                "size": args.robots,
                "key_file": "swarm.key",
                "lab_public_key": lab.public_text,
            },
            "leader": {"frequency": 0.05},
            "network": {"kind": "all"},
            "comms": {"backend": "udp", "settings": settings},
            "log": {"dir": f"logs-{rid}"},
        }
        (tmp / f"r{rid}.yaml").write_text(yaml.safe_dump(cfg))
        procs.append(
            subprocess.Popen(
                [sys.executable, "-m", "marabunta", "serve", "--config", str(tmp / f"r{rid}.yaml")],
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )
        )
    try:
        for rid in range(args.robots):
            status = tmp / f"logs-{rid}" / "status.json"
            while not status.exists() or json.loads(status.read_text())["state"] != "idle":
                time.sleep(0.05)
        t_at = time.time() + 2.0
        broadcast([Command(CommandOp.START, "bench", int(t_at * 1e9), args.seconds)], key=key,
                  signer=lab, backend="udp", settings=settings)  # fmt: skip
        for rid in range(args.robots):
            manifest = tmp / f"logs-{rid}" / "bench" / f"robot-{rid}.manifest.json"
            while not manifest.exists():
                time.sleep(0.05)
    finally:
        for pr in procs:
            pr.send_signal(signal.SIGTERM)
        for pr in procs:
            pr.wait(30)
    worst = worst_lag = 0.0
    print(f"{args.robots} robots, T = {t_at:.3f}")
    for rid in range(args.robots):
        recs = list(read_records(tmp / f"logs-{rid}" / "bench" / f"robot-{rid}.jsonl"))
        head = recs[0]
        ticks = [r for r in recs if r["type"] == "tick"]
        # T on this robot's monotonic clock, from the header's (t_mono, t_wall) pair
        t_at_mono = head["t_mono"] + (t_at - head["t_wall"])
        err = max(abs(r["t_mono"] - r["t"] - t_at_mono) for r in ticks)
        lag = max(r["t_wall"] - r["t"] - t_at for r in ticks)  # tick start -> its wall stamp
        worst, worst_lag = max(worst, err), max(worst_lag, lag)
        slot = (rid * GOLDEN) % 1.0 * 0.1
        first = ticks[0]["t_wall"] - t_at
        print(
            f"  robot {rid}: origin error {err * 1e6:.1f} µs, first tick at T + "
            f"{first * 1e3:.1f} ms (slot {slot * 1e3:.1f} ms), {len(ticks)} ticks"
        )
    print(f"origin error, worst robot: {worst * 1e6:.1f} µs (T on each robot's control clock)")
    print(f"tick start to its wall stamp, worst: {worst_lag * 1e3:.2f} ms")
    # heartbeat cost per tick: watchdog() (rate-limited) + status_due() on a live socket
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    name = f"@bench-{uuid.uuid4().hex}"
    sock.bind(b"\0" + name[1:].encode())
    n = Notifier(name, watchdog_usec=10_000_000)
    t0 = time.perf_counter()
    for _ in range(100_000):
        n.watchdog()
        n.status_due()
    per = (time.perf_counter() - t0) / 100_000
    print(f"heartbeat per tick: {per * 1e6:.2f} µs (watchdog + status check, rate-limited)")
    sock.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

#!/usr/bin/env python3
"""Flood benchmark: a follower's receive path under a datagram flood. Prints figures only.

A 3-robot swarm (leader 0, followers 1 and 2, each listening to both others) runs as
three real ``marabunta run`` processes over loopback UDP in unicast mode, in real time
(speedup 1, ΔT = 0.1 s).  After a warm-up, a separate flooder process sends datagrams
to follower 1's port on 127.0.0.1 only, at a fixed rate for a bounded time:

``badtag``
    40-byte frames with a valid-looking header (current version, STATE type, the id
    of one of robot 1's neighbours, a timestamp 0.3 s ahead of now so that it passes
    every window and ordering check) and a random tag: each one costs a MAC.
``random``
    40-byte datagrams of seeded random bytes.

From robot 1's log, over the ticks inside the flood: ticks that missed a neighbour,
``neighbour_lost`` events, overruns, tick lateness p50/p99/max, the share of the
neighbours' real frames that reached the robot (10 per neighbour per second are
sent), the kernel's drops on the socket (if the footer has them) and robot 1's CPU.

    python3 bench/bench_flood.py                              # the README cases
    python3 bench/bench_flood.py --case badtag:20000 --seconds 20
    python3 bench/bench_flood.py --nice -5                    # robots at the systemd unit's Nice
    python3 bench/bench_flood.py --micro                      # µs per datagram read, per check

``--micro`` times, on one loopback socket, the ways to read a datagram (``recv_into``;
``recvmsg_into`` with the kernel timestamp as ancillary data; ``recv_into`` then the
``SIOCGSTAMPNS`` ioctl) and the decoder on junk and on forgeries: the figures behind
the design of the receive path (docs/wire-format.md).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import random
import socket
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

from marabunta.comms import keys
from marabunta.logs.jsonl import read_records

HERE = Path(__file__).resolve()
DEFAULT_CASES = ("none:0", "badtag:20000", "random:100000")


def free_ports(n: int) -> list[int]:
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(n)]
    for s in socks:
        s.bind(("127.0.0.1", 0))
    ports = [int(s.getsockname()[1]) for s in socks]
    for s in socks:
        s.close()
    return ports


def _log_settings() -> dict:
    """One rx record per frame (the share of real frames received is counted from them),
    on code that can summarise them (log.rx_records) and on code that cannot (before)."""
    from marabunta import config

    settings = {"dir": "logs", "rx": "all"}
    if "rx_records" in {f.name for f in dataclasses.fields(config.LogSection)}:
        settings["rx_records"] = "frames"
    return settings


LOG_SETTINGS = _log_settings()


def robot_config(rid: int, ports: list[int], extra_udp: dict) -> dict:
    peers = [f"127.0.0.1:{p}" for p in ports]
    return {
        "robot": {"id": rid, "role": "leader" if rid == 0 else "follower"},
        "swarm": {"size": 3, "key_file": "swarm.key"},
        "leader": {"frequency": 0.05, "initial_heading": 0.0},
        "control": {"period": 0.1, "cruise_speed": 0.05},
        "network": {"kind": "all", "ttl": 1.5},
        "comms": {
            "backend": "udp",
            "settings": {"mode": "unicast", "port": ports[rid], "peers": peers, **extra_udp},
        },
        "body": {"backend": "sim", "settings": {"seed": rid}},
        "log": LOG_SETTINGS,
    }


# -- the flooder (a separate process) ---------------------------------------------------


def flooder(port: int, kind: str, rate: float, seconds: float, start_at: float) -> None:
    """Send ``rate`` datagrams/s to 127.0.0.1:port from ``start_at`` for ``seconds``."""
    rng = random.Random(1234)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.connect(("127.0.0.1", port))  # loopback only
    send = sock.send
    pool_size = 4096
    if kind == "random":
        pool = [rng.randbytes(40) for _ in range(pool_size)]
    else:
        from marabunta.comms import codec

        body = struct.Struct("<BBHIIqfff")
        fields = [
            (rng.choice((0, 2)), rng.getrandbits(32), rng.getrandbits(31), rng.random() - 0.5)
            for _ in range(pool_size)
        ]
        tags = [rng.randbytes(8) for _ in range(pool_size)]

        def build() -> list[bytes]:
            t = time.time_ns() + 300_000_000
            return [
                body.pack(codec.VERSION, 1, s, e, q, t + i, h, 1.0, 2.0) + tags[i]
                for i, (s, e, q, h) in enumerate(fields)
            ]

    while time.time() < start_at:
        time.sleep(min(0.01, max(0.0, start_at - time.time())))
    if kind != "random":
        pool = build()  # timestamps from now on
    t0 = time.monotonic()
    end = t0 + seconds
    sent = errors = 0
    rebuilt = t0
    mask = pool_size - 1
    while True:
        now = time.monotonic()
        if now >= end:
            break
        if kind == "badtag" and now - rebuilt > 0.1:  # keep timestamps current
            pool = build()
            rebuilt = now
        due = int((now - t0) * rate)
        if sent >= due:
            time.sleep(0.0005)
            continue
        for _ in range(min(due - sent, 256)):
            try:
                send(pool[sent & mask])
            except OSError:
                errors += 1
            sent += 1
    elapsed = time.monotonic() - t0
    report = {"sent": sent, "errors": errors, "seconds": elapsed}
    report.update(t_start=start_at, t_end=start_at + elapsed)
    print(json.dumps(report), flush=True)


# -- one case ------------------------------------------------------------------------------


def micro(n: int = 5000) -> None:
    """µs per datagram of each way to read, and of the decoder's rejections (best of 5)."""
    import fcntl

    from marabunta.comms.codec import VERSION, Decoder

    rng = random.Random(5)
    junk = [rng.randbytes(40) for _ in range(1024)]
    t = time.time_ns()
    head = struct.Struct("<BBHIIqfff")
    forged = [
        head.pack(VERSION, 1, 0, 5, i, t + 100_000_000 + i, 0.0, 1.0, 2.0) + rng.randbytes(8)
        for i in range(1024)
    ]

    def sock_pair(*opts: int) -> tuple[socket.socket, socket.socket]:
        rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        rx.bind(("127.0.0.1", 0))
        rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        for opt in opts:
            rx.setsockopt(socket.SOL_SOCKET, opt, 1)
        rx.setblocking(False)
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        tx.connect(rx.getsockname())
        return rx, tx

    def per_datagram(rx: socket.socket, tx: socket.socket, read, pool: list[bytes]) -> float:
        best = float("inf")
        for _ in range(5):
            for i in range(n):
                tx.send(pool[i & 1023])
            time.sleep(0.02)
            count, t0 = 0, time.perf_counter()
            while True:
                try:
                    read()
                except BlockingIOError:
                    break
                count += 1
            best = min(best, (time.perf_counter() - t0) / max(count, 1) * 1e6)
        return best

    buf = bytearray(65535)
    anc = socket.CMSG_SPACE(16)
    rows = []
    rx, tx = sock_pair()
    rows.append(("recv_into", per_datagram(rx, tx, lambda: rx.recv_into(buf), junk)))
    rx2, tx2 = sock_pair(35)  # SO_TIMESTAMPNS
    rows.append(
        (
            "recvmsg_into + SCM_TIMESTAMPNS",
            per_datagram(rx2, tx2, lambda: rx2.recvmsg_into([buf], anc), junk),
        )
    )
    rx3, tx3 = sock_pair()
    with contextlib.suppress(OSError):
        fcntl.ioctl(rx3.fileno(), 0x8907, bytes(16))  # turns stamping on
    stamp = bytearray(16)

    def read_and_stamp() -> None:
        rx3.recv_into(buf)
        fcntl.ioctl(rx3.fileno(), 0x8907, stamp, True)

    rows.append(("recv_into + SIOCGSTAMPNS", per_datagram(rx3, tx3, read_and_stamp, junk)))
    dec = Decoder(bytes(32), known_ids=range(3), own_id=1)
    for label, data in (("random 40 B", junk[0]), ("forged tag", forged[0])):
        best = float("inf")
        for _ in range(5):
            t0 = time.perf_counter()
            for _ in range(n):
                dec.decode(data)
            best = min(best, (time.perf_counter() - t0) / n * 1e6)
        rows.append((f"Decoder.decode, {label}", best))
    print(f"µs per datagram (best of 5 x {n}); load average {os.getloadavg()[0]:.1f}")
    for label, us in rows:
        print(f"  {label:34s} {us:6.2f}")


def run_case(
    tmp: Path,
    kind: str,
    rate: float,
    seconds: float,
    warmup: float,
    extra_udp: dict,
    nice: int = 0,
) -> dict:
    case = tmp / f"{kind}-{int(rate)}"
    case.mkdir()
    keys.generate_key(case / "swarm.key")
    ports = free_ports(3)
    total = warmup + seconds + 3.0
    start_at = time.time() + 2.0  # every process imported and bound by then
    procs = []
    for rid in range(3):
        path = case / f"robot-{rid}.yaml"
        path.write_text(yaml.safe_dump(robot_config(rid, ports, extra_udp)))
        cmd = [
            sys.executable, "-m", "marabunta", "run", "--config", str(path), "--run-id", "flood",
            "--duration", str(total), "--start-at", repr(start_at),
        ]  # fmt: skip
        procs.append(
            subprocess.Popen(
                cmd,
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                preexec_fn=(lambda: os.nice(nice)) if nice else None,
            )
        )
    flood = None
    if rate > 0:
        cmd = [
            sys.executable, str(HERE), "--flooder", str(ports[1]), kind, str(rate),
            str(seconds), repr(start_at + warmup),
        ]  # fmt: skip
        flood = subprocess.Popen(cmd, stdout=subprocess.PIPE)
    outs = [p.communicate(timeout=total + 60) for p in procs]
    for p, (_out, err) in zip(procs, outs, strict=True):
        if p.returncode != 0:
            raise SystemExit(f"robot failed: {err.decode()[-800:]}")
    if flood is not None:
        fl = json.loads(flood.communicate(timeout=30)[0])
    else:
        fl = {"sent": 0, "errors": 0, "seconds": seconds, "t_start": start_at + warmup}
        fl["t_end"] = fl["t_start"] + seconds
    recs = list(read_records(case / "logs" / "flood" / "robot-1.jsonl"))
    footer = recs[-1]
    assert footer["type"] == "footer"
    lo, hi = fl["t_start"], fl["t_end"]
    ticks = [r for r in recs if r["type"] == "tick" and lo <= r["t_wall"] <= hi]
    # a neighbour that was never heard before the flood (a slow start) is not a loss
    full = [r["t_wall"] for r in recs if r["type"] == "tick" and set(r["nbrs"]) == {0, 2}]
    late_start = not full or full[0] > lo
    missed = sum(1 for r in ticks if set(r["nbrs"]) != {0, 2} and full and r["t_wall"] > full[0])
    lost = [r for r in recs if r.get("event") == "neighbour_lost" and lo <= r["t_wall"] <= hi + 1.5]
    rx = [r for r in recs if r["type"] == "rx" and r["from"] in (0, 2) and lo <= r["t_sent"] <= hi]
    expected_rx = 2 * 10 * (hi - lo)  # 2 neighbours at 10 Hz
    late = np.asarray([r["late"] for r in ticks]) if ticks else np.zeros(1)
    bus = footer.get("bus", {})
    return {
        "kind": kind,
        "rate": rate,
        "achieved": fl["sent"] / max(fl["seconds"], 1e-9),
        "sent": fl["sent"],
        "ticks": len(ticks),
        "ticks_missing_nbr": missed,
        "late_start": late_start,
        "lost_events": len(lost),
        "overruns": footer["overruns"],
        "late_p50_ms": float(np.percentile(late, 50)) * 1e3,
        "late_p99_ms": float(np.percentile(late, 99)) * 1e3,
        "late_max_ms": float(late.max()) * 1e3,
        "real_rx_share": len(rx) / expected_rx if expected_rx else float("nan"),
        "kernel_drops": bus.get("kernel_drops"),
        "cpu_share": footer["cpu_s"] / total,
        "decoder": footer["decoder"],
        "rx": footer.get("rx", {}),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--case", action="append", metavar="KIND:RATE", help="e.g. random:100000")
    parser.add_argument("--seconds", type=float, default=10.0, help="flood duration")
    parser.add_argument("--warmup", type=float, default=3.0)
    parser.add_argument("--rcvbuf", type=int, default=None, help="comms.settings.rcvbuf")
    parser.add_argument("--nice", type=int, default=0, help="robots' niceness (systemd: -5)")
    parser.add_argument("--micro", action="store_true", help="µs per datagram read and check")
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--flooder", nargs=5, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.flooder:
        port, kind, rate, secs, start = args.flooder
        flooder(int(port), kind, float(rate), float(secs), float(start))
        return
    if args.micro:
        micro()
        return
    extra = {} if args.rcvbuf is None else {"rcvbuf": args.rcvbuf}
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench-flood-") as tmp:
        for case in args.case or DEFAULT_CASES:
            kind, rate = case.split(":")
            rows.append(run_case(Path(tmp), kind, float(rate), args.seconds, args.warmup, extra))
    if args.json:
        print(json.dumps(rows, indent=1))
        return
    print(f"flood {args.seconds:g} s at robot 1 (3 robots, ΔT 0.1 s, unicast loopback, "
          f"nice {args.nice}); load average {os.getloadavg()[0]:.1f}")  # fmt: skip
    head = (
        f"{'kind':>7} {'rate/s':>8} {'sent/s':>8} {'ticks':>5} {'miss':>5} {'lost':>4} "
        f"{'overrun':>7} {'p50ms':>6} {'p99ms':>6} {'maxms':>7} {'real rx':>7} {'kdrops':>7} "
        f"{'cpu':>5}"
    )
    print(head)
    for r in rows:
        kd = "n/a" if r["kernel_drops"] is None else str(r["kernel_drops"])
        if r["late_start"]:
            print(f"  (a neighbour of robot 1 was first heard after the flood began: {r['kind']})")
        print(
            f"{r['kind']:>7} {r['rate']:>8.0f} {r['achieved']:>8.0f} {r['ticks']:>5} "
            f"{r['ticks_missing_nbr']:>5} {r['lost_events']:>4} {r['overruns']:>7} "
            f"{r['late_p50_ms']:>6.2f} {r['late_p99_ms']:>6.2f} {r['late_max_ms']:>7.2f} "
            f"{r['real_rx_share'] * 100:>6.1f}% {kd:>7} {r['cpu_share'] * 100:>4.0f}%"
        )
    for r in rows:
        rejected = {k: v for k, v in r["decoder"].items() if v and k != "accepted"}
        print(f"  {r['kind']}:{r['rate']:.0f} decoder rejections: {rejected}; rx: {r['rx']}")


if __name__ == "__main__":
    main()

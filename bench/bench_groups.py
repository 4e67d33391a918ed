#!/usr/bin/env python3
"""Kernel cost of multicast delivery on loopback: three ways for N ring robots (k = 2).

* ``shared``: one group, every robot's socket receives every frame (today's mock swarm);
* ``any``: one socket per robot bound to ``INADDR_ANY:port`` with ``IP_MULTICAST_ALL``
  off, joined to its two neighbours' per-sender groups;
* ``bound``: per-sender groups, one socket per neighbour bound to ``(group_j, port)``
  (what ``groups: per_sender`` does).

One process sends a 40-byte datagram to each robot's group in turn and drains every
socket after each round; it prints the CPU time of each ``sendto`` (on loopback the
kernel delivers the copies inside that call, so this is the delivery's cost) and
how many copies the kernel delivered per frame.

    python3 bench/bench_groups.py [--robots 500] [--frames 20000]
"""

from __future__ import annotations

import argparse
import random
import socket
import struct
import time

IP_MULTICAST_ALL = 49  # Linux <linux/in.h>; not exported by Python 3.11's socket module


def group(base: int, i: int) -> str:
    return socket.inet_ntoa(struct.pack("!I", base + i))


def receivers(mode: str, n: int, base: int, port: int) -> list[socket.socket]:
    lo = socket.inet_aton("127.0.0.1")
    out = []

    def sock() -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
        s.setblocking(False)
        out.append(s)
        return s

    for r in range(n):
        nbrs = [(r - 1) % n, (r + 1) % n]
        if mode == "shared":
            s = sock()
            s.bind((group(base, 0), port))
            s.setsockopt(
                socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, socket.inet_aton(group(base, 0)) + lo
            )
        elif mode == "any":
            s = sock()
            s.setsockopt(socket.IPPROTO_IP, IP_MULTICAST_ALL, 0)
            s.bind(("0.0.0.0", port))
            for j in nbrs:
                mreq = socket.inet_aton(group(base, j)) + lo
                s.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, mreq)
        else:
            for j in nbrs:
                s = sock()
                s.bind((group(base, j), port))
                mreq = socket.inet_aton(group(base, j)) + lo
                s.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, mreq)
    return out


def run(mode: str, n: int, frames: int) -> tuple[float, float, float]:
    base = (239 << 24) | (random.randrange(1, 255) << 16)
    port = random.randrange(20000, 60000)
    socks = receivers(mode, n, base, port)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton("127.0.0.1"))
    tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
    dests = [(group(base, 0 if mode == "shared" else i), port) for i in range(n)]
    data = b"x" * 40
    got = 0
    send_cpu = 0.0
    clock = time.thread_time  # this thread's CPU, exact (the scheduler's runtime)
    for m in range(frames):
        t0 = clock()
        tx.sendto(data, dests[m % n])
        send_cpu += clock() - t0
        if m % n == n - 1 or m % 200 == 199:
            for s in socks:
                try:
                    while True:
                        s.recv(64)
                        got += 1
                except BlockingIOError:
                    pass
    for s in [*socks, tx]:
        s.close()
    return send_cpu / frames * 1e6, got / frames


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--robots", type=int, default=500)
    ap.add_argument("--frames", type=int, default=20000)
    args = ap.parse_args()
    print(f"{args.robots} robots on a ring (k = 2), {args.frames} frames sent on loopback")
    print("mode     CPU µs per sendto (delivery included)  copies delivered per frame")
    for mode in ("bound", "any", "shared"):
        n = args.robots if mode != "shared" else min(args.robots, 100)
        cpu_us, copies = run(mode, n, args.frames if mode != "shared" else 2000)
        note = "" if n == args.robots else f"  (only {n} robots: every one gets every frame)"
        print(f"{mode:<8} {cpu_us:>37.1f}  {copies:>10.1f}{note}")


if __name__ == "__main__":
    main()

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

``--lan`` (root) measures across hosts instead: frames sent from one network namespace to
another over a veth pair, at rising rates, delivered to 1 and to 10 sockets (robots of
one shared group, each hearing every frame) that read and authenticate every frame as a
robot does; then, from the loss-free rates and ``--per-host`` (the robots one machine
ticks), the hosts a 2,000- and a 10,000-robot swarm need on a ring and all-to-all.

    sudo python3 bench/bench_capacity.py --lan [--per-host 500]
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

from marabunta import config, defaults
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


# --- across hosts (--lan): the frame rate a LAN carries, and the hosts a swarm needs ---

#: a receiving host: ``sockets`` sockets joined to one group (robots of a shared group, each
#: hearing every frame), every datagram read and authenticated as a robot does (codec.parse)
LAN_RECEIVER = """
import json, socket, sys, time
from marabunta.comms import codec
group, port, iface = sys.argv[1], int(sys.argv[2]), sys.argv[3]
n, seconds = int(sys.argv[4]), float(sys.argv[5])
key = bytes(range(32))
socks = []
for _ in range(n):
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    s.bind((group, port))
    mreq = socket.inet_aton(group) + socket.inet_aton(iface)
    s.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, mreq)
    s.setblocking(False)
    socks.append(s)
import selectors
sel = selectors.DefaultSelector()
for s in socks:
    sel.register(s, selectors.EVENT_READ)
print("ready", flush=True)
got = bad = 0
c0 = time.process_time()
end = time.monotonic() + seconds
while time.monotonic() < end:
    for k, _ in sel.select(0.05):
        while True:
            try:
                data = k.fileobj.recv(64)
            except BlockingIOError:
                break
            try:
                codec.parse(data, key)
                got += 1
            except Exception:
                bad += 1
print(json.dumps({"received": got, "bad": bad, "cpu_s": time.process_time() - c0}), flush=True)
"""

#: a sending host: ``rate`` frames/s for ``seconds``, paced every millisecond
LAN_SENDER = """
import json, socket, sys, time
from marabunta.comms import codec
group, port, iface = sys.argv[1], int(sys.argv[2]), sys.argv[3]
rate, seconds = float(sys.argv[4]), float(sys.argv[5])
key = bytes(range(32))
frame = codec.encode(codec.StateMessage(1, 1, 1, time.time_ns(), 1.0, 1.0, 2.0), key)
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(iface))
s.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 1)
s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
sent = 0
t0 = time.monotonic()
while True:
    now = time.monotonic() - t0
    if now >= seconds:
        break
    due = int(min(now + 0.001, seconds) * rate)
    while sent < due:
        try:
            s.sendto(frame, (group, port))
            sent += 1
        except BlockingIOError:
            break
    time.sleep(max(0.0, (sent / rate) - (time.monotonic() - t0)))
print(json.dumps({"sent": sent, "seconds": time.monotonic() - t0}), flush=True)
"""


def _sh(*cmd: str) -> None:
    import subprocess

    subprocess.run(cmd, check=True, capture_output=True, timeout=30)


def lan_link(tag: str) -> tuple[str, str, str, str]:
    """Two namespace hosts on a veth pair: (sender ns, its address, receiver ns, its address)."""
    a, b = f"mbench-a{tag}", f"mbench-b{tag}"
    _sh("ip", "netns", "add", a)
    _sh("ip", "netns", "add", b)
    _sh("ip", "link", "add", f"mba{tag}", "type", "veth", "peer", "name", f"mbb{tag}")
    for ns, dev, addr in ((a, f"mba{tag}", "192.0.2.1"), (b, f"mbb{tag}", "192.0.2.2")):
        _sh("ip", "link", "set", dev, "netns", ns)
        _sh("ip", "-n", ns, "addr", "add", f"{addr}/24", "dev", dev)
        _sh("ip", "-n", ns, "link", "set", dev, "up", "multicast", "on")
        _sh("ip", "-n", ns, "link", "set", "lo", "up")
    return a, "192.0.2.1", b, "192.0.2.2"


def lan_rate(link: tuple[str, str, str, str], rate: float, sockets: int, seconds: float) -> dict:
    """Frames sent from one namespace at ``rate``, delivered to ``sockets`` sockets of the other."""
    import json
    import subprocess

    a, addr_a, b, addr_b = link
    group, port = "239.255.77.1", 47999
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parent.parent)}
    recv = subprocess.Popen(
        ["ip", "netns", "exec", b, sys.executable, "-c", LAN_RECEIVER, group, str(port), addr_b,
         str(sockets), str(seconds + 1.0)],
        stdout=subprocess.PIPE, text=True, env=env,
    )  # fmt: skip
    assert recv.stdout is not None
    assert recv.stdout.readline().strip() == "ready"
    send = subprocess.run(
        ["ip", "netns", "exec", a, sys.executable, "-c", LAN_SENDER, group, str(port), addr_a,
         repr(rate), repr(seconds)],
        capture_output=True, text=True, env=env, timeout=seconds + 60, check=True,
    )  # fmt: skip
    sent = json.loads(send.stdout)
    got = json.loads(recv.stdout.readline())
    recv.wait(30)
    per_socket = got["received"] / sockets
    return {
        "asked": rate,
        "sockets": sockets,
        "sent_per_s": sent["sent"] / sent["seconds"],
        "delivered_per_s": got["received"] / sent["seconds"],
        "delivered_share": per_socket / max(1, sent["sent"]),
        "cpu_us_per_frame": got["cpu_s"] / max(1, got["received"]) * 1e6,
        "bad": got["bad"],
    }


def hosts_needed(robots: int, heard_per_robot_s: float, per_host: int, deliveries: float) -> int:
    """Hosts a swarm needs: each holds at most ``per_host`` robots (their ticks) and at most
    ``deliveries`` frames/s delivered to its robots (each robot hears ``heard_per_robot_s``)."""
    import math

    fit = min(per_host, int(deliveries // max(heard_per_robot_s, 1e-9)))
    return math.ceil(robots / fit) if fit >= 1 else 0


def lan_main(args: argparse.Namespace) -> None:
    """--lan: the frame rate a veth LAN between two namespace hosts carries, and from it and the
    robots per host the hosts a 2,000- and a 10,000-robot swarm need."""
    import math

    print(f"{machine.describe()}; LAN: two network namespaces on a veth pair, 40-byte frames")
    link = None
    tag = str(os.getpid() % 10000)
    rows = []
    try:
        link = lan_link(tag)
        print("sockets  asked/s   sent/s  delivered/s (all sockets)  per socket  CPU µs/frame")
        for sockets in args.lan_sockets:
            for rate in args.lan_rates:
                r = lan_rate(link, rate, sockets, args.lan_seconds)
                rows.append(r)
                print(
                    f"{sockets:>7} {rate:>8.0f} {r['sent_per_s']:>8.0f} "
                    f"{r['delivered_per_s']:>12.0f}  {r['delivered_share']:>21.2%}  "
                    f"{r['cpu_us_per_frame']:>10.1f}",
                    flush=True,
                )
    finally:
        if link is not None:
            for ns in (link[0], link[2]):
                os.system(f"ip netns del {ns} 2>/dev/null")
    # carried: the highest rate that reached every socket (>= 99.9 %); a host's robots are
    # many sockets, so its delivery rate is the one measured with the most sockets
    full = [r for r in rows if r["delivered_share"] >= 0.999]
    wire = max((r["sent_per_s"] for r in full if r["sockets"] == 1), default=0.0)
    most = max(args.lan_sockets)
    deliveries = max((r["delivered_per_s"] for r in full if r["sockets"] == most), default=0.0)
    cpu_us = min((r["cpu_us_per_frame"] for r in full), default=math.nan)
    cores = os.cpu_count() or 1
    host_deliveries = deliveries * cores  # one receiving process per core, as the workers
    print(
        f"\nthe link carried at least {wire:.0f} frames/s to one socket without loss (the "
        f"highest loss-free rate tried); one receiving process with {most} sockets took "
        f"{deliveries:.0f} deliveries/s without loss ({cpu_us:.1f} µs of CPU per frame read "
        f"and authenticated), so about {host_deliveries:.0f}/s for a {cores}-core host "
        "(one receiving process per core, as the workers)"
    )
    per_host = args.per_host
    f = 1.0 / defaults.PERIOD
    print(
        f"robots per host (ticks): {per_host} (bench_capacity's real-time capacity of one "
        f"machine; --per-host)\n"
    )
    print("swarm   network                   robots/host  frames into a host/s  hosts  limit")
    for n in (2000, 10000):
        for name, k in (("ring k = 10 (per-sender)", 10), ("all-to-all", n - 1)):
            heard = k * f  # frames each robot hears per second
            hosts = hosts_needed(n, heard, per_host, host_deliveries)
            if not hosts:
                print(f"{n:>6}  {name:<25} none: one robot hears more than a host takes")
                continue
            fit = math.ceil(n / hosts)
            # a switch with IGMP snooping forwards a host only the groups its robots joined:
            # on a ring its own robots' and k/2 either side; all-to-all, every frame
            into = (fit + k) * f if k < n - 1 else n * f
            limit = "ticks (CPU)" if fit >= per_host else "frames received (CPU per frame)"
            if into > wire:
                limit += f"; over the {wire:.0f}/s the link carried"
            print(f"{n:>6}  {name:<25} {fit:>11}  {into:>20.0f}  {hosts:>5}  {limit}")
    print(
        "(without IGMP snooping, or on Wi-Fi, every host receives every frame: "
        f"{2000 * f:.0f}/s and {10000 * f:.0f}/s; the link's limit above is then the swarm's)"
    )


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
        "--lan",
        action="store_true",
        help="instead: the frame rate a veth LAN between namespaces carries, and the hosts "
        "a 2,000- and a 10,000-robot swarm need (root)",
    )
    ap.add_argument("--lan-rates", type=float, nargs="+", default=[5e3, 2e4, 5e4, 1e5, 2e5])
    ap.add_argument("--lan-sockets", type=int, nargs="+", default=[1, 10])
    ap.add_argument("--lan-seconds", type=float, default=3.0)
    ap.add_argument("--per-host", type=int, default=500, help="--lan: robots one host ticks")
    ap.add_argument(
        "--virtual",
        type=int,
        nargs="*",
        default=[],
        metavar="N",
        help="also measure CPU per robot-tick of N/2 robots of an N ring on a virtual clock",
    )
    args = ap.parse_args()
    if args.lan:
        lan_main(args)
        return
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

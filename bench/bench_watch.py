"""``marabunta watch`` at scale: frames a second its listener takes in, against the decoder alone.

Run: ``python bench/bench_watch.py [--robots 2000] [--ticks 20] [--seconds 5]``.

Why: the page must keep up with 2,000 robots at 10 Hz (20,000 frames/s).  The
listener's per-frame cost is the swarm's own :class:`~marabunta.comms.codec.Decoder`
(the MAC and the freshness checks) plus storing the frame; this prints both, their
ratio (the share of the listener's throughput the storing costs), the cost of one
snapshot of that many robots (built ``--rate`` times a second on the page's thread),
and then a real loopback run: a sender process puts 20,000 frames/s on a UDP multicast
group while the watcher listens and serves its page, and the frames accepted, lost
and dropped by the kernel are counted.  The machine line and its speed index come first.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import socket
import time

import machine

from marabunta.comms import StateSender, open_bus
from marabunta.comms.codec import Decoder
from marabunta.lab.watch.cli import Source, Watch
from marabunta.lab.watch.listener import BATCH, Listener
from marabunta.lab.watch.state import SwarmState
from marabunta.runtime.clock import ManualClock

KEY = bytes(range(32))
T0 = 1_700_000_000.0


def frames_of(robots: int, ticks: int) -> list[list[bytes]]:
    """Per tick (0.1 s apart), one frame of every robot, stamped at that tick."""
    senders = [StateSender(KEY, rid, epoch=rid + 1) for rid in range(robots)]
    out = []
    for k in range(ticks):
        t_ns = round((T0 + 0.1 * k) * 1e9)
        out.append([s.next(0.01 * k, 1.0, 2.0, t_ns + s.sender) for s in senders])
    return out


def decoder_alone(ticks: list[list[bytes]], robots: int) -> float:
    """Seconds of the decoder alone over ``ticks[1:]`` (a new one, its clock at each tick)."""
    decoder = Decoder(KEY, range(robots))
    decode = decoder.decode
    start = 0.0
    for k, tick in enumerate(ticks):
        if k == 1:  # the first tick warms up, as in listener_ingest
            start = time.perf_counter()
        now_ns = round((T0 + 0.1 * k) * 1e9)
        for data in tick:
            decode(data, now_ns)
    took = time.perf_counter() - start
    assert decoder.stats["accepted"] == sum(map(len, ticks))
    return took


class _Idle:
    """A bus that is never read (the bench hands the listener its frames)."""

    def __init__(self) -> None:
        self.stats: dict[str, int] = {}


def listener_ingest(ticks: list[list[bytes]], robots: int) -> tuple[float, SwarmState]:
    """Seconds of the watcher's path over ``ticks[1:]``: decode, batch and store
    (:meth:`Listener.process`, in batches as the bus gives them)."""
    clock = ManualClock(0.0, T0)
    state = SwarmState(ttl=1.5)
    listener = Listener(_Idle(), KEY, state, robots=robots, clock=clock)  # type: ignore[arg-type]
    start = 0.0
    for k, tick in enumerate(ticks):
        if k == 1:  # the first tick meets every robot (its rows are allocated): not timed
            start = time.perf_counter()
        for i in range(0, len(tick), BATCH):
            listener.process(tick[i : i + BATCH])
        clock.advance(0.1)
    took = time.perf_counter() - start
    assert state.frames == sum(map(len, ticks))
    return took, state


def snapshot_ms(state: SwarmState, now: float) -> float:
    best = float("inf")
    for _ in range(5):
        start = time.perf_counter()
        state.snapshot(now)
        best = min(best, time.perf_counter() - start)
    return best * 1e3


def _blast(settings: dict, robots: int, rate: float, seconds: float, sent: mp.Value) -> None:
    """The sender process: ``rate`` frames/s, round-robin over ``robots`` ids, for ``seconds``."""
    bus = open_bus("udp", 0, settings)
    senders = [StateSender(KEY, rid) for rid in range(robots)]
    n, start = 0, time.monotonic()
    while (elapsed := time.monotonic() - start) < seconds:
        due = int(elapsed * rate)
        while n < due:
            bus.send(senders[n % robots].next(0.001 * n, 1.0, 2.0))
            n += 1
        time.sleep(0.002)
    sent.value = n
    bus.close()


def loopback(robots: int, rate: float, seconds: float, page_rate: float) -> dict:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        http = s.getsockname()[1]
    settings = {"port": port, "group": "239.255.91.17"}
    watch = Watch(Source(KEY, "udp", settings, robots, 1.5), port=http, rate=page_rate)
    ctx = mp.get_context("spawn")
    sent = ctx.Value("q", 0)
    proc = ctx.Process(target=_blast, args=(settings, robots, rate, seconds, sent))
    cpu0 = time.process_time()
    proc.start()
    proc.join(seconds + 30)
    time.sleep(0.5)  # the last frames through the listener
    cpu = time.process_time() - cpu0
    stats = watch.listener.stats()
    snap = watch.server.latest
    watch.stop()
    return {
        "sent": int(sent.value),
        "accepted": stats["decoder"]["accepted"],
        "kernel_drops": stats["bus"].get("kernel_drops", 0),
        "robots_seen": snap.get("robots_seen", 0),
        "rejected": {k: v for k, v in stats["decoder"].items() if v and k != "accepted"},
        "cpu_share": cpu / (seconds + 0.5),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robots", type=int, default=2000)
    ap.add_argument("--ticks", type=int, default=20, help="10 Hz ticks of every robot timed")
    ap.add_argument("--seconds", type=float, default=5.0, help="real s of the loopback run")
    ap.add_argument("--rate", type=float, default=10.0, help="page snapshots a second")
    args = ap.parse_args()
    print(machine.describe())
    ticks = frames_of(args.robots, args.ticks)
    n = sum(map(len, ticks[1:]))
    dec_s, ing_s = float("inf"), float("inf")
    for _ in range(5):  # alternating, best of five each: a busy machine slows both alike
        dec_s = min(dec_s, decoder_alone(ticks, args.robots))
        took, state = listener_ingest(ticks, args.robots)
        ing_s = min(ing_s, took)
    dec, ing = n / dec_s, n / ing_s
    snap = snapshot_ms(state, 0.0)
    need = args.robots * 10
    print(f"{args.robots} robots at 10 Hz = {need} frames/s needed")
    print(f"decoder alone:          {dec:10.0f} frames/s")
    print(f"listener (decode+store):{ing:10.0f} frames/s  = {ing / dec:.2f} of the decoder alone")
    print(
        f"snapshot of {args.robots} robots: {snap:.1f} ms; at {args.rate:g}/s "
        f"{snap * args.rate / 10:.0f} % of a core"
    )
    r = loopback(args.robots, need, args.seconds, args.rate)
    lost = r["sent"] - r["accepted"]
    offered = r["sent"] / args.seconds
    print(
        f"loopback UDP, {args.seconds:g} s, page serving at {args.rate:g}/s: sent {r['sent']}, "
        f"accepted {r['accepted']} ({r['accepted'] / max(1, r['sent']):.2%}), "
        f"lost {lost} (kernel drops {r['kernel_drops']}), robots seen {r['robots_seen']}, "
        f"watcher CPU {r['cpu_share']:.0%} of a core; decoder rejections {r['rejected'] or 0}"
    )
    held = lost <= 0.001 * r["sent"] and ing >= need
    print("keeps up" if held else "DOES NOT keep up: frames lost or the listener is too slow")
    if offered < 0.95 * need:
        print(
            f"note: the sender offered only {offered:.0f} frames/s of the {need} asked (this "
            "machine's CPU): the loopback run shows that rate, not the target"
        )
    print(f"speed index at the end: {machine.speed_ms():.2f} ms (see the machine line)")
    raise SystemExit(0 if held else 1)


if __name__ == "__main__":
    main()

#!/usr/bin/env python3
"""XBee backend benchmarks over emulated modules (digi-xbee on real ptys); they print figures
and assert nothing.

1. Throughput: messages per second one module carries when its host sends faster than
   the link can take, per baud rate, beside what the load model predicts
   (1 / the busiest of serial in, serial out and air for one sender).
2. Delivery latency at 10 Hz: from ``bus.send()`` to the receiver's arrival stamp
   (median and p90), beside the model (serial in + air + serial out).
3. Control-loop tick lateness (p50, p99, max, overruns) of a 10 Hz ``RobotRuntime``
   whose radio confirms each transmit after 100 ms, against the same loop with an
   instant radio, and against the named alternative: the same bus calling digi-xbee's
   blocking ``send_data_broadcast`` from the loop.
4. The load check against the emulator: 11 robots at 10 Hz for 3 s at each baud rate,
   the fraction of frames delivered beside 1 / (the check's busiest-link utilisation).

    python3 bench/bench_xbee.py [--seconds 5] [--ticks 50]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from marabunta import config
from marabunta.body import open_body
from marabunta.comms import FRAME_SIZE, StateSender, keys
from marabunta.comms.xbee import (
    API_RX_OVERHEAD,
    API_TX_OVERHEAD,
    BITS_PER_SERIAL_BYTE,
    ESCAPE_FACTOR,
    XBeeBus,
    XBeeOptions,
    air_time,
)
from marabunta.emulators.xbee import ModuleConfig, XBeeEmulator
from marabunta.runtime.clock import Clock
from marabunta.runtime.robot import RobotRuntime

KEY = b"b" * 32


def model_rate(baud: int) -> float:
    """Frames/s one sender can push through serial in, the air and a receiver's serial out."""
    byte = BITS_PER_SERIAL_BYTE / baud * ESCAPE_FACTOR
    t_in = (FRAME_SIZE + API_TX_OVERHEAD["digimesh"]) * byte
    t_out = (FRAME_SIZE + API_RX_OVERHEAD["digimesh"]) * byte
    return 1.0 / max(t_in, t_out, air_time(FRAME_SIZE))


def model_latency(baud: int) -> float:
    byte = BITS_PER_SERIAL_BYTE / baud * ESCAPE_FACTOR
    t_in = (FRAME_SIZE + API_TX_OVERHEAD["digimesh"]) * byte
    t_out = (FRAME_SIZE + API_RX_OVERHEAD["digimesh"]) * byte
    return t_in + air_time(FRAME_SIZE) + t_out


def throughput(baud: int, seconds: float) -> float:
    """Frames whose arrival stamp falls in a window of ``seconds``, after 1 s of warm-up."""
    with XBeeEmulator(2, ModuleConfig(baud=baud)) as emu:
        tx = XBeeBus(1, XBeeOptions(port=emu.path(0), baud=baud, queue_depth=64))
        rx = XBeeBus(2, XBeeOptions(port=emu.path(1), baud=baud, rx_queue=100_000))
        try:
            sender = StateSender(KEY, 1, epoch=1)
            t0 = time.time() + 1.0
            t1 = t0 + seconds
            stamps = []
            while time.time() < t1 + 0.5:
                tx.send(sender.next(0.0, 0.0, 0.0, 0))
                time.sleep(0.001)  # ~1000 frames/s offered: above every link's capacity
                while (got := rx.recv_timed(0.0)) is not None:
                    stamps.append(got[1])
            return sum(t0 <= t < t1 for t in stamps) / seconds
        finally:
            tx.close()
            rx.close()


def latency(baud: int, count: int = 60) -> list[float]:
    with XBeeEmulator(2, ModuleConfig(baud=baud)) as emu:
        tx = XBeeBus(1, XBeeOptions(port=emu.path(0), baud=baud))
        rx = XBeeBus(2, XBeeOptions(port=emu.path(1), baud=baud))
        try:
            sender = StateSender(KEY, 1, epoch=1)
            out = []
            for _ in range(count):
                t0 = time.time()
                tx.send(sender.next(0.0, 0.0, 0.0, 0))
                got = rx.recv_timed(2.0)
                if got is not None and got[1] is not None:
                    out.append(got[1] - t0)
                time.sleep(0.1)
            return out
        finally:
            tx.close()
            rx.close()


class BlockingXBeeBus(XBeeBus):
    """The alternative: the loop calls digi-xbee's send_data_broadcast, which waits for
    the Transmit Status."""

    def _send(self, data: bytes) -> None:
        try:
            self._device.send_data_broadcast(data)
        except self._lib.exception.XBeeException as err:
            raise OSError(11, str(err)) from err  # counted and dropped, like a lost frame


def loop_lateness(tmp: Path, status_delay: float, ticks: int, blocking: bool) -> dict:
    with XBeeEmulator(2, ModuleConfig(status_delay=status_delay)) as emu:
        cls = BlockingXBeeBus if blocking else XBeeBus
        bus = cls(1, XBeeOptions(port=emu.path(0)))
        peer = XBeeBus(2, XBeeOptions(port=emu.path(1)))
        stop = threading.Event()

        def listen() -> None:  # a neighbour that keeps its queue empty
            while not stop.is_set():
                peer.recv(0.1)

        listener = threading.Thread(target=listen)
        listener.start()
        try:
            data = {
                "robot": {"id": 1, "role": "follower"},
                "swarm": {"size": 3, "key_file": "swarm.key"},
                "control": {"period": 0.1, "cruise_speed": 0.05},
                "network": {"kind": "ring", "k": 2, "ttl": 1.5},
                "comms": {"backend": "xbee", "settings": {"port": emu.path(0)}},
                "body": {"backend": "sim", "settings": {"seed": 1}},
                "log": {"dir": str(tmp / "logs")},
            }
            key = keys.generate_key(tmp / "swarm.key", overwrite=True)
            cfg = config.from_mapping(data, source="bench.yaml", base_dir=tmp)
            clock = Clock()
            body = open_body("sim", 1, cfg.body_options, clock=clock.monotonic)
            rt = RobotRuntime(cfg, clock=clock, bus=bus, body=body, key=key, run_id="bench")
            summary = rt.run((ticks - 1) * 0.1)  # closes the bus
            late = np.asarray(summary.lateness) * 1e3
            return {
                "p50": float(np.percentile(late, 50)),
                "p99": float(np.percentile(late, 99)),
                "max": float(late.max()),
                "overruns": summary.overruns,
                "ticks": summary.ticks,
            }
        finally:
            stop.set()
            listener.join()
            peer.close()
            bus.close()


def swarm_delivery(baud: int, robots: int = 11, ticks: int = 30) -> tuple[float, float]:
    """(fraction of frames delivered, fraction the load check predicts) in-process."""
    import logging

    logging.getLogger("marabunta.comms.xbee").setLevel(logging.ERROR)  # the warning itself
    with XBeeEmulator(robots, ModuleConfig(baud=baud)) as emu:
        buses = [
            XBeeBus(r, XBeeOptions(port=emu.path(r), baud=baud, swarm_size=robots, send_rate=10))
            for r in range(robots)
        ]
        try:
            senders = [StateSender(KEY, r, epoch=1) for r in range(robots)]
            for tick in range(ticks):
                for bus, sender in zip(buses, senders, strict=True):
                    bus.send(sender.next(0.0, 0.0, 0.0, tick))
                time.sleep(0.1)
            time.sleep(1.0)
            got = 0
            for bus in buses:
                while bus.recv(0.0) is not None:
                    got += 1
            load = buses[0].load
            assert load is not None
            return got / (robots * (robots - 1) * ticks), min(1.0, 1.0 / load.worst[1])
        finally:
            for bus in buses:
                bus.close()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=5.0, help="throughput window per baud rate")
    ap.add_argument("--ticks", type=int, default=50, help="ticks per lateness run")
    args = ap.parse_args()

    print("1. messages/s one emulated module carries (host offering ~1000 frames/s)")
    print(f"   {'baud':>7}  {'measured':>9}  {'model':>7}")
    for baud in (9600, 57600, 115200, 230400):
        rate = throughput(baud, args.seconds)
        print(f"   {baud:>7}  {rate:>9.1f}  {model_rate(baud):>7.1f}")

    print("2. delivery latency at 10 Hz, send() to the receiver's arrival stamp (ms)")
    print(f"   {'baud':>7}  {'median':>7}  {'p90':>7}  {'model':>7}")
    for baud in (9600, 115200):
        lat = sorted(latency(baud))
        p90 = lat[int(0.9 * (len(lat) - 1))]
        print(
            f"   {baud:>7}  {statistics.median(lat) * 1e3:>7.1f}  {p90 * 1e3:>7.1f}  "
            f"{model_latency(baud) * 1e3:>7.1f}"
        )

    print(f"3. tick lateness of a 10 Hz loop over {args.ticks} ticks (ms)")
    print(f"   {'radio / send path':<44} {'p50':>6} {'p99':>6} {'max':>6}  overruns")
    with tempfile.TemporaryDirectory() as tmp:
        for name, delay, blocking in (
            ("instant confirm, queued send (xbee bus)", 0.0, False),
            ("100 ms confirm, queued send (xbee bus)", 0.1, False),
            ("100 ms confirm, blocking send_data_broadcast", 0.1, True),
        ):
            r = loop_lateness(Path(tmp), delay, args.ticks, blocking)
            print(
                f"   {name:<44} {r['p50']:>6.1f} {r['p99']:>6.1f} {r['max']:>6.1f}  "
                f"{r['overruns']} of {r['ticks'] + r['overruns']}"
            )

    print("4. 11 robots at 10 Hz: fraction of frames delivered vs the load check")
    print(f"   {'baud':>7}  {'delivered':>9}  {'1/load':>7}")
    for baud in (9600, 19200, 38400, 57600, 115200):
        got, predicted = swarm_delivery(baud)
        print(f"   {baud:>7}  {got:>9.3f}  {predicted:>7.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

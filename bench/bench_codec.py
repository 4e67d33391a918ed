"""Micro-benchmark of the wire codec: microseconds per frame for encode and decode.

Run: ``python bench/bench_codec.py [-n FRAMES]``.  Why: a robot encodes one
frame and decodes up to N-1 per 0.1 s control period; this shows the codec's
share of that budget on the machine at hand.
"""

from __future__ import annotations

import argparse
import time

import machine

from marabunta.comms.codec import Decoder, StateMessage, StateSender, encode, parse

KEY = bytes(range(32))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("-n", type=int, default=20000, help="frames per timed run")
    n = parser.parse_args().n

    # frames stamped 1 µs apart from one instant, and every decoder's wall clock held
    # there, so the freshness checks pass them and each case times the path it names
    now = 1_700_000_000_000_000_000
    msg = StateMessage(3, 1_700_000_000, 1, now, 1.0, 2.5, -4.0)
    sender = StateSender(KEY, 3, epoch=1_700_000_000)
    frame = encode(msg, KEY)
    seq_sender = StateSender(KEY, 3, epoch=1)
    fresh = [seq_sender.next(0.1, 1.0, 2.0, now + i * 1000) for i in range(n)]

    def timed_decode() -> float:
        """Accepted path: each run gets a new decoder and frames with rising seq."""
        best = float("inf")
        for _ in range(5):
            decoder = Decoder(KEY, known_ids=range(11), own_id=0, wall_ns=lambda: now)
            start = time.perf_counter_ns()
            for data in fresh:
                decoder.decode(data)
            best = min(best, (time.perf_counter_ns() - start) / n / 1000)
            assert decoder.stats["accepted"] == n
        return best

    replay = Decoder(KEY, known_ids=range(11), own_id=0, wall_ns=lambda: now)
    replay.decode(frame)
    forged = frame[:-1] + bytes([frame[-1] ^ 1])
    rows = [
        ("encode(msg, key)", machine.per_call_us(lambda i: encode(msg, KEY), n)),
        ("StateSender.next(...)", machine.per_call_us(lambda i: sender.next(1.0, 2.5, -4.0, 7), n)),
        ("parse(data, key)", machine.per_call_us(lambda i: parse(frame, KEY), n)),
        ("Decoder.decode (accepted)", timed_decode()),
        ("Decoder.decode (replay)", machine.per_call_us(lambda i: replay.decode(frame), n)),
        ("Decoder.decode (bad tag)", machine.per_call_us(lambda i: replay.decode(forged), n)),
    ]
    print(f"codec, {len(frame)}-byte STATE frame, best of 5 x {n} frames")
    for name, us in rows:
        print(f"  {name:<28} {us:6.2f} µs/frame")


if __name__ == "__main__":
    main()

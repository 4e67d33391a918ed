"""Under a flood the loop reads its bus more often than once a tick, so that each read finds
the receive queue only a little full (runtime/robot.py: a read finds it at most
TARGET_FILL full once the reads have adapted to the flood's rate) and nothing is dropped.

On a virtual clock: junk arrives on the follower's virtual bus at a known rate in clock
time (injected as the scheduler's sleeps pass it), ramping from 0 to 30,000 frames/s over
1 s and held 1 s (one read per tick would find 3,000 frames, more than the queue's 2,000),
or starting at full rate, when the drops it causes must make the reads their most frequent.
"""

from __future__ import annotations

import random
import uuid

from conftest import base_config

from marabunta import config
from marabunta.body import open_body
from marabunta.comms import keys, registry
from marabunta.runtime.clock import ManualClock
from marabunta.runtime.robot import TARGET_FILL, RobotRuntime

RATE = 30_000.0  # frames/s of clock time, after the ramp
RAMP = 1.0  # s
QUEUE = 2000  # frames the follower's bus holds


class FloodingClock(ManualClock):
    """A manual clock that delivers ``rate(t)`` junk frames per second of the time it skips."""

    def __init__(self, noise, onset: float = 10.0, peak: float = RATE, ramp: float = RAMP) -> None:
        super().__init__(start=10.0)
        self.noise, self.onset, self.sent, self._owed = noise, onset, 0, 0.0
        self.peak, self.ramp = peak, ramp
        self.watch = None  # a bus whose overflows to note, with the clock time they happen
        self.overflows: list[tuple[float, int]] = []
        self.rng = random.Random(3)
        self.pool = [self.rng.randbytes(40) for _ in range(256)]

    def rate(self, t: float) -> float:
        if self.ramp <= 0:  # a step: the flood starts at full rate
            return self.peak if t >= self.onset else 0.0
        return self.peak * min(1.0, max(0.0, (t - self.onset) / self.ramp))

    def sleep(self, dt: float) -> None:
        if dt <= 0:
            return
        t0 = self.t
        super().sleep(dt)
        self._owed += 0.5 * (self.rate(t0) + self.rate(self.t)) * dt  # the ramp's integral
        n = int(self._owed)
        self._owed -= n
        before = 0 if self.watch is None else self.watch.stats["overflow"]
        for i in range(n):
            self.noise.send(self.pool[(self.sent + i) & 255])
        self.sent += n
        if self.watch is not None and self.watch.stats["overflow"] > before:
            self.overflows.append((self.t, self.watch.stats["overflow"] - before))


def flooded_follower(write_config, queue: int, **flood):
    channel = uuid.uuid4().hex
    cfg = config.load(
        write_config(
            base_config(
                1,
                swarm={"size": 3, "key_file": "swarm.key"},
                comms={"backend": "virtual", "settings": {"channel": channel, "max_queue": queue}},
            )
        )
    )
    noise = registry.open_bus("virtual", 9, {"channel": channel})
    clock = FloodingClock(noise, **flood)
    bus = registry.open_bus("virtual", 1, cfg.comms_options)
    body = open_body("sim", 1, cfg.body_options, clock=clock.monotonic)
    rt = RobotRuntime(
        cfg, clock=clock, bus=bus, body=body, key=keys.load_key(cfg.key_path), run_id="vflood"
    )
    return clock, bus, rt


def test_the_reads_keep_pace_with_a_flood_on_a_virtual_clock(write_config) -> None:
    clock, bus, rt = flooded_follower(write_config, QUEUE)
    summary = rt.run(duration=2.0)
    assert clock.sent > 0.9 * RATE * (2.0 - RAMP / 2)  # ~45,000 frames of junk
    assert bus.stats["overflow"] == 0  # the queue never overflowed
    decoder = rt.decoder.stats
    assert sum(decoder[r] for r in decoder if r not in ("accepted", "restarts", "id_clash")) == (
        clock.sent
    )  # every frame read and counted
    # many reads per tick at the flood's height (one per tick would find 3,000 frames)
    assert rt.rx_stats["reads"] > 5 * summary.ticks, (rt.rx_stats, summary.ticks)
    # once adapted, a read finds the queue near TARGET_FILL full; the ramp's first reads a
    # little fuller, never near full
    assert rt.rx_stats["max_fill"] < 3 * TARGET_FILL, rt.rx_stats
    assert summary.overruns == 0


def test_drops_at_a_sudden_flood_make_the_next_reads_the_most_frequent(write_config) -> None:
    """A flood that starts at full rate (20,000 frames/s on a 100-frame queue) overflows
    the queue before the loop's first read after it: those drops put the reads at their
    shortest gap (MIN_GAP of a period: 40 frames apart), and nothing is dropped after that.
    A gap chosen from the fill alone (0.1 of the idle time: 200 frames) would keep
    overflowing."""
    clock, bus, rt = flooded_follower(write_config, 100, peak=20_000.0, ramp=0.0, onset=10.5)
    clock.watch = bus
    summary = rt.run(duration=2.0)
    assert clock.sent > 1.4 * 20_000  # a second and a half of flood
    at = [t for t, _n in clock.overflows]
    assert at and at[-1] - at[0] < 0.1, clock.overflows  # only at the onset
    assert bus.stats["overflow"] < 0.1 * 20_000  # at most one period's worth, once
    assert summary.overruns == 0

"""The Kalman localiser over a 60 s scripted drive on the emulated eBot, through the real
driver and the ``ebot`` body's heading loop, against the emulator's true state.

The script drives straight, turns across ±π both ways and spins on the spot for three
turns; the firmware's gyro has its default bias (1.2 °/s, estimated at start-up) and
noise (0.3 °/s), the encoders 4 mm/s of noise.  Each estimate is compared with the truth
at the instant of its sample, as the emulator recorded it when it wrote the line.

The 60 s drive runs on a virtual clock (tests/vebot: the same emulator, driver, localiser
and heading loop, in lock step, the same to the bit every run, in well under a second);
a 15 s drive over a real pty in real time checks the path a robot walks.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from vebot import VirtualEbot

from marabunta.body import open_body
from marabunta.emulators.ebot import FirmwareHost, FirmwareOptions
from marabunta.geometry import wrap
from marabunta.runtime.clock import Clock

SPEEDUP = 1.0  # real time: a stall of the test process cannot trip the 0.5 s dead-man
FIRMWARE = FirmwareOptions(x=3.0, y=5.0, heading=0.0, seed=11)
# The heading error is dominated by the start-up bias estimate: 20 stationary samples of
# the gyro's 0.3 °/s noise leave σ_b = 0.067 °/s, a drift of 0.07 rad a minute at 1σ.
# On the virtual clock (seed 11, one outcome of that draw) the 60 s drive measures a
# heading RMSE of 0.030 rad, at most 0.052 rad, a final position error of 2.4 cm over
# 4.8 m and sample-to-sample changes of the error below 0.001 rad; in real time the
# measured ranges are 0.013–0.033 rad and 2.3–2.8 cm.  Bounds just above those:
HEADING_RMSE = 0.04  # rad
HEADING_MAX = 0.08  # rad
POSITION_FINAL = 0.05  # m
STEP_JUMP = 0.003  # rad: the error may not jump between samples (no divergence at ±π)
# the real-time smoke drive, 15 s: bounds at about 2.5σ of the bias drift
SMOKE_SECONDS = 15.0
SMOKE_HEADING_RMSE = 0.08  # rad
SMOKE_POSITION_FINAL = 0.15  # m
SMOKE_STEP_JUMP = 0.01  # rad


def script(t: float) -> tuple[float, float]:
    """(target heading rad, speed m/s) at script time t (s)."""
    deg = math.radians
    legs = [  # (until, heading, speed)
        (6, deg(0), 0.1),
        (14, deg(170), 0.1),  # a half turn to the left
        (22, deg(-170), 0.1),  # 20° more, across +π
        (30, deg(175), 0.08),  # back across −π
        (38, deg(90), 0.1),
        (48, None, 0.0),  # spin on the spot: the target runs ahead at 2 rad/s
        (60, deg(-60), 0.1),
    ]
    for until, heading, speed in legs:
        if t < until:
            if heading is None:
                return wrap(deg(90) + 2.0 * (t - 38.0) + 0.5), speed
            return heading, speed
    return deg(-60), 0.0


def truth_row(bot, t: float, t0: float, est) -> tuple:
    """(t, heading error, x error, y error, true θ, x, y) of the estimate after the line at
    ``t``, against the truth the emulator recorded as it wrote that line."""
    truth = bot.truth_at_line(round(t * 1000.0))
    assert truth is not None, f"no true state kept for the line at {t:.3f} s"
    dh, th = wrap(est.heading - truth.theta), wrap(truth.theta)
    return (t - t0, dh, est.x - truth.x, est.y - truth.y, th, truth.x, truth.y)


def scripted_drive(
    tmp_path: Path, speedup: float = SPEEDUP, seconds: float = SMOKE_SECONDS, **settings
) -> list[tuple]:
    """Drive the script in real time over a pty; one :func:`truth_row` per sample."""
    host = FirmwareHost(clock=Clock(speedup)).start()
    try:
        bot = host.add(FIRMWARE, tmp_path / "ebot")
        opts = {"port": bot.port, "x": 3.0, "y": 5.0, **settings}
        body = open_body("ebot", 4, opts, host.clock.monotonic)
        try:
            t0, _ = body.wait_sample(2.0)
            rows = []
            while True:
                t, est = body.wait_sample(2.0)
                if t - t0 > seconds:
                    break
                body.command(*script(t - t0))
                # exact however late this thread reads it
                rows.append(truth_row(bot, t, t0, est))
            body.stop()
        finally:
            body.close()
    finally:
        host.stop()
    return rows


def virtual_drive(seconds: float = 60.0, **settings) -> list[tuple]:
    """Drive the script on the virtual clock; one :func:`truth_row` per sample."""
    link = VirtualEbot(FIRMWARE)
    try:
        with link.free_running():  # the handshake and the gyro calibration
            body = open_body("ebot", 4, {"port": link.url, "x": 3.0, "y": 5.0, **settings},
                             link.clock.monotonic)  # fmt: skip
        try:
            t0, _ = link.sample(body)
            rows = []
            for _ in range(round(seconds / FIRMWARE.stream_period)):  # every line, in turn
                t, est = link.sample(body)
                body.command(*script(t - t0))
                rows.append(truth_row(link.bot, t, t0, est))
            body.stop()
        finally:
            body.close()
    finally:
        link.close()
    return rows


def summarise(rows: list[tuple]) -> dict[str, float]:
    t, dh, dx, dy, th, x, y = (np.array(c) for c in zip(*rows, strict=True))
    close = np.diff(t) < 0.1  # consecutive samples (not across a stall of the test)
    out = {
        "samples": len(t),
        "seconds": float(t[-1]),
        "path": float(np.hypot(np.diff(x), np.diff(y)).sum()),
        "crossings": int(np.sum(np.abs(np.diff(th)) > math.pi)),
        "rmse": float(np.sqrt(np.mean(dh**2))),
        "max": float(np.abs(dh).max()),
        "final": float(np.hypot(dx[-1], dy[-1])),
        "jump": float(np.abs(np.diff(dh))[close].max()),
    }
    print(
        f"\n{out['samples']} samples over {out['seconds']:.1f} s, {out['crossings']} ±π "
        f"crossings: heading RMSE {out['rmse']:.4f} rad, max {out['max']:.4f} rad; final "
        f"position error {out['final']:.3f} m over {out['path']:.2f} m driven; largest "
        f"sample-to-sample change of the heading error {out['jump']:.4f} rad"
    )
    return out


def test_sixty_second_drive_on_a_virtual_clock() -> None:
    m = summarise(virtual_drive())
    assert m["samples"] == 60 / 0.05  # every line of the stream, none lost
    assert m["crossings"] >= 5
    assert m["rmse"] < HEADING_RMSE
    assert m["max"] < HEADING_MAX
    assert m["jump"] < STEP_JUMP, f"heading error jumped by {m['jump']:.4f} rad"
    assert m["final"] < POSITION_FINAL
    assert 4.0 < m["path"] < 6.0  # the script's 4.8 m


def test_the_virtual_drive_is_the_same_every_run() -> None:
    a, b = virtual_drive(5.0), virtual_drive(5.0)
    assert len(a) == len(b) == 100
    assert np.allclose(np.array(a)[:, 1:], np.array(b)[:, 1:], rtol=0, atol=1e-9)


@pytest.mark.slow
def test_a_real_time_drive_over_a_pty(tmp_path: Path) -> None:
    """The smoke test of the real path: the firmware on a real pty, in real time."""
    m = summarise(scripted_drive(tmp_path))
    assert m["samples"] > 0.9 * SMOKE_SECONDS / 0.05  # the stream's 20 Hz, a few lost at most
    assert m["crossings"] >= 1  # the half turn across +π at 14 s
    assert m["rmse"] < SMOKE_HEADING_RMSE
    assert m["jump"] < SMOKE_STEP_JUMP, f"heading error jumped by {m['jump']:.3f} rad"
    assert m["final"] < SMOKE_POSITION_FINAL

"""The Kalman localiser over a 60 s scripted drive on the emulated eBot, through the real
driver and the ``ebot`` body's heading loop, against the emulator's true state.

The script drives straight, turns across ±π both ways and spins on the spot for three
turns; the firmware's gyro has its default bias (1.2 °/s, estimated at start-up) and
noise (0.3 °/s), the encoders 4 mm/s of noise.  Each estimate is compared with the truth
at the instant of its sample, as the emulator recorded it when it wrote the line.  The
bounds below are stated in the README beside the measured figures.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from marabunta.body import open_body
from marabunta.emulators.ebot import FirmwareHost, FirmwareOptions
from marabunta.geometry import wrap
from marabunta.runtime.clock import Clock

pytestmark = pytest.mark.slow

SPEEDUP = 1.0  # real time: a stall of the test process cannot trip the 0.5 s dead-man
# The heading error is dominated by the start-up bias estimate: 20 stationary samples of
# the gyro's 0.3 °/s noise leave σ_b = 0.067 °/s, a drift of 0.07 rad a minute at 1σ
# (measured: RMSE 0.013–0.032 rad, final position error 2.3–2.8 cm over 4.8 m).  Bounds at
# about 2.5σ of that drift:
HEADING_RMSE = 0.08  # rad
HEADING_MAX = 0.15  # rad
POSITION_FINAL = 0.15  # m
STEP_JUMP = 0.01  # rad: the error may not jump between samples (no divergence at ±π)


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


def scripted_drive(tmp_path: Path, speedup: float = SPEEDUP, **settings) -> list[tuple]:
    """Drive the script; per sample (t, heading error, x error, y error, true θ, x, y)."""
    host = FirmwareHost(clock=Clock(speedup)).start()
    try:
        bot = host.add(FirmwareOptions(x=3.0, y=5.0, heading=0.0, seed=11), tmp_path / "ebot")
        opts = {"port": bot.port, "x": 3.0, "y": 5.0, **settings}
        body = open_body("ebot", 4, opts, host.clock.monotonic)
        try:
            t0, _ = body.wait_sample(2.0)
            rows = []
            while True:
                t, est = body.wait_sample(2.0)
                if t - t0 > 60.0:
                    break
                body.command(*script(t - t0))
                # the truth at the sample's own instant, recorded by the emulator as it
                # wrote the line (exact however late this thread reads it)
                truth = bot.truth_at_line(round(t * 1000.0))
                assert truth is not None, f"no true state kept for the line at {t:.3f} s"
                dh, th = wrap(est.heading - truth.theta), wrap(truth.theta)
                rows.append((t - t0, dh, est.x - truth.x, est.y - truth.y, th, truth.x, truth.y))
            body.stop()
        finally:
            body.close()
    finally:
        host.stop()
    return rows


def test_sixty_second_drive(tmp_path: Path) -> None:
    rows = scripted_drive(tmp_path)
    t, dh, dx, dy, th, x, y = (np.array(c) for c in zip(*rows, strict=True))
    path = float(np.hypot(np.diff(x), np.diff(y)).sum())
    crossings = int(np.sum(np.abs(np.diff(th)) > math.pi))
    rmse = float(np.sqrt(np.mean(dh**2)))
    pos = np.hypot(dx, dy)
    print(
        f"\n{len(t)} samples over {t[-1]:.1f} s, {crossings} ±π crossings: heading RMSE "
        f"{rmse:.4f} rad, max {np.abs(dh).max():.4f} rad; position error final "
        f"{pos[-1]:.3f} m, max {pos.max():.3f} m over {path:.2f} m driven; largest "
        f"sample-to-sample change of the heading error {np.abs(np.diff(dh)).max():.4f} rad"
    )
    assert len(t) > 0.9 * 60 / 0.05  # the stream's 20 Hz, a few samples lost at most
    assert crossings >= 5
    assert rmse < HEADING_RMSE
    assert np.abs(dh).max() < HEADING_MAX
    close = np.diff(t) < 0.1  # consecutive samples (not across a stall of the test)
    jump = np.abs(np.diff(dh))[close]
    assert jump.max() < STEP_JUMP, f"heading error jumped by {jump.max():.3f} rad"
    assert pos[-1] < POSITION_FINAL

"""Tuning the heading loop on the emulated eBot, through the real driver and localiser.

The emulated firmware runs on a real pty at real time (speed-up 1: the link's own
delay is part of the loop); the ``ebot`` body's driver, Kalman localiser and heading
loop run as on a robot.  The relay experiment's Ku and Tu must come within 10% of

(a) the phase crossover of the emulator's documented dynamics, worked out in closed
    form (tests/heading_model.py) with the loop's delay δ = the firmware's latency plus
    the link delay measured here (command receipt time − sample time, firmware clock);
(b) the classic Ziegler–Nichols procedure on the same emulator: a proportional gain
    raised until the oscillation no longer decays, then the gain where its growth rate
    crosses zero, fitted over trials around it.

Then the tuned gains' step response must settle; it is measured beside the original
eBot hand gains (Kp = 3, Ti = 11 s, Td = 0.01 s).  Figures are printed (pytest -s).
"""

from __future__ import annotations

import bisect
import itertools
import math
from pathlib import Path

import numpy as np
import pytest
from heading_model import continuous_crossover, discrete_crossover

from marabunta.body import open_body
from marabunta.control.autotune import RelayResult, RelaySettings, loop_phase, relay_experiment
from marabunta.control.pid import Gains, HeadingPID
from marabunta.emulators.ebot import FirmwareHost, FirmwareOptions
from marabunta.geometry import wrap
from marabunta.runtime.clock import Clock
from marabunta.runtime.tune import BodyPlant, step_response

pytestmark = pytest.mark.slow

FW = FirmwareOptions(x=5.0, y=5.0, heading=0.0, seed=7)
HAND = Gains.standard(3.0, 11.0, 0.01)  # the original eBot code's gains


@pytest.fixture(scope="module")
def rig(tmp_path_factory: pytest.TempPathFactory):
    host = FirmwareHost(clock=Clock(1.0)).start()
    bot = host.add(FW, Path(tmp_path_factory.mktemp("ebot")) / "ebot")
    body = open_body("ebot", 1, {"port": bot.port, "x": 5.0, "y": 5.0}, host.clock.monotonic)
    yield bot, body
    body.close()
    host.stop()


class DelayProbe:
    """The link delay ε of the commands that answer samples: for each sample, the
    firmware's receipt time of the first wheel command after it (within one stream
    period) minus the sample's time, both on the firmware clock.  Samples with no
    command in that period (the driver does not repeat an unchanged command) count
    for nothing."""

    def __init__(self, bot) -> None:
        self.bot = bot
        self.samples: list[float] = []

    def sampled(self, t: float) -> None:
        """Call with each sample's time."""
        self.samples.append(t)

    def delays(self) -> list[float]:
        rx = self.bot.wheels_received(self.samples[0]) if self.samples else []
        out = []
        for t in self.samples:
            i = bisect.bisect_left(rx, t)
            if i < len(rx) and rx[i] < t + FW.stream_period:
                out.append(rx[i] - t)
        return out

    def epsilon(self) -> float:
        """Median ε; t_ms is whole milliseconds (truncated): the sample's instant is up to
        1 ms later than it says."""
        delays = self.delays()
        assert len(delays) >= 50, f"only {len(delays)} link delays measured"
        return float(np.median(delays)) - 0.0005


class ProbedPlant(BodyPlant):
    """The relay's plant as ``marabunta tune`` drives it, noting each sample's time."""

    def __init__(self, body, probe: DelayProbe) -> None:
        super().__init__(body)
        self.probe = probe

    def measure(self) -> tuple[float, float]:
        t, y = super().measure()
        self.probe.sampled(t)
        return t, y


@pytest.fixture(scope="module")
def relay(rig) -> tuple[RelayResult, float]:
    bot, body = rig
    probe = DelayProbe(bot)
    result = relay_experiment(ProbedPlant(body, probe), RelaySettings(amplitude=1.2, cycles=10))
    return result, probe.epsilon()


def p_trial(
    body, kp: float, seconds: float = 5.0, step: float = 0.05, probe: DelayProbe | None = None
) -> tuple[float, float]:
    """Proportional control at gain ``kp`` after a set-point step: the growth rate σ (1/s,
    a log-linear fit of the half-cycles' peaks after the first 0.5 s, while the output
    stays below the wheels' limit) and the period (from zero crossings interpolated
    between samples)."""
    limit = 6.0  # rad/s: both wheels at full speed, opposite ways (2·v_max/L)
    body.pid = HeadingPID(Gains(kp), output_limits=(-limit, limit), reset_threshold=None)
    t0, pose = body.wait_sample(2.0)
    target = wrap(pose.heading + step)
    ts, es = [], []
    body.command(target, 0.0)
    while not ts or ts[-1] < seconds:
        t, pose = body.wait_sample(2.0)
        if probe is not None:
            probe.sampled(t)
        ts.append(t - t0)
        es.append(wrap(target - pose.heading))
    body.stop()
    for _ in range(10):  # let the wheels stop before the next trial
        body.wait_sample(2.0)
    t, e = np.array(ts), np.array(es)
    keep = t > 0.5  # past the step's first swing
    t, e = t[keep], e[keep]
    crossings = np.flatnonzero(np.sign(e[1:]) != np.sign(e[:-1])) + 1
    peaks, times = [], []
    saturated = False
    for i0, i1 in itertools.pairwise(crossings):
        j = i0 + int(np.argmax(np.abs(e[i0:i1])))
        if kp * abs(e[j]) > 0.8 * limit:
            saturated = True  # grown to the wheels' limit: unstable
            break
        if abs(e[j]) > 0.003:  # above the heading's noise and the wheels' quantisation
            peaks.append(abs(e[j]))
            times.append(t[j])
    if saturated and len(peaks) < 5:
        return math.inf, math.nan
    if len(peaks) < 5:
        return -math.inf, math.nan  # died out: stable
    growth = float(np.polyfit(times, np.log(peaks), 1)[0])
    # zero crossings, interpolated linearly between the samples on either side
    zc = t[crossings - 1] + (t[crossings] - t[crossings - 1]) * e[crossings - 1] / (
        e[crossings - 1] - e[crossings]
    )
    period = 2.0 * float(np.mean(np.diff(zc)))
    return growth, period


def _theil_sen_root(points: list[tuple[float, float]]) -> float:
    """Where the Theil–Sen line through (x, y) crosses y = 0: the median of the pairwise
    slopes and the median intercept, so one trial thrown far by noise moves it little."""
    xs = np.array([x for x, _ in points])
    ys = np.array([y for _, y in points])
    i, j = np.triu_indices(len(xs), 1)
    ok = xs[j] != xs[i]
    slope = float(np.median((ys[j] - ys[i])[ok] / (xs[j] - xs[i])[ok]))
    assert slope > 0, f"σ does not rise with the gain: {points}"
    icept = float(np.median(ys - slope * xs))
    return -icept / slope


def ziegler_nichols_procedure(
    body, probe: DelayProbe | None = None
) -> tuple[float, float, list[tuple[float, float, float]]]:
    """Raise Kp by ×1.5 from 4 until the oscillation grows (σ > 0); measure σ at six gains
    spread over that last step and take the gain where the line σ(ln Kp) crosses 0; then
    measure six more within ±6% of it and take the crossing of the Theil–Sen line through
    every trial within ±10%.  σ is smooth in Kp there but each trial's σ is noisy (the
    wheels' command quantisation keeps exciting a nearly undamped loop, and on a busy
    machine a late command adds its own kick), so the second, narrow round keeps the
    curvature of σ over the wide step and a stray trial out of the answer.  Tu is the
    period at the gains nearest that crossing."""
    trials: list[tuple[float, float, float]] = []

    def trial(k: float) -> None:
        growth, period = p_trial(body, k, probe=probe)
        trials.append((k, growth, period))

    kp, lo = 4.0, None
    while True:
        trial(kp)
        if trials[-1][1] > 0:
            break
        lo = kp
        kp *= 1.5
        assert kp < 200, "no oscillation at any gain"
    assert lo is not None, "unstable already at the lowest gain"
    for f in np.linspace(0.0, 1.0, 6):
        trial(lo * (kp / lo) ** f)
    near = [(k, g, p) for k, g, p in trials if math.isfinite(g) and lo <= k <= kp]
    slope, icept = np.polyfit([math.log(k) for k, _, _ in near], [g for _, g, _ in near], 1)
    assert slope > 0, f"σ does not rise with the gain: {near}"
    ku = math.exp(-icept / slope)
    for f in np.linspace(-1.0, 1.0, 6):
        trial(ku * 1.06**f)
    local = [(k, g, p) for k, g, p in trials if math.isfinite(g) and abs(math.log(k / ku)) < 0.0953]
    assert len(local) >= 5, f"too few finite trials near Kp {ku:.2f}: {trials}"
    ku = math.exp(_theil_sen_root([(math.log(k), g) for k, g, _ in local]))
    closest = sorted(local, key=lambda r: abs(math.log(r[0] / ku)))[:3]
    tu = float(np.mean([p for _, _, p in closest]))
    return ku, tu, trials


def test_relay_against_the_analytic_crossover_and_the_zn_procedure(rig, relay) -> None:
    bot, body = rig
    res, eps = relay
    delta = FW.latency + eps
    ku_a, tu_a = discrete_crossover(FW.wheel_tau, FW.stream_period, delta)
    ku_c, tu_c = continuous_crossover(FW.wheel_tau, FW.stream_period, delta)
    ku_0, tu_0 = discrete_crossover(FW.wheel_tau, FW.stream_period, FW.latency)
    zn_probe = DelayProbe(bot)
    ku_z, tu_z, trials = ziegler_nichols_procedure(body, zn_probe)
    eps_z = zn_probe.epsilon()
    print(
        f"\nrelay: Ku {res.ku:.2f} Tu {res.tu:.3f} s (a {math.degrees(res.a):.2f}°, "
        f"{len(res.cycles)} cycles; the relay's cycle alone: Ku {res.ku_relay:.2f} Tu "
        f"{res.tu_relay:.3f} s; bracketed by "
        + ", ".join(f"{t:.3f} s at {math.degrees(loop_phase(h)):.1f}°" for t, h in res.points)
        + f"); link delay ε {eps * 1e3:.1f} ms -> δ {delta * 1e3:.1f} ms"
        f"\nanalytic (sampled, δ): Ku {ku_a:.2f} Tu {tu_a:.3f} s; continuous approx. "
        f"Ku {ku_c:.2f} Tu {tu_c:.3f} s; documented d only: Ku {ku_0:.2f} Tu {tu_0:.3f} s"
        f"\nZN procedure: Ku {ku_z:.2f} Tu {tu_z:.3f} s, ε {eps_z * 1e3:.1f} ms, "
        f"after {len(trials)} trials " + " ".join(f"{k:.1f}:{g:+.2f}" for k, g, _ in trials)
    )
    assert 0.0 <= eps < 0.01  # the pty adds well under one stream period
    assert res.ku == pytest.approx(ku_a, rel=0.10)
    assert res.tu == pytest.approx(tu_a, rel=0.10)
    assert res.ku == pytest.approx(ku_z, rel=0.10)
    assert res.tu == pytest.approx(tu_z, rel=0.10)
    # the two references agree with each other more closely still, each at the delay of
    # its own loop (the relay's commands leave from this thread after each sample, the ZN
    # procedure's from the body's reader thread: on a busy machine the hand-over adds ms)
    ku_az, _tu_az = discrete_crossover(FW.wheel_tau, FW.stream_period, FW.latency + eps_z)
    assert ku_z == pytest.approx(ku_az, rel=0.07)


def test_tuned_step_response_settles_beside_the_hand_gains(rig, relay) -> None:
    _bot, body = rig
    res, _eps = relay
    tuned = res.gains
    assert (tuned.kp, tuned.ti, tuned.td) == pytest.approx((0.6 * res.ku, res.tu / 2, res.tu / 8))
    step = math.radians(30)
    new = step_response(body, tuned, step, 6.0)
    old = step_response(body, HAND, step, 12.0)
    for name, r in (("tuned", new), ("hand", old)):
        m = r.metrics
        print(
            f"\n{name}: overshoot {m.overshoot:.1%}, 2% settling {m.settling_time:.2f} s "
            f"(5%: {_settling(r, 0.05):.2f} s)"
        )
    assert new.metrics.settled and new.metrics.settling_time < 3.0
    assert old.metrics.settled
    # ZN's quarter-decay design overshoots; the hand gains (Kp = 3: a slower loop) barely do
    assert 0.1 < new.metrics.overshoot < 0.8
    assert old.metrics.overshoot < 0.1
    assert new.metrics.settling_time < old.metrics.settling_time


def _settling(r, band: float) -> float:
    from marabunta.control.autotune import step_metrics

    return step_metrics(r.t, r.heading, r.target, r.y0, band).settling_time

"""Relay-feedback auto-tuning (Åström–Hägglund) with the classic Ziegler–Nichols PID rule.

The experiment closes the heading loop through a relay instead of a controller::

    e = wrap(r − y),   u = +d if e > ε,  −d if e < −ε,  else the previous u   (hysteresis ε)

A plant with enough phase lag (here: an integrator, the wheels' lag and the delay of
the link and the stream) then settles into a limit cycle near its phase crossover ω_u,
the frequency where arg G(jω) = −π.  The describing function of the relay, N(a) = 4d/(πa),
gives the ultimate gain and period from the steady cycles::

    Ku = 4d/(π a)                  (ε = 0)
    Ku = 4d/(π √(a² − ε²))         (ε > 0: the relay's point −π√(a²−ε²)/(4d) − jπε/(4d)
                                    on the Nyquist curve, projected on the negative real axis)
    Tu = the mean period of the steady cycles

``a`` is the amplitude of the oscillation's fundamental (per cycle, a least-squares fit
of c + A sin ωt + B cos ωt over the cycle, ω = 2π/period): the describing function
relates exactly that to the relay's fundamental 4d/π, and a fit is robust to the
stream's sampling and to noise.  The peak amplitude (half the peak-to-peak of each
cycle) is reported too; on a near-triangular wave it is up to ~20% larger.  Tu and a
are the medians over the steady cycles, so that a late sample now and then (a busy
computer, a jittery link) does not bias them.

**Sampled loops: the crossover bracketed by two cycles.**  Where the relay reads the
heading once per stream sample (20 Hz on an eBot), it switches only at samples, so its
cycle lasts a whole number n of samples: 8 (0.40 s) or 10 (0.50 s) on the emulated eBot,
whose crossover lies between them and moves with the link's delay.  Both cycles can be
stable at once, and which one the relay falls into is chance: the 10-sample cycle gives
Ku 25 % low.  So when a cycle is shorter than ``RelaySettings.coarse`` samples the
experiment goes on with a square wave of the same amplitude and the neighbouring even
length on the other side of −π (n − 2 or n + 2 samples), and measures the pulse
response of the loop at both fundamentals, over whole cycles::

    H(e^{jωT}) = Y(ω) / U(ω) = −E(ω) / U(ω),   X(ω) = Σ_k (x_k − x̄) e^{−jω t_k}

The crossover is interpolated between the two points, the phase linear in ω and
log |H| linear in log ω; there Ku = 1/|H| and Tu = 2π/ω_u.  On the emulator's model
this lands near the closed-form crossover of the sampled loop, where the relay's own
cycle can be far off (tests/test_autotune.py bounds both; docs/control.md).  The
relay's own estimate is kept in the result (``ku_relay``, ``tu_relay``).

Ziegler–Nichols (frequency response, classic PID): Kp = 0.6·Ku, Ti = Tu/2, Td = Tu/8.

The experiment is pure: :class:`Relay` takes one sample (t, y) at a time and returns
the command, with time from the samples themselves, so unit tests drive a simulated
plant on explicit dt (:func:`relay_experiment` over a :class:`Plant`: ``apply(u)``,
``measure()`` -> (t, y)), as ``marabunta tune`` drives the robot through its body.
"""

from __future__ import annotations

import dataclasses
import itertools
import logging
import math
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from marabunta.control.pid import Gains
from marabunta.errors import TuningError
from marabunta.geometry import wrap

log = logging.getLogger(__name__)


class Plant(Protocol):
    """What the relay experiment drives: one command per measurement."""

    def apply(self, u: float) -> None:
        """Command ``u`` (a turn rate, rad/s), held until the next call."""

    def measure(self) -> tuple[float, float]:
        """Wait for the next sample; return its time t (s) and the measured heading y (rad)."""


@dataclass(frozen=True)
class RelaySettings:
    """The relay experiment's settings (rad, rad/s, s)."""

    amplitude: float = 1.2  # d (rad/s of turn rate)
    hysteresis: float = 0.0  # ε (rad)
    setpoint: float | None = None  # r (rad); None = the first measured heading
    cycles: int = 10  # steady cycles measured
    settle_cycles: int = 3  # cycles discarded first (the transient)
    max_time: float = 60.0  # plant seconds before giving up
    tolerance: float = 0.1  # largest drift of period and amplitude between the halves
    consistent: float = 0.7  # least share of cycles within 2·tolerance of the median
    # cycles of fewer samples than this are bracketed by a square wave of the
    # neighbouring length (0: never; module docstring)
    coarse: int = 40
    probe_cycles: int = 12  # square-wave cycles, the first 2 discarded

    def __post_init__(self) -> None:
        if not (math.isfinite(self.amplitude) and self.amplitude > 0):
            raise ValueError(f"relay amplitude d must be > 0, got {self.amplitude!r}")
        if not (math.isfinite(self.hysteresis) and self.hysteresis >= 0):
            raise ValueError(f"relay hysteresis ε must be >= 0 rad, got {self.hysteresis!r}")
        if self.cycles < 2 or self.settle_cycles < 0:
            raise ValueError("need cycles >= 2 and settle_cycles >= 0")
        if not (self.max_time > 0 and self.tolerance > 0 and 0 < self.consistent <= 1):
            raise ValueError("max_time and tolerance must be > 0, consistent in (0, 1]")
        if self.coarse < 0 or self.probe_cycles < 3:
            raise ValueError("need coarse >= 0 and probe_cycles >= 3")


@dataclass(frozen=True)
class Cycle:
    """One oscillation cycle, from a relay switch to + to the next."""

    start: float  # s
    period: float  # s
    amplitude: float  # half the cycle's peak-to-peak error (rad)
    centre: float  # mid-point of the cycle's error range (rad)


@dataclass(frozen=True)
class RelayResult:
    """The measured limit cycle, the ultimate gain and period, and the trace it came from."""

    ku: float  # Ku (u per rad)
    tu: float  # Tu (s)
    a: float  # median fundamental amplitude of the error over the steady cycles (rad)
    a_peak: float  # median peak amplitude of the steady cycles (rad)
    d: float
    hysteresis: float
    cycles: tuple[Cycle, ...]  # every complete cycle, the transient ones first
    steady: int  # how many of the last cycles were measured
    t: np.ndarray = field(repr=False)  # the samples' times (s)
    e: np.ndarray = field(repr=False)  # the error e = wrap(r − y) (rad)
    u: np.ndarray = field(repr=False)  # the relay output after each sample
    # the relay's own estimate, from its cycle alone (= ku, tu unless bracketed)
    ku_relay: float
    tu_relay: float
    # the pulse response at each measured fundamental: (Tu of that cycle (s), H), the
    # relay's cycle first, then the square wave's; empty when not bracketed
    points: tuple[tuple[float, complex], ...] = ()

    @property
    def bracketed(self) -> bool:
        return len(self.points) == 2

    @property
    def gains(self) -> Gains:
        return ziegler_nichols(self.ku, self.tu)

    @property
    def omega_u(self) -> float:
        return 2.0 * math.pi / self.tu

    def to_dict(self) -> dict[str, float]:
        g = self.gains
        return {"Ku": self.ku, "Tu": self.tu, "Kp": g.kp, "Ti": g.ti, "Td": g.td}


def ziegler_nichols(ku: float, tu: float) -> Gains:
    """Classic Ziegler–Nichols PID: Kp = 0.6·Ku, Ti = Tu/2, Td = Tu/8."""
    if not (ku > 0 and tu > 0 and math.isfinite(ku) and math.isfinite(tu)):
        raise ValueError(f"Ku and Tu must be positive, got Ku={ku!r}, Tu={tu!r}")
    return Gains.standard(0.6 * ku, tu / 2.0, tu / 8.0)


def ultimate_from_relay(d: float, a: float, hysteresis: float = 0.0) -> float:
    """Ku = 4d/(π a), or 4d/(π √(a² − ε²)) with hysteresis ε."""
    if not a > hysteresis:
        raise TuningError(
            f"oscillation amplitude {a:.4g} rad is not above the hysteresis {hysteresis:g} rad"
        )
    return 4.0 * d / (math.pi * math.sqrt(a * a - hysteresis * hysteresis))


def fundamental_amplitude(t: np.ndarray, e: np.ndarray, period: float) -> float:
    """Amplitude √(A² + B²) of the least-squares fit c + A sin ωt + B cos ωt, ω = 2π/period."""
    w = 2.0 * math.pi / period
    basis = np.column_stack([np.sin(w * t), np.cos(w * t), np.ones_like(t)])
    (a, b, _c), *_ = np.linalg.lstsq(basis, e, rcond=None)
    return float(math.hypot(a, b))


def pulse_response(t: np.ndarray, e: np.ndarray, u: np.ndarray, period: float) -> complex:
    """H(e^{jωT}) = −E(ω)/U(ω) at ω = 2π/``period`` from samples spanning whole cycles:
    the plant's response from the command u_k (after sample k) to the heading y_k = r − e_k."""
    t, e, u = (np.asarray(v, dtype=float) for v in (t, e, u))
    rot = np.exp(-2j * math.pi / period * (t - t[0]))
    uw = complex(np.dot(u - u.mean(), rot))
    if uw == 0:
        raise TuningError("the command has no component at the oscillation's frequency")
    return -complex(np.dot(e - e.mean(), rot)) / uw


def cycle_response(
    t: np.ndarray, e: np.ndarray, u: np.ndarray, cycles: list[tuple[int, int]], period: float
) -> complex:
    """The pulse response at 2π/``period`` from whole cycles ``[i0, i1)`` of samples: per
    cycle, then the median of |H| and of its phase, so that a cycle upset by a late or
    lost sample (a busy computer) does not move it."""
    if not cycles:
        raise TuningError("no whole cycle to measure the response on")
    hs = [pulse_response(t[i0:i1], e[i0:i1], u[i0:i1], period) for i0, i1 in cycles]
    mag = float(np.median([abs(h) for h in hs]))
    ph = float(np.median([loop_phase(h) for h in hs]))
    return complex(mag * math.cos(ph), mag * math.sin(ph))


def loop_phase(h: complex) -> float:
    """arg H in (−2π, 0]: a heading loop lags (an integrator, a lag, a delay)."""
    p = math.atan2(h.imag, h.real)
    return p - 2 * math.pi if p > 0 else p


def crossover(a: tuple[float, complex], b: tuple[float, complex]) -> tuple[float, float]:
    """(Ku, Tu) where arg H = −π, interpolated between two (Tu, H) points (linear phase
    in ω, log-linear magnitude in log ω; beyond them, if both lie on one side)."""
    (ta, ha), (tb, hb) = a, b
    wa, wb = 2 * math.pi / ta, 2 * math.pi / tb
    pa, pb = loop_phase(ha), loop_phase(hb)
    if pa == pb or wa == wb:
        raise TuningError("the two cycles give the same phase: cannot interpolate")
    w = wa + (-math.pi - pa) * (wb - wa) / (pb - pa)
    if not w > 0:
        raise TuningError(f"no phase crossover near the cycles of {ta:.3f} s and {tb:.3f} s")
    f = math.log(w / wa) / math.log(wb / wa)
    log_h = math.log(abs(ha)) + f * (math.log(abs(hb)) - math.log(abs(ha)))
    return math.exp(-log_h), 2 * math.pi / w


def up_switches(u: np.ndarray) -> np.ndarray:
    """Indices of the samples where the relay output switched to +d (a cycle's start)."""
    return np.flatnonzero((u[1:] > 0) & (u[:-1] < 0)) + 1


def analyse(
    t: np.ndarray,
    e: np.ndarray,
    u: np.ndarray,
    d: float,
    hysteresis: float = 0.0,
    steady: int | None = None,
    tolerance: float = 0.1,
    consistent: float = 0.7,
) -> RelayResult:
    """Ku, Tu and the cycles from a relay trace (``u[k]`` is the output after sample k).

    Cycles run between relay switches to +d.  The last ``steady`` complete cycles (all
    but the first two when None) are measured, each by its period and the amplitude of
    its fundamental.  They are steady when, for both, the medians of the window's two
    halves agree within ``tolerance`` (no growth, decay or drift) and at least a share
    ``consistent`` of the cycles lie within 2·``tolerance`` of the median (an odd cycle,
    e.g. after a late sample, is allowed); Tu and a are the medians of those cycles.
    """
    t, e, u = (np.asarray(v, dtype=float) for v in (t, e, u))
    up = up_switches(u)
    cycles, fundamentals = [], []
    for i0, i1 in itertools.pairwise(up):
        seg = e[i0:i1]
        hi, lo = float(seg.max()), float(seg.min())
        period = float(t[i1] - t[i0])
        cycles.append(Cycle(float(t[i0]), period, 0.5 * (hi - lo), 0.5 * (hi + lo)))
        fundamentals.append(fundamental_amplitude(t[i0:i1], seg, period))
    n = len(cycles) - 2 if steady is None else steady
    if n < 2 or len(cycles) < n:
        raise TuningError(
            f"the relay produced {len(cycles)} complete cycles; {max(n, 2)} steady ones are "
            "needed (is the robot turning? is the relay amplitude large enough?)"
        )
    last = cycles[-n:]
    measures = {
        "period": np.array([c.period for c in last]),
        "amplitude": np.array(fundamentals[-n:]),
    }
    good = np.ones(n, dtype=bool)
    for name, values in measures.items():
        median = float(np.median(values))
        half = n // 2
        drift = abs(float(np.median(values[half:]) - np.median(values[:half]))) / median
        near = np.abs(values - median) <= 2 * tolerance * median
        if drift > tolerance or near.mean() < consistent:
            raise TuningError(
                f"no steady oscillation: over the last {n} cycles the {name} drifts by "
                f"{drift:.0%} (limit {tolerance:.0%}) and {near.mean():.0%} of the cycles are "
                f"within {2 * tolerance:.0%} of the median (need {consistent:.0%}); try a "
                "larger relay amplitude or some hysteresis"
            )
        good &= near
    tu = float(np.median(measures["period"][good]))
    a = float(np.median(measures["amplitude"][good]))
    ku = ultimate_from_relay(d, a, hysteresis)
    a_peak = float(np.median([c.amplitude for c, g in zip(last, good, strict=True) if g]))
    return RelayResult(ku, tu, a, a_peak, d, hysteresis, tuple(cycles), n, t, e, u, ku, tu)


class Relay:
    """The relay experiment one sample at a time: :meth:`step` takes each sample and
    returns the command to hold until the next, so the relay can run wherever the
    samples arrive (a body's reader thread, with no hand-over to another thread: the
    loop it measures then has the delay of the loop its gains are for).

    When :attr:`done`, :meth:`finish` gives the result (or raises why there is none).
    """

    def __init__(self, settings: RelaySettings = RelaySettings()) -> None:
        self.settings = settings
        self.done = False
        self._ts: list[float] = []
        self._es: list[float] = []
        self._us: list[float] = []
        self._t0: float | None = None
        self._r = 0.0
        self._u = 0.0
        self._switches_up = 0
        self._result: RelayResult | None = None
        self._last_error: TuningError | None = None
        # the square wave that brackets the crossover: its period (s), its start (half a
        # sample before its first sample: its edges fall between samples), the relay
        # cycle's (Tu, H)
        self._probe: tuple[float, float, tuple[float, complex]] | None = None

    def step(self, t: float, y: float) -> float:
        """Sample (time ``t`` s, heading ``y`` rad) in; the relay output u out (0 once done)."""
        if self.done:
            return 0.0
        if not (math.isfinite(t) and math.isfinite(y)):
            self.done = True
            raise TuningError(f"the plant returned a non-finite sample (t={t!r}, y={y!r})")
        s = self.settings
        d, eps = s.amplitude, s.hysteresis
        if self._probe is not None:
            return self._probe_step(t, y)
        if self._t0 is None:
            self._t0 = t
            self._r = y if s.setpoint is None else s.setpoint
            self._u = d if wrap(self._r - y) >= 0 else -d
        e = wrap(self._r - y)
        prev = self._u
        if e > eps:
            self._u = d
        elif e < -eps:
            self._u = -d
        self._ts.append(t)
        self._es.append(e)
        self._us.append(self._u)
        if self._u > 0 > prev:
            self._switches_up += 1
            if self._switches_up > s.settle_cycles + s.cycles:  # − 1 complete cycles so far
                try:
                    self._result = self._analyse(s.consistent)
                except TuningError as err:
                    self._last_error = err  # not steady yet: run on
                else:
                    if self._start_probe():
                        return self._u  # the square wave's first half: +d, as the relay
                    self.done = True
                    return 0.0
        if t - self._t0 > s.max_time:
            self.done = True
            return 0.0
        return self._u

    def _start_probe(self) -> bool:
        """After a steady relay result: start the bracketing square wave if the cycle is
        coarse (module docstring); False when the relay's estimate stands as it is."""
        s, res = self.settings, self._result
        assert res is not None
        ts, es, us = np.array(self._ts), np.array(self._es), np.array(self._us)
        up = up_switches(us)  # the last is this sample
        edges = up[-res.steady - 1 :]
        step = float(np.median(np.diff(ts[edges[0] : edges[-1] + 1])))  # the sample period
        samples = res.tu / step
        if not samples < s.coarse:
            return False
        h = cycle_response(ts, es, us, [(int(i), int(j)) for i, j in itertools.pairwise(edges)],
                           res.tu)  # fmt: skip
        n, phase = round(samples), loop_phase(h)
        # the neighbouring even length: slower past the crossover, faster before it
        m = 2 * (n // 2) + 2 if phase < -math.pi else 2 * ((n + 1) // 2) - 2
        if m < 4:
            return False
        log.info("relay cycle of %d samples, phase %.1f°: bracketing with %d samples",
                 n, math.degrees(phase), m)  # fmt: skip
        self._probe = (m * step, self._ts[-1] - 0.5 * step, (res.tu, h))
        return True

    def _probe_step(self, t: float, y: float) -> float:
        """One sample of the square wave: +d for the first half of each period P, −d for
        the second, timed by the samples' clock (a sample lost on the way does not shift
        it); after ``probe_cycles`` periods, the bracketed result."""
        assert self._probe is not None and self._result is not None
        s = self.settings
        period, start, first = self._probe
        e = wrap(self._r - y)
        phase = (t - start) / period
        self._ts.append(t)
        self._es.append(e)
        if phase < s.probe_cycles:
            u = s.amplitude if phase % 1.0 < 0.5 else -s.amplitude
            self._us.append(u)
            return u
        self._us.append(0.0)
        self.done = True
        ts = np.array(self._ts)
        which = np.floor((ts - start) / period)  # the square wave's cycle of each sample
        cycles = []
        for c in range(2, s.probe_cycles):  # the first two settle the wheels' lag
            idx = np.flatnonzero(which == c)
            if len(idx):
                cycles.append((int(idx[0]), int(idx[-1]) + 1))
        res = self._result
        try:
            second = (period, cycle_response(ts, np.array(self._es), np.array(self._us), cycles,
                                             period))  # fmt: skip
            ku, tu = crossover(first, second)
        except TuningError as err:
            log.warning("%s; the relay's own estimate stands", err)
            return 0.0
        self._result = dataclasses.replace(
            res,
            ku=ku,
            tu=tu,
            ku_relay=res.ku,
            tu_relay=res.tu,
            points=(first, second),
            t=ts,
            e=np.array(self._es),
            u=np.array(self._us),
        )
        return 0.0

    def _analyse(self, consistent: float | None) -> RelayResult:
        s = self.settings
        args = (np.array(self._ts), np.array(self._es), np.array(self._us), s.amplitude)
        if consistent is None:
            return analyse(*args, s.hysteresis, s.cycles, s.tolerance)
        return analyse(*args, s.hysteresis, s.cycles, s.tolerance, consistent)

    def finish(self) -> RelayResult:
        """The measured limit cycle (after :attr:`done`, or now with what there is)."""
        if not self._ts:
            raise TuningError("the relay experiment got no sample")
        log.info(
            "relay: %d samples over %.2f s, %d switches to +d",
            len(self._ts), self._ts[-1] - self._ts[0], self._switches_up,
        )  # fmt: skip
        if self._result is not None:
            return self._result
        if self._last_error is not None:
            raise TuningError(f"{self._last_error} (after {self.settings.max_time:g} s)")
        return self._analyse(None)


def relay_experiment(plant: Plant, settings: RelaySettings = RelaySettings()) -> RelayResult:
    """Run the relay on ``plant`` until the last ``cycles`` cycles are steady (after at
    least ``settle_cycles`` + ``cycles``) or ``max_time`` passes; analyse them.

    The plant is commanded 0 at the end whatever happens.
    """
    relay = Relay(settings)
    try:
        while True:
            t, y = plant.measure()
            u = relay.step(t, y)
            if relay.done:
                break
            plant.apply(u)
    finally:
        plant.apply(0.0)
    return relay.finish()


@dataclass(frozen=True)
class StepMetrics:
    """Overshoot and settling of a step response (from y0 to the target)."""

    overshoot: float  # peak beyond the target, as a fraction of the step (0.25 = 25%)
    settling_time: float  # s after the step until |y − target| stays within band·|step|
    band: float
    settled: bool  # whether it was within the band at the end of the record


def step_metrics(
    t: np.ndarray, y: np.ndarray, target: float, y0: float, band: float = 0.02
) -> StepMetrics:
    """Overshoot and ``band`` settling time of ``y`` (angles, wrapped differences) for a
    step from ``y0`` to ``target`` made at ``t[0]``."""
    t, y = np.asarray(t, dtype=float), np.asarray(y, dtype=float)
    step = wrap(target - y0)
    if step == 0:
        raise ValueError("a step response needs a non-zero step")
    # progress along the step: 0 at y0, 1 at the target (angles wrapped about the target)
    err = np.array([wrap(v - target) for v in y])
    progress = 1.0 + err / step
    overshoot = max(0.0, float(progress.max()) - 1.0)
    outside = np.flatnonzero(np.abs(err) > band * abs(step))
    settled = not (len(outside) and outside[-1] == len(t) - 1)
    if not len(outside):
        settling = 0.0
    elif settled:
        settling = float(t[outside[-1] + 1] - t[0])
    else:
        settling = math.inf
    return StepMetrics(overshoot, settling, band, settled)

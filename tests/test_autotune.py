"""The relay experiment on a simulated integrator + first-order lag + delay plant.

Plant: G(s) = K e^{−Ls} / (s (τ s + 1)) from the relay output to the heading, stepped
exactly (piecewise-constant input) on an explicit dt, the relay reading every step.

References, none of them computed by the code under test:

- the exact relay limit cycle of this plant, worked out in closed form below (period
  and peak amplitude): the measurement must match it;
- the identity a₁ = |G(jω)|·4d/π between the fundamentals of a linear plant's periodic
  output and its square-wave input: Ku from the fundamental must equal 1/|G(jω_osc)|;
- the analytic phase crossover ω_u L + atan(ω_u τ) = π/2, Ku = ω_u √(1 + ω_u²τ²)/K:
  the describing-function estimate must come within 10% (its approximation error).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import brentq

from marabunta.control.autotune import (
    RelaySettings,
    analyse,
    relay_experiment,
    ultimate_from_relay,
    ziegler_nichols,
)
from marabunta.errors import TuningError


class IntegratorLagDelay:
    """ẏ = ρ, ρ̇ = (K·u(t − L) − ρ)/τ, advanced one explicit dt per measure()."""

    def __init__(self, k: float, tau: float, delay: float, dt: float, noise: float = 0.0):
        self.k, self.tau, self.dt = k, tau, dt
        self.y = self.rho = self.t = 0.0
        self.u = 0.0
        self.fifo = [0.0] * round(delay / dt)
        self.rng = np.random.default_rng(1)
        self.noise = noise
        self.applied: list[float] = []

    def apply(self, u: float) -> None:
        self.u = u
        self.applied.append(u)

    def measure(self) -> tuple[float, float]:
        self.fifo.append(self.u)
        target = self.k * self.fifo.pop(0)
        a = math.exp(-self.dt / self.tau)
        self.y += target * self.dt + (self.rho - target) * self.tau * (1.0 - a)
        self.rho = target + (self.rho - target) * a
        self.t += self.dt
        return self.t, self.y + (self.rng.normal(0.0, self.noise) if self.noise else 0.0)


def exact_limit_cycle(k: float, tau: float, delay: float, d: float, eps: float = 0.0):
    """Period and peak amplitude of the symmetric relay limit cycle of K e^{−Ls}/(s(τs+1)).

    The relay (r = 0, e = −y) switches to −d when y rises through ε at t = 0; the plant
    sees it at t = L.  With ρ_L, y_L the state then and H the half period, odd symmetry
    (ρ, y)(L + H) = −(ρ, y)(L) under the constant input −Kd gives
    ρ_L = Kd·tanh(H/2τ) and 2·y_L = Kd·H − (ρ_L + Kd)·τ·(1 − e^{−H/τ}); running the
    previous input +Kd back over [0, L] from y(0) = ε gives
    y_L = ε + Kd·L + (ρ_L − Kd)·τ·(e^{L/τ} − 1).  Solve for H; the peak is where ρ = 0.
    """
    kd = k * d

    def rho_l(h: float) -> float:
        return kd * math.tanh(h / (2 * tau))

    def mismatch(h: float) -> float:
        r = rho_l(h)
        y_sym = 0.5 * (kd * h - (r + kd) * tau * (1 - math.exp(-h / tau)))
        y_back = eps + kd * delay + (r - kd) * tau * math.expm1(delay / tau)
        return y_sym - y_back

    # the input over [0, L] is the previous half's only if H >= L
    h = brentq(mismatch, delay * (1 + 1e-9), 100 * (delay + tau))
    r = rho_l(h)
    y_l = 0.5 * (kd * h - (r + kd) * tau * (1 - math.exp(-h / tau)))
    s = tau * math.log((r + kd) / kd)  # time after L when ρ = 0
    peak = y_l - kd * s + (r + kd) * tau * (1 - math.exp(-s / tau))
    return 2 * h, peak


def phase_crossover(k: float, tau: float, delay: float) -> tuple[float, float]:
    """(Ku, Tu) from arg G(jω_u) = −π: ω_u L + atan(ω_u τ) = π/2, Ku = 1/|G(jω_u)|."""
    w = brentq(lambda w: w * delay + math.atan(w * tau) - math.pi / 2, 1e-9, 1e6)
    return w * math.sqrt(1 + (w * tau) ** 2) / k, 2 * math.pi / w


PLANTS = [  # K, τ, L: delay-dominated to lag-dominated, and the eBot-like loop
    (1.0, 0.1, 0.3),
    (2.0, 0.3, 0.2),
    (1.0, 0.05, 0.055),
]


@pytest.mark.parametrize(("k", "tau", "delay"), PLANTS)
def test_relay_matches_the_exact_limit_cycle(k: float, tau: float, delay: float) -> None:
    d = 1.0
    plant = IntegratorLagDelay(k, tau, delay, dt=0.0005)
    res = relay_experiment(plant, RelaySettings(amplitude=d, setpoint=0.0, max_time=300))
    period, peak = exact_limit_cycle(k, tau, delay, d)
    assert res.tu == pytest.approx(period, rel=0.003)
    assert res.a_peak == pytest.approx(peak, rel=0.003)
    assert len(res.cycles) == 3 + 10 and res.steady == 10
    assert plant.applied[-1] == 0.0  # stopped at the end


@pytest.mark.parametrize(("k", "tau", "delay"), PLANTS)
def test_ku_from_the_fundamental_is_one_over_the_gain_at_the_oscillation(
    k: float, tau: float, delay: float
) -> None:
    res = relay_experiment(
        IntegratorLagDelay(k, tau, delay, dt=0.0005), RelaySettings(setpoint=0.0, max_time=300)
    )
    w = res.omega_u
    gain = k / (w * math.sqrt(1 + (w * tau) ** 2))  # |G(jω)|
    assert res.ku == pytest.approx(1 / gain, rel=0.003)


@pytest.mark.parametrize(("k", "tau", "delay"), PLANTS)
def test_ku_tu_within_10_percent_of_the_phase_crossover(k: float, tau: float, delay: float):
    res = relay_experiment(
        IntegratorLagDelay(k, tau, delay, dt=0.0005), RelaySettings(setpoint=0.0, max_time=300)
    )
    ku, tu = phase_crossover(k, tau, delay)
    assert res.ku == pytest.approx(ku, rel=0.10)
    assert res.tu == pytest.approx(tu, rel=0.10)


def test_hysteresis_against_the_exact_cycle_and_its_correction() -> None:
    k, tau, delay, d, eps = 1.0, 0.1, 0.3, 1.0, 0.03
    res = relay_experiment(
        IntegratorLagDelay(k, tau, delay, dt=0.0005),
        RelaySettings(amplitude=d, hysteresis=eps, setpoint=0.0, max_time=300),
    )
    period, peak = exact_limit_cycle(k, tau, delay, d, eps)
    assert res.tu == pytest.approx(period, rel=0.003)
    assert res.a_peak == pytest.approx(peak, rel=0.003)
    # the corrected Ku = 4d/(π√(a²−ε²)) is the one used, and it stays within 10%
    assert res.ku == pytest.approx(4 * d / (math.pi * math.sqrt(res.a**2 - eps**2)))
    ku, _ = phase_crossover(k, tau, delay)
    assert res.ku == pytest.approx(ku, rel=0.10)


def test_noise_with_hysteresis_does_not_chatter() -> None:
    # σ = 2 mrad of heading noise, ε = 4σ: exactly two switches per cycle, and Ku/Tu
    # within 3% of the noiseless experiment
    k, tau, delay = 1.0, 0.05, 0.055
    clean = relay_experiment(
        IntegratorLagDelay(k, tau, delay, dt=0.001), RelaySettings(hysteresis=0.008, setpoint=0)
    )
    noisy = relay_experiment(
        IntegratorLagDelay(k, tau, delay, dt=0.001, noise=0.002),
        RelaySettings(hysteresis=0.008, setpoint=0),
    )
    switches = np.count_nonzero(np.diff(noisy.u) != 0)
    assert switches == 2 * len(noisy.cycles) + 1 or switches == 2 * len(noisy.cycles) + 2
    assert noisy.ku == pytest.approx(clean.ku, rel=0.03)
    assert noisy.tu == pytest.approx(clean.tu, rel=0.03)


def test_ziegler_nichols_and_ku_formulas_by_hand() -> None:
    g = ziegler_nichols(10.0, 2.0)  # Kp = 6, Ti = 1, Td = 0.25 -> Ki = 6, Kd = 1.5
    assert (g.kp, g.ki, g.kd) == pytest.approx((6.0, 6.0, 1.5))
    assert (g.ti, g.td) == pytest.approx((1.0, 0.25))
    assert ultimate_from_relay(1.0, 0.5) == pytest.approx(4 / (math.pi * 0.5))
    assert ultimate_from_relay(1.0, 0.5, 0.3) == pytest.approx(4 / (math.pi * 0.4))
    with pytest.raises(TuningError, match="not above the hysteresis"):
        ultimate_from_relay(1.0, 0.2, 0.3)
    with pytest.raises(ValueError, match="Ku and Tu must be positive"):
        ziegler_nichols(0.0, 1.0)


def test_result_dict_has_the_five_figures() -> None:
    res = relay_experiment(IntegratorLagDelay(1.0, 0.1, 0.3, dt=0.001), RelaySettings(setpoint=0))
    out = res.to_dict()
    assert set(out) == {"Ku", "Tu", "Kp", "Ti", "Td"}
    assert out["Kp"] == pytest.approx(0.6 * out["Ku"])
    assert out["Ti"] == pytest.approx(out["Tu"] / 2)
    assert out["Td"] == pytest.approx(out["Tu"] / 8)


class Stuck:
    """A robot whose wheels do not move: the heading never changes."""

    def __init__(self) -> None:
        self.t = 0.0
        self.last: float | None = None

    def apply(self, u: float) -> None:
        self.last = u

    def measure(self) -> tuple[float, float]:
        self.t += 0.05
        return self.t, 0.3


def test_no_oscillation_is_a_tuning_error_and_stops_the_plant() -> None:
    plant = Stuck()
    with pytest.raises(TuningError, match="complete cycles"):
        relay_experiment(plant, RelaySettings(max_time=5.0))
    assert plant.last == 0.0


def relay_trace(periods: list[float], dt: float = 0.01):
    """A square relay output with the given cycle periods and, for the error, its integral
    (the triangle an integrating plant would make)."""
    t, u, k = [], [], 0.0
    for period in periods:
        n = round(period / dt)
        for j in range(n):
            t.append(k)
            u.append(1.0 if j < n // 2 else -1.0)
            k += dt
    u_arr = np.array(u)
    e = np.cumsum(u_arr) * dt
    return np.array(t), e - 0.5 * (e.max() + e.min()), u_arr


def test_drifting_or_wild_cycles_are_rejected() -> None:
    # periods growing 10% a cycle: the halves' medians differ by far more than 10%
    t, e, u = relay_trace([1.0 * 1.1**i for i in range(9)])
    with pytest.raises(TuningError, match=r"period drifts by \d+%"):
        analyse(t, e, u, 1.0, steady=6)
    # cycles alternating 1 s and 2 s: none within 20% of the median (1.5 s)
    t, e, u = relay_trace([1.0, 2.0] * 5)
    with pytest.raises(TuningError, match=r"0% of the cycles are within 20%"):
        analyse(t, e, u, 1.0, steady=8)
    # one cycle twice as long (a stall): steady all the same, and the medians ignore it
    t, e, u = relay_trace([1.0, 1.0, 1.0, 2.0, 1.0, 1.0, 1.0, 1.0])
    res = analyse(t, e, u, 1.0, steady=6)
    assert res.tu == pytest.approx(1.0)
    assert res.a_peak == pytest.approx(0.25, rel=0.02)  # the triangle of ±d over 0.5 s
    # a sampled relay's occasional one-sample jitter (a cycle of 9 samples among 8s) is
    # steady enough, and the median period ignores it
    t, e, u = relay_trace([0.40, 0.40, 0.45, 0.40, 0.40, 0.40, 0.40, 0.40], dt=0.05)
    res = analyse(t, e, u, 1.0, steady=6)
    assert res.tu == pytest.approx(0.40)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"amplitude": 0.0}, "relay amplitude d"),
        ({"hysteresis": -0.1}, "hysteresis"),
        ({"cycles": 1}, "cycles >= 2"),
        ({"consistent": 0.0}, "consistent in"),
    ],
)
def test_bad_settings(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        RelaySettings(**kwargs)


def test_step_metrics_of_a_second_order_response() -> None:
    # y = 1 − e^{−ζωt}(cos ω_d t + ζ/√(1−ζ²) sin ω_d t): overshoot e^{−πζ/√(1−ζ²)}; the 2%
    # settling time is the last root of |y − 1| = 0.02, found here on the formula itself
    from marabunta.control.autotune import step_metrics

    zeta, wn = 0.3, 5.0
    wd = wn * math.sqrt(1 - zeta**2)

    def y(t: float) -> float:
        return 1 - math.exp(-zeta * wn * t) * (
            math.cos(wd * t) + zeta / math.sqrt(1 - zeta**2) * math.sin(wd * t)
        )

    t = np.arange(0, 6, 0.0005)
    m = step_metrics(t, np.array([y(v) for v in t]), target=1.0, y0=0.0)
    assert m.overshoot == pytest.approx(math.exp(-math.pi * zeta / math.sqrt(1 - zeta**2)), 1e-4)
    # last crossing of the band: scan the formula backwards from the end for a sign change
    g = [abs(y(v) - 1) - 0.02 for v in t]
    last = max(i for i in range(1, len(t)) if (g[i - 1] > 0) != (g[i] > 0))
    t_s = brentq(lambda v: abs(y(v) - 1) - 0.02, t[last - 1], t[last])
    assert m.settled and m.settling_time == pytest.approx(t_s, abs=0.001)
    # the same response as headings stepping across ±π, from 3.0 to 3.0 + 0.4 (wrapped)
    y0, target = 3.0, wrap_angle(3.4)
    heads = np.array([wrap_angle(y0 + 0.4 * y(v)) for v in t])
    m2 = step_metrics(t, heads, target=target, y0=y0)
    assert m2.overshoot == pytest.approx(m.overshoot, rel=1e-6)
    assert m2.settling_time == pytest.approx(m.settling_time, abs=0.001)
    # a response still outside the band at the end has not settled
    m3 = step_metrics(t[:1000], np.array([y(v) for v in t[:1000]]), 1.0, 0.0)
    assert not m3.settled and math.isinf(m3.settling_time)


def wrap_angle(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


class SampledHeadingLoop:
    """The emulated eBot's loop as its documented model has it (tests/heading_model.py):
    a sample every T; the command decided at sample k acts from t_k + δ to t_{k+1} + δ
    (δ < T) on ρ̇ = (u − ρ)/τ, ẏ = ρ, integrated exactly piece by piece."""

    def __init__(
        self, tau: float, period: float, delta: float, noise: float = 0.0, lose_every: int = 0
    ) -> None:
        self.tau, self.period, self.delta = tau, period, delta
        self.y = self.rho = self.t = 0.0
        self.u = self.u_prev = 0.0
        self.noise = noise
        self.rng = np.random.default_rng(3)
        self.lose_every = lose_every  # every n-th sample is lost: the next comes a T later
        self.n = 0

    def apply(self, u: float) -> None:
        self.u = u

    def _hold(self, u: float, h: float) -> None:
        a = math.exp(-h / self.tau)
        self.y += u * h + (self.rho - u) * self.tau * (1.0 - a)
        self.rho = u + (self.rho - u) * a

    def measure(self) -> tuple[float, float]:
        self.n += 1
        for _ in range(2 if self.lose_every and self.n % self.lose_every == 0 else 1):
            self._hold(self.u_prev, self.delta)
            self._hold(self.u, self.period - self.delta)
            self.u_prev = self.u
            self.t += self.period
        return self.t, self.y + (self.rng.normal(0.0, self.noise) if self.noise else 0.0)


@pytest.mark.parametrize("noise", [0.0, 0.001])
def test_a_sampled_loop_is_bracketed_to_its_crossover(noise: float) -> None:
    """At 20 Hz the relay's cycle is a whole number of samples (8 or 10 here), and which
    one it settles into depends on the delay and on chance; the crossover between them
    moves with the delay.  The bracketed estimate must match the closed-form crossover
    of the sampled loop (heading_model.discrete_crossover, from the pulse transfer
    function) within 2 % at every delay (measured: 0.9 %); the relay's own cycle is off by
    up to 23 % in Ku and 15 % in Tu (δ = 49 ms)."""
    from heading_model import discrete_crossover

    tau, period = 0.05, 0.05
    worst_relay = 0.0
    for delta in (0.030, 0.035, 0.040, 0.045, 0.049):
        res = relay_experiment(
            SampledHeadingLoop(tau, period, delta, noise),
            RelaySettings(amplitude=1.2, setpoint=0.0),
        )
        ku, tu = discrete_crossover(tau, period, delta)
        assert res.bracketed, delta
        assert res.ku == pytest.approx(ku, rel=0.02), delta
        assert res.tu == pytest.approx(tu, rel=0.02), delta
        cycle_samples = res.tu_relay / period
        assert abs(cycle_samples - round(cycle_samples)) < 0.05  # whole samples, as said
        worst_relay = max(worst_relay, abs(res.ku_relay / ku - 1), abs(res.tu_relay / tu - 1))
    assert worst_relay > 0.05  # what the bracketing is for


def test_crossover_interpolates_between_two_points_of_a_known_response() -> None:
    """On H(jω) = e^{−jωL}/(jω(τjω + 1)), two points either side of −π (10 % below and
    12 % above Tu, as 8- and 10-sample cycles lie around it at 20 Hz) give the
    crossover of the closed form ω L + atan(ωτ) = π/2 within 1 %."""
    from marabunta.control.autotune import crossover

    tau, delay = 0.05, 0.055
    ku, tu = phase_crossover(1.0, tau, delay)

    def point(t: float) -> tuple[float, complex]:
        w = 2 * math.pi / t
        return t, complex(np.exp(-1j * w * delay) / (1j * w * (1j * w * tau + 1)))

    got = crossover(point(0.9 * tu), point(1.12 * tu))  # cycles a sample pair apart, as at 20 Hz
    assert got == pytest.approx((ku, tu), rel=0.01)


def test_a_lost_sample_now_and_then_does_not_move_the_bracketed_estimate() -> None:
    """A busy computer loses or queues a sample now and then (one in 23 here, each
    holding the command over two periods): the per-cycle medians keep the estimate within
    3 % of the closed-form crossover."""
    from heading_model import discrete_crossover

    for delta in (0.032, 0.045):
        plant = SampledHeadingLoop(0.05, 0.05, delta, noise=0.0005, lose_every=23)
        res = relay_experiment(plant, RelaySettings(amplitude=1.2, setpoint=0.0))
        ku, tu = discrete_crossover(0.05, 0.05, delta)
        assert res.bracketed, delta
        assert res.ku == pytest.approx(ku, rel=0.03), delta
        assert res.tu == pytest.approx(tu, rel=0.03), delta

"""The emulated eBot's heading loop worked out from its documented model (test reference).

From the firmware's docstring: a turn-rate command reaches the motors after the pure
delay d, the turn rate follows it as a first-order lag τ_w, and the heading integrates
the turn rate: G(s) = e^{−sd} / (s (τ_w s + 1)).  The loop samples the heading every
stream period T and holds each command until the next sample (zero-order hold), so the
command decided at t_k acts from t_k + δ (δ = d + the link's own delay ε) to t_{k+1} + δ.

With the state x = [θ, ρ] (heading, turn rate), ẋ = A x + B u, A = [[0, 1], [0, −1/τ]],
B = [0, 1/τ], and δ < T, one sample period is

    x_{k+1} = Φ(T) x_k + Γ(T − δ) u_k + Φ(T − δ) Γ(δ) u_{k−1}
    Φ(h) = [[1, τ(1 − e^{−h/τ})], [0, e^{−h/τ}]],   Γ(h) = [h − τ(1 − e^{−h/τ}), 1 − e^{−h/τ}]

so the pulse transfer function from u to θ is H(z) = C (zI − Φ)⁻¹ (Γ₁ + Γ₀ z⁻¹) with
C = [1, 0].  The phase crossover is the ω in (0, π/T) where arg H(e^{jωT}) = −π; there
Ku = 1/|H| and Tu = 2π/ω (what a proportional gain Ku would sustain).  The continuous
approximation replaces the hold by a further delay T/2: ω_u(δ + T/2) + atan(ω_u τ) = π/2.
"""

from __future__ import annotations

import cmath
import math

import numpy as np
from scipy.optimize import brentq


def pulse_response(w: float, tau: float, period: float, delta: float) -> complex:
    """H(e^{jωT}) of the sampled loop (closed form above)."""
    if not 0 <= delta < period:
        raise ValueError("the closed form assumes 0 <= δ < T")

    def phi(h: float) -> np.ndarray:
        return np.array([[1.0, tau * -math.expm1(-h / tau)], [0.0, math.exp(-h / tau)]])

    def gamma(h: float) -> np.ndarray:
        return np.array([h + tau * math.expm1(-h / tau), -math.expm1(-h / tau)])

    g1 = gamma(period - delta)
    g0 = phi(period - delta) @ gamma(delta)
    z = cmath.exp(1j * w * period)
    m = np.linalg.inv(z * np.eye(2) - phi(period))
    return complex((m @ (g1 + g0 / z))[0])


def discrete_crossover(tau: float, period: float, delta: float) -> tuple[float, float]:
    """(Ku, Tu) at arg H(e^{jωT}) = −π."""
    ws = np.linspace(1e-3, math.pi / period * 0.999, 4000)
    phase = np.unwrap([cmath.phase(pulse_response(w, tau, period, delta)) for w in ws])
    i = int(np.argmax(phase < -math.pi))  # the grid step where the phase passes −π
    # there −H crosses the positive real axis: its phase changes sign
    w = brentq(
        lambda v: cmath.phase(-pulse_response(v, tau, period, delta)),
        ws[i - 1],
        ws[i],
        xtol=1e-12,
    )
    return 1.0 / abs(pulse_response(w, tau, period, delta)), 2.0 * math.pi / w


def continuous_crossover(tau: float, period: float, delta: float) -> tuple[float, float]:
    """(Ku, Tu) of e^{−s(δ + T/2)}/(s(τs + 1)): ω(δ + T/2) + atan(ωτ) = π/2."""
    lag = delta + period / 2
    w = brentq(lambda v: v * lag + math.atan(v * tau) - math.pi / 2, 1e-9, 1e6)
    return w * math.sqrt(1 + (w * tau) ** 2), 2 * math.pi / w

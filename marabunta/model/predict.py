"""The ring's predicted H²/N for every even degree, from the leader's frequency in Hz.

What ``network: {kind: ring, k: auto}`` maximises (:mod:`marabunta.behaviour.autok`
makes the choice); robot side, numpy only (:mod:`ring_response`, :mod:`phase_lock`).

The experiment's leader frequency f (Hz) maps to the model's dimensionless frequency
as ω = 2πf (1/ω0 + τ): ω0 (rad/s) is the agents' own response rate, which
``marabunta analyse`` fits from runs, and τ the mean age of the information they
act on, :func:`phase_lock.information_age` of the control period ΔT
(docs/experiment-vs-theory.md, sections 2 and 5).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from marabunta.model import phase_lock, ring_response

METRICS = ("lti", "phase")
#: leader periods over which a slipping follower's cos φ is averaged (the paper's runs)
PERIODS = 4

__all__ = [
    "METRICS",
    "PERIODS",
    "model_frequency",
    "ring_h2n_by_degree",
]


def model_frequency(frequency_hz: float, omega0: float, latency: float = 0.0) -> float:
    """ω of the linear model for a leader at ``frequency_hz``: 2πf (1/ω0 + τ).

    With τ = 0 this is 2πf/ω0; the stale information slows the agents to the
    effective rate ω0_eff = ω0 / (1 + ω0 τ).
    """
    return 2.0 * math.pi * frequency_hz * (1.0 / omega0 + latency)


def ring_h2n_by_degree(
    n_followers: int,
    ks: Any,
    frequency_hz: float,
    omega0: float,
    metric: str = "lti",
    latency: float = 0.0,
    periods: float = PERIODS,
) -> NDArray[np.float64]:
    """Predicted H²/N of the ring of ``n_followers`` for every degree k in ``ks``, one batch.

    ``metric`` "lti": the paper's Σ|h_i|²/N at ω = :func:`model_frequency`; "phase":
    Σ H_i²/N with H_i the steady cos of each follower's lag under a rotating leader
    (:func:`phase_lock.phase_locked`), the metric a heading experiment measures.
    The lab's per-run, memoised predictor is
    :func:`marabunta.lab.analysis.compare.predict_h2n`.
    """
    ks_arr = np.atleast_1d(np.asarray(ks, dtype=np.int64))
    x = model_frequency(frequency_hz, omega0, latency)
    if metric == "lti":
        return ring_response.h2_ring_sweep(n_followers, ks_arr, [x])[:, 0] / n_followers
    if metric != "phase":
        raise ValueError(f"metric must be one of {', '.join(METRICS)}, got {metric!r}")
    window = phase_lock.window_in_model_time(periods, frequency_hz, omega0, latency)
    nets = np.stack([ring_response.ring_adjacency(n_followers, int(k)) for k in ks_arr])
    h = phase_lock.phase_locked_batch(nets, 0, x, window)
    return np.einsum("ki,ki->k", h, h) / n_followers

"""Choosing the ring degree from the theory at start-up: ``network: {kind: ring, k: auto}``.

The paper's conclusion put to use: the even ring degree k* that maximises the
collective response for this swarm size and leader frequency.  Robot side, numpy
only (:mod:`ring_response`, :mod:`phase_lock`), so a robot with ``k: auto`` starts as
fast as one with a fixed k.

The experiment's leader frequency f (Hz) maps to the model's dimensionless frequency
as ω = 2πf (1/ω0 + τ): ω0 (rad/s) is the agents' own response rate, which
``marabunta analyse`` fits from runs, and τ the mean age of the information they
act on, :func:`phase_lock.information_age` of the control period ΔT
(docs/experiment-vs-theory.md, sections 2 and 5).
"""

from __future__ import annotations

import logging
import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from marabunta.behaviour import phase_lock, ring_response
from marabunta.schema import Invalid

log = logging.getLogger(__name__)

METRICS = ("lti", "phase")
#: leader periods over which a slipping follower's cos φ is averaged (the paper's runs)
PERIODS = 4

__all__ = [
    "METRICS",
    "choose_ring_k",
    "model_frequency",
    "predicted_h2n",
]


def model_frequency(frequency_hz: float, omega0: float, latency: float = 0.0) -> float:
    """ω of the linear model for a leader at ``frequency_hz``: 2πf (1/ω0 + τ).

    With τ = 0 this is 2πf/ω0; the stale information slows the agents to the
    effective rate ω0_eff = ω0 / (1 + ω0 τ).
    """
    return 2.0 * math.pi * frequency_hz * (1.0 / omega0 + latency)


def predicted_h2n(
    n_followers: int,
    ks: Any,
    frequency_hz: float,
    omega0: float,
    metric: str = "lti",
    latency: float = 0.0,
    periods: float = PERIODS,
) -> NDArray[np.float64]:
    """Predicted H²/N of the ring for every k in ``ks``.

    ``metric`` "lti": the paper's Σ|h_i|²/N at ω = :func:`model_frequency`; "phase":
    Σ H_i²/N with H_i the steady cos of each follower's lag under a rotating leader
    (:func:`phase_lock.phase_locked`), the metric a heading experiment measures.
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


def choose_ring_k(
    n_followers: int,
    frequency_hz: float,
    omega0: float | None,
    metric: str = "lti",
    latency: float = 0.0,
) -> dict[str, Any]:
    """The optimal even ring degree k* for N followers; a dict that the log header records.

    ``latency`` is τ in seconds (the config passes the information age of its control
    period).  Config mistakes raise :class:`~marabunta.schema.Invalid` naming the key.
    The "phase" metric integrates N coupled lags for every degree, a cost that grows
    steeply with N (0.03–0.1 s at N = 10, 1–1.8 s at N = 32 on a loaded 2-core
    machine): the config allows it for small swarms only (``config.AUTO_K_MAX_ROBOTS``).
    """
    if omega0 is None:
        raise Invalid(
            "network.omega0",
            "is required when network.k is auto (the agents' response rate in rad/s; "
            "marabunta analyse fits it from runs)",
        )
    if not frequency_hz > 0:
        raise Invalid("leader.frequency", f"must be > 0 when network.k is auto, got {frequency_hz}")
    ks = np.arange(2, n_followers + 1, 2)
    h2n = predicted_h2n(n_followers, ks, frequency_hz, omega0, metric, latency)
    best = int(ks[int(np.argmax(h2n))])
    choice = {
        "k": best,
        "model": "ring",
        "metric": metric,
        "n_followers": n_followers,
        "frequency_hz": frequency_hz,
        "omega0": omega0,
        "latency": latency,
        "omega_model": model_frequency(frequency_hz, omega0, latency),
        "H2_over_N": {int(k): float(v) for k, v in zip(ks, h2n, strict=True)},
    }
    log.info(
        "k: auto chose k* = %d for N = %d followers, leader %.4g Hz, omega0 = %.4g rad/s, "
        "latency %.3g s (%s)",
        best,
        n_followers,
        frequency_hz,
        omega0,
        latency,
        metric,
    )
    return choice

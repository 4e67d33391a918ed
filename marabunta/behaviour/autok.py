"""Choosing the ring degree from the theory at start-up: ``network: {kind: ring, k: auto}``.

The paper's conclusion put to use: the even ring degree k* that maximises the
collective response for this swarm size and leader frequency.  The prediction is
:func:`marabunta.model.predict.ring_h2n_by_degree` (robot side, numpy only), so a
robot with ``k: auto`` starts as fast as one with a fixed k; this module makes the
decision and records it.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np

from marabunta.model.predict import METRICS, PERIODS, model_frequency, ring_h2n_by_degree
from marabunta.schema import Invalid

log = logging.getLogger(__name__)

__all__ = [
    "METRICS",
    "PERIODS",
    "choose_ring_k",
]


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
    steeply with N: the config allows it for small swarms only
    (``config.AUTO_K_MAX_ROBOTS``).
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
    h2n = ring_h2n_by_degree(n_followers, ks, frequency_hz, omega0, metric, latency)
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

"""Choosing the interaction network from the theory: ``network: {kind: ring, k: auto}``.

The paper's conclusion put to use: the ring degree that maximises the linear
collective response H²(ω) for this swarm size and leader frequency.  The
experiment's frequency f (Hz) maps to the model's dimensionless frequency as
ω = 2πf / ω0, with ω0 the agents' effective response frequency (rad/s), which
``marabunta analyse`` fits from runs (docs/experiment-vs-theory.md).
"""

from __future__ import annotations

import logging
import math
from typing import Any

import numpy as np

from marabunta.schema import Invalid

log = logging.getLogger(__name__)


def model_frequency(frequency_hz: float, omega0: float) -> float:
    """ω in units of ω0 for a leader at ``frequency_hz``: 2πf/ω0."""
    return 2.0 * math.pi * frequency_hz / omega0


def choose_ring_k(
    n_followers: int, frequency_hz: float, omega0: float | None, metric: str = "lti"
) -> dict[str, Any]:
    """The optimal even ring degree k* for N followers; a dict that the log header records.

    ``metric`` "lti" maximises the paper's H²(2πf/ω0); "phase" maximises the predicted
    heading-consensus metric (Σ H_i² with H_i the steady cos of each follower's lag).
    """
    if omega0 is None:
        raise Invalid(
            "network.omega0",
            "is required when network.k is auto (the agents' effective response frequency "
            "in rad/s; marabunta analyse fits it from runs)",
        )
    if not frequency_hz > 0:
        raise Invalid("leader.frequency", f"must be > 0 when network.k is auto, got {frequency_hz}")
    from marabunta.lab.theory import response

    ks = np.arange(2, n_followers + 1, 2)
    omega = model_frequency(frequency_hz, omega0)
    if metric == "phase":
        from marabunta.lab.analysis.compare import predict_h2n

        h2n = np.array([predict_h2n(n_followers, int(k), frequency_hz, omega0) for k in ks])
    else:  # the vectorised sweep: one pass over every k, also for large swarms
        h2n = response.h2_ring_sweep(n_followers, ks, np.array([omega]))[:, 0] / n_followers
    best = int(ks[int(np.argmax(h2n))])
    choice = {
        "k": best,
        "model": "ring",
        "metric": metric,
        "n_followers": n_followers,
        "frequency_hz": frequency_hz,
        "omega0": omega0,
        "omega_model": omega,
        "H2_over_N": {int(k): float(v) for k, v in zip(ks, h2n, strict=True)},
    }
    log.info(
        "k: auto chose k* = %d for N = %d followers, leader %.4g Hz, omega0 = %.4g rad/s",
        best,
        n_followers,
        frequency_hz,
        omega0,
    )
    return choice

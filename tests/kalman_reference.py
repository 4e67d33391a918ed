"""The textbook EKF update, written out in numpy from the localiser's definitions: the
reference that both engines' updates are checked against."""

from __future__ import annotations

import numpy as np

from marabunta.geometry import wrap


def random_prior(seed: int) -> tuple[np.ndarray, np.ndarray]:
    """A prior x (turned near +π) and a random SPD P."""
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(5, 5))
    return np.array([0.3, -0.2, 3.1, 0.12, 0.08]), a @ a.T * 1e-3 + np.eye(5) * 1e-4


def joseph_update(
    x0: np.ndarray, P0: np.ndarray, z: np.ndarray, wheel_base: float, R: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The joint update of z = [ω − b, v_R, v_L], h(x) = H x, in the Joseph form."""
    inv_l = 1.0 / wheel_base
    H = np.array([[0, 0, 0, inv_l, -inv_l], [0, 0, 0, 1, 0], [0, 0, 0, 0, 1]], dtype=float)
    S = H @ P0 @ H.T + R
    K = np.linalg.solve(S, H @ P0).T  # P Hᵀ S⁻¹ (S symmetric)
    x = x0 + K @ (z - H @ x0)
    ikh = np.eye(5) - K @ H
    P = ikh @ P0 @ ikh.T + K @ R @ K.T
    x[2] = wrap(x[2])
    return x, P

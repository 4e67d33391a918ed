#!/usr/bin/env python3
"""Control and localisation costs per tick, and filterpy's import cost: printed, not asserted.

1. ``HeadingPID.update`` (explicit dt): µs per call.
2. One EKF step (predict with the command delay + update from gyro and encoders), as the
   ``ebot`` body runs it on every stream sample: ``Localiser.step`` with filterpy, beside
   the same equations in plain numpy (the named alternative: what filterpy's generality
   costs per step).
3. Start-up: a fresh interpreter importing ``marabunta.localisation.kalman`` (filterpy,
   which pulls in scipy) minus one importing what it needs without filterpy (numpy and
   marabunta's ground floor); median of ``--runs`` fresh interpreters.

    python3 bench/bench_control.py [-n STEPS] [--runs N]
"""

from __future__ import annotations

import argparse
import math
import statistics
import subprocess
import sys
import time
from collections.abc import Callable

import numpy as np

from marabunta.control.pid import Gains, HeadingPID
from marabunta.geometry import wrap
from marabunta.localisation.kalman import DiffDriveEKF, KalmanOptions, Localiser


def per_call_us(fn: Callable[[int], object], n: int, repeat: int = 5) -> float:
    """Best of ``repeat`` runs of ``fn(i)`` for i in range(n), in µs per call."""
    best = math.inf
    for _ in range(repeat):
        start = time.perf_counter_ns()
        for i in range(n):
            fn(i)
        best = min(best, (time.perf_counter_ns() - start) / n / 1000)
    return best


class NumpyEKF:
    """The localiser's EKF step written out in numpy (no filterpy): the same f, F, Q, H, R
    and Joseph-form update, for the cost comparison only."""

    def __init__(self, o: KalmanOptions) -> None:
        self.ref = DiffDriveEKF(o)  # borrows the transition f and its Jacobian F
        self.x = self.ref.kf.x.copy()
        self.P = self.ref.kf.P.copy()
        self.H, self.R, self.q = self.ref.H, self.ref.R, self.ref._q
        self.eye = np.eye(5)

    def step(self, dt: float, z: np.ndarray, command: tuple[float, float]) -> None:
        ref = self.ref
        h1 = ref.options.command_delay
        x, F1 = ref._transition(self.x, h1, ref._active)
        x, F2 = ref._transition(x, dt - h1, command)
        ref._active = command
        F = F2 @ F1
        P = F @ self.P @ F.T + np.diag(self.q * dt)
        H, R = self.H, self.R
        S = H @ P @ H.T + R
        K = P @ H.T @ np.linalg.inv(S)
        x = x + K @ (z - H @ x)
        x[2] = wrap(float(x[2]))
        ikh = self.eye - K @ H
        P = ikh @ P @ ikh.T + K @ R @ K.T
        self.x, self.P = x, 0.5 * (P + P.T)


def import_seconds(code: str, runs: int) -> float:
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-c", code], check=True)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("-n", type=int, default=5000, help="calls per timed run")
    parser.add_argument("--runs", type=int, default=5, help="fresh interpreters per import")
    args = parser.parse_args()
    n = args.n
    rng = np.random.default_rng(0)

    pid = HeadingPID(Gains.standard(12.0, 0.2, 0.05), output_limits=(-4.0, 4.0))
    ys = rng.uniform(-math.pi, math.pi, n)
    pid_us = per_call_us(lambda i: pid.update(0.3, ys[i], dt=0.05), n)

    opts = KalmanOptions()
    loc = Localiser(opts)
    for _ in range(opts.bias_samples):
        loc.step(0.05, 0.02, 0.0, 0.0)
    zs = rng.normal(0.0, 0.05, (n, 3)) + np.array([1.0, 0.15, 0.05])
    cmd = (0.15, 0.05)
    ekf_us = per_call_us(lambda i: loc.step(0.05, *zs[i], command=cmd), n)
    plain = NumpyEKF(opts)
    numpy_us = per_call_us(lambda i: plain.step(0.05, zs[i], cmd), n)

    base = "import numpy, marabunta.geometry, marabunta.schema"
    t_base = import_seconds(base, args.runs)
    t_kalman = import_seconds("import marabunta.localisation.kalman", args.runs)
    t_stack = import_seconds("import filterpy.kalman", args.runs)

    print(f"per tick (best of 5 × {n} calls):")
    print(f"  HeadingPID.update                      {pid_us:8.2f} µs")
    print(f"  Localiser.step (filterpy EKF)          {ekf_us:8.2f} µs")
    print(f"  the same step in plain numpy           {numpy_us:8.2f} µs"
          f"   (filterpy / numpy = {ekf_us / numpy_us:.2f})")  # fmt: skip
    print(f"  a 20 Hz stream: {20 * (ekf_us + pid_us) / 1e4:.3f}% of one core")
    print(f"start-up (median of {args.runs} fresh interpreters):")
    print(f"  numpy + marabunta ground floor         {t_base:8.3f} s")
    print(f"  + marabunta.localisation.kalman        {t_kalman:8.3f} s"
          f"   (filterpy and scipy add {t_kalman - t_base:.3f} s)")  # fmt: skip
    print(f"  (python -c 'import filterpy.kalman'    {t_stack:8.3f} s)")


if __name__ == "__main__":
    main()

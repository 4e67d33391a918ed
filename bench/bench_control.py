#!/usr/bin/env python3
"""Control and localisation costs per tick, and filterpy's import cost: printed, not asserted.

1. ``HeadingPID.update`` (explicit dt): µs per call.
2. One EKF step (predict with the command delay + update from gyro and encoders), as the
   ``ebot`` body runs it on every stream sample: ``Localiser.step`` with filterpy, beside
   the same equations in plain numpy (what filterpy's generality costs per step) and the
   ``structured`` engine; back to back, and after 50 ms sleeps as at the stream's rate
   (the named alternative of the structured engine: the filterpy engine).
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
from dataclasses import replace

import machine
import numpy as np

from marabunta.control.pid import Gains, HeadingPID
from marabunta.geometry import wrap
from marabunta.localisation.kalman import DiffDriveEKF, jacobian_matrix
from marabunta.localisation.localiser import KalmanOptions, Localiser
from marabunta.localisation.model import transition


class NumpyEKF:
    """The localiser's EKF step written out in numpy (no filterpy): the same f, F, Q, H, R
    and Joseph-form update, for the cost comparison only."""

    def __init__(self, o: KalmanOptions) -> None:
        ref = DiffDriveEKF(o)
        self.o = o
        self.x = ref.kf.x.copy()
        self.P = ref.kf.P.copy()
        self.H, self.R, self.q = ref.H, ref.R, ref._q
        self.eye = np.eye(5)
        self.active = (0.0, 0.0)

    def step(self, dt: float, z: np.ndarray, command: tuple[float, float]) -> None:
        h1 = self.o.command_delay
        x, j1 = transition(tuple(self.x), h1, self.active, self.o)
        x, j2 = transition(x, dt - h1, command, self.o)
        self.active = command
        F = jacobian_matrix(j2) @ jacobian_matrix(j1)
        P = F @ self.P @ F.T + np.diag(self.q * dt)
        H, R = self.H, self.R
        S = H @ P @ H.T + R
        K = P @ H.T @ np.linalg.inv(S)
        xa = np.array(x)
        xa = xa + K @ (z - H @ xa)
        xa[2] = wrap(float(xa[2]))
        ikh = self.eye - K @ H
        P = ikh @ P @ ikh.T + K @ R @ K.T
        self.x, self.P = xa, 0.5 * (P + P.T)


def cold_us(steps: dict[str, Callable[[int], object]], n: int, pause: float) -> dict[str, float]:
    """Median thread CPU (µs) of each step after a ``pause`` s sleep, interleaved: how a
    step costs at the stream's real rate, where this machine's caches have gone cold."""
    out: dict[str, list[float]] = {name: [] for name in steps}
    for i in range(n):
        for name, fn in steps.items():
            time.sleep(pause)
            t = time.thread_time_ns()
            fn(i)
            out[name].append((time.thread_time_ns() - t) / 1e3)
    return {name: statistics.median(v) for name, v in out.items()}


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
    parser.add_argument("--cold", type=int, default=100, help="steps timed after a sleep")
    args = parser.parse_args()
    print(machine.describe())
    n = args.n
    rng = np.random.default_rng(0)

    pid = HeadingPID(Gains.standard(12.0, 0.2, 0.05), output_limits=(-4.0, 4.0))
    ys = rng.uniform(-math.pi, math.pi, n)
    pid_us = machine.per_call_us(lambda i: pid.update(0.3, ys[i], dt=0.05), n)

    opts = KalmanOptions(engine="filterpy")  # named: the default is the structured one
    loc = Localiser(opts)
    for _ in range(opts.bias_samples):
        loc.step(0.05, 0.02, 0.0, 0.0)
    zs = rng.normal(0.0, 0.05, (n, 3)) + np.array([1.0, 0.15, 0.05])
    cmd = (0.15, 0.05)
    ekf_us = machine.per_call_us(lambda i: loc.step(0.05, *zs[i], command=cmd), n)
    plain = NumpyEKF(opts)
    numpy_us = machine.per_call_us(lambda i: plain.step(0.05, zs[i], cmd), n)
    fast = Localiser(replace(opts, engine="structured"))
    for _ in range(opts.bias_samples):
        fast.step(0.05, 0.02, 0.0, 0.0)
    fast_us = machine.per_call_us(lambda i: fast.step(0.05, *zs[i], command=cmd), n)
    cold = cold_us(
        {
            "filterpy": lambda i: loc.step(0.05, *zs[i % n], command=cmd),
            "structured": lambda i: fast.step(0.05, *zs[i % n], command=cmd),
        },
        args.cold,
        0.05,
    )

    base = "import numpy, marabunta.geometry, marabunta.schema"
    t_base = import_seconds(base, args.runs)
    t_kalman = import_seconds("import marabunta.localisation.kalman", args.runs)
    t_stack = import_seconds("import filterpy.kalman", args.runs)

    print(f"per tick (best of 5 × {n} calls):")
    print(f"  HeadingPID.update                      {pid_us:8.2f} µs")
    print(f"  Localiser.step (filterpy EKF)          {ekf_us:8.2f} µs")
    print(f"  the same step in plain numpy           {numpy_us:8.2f} µs"
          f"   (filterpy / numpy = {ekf_us / numpy_us:.2f})")  # fmt: skip
    print(f"  Localiser.step (structured engine)     {fast_us:8.2f} µs"
          f"   (filterpy / structured = {ekf_us / fast_us:.2f})")  # fmt: skip
    print(f"  a 20 Hz stream: {20 * (ekf_us + pid_us) / 1e4:.3f}% of one core (filterpy)")
    print(f"after 50 ms sleeps, as at the stream's rate (median thread CPU of {args.cold}):")
    print(f"  Localiser.step (filterpy EKF)          {cold['filterpy']:8.2f} µs")
    print(f"  Localiser.step (structured engine)     {cold['structured']:8.2f} µs"
          f"   (filterpy / structured = {cold['filterpy'] / cold['structured']:.2f})")  # fmt: skip
    print(f"start-up (median of {args.runs} fresh interpreters):")
    print(f"  numpy + marabunta ground floor         {t_base:8.3f} s")
    print(f"  + marabunta.localisation.kalman        {t_kalman:8.3f} s"
          f"   (filterpy and scipy add {t_kalman - t_base:.3f} s)")  # fmt: skip
    print(f"  (python -c 'import filterpy.kalman'    {t_stack:8.3f} s)")


if __name__ == "__main__":
    main()

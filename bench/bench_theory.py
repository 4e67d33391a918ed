"""Benchmark of the Figure 1 sweep: ring of N = 2048 followers, every even k, 200 ω.

    python bench/bench_theory.py [--n 2048] [--points 200] [--dense-samples 3]
                                 [--control-samples 3] [--repeat 3]

Times in one run:

- the fast path, :func:`h2_ring_sweep` (closed form, blocked over k), whole sweep;
- the dense reference, one complex LU solve per (k, ω), on a random sample of
  points, extrapolated to the whole sweep;
- python-control (``control.ss(W_F, W_L, I, 0)`` evaluated at ``iω``) on a sample,
  extrapolated the same way (the state-space construction is charged once per k);

and prints the speed-up ratios and the agreement on the sampled points.  No asserts.
"""

from __future__ import annotations

import argparse
import platform
import time

import numpy as np

from marabunta.lab.theory import consensus_matrix, h2_dense, h2_ring_sweep, ring


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--n", type=int, default=2048)
    parser.add_argument("--points", type=int, default=200)
    parser.add_argument("--dense-samples", type=int, default=3)
    parser.add_argument("--control-samples", type=int, default=3)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    n = args.n
    ks = np.arange(2, n + 1, 2)
    omega = np.logspace(-4, 1, args.points)
    work = ks.size * omega.size
    rng = np.random.default_rng(args.seed)
    print(f"Figure 1 sweep: ring N = {n}, {ks.size} even k, {omega.size} omega in [1e-4, 10]")
    print(f"  {work:,} (k, omega) points; {platform.processor() or platform.machine()}")

    # -- fast path ---------------------------------------------------------------
    times = []
    for _ in range(max(1, args.repeat)):
        t0 = time.perf_counter()
        fast = h2_ring_sweep(n, ks, omega)
        times.append(time.perf_counter() - t0)
    t_fast = min(times)
    print(
        f"fast path (h2_ring_sweep): {t_fast:.3f} s whole sweep (best of {len(times)}, "
        f"median {np.median(times):.3f} s), {1e9 * t_fast / work:.1f} ns per point"
    )

    # -- dense reference ---------------------------------------------------------
    sample = [(int(rng.choice(ks)), float(rng.choice(omega))) for _ in range(args.dense_samples)]
    t_dense = []
    err = []
    for k, w in sample:
        a = ring(n, k)
        t0 = time.perf_counter()
        ref = float(h2_dense(a, w))
        t_dense.append(time.perf_counter() - t0)
        got = fast[int(np.flatnonzero(ks == k)[0]), int(np.flatnonzero(omega == w)[0])]
        err.append(abs(got - ref) / ref)
    per_dense = float(np.mean(t_dense))
    est_dense = per_dense * work
    print(
        f"dense reference: {per_dense:.3f} s per point over {len(sample)} samples "
        f"-> {est_dense:,.0f} s (~{est_dense / 86400:.1f} days) for the sweep"
    )
    print(f"  max relative difference fast vs dense on the samples: {max(err):.2e}")

    # -- python-control ----------------------------------------------------------
    try:
        import control
    except ImportError:
        control = None
        print("python-control: not installed, skipped")
    est_control = float("nan")
    if control is not None:
        t_build = []
        t_eval = []
        err_c = []
        for _ in range(args.control_samples):
            k, w = int(rng.choice(ks)), float(rng.choice(omega))
            wm = consensus_matrix(ring(n, k))
            t0 = time.perf_counter()
            sys_ = control.ss(wm[1:, 1:], wm[1:, [0]], np.eye(n), np.zeros((n, 1)))
            t1 = time.perf_counter()
            resp = sys_(1j * np.array([w]))
            t2 = time.perf_counter()
            t_build.append(t1 - t0)
            t_eval.append(t2 - t1)
            h2c = float((np.abs(resp[:, 0, 0]) ** 2).sum())
            got = fast[int(np.flatnonzero(ks == k)[0]), int(np.flatnonzero(omega == w)[0])]
            err_c.append(abs(got - h2c) / h2c)
        per_eval = float(np.mean(t_eval))
        per_build = float(np.mean(t_build))
        est_control = per_eval * work + per_build * ks.size
        print(
            f"python-control {control.__version__}: {per_eval:.3f} s per omega "
            f"+ {per_build:.3f} s per state space, {args.control_samples} samples "
            f"-> {est_control:,.0f} s (~{est_control / 86400:.1f} days) for the sweep"
        )
        print(f"  max relative difference fast vs python-control: {max(err_c):.2e}")

    # -- summary -----------------------------------------------------------------
    print("summary:")
    print(f"  fast            {t_fast:12.3f} s")
    print(f"  dense (est.)    {est_dense:12.0f} s   speed-up x{est_dense / t_fast:,.0f}")
    if control is not None:
        print(f"  control (est.)  {est_control:12.0f} s   speed-up x{est_control / t_fast:,.0f}")


if __name__ == "__main__":
    main()

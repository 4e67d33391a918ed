"""Benchmarks of the theory engine: they print figures and assert nothing.

    python bench/bench_theory.py [--n 2048] [--points 200] [--dense-samples 3]
                                 [--control-ks 1] [--single-samples 3] [--repeat 3]
                                 [--mesh-sides 32 48 64] [--skip-control]

1. The Figure 1 sweep, ring of N = 2048 followers, every even k, 200 ω:

   - the fast path, :func:`h2_ring_sweep` (closed form, blocked over k), whole sweep;
   - the dense reference, one complex LU solve per (k, ω), on a random sample of
     points, extrapolated to the whole sweep;
   - python-control used normally: one ``control.ss(W_F, W_L, I, 0)`` per k and one
     ``frequency_response`` call over all 200 ω, on ``--control-ks`` random degrees,
     extrapolated to the 1024 degrees;
   - python-control called one ω at a time (``sys(1j·ω)``), on a sample, for the
     ratio between the two ways of calling it;

   with the speed-up ratios and the agreement on the sampled points.
2. The largest ring case of issue 6: k = N = 65,536 (all-to-all), its time and the
   peak memory traced by ``tracemalloc`` (a dense spectrum would be 8 GiB).
3. The mesh k* sweep (every valid degree, 200 ω) for L × L tori: the current running
   orbit sum against the former method, which recomputed every orbit sum for each
   block of 16 degrees (reproduced here as ``mesh_mu_recomputed``).
"""

from __future__ import annotations

import argparse
import os
import platform
import time
import tracemalloc

import numpy as np

from marabunta.lab.theory import consensus_matrix, graphs, h2_dense, h2_ring_sweep, response, ring


def best_of(fn, repeat: int) -> tuple[float, float, object]:
    times, out = [], None
    for _ in range(max(1, repeat)):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return min(times), float(np.median(times)), out


def state_space(control, n: int, k: int):
    w = consensus_matrix(ring(n, k))
    return control.ss(w[1:, 1:], w[1:, [0]], np.eye(n), np.zeros((n, 1)))


def ring_sweep(args: argparse.Namespace, rng: np.random.Generator) -> None:
    n = args.n
    ks = np.arange(2, n + 1, 2)
    omega = np.logspace(-4, 1, args.points)
    work = ks.size * omega.size
    print(f"1. Figure 1 sweep: ring N = {n}, {ks.size} even k, {omega.size} omega in [1e-4, 10]")
    print(f"   {work:,} (k, omega) points")

    t_fast, med, fast = best_of(lambda: h2_ring_sweep(n, ks, omega), args.repeat)
    print(
        f"   fast path (h2_ring_sweep): {t_fast:.3f} s whole sweep (best of {args.repeat}, "
        f"median {med:.3f} s), {1e9 * t_fast / work:.1f} ns per point"
    )

    def fast_at(k: int, w: np.ndarray) -> np.ndarray:
        i = int(np.flatnonzero(ks == k)[0])
        return fast[i, np.searchsorted(omega, w)]

    sample = [(int(rng.choice(ks)), float(rng.choice(omega))) for _ in range(args.dense_samples)]
    t_dense, err = [], []
    for k, w in sample:
        a = ring(n, k)
        t0 = time.perf_counter()
        ref = float(h2_dense(a, w))
        t_dense.append(time.perf_counter() - t0)
        err.append(abs(fast_at(k, np.array([w]))[0] - ref) / ref)
    est_dense = float(np.mean(t_dense)) * work
    print(
        f"   dense reference: {np.mean(t_dense):.3f} s per point over {len(sample)} samples "
        f"-> {est_dense:,.0f} s (~{est_dense / 86400:.1f} days); max rel. diff {max(err):.1e}"
    )

    est_normal = est_single = float("nan")
    control = None
    if not args.skip_control:
        try:
            import control
        except ImportError:
            print("   python-control: not installed, skipped")
    if control is not None:
        try:
            import slycot  # noqa: F401

            engine = "with slycot (Laub's method)"
        except ImportError:
            engine = "without slycot (one dense solve per omega)"
        per_k, err_c = [], []
        for k in rng.choice(ks, size=args.control_ks, replace=False):
            t0 = time.perf_counter()
            sys_ = state_space(control, n, int(k))
            resp = control.frequency_response(sys_, omega, squeeze=False)
            per_k.append(time.perf_counter() - t0)
            h2c = (resp.magnitude[:, 0, :] ** 2).sum(axis=0)  # omega is sorted already
            ref = fast_at(int(k), resp.omega)
            err_c.append(float(np.max(np.abs(h2c - ref) / ref)))
        est_normal = float(np.mean(per_k)) * ks.size
        print(
            f"   python-control {control.__version__} {engine}, used normally "
            f"(ss + one frequency_response over {omega.size} omega per k): "
            f"{np.mean(per_k):.1f} s per k over {len(per_k)} k -> {est_normal:,.0f} s "
            f"(~{est_normal / 86400:.1f} days); max rel. diff {max(err_c):.1e}"
        )
        t_single = []
        for _ in range(args.single_samples):
            k, w = int(rng.choice(ks)), float(rng.choice(omega))
            sys_ = state_space(control, n, k)
            t0 = time.perf_counter()
            sys_(1j * np.array([w]))
            t_single.append(time.perf_counter() - t0)
        est_single = float(np.mean(t_single)) * work
        print(
            f"   python-control one omega per call (sys(1j*w)): {np.mean(t_single):.3f} s per "
            f"point over {len(t_single)} samples -> {est_single:,.0f} s; "
            f"used normally it is x{est_single / est_normal:.2f} faster than that"
        )
    print("   summary:")
    print(f"     fast                     {t_fast:12.3f} s")
    print(
        f"     dense (est.)             {est_dense:12.0f} s   fast path x{est_dense / t_fast:,.0f}"
    )
    if control is not None:
        print(
            f"     python-control (est.)    {est_normal:12.0f} s   fast path "
            f"x{est_normal / t_fast:,.0f}"
        )
        print(
            f"     control, one omega/call  {est_single:12.0f} s   fast path "
            f"x{est_single / t_fast:,.0f}"
        )


def large_ring() -> None:
    n = 65_536
    om = np.array([1e-5, 1e-3, 0.1])
    for k in (n, 2, 2048):
        tracemalloc.start()
        t0 = time.perf_counter()
        h = response.h2_ring(n, k, om)
        dt = time.perf_counter() - t0
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        note = ""
        if k == n:
            diff = float(np.max(np.abs(h / (n / (1 + (n * om) ** 2)) - 1)))
            note = f"; against N/(1 + (N w)^2): rel. diff {diff:.1e}"
        print(
            f"2. ring N = {n:,}, k = {k:,}, {om.size} omega: {dt * 1e3:.1f} ms, "
            f"peak traced memory {peak / 2**20:.1f} MiB{note}"
        )


def mesh_mu_recomputed(n_agents: int, ks: np.ndarray) -> np.ndarray:
    """The former method: for every block of degrees, the orbit sums from the first orbit."""
    side = graphs.mesh_side(n_agents)
    m1, m2 = np.divmod(np.arange(n_agents), side)
    out = np.empty((ks.size, n_agents))
    for start in range(0, ks.size, 16):
        kb = ks[start : start + 16]
        proper = kb != n_agents - 1
        j_max = int(kb[proper].max()) // 4 if proper.any() else 0
        if j_max:
            offs = graphs.mesh_orbits(side).offsets[:j_max]
            phase = (np.outer(offs[..., 0].ravel(), m1) + np.outer(offs[..., 1].ravel(), m2)) % side
            s = np.sin(np.pi * phase / side)
            cum = np.cumsum((s * s).reshape(j_max, 4, n_agents).sum(axis=1), axis=0)
        for row, k in enumerate(kb):
            if k == n_agents - 1:
                out[start + row] = -(1.0 + 1.0 / (n_agents - 1))
                out[start + row, 0] = 0.0
            else:
                out[start + row] = -(2.0 / k) * cum[k // 4 - 1]
    return out


def mesh_sweep(sides: list[int], repeat: int) -> None:
    omega = np.logspace(-4, 1, 200)
    print("3. mesh k* sweep, every valid degree, 200 omega")
    print("   L    N+1  degrees  spectra: before   after   |  whole sweep: before    after")
    for side in sides:
        m = side * side
        ks = graphs.model_ks("mesh", m - 1)

        def after(m: int = m, ks: np.ndarray = ks) -> np.ndarray:
            out = np.empty((ks.size, m))
            for idx, mu in graphs.mesh_mu_blocks(m, ks):
                out[idx] = mu
            return out

        t_before, _, ref = best_of(lambda: mesh_mu_recomputed(m, ks), repeat)  # noqa: B023
        t_after, _, new = best_of(after, repeat)
        t_sweep, _, _ = best_of(lambda: response.h2_mesh_sweep(m - 1, ks, omega), 1)  # noqa: B023
        diff = float(np.max(np.abs(new - ref)))
        whole_before = t_sweep - t_after + t_before  # the evaluation part is unchanged
        print(
            f"   {side:<4} {m:>5} {ks.size:>8}   {t_before:8.3f} s {t_after:7.3f} s"
            f"  |  {whole_before:12.2f} s {t_sweep:7.2f} s   (spectra x{t_before / t_after:.0f},"
            f" max |diff| {diff:.1e})"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--n", type=int, default=2048)
    parser.add_argument("--points", type=int, default=200)
    parser.add_argument("--dense-samples", type=int, default=3)
    parser.add_argument("--control-ks", type=int, default=1)
    parser.add_argument("--single-samples", type=int, default=3)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--mesh-sides", type=int, nargs="*", default=[32, 48, 64])
    parser.add_argument("--skip-control", action="store_true")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    print(
        f"machine: {os.cpu_count()} cores ({platform.processor() or platform.machine()}), "
        f"load {os.getloadavg()[0]:.1f}"
    )
    ring_sweep(args, np.random.default_rng(args.seed))
    large_ring()
    mesh_sweep(args.mesh_sides, args.repeat)
    print(f"load at the end {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()

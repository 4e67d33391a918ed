#!/usr/bin/env python3
"""What ``network: {k: adaptive}`` costs a robot: it prints, asserts nothing.

Per tick, in the same run and with the same fresh neighbours (k = 10, then k = 2, of an
11-robot swarm turning at 0.07 Hz):

- the adaptive step (:class:`~marabunta.behaviour.adaptive.RateEstimator` observe and
  rate over every robot heard, the ten others whatever k, with the body's jump check,
  then :class:`~marabunta.behaviour.adaptive.DegreeSwitch` update), against
- the heading-consensus step itself (:class:`~marabunta.behaviour.HeadingConsensus`),
  the alternative named in the ratio.

Once, at start-up: the band table k*(f) (:func:`~marabunta.behaviour.adaptive.ring_k_bands`,
phase metric) against one ``k: auto`` choice with the same metric
(:func:`~marabunta.behaviour.autok.choose_ring_k`), for the ``sim`` and ``ebot`` ω0.

    python3 bench/bench_adaptive.py [--ticks 20000]
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import machine

from marabunta.behaviour import HeadingConsensus
from marabunta.behaviour.adaptive import DegreeSwitch, RateEstimator, ring_k_bands
from marabunta.behaviour.autok import choose_ring_k
from marabunta.behaviour.network import ring_neighbours
from marabunta.geometry import Pose
from marabunta.model.phase_lock import information_age

PERIOD = 0.1
F = 0.07
TAU = information_age(PERIOD)


def fresh_states(k: int) -> list[dict[int, Pose]]:
    """One dict of fresh neighbour poses per tick, precomputed (robot 5's ring of ``k``)."""
    nbrs = sorted(ring_neighbours(range(11), 5, k))
    out = []
    for n in range(1000):
        t = n * PERIOD
        out.append({
            j: Pose(0.0, 0.0, math.remainder(2 * math.pi * F * t - 0.3 * j, 2 * math.pi))
            for j in nbrs
        })  # fmt: skip
    return out


def per_tick(k: int, ticks: int) -> tuple[float, float]:
    """(adaptive step, consensus step) in µs per tick, best of 5 each, interleaved."""
    states = fresh_states(k)
    heard = fresh_states(10)  # the estimator observes every robot heard, not the ring
    bands = ring_k_bands(10, 6.49, TAU, "phase")
    consensus = HeadingConsensus(states[0].keys(), 0.05)
    own = Pose(0.0, 0.0, 0.0)
    est = RateEstimator(8.0, PERIOD, range(11), max_rate=6.0)  # the sim body's wheels
    rule = DegreeSwitch(bands, k, 0.1, 2.0, 20.0)
    m = len(states)

    def adaptive(i: int) -> None:
        t = i * PERIOD
        fresh = heard[i % len(heard)]
        est.observe(t, {j: p.heading for j, p in fresh.items()})
        rule.update(t, est.rate(t))

    def consensus_step(i: int) -> None:
        consensus.step(i * PERIOD, own, states[i % m])

    a = c = math.inf
    for _ in range(5):
        a = min(a, machine.per_call_us(adaptive, ticks // 5, repeat=1))
        c = min(c, machine.per_call_us(consensus_step, ticks // 5, repeat=1))
    return a, c


def startup(omega0: float, repeat: int = 3) -> tuple[float, float, int]:
    """(band table s, one k: auto phase choice s, bands), medians of ``repeat``."""
    table, auto = [], []
    bands = ()
    for _ in range(repeat):
        t = time.perf_counter()
        bands = ring_k_bands.__wrapped__(10, omega0, TAU, "phase")
        table.append(time.perf_counter() - t)
        t = time.perf_counter()
        choose_ring_k(10, F, omega0, "phase", TAU)
        auto.append(time.perf_counter() - t)
    return statistics.median(table), statistics.median(auto), len(bands)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--ticks", type=int, default=20_000)
    args = parser.parse_args()
    print(machine.describe())
    print("per tick (µs, best of 5)   adaptive step   consensus step   ratio")
    for k in (10, 2):
        a, c = per_tick(k, args.ticks)
        print(f"  k = {k:<2} fresh neighbours  {a:10.1f}   {c:14.1f}   {a / c:5.1f}x")
    print("start-up (s, median of 3)  band table   one k: auto (phase)   ratio   bands")
    for name, w0 in (("sim", 6.49), ("ebot", 22.4)):
        table, auto, n = startup(w0)
        print(
            f"  {name:<4} ω0 = {w0:<5}        {table:8.2f}   {auto:19.2f}   "
            f"{table / auto:5.1f}x   {n}"
        )
    print(machine.describe())


if __name__ == "__main__":
    main()

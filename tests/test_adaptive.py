"""``network: {k: adaptive}``: the estimator, the band table, the hysteresis, the config and
the rewiring of a robot on real UDP sockets, against independent references.

* f̂ against synthetic headings of a known frequency (the leader's θ = 2πft, seeded noise);
* the band table against the lab's own phase-locking prediction
  (:func:`marabunta.lab.analysis.compare.predict_h2n`, scipy's integrator), scanned;
* a step of the leader's frequency: one switch, within a bounded delay, to the degree the
  lab's prediction gives for the new frequency;
* a noisy constant leader at a band edge over a long virtual run: no switch (and, without
  the hysteresis, the same signal does flap: the test can fail);
* a follower's :class:`RobotRuntime` on per-sender multicast groups: after its switch the
  kernel delivers exactly the new neighbours' frames.
"""

from __future__ import annotations

import math
import random
import socket
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import base_config, run_cli

from marabunta import config
from marabunta.behaviour.adaptive import (
    DegreeSwitch,
    RateEstimator,
    band_k,
    ring_k_bands,
)
from marabunta.body import open_body
from marabunta.comms import keys
from marabunta.comms.codec import StateSender
from marabunta.comms.udp import UdpBus
from marabunta.errors import ConfigError
from marabunta.lab.analysis.compare import predict_h2n
from marabunta.lab.analysis.experiment import RobotTrack
from marabunta.lab.analysis.validity import lost_frames
from marabunta.logs.jsonl import read_records
from marabunta.model.phase_lock import information_age
from marabunta.runtime.clock import Clock
from marabunta.runtime.robot import RobotRuntime

PERIOD = 0.1
TAU = information_age(PERIOD)
W0_SIM, W0_EBOT = 6.49, 22.4  # the bodies' fitted ω0 (docs/benchmarks.md)
N = 10  # followers of the 11-robot swarm
KS = (2, 4, 6, 8, 10)


def lab_k_star(f: float, omega0: float = W0_SIM) -> int:
    """k*(f) by the lab's prediction (scipy), not the robot's numpy code."""
    h = {k: predict_h2n(N, k, f, omega0, "phase", TAU) for k in KS}
    return max(h, key=h.get)  # type: ignore[arg-type]


def leader_phase(schedule: list[tuple[float, float]], t: float) -> float:
    """θ_L(t) = 2π ∫ f dt for piecewise-constant ``schedule`` [(start s, f Hz), ...]."""
    phase, (t0, f0) = 0.0, schedule[0]
    for t1, f1 in schedule[1:]:
        if t < t1:
            break
        phase += 2 * math.pi * f0 * (t1 - t0)
        t0, f0 = t1, f1
    return phase + 2 * math.pi * f0 * (t - t0)


def observe(
    schedule: list[tuple[float, float]],
    t: float,
    ids: list[int],
    rng: np.random.Generator,
    sigma: float,
) -> dict[int, float]:
    """Wrapped headings of a locked ring: the leader (id 0) and followers at fixed lags."""
    base = leader_phase(schedule, t)
    out = {}
    for j in ids:
        lag = 0.0 if j == 0 else 0.3 * j
        out[j] = math.remainder(base - lag + sigma * rng.standard_normal(), 2 * math.pi)
    return out


# -- the estimator -----------------------------------------------------------------------


@pytest.mark.parametrize("f", [0.02, 0.07, 0.5])
def test_the_estimate_is_the_leaders_frequency_once_the_window_is_full(f: float) -> None:
    rng = np.random.default_rng(1)
    est = RateEstimator(8.0, PERIOD, range(11))
    schedule = [(0.0, f)]
    t, estimates = 0.0, []
    while t < 30.0:
        est.observe(t, observe(schedule, t, [0, 4, 9], rng, sigma=0.02))
        got = est.rate(t)
        if t < 0.9 * 8.0 - 1e-9:
            assert got is None, t  # not before the window is full
        else:
            estimates.append(got)
        t += PERIOD * (1 + 0.2 * rng.uniform(-1, 1))  # ticks jitter
    assert None not in estimates
    # the stated tolerance (docs/adaptive.md): 2 % or 0.001 Hz
    assert max(abs(e - f) for e in estimates) < max(0.02 * f, 0.001)


def test_the_fastest_track_counts_not_the_mean() -> None:
    """Followers that slip behind a fast leader turn at half its rate; the leader, heard
    among them, still gives its own frequency."""
    est = RateEstimator(8.0, PERIOD, range(11))
    f = 0.1
    for n in range(200):
        t = n * PERIOD
        heads = {j: math.remainder(2 * math.pi * f / 2 * t + j, 2 * math.pi) for j in (1, 2, 3)}
        heads[0] = math.remainder(2 * math.pi * f * t, 2 * math.pi)
        est.observe(t, heads)
    rates = est.rates(t)
    assert rates[0] == pytest.approx(f, rel=1e-6)
    assert rates[1] == pytest.approx(f / 2, rel=1e-6)
    assert est.rate(t) == pytest.approx(f, rel=1e-6)


def test_neighbours_that_come_and_go_or_repeat_a_frame_leave_the_estimate_exact() -> None:
    """A neighbour's frames arrive every other tick, another leaves and comes back: each
    new track starts afresh, so no jump of the angular mean enters the fit."""
    f = 0.07
    est = RateEstimator(5.0, PERIOD, range(11))
    held = 0.0
    for n in range(400):
        t = n * PERIOD
        theta = 2 * math.pi * f * t
        if n % 2 == 0:
            held = theta  # robot 2's frame: only every other tick
        heads = {2: math.remainder(held - 1.0, 2 * math.pi)}
        if (n // 37) % 2 == 0:  # robot 5: fresh for 3.7 s, gone for 3.7 s
            heads[5] = math.remainder(theta + 2.0, 2 * math.pi)
        est.observe(t, heads)
        got = est.rate(t)
        if n > 60:
            assert got == pytest.approx(f, rel=0.03), n


# -- the band table ----------------------------------------------------------------------


@pytest.mark.parametrize(
    ("omega0", "slow", "fast"),
    [(W0_SIM, (0.04, 0.045), (0.06, 0.1)), (W0_EBOT, (0.04, 0.08), (0.11, 0.15))],
)
def test_the_band_table_agrees_with_the_labs_prediction(
    omega0: float, slow: tuple[float, ...], fast: tuple[float, ...]
) -> None:
    bands = ring_k_bands(N, omega0, TAU, "phase")
    for f in slow + fast:
        assert band_k(bands, f) == lab_k_star(f, omega0), f
    # the reversal: one edge between the last slow and the first fast frequency
    edges = [b.f_lo for b in bands[1:] if slow[-1] < b.f_lo < fast[0]]
    assert len(edges) == 1, bands


# -- switching -----------------------------------------------------------------------------


def run_rule(
    schedule: list[tuple[float, float]],
    duration: float,
    k0: int,
    *,
    sigma: float = 0.02,
    margin: float = 0.1,
    hold: float = 2.0,
    dwell: float = 20.0,
    window: float = 8.0,
    seed: int = 0,
) -> list[tuple[float, float, int]]:
    """The estimator and the hysteresis of follower 5 on a virtual clock: its switches
    (t, f̂, new k).  Its neighbours are those of the ring it is on."""
    from marabunta.behaviour.network import ring_neighbours

    rng = np.random.default_rng(seed)
    bands = ring_k_bands(N, W0_SIM, TAU, "phase")
    est = RateEstimator(window, PERIOD, range(11))
    rule = DegreeSwitch(bands, k0, margin, hold, dwell)
    switches = []
    nbrs = sorted(ring_neighbours(range(11), 5, k0))
    for n in range(int(duration / PERIOD)):
        t = n * PERIOD
        est.observe(t, observe(schedule, t, nbrs, rng, sigma))
        f_hat = est.rate(t)
        k_new = rule.update(t, f_hat)
        if k_new is not None:
            assert f_hat is not None
            switches.append((t, f_hat, k_new))
            nbrs = sorted(ring_neighbours(range(11), 5, k_new))
    return switches


@pytest.mark.parametrize(("f1", "f2", "k0"), [(0.02, 0.07, 10), (0.07, 0.03, 2)])
def test_a_step_of_the_leader_switches_once_to_the_theorys_k(f1: float, f2: float, k0: int) -> None:
    step = 100.0
    switches = run_rule([(0.0, f1), (step, f2)], 300.0, k0)
    assert len(switches) == 1, switches
    t, f_hat, k_new = switches[0]
    assert k_new == lab_k_star(f2)
    assert k_new != k0
    # the bound docs/adaptive.md states: within the window and the hold of the step
    assert step < t <= step + 8.0 + 2.0 + 2 * PERIOD
    # the fit is part-way through the step: f̂ lies between the two frequencies
    assert min(f1, f2) <= f_hat <= max(f1, f2)


def test_a_noisy_leader_at_a_band_edge_never_switches() -> None:
    edge = ring_k_bands(N, W0_SIM, TAU, "phase")[1].f_lo
    long = 1000.0  # virtual s: 10,000 ticks each
    assert run_rule([(0.0, edge)], long, 10, sigma=0.1, seed=3) == []
    assert run_rule([(0.0, edge * 0.95)], long, 2, sigma=0.1, seed=4) == []
    # the same signal without the hysteresis flaps: the noise is enough to cross the edge
    bare = run_rule([(0.0, edge)], 300.0, 10, sigma=0.1, seed=3, margin=0, hold=0, dwell=0)
    assert len(bare) > 4


def test_the_hold_and_the_dwell_are_honoured() -> None:
    bands = ring_k_bands(N, W0_SIM, TAU, "phase")
    rule = DegreeSwitch(bands, 10, margin=0.1, hold=2.0, dwell=20.0)
    assert rule.update(0.0, 0.2) is None  # outside: the hold starts
    assert rule.update(1.9, 0.2) is None
    assert rule.update(1.95, 0.03) is None  # back inside... (k = 10's band): hold reset
    assert rule.update(2.0, 0.2) is None
    assert rule.update(3.99, 0.2) is None
    assert rule.update(4.0, 0.2) == 2
    for t in np.arange(4.1, 24.0, 0.1):  # the dwell: no switch back for 20 s
        assert rule.update(float(t), 0.02) is None
    assert rule.update(24.1, 0.02) == 10


# -- the config ----------------------------------------------------------------------------


def adaptive_config(**network: Any) -> dict[str, Any]:
    net = {"kind": "ring", "k": "adaptive", "omega0": 6.49, "ttl": 1.5, **network}
    return base_config(3, network=net)


def test_a_follower_config_computes_the_band_table_and_starts_dense() -> None:
    cfg = config.from_mapping(adaptive_config(), source="robot3.yaml")
    plan = cfg.k_adaptive
    assert plan is not None and plan["k0"] == 10
    assert cfg.neighbours == frozenset(set(range(11)) - {3})
    assert cfg.k_resolved is None  # no fixed k for the analysis to take
    assert [b[2] for b in plan["bands"]] == [10, 2]
    # the leader's frequency is not an input: another one gives the same plan
    other = adaptive_config()
    other["leader"] = {"frequency": 0.5, "initial_heading": 0.0}
    assert config.from_mapping(other, source="robot3.yaml").k_adaptive == plan


@pytest.mark.parametrize(
    ("network", "key"),
    [
        ({"omega0": None}, "network.omega0"),
        ({"adaptive": {"window": 0.1}}, "network.adaptive.window"),
        ({"adaptive": {"window": 0.2}}, "network.adaptive.window"),  # < 3 control periods
        ({"adaptive": {"margin": 1.5}}, "network.adaptive.margin"),
        ({"adaptive": {"hold": -1}}, "network.adaptive.hold"),
        ({"adaptive": {"dwell": 1e9}}, "network.adaptive.dwell"),
        ({"adaptive": {"k0": 3}}, "network.adaptive.k0"),
        ({"adaptive": {"k0": 12}}, "network.adaptive.k0"),
        ({"adaptive": {"metric": "best"}}, "network.adaptive.metric"),
        ({"adaptive": {"leader": 11}}, "network.adaptive.leader"),
        ({"adaptive": {"max_rate": -1}}, "network.adaptive.max_rate"),
        ({"adaptive": {"windw": 5}}, "network.adaptive.windw"),
        ({"k": "adaptiv"}, "network.k"),
    ],
)
def test_bad_adaptive_settings_name_the_key(network: dict[str, Any], key: str) -> None:
    data = adaptive_config(**network)
    if data["network"]["omega0"] is None:
        del data["network"]["omega0"]
    with pytest.raises(ConfigError) as err:
        config.from_mapping(data, source="robot3.yaml")
    assert str(err.value).startswith(f"robot3.yaml: {key}: "), str(err.value)
    assert "\n" not in str(err.value)


def test_a_swarm_too_big_for_the_band_table_is_refused() -> None:
    data = adaptive_config()
    data["swarm"] = {"size": 40, "key_file": "swarm.key"}
    with pytest.raises(ConfigError, match=r"robot3.yaml: network.k: adaptive .* at most 32"):
        config.from_mapping(data, source="robot3.yaml")


def test_check_refuses_a_bad_adaptive_config_in_one_line(write_config) -> None:
    path = write_config(adaptive_config(adaptive={"margin": -0.5}))
    proc = run_cli("check", "--config", str(path))
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "network.adaptive.margin" in lines[0], proc.stderr
    assert "Traceback" not in proc.stderr


# -- the analysis: a rewired robot's silent senders are not lost frames ---------------------


def test_gaps_of_senders_a_rewired_robot_stopped_hearing_are_not_losses() -> None:
    entries = [(1, 0, 99, 100), (1, 300, 399, 98)]  # 200 frames unheard, 2 lost
    plain = RobotTrack(3, "follower", np.zeros(1), np.zeros(1), {}, rx_seq={7: list(entries)})
    assert lost_frames(plain) == (202, 400)
    switched = RobotTrack(
        3,
        "follower",
        np.zeros(1),
        np.zeros(1),
        {},
        rx_seq={7: list(entries)},
        events=[(1.0, "ring_switched", None), (2.0, "ring_switched", None)],
    )
    assert lost_frames(switched) == (2, 200)


# -- the robot: rewiring on per-sender multicast groups ---------------------------------------


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def follower_on_loopback(tmp_path: Path, adaptive: dict[str, Any]) -> tuple[Any, ...]:
    """Follower 3 of 11 on real loopback multicast with per-sender groups, as
    tools/make_configs.py writes for UDP, and the ten other robots' buses and senders."""
    group = f"239.255.{random.randrange(1, 200)}.0"
    settings = {"groups": "per_sender", "group": group, "port": free_port()}
    data = adaptive_config(adaptive=adaptive)
    data.update(
        control={"period": 0.01, "cruise_speed": 0.05},
        comms={"backend": "udp", "settings": settings},
        log={"dir": "logs", "rx": "neighbours"},
    )
    key = keys.generate_key(tmp_path / "swarm.key")
    cfg = config.from_mapping(data, source="robot3.yaml", base_dir=tmp_path)
    clock = Clock()
    bus = UdpBus(3, cfg.comms_options)
    body = open_body("sim", 3, cfg.body_options, clock=clock.monotonic)
    path = tmp_path / "robot-3.jsonl"
    rt = RobotRuntime(cfg, clock=clock, bus=bus, body=body, key=key, run_id="t", log_path=path)
    others = {j: UdpBus(j, cfg.comms_options) for j in range(11) if j != 3}
    senders = {j: StateSender(key, j) for j in others}
    return rt, bus, clock, path, others, senders


def test_a_switch_rewires_the_consensus_and_still_hears_every_robot(tmp_path: Path) -> None:
    """Its neighbours turn at 0.5 Hz, far above the band edge: after its switch to k = 2 the
    consensus takes robots 2 and 4 only, while the kernel still delivers every robot's
    frames (the broadcast the estimator observes), the others' counted, not followed."""
    rt, bus, clock, path, others, senders = follower_on_loopback(
        tmp_path, {"window": 0.5, "hold": 0.0, "dwell": 0.0}
    )
    try:
        assert sorted(bus._by_sender) == sorted(others)  # every group, whatever the ring
        rt.begin()
        t0 = clock.monotonic()
        deadline = t0 + 20.0
        while rt.rewiring is not None and rt.rewiring.switches == 0:
            assert clock.monotonic() < deadline, "no switch"
            now = clock.monotonic()
            for j, tx in others.items():
                frame = senders[j].next(
                    2 * math.pi * 0.5 * (now - t0) + j, 0.0, 0.0, time.time_ns()
                )
                tx.send(frame)
            time.sleep(0.01)
            rt.poll()
            rt.tick(clock.monotonic(), 0.0)
        assert rt.behaviour.neighbours == frozenset({2, 4})
        assert sorted(bus._by_sender) == sorted(others)  # what is heard does not change
        rt.poll()  # frames sent before the switch
        before = rt.rx_stats["not_a_neighbour"]
        accepted = rt.decoder.stats["accepted"]
        for j, tx in others.items():
            tx.send(senders[j].next(0.0, 0.0, 0.0, time.time_ns()))
        time.sleep(0.2)
        rt.poll()
        # every robot heard; the eight outside the ring counted as not neighbours
        assert rt.decoder.stats["accepted"] - accepted == 10
        assert rt.rx_stats["not_a_neighbour"] - before == 8
    finally:
        rt.finish({"robots": 1, "cpu_s": 0.0})
        for tx in others.values():
            tx.close()
    events = [r for r in read_records(path) if r.get("event") == "ring_switched"]
    assert len(events) == 1
    ev = events[0]
    assert (ev["k_old"], ev["k_new"], ev["neighbours"]) == (10, 2, [2, 4])
    assert ev["f_hat"] == pytest.approx(0.5, rel=0.1)
    header = next(read_records(path))
    assert header["k"] is None and header["k_adaptive"]["k0"] == 10


def test_frames_from_outside_the_ring_feed_the_estimator_never_the_consensus(
    tmp_path: Path,
) -> None:
    """Follower 3 in a k = 2 ring (2 and 4) on real loopback multicast: its ring
    neighbours hold heading 0.5 rad, robot 7 (outside the ring: the leader it does not
    follow) turns at 0.2 Hz, and the seven others hold −2 rad.  The estimate is robot 7's
    pace (so the sparse ring is kept: no switch), while every tick's consensus target is
    the circular mean of 2 and 4 alone (0.5 rad), no tick used another robot, and only 2
    and 4 have rx records."""
    rt, bus, clock, path, others, senders = follower_on_loopback(
        tmp_path, {"window": 0.5, "hold": 0.0, "dwell": 0.0, "k0": 2}
    )
    fast, ring = 0.2, {2, 4}
    try:
        assert rt.behaviour.neighbours == frozenset(ring)
        assert sorted(bus._by_sender) == sorted(others)  # a sparse ring, every group joined
        rt.begin()
        t0 = clock.monotonic()
        while clock.monotonic() - t0 < 1.5:
            now = clock.monotonic()
            for j, tx in others.items():
                heading = 0.5 if j in ring else 2 * math.pi * fast * (now - t0) if j == 7 else -2.0
                tx.send(senders[j].next(heading, 0.0, 0.0, time.time_ns()))
            time.sleep(0.01)
            rt.poll()
            rt.tick(clock.monotonic(), 0.0)
        assert rt.rewiring is not None
        rates = rt.rewiring.estimator.rates(clock.monotonic())
        assert set(rates) == set(others)  # every robot heard is observed
        assert rates[7] == pytest.approx(fast, rel=0.05)
        assert rt.rewiring.f_hat == pytest.approx(fast, rel=0.05)
        assert rt.rewiring.switches == 0  # the ring keeps the fast leader's degree
        assert set(rt.table.fresh(clock.monotonic())) == ring  # the consensus' table
    finally:
        rt.finish({"robots": 1, "cpu_s": 0.0})
        for tx in others.values():
            tx.close()
    records = list(read_records(path))
    ticks = [r for r in records if r["type"] == "tick"][5:]  # once both are heard
    assert len(ticks) > 30
    for r in ticks:
        assert set(r["nbrs"]) == ring, r
        assert math.remainder(r["target"] - 0.5, 2 * math.pi) == pytest.approx(0.0, abs=1e-6)
    assert {int(r["from"]) for r in records if r["type"] in ("rx", "rxs")} == ring
    assert not [r for r in records if r.get("event") == "ring_switched"]
    footer = records[-1]
    assert footer["rx"]["not_a_neighbour"] > 8 * 30  # the others' frames: heard, not followed
    assert footer["adaptive"]["switches"] == 0


# -- robust to jumps of a heard heading ----------------------------------------------------


def test_a_jump_of_a_heading_is_not_read_as_a_fast_turn() -> None:
    """An eBot leader at 0.04 Hz whose heading estimate jumps by +2.5 or −2 rad every 6 s
    (a localiser's correction; no eBot turns 20 rad/s): with the body's max turn rate, f̂
    is the leader's within 10 % (each hidden jump leaves the track a step of two samples'
    noise, √2 · 0.02 rad, which tilts an 8 s fit by about 2 % of this ω), each jump
    counted; without it the same signal reads past the k = 10 band's widened edge, a
    false switch to the sparse ring."""
    f = 0.04
    rng = np.random.default_rng(5)
    robust = RateEstimator(8.0, PERIOD, [0], max_rate=4.0)  # the eBot's PID limit
    plain = RateEstimator(8.0, PERIOD, [0])
    offset, worst, fastest = 0.0, 0.0, 0.0
    for n in range(1200):
        t = n * PERIOD
        if n % 60 == 59:
            offset += 2.5 if (n // 60) % 2 else -2.0
        theta = _wrap_pi(2 * math.pi * f * t + offset + rng.normal(0, 0.02))
        robust.observe(t, {0: theta})
        plain.observe(t, {0: theta})
        if t > 9.0:
            worst = max(worst, abs(robust.rate(t) / f - 1))  # type: ignore[operator]
            fastest = max(fastest, plain.rate(t))  # type: ignore[type-var]
    assert worst < 0.10
    assert robust.jumps == 1200 // 60
    rule = DegreeSwitch(ring_k_bands(N, W0_EBOT, TAU, "phase"), 10, margin=0.1, hold=2.0)
    assert not rule.inside(fastest)  # the test can fail: the jumps alone move the plain fit


def test_the_leaders_track_when_known_is_the_estimate() -> None:
    """After the leader slows from 0.12 to 0.04 Hz, a follower that lagged behind it still
    turns at 0.12 Hz for a while, catching up: with the leader's id the estimate is the
    leader's new pace one window after its change; without it, the follower's."""
    ids = [0, 5]
    known = RateEstimator(8.0, PERIOD, ids, max_rate=4.0, leader=0)
    unknown = RateEstimator(8.0, PERIOD, ids, max_rate=4.0)
    for n in range(400):
        t = n * PERIOD
        lead = 2 * math.pi * (0.12 * min(t, 20.0) + 0.04 * max(t - 20.0, 0.0))
        heads = {0: _wrap_pi(lead), 5: _wrap_pi(2 * math.pi * 0.12 * t - 1.0)}
        known.observe(t, heads)
        unknown.observe(t, heads)
    t = 399 * PERIOD
    assert known.rate(t) == pytest.approx(0.04, rel=0.02)
    assert unknown.rate(t) == pytest.approx(0.12, rel=0.02)
    lone = RateEstimator(8.0, PERIOD, ids, leader=0)  # the leader not heard: the fastest
    for n in range(100):
        lone.observe(n * PERIOD, {5: _wrap_pi(2 * math.pi * 0.07 * n * PERIOD)})
    assert lone.rate(99 * PERIOD) == pytest.approx(0.07, rel=0.02)


def _wrap_pi(a: float) -> float:
    return math.remainder(a, 2 * math.pi)


def test_the_body_max_rate_is_the_ebot_pid_limit_and_the_sim_wheels() -> None:
    from marabunta.runtime.rewire import body_max_rate

    sim = config.from_mapping(adaptive_config(), source="robot3.yaml")
    assert body_max_rate(sim) == pytest.approx(2 * 0.3 / 0.1)  # 2 v_max / L, sim defaults
    data = adaptive_config(adaptive={"max_rate": 3})
    assert config.from_mapping(data, source="r.yaml").k_adaptive["max_rate"] == 3  # type: ignore[index]
    bad = adaptive_config(adaptive={"max_rate": 0})
    with pytest.raises(ConfigError, match=r"^r.yaml: network.adaptive.max_rate: "):
        config.from_mapping(bad, source="r.yaml")

"""Many robots per process: the scheduler, per-sender multicast groups, and a ring swarm in two
worker processes checked against the paper's consensus rule and the clock-offset estimate."""

from __future__ import annotations

import math
import random
import socket
import subprocess
import sys
import uuid
from pathlib import Path

import pytest
from conftest import base_config

from marabunta import config
from marabunta.body import open_body
from marabunta.comms import keys, registry
from marabunta.comms.codec import StateSender, parse
from marabunta.comms.udp import UdpBus, UdpOptions
from marabunta.errors import CommsError, ConfigError
from marabunta.lab.analysis.experiment import load_run
from marabunta.lab.swarm.launcher import SwarmSpec, run_swarm
from marabunta.logs.jsonl import read_records
from marabunta.runtime.clock import ManualClock
from marabunta.runtime.robot import GOLDEN, RobotRuntime
from marabunta.runtime.scheduler import Scheduler

KEY = b"s" * 32


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def drain(bus: UdpBus, timeout: float = 0.3) -> list[bytes]:
    """Every frame that arrives within ``timeout`` s of the last one."""
    out = []
    while (frame := bus.recv(timeout=timeout)) is not None:
        out.append(frame)
    return out


# -- per-sender multicast groups ----------------------------------------------------------


def test_per_sender_groups_deliver_exactly_the_subscribed_senders() -> None:
    """30 buses on one port, each subscribed to its two ring neighbours, and one more that
    listens to 25 senders (beyond net.ipv4.igmp_max_memberships, 20 by default): every bus
    receives exactly one frame from each robot it subscribed to and nothing else."""
    n = 30
    opts = UdpOptions(port=free_port(), group=f"239.{random.randrange(1, 255)}.8.0",
                      groups="per_sender")  # fmt: skip
    buses = [UdpBus(i, opts) for i in range(n)]
    wide = UdpBus(99, opts)
    try:
        for i, bus in enumerate(buses):
            assert bus.subscribe({(i - 1) % n, (i + 1) % n, i}) is True  # own id ignored
            assert len(bus._rx) == 3  # one socket per subscribed sender, and the command group
        assert wide.subscribe(range(25)) is True and len(wide._rx) == 26
        senders = [StateSender(KEY, i) for i in range(n)]  # stamped with the wall clock
        for i, bus in enumerate(buses):
            bus.send(senders[i].next(0.0, 0.0, 0.0))
        for i, bus in enumerate(buses):
            # parse: authenticated, stateless (the robots' own decoders add freshness)
            heard = sorted(parse(f, KEY).sender for f in drain(bus))
            assert heard == sorted({(i - 1) % n, (i + 1) % n}), i  # not even our own frame
        assert sorted(parse(f, KEY).sender for f in drain(wide)) == list(range(25))
        # subscriptions can change: now only robot 7
        wide.subscribe({7})
        for i in (6, 7, 8):
            buses[i].send(senders[i].next(0.0, 0.0, 0.0))
        assert [parse(f, KEY).sender for f in drain(wide)] == [7]
    finally:
        for bus in [*buses, wide]:
            bus.close()


def test_shared_group_bus_does_not_filter() -> None:
    bus = UdpBus(1, UdpOptions(port=free_port()))
    try:
        assert bus.subscribe({2}) is False and len(bus._rx) == 1
    finally:
        bus.close()


def test_per_sender_group_past_the_multicast_range_is_a_comms_error() -> None:
    with pytest.raises(CommsError, match=r"239\.255\.255\.250 \+ 1 \+ robot id 10 is past"):
        UdpBus(10, UdpOptions(port=free_port(), group="239.255.255.250", groups="per_sender"))


def test_per_sender_groups_need_multicast() -> None:
    with pytest.raises(ConfigError, match=r"comms\.settings\.groups: per_sender needs mode"):
        registry.open_bus("udp", 1, {"mode": "broadcast", "groups": "per_sender"})


# -- the scheduler on an injected clock ----------------------------------------------------


def lockstep_robots(tmp_path: Path, clock: ManualClock, n: int, period: float = 0.1):
    tmp_path.mkdir(parents=True, exist_ok=True)
    key = keys.generate_key(tmp_path / "swarm.key", overwrite=True)
    channel = uuid.uuid4().hex
    rts = []
    for rid in range(n):
        data = base_config(
            rid,
            robot={"id": rid, "role": "leader" if rid == 0 else "follower"},
            swarm={"size": n, "key_file": "swarm.key"},
            control={"period": period, "cruise_speed": 0.05},
            comms={"backend": "virtual", "settings": {"channel": channel}},
        )
        cfg = config.from_mapping(data, source=f"robot{rid}.yaml", base_dir=tmp_path)
        bus = registry.open_bus("virtual", rid, cfg.comms_options)
        body = open_body("sim", rid, cfg.body_options, clock=clock.monotonic)
        rts.append(RobotRuntime(cfg, clock=clock, bus=bus, body=body, key=key, run_id="sched"))
    return rts


def ticks_of(rt: RobotRuntime) -> list[dict]:
    return [r for r in read_records(rt.writer.path) if r["type"] == "tick"]


def test_each_robot_keeps_its_own_deadline_grid(tmp_path: Path) -> None:
    """Seven robots in one scheduler on a manual clock: robot i ticks exactly at
    t0 + round(50·frac(i·φ))·ΔT/50 + n·ΔT (the golden-ratio phase on a grid of 50 slots per
    period), never late, as many times as one robot run alone by ``run()`` over the same span."""
    clock = ManualClock(start=5.0)
    rts = lockstep_robots(tmp_path / "many", clock, 7)
    sched = Scheduler(clock)
    for rt in rts:
        sched.add(rt, duration=3.0, start=5.0)
    summaries = sched.run()
    assert [s.stop_reason for s in summaries] == ["duration reached"] * 7
    for rid, rt in enumerate(rts):
        offset = round(50 * ((rid * GOLDEN) % 1.0)) % 50 * 0.1 / 50
        times = [r["t_mono"] for r in ticks_of(rt)]
        assert times == pytest.approx([5.0 + offset + j * 0.1 for j in range(len(times))], abs=1e-6)
        assert all(r["late"] == 0.0 for r in ticks_of(rt))
        assert rt.summary.overruns == 0
    alone_clock = ManualClock(start=5.0)
    alone = lockstep_robots(tmp_path / "alone", alone_clock, 4)[3]
    alone.run(duration=3.0, start=5.0)
    assert len(ticks_of(alone)) == len(ticks_of(rts[3])) == 30
    # they heard each other: followers used their two ring neighbours
    assert ticks_of(rts[3])[-1]["nbrs"] == [2, 4]


def test_a_stall_makes_each_robot_late_by_its_own_measure(tmp_path: Path) -> None:
    """Robot 2's sixth tick takes 0.25 s: every robot of the process is then late, each by
    how far its own next deadline lies behind the clock, and counts its own overruns:
    floor(lateness / ΔT) skipped deadlines, the tick then runs late by the remainder."""
    period, stall = 0.1, 0.25
    clock = ManualClock(start=0.0)
    rts = lockstep_robots(tmp_path, clock, 5, period)
    stalled = rts[2]
    real_tick = stalled.tick
    t_stall = []

    def tick(now: float, lateness: float) -> None:
        real_tick(now, lateness)
        if stalled.summary.ticks == 6:
            t_stall.append(clock.monotonic())
            clock.advance(stall)

    stalled.tick = tick  # type: ignore[method-assign]
    sched = Scheduler(clock)
    for rt in rts:
        sched.add(rt, duration=2.0, start=0.0)
    sched.run()
    (t_s,) = t_stall
    woke = t_s + stall
    for rid, rt in enumerate(rts):
        offset = round(50 * ((rid * GOLDEN) % 1.0)) % 50 * period / 50  # 50 phase slots
        grid = [offset + j * period for j in range(25)]
        # the first deadline of this robot after the stall began
        nxt = min(d for d in grid if d > t_s + 1e-9)
        late = woke - nxt
        skipped = int(late // period)
        assert rt.summary.overruns == skipped, rid
        # (t_mono is logged to 1 µs)
        first_after = next(r for r in ticks_of(rt) if r["t_mono"] > t_s + 1e-5)
        assert first_after["late"] == pytest.approx(late - skipped * period, abs=2e-6), rid
        assert first_after["t_mono"] == pytest.approx(woke, abs=2e-6)


# -- a ring swarm in two worker processes ------------------------------------------------


@pytest.fixture(scope="module")
def ring_in_two_workers(tmp_path_factory):
    out = tmp_path_factory.mktemp("ring")
    spec = SwarmSpec(
        out=out, robots=11, k=2, frequency=0.05, periods=1, settle=6, speedup=10, workers=2,
        log_settings={"rx_records": "frames"},
    )  # fmt: skip
    return run_swarm(spec)


@pytest.mark.slow
def test_ring_robots_hear_exactly_their_neighbours(ring_in_two_workers) -> None:
    swarm, run, _resp = ring_in_two_workers
    assert len({tr.header["pid"] for tr in run.tracks.values()}) == 2
    for rid, tr in run.tracks.items():
        ring = sorted({(rid - 1) % 11, (rid + 1) % 11})
        assert tr.header["neighbours"] == ring and tr.header["rx_filter"] == "bus"
        assert sorted(tr.rx) == ring  # the leader too: its frames give the clocks their pairs
        assert tr.footer is not None
        # the kernel delivered nothing else: no own frame, no other robot's
        assert tr.footer["decoder"]["own"] == 0 and tr.footer["rx"]["not_a_neighbour"] == 0
        assert tr.footer["decoder"]["accepted"] == tr.rx_count > 100
    # the clock offsets still resolve on a ring: 11 two-way pairs link everyone to the leader
    aligned = load_run(swarm.log_dir, align="clocks")
    assert aligned.offsets is not None
    assert aligned.offsets.pairs == 11 and aligned.offsets.unresolved == ()
    assert max(abs(o) for o in aligned.offsets.offsets.values()) < 0.005


@pytest.mark.slow
def test_ring_robots_follow_the_consensus_rule(ring_in_two_workers) -> None:
    """Each follower's commanded heading is the angular mean (paper Eq. heading_consensus) of
    the newest headings its log shows it had received from its fresh neighbours, recomputed
    here from the rx records that precede each tick in the log."""
    swarm, run, _resp = ring_in_two_workers
    checked = 0
    for rid in run.followers:
        ttl = run.tracks[rid].header["config"]["network"]["ttl"]
        latest: dict[int, tuple[float, float]] = {}
        for r in read_records(swarm.log_dir / f"robot-{rid}.jsonl"):
            if r["type"] == "rx":
                latest[r["from"]] = (r["t_mono"], r["heading"])
            elif r["type"] == "tick":
                fresh = sorted(j for j, (t, _h) in latest.items() if r["t_mono"] - t <= ttl)
                assert r["nbrs"] == fresh
                if fresh:
                    s = sum(math.sin(latest[j][1]) for j in fresh)
                    c = sum(math.cos(latest[j][1]) for j in fresh)
                    want = math.atan2(s, c)
                else:
                    want = r["heading"]
                assert abs(math.remainder(r["target"] - want, math.tau)) < 1e-5
                checked += 1
    assert checked == sum(run.tracks[rid].footer["ticks"] for rid in run.followers) > 500
    # the leader turned at 0.05 Hz, listening to nobody
    lead = [r for r in read_records(swarm.log_dir / "robot-0.jsonl") if r["type"] == "tick"]
    assert all(r["nbrs"] == [] for r in lead)
    t = lead[-1]["t"]
    assert math.cos(lead[-1]["target"]) == pytest.approx(math.cos(2 * math.pi * 0.05 * t), abs=1e-5)


@pytest.mark.offclock
def test_worker_config_error_is_one_line_naming_file_and_key(write_config) -> None:
    bad = write_config(base_config(1, network={"kind": "ring", "k": 3}), "robot1.yaml")
    proc = subprocess.run(
        [sys.executable, "-m", "marabunta.lab.swarm.worker", "--config", str(bad),
         "--run-id", "x", "--duration", "1"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        f"marabunta: error: {bad}: network.k: must be an even integer from 2 to 10, got 3"
    ]


def test_placement_and_group_choice(tmp_path: Path) -> None:
    from marabunta.lab.swarm.launcher import Host

    spec = SwarmSpec(out=tmp_path, robots=11, workers=2)
    assert [ids for _h, ids in spec.placement()] == [list(range(6)), list(range(6, 11))]
    assert [ids for _h, ids in SwarmSpec(out=tmp_path, robots=3, workers=0).placement()] == [
        [0], [1], [2]
    ]  # fmt: skip
    a, b = Host("192.0.2.1", workers=2), Host("192.0.2.2", workers=1)
    two = SwarmSpec(out=tmp_path, robots=10, k=2, hosts=(a, b))
    assert [(h.interface, ids) for h, ids in two.placement()] == [
        ("192.0.2.1", [0, 1, 2]), ("192.0.2.1", [3, 4]), ("192.0.2.2", [5, 6, 7, 8, 9])
    ]  # fmt: skip
    assert two.host_of(4) is a and two.host_of(5) is b
    assert SwarmSpec(out=tmp_path, robots=11, k=10).group_mode == "per_sender"
    assert SwarmSpec(out=tmp_path, robots=101, k=100).group_mode == "shared"
    assert SwarmSpec(out=tmp_path, robots=101, k=100, groups="per_sender").group_mode == (
        "per_sender"
    )

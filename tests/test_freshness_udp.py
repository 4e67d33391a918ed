"""Freshness over real UDP: robot runtimes on loopback multicast, each in its own thread.

The five cases of issue 6, section 5: a clock an hour off is rejected and reported
once per sender; a restarted robot is heard again within two TTLs once its clock
is right; recorded frames replayed to a freshly restarted receiver are rejected;
no single frame silences a sender beyond the window; two robots with one id are
reported.  Clocks are real (speedup 1) with an injected wall-clock offset; every
claim is checked on the robots' logs, never on how long the test waited.
"""

from __future__ import annotations

import logging
import random
import socket
import struct
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from conftest import base_config

from marabunta import config
from marabunta.body import open_body
from marabunta.comms import keys
from marabunta.comms.codec import StateSender
from marabunta.comms.udp import UdpBus, UdpOptions
from marabunta.logs.jsonl import log_exists, read_records
from marabunta.runtime.clock import Clock
from marabunta.runtime.robot import RobotRuntime

HOUR = 3600.0
TTL = 1.5
WINDOW = 1.0


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


class Robot:
    """A :class:`RobotRuntime` on a real :class:`UdpBus`, run in a thread on a real clock."""

    def __init__(
        self, net: Net, rid: int, name: str, wall_offset: float = 0.0, ttl: float = TTL
    ) -> None:
        data = base_config(
            rid,
            swarm={"size": 3, "key_file": "swarm.key"},
            network={"kind": "all", "ttl": ttl, "clock_window": WINDOW},
            comms={"backend": "udp", "settings": {"group": net.group, "port": net.port}},
            log={"dir": "logs", "rx": "all", "rx_records": "frames"},  # every frame's record
        )
        cfg = config.from_mapping(data, source=f"{name}.yaml", base_dir=net.tmp)
        self.name = name
        self.clock = Clock(wall_offset=wall_offset)
        bus = UdpBus(rid, cfg.comms_options)
        body = open_body("sim", rid, cfg.body_options, clock=self.clock.monotonic)
        self.path = net.tmp / f"{name}.jsonl"
        self.rt = RobotRuntime(
            cfg, clock=self.clock, bus=bus, body=body, key=net.key, run_id="t", log_path=self.path
        )
        self.thread = threading.Thread(target=self.rt.run, kwargs={"duration": 300}, daemon=True)
        self.thread.start()

    @property
    def epoch(self) -> int:
        return self.rt.sender.epoch

    def stop(self) -> None:
        if self.thread.is_alive():
            self.rt.request_stop("test over")
            self.thread.join(timeout=30)
            assert not self.thread.is_alive(), f"{self.name} did not stop"

    def records(self) -> list[dict[str, Any]]:
        return list(read_records(self.path)) if log_exists(self.path) else []

    def events(self, name: str) -> list[dict[str, Any]]:
        return [r for r in self.records() if r.get("event") == name]

    def rx(self, sender: int) -> list[dict[str, Any]]:
        return [r for r in self.records() if r["type"] == "rx" and r["from"] == sender]


class Net:
    """One test's multicast group on loopback, its swarm key and its robots."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.group = f"239.255.{random.randrange(1, 255)}.{random.randrange(1, 255)}"
        self.port = free_port()
        self.key = keys.generate_key(tmp / "swarm.key")
        self.robots: list[Robot] = []
        self.taps: list[UdpBus] = []

    def robot(self, rid: int, name: str, **kw: Any) -> Robot:
        robot = Robot(self, rid, name, **kw)
        self.robots.append(robot)
        return robot

    def tap(self) -> UdpBus:
        """A socket on the group that records and injects frames (an eavesdropper)."""
        bus = UdpBus(99, UdpOptions(group=self.group, port=self.port))
        self.taps.append(bus)
        return bus

    def close(self) -> None:
        for robot in self.robots:
            robot.stop()
        for bus in self.taps:
            bus.close()


@pytest.fixture
def net(tmp_path: Path) -> Iterator[Net]:
    n = Net(tmp_path)
    try:
        yield n
    finally:
        n.close()


def wait_for(what: str, predicate: Callable[[], object], timeout: float = 30.0) -> None:
    """Poll ``predicate`` (a real-time wait, generous for a loaded machine)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def sender_of(frame: bytes) -> int:
    return struct.unpack_from("<H", frame, 2)[0] if len(frame) >= 4 else -1


def test_a_clock_an_hour_off_is_rejected_and_reported_once_per_sender(
    net: Net, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.WARNING, logger="marabunta.comms.codec")
    good = net.robot(1, "good")
    behind = net.robot(2, "behind", wall_offset=-HOUR)
    ahead = net.robot(0, "ahead", wall_offset=2 * HOUR)
    # 3 s of frames from both skewed robots (10 Hz each)
    wait_for("60 skewed frames", lambda: good.rt.decoder.stats["clock_skew"] >= 60)
    net.close()
    skew = good.events("clock_skew")
    assert sorted(e["robot"] for e in skew) == [0, 2]  # once per sender
    offsets = {e["robot"]: e["offset_s"] for e in skew}
    assert offsets[2] == pytest.approx(-HOUR, abs=0.5)
    assert offsets[0] == pytest.approx(2 * HOUR, abs=0.5)
    assert good.rx(0) == good.rx(2) == []  # nothing of theirs was used
    assert not [e for e in good.events("neighbour_joined")]
    footer = good.records()[-1]
    assert footer["decoder"]["accepted"] == 0
    assert footer["decoder"]["clock_skew"] == good.rt.decoder.stats["clock_skew"]
    # the robot whose clock is behind sees everyone else ahead, and says so
    assert {e["robot"]: round(e["offset_s"] / HOUR) for e in behind.events("clock_skew")} == {
        1: 1,
        0: 3,
    }
    assert {e["robot"] for e in ahead.events("clock_skew")} == {1, 2}
    assert "robot 2's clock is off by 3600 s (behind ours" in caplog.text


def test_a_restarted_robot_is_heard_within_two_ttls_once_its_clock_is_right(net: Net) -> None:
    listener = net.robot(1, "listener")
    before = net.robot(2, "before-restart")
    wait_for("robot 2 heard", lambda: listener.rx(2))
    before.stop()
    # the restart: the board has no RTC and NTP has not synced yet
    after = net.robot(2, "after-restart", wall_offset=-HOUR)
    wait_for("the wrong clock reported", lambda: listener.events("clock_skew"))
    wait_for("robot 2 lost (TTL)", lambda: listener.events("neighbour_lost"))
    t_fix = after.clock.monotonic()  # NTP steps the clock; all clocks here share monotonic
    after.clock.wall_offset = 0.0
    wait_for(
        "robot 2 heard again",
        lambda: [r for r in listener.rx(2) if r["epoch"] == after.epoch],
        timeout=60,
    )
    net.close()
    (skew,) = listener.events("clock_skew")
    assert skew["robot"] == 2 and skew["offset_s"] == pytest.approx(-HOUR, abs=0.5)
    heard = [r for r in listener.rx(2) if r["epoch"] == after.epoch]
    assert heard[0]["t_mono"] > t_fix  # not one frame with the wrong clock was used
    assert heard[0]["t_mono"] - t_fix <= 2 * TTL  # the claim
    assert after.epoch != before.epoch
    (lost,) = listener.events("neighbour_lost")
    assert lost["robot"] == 2 and lost["t_mono"] < t_fix
    joined = [e for e in listener.events("neighbour_joined") if e["t_mono"] > t_fix]
    assert joined and joined[0]["robot"] == 2 and joined[0]["t_mono"] - t_fix <= 2 * TTL
    assert [e["robot"] for e in listener.events("clock_ok")] == [2]
    assert listener.rt.decoder.stats["restarts"] == 1


def test_replays_are_rejected_by_a_running_and_by_a_freshly_restarted_receiver(
    net: Net,
) -> None:
    tap = net.tap()
    first = net.robot(1, "receiver")
    victim = net.robot(2, "victim")
    wait_for("robot 2 heard", lambda: len(first.rx(2)) >= 5)
    recorded: list[bytes] = []
    end = time.monotonic() + 0.6
    while time.monotonic() < end:  # record 0.6 s of robot 2's frames
        frame = tap.recv(timeout=0.1)
        if frame is not None and sender_of(frame) == 2:
            recorded.append(frame)
    assert len(recorded) >= 5
    # replayed at once, to a receiver that has seen them: rejected by order (or, for
    # any that aged past the window meanwhile, by the window)
    stats = first.rt.decoder.stats

    def refused() -> int:
        return stats["replay"] + stats["clock_skew"]

    refused_before, accepted_before = refused(), len(first.rx(2))
    for frame in recorded:
        tap.send(frame)
    wait_for("the replays handled", lambda: refused() - refused_before >= len(recorded))
    # robot 2 dies; the receiver restarts and has no state at all
    victim.stop()
    first.stop()
    assert refused() - refused_before == len(recorded)
    seqs = [r["seq"] for r in first.rx(2)]
    assert len(seqs) == len(set(seqs)) > accepted_before  # no frame was taken twice
    died = time.time()
    while time.time() < died + WINDOW + 0.2:  # the recording ages past the window
        time.sleep(0.05)
    fresh = net.robot(1, "restarted-receiver")
    wait_for("the fresh receiver runs", lambda: len(fresh.records()) > 3)
    for _ in range(3):
        for frame in recorded:
            tap.send(frame)
        time.sleep(0.2)
    replayed = 3 * len(recorded)
    wait_for("the replays handled", lambda: fresh.rt.decoder.stats["clock_skew"] >= replayed)
    fresh.stop()
    assert fresh.rx(2) == []  # the dead robot is not counted in the consensus
    assert not fresh.events("neighbour_joined")
    stats = fresh.records()[-1]["decoder"]
    assert stats["clock_skew"] == replayed and stats["accepted"] == 0
    assert stats["tag"] == stats["replay"] == 0  # no state was needed to refuse them


def test_no_single_frame_silences_a_sender_beyond_the_window(net: Net) -> None:
    tap = net.tap()
    listener = net.robot(1, "listener", ttl=3.0)  # a TTL no scheduling stall can reach
    victim = net.robot(2, "victim", ttl=3.0)
    wait_for("robot 2 heard", lambda: len(listener.rx(2)) >= 5)
    # a key holder's frames for robot 2: far-future epoch and seq, stamped
    # (a) an hour ahead and (b) 0.9 s ahead: inside the window, the worst case
    forger = StateSender(net.key, 2, epoch=2**32 - 1)
    forger._seq = 2**32 - 3
    tap.send(forger.next(0.0, 0.0, 0.0, t_wall_ns=time.time_ns() + int(HOUR * 1e9)))
    t_forged = time.time_ns() + int(0.9 * WINDOW * 1e9)
    tap.send(forger.next(0.0, 0.0, 0.0, t_wall_ns=t_forged))
    sent_at = time.time()
    wait_for("2 s more", lambda: time.time() > sent_at + 2.0)
    victim.stop()
    time.sleep(0.3)  # the listener reads robot 2's last frames
    listener.stop()
    rx = listener.rx(2)
    (forged,) = [r for r in rx if r["epoch"] == 2**32 - 1]  # (b) was taken: it is authentic
    assert forged["seq"] == 2**32 - 1
    assert listener.records()[-1]["decoder"]["clock_skew"] == 1  # (a) was not
    # robot 2's own frames, as it stamped them, and which of them the listener took
    sent = [r["t_wall"] for r in victim.records() if r["type"] == "tick"]
    taken = [r["t_sent"] for r in rx if r["epoch"] == victim.epoch]

    def was_taken(t: float) -> bool:  # the same stamp, up to the float -> ns rounding
        return any(abs(t - u) < 1e-5 for u in taken)

    t_arrival = forged["t_wall"]
    silenced = [t for t in sent if t_arrival < t <= t_forged * 1e-9]
    after = [t for t in sent if t > t_forged * 1e-9]
    assert silenced and not any(map(was_taken, silenced))  # refused as replays ...
    assert t_forged * 1e-9 - t_arrival <= WINDOW  # ... for less than the window
    assert after and all(map(was_taken, after))  # then every frame was heard again
    assert listener.rt.decoder.stats["replay"] >= len(silenced)
    assert not [e for e in listener.events("neighbour_lost") if e["robot"] == 2]


def test_two_robots_with_one_id_are_detected_and_reported(
    net: Net, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.WARNING, logger="marabunta.comms.codec")
    listener = net.robot(1, "listener")
    twin_a = net.robot(2, "twin-a")
    twin_b = net.robot(2, "twin-b")
    robots = (listener, twin_a, twin_b)
    wait_for("every robot reports", lambda: all(r.events("duplicate_id") for r in robots))
    wait_for("a second of both twins", lambda: len(listener.rx(2)) >= 20)
    net.close()
    for robot in robots:
        (event,) = robot.events("duplicate_id")  # loudly, but once
        assert event["robot"] == 2
    assert listener.records()[-1]["decoder"]["id_clash"] >= 1
    for twin in (twin_a, twin_b):
        stats = twin.records()[-1]["decoder"]
        assert stats["duplicate_id"] >= 1  # the other twin's frames
        assert stats["own"] >= 10  # its own echoes were told apart from the twin's
    # both were heard (neither vanished), each under its own epoch
    assert {r["epoch"] for r in listener.rx(2)} == {twin_a.epoch, twin_b.epoch}
    assert "two robots are sending frames with id 2" in caplog.text
    assert "another robot is sending frames with our id 2" in caplog.text


def test_a_recording_replayed_among_live_frames_is_one_warning_not_one_a_second(
    net: Net, caplog: pytest.LogCaptureFixture
) -> None:
    """Issue 21, item 11, over real UDP: one recorded frame of a live robot replayed every
    0.25 s for 6 s (no key needed): every replay counted, one warning, one event."""
    caplog.set_level(logging.WARNING, logger="marabunta.comms.codec")
    tap = net.tap()
    listener = net.robot(1, "listener")
    net.robot(2, "live")
    wait_for("robot 2 heard", lambda: len(listener.rx(2)) >= 3)
    recorded = None
    while recorded is None:
        frame = tap.recv(timeout=0.5)
        if frame is not None and sender_of(frame) == 2:
            recorded = frame
    stats = listener.rt.decoder.stats
    before = stats["replay"] + stats["clock_skew"]
    for _ in range(24):  # 6 s: past the window after 1 s, and six probe intervals
        time.sleep(0.25)
        tap.send(recorded)
    wait_for("the replays handled", lambda: stats["replay"] + stats["clock_skew"] - before >= 24)
    net.close()
    assert stats["replay"] + stats["clock_skew"] - before == 24
    assert stats["clock_skew"] >= 18  # all but the first second's are outside the window
    assert [e["robot"] for e in listener.events("clock_skew")] == [2]
    warned = [r for r in caplog.records if "robot 2's clock is off" in r.getMessage()]
    assert len(warned) == 1, [r.getMessage() for r in warned]
    assert len(listener.rx(2)) > 50  # the live robot was heard all along

"""The robot loop's per-tick path, made cheaper for a thousand mock robots on two cores, does
exactly what the plain code did: each fast path against an independent reference.

* the sim body's sub-step loop against the model of its docstring, written out plainly
  here (min/max clipping, the generator's noise pair by pair): bit for bit;
* a STATE frame built by :meth:`StateSender.next` against the stateless :func:`encode` of
  the same message, and bad values still refused with the field named;
* the receive drain: a calm read never asks for the thread's CPU clock (a system call),
  and a long read is still cut short by its CPU budget, the first batch charged;
* the UDP bus's per-sender sockets read through its own epoll and, where there is none,
  through the selector, with the same frames;
* the neighbour table's one-call receive and fresh poses against its update and fresh,
  the behaviour's used ids by set intersection against any collection of ids, and the
  keyed MAC state shared by one key's decoders and senders (never another key's).
"""

from __future__ import annotations

import math
import random
import select
import time
import uuid

import numpy as np
import pytest

from marabunta.body.sim import SimBody, SimOptions
from marabunta.comms import codec
from marabunta.comms.codec import StateMessage, StateSender, encode
from marabunta.comms.udp import UdpBus, UdpOptions
from marabunta.errors import CodecError
from marabunta.runtime import receive
from marabunta.runtime.clock import ManualClock
from marabunta.runtime.receive import CHECK_EVERY, Receiver

KEY = bytes(range(16))
NOW_NS = 1_700_000_000 * 10**9


# -- the sim body ------------------------------------------------------------------------


class ReferenceBody:
    """The sim body's model as its docstring states it, one sub-step at a time."""

    def __init__(self, body: SimBody) -> None:
        o = body.options
        self.o = o
        self.theta, self.x, self.y = body.theta, body.x, body.y
        self.rng = np.random.default_rng(o.seed)
        self.t0, self.steps, self.driven = body.t0, 0, False
        self.target, self.speed = self.theta, 0.0

    def advance(self, now: float) -> None:
        o = self.o
        due = math.floor((now - self.t0) / o.substep + 1e-9)
        if not self.driven:
            self.steps = max(self.steps, due)
            return
        half_l, r_max = 0.5 * o.wheel_base, o.max_wheel_speed / (0.5 * o.wheel_base)
        while self.steps < due:
            self.steps += 1
            r = ((self.target - self.theta + math.pi) % (2 * math.pi) - math.pi) / o.time_constant
            r = max(-r_max, min(r_max, r)) if abs(r) > r_max else r
            v_lim = o.max_wheel_speed - abs(r) * half_l
            v = min(v_lim, max(-v_lim, self.speed))
            n_r, n_l = self.rng.normal(0.0, o.wheel_noise, 2) if o.wheel_noise else (0.0, 0.0)
            v_r = min(max(v + r * half_l + n_r, -o.max_wheel_speed), o.max_wheel_speed)
            v_l = min(max(v - r * half_l + n_l, -o.max_wheel_speed), o.max_wheel_speed)
            step = (v_r - v_l) / o.wheel_base * o.substep
            self.theta = (self.theta + step + math.pi) % (2 * math.pi) - math.pi
            v_fwd = 0.5 * (float(v_r) + float(v_l)) * o.substep
            self.x += v_fwd * math.cos(self.theta)
            self.y += v_fwd * math.sin(self.theta)


@pytest.mark.parametrize(
    "opts",
    [
        {},
        {"max_wheel_speed": 0.05},  # saturated turns and clipped wheels
        {"wheel_noise": 0.0},
        {"wheel_noise": 0.4, "time_constant": 0.02, "substep": 0.003},  # clipping by noise
    ],
)
def test_the_sim_bodys_sub_steps_are_the_models_bit_for_bit(opts: dict) -> None:
    clock = ManualClock()
    options = SimOptions(x=1.0, y=2.0, heading=30.0, seed=11, **opts)
    body = SimBody(3, options, clock.monotonic)
    ref = ReferenceBody(body)
    rng = random.Random(5)
    for _ in range(400):  # 40 s: several noise blocks
        clock.advance(0.1)
        pose = body.pose()
        ref.advance(clock.t)
        assert (pose.x, pose.y, pose.heading) == (ref.x, ref.y, ref.theta)
        heading, speed = rng.uniform(-4, 4), rng.uniform(-0.5, 0.5)
        body.command(heading, speed)
        ref.advance(clock.t)
        ref.target, ref.speed, ref.driven = heading, speed, True


# -- the sender's frames ------------------------------------------------------------------


def test_the_senders_frames_are_the_stateless_encoders() -> None:
    rng = random.Random(2)
    sender = StateSender(KEY, 7, epoch=1234)
    for i in range(2000):
        heading = rng.choice([rng.uniform(-20.0, 20.0), math.pi, -math.pi, 0.0, -0.0])
        x = rng.choice([rng.uniform(-1e5, 1e5), 1e5, -1e5, 0.0])
        y = rng.uniform(-50.0, 50.0)
        t_ns = rng.randrange(0, 2**63)
        frame = sender.next(heading, x, y, t_ns)
        wrapped = math.remainder(heading, math.tau)
        assert frame == encode(StateMessage(7, 1234, i + 1, t_ns, wrapped, x, y), KEY)


@pytest.mark.parametrize(
    ("value", "field"),
    [
        ({"x": math.nan}, "x"),
        ({"y": math.inf}, "y"),
        ({"x": 1e5 + 1}, "x"),
        ({"heading": math.nan}, "heading"),
        ({"heading": "north"}, "heading"),
        ({"t_wall_ns": -1}, "t_wall_ns"),
        ({"t_wall_ns": 2**63}, "t_wall_ns"),
    ],
)
def test_a_bad_value_is_refused_by_name_and_the_seq_still_advances(value, field) -> None:
    sender = StateSender(KEY, 7, epoch=9)
    args = {"heading": 0.5, "x": 1.0, "y": 2.0, "t_wall_ns": 10, **value}
    with pytest.raises(CodecError, match=field):
        sender.next(**args)
    assert sender.seq == 1
    assert sender.next(0.5, 1.0, 2.0, 11) == encode(StateMessage(7, 9, 2, 11, 0.5, 1.0, 2.0), KEY)


def test_ints_and_numpy_floats_still_make_frames() -> None:
    sender = StateSender(KEY, 7, epoch=9)
    frame = sender.next(np.float64(0.25), 1, np.float64(2.0), 10)
    assert frame == encode(StateMessage(7, 9, 1, 10, 0.25, 1.0, 2.0), KEY)


# -- the receive drain ---------------------------------------------------------------------


class Frames:
    """A bus holding ``n`` frames; reading one moves the clock ``per_frame`` s."""

    def __init__(self, n: int, clock: ManualClock, per_frame: float = 0.0) -> None:
        self.left, self.clock, self.per_frame = n, clock, per_frame
        self.frame = bytes(codec.FRAME_SIZE)

    def recv_nowait(self) -> bytes | None:
        if self.left == 0:
            return None
        self.left -= 1
        self.clock.advance(self.per_frame)
        return self.frame

    def rx_queue(self) -> None:
        return None

    def arrival(self) -> None:
        return None


def receiver(bus: Frames, clock: ManualClock, period: float = 0.1) -> Receiver:
    rx = Receiver(bus, clock, period, lambda msg: None, accept_ids=None)  # type: ignore[arg-type]
    rx.decode = lambda data: None
    return rx


def test_a_calm_read_never_asks_for_the_threads_cpu_clock(monkeypatch) -> None:
    asked = []
    real = time.thread_time
    monkeypatch.setattr(receive.time, "thread_time", lambda: asked.append(1) or real())
    clock = ManualClock()
    bus = Frames(CHECK_EVERY - 1, clock)  # a calm tick's frames: fewer than a batch
    rx = receiver(bus, clock)
    rx.new_period()
    rx.before_tick(clock.t)
    assert bus.left == 0 and rx.stats["cut_short"] == 0
    assert asked == []


def test_a_long_read_is_cut_short_with_its_first_batch_charged(monkeypatch) -> None:
    """The thread's CPU clock stands still here, so only the first batch's real time (1 ms
    a frame, 32 ms a batch) can exhaust a 10 ms CPU budget: after the first batch."""
    monkeypatch.setattr(receive.time, "thread_time", lambda: 5.0)
    clock = ManualClock()
    bus = Frames(10 * CHECK_EVERY, clock, per_frame=1e-3)
    rx = receiver(bus, clock)
    n = rx.drain(until=clock.t + 100.0, cpu=0.010)
    assert n == CHECK_EVERY
    assert rx.stats["cut_short"] == 1
    # a budget the first batch leaves room for: cut after the batch that spends it
    monkeypatch.setattr(receive.time, "thread_time", iter(np.arange(5.0, 6.0, 0.004)).__next__)
    bus = Frames(10 * CHECK_EVERY, clock, per_frame=1e-4)  # 3.2 ms a batch
    rx = receiver(bus, clock)
    n = rx.drain(until=clock.t + 100.0, cpu=0.010)
    assert n == 3 * CHECK_EVERY  # 3.2 ms, then 3.2 + 4 ms, then 3.2 + 8 ms > 10 ms
    assert rx.stats["cut_short"] == 1


# -- the UDP bus's per-sender sockets -----------------------------------------------------------


@pytest.mark.parametrize("poller", ["epoll", "selector"])
def test_per_sender_sockets_read_every_senders_frames(poller: str, monkeypatch) -> None:
    port = random.Random(uuid.uuid4().int).randrange(20000, 60000)
    opts = UdpOptions(group="239.77.31.0", port=port, groups="per_sender")
    if poller == "selector":  # as where the platform has no epoll
        monkeypatch.delattr(select, "epoll")
    rx = UdpBus(0, opts)
    monkeypatch.undo()
    senders = [UdpBus(i, opts) for i in (1, 2, 3)]
    try:
        assert (rx._poller._epoll is None) == (poller == "selector")
        assert rx.subscribe({1, 2, 3, 4})
        assert rx.subscribe({1, 2})  # 3 and 4 left: their sockets out of the poll
        for round_ in range(3):
            for s in senders:
                s.send(bytes([s.robot_id, round_]) * 20)
        deadline = time.monotonic() + 5.0
        got: list[bytes] = []
        while len(got) < 6 and time.monotonic() < deadline:
            data = rx.recv_nowait()
            if data is None:
                time.sleep(0.001)
                continue
            got.append(data)
            assert rx.arrival() is not None  # the kernel's stamp of that very frame
        assert sorted(got) == sorted(bytes([i, r]) * 20 for i in (1, 2) for r in range(3))
        assert rx.recv_nowait() is None  # empty: None, no exception
        assert rx.stats["received"] == 6
        assert rx.recv(0.05) is None  # a blocking wait on the same poller, timed out
        senders[1].send(b"late" * 10)
        assert rx.recv(5.0) == b"late" * 10  # and woken by a frame
    finally:
        for bus in [rx, *senders]:
            bus.close()


# -- the receive path's routing and the log writer --------------------------------------------


def test_frames_of_robots_not_listened_to_are_dropped_by_their_claimed_id() -> None:
    clock = ManualClock()
    decoded: list[bytes] = []
    frames = [bytes([2, 1, 5, 0]) + bytes(36), bytes([2, 1, 5, 1]) + bytes(36), b"\x02\x01\x05"]
    frames += [bytes([2, 1, 4, 1]) + bytes(36)]  # sender 4 + 256 = 260
    queue = list(frames)
    bus = Frames(0, clock)
    bus.recv_nowait = lambda: queue.pop(0) if queue else None  # type: ignore[method-assign]
    rx = Receiver(bus, clock, 0.1, lambda msg: None, accept_ids={5, 260})  # type: ignore[arg-type]
    rx.decode = lambda data: decoded.append(data)  # type: ignore[assignment,func-returns-value]
    assert rx.dispatch(bus.recv_nowait, 10) == 4
    # the sender id of bytes 2..3, little-endian (codec.sender_of): 5 and 260 heard; 261 and
    # a frame too short to name one dropped before any MAC
    assert [codec.sender_of(d) for d in decoded] == [5, 260]
    assert rx.stats["not_a_neighbour"] == 2


def test_a_short_write_still_puts_every_line_in_the_log_in_order(tmp_path, monkeypatch) -> None:
    import os

    from marabunta.logs import jsonl

    real_write = os.write
    monkeypatch.setattr(jsonl.os, "write", lambda fd, data: real_write(fd, bytes(data[:7])))
    writer = jsonl.JsonlWriter(tmp_path / "log.jsonl", fsync_interval=0)
    lines = [f'{{"type":"tick","n":{i}}}' for i in range(5)]
    for line in lines[:3]:
        writer.write_line(line)
    writer.flush()
    for line in lines[3:]:
        writer.write_line(line)
    writer.flush()
    writer.close()
    assert (tmp_path / "log.jsonl").read_text() == "".join(f"{line}\n" for line in lines)


# -- the neighbour table, the behaviour's used ids, the shared MAC state ------------------


def test_the_tables_one_call_receive_is_update_after_a_membership_test() -> None:
    """``receive`` (one lock a frame) against ``update`` and ``in`` of a second table:
    the same joined flags and the same entries, frames out of order included."""
    from marabunta.comms.neighbours import NeighbourTable

    rng = random.Random(7)
    table, reference = NeighbourTable(ttl=1.0), NeighbourTable(ttl=1.0)
    for n in range(400):
        sender = rng.randrange(5)
        msg = StateMessage(sender, 1, n, rng.randrange(50), 0.1 * n, 0.0, 1.0)
        expected = sender not in reference
        reference.update(msg, t_rx=n * 0.01)
        assert table.receive(msg, n * 0.01) is expected
    for sender in range(5):
        assert table.get(sender) == reference.get(sender)


def test_the_fresh_poses_are_the_fresh_entries_states() -> None:
    """``fresh_poses`` against ``fresh``: the same senders (an entry exactly ``ttl`` old
    still fresh) with their states' positions and headings."""
    from marabunta.comms.neighbours import NeighbourTable
    from marabunta.geometry import Pose

    table = NeighbourTable(ttl=0.5)
    for sender, t_rx in enumerate([0.0, 0.25, 0.5, 0.75, 1.0]):
        table.update(StateMessage(sender, 1, 1, 10, 0.5 - sender, sender, -sender), t_rx=t_rx)
    for now in (0.5, 1.0, 1.25, 2.0):
        expected = {
            k: Pose(e.state.x, e.state.y, e.state.heading) for k, e in table.fresh(now).items()
        }
        assert table.fresh_poses(now) == expected
    assert sorted(table.fresh_poses(1.0)) == [2, 3, 4]  # (2 is 0.5 s old: still fresh)


def test_the_used_ids_are_the_configured_fresh_ones_whatever_holds_them() -> None:
    """``Behaviour.used``: the configured ids among the fresh ones, sorted, whether the
    behaviour keeps its neighbours in a frozenset (by intersection) or a list."""
    from marabunta.behaviour.base import Behaviour, Command
    from marabunta.geometry import Pose

    class Still(Behaviour):
        def __init__(self, neighbours) -> None:
            self.neighbours = neighbours

        def step(self, t, own, neighbours, obstacles=()) -> Command:
            return Command(own.heading, 0.0)

    fresh = {i: Pose(0.0, 0.0, 0.0) for i in (9, 3, 12, 5, 1)}
    expected = [3, 5, 9]
    for held in (frozenset({5, 3, 9, 7}), {5, 3, 9, 7}, [7, 9, 3, 5], (9, 7, 5, 3)):
        assert Still(held).used(fresh) == expected


def test_decoders_of_one_process_share_the_mac_state_of_their_own_key_only() -> None:
    """Decoders and senders of one key share one keyed MAC state and one id set; another
    key's decoder has its own: it refuses the first key's frames and takes its own."""
    other = bytes(range(100, 116))
    a1 = codec.Decoder(KEY, known_ids=range(10), own_id=1, wall_ns=lambda: NOW_NS)
    a2 = codec.Decoder(KEY, known_ids=range(10), own_id=2, wall_ns=lambda: NOW_NS)
    b = codec.Decoder(other, known_ids=range(10), own_id=3, wall_ns=lambda: NOW_NS)
    assert a1._proto is a2._proto and a1.known_ids is a2.known_ids
    assert b._proto is not a1._proto
    framed = StateSender(KEY, 4, wall_ns=lambda: NOW_NS).next(0.5, 1.0, 2.0)
    other_framed = StateSender(other, 6, wall_ns=lambda: NOW_NS).next(0.5, 1.0, 2.0)
    assert a1.decode(framed) is not None and a2.decode(framed) is not None
    assert b.decode(framed) is None and b.stats["tag"] == 1
    assert b.decode(other_framed) is not None
    assert a1.decode(other_framed) is None and a1.stats["tag"] == 1
    # many keys in one process (the cache starts over): each decoder still its own key's
    for n in range(70):
        key = bytes([n]) * 16
        dec = codec.Decoder(key, known_ids=range(10), own_id=1, wall_ns=lambda: NOW_NS)
        assert dec.decode(StateSender(key, 4, wall_ns=lambda: NOW_NS).next(0.1, 0.0, 0.0))
    assert a1.decode(StateSender(KEY, 5, wall_ns=lambda: NOW_NS).next(0.2, 0.0, 0.0))

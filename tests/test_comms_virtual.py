"""In-process virtual bus: fan-out, no self-delivery, seeded loss, bounded queue, timeouts."""

from __future__ import annotations

import threading
import time
import uuid
from collections.abc import Iterator

import pytest

from marabunta.comms import Decoder, StateSender, open_bus
from marabunta.comms.virtual import VirtualBus, VirtualOptions, channel_size
from marabunta.errors import CommsError, ConfigError

KEY = b"v" * 32


@pytest.fixture
def channel() -> str:
    return f"test-{uuid.uuid4().hex}"


@pytest.fixture
def trio(channel: str) -> Iterator[list[VirtualBus]]:
    buses = [VirtualBus(i, VirtualOptions(channel=channel)) for i in (1, 2, 3)]
    yield buses
    for bus in buses:
        bus.close()


def test_every_other_bus_receives_but_not_the_sender(trio: list[VirtualBus]) -> None:
    a, b, c = trio
    a.send(b"from-a")
    b.send(b"from-b")
    assert a.recv(0) == b"from-b" and a.recv(0) is None
    assert b.recv(0) == b"from-a" and b.recv(0) is None
    assert [c.recv(0), c.recv(0), c.recv(0)] == [b"from-a", b"from-b", None]
    assert (a.stats["sent"], c.stats["received"]) == (1, 2)


def test_channels_are_isolated(channel: str) -> None:
    with (
        VirtualBus(1, VirtualOptions(channel=channel)) as a,
        VirtualBus(2, VirtualOptions(channel=channel + "-other")) as b,
    ):
        a.send(b"x")
        assert b.recv(0) is None


def test_state_frames_end_to_end(trio: list[VirtualBus]) -> None:
    a, b, _ = trio
    sender = StateSender(KEY, a.robot_id, epoch=5)
    decoder = Decoder(KEY, known_ids=[1, 2, 3], own_id=b.robot_id)
    for i in range(3):
        a.send(sender.next(0.1 * i, 1.0, 2.0))
    got = [decoder.decode(b.recv(0) or b"") for _ in range(3)]
    assert [m.seq for m in got if m is not None] == [1, 2, 3]


def test_recv_timeout_is_honoured(trio: list[VirtualBus]) -> None:
    a = trio[0]
    start = time.monotonic()
    assert a.recv(timeout=0.05) is None
    elapsed = time.monotonic() - start
    assert 0.045 <= elapsed < 1.0
    start = time.monotonic()
    assert a.recv(timeout=0) is None
    assert a.recv(timeout=-1) is None
    assert time.monotonic() - start < 0.05


def wait_until_blocked(bus: VirtualBus, waiter: threading.Thread | None = None) -> None:
    """Return once a thread waits in ``bus.recv`` (no fixed sleep: poll the condition)."""
    deadline = time.monotonic() + 5
    while not bus._cond._waiters:  # type: ignore[attr-defined]
        assert time.monotonic() < deadline, "recv never blocked"
        if waiter is not None:
            waiter.join(0.001)


def test_blocking_recv_wakes_on_send_from_another_thread(trio: list[VirtualBus]) -> None:
    a, b, _ = trio
    done = threading.Event()

    def late_sender() -> None:
        wait_until_blocked(a)
        b.send(b"late")
        done.set()

    thread = threading.Thread(target=late_sender)
    thread.start()
    try:
        assert a.recv(timeout=None) == b"late"
    finally:
        thread.join(timeout=5)
    assert done.is_set()


def test_close_wakes_blocked_recv(trio: list[VirtualBus]) -> None:
    a = trio[0]
    result: list[BaseException | bytes | None] = []

    def reader() -> None:
        try:
            result.append(a.recv())
        except CommsError as err:
            result.append(err)

    thread = threading.Thread(target=reader)
    thread.start()
    wait_until_blocked(a, thread)
    a.close()
    thread.join(timeout=2)
    assert not thread.is_alive()
    assert len(result) == 1 and isinstance(result[0], CommsError)


def test_close_twice_leaves_channel_and_rejects_use(channel: str) -> None:
    a = VirtualBus(1, VirtualOptions(channel=channel))
    b = VirtualBus(2, VirtualOptions(channel=channel))
    assert channel_size(channel) == 2
    b.send(b"pending")
    a.close()
    a.close()
    assert a.closed and channel_size(channel) == 1
    b.send(b"after")  # goes nowhere, no error
    with pytest.raises(CommsError):
        a.recv(0)
    with pytest.raises(CommsError):
        a.send(b"x")
    b.close()
    assert channel_size(channel) == 0


def test_seeded_drops_are_repeatable_and_close_to_rate(channel: str) -> None:
    def run(seed: int) -> list[int]:
        with (
            VirtualBus(1, VirtualOptions(channel=channel)) as tx,
            VirtualBus(2, VirtualOptions(channel=channel, drop_rate=0.3, seed=seed)) as rx,
        ):
            for i in range(1000):
                tx.send(i.to_bytes(2, "little"))
            got = []
            while (frame := rx.recv(0)) is not None:
                got.append(int.from_bytes(frame, "little"))
            assert rx.stats["dropped"] + rx.stats["received"] == 1000
            return got

    first, again, other = run(7), run(7), run(8)
    assert first == again and first != other
    assert 600 < len(first) < 800  # 700 expected, > 6 sigma margin
    assert first == sorted(first)  # order kept


def test_drop_rate_one_drops_everything(channel: str) -> None:
    with (
        VirtualBus(1, VirtualOptions(channel=channel)) as tx,
        VirtualBus(2, VirtualOptions(channel=channel, drop_rate=1.0)) as rx,
    ):
        tx.send(b"x")
        assert rx.recv(0) is None and rx.stats["dropped"] == 1


def test_bounded_queue_drops_oldest_and_counts(channel: str) -> None:
    with (
        VirtualBus(1, VirtualOptions(channel=channel)) as tx,
        VirtualBus(2, VirtualOptions(channel=channel, max_queue=3)) as rx,
    ):
        for i in range(5):
            tx.send(bytes([i]))
        assert rx.pending() == 3 and rx.stats["overflow"] == 2
        assert [rx.recv(0), rx.recv(0), rx.recv(0), rx.recv(0)] == [b"\2", b"\3", b"\4", None]


def test_concurrent_senders_lose_nothing(channel: str) -> None:
    with VirtualBus(0, VirtualOptions(channel=channel)) as rx:
        senders = [VirtualBus(i, VirtualOptions(channel=channel)) for i in (1, 2, 3, 4)]

        def blast(bus: VirtualBus) -> None:
            for n in range(500):
                bus.send(bytes([bus.robot_id]) + n.to_bytes(2, "little"))

        threads = [threading.Thread(target=blast, args=(bus,)) for bus in senders]
        for t in threads:
            t.start()
        received = []
        while len(received) < 2000:
            frame = rx.recv(timeout=2)
            assert frame is not None
            received.append(frame)
        for t in threads:
            t.join()
        for bus in senders:
            bus.close()
        assert len(set(received)) == 2000 and rx.recv(0) is None
        per_sender = [[f for f in received if f[0] == i] for i in (1, 2, 3, 4)]
        assert all(group == sorted(group, key=lambda f: f[1:][::-1]) for group in per_sender)


@pytest.mark.parametrize(
    "settings,key",
    [
        ({"drop_rate": -0.1}, "drop_rate"),
        ({"drop_rate": 1.5}, "drop_rate"),
        ({"max_queue": 0}, "max_queue"),
        ({"channel": ""}, "channel"),
        ({"seed": "x"}, "seed"),
    ],
)
def test_options_validation(settings: dict[str, object], key: str) -> None:
    with pytest.raises(ConfigError) as info:
        open_bus("virtual", 1, settings)
    assert info.value.key == f"comms.settings.{key}"

"""The contract every comms backend keeps, run against every registered backend.

python-can tests its interfaces this way.  A backend added to the registry must
add a ``PAIRS`` entry (a context manager yielding two connected buses);
``test_every_registered_backend_has_a_case`` fails until it does.
"""

from __future__ import annotations

import contextlib
import dataclasses
import random
import socket
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from typing import Any

import pytest

from marabunta.comms import registry
from marabunta.comms.base import Bus
from marabunta.errors import CommsError, ConfigError


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


@contextlib.contextmanager
def virtual_pair() -> Iterator[tuple[Bus, Bus]]:
    settings = {"channel": f"contract-{uuid.uuid4().hex}"}
    with (
        registry.open_bus("virtual", 1, settings) as a,
        registry.open_bus("virtual", 2, settings) as b,
    ):
        yield a, b


@contextlib.contextmanager
def udp_pair() -> Iterator[tuple[Bus, Bus]]:
    group = f"239.255.{random.randrange(1, 255)}.{random.randrange(1, 255)}"
    settings = {"port": _free_udp_port(), "group": group}
    with registry.open_bus("udp", 1, settings) as a, registry.open_bus("udp", 2, settings) as b:
        yield a, b


@contextlib.contextmanager
def xbee_pair() -> Iterator[tuple[Bus, Bus]]:
    """digi-xbee on two emulated modules (real ptys); buses close before the emulator stops.

    Room for a burst: the contract sends 50 frames at once, more than a real module's
    buffers (and the bus's default queue) hold; the radio's limits are tested elsewhere.
    """
    from marabunta.emulators.xbee import ModuleConfig, XBeeEmulator

    with (
        XBeeEmulator(2, ModuleConfig(tx_buffer=8192, serial_buffer=8192)) as emu,
        registry.open_bus("xbee", 1, {"port": emu.path(0), "queue_depth": 64}) as a,
        registry.open_bus("xbee", 2, {"port": emu.path(1), "queue_depth": 64}) as b,
    ):
        yield a, b


PAIRS: dict[str, Callable[[], contextlib.AbstractContextManager[tuple[Bus, Bus]]]] = {
    "virtual": virtual_pair,
    "udp": udp_pair,
    "xbee": xbee_pair,
}
"""Backend name -> a context manager yielding two buses of one swarm."""

SETTLE = 5.0  # generous bound on a frame's arrival (loaded CI); never reached when all is well


def recv_one(bus: Bus, timeout: float = SETTLE) -> tuple[bytes, float | None] | None:
    """The next frame other than our own echo (some media loop broadcasts back)."""
    deadline = time.monotonic() + timeout
    while (left := deadline - time.monotonic()) > 0:
        got = bus.recv_timed(left)
        if got is not None:
            return got
    return None


def test_every_registered_backend_has_a_case() -> None:
    assert set(registry.names()) == set(PAIRS)


@pytest.fixture(params=sorted(PAIRS))
def pair(request: pytest.FixtureRequest) -> Iterator[tuple[Bus, Bus]]:
    with PAIRS[request.param]() as buses:
        yield buses


def test_a_frame_sent_is_received_by_the_other_bus(pair: tuple[Bus, Bus]) -> None:
    a, b = pair
    before = time.time()
    a.send(b"contract-frame-1")
    got = recv_one(b)
    assert got is not None and got[0] == b"contract-frame-1"
    stamp = got[1]
    if stamp is not None:  # a backend that knows arrival times gives wall-clock ones
        assert before - 1.0 <= stamp <= time.time() + 1.0
    assert a.stats["sent"] == 1 and b.stats["received"] >= 1


def test_many_frames_arrive_whole_and_in_order(pair: tuple[Bus, Bus]) -> None:
    a, b = pair
    frames = [bytes([i]) * 40 for i in range(50)]
    for f in frames:
        a.send(f)
    got = []
    for _ in frames:
        r = recv_one(b)
        assert r is not None
        got.append(r[0])
    assert got == frames


def test_recv_times_out_and_polls(pair: tuple[Bus, Bus]) -> None:
    _, b = pair
    assert b.recv(0) is None
    t = time.monotonic()
    assert b.recv(0.05) is None
    assert time.monotonic() - t >= 0.045  # waited (an upper bound would flake under load)


def test_close_is_idempotent_and_use_after_close_is_an_error(pair: tuple[Bus, Bus]) -> None:
    a, _ = pair
    a.close()
    a.close()
    assert a.closed
    with pytest.raises(CommsError, match="closed"):
        a.send(b"x")
    with pytest.raises(CommsError, match="closed"):
        a.recv(0)


def test_close_wakes_a_recv_blocked_in_another_thread(pair: tuple[Bus, Bus]) -> None:
    _, b = pair
    outcome: list[Any] = []

    def reader() -> None:
        try:
            outcome.append(b.recv(None))
        except CommsError as err:
            outcome.append(err)

    th = threading.Thread(target=reader, daemon=True)
    th.start()
    time.sleep(0.05)
    b.close()
    th.join(SETTLE)
    assert not th.is_alive()
    assert outcome and (outcome[0] is None or isinstance(outcome[0], CommsError))


def test_context_manager_closes(pair: tuple[Bus, Bus]) -> None:
    a, _ = pair
    with a as same:
        assert same is a
    assert a.closed


@pytest.mark.parametrize("name", sorted(PAIRS))
def test_options_are_frozen_dataclasses_and_unknown_keys_are_errors(name: str) -> None:
    cls = registry.options_class(name)
    assert dataclasses.is_dataclass(cls)
    params = getattr(cls, "__dataclass_params__", None)
    assert params is not None and params.frozen
    with pytest.raises(ConfigError, match=r"robot\.yaml: comms\.settings\.no_such_key"):
        registry.open_bus(name, 1, {"no_such_key": 1}, file="robot.yaml")

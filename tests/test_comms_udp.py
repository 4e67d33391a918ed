"""UDP bus over real loopback sockets (multicast, broadcast, unicast).

Every test uses a fresh free port and a random admin-scoped group so parallel
runs cannot hear each other.  All traffic stays on 127.0.0.0/8 (TTL 0).
"""

from __future__ import annotations

import errno
import random
import socket
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Callable, Iterator

import pytest

from marabunta.comms import Decoder, StateSender, open_bus
from marabunta.comms.udp import UdpBus, UdpOptions, parse_peer
from marabunta.errors import CommsError, ConfigError, DeviceUnavailable

KEY = b"u" * 32
_used_ports: set[int] = set()


def free_port() -> int:
    while True:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
            probe.bind(("127.0.0.1", 0))
            port = int(probe.getsockname()[1])
        if port not in _used_ports:
            _used_ports.add(port)
            return port


def random_group() -> str:
    return f"239.255.{random.randrange(1, 255)}.{random.randrange(1, 255)}"


def recv_all(bus: UdpBus, count: int, timeout: float = 2.0) -> list[bytes]:
    """Up to ``count`` frames, waiting at most ``timeout`` overall."""
    deadline = time.monotonic() + timeout
    frames: list[bytes] = []
    while len(frames) < count and (left := deadline - time.monotonic()) > 0:
        frame = bus.recv(timeout=left)
        if frame is not None:
            frames.append(frame)
    return frames


@pytest.fixture
def open_many() -> Iterator[Callable[..., list[UdpBus]]]:
    opened: list[UdpBus] = []

    def make(count: int, **settings: object) -> list[UdpBus]:
        buses = [UdpBus(i + 1, UdpOptions(**settings)) for i in range(count)]  # type: ignore[arg-type]
        opened.extend(buses)
        return buses

    yield make
    for bus in opened:
        bus.close()


def test_defaults_are_loopback_multicast() -> None:
    opts = UdpOptions()
    assert opts.mode == "multicast" and opts.interface == "127.0.0.1"
    assert opts.group.startswith("239.") and opts.effective_ttl == 0
    assert UdpOptions(interface="192.168.1.20").effective_ttl == 1
    assert UdpOptions(interface="192.168.1.20", ttl=4).effective_ttl == 4


@pytest.mark.parametrize("mode", ["multicast", "broadcast"])
def test_group_modes_reach_every_bus_including_own_loopback(
    mode: str, open_many: Callable[..., list[UdpBus]]
) -> None:
    buses = open_many(3, mode=mode, group=random_group(), port=free_port())
    for bus in buses:
        bus.send(f"from-{bus.robot_id}".encode())
    expected = {b"from-1", b"from-2", b"from-3"}
    for bus in buses:
        assert set(recv_all(bus, 3)) == expected
        assert bus.recv(timeout=0) is None
        assert bus.stats["sent"] == 1 and bus.stats["received"] == 3


def test_unicast_fan_out_skips_self(open_many: Callable[..., list[UdpBus]]) -> None:
    ports = [free_port() for _ in range(3)]
    peers = tuple(f"127.0.0.1:{p}" for p in ports)
    buses = [
        UdpBus(i + 1, UdpOptions(mode="unicast", port=p, peers=peers)) for i, p in enumerate(ports)
    ]
    try:
        for bus in buses:
            bus.send(bytes([bus.robot_id]))
        for bus in buses:
            others = {bytes([b.robot_id]) for b in buses if b is not bus}
            assert set(recv_all(bus, 2)) == others
            assert bus.recv(timeout=0.05) is None  # its own frame was not sent to itself
            assert bus.address == ("127.0.0.1", ports[bus.robot_id - 1])
    finally:
        for bus in buses:
            bus.close()


def test_state_frames_end_to_end_with_decoder(open_many: Callable[..., list[UdpBus]]) -> None:
    a, b, c = open_many(3, group=random_group(), port=free_port())
    senders = {bus.robot_id: StateSender(KEY, bus.robot_id, epoch=9) for bus in (a, b, c)}
    decoder = Decoder(KEY, known_ids=[1, 2, 3], own_id=a.robot_id)
    for bus in (a, b, c):
        frame = senders[bus.robot_id].next(0.5, 1.0, -1.0)
        if bus is a:
            decoder.note_sent(frame)  # our own frame, looped back: "own", not a duplicate id
        bus.send(frame)
    heard = {m.sender for m in map(decoder.decode, recv_all(a, 3)) if m is not None}
    assert heard == {2, 3} and decoder.stats["own"] == 1


def test_groups_on_one_port_do_not_cross_talk(open_many: Callable[..., list[UdpBus]]) -> None:
    port = free_port()
    (a,) = open_many(1, group="239.255.201.1", port=port)
    (b,) = open_many(1, group="239.255.201.2", port=port)
    a.send(b"only-a")
    assert recv_all(a, 1) == [b"only-a"]
    assert b.recv(timeout=0.05) is None


def test_ttl_zero_and_rcvbuf_applied(open_many: Callable[..., list[UdpBus]]) -> None:
    (bus,) = open_many(1, group=random_group(), port=free_port(), rcvbuf=65536)
    sock = bus._sock
    assert sock.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL) == 0
    assert sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF) >= 65536


def test_recv_timeout_returns_none_within_tolerance(
    open_many: Callable[..., list[UdpBus]],
) -> None:
    (bus,) = open_many(1, group=random_group(), port=free_port())
    start = time.monotonic()
    assert bus.recv(timeout=0.1) is None
    elapsed = time.monotonic() - start
    assert 0.095 <= elapsed < 0.6
    start = time.monotonic()
    assert bus.recv(timeout=0) is None
    assert time.monotonic() - start < 0.05


def test_close_twice_and_use_after_close() -> None:
    bus = UdpBus(1, UdpOptions(group=random_group(), port=free_port()))
    bus.close()
    bus.close()
    assert bus.closed
    with pytest.raises(CommsError, match="closed"):
        bus.send(b"x")
    with pytest.raises(CommsError, match="closed"):
        bus.recv(timeout=0)


def test_close_wakes_recv_blocked_in_another_thread() -> None:
    bus = UdpBus(1, UdpOptions(group=random_group(), port=free_port()))
    result: list[object] = []

    def reader() -> None:
        try:
            result.append(bus.recv())
        except CommsError as err:
            result.append(err)

    thread = threading.Thread(target=reader)
    thread.start()
    thread.join(timeout=0.05)  # real-socket wait: give the reader time to block
    bus.close()
    thread.join(timeout=2)
    assert not thread.is_alive()
    assert len(result) == 1 and isinstance(result[0], CommsError)


def test_transient_send_errors_are_counted_not_raised(
    open_many: Callable[..., list[UdpBus]], monkeypatch: pytest.MonkeyPatch
) -> None:
    (bus,) = open_many(1, group=random_group(), port=free_port())

    def fail(code: int) -> Callable[..., None]:
        def transmit(data: bytes, destination: tuple[str, int]) -> None:
            raise OSError(code, "injected")

        return transmit

    monkeypatch.setattr(bus, "_transmit", fail(errno.ENOBUFS))
    bus.send(b"x")
    bus.send(b"y")
    assert bus.stats["send_errors"] == 2 and bus.stats["sent"] == 0
    monkeypatch.setattr(bus, "_transmit", fail(errno.EINVAL))
    with pytest.raises(CommsError, match="send to") as info:
        bus.send(b"z")
    assert isinstance(info.value.__cause__, OSError)


def test_unicast_port_in_use_is_retryable() -> None:
    """EADDRINUSE may clear by itself (the old process exiting): DeviceUnavailable, exit 75."""
    port = free_port()
    peers = (f"127.0.0.1:{port}",)
    with UdpBus(1, UdpOptions(mode="unicast", port=port, peers=peers)):
        with pytest.raises(DeviceUnavailable, match=f"cannot open port {port}.*already running"):
            UdpBus(2, UdpOptions(mode="unicast", port=port, peers=peers))
        try:
            UdpBus(2, UdpOptions(mode="unicast", port=port, peers=peers))
        except DeviceUnavailable as err:
            assert err.key == "port"
            assert isinstance(err.__cause__, OSError) and err.__cause__.errno == errno.EADDRINUSE


def test_robot_processes_share_one_port() -> None:
    group, port = random_group(), free_port()
    child = textwrap.dedent(
        f"""
        from marabunta.comms.udp import UdpBus, UdpOptions
        with UdpBus(2, UdpOptions(group={group!r}, port={port})) as bus:
            bus.send(b"hello-from-child")
            while (frame := bus.recv(timeout=10)) not in (b"ack", None):
                pass
            print(frame)
        """
    )
    with UdpBus(1, UdpOptions(group=group, port=port)) as bus:
        proc = subprocess.Popen([sys.executable, "-c", child], stdout=subprocess.PIPE, text=True)
        try:
            deadline = time.monotonic() + 20
            while (frame := bus.recv(timeout=deadline - time.monotonic())) != b"hello-from-child":
                assert frame is not None, "no frame from the child process"
            bus.send(b"ack")
            out, _ = proc.communicate(timeout=20)
        finally:
            proc.kill()
            proc.wait()
    assert out.strip() == "b'ack'" and proc.returncode == 0


@pytest.mark.parametrize(
    "settings,key",
    [
        ({"mode": "carrier-pigeon"}, "mode"),
        ({"port": 0}, "port"),
        ({"port": 70000}, "port"),
        ({"group": "10.0.0.1"}, "group"),
        ({"group": "not-an-ip"}, "group"),
        ({"interface": "lo"}, "interface"),
        ({"ttl": 256}, "ttl"),
        ({"rcvbuf": -1}, "rcvbuf"),
        ({"broadcast_address": "x"}, "broadcast_address"),
        ({"mode": "unicast"}, "peers"),
        ({"mode": "unicast", "peers": ["127.0.0.1"]}, "peers[0]"),
        ({"mode": "unicast", "peers": ["127.0.0.1:1", "localhost:2"]}, "peers[1]"),
        ({"peers": "127.0.0.1:1"}, "peers"),
    ],
)
def test_options_validation(settings: dict[str, object], key: str) -> None:
    with pytest.raises(ConfigError) as info:
        open_bus("udp", 1, settings, file="robot.yaml")
    assert info.value.key == f"comms.settings.{key}"
    assert str(info.value).startswith(f"robot.yaml: comms.settings.{key}: ")


def test_peers_from_yaml_list_become_a_tuple() -> None:
    port = free_port()
    with open_bus(
        "udp", 1, {"mode": "unicast", "port": port, "peers": [f"127.0.0.1:{port}"]}
    ) as bus:
        assert bus.options.peers == (f"127.0.0.1:{port}",)


def test_parse_peer() -> None:
    assert parse_peer("127.0.0.1:47800") == ("127.0.0.1", 47800)
    for bad in ("127.0.0.1", "127.0.0.1:0", "127.0.0.1:x", ":1", "host:1"):
        with pytest.raises(ValueError):
            parse_peer(bad)


def test_recv_timed_carries_kernel_arrival_times(open_many: Callable[..., list[UdpBus]]) -> None:
    a, b = open_many(2, group=random_group(), port=free_port())
    a.send(b"warm-up")  # the kernel turns timestamping on asynchronously
    time.sleep(0.05)
    while b.recv(0.2) is not None:
        pass
    sent = []
    for i in range(3):
        sent.append(time.time())
        a.send(bytes([i]) * 8)
        time.sleep(0.1)
    got = [b.recv_timed(1.0) for _ in range(3)]
    read_at = time.time()
    for t_sent, item in zip(sent, got, strict=True):
        assert item is not None
        _data, stamp = item
        assert stamp is not None
        # stamped on arrival, not when read (up to 0.3 s later)
        assert t_sent - 0.001 <= stamp <= t_sent + 0.05 < read_at
    assert [g[0] for g in got if g] == [bytes([i]) * 8 for i in range(3)]

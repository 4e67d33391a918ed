"""The XBee module emulator: Digi's published frame examples, then the unmodified digi-xbee
library driving emulated modules on real ptys."""

from __future__ import annotations

import os
import random
import time
from collections.abc import Iterator

import pytest
import serial
from digi.xbee.devices import DigiMeshDevice, Raw802Device, RemoteXBeeDevice
from digi.xbee.exception import TimeoutException, TransmitException, XBeeException
from digi.xbee.models.address import XBee64BitAddress
from digi.xbee.models.protocol import XBeeProtocol
from digi.xbee.models.status import TransmitStatus
from digi.xbee.serial import FlowControl
from xbee_support import Lab, wait_for

from marabunta.emulators.xbee import (
    ChannelConfig,
    FrameParser,
    ModuleConfig,
    checksum,
    encode_frame,
)

# Frames printed in Digi's XBee user guides (start delimiter to checksum).
DIGI_TX_BROADCAST = (
    "7E 00 19 10 01 00 00 00 00 00 00 FF FF FF FE 00 00 48 65 6C 6C 6F 20 58 42 65 65 21 5A"
)
DIGI_RX_UNICAST = "7E 00 12 90 00 13 A2 00 41 AE B5 4E FF FE C1 54 78 44 61 74 61 C4"
DIGI_TX_STATUS = "7E 00 07 8B 47 FF FE 00 00 02 2E"
DIGI_ESCAPE_RAW = "7E 00 02 23 11 CB"  # the guides' escaping example: 0x11 becomes 7D 31
DIGI_ESCAPE_API2 = "7E 00 02 23 7D 31 CB"


@pytest.fixture
def lab() -> Iterator[Lab]:
    with Lab() as lab:
        yield lab


def frame_data(hex_frame: str) -> bytes:
    raw = bytes.fromhex(hex_frame)
    return raw[3:-1]


# -- the frame format, against Digi's examples ------------------------------------------------


@pytest.mark.parametrize("example", [DIGI_TX_BROADCAST, DIGI_RX_UNICAST, DIGI_TX_STATUS])
def test_encoder_reproduces_digis_example_frames(example: str) -> None:
    data = frame_data(example)
    assert encode_frame(data, api_mode=1) == bytes.fromhex(example)
    assert checksum(data) == bytes.fromhex(example)[-1]


def test_escaping_matches_digis_example_and_parser_undoes_it() -> None:
    data = frame_data(DIGI_ESCAPE_RAW)
    assert encode_frame(data, api_mode=2) == bytes.fromhex(DIGI_ESCAPE_API2)
    stats: dict = __import__("collections").Counter()
    parser = FrameParser(2, stats)
    out = [f for b in bytes.fromhex(DIGI_ESCAPE_API2) if (f := parser.feed(b)) is not None]
    assert out == [data] and not stats


def test_parser_drops_noise_bad_checksums_and_cut_frames() -> None:
    stats: dict = __import__("collections").Counter()
    good = bytes.fromhex(DIGI_TX_BROADCAST)
    bad = bytearray(good)
    bad[-1] ^= 0xFF
    stream = b"\x01\x02\x03" + bytes(bad) + good[:10] + good  # noise, bad sum, cut, good
    parser = FrameParser(2, stats)
    out = [f for b in stream if (f := parser.feed(b)) is not None]
    assert out == [frame_data(DIGI_TX_BROADCAST)]
    assert stats["garbage_bytes"] == 3
    assert stats["bad_checksum"] == 1
    assert stats["cut_short"] == 1


# -- raw bytes on the ptys, no library -------------------------------------------------------


def test_digis_broadcast_frame_reaches_the_other_module_with_the_senders_address(lab: Lab) -> None:
    emu = lab.radios(2, ModuleConfig(api_mode=1))
    a = serial.Serial(emu.path(0), 115200, timeout=2)
    b = serial.Serial(emu.path(1), 115200, timeout=2)
    try:
        a.write(bytes.fromhex(DIGI_TX_BROADCAST))
        status = a.read(11)
        received = b.read(4 + 12 + 11)
    finally:
        a.close()
        b.close()
    src = emu.modules[0].address.to_bytes(8, "big")
    rx = b"\x90" + src + b"\xff\xfe\xc2" + b"Hello XBee!"
    assert received == encode_frame(rx, 1)
    assert status == encode_frame(bytes((0x8B, 0x01, 0xFF, 0xFE, 0, 0, 0)), 1)


# -- the unmodified digi-xbee library -------------------------------------------------------


def test_digi_xbee_opens_and_reads_address_node_id_and_payload_limit(lab: Lab) -> None:
    emu = lab.radios(modules=[ModuleConfig(node_id="ant-7"), ModuleConfig(protocol="802.15.4")])
    t0 = time.monotonic()
    mesh = lab.device(emu.path(0))
    opened_in = time.monotonic() - t0
    raw = lab.device(emu.path(1), Raw802Device)
    assert mesh.get_64bit_addr() == XBee64BitAddress(emu.modules[0].address.to_bytes(8, "big"))
    assert mesh.get_node_id() == "ant-7"
    assert mesh.get_protocol() == XBeeProtocol.DIGI_MESH
    assert int.from_bytes(mesh.get_parameter("NP"), "big") == 73
    assert raw.get_protocol() == XBeeProtocol.RAW_802_15_4
    assert raw.get_node_id() == "XBEE-1"
    assert int.from_bytes(raw.get_parameter("NP"), "big") == 100
    # about ten synchronous AT queries; one answer racing the library costs its 4 s timeout
    assert opened_in < 3.5


def test_a_wrong_protocol_is_refused_by_the_library(lab: Lab) -> None:
    emu = lab.radios(1, ModuleConfig(protocol="802.15.4"))
    device = DigiMeshDevice(emu.path(0), 115200)
    with pytest.raises(XBeeException, match=r"(?i)protocol"):
        device.open()
    device.close()


def test_broadcast_reaches_every_other_module_with_the_right_source(lab: Lab) -> None:
    emu = lab.radios(4)
    devices = [lab.device(p) for p in emu.paths]
    heard: dict[int, list[tuple[str, bytes, bool]]] = {i: [] for i in range(4)}
    for i, d in enumerate(devices):
        d.add_data_received_callback(
            lambda m, i=i: heard[i].append(
                (str(m.remote_device.get_64bit_addr()), bytes(m.data), m.is_broadcast)
            )
        )
    for i, d in enumerate(devices):
        d.send_data_broadcast(f"from {i}".encode())
    assert wait_for(lambda: all(len(h) == 3 for h in heard.values()))
    for i, got in heard.items():
        expected = {
            (f"{emu.modules[j].address:016X}", f"from {j}".encode(), True)
            for j in range(4)
            if j != i
        }
        assert set(got) == expected


def test_unicast_reaches_only_its_destination(lab: Lab) -> None:
    emu = lab.radios(3)
    devices = [lab.device(p) for p in emu.paths]
    heard: dict[int, list[tuple[bytes, bool]]] = {1: [], 2: []}
    for i in (1, 2):
        devices[i].add_data_received_callback(
            lambda m, i=i: heard[i].append((bytes(m.data), m.is_broadcast))
        )
    dest = RemoteXBeeDevice(devices[0], XBee64BitAddress(emu.modules[2].address.to_bytes(8, "big")))
    devices[0].send_data(dest, b"just for 2")  # raises unless the status is Success
    assert wait_for(lambda: heard[2] == [(b"just for 2", False)])
    time.sleep(0.2)
    assert heard[1] == []
    nowhere = RemoteXBeeDevice(devices[0], XBee64BitAddress.from_hex_string("0013A200DEADBEEF"))
    with pytest.raises(TransmitException) as info:
        devices[0].send_data(nowhere, b"lost")
    assert info.value.status == TransmitStatus.ROUTE_NOT_FOUND


def test_oversized_payload_is_rejected_with_status_0x74(lab: Lab) -> None:
    emu = lab.radios(2, ModuleConfig(max_payload=50))
    sender, receiver = (lab.device(p) for p in emu.paths)
    heard: list[bytes] = []
    receiver.add_data_received_callback(lambda m: heard.append(bytes(m.data)))
    sender.send_data_broadcast(bytes(50))  # exactly NP: fine
    with pytest.raises(TransmitException) as info:
        sender.send_data_broadcast(bytes(51))
    assert info.value.status == TransmitStatus.PAYLOAD_TOO_LARGE
    assert wait_for(lambda: heard == [bytes(50)])
    assert emu.stats(0)["too_large"] == 1


@pytest.mark.parametrize("api_mode", [1, 2])
def test_escaping_round_trip_of_every_special_byte(lab: Lab, api_mode: int) -> None:
    emu = lab.radios(2, ModuleConfig(api_mode=api_mode))
    sender, receiver = (lab.device(p) for p in emu.paths)
    heard: list[bytes] = []
    receiver.add_data_received_callback(lambda m: heard.append(bytes(m.data)))
    rng = random.Random(api_mode)
    payloads = [bytes((0x7E, 0x7D, 0x11, 0x13)) * 10, bytes(range(0x70, 0x80))]
    payloads += [bytes(rng.choice((0x7E, 0x7D, 0x11, 0x13, rng.randrange(256))) for _ in range(40))
                 for _ in range(150)]  # fmt: skip
    # 152 frames after the ~10 AT queries of open(): frame ids pass 0x11, 0x13, 0x7D, 0x7E
    for p in payloads:
        sender.send_data_broadcast(p)
    assert wait_for(lambda: len(heard) == len(payloads))
    assert sorted(heard) == sorted(payloads)  # callbacks run on a thread pool: any order
    for i in (0, 1):
        assert emu.stats(i).get("bad_checksum", 0) == 0 == emu.stats(i).get("cut_short", 0)
    assert emu.stats(0)["tx_requests"] == len(payloads)
    assert sender.operating_mode.code == api_mode  # the library found the module's mode


def test_api_mode_1_with_software_flow_control_breaks_on_0x13_and_mode_2_does_not(
    lab: Lab,
) -> None:
    # XON/XOFF bytes are consumed by the host's tty (real termios on the pty): Digi's
    # 64-bit addresses start 0013A200, so API mode 1 cannot even read SH
    emu = lab.radios(modules=[ModuleConfig(api_mode=1), ModuleConfig(api_mode=2)] * 2)
    broken = DigiMeshDevice(
        emu.path(0), 115200, flow_control=FlowControl.SOFTWARE, _sync_ops_timeout=1
    )
    with pytest.raises(TimeoutException):
        broken.open()
    broken.close()
    ok = lab.device(emu.path(1), flow_control=FlowControl.SOFTWARE)
    assert str(ok.get_64bit_addr()) == f"{emu.modules[1].address:016X}"
    heard: list[bytes] = []
    ok.add_data_received_callback(lambda m: heard.append(bytes(m.data)))
    peer = lab.device(emu.path(3))
    peer.send_data_broadcast(b"x\x11\x13y")
    assert wait_for(lambda: heard == [b"x\x11\x13y"])


def test_loss_is_seeded_and_about_as_configured(lab: Lab) -> None:
    counts = []
    for _ in range(2):
        emu = lab.radios(2, channel=ChannelConfig(loss=0.3, seed=11))
        sender, receiver = (lab.device(p) for p in emu.paths)
        heard: list[bytes] = []
        receiver.add_data_received_callback(lambda m, h=heard: h.append(bytes(m.data)))
        for i in range(200):
            sender.send_data_broadcast(i.to_bytes(2, "big"))
        assert wait_for(lambda e=emu, h=heard: len(h) + e.stats(1).get("lost", 0) == 200)
        counts.append((len(heard), emu.stats(1)["lost"], sorted(heard)))
        lab.close()
    assert counts[0] == counts[1]  # same seed, same frames lost
    lost = counts[0][1]
    assert 0.3 * 200 - 4 * (200 * 0.3 * 0.7) ** 0.5 < lost < 0.3 * 200 + 4 * (200 * 0.21) ** 0.5


def test_unplug_removes_the_port_and_replug_brings_it_back(lab: Lab) -> None:
    emu = lab.radios(2)
    path = emu.path(0)
    d = lab.device(path)
    first = str(d.get_64bit_addr())
    d.close()
    emu.unplug(0)
    assert not os.path.exists(path)
    with pytest.raises(serial.SerialException):
        serial.Serial(path, 115200)
    emu.replug(0)
    again = lab.device(path)
    assert str(again.get_64bit_addr()) == first

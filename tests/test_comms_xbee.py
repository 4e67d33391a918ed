"""The ``xbee`` comms backend: digi-xbee, unmodified, against emulated modules on real ptys.

References are independent of the backend: frame sizes are measured on frames
built by the emulator's encoder and by digi-xbee itself, arithmetic is written
out by hand, and losses are counted by the emulator.
"""

from __future__ import annotations

import collections
import logging
import math
import os
import re
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace

import pytest
import yaml
from conftest import base_config, run_cli
from hypothesis import given, settings
from hypothesis import strategies as st
from xbee_support import Lab, drain, reference_split, wait_for

from marabunta import config
from marabunta.body import open_body
from marabunta.comms import FRAME_SIZE, Decoder, StateSender, keys, registry
from marabunta.comms.codec import CMD_FRAME_SIZE, Command, CommandDecoder, CommandOp, CommandSender
from marabunta.comms.labkey import LabSigner
from marabunta.comms.xbee import (
    API_RX_OVERHEAD,
    API_STATUS_SIZE,
    API_TX_OVERHEAD,
    ApiFramer,
    XBeeBus,
    XBeeOptions,
    air_time,
    link_load,
    slot_wait,
)
from marabunta.emulators.xbee import FrameParser, ModuleConfig, encode_frame
from marabunta.errors import CommsError, ConfigError, DeviceMismatch, DeviceUnavailable
from marabunta.logs.jsonl import read_records
from marabunta.runtime.clock import Clock
from marabunta.runtime.robot import RobotRuntime

KEY = b"x" * 32


@pytest.fixture
def lab() -> Iterator[Lab]:
    with Lab() as lab:
        yield lab


FRAME_T0_NS = 1_700_000_000_000_000_000
"""Wire timestamp of the test frames; decoders here take it as their own clock's now."""


def frames(sender: StateSender, n: int) -> list[bytes]:
    return [sender.next(0.1 * i, 1.0, 2.0, FRAME_T0_NS + i) for i in range(n)]


# -- options ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("settings", "message"),
    [
        ({"api_mode": 3}, "comms.settings.api_mode: must be 1 or 2, got 3"),
        (
            {"api_mode": 1, "flow_control": "software"},
            "comms.settings.api_mode: API mode 1 loses payload bytes 0x11/0x13",
        ),
        ({"protocol": "zigbee"}, "comms.settings.protocol: must be one of 'digimesh', '802.15.4'"),
        ({"baud": 300}, "comms.settings.baud: must be a serial rate from 1200"),
        (
            {"slot_period": 0.1, "slot_start": 0.08, "slot_end": 0.05},
            "comms.settings.slot_end: need 0 <= slot_start < slot_end <= slot_period",
        ),
        ({"broadcast_radius": 40}, "comms.settings.broadcast_radius: must be 0..32"),
        ({"send_rate": 0}, "comms.settings.send_rate: must be a positive rate"),
        ({"bogus": 1}, "comms.settings.bogus"),
    ],
)
def test_bad_settings_name_file_and_key(write_config, settings: dict, message: str) -> None:
    path = write_config(base_config(comms={"backend": "xbee", "settings": settings}))
    with pytest.raises(ConfigError, match="^" + re.escape(f"{path}: {message}")):
        config.load(path)


def test_registered_and_loads_without_opening_anything() -> None:
    assert registry.BACKENDS["xbee"] == "marabunta.comms.xbee:XBeeBus"
    assert registry.get_backend("xbee") is XBeeBus
    assert registry.options_class("xbee") is XBeeOptions


@pytest.mark.offclock
def test_missing_library_is_a_dependency_error_not_an_import_error() -> None:
    code = textwrap.dedent(
        """
        import sys
        sys.modules["digi"] = None  # as if digi-xbee were not installed
        from marabunta.comms import open_bus
        from marabunta.errors import DependencyError
        try:
            open_bus("xbee", 1, {"port": "/dev/null"})
        except DependencyError as err:
            print("DependencyError:", err)
        """
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True
    )
    assert out.stdout.startswith("DependencyError: comms backend 'xbee' needs the digi-xbee")
    assert "pip install digi-xbee" in out.stdout


# -- the load model, against frames actually built --------------------------------------------


def test_overheads_are_the_sizes_of_real_frames() -> None:
    from digi.xbee.models.address import XBee16BitAddress, XBee64BitAddress
    from digi.xbee.packets.common import TransmitPacket
    from digi.xbee.packets.raw import TX64Packet

    payload = bytes(FRAME_SIZE)
    tx = TransmitPacket(1, XBee64BitAddress.BROADCAST_ADDRESS, XBee16BitAddress.UNKNOWN_ADDRESS,
                        1, 0, rf_data=payload)  # fmt: skip
    tx64 = TX64Packet(1, XBee64BitAddress.BROADCAST_ADDRESS, 0, rf_data=payload)
    assert len(tx.output()) == FRAME_SIZE + API_TX_OVERHEAD["digimesh"]
    assert len(tx64.output()) == FRAME_SIZE + API_TX_OVERHEAD["802.15.4"]
    rx90 = encode_frame(b"\x90" + bytes(8) + b"\xff\xfe\xc2" + payload, 1)
    rx80 = encode_frame(b"\x80" + bytes(8) + b"\x28\x02" + payload, 1)
    assert len(rx90) == FRAME_SIZE + API_RX_OVERHEAD["digimesh"]
    assert len(rx80) == FRAME_SIZE + API_RX_OVERHEAD["802.15.4"]
    assert len(encode_frame(bytes(7), 1)) == API_STATUS_SIZE["digimesh"]
    assert len(encode_frame(bytes(3), 1)) == API_STATUS_SIZE["802.15.4"]


def test_load_check_by_hand_for_the_papers_swarm() -> None:
    # 11 robots at 10 Hz; each radio hears 10 others: 100 frames of 56 bytes plus its own
    # 10 statuses of 11 bytes per second, 10 bits a byte, escaping adds 4/256 on average
    out_bits = (100 * 56 + 10 * 11) * (1 + 4 / 256) * 10
    slow = link_load(11, 10.0, baud=9600)
    fast = link_load(11, 10.0, baud=115200)
    assert slow.serial_out == pytest.approx(out_bits / 9600)
    assert fast.serial_out == pytest.approx(out_bits / 115200)
    assert slow.overloaded and slow.worst[0] == "serial out" and slow.serial_out > 6
    assert not fast.overloaded
    # air: (40 payload + 54 MAC/mesh header + 6 PHY) bytes at 250 kbit/s plus 2.08 ms CSMA
    assert air_time(40) == pytest.approx(100 * 8 / 250_000 + 2.08e-3)
    assert fast.air == pytest.approx(110 * (3.2e-3 + 2.08e-3))
    # the factory default of DigiMesh (MT = 3 repeats) or re-flooding saturates the air
    assert link_load(11, 10.0, baud=115200, multi_transmit=3).air > 1
    assert link_load(11, 10.0, baud=115200, broadcast_radius=0).air == pytest.approx(11 * fast.air)


@pytest.mark.parametrize(
    ("now", "wait"),
    [(100.001, 0.029), (100.031, 0.0), (100.049, 0.0), (100.051, 0.079), (100.099, 0.031)],
)
def test_slot_wait(now: float, wait: float) -> None:
    # slot [30 ms, 50 ms) of a 100 ms period
    assert slot_wait(now, 0.1, 0.03, 0.05) == pytest.approx(wait, abs=1e-6)


# -- the framer ---------------------------------------------------------------------------------

NOISE = st.binary(max_size=12).map(lambda b: b.replace(b"\x7e", b""))


@settings(max_examples=200, deadline=None)
@given(
    st.sampled_from([1, 2]),
    st.lists(st.tuples(NOISE, st.binary(min_size=1, max_size=80)), max_size=8),
    st.integers(1, 7),
)
def test_framer_recovers_every_frame_from_noise_in_any_chunking(api_mode, parts, chunk) -> None:
    stream = b"".join(noise + encode_frame(data, api_mode) for noise, data in parts)
    framer = ApiFramer(escaped=api_mode == 2)
    out = []
    for i in range(0, len(stream), chunk):
        framer.feed(stream[i : i + chunk])
        while (f := framer.pop()) is not None:
            out.append(f[3:-1])
    assert out == [data for _, data in parts]
    assert framer.stats["rx_garbage_bytes"] == sum(len(n) for n, _ in parts)
    assert framer.stats["rx_bad_frames"] == 0


@pytest.mark.parametrize("api_mode", [1, 2])
def test_framer_drops_bad_checksums_cut_frames_and_absurd_lengths(api_mode: int) -> None:
    good = [encode_frame(bytes((0x90, i)) + bytes(20), api_mode) for i in range(4)]
    bad_sum = bytearray(good[1])
    bad_sum[-1] ^= 0x01
    huge = b"\x7e\xff\xff"  # a length field no module sends: must not swallow the stream
    cut = good[2][:9]
    framer = ApiFramer(escaped=api_mode == 2)
    framer.feed(good[0] + bytes(bad_sum) + huge + cut + good[3])
    out = []
    while (f := framer.pop()) is not None:
        out.append(f)
    if api_mode == 2:  # the next delimiter ends a cut frame at once
        assert out == [good[0], good[3]]
    else:  # length-delimited: the cut frame eats into the next one; both are dropped
        framer.flush()
        assert good[0] in out and good[1] not in out
    assert framer.stats["rx_bad_frames"] >= 3


# -- the bus on emulated modules ------------------------------------------------------------------


def test_start_up_reads_the_module(lab: Lab) -> None:
    emu = lab.radios(modules=[ModuleConfig(node_id="ant-4"), ModuleConfig(protocol="802.15.4")])
    mesh = lab.bus(4, emu.path(0))
    raw = lab.bus(5, emu.path(1), protocol="802.15.4")
    assert mesh.info.address == f"{emu.modules[0].address:016X}"
    assert mesh.info.node_id == "ant-4" and mesh.info.max_payload == 73
    assert mesh.info.api_mode == 2 and mesh.info.multi_transmit == 0
    assert raw.info.max_payload == 100 and raw.info.address == f"{emu.modules[1].address:016X}"


@pytest.mark.parametrize("protocol", ["digimesh", "802.15.4"])
def test_broadcast_frames_reach_every_other_robot(lab: Lab, protocol: str) -> None:
    emu = lab.radios(3, ModuleConfig(protocol=protocol))
    buses = [lab.bus(rid, emu.path(rid - 1), protocol=protocol) for rid in (1, 2, 3)]
    sent = {}
    for bus in buses:
        sent[bus.robot_id] = frames(StateSender(KEY, bus.robot_id, epoch=7), 3)
    t0 = time.time()
    for i in range(3):
        for bus in buses:
            bus.send(sent[bus.robot_id][i])
        time.sleep(0.05)
    for bus in buses:
        assert wait_for(lambda b=bus: b.pending() == 6)
        got = drain(bus)
        others = {rid for rid in sent if rid != bus.robot_id}
        assert sorted(data for data, _ in got) == sorted(f for r in others for f in sent[r])
        assert all(t0 - 1 < stamp < time.time() + 1 for _, stamp in got)  # wall-clock arrival
        # identity from the authenticated frame: the decoder names the senders
        decoder = Decoder(
            KEY, known_ids={1, 2, 3}, own_id=bus.robot_id, wall_ns=lambda: FRAME_T0_NS
        )
        assert {decoder.decode(data).sender for data, _ in got} == others
    assert all(b.stats["tx_confirmed"] == 3 and b.stats["tx_failed"] == 0 for b in buses)


def test_a_frame_beyond_eight_fragments_raises_and_a_small_module_limit_is_refused(
    lab: Lab,
) -> None:
    emu = lab.radios(modules=[ModuleConfig(), ModuleConfig(max_payload=FRAME_SIZE - 1)])
    bus = lab.bus(1, emu.path(0))
    bus.send(bytes(8 * (73 - 5)))  # eight fragments of 73 bytes: the most one frame takes
    with pytest.raises(
        CommsError, match="545 bytes exceed the 544 that 8 fragments of the radio's maximum"
    ):
        bus.send(bytes(8 * (73 - 5) + 1))
    with pytest.raises(DeviceMismatch, match=r"carries at most 39 bytes per frame \(NP\), a state"):
        lab.bus(2, emu.path(1))
    # the refused start-up closed the port: another process can open it
    probe = lab.device(emu.path(1))
    assert probe.get_node_id() == "XBEE-1"


def test_np_too_small_stops_marabunta_run_with_one_line(lab: Lab, write_config) -> None:
    emu = lab.radios(1, ModuleConfig(max_payload=32))
    path = write_config(base_config(comms={"backend": "xbee", "settings": {"port": emu.path(0)}}))
    proc = run_cli("run", "--config", str(path), "--duration", "1", cwd=path.parent)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr
    assert "carries at most 32 bytes per frame (NP), a state frame needs 40" in lines[0]


def test_marabunta_check_opens_the_radio_and_runs_the_load_check(lab: Lab, write_config) -> None:
    emu = lab.radios(modules=[ModuleConfig(baud=9600), ModuleConfig(baud=115200)])
    for port, baud, warns in ((emu.path(0), 9600, True), (emu.path(1), 115200, False)):
        settings = {"port": port, "baud": baud, "swarm_size": 11, "send_rate": 10}
        path = write_config(base_config(comms={"backend": "xbee", "settings": settings}))
        proc = run_cli("check", "--config", str(path), cwd=path.parent)
        assert proc.returncode == 0, proc.stderr
        assert ("radio link overloaded, the serial out link needs 604%" in proc.stderr) is warns
        assert ("overloaded" in proc.stderr) is warns
    assert emu.stats(0)["at_commands"] >= 10 and emu.stats(1)["at_commands"] >= 10


@pytest.mark.offclock
def test_missing_port_exits_75_with_one_line(write_config, tmp_path: Path) -> None:
    port = str(tmp_path / "no-such-radio")
    path = write_config(base_config(comms={"backend": "xbee", "settings": {"port": port}}))
    proc = run_cli("run", "--config", str(path), "--duration", "1", cwd=path.parent)
    assert proc.returncode == 75, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and f"cannot open radio on {port}" in lines[0]


def test_wrong_api_mode_or_a_silent_module_is_refused_and_the_port_stays_usable(lab: Lab) -> None:
    emu = lab.radios(modules=[ModuleConfig(api_mode=1), ModuleConfig(mute=True)])
    with pytest.raises(DeviceMismatch, match=r"is in API mode 1, comms\.settings\.api_mode is 2"):
        lab.bus(1, emu.path(0))
    assert lab.bus(1, emu.path(0), api_mode=1).info.api_mode == 1  # not left locked
    with pytest.raises(DeviceUnavailable, match="no answer at 115200 baud"):
        lab.bus(2, emu.path(1), timeout=0.3)
    emu.configure(1, mute=False)
    assert lab.bus(2, emu.path(1)).info.node_id == "XBEE-1"


def test_garbage_on_the_serial_line_is_counted_and_dropped(lab: Lab) -> None:
    emu = lab.radios(2)
    tx, rx = lab.bus(1, emu.path(0)), lab.bus(2, emu.path(1))
    good = frames(StateSender(KEY, 1, epoch=3), 4)
    tx.send(good[0])
    assert wait_for(lambda: rx.pending() == 1)
    src = emu.modules[0].address.to_bytes(8, "big")
    valid = encode_frame(b"\x90" + src + b"\xff\xfe\xc2" + good[1], 2)
    bad_sum = bytearray(valid)
    bad_sum[-1] ^= 0x55
    junk = b"\x00\xff\x10\x11noise" + bytes(bad_sum) + valid[:20] + b"\x7e\x00"
    emu.inject(1, junk)
    tx.send(good[2])
    emu.inject(1, b"\x7e\xff\xff")  # a frame announcing 65535 bytes
    tx.send(good[3])
    assert wait_for(lambda: rx.pending() == 3)
    assert [d for d, _ in drain(rx)] == [good[0], good[2], good[3]]
    assert rx.stats["rx_bad_frames"] >= 3  # bad checksum, cut short, impossible length
    assert rx.stats["rx_garbage_bytes"] >= 9
    assert rx.connected


def test_frames_reach_recv_in_serial_order_whatever_order_callbacks_run(lab: Lab) -> None:
    # digi-xbee runs data callbacks on a thread pool: simulate the later frame's running first
    emu = lab.radios(1)
    bus = lab.bus(1, emu.path(0))
    p1, p2, p3, p4 = (bytes((i,)) * 40 for i in range(1, 5))
    for p in (p1, p2, p3, p4):
        bus._on_serial_data(p)  # what the framer does as each frame comes off the line
    bus._on_data(SimpleNamespace(data=bytearray(p2), timestamp=2.0))
    assert bus.recv(0.0) is None  # held: p1 came first on the line
    bus._on_data(SimpleNamespace(data=bytearray(p1), timestamp=1.0))
    assert [bus.recv(0.0), bus.recv(0.0)] == [p1, p2]
    bus._on_data(SimpleNamespace(data=bytearray(p4), timestamp=4.0))  # p3's never comes
    assert bus.recv_timed(5.0) == (p4, 4.0)  # given up on p3 after RELEASE_HOLD
    assert bus.stats["rx_unclaimed"] == 1 and bus.recv(0.0) is None


# -- frames larger than one payload: fragments ------------------------------------------------

LAB_KEY = LabSigner.generate()


def commands(n: int) -> list[bytes]:
    """``n`` signed START frames of the lab (128 bytes each), issued now."""
    sender = CommandSender(KEY, 65534, LAB_KEY)
    t_at = int((time.time() + 5) * 1e9)
    return [sender.frame(Command(CommandOp.START, f"r{i}", t_at)) for i in range(n)]


def air_payloads(fd: int, n: int, timeout: float = 10.0) -> list[bytes]:
    """The first ``n`` radio payloads a module put on its host line, read as plain bytes from
    its pty and parsed by the emulator's own framer (digi-xbee and the bus play no part)."""
    parser, out = FrameParser(2, collections.Counter()), []
    deadline = time.monotonic() + timeout
    while len(out) < n and time.monotonic() < deadline:
        try:
            data = os.read(fd, 4096)
        except BlockingIOError:
            time.sleep(0.01)
            continue
        for b in data:
            frame = parser.feed(b)
            if frame is not None and frame[0] in (0x90, 0x80):  # Receive Packet, RX 64-bit
                out.append(frame[12:] if frame[0] == 0x90 else frame[11:])
    return out


@pytest.mark.parametrize("protocol", ["digimesh", "802.15.4"])
def test_a_signed_command_crosses_as_fragments_and_state_frames_keep_their_bytes(
    lab: Lab, protocol: str
) -> None:
    emu = lab.radios(3, ModuleConfig(protocol=protocol))
    tx = lab.bus(1, emu.path(0), protocol=protocol)
    rx = lab.bus(2, emu.path(1), protocol=protocol)
    air = os.open(emu.path(2), os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY)  # a third radio
    try:
        state = frames(StateSender(KEY, 1, epoch=3), 2)
        (cmd,) = commands(1)
        assert len(cmd) == CMD_FRAME_SIZE == 128
        for f in (state[0], cmd, state[1]):
            tx.send(f)
        assert wait_for(lambda: rx.pending() == 3)
        # recv sees the whole command, between the state frames, as a UDP bus would give it
        assert [d for d, _ in drain(rx)] == [state[0], cmd, state[1]]
        decoder = CommandDecoder(KEY, LAB_KEY.verifier())
        assert decoder.decode(cmd) is not None and decoder.stats["accepted"] == 1
        # the air: a state frame is its own 40 bytes, the command two fragments within NP
        got = air_payloads(air, 4)
    finally:
        os.close(air)
    np_ = {"digimesh": 73, "802.15.4": 100}[protocol]
    assert got[0] == state[0] and got[3] == state[1] and len(got[0]) == FRAME_SIZE
    msg_id = got[1][1] | got[1][2] << 8
    assert got[1:3] == reference_split(cmd, np_, msg_id) and len(got[1]) == np_
    assert tx.stats["sent"] == 3 and tx.stats["tx_written"] == 4 and tx.stats["tx_fragmented"] == 1
    assert wait_for(lambda: tx.stats["tx_confirmed"] == 4)
    assert rx.stats["frag_reassembled"] == 1 and rx.stats["frag_received"] == 2
    assert all(rx.stats[k] == 0 for k in ("frag_malformed", "frag_duplicate",
                                           "frag_out_of_order", "frag_incomplete"))  # fmt: skip


def test_lost_duplicated_reordered_and_garbage_fragments_are_counted_and_dropped(
    lab: Lab,
) -> None:
    emu = lab.radios(2, ModuleConfig(serial_buffer=4096))  # room for the whole injection
    rx = lab.bus(2, emu.path(1))
    c1, c2, c3, c4, c5 = commands(5)
    s1 = emu.modules[0].address.to_bytes(8, "big")
    s2 = (0x0013A20041B7FFFF).to_bytes(8, "big")  # another radio, not emulated

    def heard(src: bytes, payload: bytes) -> bytes:  # a Receive Packet on the host line
        return encode_frame(b"\x90" + src + b"\xff\xfe\xc2" + payload, 2)

    m1, m2 = reference_split(c1, 73, 1), reference_split(c2, 73, 2)
    m3 = reference_split(c3, 50, 3)  # a sender with NP 50: three fragments
    m4, m5 = reference_split(c4, 73, 4), reference_split(c5, 73, 4)  # one id, two sources
    assert len(m1) == len(m2) == 2 and len(m3) == 3
    line = [
        (s1, m1[0]), (s1, m1[0]), (s1, m1[1]),  # a duplicate: delivered once
        (s1, m2[1]), (s1, m2[0]),  # swapped: both dropped
        (s1, m3[0]), (s1, m3[2]), (s1, m3[1]),  # the middle one lost (then late)
        (s1, b"\xf1"), (s1, b"\xf1\x09\x00\x00\x01xyz"), (s1, b"\xf1\x09\x00\x05\x02" + bytes(60)),
        (s2, m4[0]), (s1, m5[0]), (s2, m4[1]), (s1, m5[1]),  # two sources interleaved
    ]  # fmt: skip
    (barrier,) = frames(StateSender(KEY, 1, epoch=3), 1)  # a state frame last: all came
    emu.inject(1, b"".join(heard(src, p) for src, p in [*line, (s1, barrier)]))
    got: list[bytes] = []
    assert wait_for(lambda: got.extend(d for d, _ in drain(rx)) or barrier in got)
    assert got == [c1, c4, c5, barrier]
    decoder = CommandDecoder(KEY, LAB_KEY.verifier())
    assert all(decoder.decode(c) is not None for c in got[:3])  # each one whole and signed
    stats = {k: v for k, v in rx.stats.items() if k.startswith("frag_")}
    assert stats == {
        "frag_received": 15,
        "frag_reassembled": 3,
        "frag_malformed": 3,
        "frag_duplicate": 1,
        "frag_out_of_order": 4,  # m2: both; m3: the one after the gap, and the late one
        "frag_incomplete": 2,  # m2, m3
    }
    assert rx.stats["rx_bad_frames"] == 0 and rx.recv(0.0) is None


def test_closing_a_bus_lets_what_it_queued_go_out_first(lab: Lab) -> None:
    """The lab's ``broadcast`` closes its bus right after its last repeat: that repeat (two
    fragments) and the frames queued before it must still leave."""
    emu = lab.radios(2, ModuleConfig(baud=9600))  # 9600 baud: ~0.1 s a fragment on the line
    tx = lab.bus(1, emu.path(0), baud=9600)
    rx = lab.bus(2, emu.path(1), baud=9600)
    state = frames(StateSender(KEY, 1, epoch=3), 3)
    (cmd,) = commands(1)
    for f in (*state, cmd):
        tx.send(f)
    tx.close()
    assert wait_for(lambda: rx.pending() == 4)
    assert [d for d, _ in drain(rx)] == [*state, cmd]
    assert tx.stats["tx_written"] == 5 and tx.stats["tx_dropped"] == 0


def test_a_slow_radio_never_makes_send_wait(lab: Lab) -> None:
    emu = lab.radios(2, ModuleConfig(status_delay=2.0))  # 2 s to confirm each transmit
    tx, rx = lab.bus(1, emu.path(0)), lab.bus(2, emu.path(1))
    t0 = time.monotonic()
    for f in frames(StateSender(KEY, 1, epoch=3), 5):
        tx.send(f)
        time.sleep(0.05)
    took = time.monotonic() - t0
    assert wait_for(lambda: rx.pending() == 5, timeout=1.5)  # delivered long before confirmed
    assert tx.stats["tx_confirmed"] == 0 and tx.stats["sent"] == 5
    assert took < 1.5  # five waits for a status would take 10 s
    assert wait_for(lambda: tx.stats["tx_confirmed"] == 5)


def runtime_on(bus: XBeeBus, tmp_path: Path, rid: int = 1) -> RobotRuntime:
    data = base_config(
        rid,
        robot={"id": rid, "role": "follower"},
        swarm={"size": 3, "key_file": "swarm.key"},
        network={"kind": "ring", "k": 2},
        comms={"backend": "xbee", "settings": {"port": bus.options.port}},
    )
    key = keys.generate_key(tmp_path / "swarm.key", overwrite=True)
    cfg = config.from_mapping(data, source="robot.yaml", base_dir=tmp_path)
    clock = Clock()
    body = open_body("sim", rid, cfg.body_options, clock=clock.monotonic)
    return RobotRuntime(cfg, clock=clock, bus=bus, body=body, key=key, run_id="x")


class BlockingXBeeBus(XBeeBus):
    """The design docs/xbee.md rejects, for the test below to fail on: ``send`` waits for
    the radio's Transmit Status (digi-xbee's ``send_data_broadcast``)."""

    def _send(self, data: bytes) -> None:
        self._device.send_data_broadcast(bytes(data))
        self.stats["tx_written"] += 1


def loop_on_a_100ms_radio(lab: Lab, tmp_path: Path, kind: type[XBeeBus]):
    """Run a robot 3 s on a radio that confirms each transmit after 100 ms; the sorted send
    times (what the loop spends in the bus per frame), sorted lateness, summary, bus."""
    emu = lab.radios(2, ModuleConfig(status_delay=0.1))
    bus = kind(1, XBeeOptions(port=emu.path(0)))
    lab._closers.append(bus.close)
    lab.bus(2, emu.path(1))
    took: list[float] = []
    send = bus.send

    def timed_send(data: bytes) -> None:
        t0 = time.perf_counter()
        send(data)
        took.append(time.perf_counter() - t0)

    bus.send = timed_send  # type: ignore[method-assign]
    summary = runtime_on(bus, tmp_path).run(3.0)
    return sorted(took), sorted(summary.lateness), summary, bus


def test_loop_keeps_its_schedule_with_a_100ms_radio(lab: Lab, tmp_path: Path) -> None:
    """Queued, a send takes microseconds and the median tick starts well under 1 ms late.
    Waiting for the status (the blocking design) spends the radio's 100 ms in every send,
    and the loop, catching up, starts ticks 40-50 ms late at the median."""
    took, late, summary, bus = loop_on_a_100ms_radio(lab, tmp_path, XBeeBus)
    assert summary.ticks + summary.overruns == 31  # deadlines 0, 0.1, ..., 3.0 s
    assert len(took) >= 25
    assert took[int(0.9 * len(took))] < 0.01, took
    assert late[len(late) // 2] < 0.02, late
    assert bus.stats["tx_confirmed"] >= 25


def test_the_blocking_design_fails_the_schedule_test(lab: Lab, tmp_path: Path) -> None:
    """The test above can tell the designs apart: the blocking bus breaks both its bounds."""
    took, late, _summary, _bus = loop_on_a_100ms_radio(lab, tmp_path, BlockingXBeeBus)
    assert took[len(took) // 2] >= 0.09  # every send waited for the 100 ms status
    assert late[len(late) // 2] >= 0.02


def test_unplugged_radio_is_reported_and_reopened(lab: Lab, tmp_path: Path, caplog) -> None:
    caplog.set_level(logging.WARNING, logger="marabunta.comms.xbee")
    emu = lab.radios(2)
    bus = lab.bus(1, emu.path(0), reopen_interval=0.2)
    peer = lab.bus(2, emu.path(1))
    runtime = runtime_on(bus, tmp_path)
    timers = [threading.Timer(1.5, emu.unplug, (0,)), threading.Timer(3.0, emu.replug, (0,))]
    for t in timers:
        t.start()
    heard = []
    stop = threading.Event()

    def listen() -> None:
        while not stop.is_set():
            got = peer.recv_timed(0.1)
            if got:
                heard.append(time.monotonic())

    listener = threading.Thread(target=listen)
    listener.start()
    t0 = time.monotonic()
    try:
        summary = runtime.run(6.0)
    finally:
        stop.set()
        listener.join()
        for t in timers:
            t.cancel()
    footer = next(r for r in read_records(summary.log_path) if r["type"] == "footer")
    assert summary.ticks + summary.overruns == 61 and summary.stop_reason == "duration reached"
    assert footer["bus"]["disconnects"] == 1 and footer["bus"]["reconnects"] == 1
    assert footer["bus"]["send_errors"] >= 5  # ticks while unplugged: dropped, counted
    messages = [r.getMessage() for r in caplog.records]
    assert any("lost" in m for m in messages) and any("is back" in m for m in messages)
    assert any(t - t0 > 3.5 for t in heard)  # frames flow again after the replug
    assert not any(2.0 < t - t0 < 2.9 for t in heard)  # and not while it was out


def test_tdma_frames_leave_only_in_their_slot(lab: Lab) -> None:
    emu = lab.radios(2)
    tx = lab.bus(1, emu.path(0), slot_period=0.2, slot_start=0.1, slot_end=0.12)
    rx = lab.bus(2, emu.path(1))
    for f in frames(StateSender(KEY, 1, epoch=3), 12):
        tx.send(f)
        time.sleep(0.15)
    assert wait_for(lambda: rx.pending() >= 10)
    phases = [stamp % 0.2 for _, stamp in drain(rx)]
    # written at 0.10..0.12 s into the period; serial in, air and serial out add ~12 ms
    inside = [p for p in phases if 0.1 <= p < 0.12 + 0.06]
    assert len(inside) >= 0.8 * len(phases), phases


def _run_swarm_in_process(lab: Lab, baud: int, caplog) -> tuple[list[XBeeBus], object]:
    emu = lab.radios(11, ModuleConfig(baud=baud))
    with caplog.at_level(logging.WARNING, logger="marabunta.comms.xbee"):
        buses = [
            lab.bus(rid, emu.path(rid), baud=baud, swarm_size=11, send_rate=10.0)
            for rid in range(11)
        ]
    senders = [StateSender(KEY, rid, epoch=1) for rid in range(11)]
    for tick in range(30):
        for bus, sender in zip(buses, senders, strict=True):
            bus.send(sender.next(0.0, 0.0, 0.0, tick))
        time.sleep(0.1)
    return buses, emu


def _received(buses: list[XBeeBus], quiet: float = 1.0, limit: float = 60.0) -> dict[int, int]:
    """Frames each bus received, drained until none arrives for ``quiet`` s (a fixed
    wait after sending lost frames still on their way on a busy machine)."""
    counts = dict.fromkeys((b.robot_id for b in buses), 0)
    end = time.monotonic() + limit
    last = time.monotonic()
    while time.monotonic() < end and time.monotonic() - last < quiet:
        time.sleep(0.1)
        for b in buses:
            if n := len(drain(b)):
                counts[b.robot_id] += n
                last = time.monotonic()
    return counts


def test_9600_baud_overloads_11_robots_at_10_hz_and_the_load_check_says_so(
    lab: Lab, caplog
) -> None:
    buses, emu = _run_swarm_in_process(lab, 9600, caplog)
    warned = [r for r in caplog.records if "overloaded" in r.getMessage()]
    assert len(warned) == 11 and "serial out" in warned[0].getMessage()
    received = sum(_received(buses).values())
    assert emu.total("serial_overflow") > 0
    # the emulator's loss agrees with the load check's utilisation: delivered ≈ 1/load
    load = buses[0].load
    assert load is not None and load.serial_out > 6
    expected = 1.0 / load.serial_out
    assert 0.5 * expected < received / (11 * 10 * 30) < 1.5 * expected


def test_115200_baud_carries_11_robots_at_10_hz(lab: Lab, caplog) -> None:
    buses, emu = _run_swarm_in_process(lab, 115200, caplog)
    assert not [r for r in caplog.records if "overloaded" in r.getMessage()]
    received = collections.Counter(_received(buses))
    assert emu.total("serial_overflow") == 0 and emu.total("tx_overflow") == 0
    assert all(n == 10 * 30 for n in received.values()), received
    assert all(b.stats["tx_dropped"] == 0 for b in buses)
    assert math.isclose(buses[0].load.air, 0.58, abs_tol=0.01)


def test_robot_config_with_xbee_validates(write_config) -> None:
    settings = {"port": "/dev/ttyUSB0", "baud": 115200, "swarm_size": 11, "send_rate": 10}
    path = write_config(base_config(comms={"backend": "xbee", "settings": settings}))
    cfg = config.load(path)
    assert cfg.comms_options == XBeeOptions(port="/dev/ttyUSB0", swarm_size=11, send_rate=10.0)
    assert yaml.safe_load(path.read_text())["comms"]["settings"]["send_rate"] == 10

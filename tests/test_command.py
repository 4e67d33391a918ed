"""COMMAND frames (lab -> robots): layout, authentication, staleness, replay, fuzzing."""

from __future__ import annotations

import hashlib
import math
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from marabunta.comms import codec
from marabunta.comms.codec import (
    ALL_ROBOTS,
    CMD_FRAME_SIZE,
    Command,
    CommandDecoder,
    CommandOp,
    CommandSender,
    Decoder,
    encode_command,
    parse_command,
)
from marabunta.comms.virtual import channel_size
from marabunta.errors import CodecError, DecodeError

KEY = bytes(range(32))
T_ISSUE = 1_800_000_000_000_000_000  # ns
START = Command(CommandOp.START, "r1", T_ISSUE + 3 * 10**9, 60.0, 0.04, 4, ALL_ROBOTS, 65534, 7,
                T_ISSUE)  # fmt: skip


def test_layout_is_the_documented_64_bytes() -> None:
    frame = encode_command(START, KEY)
    assert len(frame) == CMD_FRAME_SIZE == 64
    # independent reference: the table in codec.py / docs/wire-format.md, packed by hand
    body = (
        bytes([codec.VERSION, 2])
        + struct.pack("<H", 65534)
        + struct.pack("<I", 7)
        + struct.pack("<q", T_ISSUE)
        + bytes([1, 4])
        + struct.pack("<H", 0xFFFF)
        + struct.pack("<q", T_ISSUE + 3 * 10**9)
        + struct.pack("<f", 60.0)
        + struct.pack("<f", 0.04)
        + b"r1".ljust(20, b"\0")
    )
    tag = hashlib.blake2s(body, key=KEY, digest_size=8).digest()
    assert frame == body + tag


def test_round_trip() -> None:
    got = parse_command(encode_command(START, KEY), KEY)
    assert got.run_id == "r1" and got.op == CommandOp.START and got.k == 4
    assert got.frequency == pytest.approx(0.04, rel=1e-7)
    stop = parse_command(encode_command(Command(CommandOp.STOP, t_wall_ns=T_ISSUE), KEY), KEY)
    assert stop.op == CommandOp.STOP and stop.run_id == "" and math.isnan(stop.frequency)


@pytest.mark.parametrize(
    ("cmd", "match"),
    [
        (Command(CommandOp.START, "", 1), "run id"),
        (Command(CommandOp.START, "x" * 21, 1), "run id"),
        (Command(CommandOp.START, "a/b", 1), "run id"),
        (Command(CommandOp.START, "..", 1), "run id"),
        (Command(CommandOp.START, "r", 1, duration=-1.0), "duration"),
        (Command(CommandOp.START, "r", 1, frequency=math.inf), "frequency"),
        (Command(CommandOp.START, "r", 1, k=256), "k must be"),
    ],
)
def test_bad_commands_are_not_encoded(cmd: Command, match: str) -> None:
    with pytest.raises(CodecError, match=match):
        encode_command(cmd, KEY)


def _decoder(now_ns: int = T_ISSUE) -> CommandDecoder:
    return CommandDecoder(KEY, max_age=10.0, wall=lambda: now_ns * 1e-9)


def test_decoder_drops_forged_stale_and_replayed_commands() -> None:
    frame = encode_command(START, KEY)
    dec = _decoder()
    assert dec.decode(frame) is not None
    assert dec.decode(frame) is None and dec.stats["replay"] == 1  # the same frame again
    forged = encode_command(START, bytes(32))  # a key we do not share
    assert dec.decode(forged) is None and dec.stats["tag"] == 1
    flipped = bytearray(encode_command(START, KEY))
    flipped[40] ^= 0x01  # a bit of the run id
    assert dec.decode(bytes(flipped)) is None and dec.stats["tag"] == 2
    old = _decoder(T_ISSUE + 11 * 10**9)  # received 11 s after issue: stale
    assert old.decode(frame) is None and old.stats["stale"] == 1
    early = _decoder(T_ISSUE - 11 * 10**9)  # issued 11 s in our future: stale too
    assert early.decode(frame) is None and early.stats["stale"] == 1
    assert old.decode(frame[:-1]) is None and old.stats["truncated"] == 1
    assert old.decode(frame + b"\0") is None and old.stats["oversized"] == 1


def test_sender_repeats_are_fresh_and_in_order() -> None:
    clock = [T_ISSUE]
    sender = CommandSender(KEY, 65534, wall_ns=lambda: clock[0])  # a clock that does not move
    frames = [sender.frame(START) for _ in range(5)]
    dec = _decoder()
    got = [dec.decode(f) for f in frames]
    assert all(g is not None for g in got)
    assert len({g.identity for g in got if g}) == 1  # repeats of one command
    assert [g.seq for g in got if g] == [1, 2, 3, 4, 5]
    assert dec.decode(frames[2]) is None and dec.stats["replay"] == 1  # replayed out of order


def test_state_decoder_does_not_take_commands_for_states() -> None:
    dec = Decoder(KEY, known_ids=range(11))
    assert dec.decode(encode_command(START, KEY)) is None
    assert dec.stats["oversized"] + dec.stats["type"] == 1


def test_stop_with_a_time_or_start_without_one_is_rejected() -> None:
    body = bytearray(encode_command(Command(CommandOp.STOP, t_wall_ns=T_ISSUE), KEY))
    struct.pack_into("<q", body, 20, 5)  # a STOP carrying t_at_ns
    mac = hashlib.blake2s(bytes(body[:56]), key=KEY, digest_size=8).digest()
    with pytest.raises(DecodeError, match="out of range") as err:
        parse_command(bytes(body[:56]) + mac, KEY)
    assert err.value.reason == "value"


@settings(max_examples=300, deadline=None)
@given(st.binary(min_size=0, max_size=80))
def test_fuzzed_bytes_never_raise(data: bytes) -> None:
    dec = _decoder()
    assert dec.decode(data) is None
    assert sum(dec.stats.values()) == 1


@settings(max_examples=200, deadline=None)
@given(st.binary(min_size=56, max_size=56))
def test_authenticated_garbage_is_checked_after_the_tag(body: bytes) -> None:
    body = bytes([codec.VERSION, 2]) + body[2:]
    frame = body + hashlib.blake2s(body, key=KEY, digest_size=8).digest()
    dec = CommandDecoder(KEY, max_age=math.inf)
    got = dec.decode(frame)
    if got is None:
        assert dec.stats["value"] + dec.stats["version"] + dec.stats["replay"] == 1
    else:
        assert codec.check_run_id(got.run_id, allow_empty=got.op == CommandOp.STOP) == got.run_id


def test_broadcast_makes_deferred_commands_once_the_bus_is_open() -> None:
    from marabunta.comms import registry
    from marabunta.lab.fleet.command import broadcast

    channel = f"deferred-{id(object())}"
    listener = registry.open_bus("virtual", 7, {"channel": channel})
    made: list[int] = []

    def commands() -> list[Command]:
        made.append(channel_size(channel))  # the broadcaster's bus is on the channel by now
        return [Command(CommandOp.START, "late", 1_800_000_000_000_000_000)]

    sent = broadcast(commands, key=KEY, backend="virtual", settings={"channel": channel},
                     repeat=3, sleep=lambda _s: None)  # fmt: skip
    assert made == [2] and sent == 3
    dec = CommandDecoder(KEY, max_age=math.inf)
    got = [dec.decode(f) for f in iter(lambda: listener.recv(0.0), None)]
    assert [c.run_id for c in got if c is not None] == ["late"] * 3
    assert len({c.identity for c in got if c is not None}) == 1  # repeats: one command
    listener.close()

"""COMMAND frames (lab -> robots): layout, swarm tag and lab signature, staleness, replay,
rate-limited logs, fuzzing."""

from __future__ import annotations

import hashlib
import logging
import math
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from marabunta.comms import codec
from marabunta.comms.codec import (
    ALL_ROBOTS,
    CMD_FRAME_SIZE,
    COMMAND_CONTEXT,
    Command,
    CommandDecoder,
    CommandOp,
    CommandReplay,
    CommandSender,
    Decoder,
    encode_command,
    parse_command,
)
from marabunta.comms.labkey import LabSigner
from marabunta.comms.virtual import channel_size
from marabunta.errors import CodecError, DecodeError

KEY = bytes(range(32))
LAB = LabSigner.generate()  # the lab's key pair: robots hold LAB.public_key only
ROGUE = LabSigner.generate()  # a key pair that a robot (a holder of KEY) made itself
T_ISSUE = 1_800_000_000_000_000_000  # ns
START = Command(CommandOp.START, "r1", T_ISSUE + 3 * 10**9, 60.0, 0.04, 4, ALL_ROBOTS, 65534, 7,
                T_ISSUE)  # fmt: skip
STOP = Command(CommandOp.STOP, t_wall_ns=T_ISSUE)


def _body(cmd: Command = START) -> bytes:
    """The 56-byte body, packed by hand from the table in docs/wire-format.md."""
    return (
        bytes([codec.VERSION, 2])
        + struct.pack("<H", cmd.sender)
        + struct.pack("<I", cmd.seq)
        + struct.pack("<q", cmd.t_wall_ns)
        + bytes([int(cmd.op), cmd.k])
        + struct.pack("<H", cmd.target)
        + struct.pack("<q", cmd.t_at_ns)
        + struct.pack("<f", cmd.duration)
        + struct.pack("<f", cmd.frequency)
        + cmd.run_id.encode().ljust(20, b"\0")
    )


def _sealed(
    body: bytes, signer: LabSigner = LAB, key: bytes = KEY, sig: bytes | None = None
) -> bytes:
    """A frame made by hand: ``body``, a signature by ``signer`` (or ``sig``), the swarm tag."""
    signed = body + (sig if sig is not None else signer.sign(COMMAND_CONTEXT + body))
    return signed + hashlib.blake2s(signed, key=key, digest_size=8).digest()


def test_layout_is_the_documented_128_bytes() -> None:
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey

    frame = encode_command(START, KEY, LAB)
    assert len(frame) == CMD_FRAME_SIZE == 128
    assert frame[:56] == _body()
    # Ed25519 over the context and the body, checked with the public half alone
    Ed25519PublicKey.from_public_bytes(LAB.public_key).verify(
        frame[56:120], b"marabunta command v1\0" + _body()
    )
    assert frame[120:] == hashlib.blake2s(frame[:120], key=KEY, digest_size=8).digest()


def test_round_trip() -> None:
    got = parse_command(encode_command(START, KEY, LAB), KEY, LAB.public_key)
    assert got.run_id == "r1" and got.op == CommandOp.START and got.k == 4
    assert got.frequency == pytest.approx(0.04, rel=1e-7)
    stop = parse_command(encode_command(STOP, KEY, LAB), KEY, LAB.public_key)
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
        encode_command(cmd, KEY, LAB)


def _decoder(now_ns: int = T_ISSUE, **kw) -> CommandDecoder:
    return CommandDecoder(KEY, LAB.public_key, max_age=10.0, wall=lambda: now_ns * 1e-9, **kw)


def test_decoder_drops_forged_stale_and_replayed_commands() -> None:
    frame = encode_command(START, KEY, LAB)
    dec = _decoder()
    assert dec.decode(frame) is not None
    assert dec.decode(frame) is None and dec.stats["replay"] == 1  # the same frame again
    forged = encode_command(START, bytes(32), LAB)  # a swarm key we do not share
    assert dec.decode(forged) is None and dec.stats["tag"] == 1
    flipped = bytearray(encode_command(START, KEY, LAB))
    flipped[40] ^= 0x01  # a bit of the run id
    assert dec.decode(bytes(flipped)) is None and dec.stats["tag"] == 2
    old = _decoder(T_ISSUE + 11 * 10**9)  # received 11 s after issue: stale
    assert old.decode(frame) is None and old.stats["stale"] == 1
    early = _decoder(T_ISSUE - 11 * 10**9)  # issued 11 s in our future: stale too
    assert early.decode(frame) is None and early.stats["stale"] == 1
    assert old.decode(frame[:-1]) is None and old.stats["truncated"] == 1
    assert old.decode(frame + b"\0") is None and old.stats["oversized"] == 1


def test_a_command_made_with_the_swarm_key_alone_is_refused() -> None:
    """Every robot holds the swarm key: a frame it tags, unsigned or signed by a key of its
    own, or the lab's signature moved onto another body, is no command (issue 21, item 10)."""
    dec = _decoder()
    forged_start = Command(CommandOp.START, "rogue", T_ISSUE + 3 * 10**9, sender=65534,
                           t_wall_ns=T_ISSUE)  # fmt: skip
    body = _body(forged_start)
    assert dec.decode(_sealed(body, ROGUE)) is None  # a robot's own Ed25519 key
    assert dec.decode(_sealed(body, sig=bytes(64))) is None  # no signature at all
    genuine = encode_command(START, KEY, LAB)
    assert dec.decode(_sealed(body, sig=genuine[56:120])) is None  # the lab's, of another body
    wrong = bytearray(genuine[56:120])
    wrong[5] ^= 0x40  # the lab's own signature, one bit altered, re-tagged with the swarm key
    assert dec.decode(_sealed(genuine[:56], sig=bytes(wrong))) is None
    # the old unsigned 64-byte format, tagged with the swarm key
    old = body + hashlib.blake2s(body, key=KEY, digest_size=8).digest()
    assert dec.decode(old) is None and dec.stats["truncated"] == 1
    assert dec.stats["signature"] == 4 and dec.stats["accepted"] == 0
    assert dec.decode(genuine) is not None  # and the lab's own frame is taken after all that
    with pytest.raises(DecodeError) as err:
        parse_command(_sealed(body, ROGUE), KEY, LAB.public_key)
    assert err.value.reason == "signature"


def test_a_future_stamp_holds_back_no_later_command() -> None:
    """A frame stamped 9.5 s ahead, unsigned (a robot's) or signed (a lab clock that was ahead),
    does not make the lab's next frames replays (issue 21, item 10)."""
    now = [T_ISSUE]
    dec = CommandDecoder(KEY, LAB.public_key, max_age=10.0, wall=lambda: now[0] * 1e-9)
    ahead = T_ISSUE + 9_500_000_000
    rogue = Command(CommandOp.STOP, sender=65534, t_wall_ns=ahead)
    assert dec.decode(_sealed(_body(rogue), ROGUE)) is None and dec.stats["signature"] == 1
    assert dec.decode(_sealed(_body(rogue), sig=bytes(64))) is None
    lab_ahead = CommandSender(KEY, 65534, LAB, wall_ns=lambda: ahead)
    assert dec.decode(lab_ahead.frame(STOP)) is not None  # genuine, from a clock 9.5 s ahead
    lab = CommandSender(KEY, 65534, LAB, wall_ns=lambda: now[0])
    now[0] += 10**9
    got = dec.decode(lab.frame(START))
    assert got is not None and got.run_id == "r1"  # 8.5 s before the ahead one: still taken
    assert dec.stats["replay"] == 0


def test_the_replay_record_survives_a_round_trip_and_refuses_bad_input() -> None:
    rec = CommandReplay(seen_max=4)
    for t in (5, 1, 3, 2, 4, 6):  # any order; the oldest beyond 4 are forgotten
        assert rec.check(9, t) is None
        rec.accept(9, t)
    assert rec.seen[9] == [3, 4, 5, 6] and rec.forgotten[9] == 2
    again = CommandReplay(seen_max=4)
    again.load_json(rec.to_json())
    for t in (1, 2, 3, 6):
        assert again.check(9, t) is not None  # forgotten or seen
    assert again.check(9, 7) is None and again.check(8, 1) is None
    five = list(range(5))
    for bad in ([], {"x": {}}, {"9": {"seen": [1.5], "forgotten": 0}},
                {"9": {"seen": [1], "forgotten": True}}, {"9": {"seen": five, "forgotten": 0}},
                {"9": {"seen": [1]}}, {"70000": {"seen": [], "forgotten": 0}}):  # fmt: skip
        with pytest.raises(ValueError):
            again.load_json(bad)
        assert again.seen[9] == [3, 4, 5, 6]  # unchanged


def test_a_replay_flood_logs_one_line_per_issuer_and_interval_and_counts_all(caplog) -> None:
    """1000 replays of one frame over 100 s: every one counted, at most one log line per
    60 s, and the next line says how many were held back (issue 21, item 11)."""
    now = [T_ISSUE]
    dec = CommandDecoder(KEY, LAB.public_key, wall=lambda: now[0] * 1e-9)
    sender = CommandSender(KEY, 65534, LAB, wall_ns=lambda: now[0])
    frame = sender.frame(START)
    assert dec.decode(frame) is not None
    with caplog.at_level(logging.INFO, logger="marabunta.comms.codec"):
        for _ in range(1000):
            now[0] += 100_000_000
            assert dec.decode(frame) is None  # a replay, then stale after 10 s
            forged = Command(CommandOp.STOP, sender=65534, t_wall_ns=now[0])
            assert dec.decode(_sealed(_body(forged), ROGUE)) is None  # and a robot's forgery
    lines = [r.getMessage() for r in caplog.records]
    assert dec.stats["replay"] + dec.stats["stale"] == 1000 and dec.stats["signature"] == 1000
    # three kinds of line (replay, stale, signature), each at most once per started minute
    assert 3 <= len(lines) <= 3 * 2, lines
    assert sum("(signature)" in m for m in lines) == 2
    later = [m for m in lines if "(signature)" in m][1]
    assert "more like it in the last 60 s not logged" in later
    held = int(later.split("(")[-1].split()[0])
    assert held == 599  # the 600 forgeries of the first 60 s, all but the one logged


def test_sender_repeats_are_fresh_and_in_order() -> None:
    clock = [T_ISSUE]
    sender = CommandSender(KEY, 65534, LAB, wall_ns=lambda: clock[0])  # a clock that stands still
    frames = [sender.frame(START) for _ in range(5)]
    dec = _decoder()
    got = [dec.decode(f) for f in frames]
    assert all(g is not None for g in got)
    assert len({g.identity for g in got if g}) == 1  # repeats of one command
    assert [g.seq for g in got if g] == [1, 2, 3, 4, 5]
    assert dec.decode(frames[2]) is None and dec.stats["replay"] == 1  # replayed out of order


def test_state_decoder_does_not_take_commands_for_states() -> None:
    dec = Decoder(KEY, known_ids=range(11))
    assert dec.decode(encode_command(START, KEY, LAB)) is None
    assert dec.stats["oversized"] + dec.stats["type"] == 1


def test_stop_with_a_time_or_start_without_one_is_rejected() -> None:
    body = bytearray(_body(STOP))
    struct.pack_into("<q", body, 20, 5)  # a STOP carrying t_at_ns
    with pytest.raises(DecodeError, match="out of range") as err:
        parse_command(_sealed(bytes(body)), KEY, LAB.public_key)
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
    frame = _sealed(body)
    dec = CommandDecoder(KEY, LAB.public_key, max_age=math.inf)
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

    sent = broadcast(commands, key=KEY, signer=LAB, backend="virtual",
                     settings={"channel": channel}, repeat=3, sleep=lambda _s: None)  # fmt: skip
    assert made == [2] and sent == 3
    dec = CommandDecoder(KEY, LAB.public_key, max_age=math.inf)
    got = [dec.decode(f) for f in iter(lambda: listener.recv(0.0), None)]
    assert [c.run_id for c in got if c is not None] == ["late"] * 3
    assert len({c.identity for c in got if c is not None}) == 1  # repeats: one command
    listener.close()


def test_keygen_lab_writes_a_private_key_and_its_public_line(tmp_path) -> None:
    import os
    import subprocess
    import sys

    from marabunta.comms import labkey
    from marabunta.errors import UserError

    run = [sys.executable, "-m", "marabunta", "keygen", "--lab", str(tmp_path / "lab.key")]
    proc = subprocess.run(run, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    private, public = tmp_path / "lab.key", tmp_path / "lab.pub"
    assert private.stat().st_mode & 0o777 == 0o600
    assert private.read_text().startswith("-----BEGIN PRIVATE KEY-----")
    line = public.read_text().strip()
    assert f"lab_public_key: {line}" in proc.stdout
    signer = labkey.load_lab_key(private)
    assert labkey.parse_public_key(line) == signer.public_key
    assert labkey.load_public_key(public) == labkey.load_public_key(private) == signer.public_key
    again = subprocess.run(run, capture_output=True, text=True, timeout=60)
    assert again.returncode == 2 and "refusing to overwrite" in again.stderr
    assert "Traceback" not in again.stderr and labkey.load_lab_key(private).pem() == signer.pem()
    os.chmod(private, 0o644)
    with pytest.raises(UserError, match="a lab key must be private: run chmod 600"):
        labkey.load_lab_key(private)
    for bad in (b"", b"-----BEGIN PRIVATE KEY-----\nAAAA\n-----END PRIVATE KEY-----\n", bytes(300)):
        private.write_bytes(bad)
        os.chmod(private, 0o600)
        with pytest.raises(UserError, match=f"^{private}: not"):
            labkey.load_lab_key(private)
    os.mkfifo(tmp_path / "fifo")
    with pytest.raises(UserError, match="FIFO"):
        labkey.load_lab_key(tmp_path / "fifo")
    for text, why in (("not base64!", "not base64"), ("c2hvcnQ=", "must be 32 bytes")):
        with pytest.raises(ValueError, match=why):
            labkey.parse_public_key(text)

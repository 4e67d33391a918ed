"""Wire format: layout, round trip, every rejection reason, and fuzzing of the decoder."""

from __future__ import annotations

import math
import re
import stat
import struct
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from marabunta.comms import codec
from marabunta.comms.codec import (
    FLOAT32_REL_ERROR,
    FRAME_SIZE,
    HEADING_LIMIT,
    MAX_FRAME_SIZE,
    POSITION_LIMIT,
    Decoder,
    Encoder,
    MsgType,
    StateMessage,
    StateSender,
    encode,
    parse,
)
from marabunta.comms.keys import KEY_SIZE, generate_key, load_key
from marabunta.errors import CodecError, DecodeError, UserError

KEY = bytes(range(32))
OTHER_KEY = bytes(range(1, 33))
MSG = StateMessage(
    sender=7, epoch=1_700_000_000, seq=42, t_wall_ns=1_700_000_000_123_456_789,
    heading=1.25, x=-3.5, y=12.0,
)  # fmt: skip

# Float32 round trip bound: |decoded - original| <= |original| * 2**-24 for normal
# floats (round to nearest); for heading in [-pi, pi] that is <= 1.9e-7 rad.
REL = FLOAT32_REL_ERROR


def frame(**changes: object) -> bytes:
    fields = {
        "sender": MSG.sender, "epoch": MSG.epoch, "seq": MSG.seq, "t_wall_ns": MSG.t_wall_ns,
        "heading": MSG.heading, "x": MSG.x, "y": MSG.y,
    }  # fmt: skip
    fields.update(changes)
    return encode(StateMessage(**fields), KEY)  # type: ignore[arg-type]


def retag(body: bytes, key: bytes = KEY) -> bytes:
    """Re-authenticate a hand-made 32-byte body, to test checks that come after the tag."""
    import hashlib

    return body + hashlib.blake2s(body, key=key, digest_size=8).digest()


def decoder(**kw: object) -> Decoder:
    args: dict[str, object] = {"key": KEY, "known_ids": range(20), "own_id": 1}
    args.update(kw)
    return Decoder(**args)  # type: ignore[arg-type]


# -- layout -------------------------------------------------------------------------


def test_frame_size_and_layout_are_as_documented() -> None:
    data = frame()
    assert len(data) == FRAME_SIZE == 40 <= MAX_FRAME_SIZE
    assert data[0] == 1 and data[1] == MsgType.STATE == 1
    assert struct.unpack_from("<H", data, 2)[0] == MSG.sender
    assert struct.unpack_from("<I", data, 4)[0] == MSG.epoch
    assert struct.unpack_from("<I", data, 8)[0] == MSG.seq
    assert struct.unpack_from("<q", data, 12)[0] == MSG.t_wall_ns
    assert struct.unpack_from("<fff", data, 20) == (1.25, -3.5, 12.0)
    assert data == retag(data[:32])


def test_round_trip_exact_for_float32_representable_values() -> None:
    assert parse(frame(), KEY) == MSG


@given(
    heading=st.floats(-math.pi, math.pi),
    x=st.floats(-POSITION_LIMIT, POSITION_LIMIT),
    y=st.floats(-POSITION_LIMIT, POSITION_LIMIT),
    sender=st.integers(0, 0xFFFF),
    epoch=st.integers(0, 2**32 - 1),
    seq=st.integers(0, 2**32 - 1),
    t=st.integers(0, 2**63 - 1),
)
def test_round_trip_within_float32_precision(
    heading: float, x: float, y: float, sender: int, epoch: int, seq: int, t: int
) -> None:
    msg = StateMessage(sender, epoch, seq, t, heading, x, y)
    out = parse(encode(msg, KEY), KEY)
    assert (out.sender, out.epoch, out.seq, out.t_wall_ns) == (sender, epoch, seq, t)
    for got, want in ((out.heading, heading), (out.x, x), (out.y, y)):
        assert abs(got - want) <= abs(want) * REL + 1e-45  # + smallest subnormal
    assert abs(out.heading) <= HEADING_LIMIT


# -- encode validation ----------------------------------------------------------------


@pytest.mark.parametrize(
    "field,value",
    [
        ("heading", math.nan), ("heading", math.inf), ("heading", 3.2), ("x", -math.inf),
        ("x", POSITION_LIMIT * 1.01), ("y", math.nan), ("sender", -1), ("sender", 0x10000),
        ("epoch", 2**32), ("seq", -1), ("t_wall_ns", -1), ("t_wall_ns", 2**63),
        ("sender", 1.5), ("x", "1"), ("seq", True),
    ],
)  # fmt: skip
def test_encode_rejects_bad_fields(field: str, value: object) -> None:
    with pytest.raises(CodecError, match=field):
        frame(**{field: value})


@pytest.mark.parametrize("key", [b"", b"short", bytes(33), "not-bytes"])
def test_bad_keys_are_rejected(key: object) -> None:
    with pytest.raises(CodecError, match="key"):
        encode(MSG, key)  # type: ignore[arg-type]
    with pytest.raises(CodecError, match="key"):
        Decoder(key, [1])  # type: ignore[arg-type]


# -- rejections, in check order ------------------------------------------------------


def rejected(data: bytes, reason: str, dec: Decoder | None = None) -> None:
    dec = dec or decoder()
    before = dict(dec.stats)
    assert dec.decode(data) is None
    changed = {k for k in dec.stats if dec.stats[k] != before.get(k, 0)}
    assert changed == {reason}, (changed, reason)
    assert dec.stats[reason] == before.get(reason, 0) + 1


@pytest.mark.parametrize(
    "data,reason",
    [
        (b"", "truncated"),
        (frame()[:-1], "truncated"),
        (frame() + b"\x00", "oversized"),
        (b"\x02" + frame()[1:], "version"),
        (frame()[:1] + b"\x02" + frame()[2:], "type"),
        (frame()[:-1] + bytes([frame()[-1] ^ 1]), "tag"),
        (frame()[:22] + bytes([frame()[22] ^ 0x10]) + frame()[23:], "tag"),
        (encode(MSG, OTHER_KEY), "tag"),
    ],
    ids=["empty", "short", "long", "version", "type", "tag-byte", "body-byte", "other-key"],
)
def test_stateless_rejections(data: bytes, reason: str) -> None:
    with pytest.raises(DecodeError) as info:
        parse(data, KEY)
    assert info.value.reason == reason
    rejected(data, reason)


@pytest.mark.parametrize(
    "offset,fmt,value",
    [
        (20, "<f", math.nan),
        (20, "<f", 3.2),  # heading beyond pi
        (24, "<f", math.inf),
        (28, "<f", -2 * POSITION_LIMIT),
        (12, "<q", -5),  # t_wall_ns negative
    ],
)
def test_value_rejections_need_a_valid_tag(offset: int, fmt: str, value: float) -> None:
    body = bytearray(frame()[:32])
    struct.pack_into(fmt, body, offset, value)
    data = retag(bytes(body))
    with pytest.raises(DecodeError) as info:
        parse(data, KEY)
    assert info.value.reason == "value"
    rejected(data, "value")


def test_length_is_checked_before_version() -> None:
    with pytest.raises(DecodeError) as info:
        parse(b"\x09" * 10, KEY)
    assert info.value.reason == "truncated"


def test_tag_is_checked_before_values() -> None:
    body = bytearray(frame()[:32])
    struct.pack_into("<f", body, 20, math.nan)
    rejected(bytes(body) + frame()[32:], "tag")


def test_unknown_sender_own_and_replay() -> None:
    dec = decoder(known_ids=[2, 3])
    rejected(frame(sender=9), "unknown_sender", dec)
    rejected(frame(sender=1), "own", dec)  # own_id is implicitly known
    assert dec.decode(frame(sender=2, seq=5)) is not None
    rejected(frame(sender=2, seq=5), "replay", dec)  # duplicate
    rejected(frame(sender=2, seq=4), "replay", dec)  # older
    rejected(frame(sender=2, seq=9, epoch=MSG.epoch - 1), "replay", dec)  # older epoch
    assert dec.decode(frame(sender=2, seq=6)) is not None
    assert dec.decode(frame(sender=3, seq=1)) is not None  # per-sender state
    assert dec.stats["accepted"] == 3
    assert dec.last_seen(2) == (MSG.epoch, 6)


def test_rebooted_sender_with_new_epoch_is_accepted_despite_lower_seq() -> None:
    dec = decoder()
    assert dec.decode(frame(sender=4, epoch=100, seq=5000)) is not None
    assert dec.decode(frame(sender=4, epoch=101, seq=1)) is not None
    rejected(frame(sender=4, epoch=100, seq=5001), "replay", dec)


def test_forget_allows_a_sender_back() -> None:
    dec = decoder()
    assert dec.decode(frame(sender=4, epoch=100)) is not None
    dec.forget(4)
    assert dec.decode(frame(sender=4, epoch=99)) is not None
    dec.forget()
    assert dec.last_seen(4) is None


def test_unknown_sender_checked_before_replay_and_own_without_own_id() -> None:
    dec = decoder(known_ids=[2], own_id=None)
    rejected(frame(sender=1), "unknown_sender", dec)


@pytest.mark.parametrize("junk", [None, "x" * 40, 12, [1] * 40])
def test_decoder_counts_non_bytes_as_internal(junk: object) -> None:
    rejected(junk, "internal")  # type: ignore[arg-type]


def test_decoder_accepts_bytearray_and_memoryview() -> None:
    dec = decoder()
    assert dec.decode(bytearray(frame(seq=1))) is not None
    assert dec.decode(memoryview(frame(seq=2))) is not None


def test_decoder_never_raises_on_internal_bug(monkeypatch: pytest.MonkeyPatch) -> None:
    def boom(*_args: object) -> None:
        raise RuntimeError("bug")

    monkeypatch.setattr(codec, "_parse", boom)
    rejected(frame(), "internal")


# -- StateSender ---------------------------------------------------------------------


def test_state_sender_counts_seq_and_uses_epoch_and_clock() -> None:
    sender = StateSender(KEY, 5, wall_ns=lambda: 1_234_000_000_007)
    assert sender.epoch == 1234 and sender.seq == 0
    dec = decoder()
    first = dec.decode(sender.next(0.5, 1.0, 2.0))
    second = dec.decode(sender.next(0.6, 1.0, 2.0, t_wall_ns=99))
    assert first is not None and second is not None
    assert (first.sender, first.epoch, first.seq, first.t_wall_ns) == (
        5,
        1234,
        1,
        1_234_000_000_007,
    )
    assert (second.seq, second.t_wall_ns) == (2, 99)
    assert Encoder is StateSender


def test_state_sender_wraps_heading() -> None:
    sender = StateSender(KEY, 5, epoch=1)
    out = parse(sender.next(3 * math.pi / 2, 0.0, 0.0), KEY)
    assert out.heading == pytest.approx(-math.pi / 2, abs=1e-6)


def test_state_sender_rolls_epoch_over_at_seq_limit() -> None:
    sender = StateSender(KEY, 5, epoch=10)
    sender._seq = 2**32 - 1
    out = parse(sender.next(0.0, 0.0, 0.0), KEY)
    assert (out.epoch, out.seq) == (11, 1)


def test_state_sender_rejects_bad_values() -> None:
    sender = StateSender(KEY, 5, epoch=1)
    with pytest.raises(CodecError, match="x"):
        sender.next(0.0, math.nan, 0.0)
    with pytest.raises(CodecError, match="sender"):
        StateSender(KEY, 70000)


# -- fuzzing -------------------------------------------------------------------------

VALID = frame()
FUZZ = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@FUZZ
@given(st.binary(max_size=2 * FRAME_SIZE))
def test_random_bytes_never_raise_and_are_never_accepted(data: bytes) -> None:
    dec = decoder()
    assert dec.decode(data) is None
    assert dec.stats["accepted"] == 0 and dec.stats["internal"] == 0


@FUZZ
@given(st.binary(min_size=FRAME_SIZE, max_size=FRAME_SIZE))
def test_random_frames_with_valid_header_are_rejected(tail: bytes) -> None:
    data = b"\x01\x01" + tail[2:]
    dec = decoder()
    assert dec.decode(data) is None
    assert dec.stats["tag"] == 1


mutations = st.lists(
    st.tuples(st.integers(0, FRAME_SIZE - 1), st.integers(1, 255)), min_size=1, max_size=8
)


messages = st.builds(
    StateMessage,
    sender=st.integers(0, 19),
    epoch=st.integers(0, 2**32 - 1),
    seq=st.integers(0, 2**32 - 1),
    t_wall_ns=st.integers(0, 2**63 - 1),
    heading=st.floats(-math.pi, math.pi),
    x=st.floats(-POSITION_LIMIT, POSITION_LIMIT),
    y=st.floats(-POSITION_LIMIT, POSITION_LIMIT),
)


@FUZZ
@given(messages, mutations)
def test_mutated_frames_are_never_accepted(msg: StateMessage, flips: list[tuple[int, int]]) -> None:
    valid = encode(msg, KEY)
    data = bytearray(valid)
    for index, xor in flips:
        data[index] ^= xor
    dec = decoder(own_id=None)
    result = dec.decode(bytes(data))
    if bytes(data) == valid:  # flips cancelled out: the original frame
        assert result == parse(valid, KEY)
    else:
        assert result is None
        assert dec.stats["accepted"] == 0 and dec.stats["internal"] == 0
        assert sum(dec.stats[r] for r in ("version", "type", "tag")) == 1


@FUZZ
@given(st.integers(0, FRAME_SIZE), st.binary(max_size=12), st.integers(0, 12))
def test_spliced_frames_are_never_accepted(at: int, insert: bytes, delete: int) -> None:
    data = VALID[:at] + insert + VALID[at + delete :]
    dec = decoder()
    result = dec.decode(data)
    assert result is None or (data == VALID and result == MSG)
    assert dec.stats["internal"] == 0


# -- key files -----------------------------------------------------------------------


def test_generate_then_load_key(tmp_path: Path) -> None:
    path = tmp_path / "swarm.key"
    key = generate_key(path)
    assert len(key) == KEY_SIZE == 32
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert load_key(path) == key
    assert parse(encode(MSG, key), key) == MSG


def test_generate_refuses_to_overwrite(tmp_path: Path) -> None:
    path = tmp_path / "swarm.key"
    first = generate_key(path)
    with pytest.raises(UserError, match="exists"):
        generate_key(path)
    assert load_key(path) == first
    path.chmod(0o644)
    second = generate_key(path, overwrite=True)
    assert second != first and load_key(path) == second
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert [p.name for p in tmp_path.iterdir()] == ["swarm.key"]  # no temp file left


def test_generate_into_missing_directory(tmp_path: Path) -> None:
    with pytest.raises(UserError, match="does not exist"):
        generate_key(tmp_path / "nope" / "k")


def test_load_key_tolerates_whitespace(tmp_path: Path) -> None:
    path = tmp_path / "k"
    hexkey = KEY.hex()
    path.write_text(f"  {hexkey[:30]}\n{hexkey[30:].upper()}\n\n")
    path.chmod(0o600)
    assert load_key(path) == KEY


@pytest.mark.parametrize(
    "content,message",
    [
        ("ab" * 31, "64 hex characters"),
        ("ab" * 33, "64 hex characters"),
        ("zz" * 32, "not hexadecimal"),
        ("", "64 hex characters"),
    ],
)
def test_load_key_errors_are_one_line_with_path(tmp_path: Path, content: str, message: str) -> None:
    path = tmp_path / "k"
    path.write_text(content)
    path.chmod(0o600)
    with pytest.raises(UserError, match=message) as info:
        load_key(path)
    text = str(info.value)
    assert text.startswith(f"{path}: ") and "\n" not in text


def test_load_key_binary_and_missing(tmp_path: Path) -> None:
    path = tmp_path / "k"
    path.write_bytes(b"\xff" * 64)
    path.chmod(0o600)
    with pytest.raises(UserError, match="not hexadecimal"):
        load_key(path)
    missing = re.escape(str(tmp_path / "missing"))
    with pytest.raises(
        UserError, match=f"^{missing}: key file not found; create one with: marabunta keygen "
    ):
        load_key(tmp_path / "missing")
    with pytest.raises(UserError, match="directory"):
        load_key(tmp_path)


@pytest.mark.parametrize("mode", [0o644, 0o640, 0o604, 0o620, 0o602, 0o610])
def test_key_open_to_group_or_others_is_refused(tmp_path: Path, mode: int) -> None:
    """Any group or other permission bit refuses the key, as OpenSSH refuses such a key."""
    path = tmp_path / "k"
    path.write_text(KEY.hex())
    path.chmod(mode)
    with pytest.raises(UserError, match=rf"\(mode 0{mode:o}\).*chmod 600 {re.escape(str(path))}$"):
        load_key(path)
    path.chmod(0o600)
    assert load_key(path) == KEY
    path.chmod(0o400)
    assert load_key(path) == KEY

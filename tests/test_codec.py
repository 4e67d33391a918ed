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

from marabunta.comms.codec import (
    FLOAT32_REL_ERROR,
    FRAME_SIZE,
    HEADING_LIMIT,
    MAX_FRAME_SIZE,
    POSITION_LIMIT,
    REASONS,
    VERSION,
    Decoder,
    Encoder,
    MsgType,
    StateMessage,
    StateSender,
    encode,
    parse,
)
from marabunta.comms.freshness import DEFAULT_WINDOW, Freshness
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


NOW = MSG.t_wall_ns  # the receiver's wall clock in these tests: MSG is fresh
SEC = 1_000_000_000


def decoder(**kw: object) -> Decoder:
    """A decoder of robots 0..19, we being robot 1, whose clock reads NOW."""
    args: dict[str, object] = {
        "key": KEY, "known_ids": range(20), "own_id": 1, "wall_ns": lambda: NOW,
    }  # fmt: skip
    args.update(kw)
    return Decoder(**args)  # type: ignore[arg-type]


# -- layout -------------------------------------------------------------------------


def test_frame_size_and_layout_are_as_documented() -> None:
    data = frame()
    assert len(data) == FRAME_SIZE == 40 <= MAX_FRAME_SIZE
    assert data[0] == VERSION == 2 and data[1] == MsgType.STATE == 1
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
        (b"\x01" + frame()[1:], "version"),  # version 1 frames are refused
        (b"\x03" + frame()[1:], "version"),
        (frame()[:1] + b"\x02" + frame()[2:], "type"),
        (frame()[:-1] + bytes([frame()[-1] ^ 1]), "tag"),
        (frame()[:22] + bytes([frame()[22] ^ 0x10]) + frame()[23:], "tag"),
        (encode(MSG, OTHER_KEY), "tag"),
    ],
    ids=["empty", "short", "long", "v1", "v3", "type", "tag-byte", "body-byte", "other-key"],
)
def test_stateless_rejections(data: bytes, reason: str) -> None:
    with pytest.raises(DecodeError) as info:
        parse(data, KEY)
    assert info.value.reason == reason
    rejected(data, reason)


@pytest.mark.parametrize(
    "offset,fmt,value,at_decoder",
    [
        (20, "<f", math.nan, "value"),
        (20, "<f", 3.2, "value"),  # heading beyond pi
        (24, "<f", math.inf, "value"),
        (28, "<f", -2 * POSITION_LIMIT, "value"),
        (12, "<q", -5, "clock_skew"),  # t_wall_ns negative: 53 years before NOW
    ],
)
def test_value_rejections_need_a_valid_tag(
    offset: int, fmt: str, value: float, at_decoder: str
) -> None:
    body = bytearray(frame()[:32])
    struct.pack_into(fmt, body, offset, value)
    data = retag(bytes(body))
    with pytest.raises(DecodeError) as info:
        parse(data, KEY)
    assert info.value.reason == "value"
    rejected(data, at_decoder)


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
    ours = frame(sender=1, epoch=77, seq=3)
    dec.note_sent(ours)
    rejected(ours, "own", dec)  # own_id is implicitly known; our echo is "own"
    rejected(frame(sender=1, epoch=77, seq=2), "own", dec)  # an older frame of ours
    assert dec.decode(frame(sender=2, seq=5)) is not None
    rejected(frame(sender=2, seq=5), "replay", dec)  # duplicate
    rejected(frame(sender=2, seq=6, t_wall_ns=NOW - 1), "replay", dec)  # older timestamp
    assert dec.decode(frame(sender=2, seq=6, t_wall_ns=NOW + 1)) is not None
    assert dec.decode(frame(sender=3, seq=1)) is not None  # per-sender state
    assert dec.stats["accepted"] == 3
    assert dec.last_seen(2) == (MSG.epoch, 6)


def test_order_is_the_timestamp_so_a_restart_is_heard_whatever_its_epoch_and_seq() -> None:
    dec = decoder()
    assert dec.decode(frame(sender=4, epoch=100, seq=5000, t_wall_ns=NOW - SEC // 2)) is not None
    # restarted: a smaller random epoch, seq from 1, a later timestamp
    assert dec.decode(frame(sender=4, epoch=7, seq=1, t_wall_ns=NOW - SEC // 4)) is not None
    rejected(frame(sender=4, epoch=100, seq=5001, t_wall_ns=NOW - SEC // 3), "replay", dec)
    assert dec.stats["restarts"] == 1 and dec.stats["id_clash"] == 0


def test_clock_window_bounds_are_inclusive() -> None:
    window = round(DEFAULT_WINDOW * SEC)
    dec = decoder()
    assert dec.decode(frame(sender=4, t_wall_ns=NOW - window)) is not None
    assert dec.decode(frame(sender=5, t_wall_ns=NOW + window)) is not None
    rejected(frame(sender=6, t_wall_ns=NOW - window - 1), "clock_skew", dec)
    rejected(frame(sender=6, t_wall_ns=NOW + window + 1), "clock_skew", dec)
    wide = decoder(window=3600.5)
    assert wide.decode(frame(sender=6, t_wall_ns=NOW - 3600 * SEC)) is not None


def test_forget_allows_a_sender_back() -> None:
    dec = decoder()
    assert dec.decode(frame(sender=4, t_wall_ns=NOW)) is not None
    rejected(frame(sender=4, t_wall_ns=NOW - 1), "replay", dec)
    dec.forget(4)
    assert dec.decode(frame(sender=4, t_wall_ns=NOW - 1)) is not None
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
    assert dec.decode(memoryview(frame(seq=2, t_wall_ns=NOW + 1))) is not None


def test_decoder_never_raises_on_internal_bug(monkeypatch: pytest.MonkeyPatch) -> None:
    def boom(*_args: object) -> None:
        raise RuntimeError("bug")

    monkeypatch.setattr(Freshness, "check", boom)
    rejected(frame(), "internal")


# -- the order of checks: no MAC for a frame that cannot be valid ----------------------


class CountingDecoder(Decoder):
    """A decoder that counts the MACs it computes (the tag checks)."""

    macs = 0

    def _tag_ok(self, data: bytes) -> bool:
        self.macs += 1
        return super()._tag_ok(data)


def counting(**kw: object) -> CountingDecoder:
    args: dict[str, object] = {
        "key": KEY, "known_ids": range(20), "own_id": 1, "wall_ns": lambda: NOW,
    }  # fmt: skip
    args.update(kw)
    return CountingDecoder(**args)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    "data,reason",
    [
        (frame()[:39], "truncated"),
        (frame() + b"\x00", "oversized"),
        (b"\x01" + frame()[1:], "version"),
        (frame()[:1] + b"\x07" + frame()[2:], "type"),
        (frame(sender=25), "unknown_sender"),
    ],
    ids=["truncated", "oversized", "version", "type", "unknown"],
)
def test_frames_that_cannot_be_valid_cost_no_mac(data: bytes, reason: str) -> None:
    """(Skewed frames cost at most one MAC per sender per second: see the probe test.)"""
    dec = counting()
    for _ in range(100):
        rejected(data, reason, dec)
    assert dec.macs == 0


def test_own_echo_and_stale_frames_cost_no_mac() -> None:
    dec = counting()
    assert dec.decode(frame(sender=2)) is not None
    assert dec.macs == 1
    for _ in range(100):
        rejected(frame(sender=2), "replay", dec)  # not newer than what we accepted
    ours = frame(sender=1, epoch=9, seq=4)
    dec.note_sent(ours)
    rejected(ours, "own", dec)
    assert dec.macs == 1


def test_a_plausible_forgery_costs_exactly_one_mac() -> None:
    dec = counting()
    good = frame(sender=2)
    rejected(good[:-1] + bytes([good[-1] ^ 0xFF]), "tag", dec)
    assert dec.macs == 1


# -- reports: wrong clocks, restarts, duplicate ids --------------------------------------


def reporting(**kw: object) -> tuple[Decoder, list[tuple[str, dict]]]:
    seen: list[tuple[str, dict]] = []
    return decoder(report=lambda event, fields: seen.append((event, fields)), **kw), seen


def test_a_wrong_clock_is_reported_once_per_sender_with_its_offset() -> None:
    now = [NOW]
    dec, seen = reporting(wall_ns=lambda: now[0])
    behind = StateSender(KEY, 4, wall_ns=lambda: now[0] - 3600 * SEC)
    ahead = StateSender(KEY, 5, wall_ns=lambda: now[0] + 90 * SEC)
    for _ in range(30):  # 3 s of frames from each
        rejected(behind.next(0.0, 0.0, 0.0), "clock_skew", dec)
        rejected(ahead.next(0.0, 0.0, 0.0), "clock_skew", dec)
        now[0] += SEC // 10
    assert [(e, f["robot"]) for e, f in seen] == [("clock_skew", 4), ("clock_skew", 5)]
    assert seen[0][1]["offset_s"] == pytest.approx(-3600.0)
    assert seen[1][1]["offset_s"] == pytest.approx(90.0)
    assert seen[0][1]["message"].startswith("robot 4's clock is off by 3600 s (behind ours")
    assert dec.stats["clock_skew"] == 60
    # robot 4's clock is fixed: heard at once, and said so; a new error within the warning
    # interval is counted, not reported; one after it is reported, with the count held back
    fixed = StateSender(KEY, 4, epoch=behind.epoch, wall_ns=lambda: now[0])
    assert dec.decode(fixed.next(0.0, 0.0, 0.0)) is not None
    assert seen[-1][0] == "clock_ok" and seen[-1][1]["robot"] == 4
    now[0] += 2 * SEC  # past the probe interval
    rejected(behind.next(0.0, 0.0, 0.0), "clock_skew", dec)
    assert [e for e, f in seen if f["robot"] == 4] == ["clock_skew", "clock_ok"]
    assert dec.decode(fixed.next(0.0, 0.0, 0.0)) is not None  # no all-clear for a quiet skew
    now[0] += 60 * SEC
    rejected(behind.next(0.0, 0.0, 0.0), "clock_skew", dec)
    assert [e for e, f in seen if f["robot"] == 4] == ["clock_skew", "clock_ok", "clock_skew"]
    assert seen[-1][1]["held_back"] == 1 and "(1 more like it" in seen[-1][1]["message"]


def test_a_recorded_frame_replayed_once_a_second_is_reported_once_per_interval(caplog) -> None:
    """Issue 21, item 11: one recorded frame of robot 4 replayed once a second for 30 s,
    among robot 4's own live frames, no key needed: every replay is counted, one warning."""
    import logging

    now = [NOW]
    dec, seen = reporting(wall_ns=lambda: now[0])
    live = StateSender(KEY, 4, wall_ns=lambda: now[0])
    recorded = live.next(0.0, 0.0, 0.0)  # what an eavesdropper keeps
    assert dec.decode(recorded) is not None
    with caplog.at_level(logging.INFO, logger="marabunta.comms.codec"):
        for _ in range(30 * 10):  # 30 s: live frames at 10 Hz, the recording once a second
            now[0] += SEC // 10
            assert dec.decode(live.next(0.0, 0.0, 0.0)) is not None
            if now[0] % SEC == NOW % SEC:
                assert dec.decode(recorded) is None
    assert dec.stats["clock_skew"] + dec.stats["replay"] == 30  # every replay counted
    warnings = [r for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(warnings) == 1, [r.getMessage() for r in warnings]
    assert [e for e, _f in seen] == ["clock_skew", "clock_ok"]


def test_skewed_forgeries_report_nothing_and_cost_one_mac_per_sender_per_second() -> None:
    now = [NOW]
    seen: list[str] = []
    dec = counting(wall_ns=lambda: now[0], report=lambda event, fields: seen.append(event))
    for i in range(1000):  # 10 s of 100 forgeries/s, skewed, claiming to be robots 2 and 3
        body = bytes([VERSION, 1]) + struct.pack("<HIIq", 2 + i % 2, 1, i, now[0] - 3600 * SEC)
        rejected(body + bytes(20), "clock_skew", dec)
        now[0] += SEC // 100
    assert seen == []
    assert 2 * 10 <= dec.macs <= 2 * (10 + 1)  # 2 senders, one probe per PROBE_INTERVAL


def test_our_own_id_from_another_robot_is_a_duplicate_id() -> None:
    dec, seen = reporting()
    mine = StateSender(KEY, 1, wall_ns=lambda: NOW)
    twin = StateSender(KEY, 1, wall_ns=lambda: NOW + 1)
    for _ in range(5):
        echo = mine.next(0.0, 0.0, 0.0)
        dec.note_sent(echo)
        rejected(echo, "own", dec)
        rejected(twin.next(0.0, 0.0, 0.0), "duplicate_id", dec)
    assert [(e, f["robot"]) for e, f in seen] == [("duplicate_id", 1)]  # reported once
    assert "with our id 1" in seen[0][1]["message"]


def test_two_robots_with_one_id_are_told_apart_from_a_restart() -> None:
    t = [NOW]
    dec, seen = reporting(wall_ns=lambda: t[0])

    def clock() -> int:
        t[0] += SEC // 20
        return t[0]

    first = StateSender(KEY, 4, epoch=111, wall_ns=clock)
    assert dec.decode(first.next(0.0, 0.0, 0.0)) is not None
    restarted = StateSender(KEY, 4, epoch=222, wall_ns=clock)  # first one is gone
    for _ in range(5):
        assert dec.decode(restarted.next(0.0, 0.0, 0.0)) is not None
    assert dec.stats["restarts"] == 1 and dec.stats["id_clash"] == 0
    assert [e for e, _f in seen] == ["restart"]
    twin = StateSender(KEY, 4, epoch=333, wall_ns=clock)  # a second robot with id 4
    for _ in range(5):  # both send, interleaved in time
        assert dec.decode(twin.next(0.0, 0.0, 0.0)) is not None
        assert dec.decode(restarted.next(0.0, 0.0, 0.0)) is not None
    # 333 once looked like a restart; every switch back is a clash
    assert dec.stats["restarts"] == 2 and dec.stats["id_clash"] == 9
    assert [e for e, _f in seen] == ["restart", "restart", "duplicate_id"]
    assert "two robots are sending frames with id 4" in seen[-1][1]["message"]


# -- StateSender ---------------------------------------------------------------------


def test_state_sender_counts_seq_and_uses_epoch_and_clock() -> None:
    sender = StateSender(KEY, 5, epoch=1234, wall_ns=lambda: NOW)
    assert sender.epoch == 1234 and sender.seq == 0
    dec = decoder()
    first = dec.decode(sender.next(0.5, 1.0, 2.0))
    second = dec.decode(sender.next(0.6, 1.0, 2.0, t_wall_ns=NOW + 99))
    assert first is not None and second is not None
    assert (first.sender, first.epoch, first.seq, first.t_wall_ns) == (5, 1234, 1, NOW)
    assert (second.seq, second.t_wall_ns) == (2, NOW + 99)
    assert Encoder is StateSender


def test_state_sender_draws_a_random_epoch_per_incarnation() -> None:
    # with a fixed clock: the epoch is not the start second, so restarts differ
    epochs = {StateSender(KEY, 5, wall_ns=lambda: NOW).epoch for _ in range(50)}
    assert len(epochs) == 50  # 50 draws of 32 bits: a collision has odds of 3e-7
    assert all(0 <= e < 2**32 for e in epochs)


def test_state_sender_wraps_heading() -> None:
    sender = StateSender(KEY, 5, epoch=1)
    out = parse(sender.next(3 * math.pi / 2, 0.0, 0.0), KEY)
    assert out.heading == pytest.approx(-math.pi / 2, abs=1e-6)


def test_state_sender_rolls_epoch_over_at_seq_limit() -> None:
    sender = StateSender(KEY, 5, epoch=10)
    sender._seq = 2**32 - 1
    out = parse(sender.next(0.0, 0.0, 0.0), KEY)
    assert out.epoch != 10 and out.seq == 1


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
    data = bytes([VERSION, 1]) + tail[2:]
    dec = decoder()
    assert dec.decode(data) is None
    assert dec.stats["accepted"] == dec.stats["internal"] == 0
    assert sum(dec.stats[r] for r in REASONS) == 1


@FUZZ
@given(st.integers(0, 19).filter(lambda s: s != 1), st.binary(min_size=20, max_size=20))
def test_random_frames_with_a_plausible_header_fail_on_the_tag(sender: int, tail: bytes) -> None:
    """Known sender, fresh timestamp: only the tag can tell, and it does."""
    data = bytes([VERSION, 1]) + struct.pack("<HIIq", sender, 5, 6, NOW) + tail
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
    dec = decoder(own_id=None, wall_ns=lambda: msg.t_wall_ns)  # the original is fresh
    result = dec.decode(bytes(data))
    if bytes(data) == valid:  # flips cancelled out: the original frame
        assert result == parse(valid, KEY)
    else:
        assert result is None
        assert dec.stats["accepted"] == 0 and dec.stats["internal"] == 0
        cheap = ("version", "type", "unknown_sender", "clock_skew", "tag")
        assert sum(dec.stats[r] for r in cheap) == 1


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

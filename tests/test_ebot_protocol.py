"""The eBot protocol's pure functions: command bytes, line splitting, stream parsing (no I/O)."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from marabunta.body.ebot import protocol
from marabunta.body.ebot.protocol import LineSplitter, Rejected, Sample, StreamFormat

# A line as the issue describes it, with hand-converted values below.
LINE = (
    b"12345;100;-200;16384;261;-130;1305;300;2500;1200;2499;2450;80;150;-149;0.25;1;24.5;7.4;0.31"
)


def test_commands_are_the_api_bytes() -> None:
    assert protocol.QUERY == b"<<1?" and protocol.ENABLE == b"<<1E" and protocol.OPEN == b"<<1O"
    assert protocol.FLUSH == b"F" and protocol.HALT == b"2H"
    assert (protocol.LED_ON, protocol.LED_OFF) == (b"2L", b"2l")
    # int((speed + 2)·100): 200 stops, 300 is full ahead, 100 full reverse
    assert protocol.wheels(0.0, 0.0) == b"8w200;200"
    assert protocol.wheels(1.0, 1.0) == b"8w300;300"
    assert protocol.wheels(-1.0, 0.5) == b"8w100;250"
    assert protocol.wheels(0.29, -0.29) == b"8w229;171"  # not 228 from 228.99999...
    assert protocol.wheels(7.0, -3.0) == b"8w300;100"  # clipped
    assert protocol.wheels(math.nan, 0.0) == b"8w200;200"


def test_buzzer_length_prefix() -> None:
    # first byte chr(48 + len(rest)): "B500;440" has 8 bytes -> "8"
    assert protocol.buzzer(500, 440) == b"8B500;440"
    assert protocol.buzzer(5, 1000) == b"7B5;1000"
    assert protocol.buzzer(9999, 20000) == b";B9999;20000"  # 11 -> chr(59)
    with pytest.raises(ValueError, match="buzzer time"):
        protocol.buzzer(10000, 440)
    with pytest.raises(ValueError, match="buzzer frequency"):
        protocol.buzzer(100, 0)


def test_handshake_replies() -> None:
    assert protocol.is_identity(b"eBot-7") and not protocol.is_identity(b"xeBot")
    assert protocol.is_enable_reply(b">>1B") and protocol.is_enable_reply(b">>\r")
    assert not protocol.is_enable_reply(b">>1C")


def test_parse_converts_units() -> None:
    s = protocol.parse_line(LINE)
    assert isinstance(s, Sample)
    assert s.t_ms == 12345
    assert s.accel == pytest.approx((100 / 16384, -200 / 16384, 1.0))
    assert s.gyro == pytest.approx((2.0, -130 / 130.5, 10.0))  # counts / 130.5 = °/s
    # 2500 and 2450 are no echo (threshold 2450), 2499 too; 1200 mm is a wall
    assert s.ranges == (300.0, None, 1200.0, None, None, 80.0)
    assert (s.enc_right, s.enc_left) == (150.0, -149.0)
    assert (s.ldr_top, s.ldr_front) == (0.25, 1.0)
    assert (s.temp, s.voltage, s.current) == (24.5, 7.4, 0.31)


def test_gyro_scale_and_echo_threshold_are_configurable() -> None:
    fmt = StreamFormat(gyro_scale=65.5, no_echo_mm=2600)
    s = protocol.parse_line(LINE, fmt)
    assert isinstance(s, Sample)
    assert s.gyro[2] == pytest.approx(1305 / 65.5)
    assert s.ranges[1] == 2500.0


def _with(field: int, value: bytes) -> bytes:
    parts = LINE.split(b";")
    parts[field] = value
    return b";".join(parts)


@pytest.mark.parametrize(
    ("line", "reason"),
    [
        (b"", "field_count"),
        (LINE + b";1", "field_count"),
        (b";".join(LINE.split(b";")[:19]), "field_count"),
        (_with(3, b"12a"), "not_numeric"),
        (_with(3, b""), "not_numeric"),
        (_with(3, b"1_000"), "not_numeric"),  # float() would accept it
        (_with(3, b" 12"), "not_numeric"),
        (_with(3, b"1e"), "not_numeric"),
        (_with(3, b"--1"), "not_numeric"),
        (_with(6, b"nan"), "not_finite"),
        (_with(6, b"-inf"), "not_finite"),
        (_with(6, b"Infinity"), "not_finite"),
        (_with(6, b"1e999"), "not_finite"),
        (_with(6, b"40000"), "out_of_range"),  # beyond int16 counts
        (_with(0, b"-1"), "out_of_range"),
        (_with(9, b"-5"), "out_of_range"),
        (_with(13, b"2500"), "out_of_range"),  # 2.5 m/s is no eBot wheel
        (_with(15, b"1.01"), "out_of_range"),  # LDR is 0..1
        (_with(19, b"99"), "out_of_range"),
        (b"\xff\xfe" + LINE[2:], "not_numeric"),
    ],
)
def test_rejections_name_the_reason(line: bytes, reason: str) -> None:
    assert protocol.parse_line(line) == Rejected(reason)
    assert reason in protocol.REASONS


def test_splitter_cuts_lines_across_chunks_and_strips_cr() -> None:
    sp = LineSplitter(max_line=16)
    assert sp.feed(b"ab") == []
    assert sp.feed(b"c\r\nde") == [b"abc"]
    assert sp.feed(b"f\n\n") == [b"def", b""]


def test_splitter_rejects_overlong_lines_and_resynchronises() -> None:
    sp = LineSplitter(max_line=8)
    out = sp.feed(b"0123456789")  # too long already, no newline yet
    assert out == [Rejected("overlong")]
    assert sp.feed(b"more junk") == []  # still the same overlong line
    assert sp.feed(b"x\nok\n") == [b"ok"]
    assert sp.feed(b"123456789\nfine\n") == [Rejected("overlong"), b"fine"]
    assert sp.feed(b"12345678\n") == [b"12345678"]  # exactly max_line is fine


def test_wheel_fractions_follow_the_kinematics() -> None:
    L, vmax = 0.1, 0.3
    u_l, u_r = protocol.wheel_fractions(0.1, 1.0, L, vmax)
    # v_R,L = v ± ω L/2 = 0.1 ± 0.05
    assert (u_l * vmax, u_r * vmax) == pytest.approx((0.05, 0.15))
    # ω needing more than v_max per wheel: clipped to 2 v_max/L and v dropped to 0
    u_l, u_r = protocol.wheel_fractions(0.2, 100.0, L, vmax)
    assert (u_l, u_r) == pytest.approx((-1.0, 1.0))
    # rotation priority: ω = 4 rad/s needs 0.2 m/s per wheel, leaving 0.1 m/s for v
    u_l, u_r = protocol.wheel_fractions(0.3, -4.0, L, vmax)
    assert (u_l * vmax, u_r * vmax) == pytest.approx((0.3, -0.1))
    assert protocol.wheel_fractions(math.inf, 0.0, L, vmax) == (0.0, 0.0)


@settings(max_examples=300, deadline=None)
@given(st.floats(allow_nan=True), st.floats(allow_nan=True))
def test_wheel_fractions_stay_in_range(v: float, omega: float) -> None:
    u_l, u_r = protocol.wheel_fractions(v, omega, 0.1, 0.3)
    assert -1.0 <= u_l <= 1.0 and -1.0 <= u_r <= 1.0
    cmd = protocol.wheels(u_l, u_r)
    left, right = (int(x) for x in cmd[2:].split(b";"))
    assert 100 <= left <= 300 and 100 <= right <= 300


@settings(max_examples=500, deadline=None)
@given(st.binary(max_size=400))
def test_parse_never_raises_on_bytes(data: bytes) -> None:
    got = protocol.parse_line(data)
    assert isinstance(got, (Sample, Rejected))
    if isinstance(got, Rejected):
        assert got.reason in protocol.REASONS


field = st.one_of(
    st.integers(-50000, 50000).map(lambda i: str(i).encode()),
    st.floats(allow_nan=True, allow_infinity=True).map(lambda f: repr(f).encode()),
    st.sampled_from([b"", b"nan", b"inf", b"-", b"1e", b"1e400", b"0x10", b"\x00"]),
)


@settings(max_examples=500, deadline=None)
@given(st.lists(field, min_size=18, max_size=22))
def test_parse_never_raises_on_near_valid_lines(parts: list[bytes]) -> None:
    got = protocol.parse_line(b";".join(parts))
    if isinstance(got, Sample):  # accepted: every value finite and within the limits
        values = [got.t_ms, *got.accel, *got.gyro, got.enc_right, got.ldr_top, got.current]
        assert all(math.isfinite(x) for x in values)
        assert 0.0 <= got.ldr_top <= 1.0 and abs(got.gyro[2]) <= 32768 / 130.5
    else:
        assert got.reason in protocol.REASONS


def _reference_split(chunks: list[bytes], max_line: int) -> list[bytes | Rejected]:
    """The whole stream split at once; the unterminated tail is still pending, except that
    a tail already too long has been reported."""
    *complete, tail = b"".join(chunks).split(b"\n")
    expected: list[bytes | Rejected] = [
        Rejected("overlong") if len(line) > max_line else line.rstrip(b"\r") for line in complete
    ]
    if len(tail) > max_line:
        expected.append(Rejected("overlong"))
    return expected


@settings(max_examples=300, deadline=None)
@given(st.lists(st.binary(max_size=40), max_size=20), st.integers(1, 64))
def test_splitter_matches_a_reference_split(chunks: list[bytes], max_line: int) -> None:
    sp = LineSplitter(max_line)
    got: list[bytes | Rejected] = []
    for c in chunks:
        got.extend(sp.feed(c))
    assert got == _reference_split(chunks, max_line)


_WHOLE_LINE = st.binary(max_size=40).map(lambda b: b.replace(b"\n", b"") + b"\n")


@settings(max_examples=300, deadline=None)
@given(st.lists(st.one_of(_WHOLE_LINE, st.binary(max_size=40)), max_size=20), st.integers(1, 64))
def test_splitter_reads_of_one_whole_line_match_the_reference(
    chunks: list[bytes], max_line: int
) -> None:
    # the reader's usual read is exactly one line, which takes the splitter's short path:
    # mixed with arbitrary chunks (a partial line pending, an overlong one being
    # discarded) it must cut the stream as one split of the whole does
    sp = LineSplitter(max_line)
    got: list[bytes | Rejected] = []
    for c in chunks:
        got.extend(sp.feed(c))
    assert got == _reference_split(chunks, max_line)


def test_splitter_short_path_keeps_the_length_limit_and_the_discard_state() -> None:
    sp = LineSplitter(max_line=8)
    assert sp.feed(b"12345678\r\n") == [Rejected("overlong")]  # 9 bytes before the \n
    assert sp.feed(b"12345678\n") == [b"12345678"]
    assert sp.feed(b"0123456789") == [Rejected("overlong")]  # discarding to its newline
    assert sp.feed(b"tail\n") == []  # the rest of that line, not a line of its own
    assert sp.feed(b"ok\n") == [b"ok"]
    assert sp.feed(b"par") == []
    assert sp.feed(b"tial\n") == [b"partial"]  # a pending partial line is joined


def test_speed_codes_are_the_api_formula() -> None:
    # int((u + 2)·100), the eBot API's formula, for exact decimals; clipped; NaN stops
    for u, code in [(-1.0, 100), (-0.5, 150), (0.0, 200), (0.29, 229), (1.0, 300)]:
        assert protocol.speed_code(u) == code
    assert protocol.speed_code(7.0) == 300 and protocol.speed_code(-3.0) == 100
    assert protocol.speed_code(math.nan) == 200
    assert protocol.wheels(0.29, -0.5) == b"8w229;150"

"""The eBot serial protocol as pure functions over bytes (no I/O).

Commands are plain ASCII with no terminator (what the eBot Python API sends):

- handshake: ``<<1?`` until a line starting ``eB`` comes back, ``<<1E`` (reply ``>>1B`` or
  ``>>``), then ``<<1O`` and ``F``;
- wheels ``8w{L};{R}`` with L, R = int((u + 2)·100) for u in [-1, 1] (``8w200;200`` stops);
- halt ``2H``; LED ``2L`` / ``2l``;
- buzzer ``{n}B{ms};{Hz}`` whose first byte is chr(48 + len("B{ms};{Hz}")).

The robot streams one line about every 50 ms::

    t_ms;Ax;Ay;Az;Gx;Gy;Gz;US_rr;US_r;US_f;US_l;US_rl;US_b;enc_R;enc_L;LDR_top;LDR_front;temp;V;I

:class:`LineSplitter` cuts the byte stream into lines (bounded length) and
:func:`parse_line` turns one line into a :class:`Sample` or a :class:`Rejected`
naming the reason; neither ever raises on any input.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

QUERY = b"<<1?"
ENABLE = b"<<1E"
OPEN = b"<<1O"
FLUSH = b"F"
HALT = b"2H"
LED_ON = b"2L"
LED_OFF = b"2l"
STOP = b"8w200;200"

N_FIELDS = 20
MAX_BUZZER_MS = 9999  # keeps the length prefix a digit or ':'/';' (never '<')
MAX_BUZZER_HZ = 20000

#: the rejection reasons parse_line and LineSplitter give (the driver counts each)
REASONS = ("overlong", "field_count", "not_numeric", "not_finite", "out_of_range")
_NUMERIC = b"0123456789.-+eE;"
_NON_FINITE = frozenset({b"nan", b"inf", b"infinity"})


def is_identity(line: bytes) -> bool:
    """Whether ``line`` answers ``<<1?`` (it starts with ``eB``)."""
    return line.startswith(b"eB")


def is_enable_reply(line: bytes) -> bool:
    """Whether ``line`` answers ``<<1E`` (``>>1B`` or ``>>``)."""
    return line.rstrip(b"\r\n") in (b">>1B", b">>")


def speed_code(u: float) -> int:
    """The wheel code int((u + 2)·100) of a fraction of top speed ``u`` (clipped to
    [-1, 1]; NaN stops): 100 full reverse, 200 stop, 300 full ahead."""
    u = 0.0 if math.isnan(u) else min(1.0, max(-1.0, u))
    # int() as the eBot API does; the 1e-9 undoes binary rounding (0.29 -> 229, not 228)
    return int((u + 2.0) * 100.0 + 1e-9)


def wheel_command(left: int, right: int) -> bytes:
    """The wheel command ``8w{L};{R}`` for wheel codes (:func:`speed_code`)."""
    return b"8w%d;%d" % (left, right)


def wheels(left: float, right: float) -> bytes:
    """The wheel command for fractions of top speed ``left``, ``right`` (clipped to [-1, 1])."""
    return wheel_command(speed_code(left), speed_code(right))


def decode_wheels(code: int) -> float:
    """The fraction of top speed that a wheel code stands for: (code - 200)/100."""
    return (code - 200) / 100.0


def buzzer(ms: int, hz: int) -> bytes:
    """The buzzer command: ``ms`` milliseconds at ``hz`` Hz."""
    if not (isinstance(ms, int) and 0 <= ms <= MAX_BUZZER_MS):
        raise ValueError(f"buzzer time must be an integer from 0 to {MAX_BUZZER_MS} ms, got {ms}")
    if not (isinstance(hz, int) and 0 < hz <= MAX_BUZZER_HZ):
        raise ValueError(f"buzzer frequency must be an integer from 1 to {MAX_BUZZER_HZ} Hz")
    rest = b"B%d;%d" % (ms, hz)
    return bytes([48 + len(rest)]) + rest


def wheel_fractions(
    v: float, omega: float, wheel_base: float, top_speed: float
) -> tuple[float, float]:
    """(u_L, u_R) for forward speed ``v`` (m/s) and turn rate ``omega`` (rad/s).

    v_R,L = v ± ω·L/2 with |v_R,L| <= v_max; rotation has priority: ω is clipped to
    ±2 v_max/L first, then v to ±(v_max - |ω|·L/2), so a saturated robot still turns.
    """
    if not (math.isfinite(v) and math.isfinite(omega)):
        return 0.0, 0.0
    half = 0.5 * wheel_base
    turn = min(top_speed, max(-top_speed, omega * half))
    room = top_speed - abs(turn)
    v = min(room, max(-room, v))
    u_l = min(1.0, max(-1.0, (v - turn) / top_speed))  # (rounding may overshoot by an ulp)
    u_r = min(1.0, max(-1.0, (v + turn) / top_speed))
    return u_l, u_r


@dataclass(frozen=True)
class StreamFormat:
    """How to read the sensor line: scales and the bounds of plausible values."""

    gyro_scale: float = 130.5  # counts per °/s (MPU-6050 at ±250 °/s)
    accel_scale: float = 16384.0  # counts per g (±2 g)
    no_echo_mm: float = 2450.0  # a range at or above this is "no echo" (about 2500)
    max_range_mm: float = 10000.0
    max_wheel_mm_s: float = 2000.0
    min_temp: float = -40.0
    max_temp: float = 125.0
    max_voltage: float = 30.0
    max_current: float = 20.0


class Rejected(NamedTuple):
    """A line that was not a valid sample; ``reason`` is one of :data:`REASONS`."""

    reason: str


class Sample(NamedTuple):
    """One sensor line, in physical units (a named tuple: the reader makes one per line,
    20 a second, and a tuple is a quarter of a frozen dataclass's cost to build)."""

    t_ms: int  # robot time (ms)
    accel: tuple[float, float, float]  # g
    gyro: tuple[float, float, float]  # °/s; z is the yaw rate, counter-clockwise positive
    ranges: tuple[float | None, ...]  # mm: right, front right, front, front left, left, back
    enc_right: float  # wheel speed (mm/s)
    enc_left: float
    ldr_top: float  # 0..1
    ldr_front: float
    temp: float  # °C
    voltage: float  # V
    current: float  # A


DEFAULT_FORMAT = StreamFormat()


def _limits(fmt: StreamFormat) -> tuple[tuple[float, float], ...]:
    i16 = (-32768.0, 32767.0)
    rng = (0.0, fmt.max_range_mm)
    enc = (-fmt.max_wheel_mm_s, fmt.max_wheel_mm_s)
    return (
        (0.0, 2.0**32),
        *(i16,) * 6,
        *(rng,) * 6,
        enc,
        enc,
        (0.0, 1.0),
        (0.0, 1.0),
        (fmt.min_temp, fmt.max_temp),
        (0.0, fmt.max_voltage),
        (-fmt.max_current, fmt.max_current),
    )


_LIMITS_CACHE: dict[StreamFormat, tuple[tuple[float, float], ...]] = {}


def parse_line(line: bytes, fmt: StreamFormat = DEFAULT_FORMAT) -> Sample | Rejected:
    """One stream line (without its newline) as a :class:`Sample`, or why not."""
    parts = line.split(b";")
    if len(parts) != N_FIELDS:
        return Rejected("field_count")
    if line.translate(None, _NUMERIC):  # a byte no number has (letters, spaces, '_', ...)
        lowered = {p.strip().lstrip(b"+-").lower() for p in parts}
        return Rejected("not_finite" if lowered & _NON_FINITE else "not_numeric")
    try:
        v = list(map(float, parts))
    except ValueError:
        return Rejected("not_numeric")
    limits = _LIMITS_CACHE.get(fmt)
    if limits is None:
        limits = _LIMITS_CACHE.setdefault(fmt, _limits(fmt))
    for value, (lo, hi) in zip(v, limits, strict=True):  # both N_FIELDS long
        if not lo <= value <= hi:  # NaN fails too
            return Rejected("out_of_range" if math.isfinite(value) else "not_finite")
    ka, kg, echo = fmt.accel_scale, fmt.gyro_scale, fmt.no_echo_mm
    return Sample(
        int(v[0]),  # t_ms
        (v[1] / ka, v[2] / ka, v[3] / ka),  # accel
        (v[4] / kg, v[5] / kg, v[6] / kg),  # gyro
        tuple([None if r >= echo else r for r in v[7:13]]),  # ranges
        v[13],  # enc_right
        v[14],  # enc_left
        v[15],  # ldr_top
        v[16],  # ldr_front
        v[17],  # temp
        v[18],  # voltage
        v[19],  # current
    )


class LineSplitter:
    """Cuts a byte stream into lines of at most ``max_line`` bytes.

    :meth:`feed` returns complete lines (``\\r`` and ``\\n`` stripped) and a
    ``Rejected("overlong")`` for every line longer than ``max_line``; the rest of an
    overlong line is discarded up to its newline, so memory stays bounded.
    """

    def __init__(self, max_line: int = 256) -> None:
        if max_line < 1:
            raise ValueError(f"max_line must be positive, got {max_line}")
        self.max_line = max_line
        self._buf = bytearray()
        self._discarding = False

    def feed(self, data: bytes) -> list[bytes | Rejected]:
        buf = self._buf
        end = len(data) - 1
        if not buf and not self._discarding and 0 <= data.find(b"\n") == end <= self.max_line:
            return [data[:end].rstrip(b"\r")]  # the common read: exactly one whole line
        out: list[bytes | Rejected] = []
        start = 0
        while True:
            nl = data.find(b"\n", start)
            chunk = data[start:] if nl < 0 else data[start:nl]
            if self._discarding:
                if nl >= 0:
                    self._discarding = False
            else:
                buf += chunk
                if len(buf) > self.max_line:
                    out.append(Rejected("overlong"))
                    buf.clear()
                    self._discarding = nl < 0
                elif nl >= 0:
                    out.append(bytes(buf).rstrip(b"\r"))
                    buf.clear()
            if nl < 0:
                return out
            start = nl + 1

    def reset(self) -> None:
        """Forget a partial line (after a reconnection)."""
        self._buf.clear()
        self._discarding = False

"""Two codec edges a random test meets only by luck.

* A heading of exactly π (a body or leader at ``heading: 180``) is sent as float32(π),
  which is slightly above ``math.pi``: the decoder must accept it, and reject the next
  float32 above it.
* Within one epoch a sender's ``seq`` rises by one per frame; the same ``seq`` again with
  a later timestamp is a second robot with that id (docs/wire-format.md), reported as such.

Frames here are packed from the documented layout (docs/wire-format.md, ``<BBHIIqfff`` and
an 8-byte keyed BLAKE2s tag), not by the encoder under test.
"""

from __future__ import annotations

import hashlib
import math
import struct

import numpy as np
import pytest

from marabunta.comms.codec import DecodeError, Decoder, StateSender, parse

KEY = bytes(range(32))
NOW = 1_800_000_000 * 10**9
MS = 10**6
F32_PI = float(np.float32(math.pi))  # the float32 nearest π: 3.14159274...
F32_ABOVE_PI = float(np.nextafter(np.float32(math.pi), np.float32(4)))


def packed(sender: int, epoch: int, seq: int, t_ns: int, heading: float) -> bytes:
    body = struct.pack("<BBHIIqfff", 2, 1, sender, epoch, seq, t_ns, heading, 0.5, -0.5)
    return body + hashlib.blake2s(body, key=KEY, digest_size=8).digest()


def decoder(events: list | None = None) -> Decoder:
    report = None if events is None else (lambda event, fields: events.append((event, fields)))
    return Decoder(KEY, range(11), own_id=0, wall_ns=lambda: NOW, report=report)


def test_float32_pi_is_above_math_pi() -> None:
    assert F32_PI > math.pi  # why the limit must be float32(π), not π


@pytest.mark.parametrize("sign", [1, -1])
def test_a_heading_of_exactly_pi_is_accepted(sign: int) -> None:
    frame = packed(3, 77, 1, NOW, sign * F32_PI)
    assert parse(frame, KEY).heading == sign * F32_PI
    dec = decoder()
    msg = dec.decode(frame)
    assert msg is not None and msg.heading == sign * F32_PI
    assert dec.stats["accepted"] == 1 and dec.stats["value"] == 0


@pytest.mark.parametrize("sign", [1, -1])
def test_the_next_float32_beyond_pi_is_a_value_error(sign: int) -> None:
    frame = packed(3, 77, 1, NOW, sign * F32_ABOVE_PI)
    with pytest.raises(DecodeError) as info:
        parse(frame, KEY)
    assert info.value.reason == "value"
    dec = decoder()
    assert dec.decode(frame) is None and dec.stats["value"] == 1


def test_a_robot_at_heading_180_is_heard() -> None:
    """The sender path a user walks: ``heading: 180`` in degrees, framed by the robot's
    sender, decoded by a neighbour."""
    sender = StateSender(KEY, 4, epoch=9, wall_ns=lambda: NOW)
    frame = sender.next(math.radians(180.0), 0.0, 0.0)
    assert struct.unpack_from("<f", frame, 20)[0] == F32_PI  # π went on the air as float32(π)
    dec = decoder()
    msg = dec.decode(frame)
    assert msg is not None and abs(msg.heading) == F32_PI


def test_a_repeated_seq_within_one_epoch_is_two_robots_sharing_an_id() -> None:
    events: list = []
    dec = decoder(events)
    assert dec.decode(packed(5, 1234, 10, NOW - 3 * MS, 0.1)) is not None
    assert dec.decode(packed(5, 1234, 11, NOW - 2 * MS, 0.2)) is not None
    assert dec.stats["id_clash"] == 0
    # the same seq again, later: a second sender configured with id 5, started at once
    assert dec.decode(packed(5, 1234, 11, NOW - 1 * MS, 0.3)) is not None
    assert dec.stats["id_clash"] == 1 and dec.stats["restarts"] == 0
    clashes = [f for e, f in events if e == "duplicate_id"]
    assert len(clashes) == 1 and clashes[0]["robot"] == 5
    assert "two robots are sending frames with id 5" in clashes[0]["message"]


def test_rising_seqs_within_one_epoch_are_no_clash() -> None:
    events: list = []
    dec = decoder(events)
    for i in range(5):
        assert dec.decode(packed(5, 1234, 1 + i, NOW - (5 - i) * MS, 0.1)) is not None
    assert dec.stats["id_clash"] == 0 and events == []


def test_echoes_of_our_earlier_runs_stay_ours() -> None:
    """A robot's service notes the epochs of each run it hosted (runtime/service.py): a late
    echo or a replay of any of those runs' frames is ``own``, and only a frame with our id
    that we never sent is another robot's."""
    events: list = []
    dec = decoder(events)  # own_id 0
    for epoch, last_seq in ((111, 900), (222, 40), (333, 7)):  # three runs, oldest first
        dec.note_own(epoch, last_seq)
    for i, (epoch, seq) in enumerate(((111, 900), (111, 3), (222, 40), (333, 1))):
        assert dec.decode(packed(0, epoch, seq, NOW - (9 - i) * MS, 0.0)) is None
    assert dec.stats["own"] == 4 and dec.stats["duplicate_id"] == 0 and events == []
    # our id, but a frame we never sent: someone else configured with it
    assert dec.decode(packed(0, 222, 41, NOW - 1 * MS, 0.0)) is None
    assert dec.stats["duplicate_id"] == 1
    assert [e for e, _f in events] == ["duplicate_id"]

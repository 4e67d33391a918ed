"""Fragments of frames larger than one radio payload (``marabunta.comms.fragment``).

References are independent of the module: the fragment layout is packed by hand from
docs/xbee.md (``xbee_support.reference_split``), and what a receiver must make of a
sequence of fragments of one message (delivered or not, and each counter) is worked out
by :func:`expected_outcome`, a direct reading of the rules in the docs, one message at a
time.
"""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from xbee_support import reference_split

from marabunta.comms import fragment
from marabunta.comms.codec import CMD_FRAME_SIZE, FRAME_SIZE
from marabunta.comms.fragment import Reassembler, split


def expected_outcome(count: int, order: list[int]) -> tuple[bool, dict[str, int]]:
    """What the docs say a receiver makes of fragments ``order`` (indices) of one message of
    ``count`` fragments, followed by the timeout: delivered?, and the counters."""
    c = dict.fromkeys(("frag_duplicate", "frag_out_of_order", "frag_incomplete"), 0)
    state, have = "none", 0
    for i in order:
        if state == "none":
            if i == 0:
                state, have = "open", 1
            else:  # the first fragment is not first: the message is given up
                state = "given up"
                c["frag_out_of_order"] += 1
                c["frag_incomplete"] += 1
        elif state == "open":
            if i < have:
                c["frag_duplicate"] += 1
            elif i == have:
                have += 1
                if have == count:
                    state = "done"
            else:  # a gap
                state = "given up"
                c["frag_out_of_order"] += 1
                c["frag_incomplete"] += 1
        elif state == "done":
            c["frag_duplicate"] += 1
        else:
            c["frag_out_of_order"] += 1
    if state == "open":  # never completed: the timeout gives it up
        c["frag_incomplete"] += 1
    return state == "done", c


FRAMES = st.binary(min_size=1, max_size=600)
NP = st.integers(fragment.HEADER_SIZE + 1, 255)


@settings(max_examples=300, deadline=None)
@given(FRAMES, NP, st.integers(0, 0xFFFF))
def test_split_is_the_documented_layout_and_reassembles(frame, np_, msg_id) -> None:
    if len(frame) > max(np_, 8 * (np_ - 5)):
        with pytest.raises(ValueError, match="exceed"):
            split(frame, np_, msg_id)
        return
    parts = split(frame, np_, msg_id)
    assert parts == reference_split(frame, np_, msg_id)
    assert all(len(p) <= np_ for p in parts)
    r = Reassembler()
    out = [r.feed(b"src", p, 0.0) for p in parts] if len(parts) > 1 else [frame]
    assert out[-1] == frame and all(o is None for o in out[:-1])
    assert r.held() == 0


def test_a_state_frame_is_never_touched_and_a_command_takes_two_payloads() -> None:
    state = bytes(range(FRAME_SIZE))
    for np_ in (FRAME_SIZE, 73, 100, 255):
        assert split(state, np_, 7) == [state]  # no header: the same bytes on the air
        assert not fragment.is_fragment(state)  # a state frame starts with version 2
    command = bytes([2, 2]) + bytes(CMD_FRAME_SIZE - 2)
    assert [len(p) for p in split(command, 73, 7)] == [73, 128 - 68 + 5]
    assert [len(p) for p in split(command, 100, 7)] == [100, 128 - 95 + 5]
    assert fragment.capacity(73) == 8 * 68


@st.composite
def deliveries(draw) -> tuple[int, list[int]]:
    """A message's fragments as a radio might deliver them: some lost, some repeated,
    some swapped."""
    count = draw(st.integers(2, 8))
    order = list(range(count))
    ops = draw(st.lists(st.tuples(st.sampled_from("ldsn"), st.integers(0, 7)), max_size=6))
    for op, k in ops:
        if not order:
            break
        k %= len(order)
        if op == "l":
            del order[k]
        elif op == "d":
            order.insert(k, order[k])
        elif op == "s" and k + 1 < len(order):
            order[k], order[k + 1] = order[k + 1], order[k]
    return count, order


@settings(max_examples=400, deadline=None)
@given(deliveries(), st.integers(6, 40), st.data())
def test_lost_duplicated_and_reordered_fragments_are_counted_and_dropped(case, chunk, data) -> None:
    count, order = case
    tail = data.draw(st.integers(6, chunk), label="tail")  # the last chunk: 6 .. chunk bytes
    frame = data.draw(
        st.binary(min_size=chunk * (count - 1) + tail, max_size=chunk * (count - 1) + tail)
    )
    np_ = chunk + 5
    parts = reference_split(frame, np_, 0x1234)
    assert len(parts) == count
    r = Reassembler(timeout=2.0)
    got = [w for i in order if (w := r.feed(b"\x00\x13\xa2\x00", parts[i], 0.1)) is not None]
    r.expire(10.0)  # long after: whatever is still open is given up
    delivered, counters = expected_outcome(count, order)
    assert got == ([frame] if delivered else [])
    assert {k: r.stats[k] for k in counters} == counters
    assert r.stats["frag_reassembled"] == int(delivered)
    assert r.stats["frag_received"] == len(order) and r.stats["frag_malformed"] == 0
    assert r.held() == 0


BAD_HEADERS = [
    b"\xf1",  # the magic alone
    b"\xf1\x01\x00\x00\x02",  # a header without a chunk
    b"\xf1\x01\x00\x00\x01x",  # one fragment of one: never sent
    b"\xf1\x01\x00\x02\x02x",  # index beyond count
    b"\xf1\x01\x00\x00\x09x",  # more than 8 fragments
    b"\xf1\x01\x00\x00\x00x",  # zero fragments
]


@pytest.mark.parametrize("payload", BAD_HEADERS)
def test_impossible_headers_are_malformed(payload: bytes) -> None:
    r = Reassembler()
    assert r.feed(b"a", payload, 0.0) is None
    assert r.stats["frag_malformed"] == 1 and r.stats["frag_received"] == 1 and r.held() == 0


def test_a_fragment_whose_count_disagrees_with_its_message_is_malformed() -> None:
    frame = bytes(range(130))
    a = reference_split(frame, 73, 5)
    r = Reassembler()
    assert r.feed(b"a", a[0], 0.0) is None
    liar = bytearray(a[1])
    liar[4] = 3  # says 3 fragments, its message has 2
    assert r.feed(b"a", bytes(liar), 0.0) is None
    assert r.stats["frag_malformed"] == 1
    assert r.feed(b"a", a[1], 0.0) == frame  # the true one still completes it


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 3), st.binary(max_size=80)), max_size=60))
def test_any_bytes_never_raise_and_every_fragment_is_accounted_once(inputs) -> None:
    r = Reassembler()
    taken_frames = []
    for t, (src, payload) in enumerate(inputs):
        data = b"\xf1" + payload[1:] if payload else payload
        if (w := r.feed(src, data, t * 0.01)) is not None:
            taken_frames.append(w)
    s = r.stats
    dropped = s["frag_malformed"] + s["frag_duplicate"] + s["frag_out_of_order"]
    assert s["frag_received"] == len(inputs)
    assert dropped <= len(inputs)
    assert s["frag_reassembled"] == len(taken_frames)
    # every frame delivered took at least 2 fragments that were not dropped
    assert 2 * len(taken_frames) <= len(inputs) - dropped


def test_sources_and_messages_interleave_and_state_stays_bounded() -> None:
    r = Reassembler(timeout=2.0)
    frames = {src: bytes([src]) * 200 for src in range(3)}
    parts = {src: reference_split(f, 73, 100 + src) for src, f in frames.items()}
    got = []
    for i in range(3):  # fragment i of every source, then i + 1 ...
        for src in range(3):
            if (w := r.feed(src, parts[src][i], 0.0)) is not None:
                got.append(w)
    assert sorted(got) == sorted(frames.values()) and r.stats["frag_reassembled"] == 3
    # a flood of first fragments: a few messages per source, a few hundred sources at most
    flood = Reassembler(timeout=2.0)
    for n in range(5000):
        first = reference_split(bytes(100), 73, n)[0]
        flood.feed(n % 1000, first, 0.0)
    assert flood.sources() <= fragment.MAX_SOURCES
    assert flood.held() <= fragment.MAX_SOURCES * fragment.PENDING_PER_SOURCE
    assert flood.stats["frag_incomplete"] == 5000 - flood.held()
    one = Reassembler(timeout=2.0)  # one source starting message after message
    for n in range(100):
        one.feed(b"s", reference_split(bytes(100), 73, n)[0], 0.0)
    assert one.held() == fragment.PENDING_PER_SOURCE and one.sources() == 1
    assert one.stats["frag_incomplete"] == 100 - fragment.PENDING_PER_SOURCE


def test_the_timeout_gives_a_message_up_and_a_late_fragment_is_dropped() -> None:
    frame = bytes(range(128))
    a, b = reference_split(frame, 73, 9)
    r = Reassembler(timeout=2.0)
    assert r.feed(b"s", a, 10.0) is None
    assert r.feed(b"s", b, 11.9) == frame  # within the timeout
    c, d = reference_split(frame, 73, 10)
    assert r.feed(b"s", c, 20.0) is None
    assert r.feed(b"t", a, 21.9) is None  # another source, just before
    assert r.feed(b"s", d, 22.1) is None  # its message was given up at 22.0
    assert r.stats["frag_incomplete"] == 1 and r.stats["frag_out_of_order"] == 1
    # a sender that restarted reuses ids: long after, id 9 is a new message again
    assert r.feed(b"s", a, 40.0) is None and r.feed(b"s", b, 40.0) == frame

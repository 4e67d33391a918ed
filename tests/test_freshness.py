"""Freshness rules (docs/wire-format.md, "Freshness"), on explicit nanosecond times.

The references are the rules as the document states them: a window around the
receiver's clock, a strictly rising timestamp per sender, and epochs that tell a
restart (a new epoch) from two senders sharing an id (an epoch that comes back).
"""

from __future__ import annotations

import pytest
from conftest import base_config
from hypothesis import given, settings
from hypothesis import strategies as st

from marabunta import config
from marabunta.comms.freshness import DEFAULT_WINDOW, RETIRED_EPOCHS, Freshness, Note
from marabunta.errors import ConfigError

S = 1_000_000_000
NOW = 1_800_000_000 * S


def test_the_window_is_symmetric_and_inclusive() -> None:
    f = Freshness(window=1.0)
    assert f.check(4, NOW - S, NOW) is None
    assert f.check(4, NOW + S, NOW) is None
    assert f.check(4, NOW - S - 1, NOW) == "clock_skew"
    assert f.check(4, NOW + S + 1, NOW) == "clock_skew"
    assert f.check(4, NOW - 3600 * S, NOW) == "clock_skew"


def test_check_changes_nothing_and_commit_sets_the_order() -> None:
    f = Freshness()
    assert f.check(4, NOW, NOW) is None
    assert f.check(4, NOW, NOW) is None  # still nothing stored
    assert f.commit(4, epoch=1, seq=1, t_ns=NOW) is Note.FIRST
    assert f.check(4, NOW, NOW) == "replay"  # same timestamp
    assert f.check(4, NOW - 1, NOW) == "replay"  # older
    assert f.check(4, NOW + 1, NOW) is None
    assert f.check(5, NOW - 1, NOW) is None  # per sender


def test_a_restart_is_taken_whatever_its_epoch_and_seq() -> None:
    f = Freshness()
    f.commit(4, epoch=4_000_000_000, seq=10**9, t_ns=NOW)
    assert f.check(4, NOW + S // 10, NOW + S // 10) is None
    assert f.commit(4, epoch=3, seq=1, t_ns=NOW + S // 10) is Note.RESTART
    state = f.last(4)
    assert state is not None and (state.epoch, state.seq) == (3, 1)
    assert state.retired == [4_000_000_000]


@settings(max_examples=200, deadline=None)
@given(
    lead=st.integers(0, S),  # how far ahead of the receiver a frame was stamped (in window)
    elapsed=st.integers(0, 5 * S),  # receiver time since then
)
def test_no_frame_silences_a_sender_for_longer_than_the_window(lead: int, elapsed: int) -> None:
    """After any accepted frame, a sender with a right clock is heard again once
    ``window`` has passed, whatever that frame said."""
    f = Freshness(window=1.0)
    assert f.check(4, NOW + lead, NOW) is None
    f.commit(4, epoch=2**32 - 1, seq=2**32 - 1, t_ns=NOW + lead)  # far-future epoch and seq
    now = NOW + elapsed
    verdict = f.check(4, now, now)  # a genuine frame, stamped by a right clock
    if elapsed > lead:
        assert verdict is None
    else:
        assert verdict == "replay" and elapsed <= S  # silenced, but never beyond the window


def test_two_senders_with_one_id_clash_on_every_switch_back() -> None:
    f = Freshness()
    t = NOW
    notes = []
    for i in range(6):  # A, B, A, B, ... in time order
        t += S // 20
        notes.append(f.commit(4, epoch=111 if i % 2 == 0 else 222, seq=1 + i // 2, t_ns=t))
    first, then, *rest = notes
    assert (first, then) == (Note.FIRST, Note.RESTART)  # B looks like a restart at first
    assert rest == [Note.CLASH] * 4


def test_a_seq_that_goes_back_within_one_epoch_is_a_clash() -> None:
    f = Freshness()
    f.commit(4, epoch=7, seq=100, t_ns=NOW)
    assert f.commit(4, epoch=7, seq=101, t_ns=NOW + 1) is Note.SAME
    assert f.commit(4, epoch=7, seq=5, t_ns=NOW + 2) is Note.CLASH


def test_retired_epochs_are_bounded() -> None:
    f = Freshness()
    for i in range(3 * RETIRED_EPOCHS):
        f.commit(4, epoch=i, seq=1, t_ns=NOW + i)
    state = f.last(4)
    assert state is not None
    assert state.retired == list(range(2 * RETIRED_EPOCHS - 1, 3 * RETIRED_EPOCHS - 1))


def test_forget() -> None:
    f = Freshness()
    f.commit(4, 1, 1, NOW)
    f.commit(5, 1, 1, NOW)
    f.forget(4)
    assert f.last(4) is None and f.last(5) is not None
    f.forget()
    assert f.last(5) is None


@pytest.mark.parametrize("window", [0, -1.0, float("nan"), float("inf"), "1"])
def test_bad_window(window: object) -> None:
    with pytest.raises(ValueError, match="window must be a positive number"):
        Freshness(window)  # type: ignore[arg-type]


def test_the_config_default_is_the_documented_window() -> None:
    assert config.NetworkSection().clock_window == DEFAULT_WINDOW == 1.0


@pytest.mark.parametrize("window", [0, -1.0, 1e-4, 1e6, float("nan"), float("inf"), "1 s"])
def test_a_bad_clock_window_is_a_config_error_naming_the_key(window: object) -> None:
    data = base_config(network={"kind": "ring", "k": 2, "clock_window": window})
    with pytest.raises(ConfigError, match=r"^robot3\.yaml: network\.clock_window: ") as info:
        config.from_mapping(data, source="robot3.yaml")
    assert "\n" not in str(info.value)

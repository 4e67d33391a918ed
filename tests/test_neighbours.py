"""Neighbour table: newest state per sender, TTL by the receiver's own clock."""

from __future__ import annotations

import pytest

from marabunta.comms.codec import StateMessage
from marabunta.comms.neighbours import Entry, NeighbourTable


class FakeClock:
    def __init__(self, t: float = 100.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def state(
    sender: int, seq: int, epoch: int = 1, heading: float = 0.0, t: int | None = None
) -> StateMessage:
    """A state sent at ``t`` ns (default: ``seq``, so seq order is time order)."""
    return StateMessage(sender, epoch, seq, seq if t is None else t, heading, 0.0, 0.0)


def test_update_uses_clock_and_keeps_latest() -> None:
    clock = FakeClock()
    table = NeighbourTable(ttl=1.0, clock=clock)
    assert table.update(state(2, 1, heading=0.1))
    clock.t = 100.5
    assert table.update(state(2, 2, heading=0.2))
    entry = table.get(2)
    assert entry == Entry(state(2, 2, heading=0.2), 100.5)
    assert entry is not None and entry.age(101.0) == pytest.approx(0.5)
    assert len(table) == 1 and 2 in table and 3 not in table
    assert table.get(3) is None


def test_older_or_duplicate_updates_are_ignored() -> None:
    """Order is the sender's timestamp (docs/wire-format.md), whatever epoch and seq say."""
    table = NeighbourTable(clock=FakeClock())
    table.update(state(2, 5, epoch=10, t=500), t_rx=1.0)
    assert not table.update(state(2, 4, epoch=10, t=400), t_rx=2.0)  # older
    assert not table.update(state(2, 5, epoch=10, t=500), t_rx=2.0)  # duplicate
    assert not table.update(state(2, 99, epoch=99, t=499), t_rx=2.0)  # older, any epoch
    assert table.get(2) == Entry(state(2, 5, epoch=10, t=500), 1.0)
    # restarted: a new random epoch, maybe smaller, seq from 1, a later timestamp
    assert table.update(state(2, 1, epoch=3, t=600), t_rx=3.0)
    assert table.get(2) == Entry(state(2, 1, epoch=3, t=600), 3.0)


def test_fresh_and_expire_follow_ttl_with_explicit_clock() -> None:
    clock = FakeClock(0.0)
    table = NeighbourTable(ttl=1.5, clock=clock)
    table.update(state(1, 1))  # t_rx = 0.0 from the clock
    table.update(state(2, 1), t_rx=1.0)
    table.update(state(3, 1), t_rx=2.0)
    assert sorted(table.fresh(now=1.5)) == [1, 2, 3]  # age 1.5 == ttl is still fresh
    clock.t = 2.4
    assert sorted(table.fresh()) == [2, 3]
    assert len(table) == 3  # fresh() does not remove
    assert table.expire() == [1]
    assert len(table) == 2 and table.get(1) is None
    assert table.expire(now=10.0) == [2, 3]
    assert len(table) == 0 and table.fresh(now=10.0) == {}


def test_refreshed_entry_survives_expiry() -> None:
    clock = FakeClock(0.0)
    table = NeighbourTable(ttl=1.0, clock=clock)
    table.update(state(4, 1))
    clock.t = 0.9
    table.update(state(4, 2))
    clock.t = 1.5
    assert table.expire() == []
    assert table.fresh()[4].state.seq == 2


@pytest.mark.parametrize("ttl", [0, -1.0, float("nan"), float("inf"), "1"])
def test_bad_ttl(ttl: object) -> None:
    with pytest.raises(ValueError, match="ttl"):
        NeighbourTable(ttl=ttl)  # type: ignore[arg-type]

"""The close shared by buses and bodies (marabunta.closeable): once, whoever calls it.

The per-backend behaviour (idempotent close, use after close is an error, the context
manager) is in tests/test_body_contract.py and tests/test_comms_contract.py; here, what
the shared base promises beyond it, on a body whose stop can be held mid-way."""

from __future__ import annotations

import threading

import pytest

from marabunta.body.base import Body
from marabunta.geometry import Pose


class HeldBody(Body):
    """A body whose stop() waits for ``release``; it counts stops and releases."""

    def __init__(self) -> None:
        super().__init__(1, None)
        self.in_stop = threading.Event()
        self.release = threading.Event()
        self.stops = 0
        self.releases = 0
        self.fail_stop = False

    def pose(self) -> Pose:
        self._check_open()
        return Pose(0.0, 0.0, 0.0)

    def command(self, heading: float, speed: float) -> None:
        self._check_open()

    def stop(self) -> None:
        if self._closed:
            return
        self.stops += 1
        self.in_stop.set()
        assert self.release.wait(10)
        if self.fail_stop:
            raise RuntimeError("wheels stuck")

    def _close(self) -> None:
        self.releases += 1


def test_a_second_close_while_the_first_stops_the_wheels_returns_at_once() -> None:
    body = HeldBody()
    first = threading.Thread(target=body.close)
    first.start()
    assert body.in_stop.wait(10)
    second = threading.Thread(target=body.close)
    second.start()
    second.join(5)
    returned = not second.is_alive()
    body.release.set()
    first.join(10)
    second.join(10)
    assert returned  # it did not wait in a second stop()
    assert (body.stops, body.releases) == (1, 1)
    assert body.closed


def test_the_body_is_open_while_it_stops_and_released_even_if_stop_fails() -> None:
    body = HeldBody()
    body.release.set()
    body.fail_stop = True
    with pytest.raises(RuntimeError, match="stuck"):
        body.close()
    assert (body.stops, body.releases) == (1, 1)  # stop ran (the body was open), then _close
    assert body.closed
    body.close()
    assert body.releases == 1


def test_the_context_manager_returns_the_body_and_closes_it() -> None:
    body = HeldBody()
    body.release.set()
    with body as b:
        assert b is body
        assert not body.closed
    assert body.closed and (body.stops, body.releases) == (1, 1)

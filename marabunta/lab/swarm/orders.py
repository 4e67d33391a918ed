"""The lab's operator commands during a mock swarm: ``marabunta swarm --command T:light:X:Y``.

Each ``--command T:NAME[:ARG...]`` is sent once the swarm's clock is T seconds past the
run's origin, by the launcher, as ``marabunta fleet`` sends an order to real robots
(:mod:`marabunta.lab.fleet.orders`): an OPERATOR command signed with the lab key the
launcher wrote beside the swarm key (``lab.key``), tagged with the swarm key, sent 5
times from the lab's issuer id to the swarm's command group.  Its frames are stamped on
the swarm's accelerated clock, the clock the robots check staleness on, and their
repeats 0.2 s apart on that clock.  ARGs are
``X:Y`` for ``goto``, ``light`` and ``rendezvous``, none for ``stop``, ``KEY=NUMBER``
for any other order (``T:spread:r=0.5``).  Each robot hands it to its behaviour
(:mod:`marabunta.runtime.operator`) and logs an ``operator_command`` event; what was
sent, and when, is in the run's ``run.json`` (``orders``).

UDP swarms on one host only: the XBee emulator has no radio for the lab, and robots in
other network namespaces do not hear the launcher's loopback.
"""

from __future__ import annotations

import contextlib
import logging
import math
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

from marabunta.comms.codec import Command, CommandOp, check_operator
from marabunta.errors import CodecError, SwarmError, UsageError

log = logging.getLogger(__name__)

POSITIONAL: dict[str, tuple[str, ...]] = {
    "goto": ("x", "y"),
    "light": ("x", "y"),
    "rendezvous": ("x", "y"),
    "stop": (),
}
"""Orders whose arguments may be given by position, and their names."""
OPEN_AHEAD = 0.5
"""Real seconds before an order's time that its bus is opened."""


@dataclass(frozen=True)
class Order:
    """One order of a mock swarm: at ``t`` (clock s after the origin), ``name`` ``args``."""

    t: float
    name: str
    args: tuple[tuple[str, float], ...] = ()

    def to_json(self) -> dict[str, Any]:
        return {"t": self.t, "name": self.name, "args": dict(self.args)}


def parse_order(text: str) -> Order:
    """``"20:light:1.5:-2"`` -> ``Order(20.0, "light", (("x", 1.5), ("y", -2.0)))``;
    :class:`UsageError` naming ``--command`` otherwise."""
    parts = text.split(":")
    try:
        if len(parts) < 2:
            raise ValueError("expected T:NAME[:ARG...]")
        t, name, rest = float(parts[0]), parts[1], parts[2:]
        if not (math.isfinite(t) and t >= 0):
            raise ValueError(f"T must be a time >= 0 (s after the origin), got {parts[0]!r}")
        if rest and all("=" in r for r in rest):
            pairs = [r.partition("=") for r in rest]
            args = {k: float(v) for k, _, v in pairs}
        elif name in POSITIONAL:
            params = POSITIONAL[name]
            if len(rest) != len(params):
                want = ":".join(p.upper() for p in params) or "no argument"
                raise ValueError(f"{name} takes {want}")
            args = {p: float(v) for p, v in zip(params, rest, strict=True)}
        elif rest:
            raise ValueError(f"arguments of {name} must be KEY=NUMBER")
        else:
            args = {}
        name, items = check_operator(name, args)
    except (ValueError, CodecError) as err:
        raise UsageError(f"--command {text}: {err}") from None
    return Order(t, name, items)


class OrderSender(threading.Thread):
    """Sends a swarm's orders at their times (a thread of the launcher); :attr:`sent` says
    what went out and when (real and swarm wall time), :attr:`error` what failed."""

    def __init__(self, swarm: Any, orders: tuple[Order, ...]) -> None:
        super().__init__(name="swarm-orders", daemon=True)
        self.swarm = swarm
        self.orders = tuple(sorted(orders, key=lambda o: o.t))
        self.sent: list[dict[str, Any]] = []
        self.error: str | None = None
        self._stop_event = threading.Event()

    def run(self) -> None:
        from marabunta.comms import keys, labkey
        from marabunta.lab.fleet.command import INTERVAL, broadcast
        from marabunta.runtime.clock import Clock

        swarm, spec = self.swarm, self.swarm.spec
        clock = Clock(spec.speedup, origin=swarm.start_at)
        try:
            key = keys.load_key(swarm.out / "swarm.key")
            signer = labkey.load_lab_key(swarm.out / "lab.key")
            settings = {**spec.comms_settings, "groups": spec.group_mode}
            for n, order in enumerate(self.orders, 1):
                due = swarm.start_at + order.t / spec.speedup  # real wall time
                # the bus is opened ahead (its set-up is many ms of swarm clock), then the
                # frames go out at T
                if self._stop_event.wait(max(0.0, due - OPEN_AHEAD - time.time())):
                    return
                cmd = Command(CommandOp.OPERATOR, name=order.name, args=order.args, cmd_id=n)

                first = [math.nan]  # swarm clock s after the origin of the first frame

                def at_due(
                    cmd: Command = cmd, due: float = due, first: list[float] = first
                ) -> list[Command]:
                    self._stop_event.wait(max(0.0, due - time.time()))
                    first[0] = clock.wall() - swarm.start_at
                    return [] if self._stop_event.is_set() else [cmd]

                # the repeats as far apart on the swarm's clock as on a real robot's
                sent = broadcast(at_due, key=key, signer=signer, backend=spec.backend,
                                 settings=settings, interval=INTERVAL / spec.speedup,
                                 wall_ns=lambda: int(clock.wall() * 1e9))  # fmt: skip
                if not sent:
                    return
                self.sent.append({**order.to_json(), "cmd_id": n, "t_sent": first[0],
                                  "t_last": clock.wall() - swarm.start_at})  # fmt: skip
        except Exception as err:  # reported by run_swarm after the run, as a SwarmError
            log.exception("swarm orders failed")
            self.error = f"{type(err).__name__}: {err}"

    def stop(self) -> None:
        self._stop_event.set()


@contextlib.contextmanager
def send_orders(swarm: Any) -> Iterator[OrderSender]:
    """Send ``swarm.spec.orders`` at their times while the body runs (the swarm started);
    then ``swarm.orders_sent`` says what went out, and a :class:`SwarmError` if some did not
    (the run ended first, or a send failed)."""
    orders = OrderSender(swarm, swarm.spec.orders)
    if orders.orders:
        orders.start()
    try:
        yield orders
    finally:
        orders.stop()
        if orders.orders:
            orders.join()
        swarm.orders_sent = orders.sent
    if orders.error is not None or len(orders.sent) < len(orders.orders):
        why = orders.error or "the run ended first"
        raise SwarmError(
            f"{len(orders.sent)} of the lab's {len(orders.orders)} operator commands sent: {why}"
        )


def check_orders(spec: Any) -> None:
    """:class:`UsageError` if ``spec``'s orders cannot be sent (module docstring)."""
    if not spec.orders:
        return
    if spec.backend != "udp":
        raise UsageError("--command: the mock swarm sends operator commands over --comms udp only")
    if len(spec.hosts) != 1 or spec.hosts[0].prefix or getattr(spec.hosts[0], "remote", False):
        raise UsageError("--command: the mock swarm sends operator commands to one host only")
    late = [o for o in spec.orders if o.t >= spec.duration]
    if late:
        raise UsageError(
            f"--command {late[0].t:g}:{late[0].name}: after the run's end ({spec.duration:g} s)"
        )


__all__ = ["POSITIONAL", "Order", "OrderSender", "check_orders", "parse_order", "send_orders"]

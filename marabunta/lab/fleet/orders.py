"""``fleet goto|light|rendezvous|halt|order``: operator commands for the running behaviour.

An order travels like START and STOP (:mod:`marabunta.lab.fleet.command`: signed with
the lab key, tagged with the swarm key, sent 5 times over the swarm's own comms) as an
OPERATOR command (:mod:`marabunta.comms.codec`), with a random ``cmd_id`` that its
repeats share.  Each robot's service hands it to the behaviour of the run in progress
(:mod:`marabunta.runtime.operator`) and lists it in its ``status.json`` with what came
of it; ssh then confirms on each robot, as ``fleet start`` does: a robot is ok when
its behaviour *took* the order.  Ignored (a behaviour that takes no orders), no run in
progress, or never heard (the counters of dropped commands say why) is a failed row,
and the exit status is 1.

``fleet halt`` sends the behaviours' ``stop`` order: the robots stand still and the
run goes on (logging, heading frames); ``fleet stop`` ends the run.
"""

from __future__ import annotations

import secrets
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from marabunta.comms.codec import ALL_ROBOTS, Command, CommandOp, check_operator
from marabunta.errors import CodecError, UsageError
from marabunta.lab.fleet.inventory import Robot
from marabunta.lab.fleet.ops import _fail, _summary, remote_status, why_not
from marabunta.lab.fleet.runner import Outcome

VERBS: dict[str, tuple[str, tuple[str, ...], str]] = {
    "goto": ("goto", ("x", "y"), "send the robots to the point X Y (m)"),
    "light": ("light", ("x", "y"), "show the robots a light at X Y (m)"),
    "rendezvous": ("rendezvous", ("x", "y"), "gather the robots at X Y (m)"),
    "halt": ("stop", (), "the behaviours' stop order: stand still, the run goes on"),
}
"""CLI verb -> (order name on the wire, its arguments, help)."""

CONFIRM_WAIT = 10.0
"""Seconds each robot's status is polled for the order (as ``fleet start``)."""


def parse_pairs(pairs: Sequence[str]) -> dict[str, float]:
    """``["x=1", "y=2"]`` -> ``{"x": 1.0, "y": 2.0}``; :class:`UsageError` otherwise."""
    out: dict[str, float] = {}
    for item in pairs:
        key, sep, value = item.partition("=")
        try:
            if not sep:
                raise ValueError
            out[key] = float(value)
        except ValueError:
            raise UsageError(f"argument {item!r}: expected KEY=NUMBER, e.g. x=1.5") from None
    return out


def make_orders(
    name: str, args: Mapping[str, float], targets: Sequence[int] | None
) -> list[Command]:
    """The OPERATOR commands of one order: to every robot, or one per robot of ``targets``;
    :class:`UsageError` (one line) if the wire cannot carry it."""
    try:
        name, items = check_operator(name, dict(args))
    except CodecError as err:
        raise UsageError(f"{name}: {err}") from None
    cmd_id = secrets.randbelow(0xFFFF_FFFF) + 1
    order = Command(CommandOp.OPERATOR, name=name, args=items, cmd_id=cmd_id)
    if not targets:
        return [order]
    return [Command(CommandOp.OPERATOR, name=name, args=items, cmd_id=cmd_id, target=rid)
            for rid in targets]  # fmt: skip


def handled(status: Mapping[str, Any], cmd_id: int) -> dict[str, Any] | None:
    """The robot's record of order ``cmd_id`` in its service status, if it heard it."""
    svc = status.get("service") or {}
    for entry in reversed((svc.get("operator") or {}).get("recent") or []):
        if entry.get("cmd_id") == cmd_id:
            return dict(entry)
    return None


def confirm_order(
    robot: Robot,
    say: Callable[[str], None],
    *,
    cmd_id: int,
    wait: float = CONFIRM_WAIT,
    poll: float = 0.5,
) -> Outcome:
    """Poll the robot's status until it lists order ``cmd_id``; ok if its behaviour took it."""
    end = time.monotonic() + wait
    while True:
        st, res = remote_status(robot)
        if st is None:
            return _fail(robot, res)
        entry = handled(st, cmd_id)
        if entry is not None or time.monotonic() >= end:
            break
        time.sleep(poll)
    data = {**_summary(st), "order": "-"}
    if entry is None:
        why = why_not(st, None, "order")
        return Outcome(robot.id, robot.label(), "failed", f"order not heard; {why}", data=data)
    outcome, who = entry.get("outcome"), entry.get("behaviour") or "-"
    data["order"] = str(outcome)
    if outcome == "taken":
        return Outcome(robot.id, robot.label(), "ok", f"taken by {who}", data=data)
    detail = {
        "ignored": f"ignored by {who} (its behaviour takes no such order)",
        "failed": f"{who} failed on it (see the robot's journal)",
        "no_run": "no run in progress",
    }.get(str(outcome), str(outcome))
    return Outcome(robot.id, robot.label(), "failed", detail, data=data)


__all__ = ["ALL_ROBOTS", "VERBS", "confirm_order", "handled", "make_orders", "parse_pairs"]

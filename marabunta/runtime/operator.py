"""Operator commands: the lab's orders to the behaviour of the run in progress.

An OPERATOR command (``goto x y``, ``light x y``, ``stop``, ``rendezvous x y``, or any
name a user's behaviour takes; wire layout in :mod:`marabunta.comms.codec`) is signed
with the lab key and checked like START and STOP: the same swarm tag, signature,
staleness window and replay record (:class:`~marabunta.comms.codec.CommandDecoder`).
What is left to do here is to hand an authentic one to the behaviour, once:

* the lab sends each command 5 times (radio loss); the repeats share the lab's
  ``cmd_id`` and the behaviour sees the first only (``repeats`` counted);
* it is handed over on the robot's loop: COMMAND frames are read by the receive path
  between ticks (:mod:`marabunta.runtime.receive`), on the loop's own thread, so
  ``Behaviour.on_command`` never races ``step``;
* every command is an ``operator_command`` event in the run's log (time, name,
  arguments, sender, the lab's id of it, ``taken``) and a journal line at info;
  ``taken`` is what ``on_command`` answered.  A behaviour that takes no commands
  answers False and the run goes on; one whose ``on_command`` raises is logged as an
  error (``failed``) and the run goes on too;
* without a run in progress (a service idle or waiting for T), a command is counted
  (``no_run``) and journalled, for nobody to obey.

:class:`OperatorDesk` does that and keeps what ``status.json`` shows of it (the
commands handled lately, for ``marabunta fleet goto`` to confirm).  A service holds
one for all its runs; ``marabunta run`` (and so each robot of the mock swarm) hears
the lab through :class:`RunListener` when its config names ``swarm.lab_public_key``:
operator commands only, since such a run is started and stopped by hand.
"""

from __future__ import annotations

import logging
from collections import OrderedDict, deque
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from marabunta.comms.codec import Command, CommandDecoder, CommandOp, CommandReplay
from marabunta.logs.records import event_record
from marabunta.runtime import journal
from marabunta.runtime.clock import Clock

if TYPE_CHECKING:
    from marabunta.config import RobotConfig
    from marabunta.runtime.robot import RobotRuntime

log = logging.getLogger(__name__)

REMEMBER = 256
"""Distinct commands remembered per desk, so that their repeats are not obeyed again."""
RECENT = 16
"""Commands ``status.json`` lists (the newest last)."""
OUTCOMES = ("taken", "ignored", "failed", "no_run", "other_robot", "repeats")


def describe(cmd: Command) -> str:
    """``goto x=1 y=2``: the command as the lab typed it."""
    return " ".join([cmd.name, *(f"{k}={v:g}" for k, v in cmd.args)])


def behaviour_name(behaviour: object) -> str:
    return str(getattr(behaviour, "name", None) or type(behaviour).__name__)


class OperatorDesk:
    """Hands each authentic OPERATOR command once to the run's behaviour; counts and logs."""

    def __init__(self, robot_id: int, clock: Clock) -> None:
        self.robot_id = robot_id
        self.clock = clock
        self.stats: dict[str, int] = dict.fromkeys(OUTCOMES, 0)
        self._seen: OrderedDict[tuple[int, int], str] = OrderedDict()
        self.recent: deque[dict[str, Any]] = deque(maxlen=RECENT)

    def deliver(self, cmd: Command, runtime: RobotRuntime | None) -> str:
        """Hand ``cmd`` to ``runtime``'s behaviour (None: no run in progress); return the
        outcome: ``taken``, ``ignored``, ``failed``, ``no_run``, ``other_robot`` or
        ``repeats`` (a repeat of a command handled before: nothing done)."""
        if not cmd.for_robot(self.robot_id):  # (one frame per robot shares one cmd_id)
            self.stats["other_robot"] += 1
            return "other_robot"
        ident = (cmd.sender, cmd.cmd_id)
        if ident in self._seen:
            self.stats["repeats"] += 1
            return "repeats"
        if runtime is None:
            outcome, who = "no_run", ""
        else:
            outcome, who = self._hand_over(cmd, runtime)
        self._seen[ident] = outcome
        while len(self._seen) > REMEMBER:
            self._seen.popitem(last=False)
        self.stats[outcome] += 1
        journal.operator_command(self.robot_id, describe(cmd), outcome, who)
        self.recent.append({"cmd_id": cmd.cmd_id, "name": cmd.name, "args": dict(cmd.args),
                            "sender": cmd.sender, "outcome": outcome, "behaviour": who or None,
                            "run_id": runtime.run_id if runtime is not None else None,
                            "t": self.clock.wall()})  # fmt: skip
        return outcome

    def _hand_over(self, cmd: Command, runtime: RobotRuntime) -> tuple[str, str]:
        behaviour = runtime.behaviour
        who = behaviour_name(behaviour)
        try:
            taken = behaviour.on_command(cmd.name, dict(cmd.args))
            outcome = "taken" if taken is True else "ignored"
        except Exception:  # a behaviour's bug must not end the run (nor the service)
            log.exception("robot %d: %s failed on %s", self.robot_id, who, describe(cmd))
            outcome = "failed"
        fields = {"name": cmd.name, "args": dict(cmd.args), "sender": cmd.sender,
                  "cmd_id": cmd.cmd_id, "t_issued": cmd.t_wall_ns * 1e-9,
                  "taken": outcome == "taken", "outcome": outcome, "behaviour": who}  # fmt: skip
        runtime.writer.write(
            event_record("operator_command", self.clock.monotonic(), self.clock.wall(), fields)
        )
        return outcome, who

    def status(self) -> dict[str, Any]:
        return {"stats": dict(self.stats), "recent": list(self.recent)}


class RunListener:
    """``marabunta run``'s ear for the lab: its OPERATOR commands, checked like a service's
    (swarm tag, lab signature, staleness, replay: a record in memory whose floor is this
    process's start), handed to the run's behaviour.  START and STOP are counted
    (``not_operator`` in the desk's stats, the footer's ``operator``) and left alone: such a
    run is started and stopped by hand."""

    def __init__(self, cfg: RobotConfig, key: bytes, clock: Clock) -> None:
        from marabunta.runtime.ledger import started_floor
        from marabunta.runtime.service import lab_public_key

        self.decoder = CommandDecoder(
            key, lab_public_key(cfg), wall=clock.wall, replay=CommandReplay(started_floor(clock))
        )
        self.desk = OperatorDesk(cfg.robot.id, clock)
        self.runtime: RobotRuntime | None = None
        self.desk.stats["not_operator"] = 0

    def attach(self, runtime: RobotRuntime) -> None:
        self.runtime = runtime
        runtime.extra_stats["commands"] = self.decoder.stats
        runtime.extra_stats["operator"] = self.desk.stats

    def on_frame(self, data: bytes, stamp: float | None = None) -> None:
        cmd = self.decoder.decode(data, now=stamp)
        if cmd is None:
            return
        if cmd.op != CommandOp.OPERATOR:
            self.desk.stats["not_operator"] += 1
            return
        self.desk.deliver(cmd, self.runtime)


def run_listener(
    cfg: RobotConfig, key: bytes, clock: Clock
) -> tuple[Callable[[bytes, float | None], None] | None, RunListener | None]:
    """The COMMAND handler of a ``marabunta run`` of ``cfg``: a :class:`RunListener` if the
    config names the lab's public key, else none (command frames are then dropped)."""
    if cfg.swarm.lab_public_key is None:
        return None, None
    listener = RunListener(cfg, key, clock)
    return listener.on_frame, listener


__all__ = ["OUTCOMES", "OperatorDesk", "RunListener", "describe", "run_listener"]

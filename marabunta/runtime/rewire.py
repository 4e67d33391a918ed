"""The robot loop's ``k: adaptive`` step: observe, estimate, decide, rewire the ring, log it.

The radio is a broadcast medium (an XBee mesh, one UDP multicast group): every robot in
range receives every frame, and the ring is a virtual topology chosen among them.  So an
adaptive follower hears every robot (:meth:`Rewiring.attach`: the receive filter by id
and, with per-sender multicast groups, the bus's groups cover the whole swarm), and:

* every accepted frame, ring neighbour's or not, feeds its own table of the robots heard,
  whose headings feed the frequency estimate each tick
  (:class:`~marabunta.behaviour.adaptive.RateEstimator`): the leader's track is in it
  whenever the leader is in range, whatever the ring;
* the consensus, the rx records and the run's validity still see only the ring: only a
  ring neighbour's frame enters the robot's neighbour table (``RobotRuntime._accept``),
  and the frames of the others are counted (``rx.not_a_neighbour``) and go no further.

The hysteresis (:class:`~marabunta.behaviour.adaptive.DegreeSwitch`) says when the degree
changes; the switch takes effect from the next tick: the consensus and the rx records
follow ``ring_neighbours(ids, robot, k_new)``, and one ``ring_switched`` event records the
time, the estimate and the old and new k.  What is heard does not change.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

from marabunta.behaviour.adaptive import Band, DegreeSwitch, RateEstimator
from marabunta.behaviour.network import ring_neighbours
from marabunta.comms.codec import StateMessage
from marabunta.comms.neighbours import NeighbourTable
from marabunta.geometry import Pose
from marabunta.logs.records import event_record

if TYPE_CHECKING:
    from marabunta.config import RobotConfig
    from marabunta.runtime.robot import RobotRuntime

log = logging.getLogger(__name__)

SWITCH_EVENT = "ring_switched"
"""The event record of a switch: ``f_hat`` (Hz), ``k_old``, ``k_new``, ``neighbours``."""


def body_max_rate(cfg: RobotConfig) -> float | None:
    """The fastest turn (rad/s) of this robot's body, taken as the swarm's: the eBot's
    heading PID limit ``max_turn_rate``, the sim body's wheels 2·v_max/L; None for a
    body that states neither."""
    opts = cfg.body_options
    rate = getattr(opts, "max_turn_rate", None)
    if rate is not None:
        return float(rate)
    v_max, base = getattr(opts, "max_wheel_speed", None), getattr(opts, "wheel_base", None)
    if v_max is not None and base:
        return 2.0 * float(v_max) / float(base)
    return None


class Rewiring:
    """One ``k: adaptive`` follower's estimator, hysteresis and ring switches."""

    def __init__(self, cfg: RobotConfig, plan: Mapping[str, Any]) -> None:
        self.ids = cfg.ids
        self.robot = cfg.robot.id
        bands = tuple(
            Band(float(lo), float("inf") if hi is None else float(hi), int(k))
            for lo, hi, k in plan["bands"]
        )
        rate = plan.get("max_rate")
        self.max_rate = float(rate) if rate is not None else body_max_rate(cfg)
        leader = plan.get("leader")
        self.estimator = RateEstimator(
            float(plan["window"]),
            cfg.control.period,
            cfg.ids,
            self.max_rate,
            None if leader is None else int(leader),
        )
        self.switch = DegreeSwitch(
            bands,
            int(plan["k0"]),
            float(plan["margin"]),
            float(plan["hold"]),
            float(plan["dwell"]),
        )
        #: every robot heard (not only the ring): what the estimator observes
        self.heard = NeighbourTable(ttl=cfg.network.ttl)
        self.others = frozenset(cfg.ids) - {cfg.robot.id}
        self.stats: dict[str, Any] = {"switches": 0, "jumps": 0, "max_rate": self.max_rate}
        self.f_hat: float | None = None

    @classmethod
    def for_config(cls, cfg: RobotConfig) -> Rewiring | None:
        """The rewiring of a ``k: adaptive`` follower; None for any other robot."""
        plan = cfg.k_adaptive
        if plan is None or plan.get("bands") is None:
            return None
        return cls(cfg, plan)

    @property
    def k(self) -> int:
        return self.switch.k

    @property
    def switches(self) -> int:
        return int(self.stats["switches"])

    def attach(self, rt: RobotRuntime) -> None:
        """Hear every robot: the receive filter and the bus's groups cover the swarm, and
        each accepted frame enters :attr:`heard` before the runtime's own handling (which
        lets only ring neighbours into the consensus)."""
        receiver = rt.receiver
        if receiver.accept_ids is not None:
            receiver.accept_ids = self.others
        rt.bus_filters = rt.bus.subscribe(self.others)
        inner, times, heard = receiver.accept, receiver.frame_times, self.heard

        def accept(msg: StateMessage) -> None:
            heard.update(msg, t_rx=times()[0])
            inner(msg)

        receiver.accept = accept
        rt.extra_stats["adaptive"] = self.stats

    def step(self, rt: RobotRuntime, now: float, fresh: Mapping[int, Pose]) -> None:
        """Observe every robot heard this tick; switch the ring if the hysteresis says so.

        ``fresh``: the ring neighbours the consensus used (their frames are in
        :attr:`heard` too; the estimator reads that)."""
        observed = {j: e.state.heading for j, e in self.heard.fresh(now).items()}
        self.estimator.observe(now, observed)
        self.stats["jumps"] = self.estimator.jumps
        self.f_hat = f_hat = self.estimator.rate(now)
        k_old = self.switch.k
        k_new = self.switch.update(now, f_hat)
        if k_new is None:
            return
        new = ring_neighbours(self.ids, self.robot, k_new)
        rt.behaviour.neighbours = new
        rt.graph = new
        self.stats["switches"] += 1
        fields = {"f_hat": f_hat, "k_old": k_old, "k_new": k_new, "neighbours": sorted(new)}
        rt.writer.write(event_record(SWITCH_EVENT, now, rt.clock.wall(), fields))
        log.info(
            "robot %d: ring k %d -> %d (f_hat %.4g Hz)", self.robot, k_old, k_new, f_hat or 0.0
        )


__all__ = ["SWITCH_EVENT", "Rewiring", "body_max_rate"]

"""The robot loop's ``k: adaptive`` step: estimate, decide, rewire the ring, log the switch.

Each tick the loop hands :meth:`Rewiring.step` the fresh neighbour states it gave the
behaviour.  Their headings feed the follower's frequency estimate
(:class:`~marabunta.behaviour.adaptive.RateEstimator`); the hysteresis
(:class:`~marabunta.behaviour.adaptive.DegreeSwitch`) says when the degree changes.  A
switch takes effect from the next tick, everywhere the configured network is used:

* the consensus listens to ``ring_neighbours(ids, robot, k_new)``;
* the receive path drops other senders' frames by id (``log.rx: neighbours``), and the
  rx records follow the new network;
* with per-sender multicast groups the bus leaves the old neighbours' groups and joins
  the new ones' (:meth:`~marabunta.comms.base.Bus.subscribe`), so the kernel delivers
  exactly the new neighbours' frames;
* one ``ring_switched`` event records the time, the estimate and the old and new k.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

from marabunta.behaviour.adaptive import Band, DegreeSwitch, RateEstimator
from marabunta.behaviour.network import ring_neighbours
from marabunta.geometry import Pose
from marabunta.logs.records import event_record

if TYPE_CHECKING:
    from marabunta.config import RobotConfig
    from marabunta.runtime.robot import RobotRuntime

log = logging.getLogger(__name__)

SWITCH_EVENT = "ring_switched"
"""The event record of a switch: ``f_hat`` (Hz), ``k_old``, ``k_new``, ``neighbours``."""


class Rewiring:
    """One ``k: adaptive`` follower's estimator, hysteresis and ring switches."""

    def __init__(self, cfg: RobotConfig, plan: Mapping[str, Any]) -> None:
        self.ids = cfg.ids
        self.robot = cfg.robot.id
        bands = tuple(
            Band(float(lo), float("inf") if hi is None else float(hi), int(k))
            for lo, hi, k in plan["bands"]
        )
        self.estimator = RateEstimator(float(plan["window"]), cfg.control.period, cfg.ids)
        self.switch = DegreeSwitch(
            bands,
            int(plan["k0"]),
            float(plan["margin"]),
            float(plan["hold"]),
            float(plan["dwell"]),
        )
        self.switches = 0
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

    def step(self, rt: RobotRuntime, now: float, fresh: Mapping[int, Pose]) -> None:
        """Observe this tick's fresh neighbours; switch the ring if the hysteresis says so."""
        nbrs = rt.behaviour.neighbours
        self.estimator.observe(now, {j: p.heading for j, p in fresh.items() if j in nbrs})
        self.f_hat = f_hat = self.estimator.rate(now)
        k_old = self.switch.k
        k_new = self.switch.update(now, f_hat)
        if k_new is None:
            return
        new = ring_neighbours(self.ids, self.robot, k_new)
        rt.behaviour.neighbours = new
        rt.graph = new
        receiver = rt.receiver
        if receiver.accept_ids is not None:
            receiver.accept_ids = new
            heard: frozenset[int] = new
        else:
            heard = frozenset(self.ids) - {self.robot}
        rt.bus_filters = rt.bus.subscribe(heard)
        self.switches += 1
        fields = {"f_hat": f_hat, "k_old": k_old, "k_new": k_new, "neighbours": sorted(new)}
        rt.writer.write(event_record(SWITCH_EVENT, now, rt.clock.wall(), fields))
        log.info(
            "robot %d: ring k %d -> %d (f_hat %.4g Hz)", self.robot, k_old, k_new, f_hat or 0.0
        )


__all__ = ["SWITCH_EVENT", "Rewiring"]

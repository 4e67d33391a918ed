"""A robot that starts after the run's origin joins the origin's deadline grid at its next
deadline, on a virtual clock (exact times, no sleeps)."""

from __future__ import annotations

import uuid

import pytest
from conftest import base_config

from marabunta import config
from marabunta.body import open_body
from marabunta.comms import keys, registry
from marabunta.logs.jsonl import read_records
from marabunta.runtime.clock import ManualClock
from marabunta.runtime.robot import RobotRuntime


@pytest.mark.parametrize("late", [0.2537, 0.0413, 1.0061])
def test_a_late_starter_joins_the_grid_at_its_next_deadline(write_config, late: float) -> None:
    period, origin, duration = 0.1, 10.0, 2.0
    clock = ManualClock(start=origin + late)
    cfg = config.load(write_config(base_config(1, control={"period": period})))
    bus = registry.open_bus("virtual", 1, {"channel": uuid.uuid4().hex})
    body = open_body("sim", 1, cfg.body_options, clock=clock.monotonic)
    rt = RobotRuntime(
        cfg, clock=clock, bus=bus, body=body, key=keys.load_key(cfg.key_path), run_id="late"
    )
    summary = rt.run(duration=duration, start=origin)
    ticks = [r for r in read_records(summary.log_path) if r["type"] == "tick"]
    times = [r["t_mono"] for r in ticks]
    # the robot's phase on the shared grid: where its ticks fall, modulo the period
    offset = (times[-1] - origin) % period
    grid = [origin + offset + j * period for j in range(round(duration / period) + 1)]
    grid = [t for t in grid if t >= origin + late - 1e-9 and t <= origin + duration + 1e-9]
    assert times == pytest.approx(grid, abs=2e-6)  # the log's 1 µs resolution
    assert times[0] - (origin + late) < period  # its next deadline, not one already past
    assert all(r["late"] == 0.0 for r in ticks)  # no deadline was missed on this clock
    assert summary.overruns == 0

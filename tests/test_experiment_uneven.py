"""H_i is a time average, (1/T)∫cos(θ_i − θ_L) dt (paper, experimental performance), not a
mean over ticks: a follower whose ticks stalled must not weigh the time around the stall
by its tick count."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from test_experiment import write_robot

from marabunta.lab.analysis.experiment import load_run, response

F = 0.05  # Hz


def test_a_30s_stall_in_the_ticks_weighs_by_time_not_by_ticks(tmp_path: Path) -> None:
    """cos(θ_1 − θ_L) = c(t) = 1 − 0.9 t/T, linear in t, so the trapezoid over any ticks is
    exact: (1/T)∫c dt = 1 − 0.45 = 0.55.  The follower logs no tick for 30 s (10 s to 40 s,
    a stalled process); a mean over its ticks would give 0.454."""
    T = 100.0
    t_lead = np.linspace(0.0, T, 1001)
    write_robot(tmp_path, 0, "leader", t_lead, 2 * math.pi * F * t_lead, F)
    t_f = np.concatenate([np.linspace(0.0, 10.0, 101), np.linspace(40.0, T, 601)])
    c = 1.0 - 0.9 * t_f / T
    write_robot(tmp_path, 1, "follower", t_f, 2 * math.pi * F * t_f - np.arccos(c), F)
    # a second follower with even ticks and a constant lag: its H_i is cos(lag)
    write_robot(tmp_path, 2, "follower", t_lead, 2 * math.pi * F * t_lead - 0.7, F)
    resp = response(load_run(tmp_path), t_start=0.0, t_end=T)
    assert resp.H_i[1] == pytest.approx(0.55, abs=1e-6)
    assert resp.H_i[2] == pytest.approx(math.cos(0.7), abs=1e-6)
    assert resp.H2 == pytest.approx(0.55**2 + math.cos(0.7) ** 2, abs=1e-5)
    assert resp.coverage[1] == pytest.approx(1.0)


def test_coverage_is_the_share_of_the_window_a_follower_logged(tmp_path: Path) -> None:
    """A follower that logged only the second half of the window (it started late) covers
    0.5 of it; its H_i is its time average over what it logged."""
    T = 100.0
    t_lead = np.linspace(0.0, T, 1001)
    write_robot(tmp_path, 0, "leader", t_lead, 2 * math.pi * F * t_lead, F)
    t_late = np.linspace(50.0, T, 501)
    write_robot(tmp_path, 1, "follower", t_late, 2 * math.pi * F * t_late - 0.4, F)
    write_robot(tmp_path, 2, "follower", t_lead, 2 * math.pi * F * t_lead - 0.4, F)
    resp = response(load_run(tmp_path), t_start=0.0, t_end=T)
    assert resp.coverage[1] == pytest.approx(0.5)
    assert resp.coverage[2] == pytest.approx(1.0)
    assert resp.H_i[1] == pytest.approx(math.cos(0.4), abs=1e-6)

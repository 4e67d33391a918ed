"""The ``structured`` localiser engine against two independent references.

- the filterpy engine (filterpy's EKF over numpy) on the same inputs, step by step. The
  drives are long, with random commands, late sends, heading fixes across ±π, the
  random-walk model (no wheel time constant) and a start-up bias;
- the textbook joint update in the Joseph form (numpy, tests/kalman_reference.py), for one
  update from a random prior. The engine does three scalar updates instead.

Also covered: the engine loads neither filterpy nor scipy.  (That P stays symmetric
positive definite over a long run is tested for both engines in tests/test_kalman.py.)
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import run_python
from kalman_reference import joseph_update, random_prior

from marabunta import schema
from marabunta.body.ebot.body import EbotOptions
from marabunta.geometry import Pose, wrap
from marabunta.localisation.kalman import DiffDriveEKF
from marabunta.localisation.localiser import KalmanOptions, Localiser
from marabunta.localisation.structured import StructuredEKF

L = 0.1
DT = 0.05
#: rounding apart over thousands of steps: measured 2.2e-14 in x and 1.2e-14 in P
#: (relative to P's largest entry) over 5,000; the bound leaves 100× for other drives
TOL = 1e-11


def drive_both(opts: KalmanOptions, steps: int, seed: int, *, fixes: int = 0, lags: bool = True):
    """Feed both engines the same random drive; yield (step, filterpy, structured)."""
    rng = np.random.default_rng(seed)
    start = Pose(0.4, -1.2, 3.1)
    ref, eng = DiffDriveEKF(opts, start), StructuredEKF(opts, start)
    for e in (ref, eng):
        e.set_gyro(0.012, 3e-4)
    cmd = (0.1, 0.05)
    for n in range(steps):
        if n % 6 == 0:
            cmd = tuple(float(c) for c in rng.uniform(-0.3, 0.3, 2))
        dt = DT + float(rng.normal(0.0, 0.004))
        # mostly sent just after the sample; one in five late, some beyond the interval
        lag = float(rng.uniform(0.0, 0.12) if rng.random() < 0.2 else rng.uniform(-0.02, 0.01))
        w = (cmd[0] - cmd[1]) / L
        z = (w + float(rng.normal(0, 0.05)), cmd[0] + float(rng.normal(0, 0.01)),
             cmd[1] + float(rng.normal(0, 0.01)))  # fmt: skip
        for e in (ref, eng):
            e.predict(dt, cmd, lag if lags else 0.0)
            e.update(*z)
        if fixes and n % fixes == fixes - 1:
            h = float(rng.uniform(-math.pi, math.pi))
            for e in (ref, eng):
                e.update_heading(h, 0.05)
        yield n, ref, eng


def assert_same(ref: DiffDriveEKF, eng: StructuredEKF) -> None:
    dx = np.array(eng.x) - ref.x
    dx[2] = math.remainder(dx[2], 2 * math.pi)
    assert np.max(np.abs(dx)) < TOL, dx
    P = np.array(eng.P)
    assert np.max(np.abs(P - ref.P)) < TOL * np.max(np.abs(ref.P)), P - ref.P


@pytest.mark.parametrize(
    ("options", "fixes", "lags"),
    [
        (KalmanOptions(wheel_base=L), 0, True),  # the eBot's defaults, late commands
        (KalmanOptions(wheel_base=L, wheel_time_constant=0.1, command_delay=0.0), 0, False),
        (KalmanOptions(wheel_base=0.12, wheel_time_constant=None), 0, True),  # random walk
        (KalmanOptions(wheel_base=L, r_gyro=1e-5, q_heading=1e-3), 37, True),  # fixes
    ],
    ids=["defaults", "no-delay", "random-walk", "heading-fixes"],
)
def test_agrees_with_the_filterpy_engine(options: KalmanOptions, fixes: int, lags: bool) -> None:
    crossings = 0
    last = None
    for n, ref, eng in drive_both(options, 3000, seed=7, fixes=fixes, lags=lags):
        if n % 50 == 0 or n == 2999:
            assert_same(ref, eng)
        th = eng.x[2]
        assert -math.pi <= th < math.pi
        crossings += last is not None and abs(th - last) > math.pi
        last = th
    assert crossings > 5  # the drives turn through ±π many times
    assert eng.stats == ref.stats
    a, b = ref.pose(), eng.pose()
    assert (b.x, b.y, b.heading) == pytest.approx((a.x, a.y, a.heading), abs=TOL)


def test_one_update_is_the_textbook_joseph_form() -> None:
    # the joint update of z = [ω − b, v_R, v_L] with H and R from the module docstring
    eng = StructuredEKF(KalmanOptions(wheel_base=L, r_gyro=4e-4, r_encoder=1e-4))
    eng.set_gyro(0.01)
    x0, P0 = random_prior(11)
    eng.set_state(x0.tolist(), P0.tolist())
    gyro, vr, vl = 0.45, 0.125, 0.081
    eng.update(gyro, vr, vl)
    x, P = joseph_update(x0, P0, np.array([gyro - 0.01, vr, vl]), L, np.diag([4e-4, 1e-4, 1e-4]))
    assert eng.x == pytest.approx(x, abs=1e-12)
    assert np.array(eng.P) == pytest.approx(P, abs=1e-15)


def test_heading_fix_across_pi_uses_the_wrapped_residual() -> None:
    eng = StructuredEKF(KalmanOptions(), Pose(0, 0, math.pi - 0.05), p0=(1e-4, 1e-4, 1e-2, 1, 1))
    eng.update_heading(-math.pi + 0.05, 1e-2)  # 0.1 rad counter-clockwise, across ±π
    # equal variances: the posterior lies half-way, at ±π, not near 0 (the unwrapped mean)
    assert abs(wrap(eng.x[2] - math.pi)) < 1e-9
    assert eng.P[2][2] == pytest.approx(0.5e-2)


def test_the_localiser_runs_the_engine_it_is_given() -> None:
    # the same stationary start-up and drive through both: the same poses
    start = Pose(1.0, 2.0, -3.0)
    locs = [Localiser(KalmanOptions(engine=e), start) for e in ("filterpy", "structured")]
    assert isinstance(locs[0].ekf, DiffDriveEKF) and isinstance(locs[1].ekf, StructuredEKF)
    rng = np.random.default_rng(4)
    poses = [[], []]
    for n in range(400):
        moving = n >= 20
        cmd = (0.1, 0.04) if moving else (0.0, 0.0)
        z = (0.02 + (0.6 if moving else 0.0) + rng.normal(0, 0.01),
             (0.1 if moving else 0.0) + rng.normal(0, 1e-3),
             (0.04 if moving else 0.0) + rng.normal(0, 1e-3))  # fmt: skip
        if not moving:
            z = (z[0], 0.0, 0.0)  # standing still: the encoders read 0
        for loc, out in zip(locs, poses, strict=True):
            out.append(loc.step(DT, *z, command=cmd, lag=0.005))
    assert all(loc.calibrated for loc in locs)
    assert locs[1].ekf.bias == pytest.approx(locs[0].ekf.bias) == pytest.approx(0.02, abs=0.01)
    for a, b in zip(*poses, strict=True):
        assert (b.x, b.y, b.heading) == pytest.approx((a.x, a.y, a.heading), abs=TOL)
    assert abs(wrap(poses[1][-1].heading + 3.0)) > 1.0  # it did turn


def test_bad_inputs_and_options() -> None:
    eng = StructuredEKF()
    for dt in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(ValueError, match=r"dt must be a positive number of seconds"):
            eng.predict(dt, (0.1, 0.1))
    with pytest.raises(ValueError, match=r"lag must be a finite number"):
        eng.predict(DT, (0.1, 0.1), math.nan)
    with pytest.raises(ValueError, match=r"non-finite measurement"):
        eng.update(math.nan, 0.0, 0.0)
    with pytest.raises(ValueError, match=r"bad heading fix"):
        eng.update_heading(0.0, 0.0)
    with pytest.raises(ValueError, match=r"x must have 5 entries and P 5×5"):
        eng.set_state([0.0] * 4, [[0.0] * 5] * 5)
    assert eng.stats == {"predicts": 0, "updates": 0, "heading_fixes": 0}  # nothing applied
    with pytest.raises(schema.Invalid, match=r"localiser\.engine: must be one of"):
        schema.build(EbotOptions, {"localiser": {"engine": "numba"}})
    opts = schema.build(EbotOptions, {"localiser": {"engine": "structured"}})
    assert opts.localiser.engine == "structured"


def test_the_structured_engine_loads_neither_filterpy_nor_scipy() -> None:
    code = (
        "import sys\n"
        "from marabunta.body import get_body\n"
        "get_body('ebot')\n"
        "from marabunta.localisation.localiser import KalmanOptions, Localiser\n"
        "loc = Localiser(KalmanOptions(engine='structured'))\n"
        "for _ in range(30):\n"
        "    loc.step(0.05, 0.01, 0.0, 0.0, command=(0.0, 0.0))\n"
        "bad = [m for m in ('filterpy', 'scipy') if m in sys.modules]\n"
        "assert not bad, bad\n"
        "Localiser(KalmanOptions())  # the default engine: the structured one\n"
        "assert 'filterpy' not in sys.modules\n"
        "Localiser(KalmanOptions(engine='filterpy'))\n"
        "assert 'filterpy' in sys.modules and 'scipy' in sys.modules\n"
    )
    proc = run_python(code)
    assert proc.returncode == 0, proc.stderr

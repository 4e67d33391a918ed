"""The EKF localiser against independent references.

- F against central finite differences of the state transition;
- noiseless constant wheel speeds against the closed-form circle;
- NEES on data simulated from the filter's own model with known noise (χ² bounds);
- fusion against the numpy-only single-sensor integrators on the same noisy data;
- spinning through ±π for many turns, and P symmetric positive definite over long runs;
- the start-up gyro bias against the bias the data were made with.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from kalman_reference import joseph_update, random_prior
from scipy.stats import chi2

from marabunta import schema
from marabunta.geometry import Pose, wrap
from marabunta.localisation.kalman import DiffDriveEKF, GyroBias, KalmanOptions
from marabunta.localisation.localiser import Localiser, make_engine

L = 0.1
DT = 0.05


def wrapped_error(est: np.ndarray, true: np.ndarray) -> np.ndarray:
    d = est - true
    d[..., 2] = (d[..., 2] + np.pi) % (2 * np.pi) - np.pi
    return d


def test_jacobian_matches_finite_differences() -> None:
    opts = KalmanOptions(wheel_base=L, wheel_time_constant=0.2)
    x0 = np.array([0.3, -0.2, 2.9, 0.12, -0.04])
    cmd = (0.05, 0.1)

    def f(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ekf = DiffDriveEKF(opts)
        ekf.kf.x = x.copy()
        ekf.predict(DT, cmd)
        return ekf.x.copy(), ekf.kf.F.copy()

    _, F = f(x0)
    eps = 1e-6
    for j in range(5):
        dx = np.zeros(5)
        dx[j] = eps
        hi, _ = f(x0 + dx)
        lo, _ = f(x0 - dx)
        col = wrapped_error(hi[None, :], lo[None, :])[0] / (2 * eps)
        assert col == pytest.approx(F[:, j], abs=1e-7), f"column {j}"


def test_noiseless_circle_matches_closed_form() -> None:
    # constant wheel speeds: a circle of radius R = v/ω; x(t) = (v/ω)·sin(ωt), y = (v/ω)(1−cos ωt)
    vr, vl = 0.12, 0.08
    v, w = 0.5 * (vr + vl), (vr - vl) / L
    ekf = DiffDriveEKF(KalmanOptions(wheel_base=L, wheel_time_constant=None), p0=(1e-9,) * 5)
    ekf.kf.x[3:] = (vr, vl)
    n = int(60 / DT)
    worst = 0.0
    for k in range(1, n + 1):
        ekf.predict(DT)
        ekf.update(w, vr, vl)
        t = k * DT
        ref = np.array([v / w * math.sin(w * t), v / w * (1 - math.cos(w * t)), wrap(w * t)])
        err = wrapped_error(ekf.x[:3][None, :], ref[None, :])[0]
        assert abs(err[2]) < 1e-9
        worst = max(worst, math.hypot(err[0], err[1]))
    # midpoint rule: each step's chord is short of the arc by v·dt·(ω·dt)²/24, so after 6 m
    # the along-track error is about 6 m · (0.4·0.05)²/24 = 0.1 mm
    assert worst < 2e-4


def simulate_model(
    rng: np.random.Generator, opts: KalmanOptions, n: int, r_gyro: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Truth and measurements drawn from the filter's own model: x_{k+1} = f(x_k) + w_k."""
    q = np.array([opts.q_xy, opts.q_xy, opts.q_heading, opts.q_wheel, opts.q_wheel]) * DT
    x = np.array([0.0, 0.0, 3.0, 0.1, 0.05])
    truth, z = np.zeros((n, 5)), np.zeros((n, 3))
    for k in range(n):
        v, w = 0.5 * (x[3] + x[4]), (x[3] - x[4]) / L
        phi = x[2] + 0.5 * w * DT
        x = x + np.array([v * DT * math.cos(phi), v * DT * math.sin(phi), w * DT, 0, 0])
        x = x + rng.normal(0.0, np.sqrt(q))
        x[2] = wrap(x[2])
        truth[k] = x
        z[k] = [
            (x[3] - x[4]) / L + rng.normal(0, math.sqrt(r_gyro)),
            x[3] + rng.normal(0, math.sqrt(opts.r_encoder)),
            x[4] + rng.normal(0, math.sqrt(opts.r_encoder)),
        ]
    return truth, z, np.array([0.0, 0.0, 3.0, 0.1, 0.05])


def test_nees_is_consistent_with_known_noise() -> None:
    # NEES ε_k = e_kᵀ P_k⁻¹ e_k is χ²(5) for a consistent filter.  Averaged over M
    # independent runs, M·ε̄_k ~ χ²(5M) at each step k: the share of steps whose ε̄_k falls
    # outside the two-sided 99% interval must stay small (steps are correlated in time,
    # so the share is noisy; 5% leaves room).  The runs' time-averaged NEES are
    # independent: their mean must be 5 within 3 standard errors.
    opts = KalmanOptions(wheel_base=L, wheel_time_constant=None, r_gyro=4e-4, r_encoder=1e-4)
    runs, n = 200, 100
    p0 = (1e-4, 1e-4, 1e-4, 1e-4, 1e-4)
    nees = np.zeros((runs, n))
    for m in range(runs):
        rng = np.random.default_rng(100 + m)
        truth, z, x0 = simulate_model(rng, opts, n, 4e-4)
        ekf = DiffDriveEKF(opts, p0=p0)
        ekf.kf.x = x0 + rng.normal(0.0, np.sqrt(p0))  # initial estimate drawn from P0
        ekf.kf.x[2] = wrap(ekf.kf.x[2])
        for k in range(n):
            ekf.predict(DT)
            ekf.update(*z[k])
            e = wrapped_error(ekf.x[None, :], truth[k][None, :])[0]
            nees[m, k] = e @ np.linalg.solve(ekf.P, e)
    mean_k = nees.mean(axis=0)
    lo, hi = chi2.ppf([0.005, 0.995], 5 * runs) / runs
    outside = np.mean((mean_k < lo) | (mean_k > hi))
    assert outside < 0.05, f"{outside:.1%} of steps outside the 99% NEES interval"
    per_run = nees.mean(axis=1)
    se = per_run.std(ddof=1) / math.sqrt(runs)
    assert abs(per_run.mean() - 5.0) < 3 * se, (per_run.mean(), se)


def drive(rng: np.random.Generator, seconds: float, bias: float, sigma_g: float, sigma_e: float):
    """A robot weaving: sinusoidal wheel speeds, each held over one sample interval (as
    the filter's random-walk model assumes), integrated at 1 ms.  Sample k (the speeds
    held from t_k on) comes with the pose at t_k."""
    h, sub = 0.001, round(DT / 0.001)
    n = int(seconds / DT)
    x = np.zeros(3)
    truth, z = np.zeros((n, 3)), np.zeros((n, 3))
    for k in range(n):
        t = k * DT
        vr = 0.1 + 0.06 * math.sin(0.7 * t)
        vl = 0.1 - 0.06 * math.sin(0.7 * t + 0.5)
        v, w = 0.5 * (vr + vl), (vr - vl) / L
        truth[k] = [x[0], x[1], wrap(x[2])]
        z[k] = [
            w + bias + rng.normal(0, sigma_g),
            vr + rng.normal(0, sigma_e),
            vl + rng.normal(0, sigma_e),
        ]
        for _ in range(sub):
            x += h * np.array(
                [v * math.cos(x[2] + 0.5 * w * h), v * math.sin(x[2] + 0.5 * w * h), w]
            )
    return truth, z


def localise(ekf: DiffDriveEKF, z: np.ndarray) -> np.ndarray:
    """Pose estimates at the sample times: update with sample k, then predict to k+1."""
    est = np.zeros((len(z), 3))
    for k in range(len(z)):
        if k:
            ekf.predict(DT)
        ekf.update(*z[k])
        est[k] = ekf.x[:3]
    return est


def test_fusion_beats_each_sensor_alone() -> None:
    # numpy-only references on the same noisy data: heading from the gyro alone and from
    # the encoders alone (θ_k = Σ_{j<k} ω_j·dt).  Equal rate noise from both (σ_ω = 0.02
    # rad/s), so ideal fusion cuts the heading error by 1/√2; over 10 seeds the EKF's
    # RMSE must beat each single sensor's on average by 15%.
    sigma_g = 0.02
    sigma_e = sigma_g * L / math.sqrt(2)  # encoder ω = (v_R − v_L)/L has the gyro's noise
    opts = KalmanOptions(
        wheel_base=L, wheel_time_constant=None, r_gyro=sigma_g**2, r_encoder=sigma_e**2
    )

    def rmse(theta: np.ndarray, truth: np.ndarray) -> float:
        return float(np.sqrt(np.mean(((theta - truth + np.pi) % (2 * np.pi) - np.pi) ** 2)))

    r = np.zeros((10, 3))
    worst_pos = 0.0
    for seed in range(10):
        rng = np.random.default_rng(seed)
        truth, z = drive(rng, 60.0, bias=0.0, sigma_g=sigma_g, sigma_e=sigma_e)
        th_gyro = np.concatenate([[0.0], np.cumsum(z[:-1, 0] * DT)])
        th_enc = np.concatenate([[0.0], np.cumsum((z[:-1, 1] - z[:-1, 2]) / L * DT)])
        est = localise(DiffDriveEKF(opts, p0=(1e-12, 1e-12, 1e-12, 1.0, 1.0)), z)
        r[seed] = [
            rmse(est[:, 2], truth[:, 2]),
            rmse(th_gyro, truth[:, 2]),
            rmse(th_enc, truth[:, 2]),
        ]
        worst_pos = max(worst_pos, float(np.hypot(*(est[:, :2] - truth[:, :2]).T).max()))
    ekf, gyro, enc = r.mean(axis=0)
    assert ekf < 0.85 * min(gyro, enc), (ekf, gyro, enc)
    assert worst_pos < 0.1  # m over a 6 m drive


def test_spinning_through_pi_many_times() -> None:
    # 20 turns on the spot: the wrapped heading error stays small, the estimate never jumps
    rng = np.random.default_rng(3)
    w = 2.0  # rad/s
    opts = KalmanOptions(wheel_base=L, wheel_time_constant=None, r_gyro=1e-4, r_encoder=1e-4)
    ekf = DiffDriveEKF(opts, Pose(0.0, 0.0, 3.1))
    ekf.kf.x[3:] = (w * L / 2, -w * L / 2)  # already spinning at t = 0
    n = int(20 * 2 * math.pi / w / DT)
    crossings = 0
    prev = ekf.x[2]
    for k in range(1, n + 1):
        vr, vl = w * L / 2, -w * L / 2
        ekf.predict(DT)
        ekf.update(w + rng.normal(0, 0.01), vr + rng.normal(0, 0.01), vl + rng.normal(0, 0.01))
        th = ekf.x[2]
        assert -math.pi <= th < math.pi
        step = wrap(th - prev)
        assert abs(step - w * DT) < 0.01  # never a jump
        crossings += abs(th - prev) > math.pi
        prev = th
        assert abs(wrap(th - wrap(3.1 + w * k * DT))) < 0.05
    assert crossings >= 19
    assert np.all(np.isfinite(ekf.P))


def test_update_is_the_textbook_joseph_form() -> None:
    # the measurement model written out from the module's definition (z = [ω − b, v_R,
    # v_L], h(x) = H x) and the textbook update in the Joseph form, on a random prior
    opts = KalmanOptions(wheel_base=L, r_gyro=4e-4, r_encoder=1e-4)
    ekf = DiffDriveEKF(opts)
    ekf.set_gyro(0.01)
    x0, P0 = random_prior(11)
    ekf.kf.x, ekf.kf.P = x0.copy(), P0.copy()
    gyro, vr, vl = 0.45, 0.125, 0.081
    ekf.update(gyro, vr, vl)
    x, P = joseph_update(x0, P0, np.array([gyro - 0.01, vr, vl]), L, np.diag([4e-4, 1e-4, 1e-4]))
    assert ekf.x == pytest.approx(x, abs=1e-12)
    assert ekf.P == pytest.approx(P, abs=1e-15)


def test_heading_fix_across_pi_uses_the_wrapped_residual() -> None:
    ekf = DiffDriveEKF(KalmanOptions(), Pose(0, 0, math.pi - 0.05), p0=(1e-4, 1e-4, 1e-2, 1, 1))
    ekf.update_heading(-math.pi + 0.05, 1e-2)  # 0.1 rad counter-clockwise, across ±π
    # equal variances: the posterior lies half-way, at ±π, not near 0 (the unwrapped mean)
    assert abs(wrap(ekf.x[2] - math.pi)) < 1e-9
    assert ekf.P[2, 2] == pytest.approx(0.5e-2)


@pytest.mark.parametrize("engine", ["filterpy", "structured"])
def test_covariance_stays_spd_over_a_long_run(engine: str) -> None:
    rng = np.random.default_rng(11)
    opts = KalmanOptions(
        wheel_base=L,
        wheel_time_constant=0.1,
        r_gyro=1e-4,
        engine=engine,  # type: ignore[arg-type]
    )
    ekf = make_engine(opts)
    for k in range(20_000):  # 1000 s at 20 Hz with random commands and a fix every 30 s
        cmd = (float(rng.uniform(-0.3, 0.3)), float(rng.uniform(-0.3, 0.3)))
        ekf.predict(DT, cmd)
        ekf.update(
            (cmd[0] - cmd[1]) / L + rng.normal(0, 0.01),
            cmd[0] + rng.normal(0, 0.01),
            cmd[1] + rng.normal(0, 0.01),
        )
        if k % 600 == 599:
            ekf.update_heading(rng.uniform(-math.pi, math.pi), 0.1)
        if k % 500 == 0:
            P = np.array(ekf.P)
            assert np.array_equal(P, P.T)
            assert np.linalg.eigvalsh(P).min() > 0
            np.linalg.cholesky(P)
    assert ekf.stats == {"predicts": 20_000, "updates": 20_000, "heading_fixes": 33}


def test_start_up_gyro_bias() -> None:
    rng = np.random.default_rng(5)
    bias, sigma = 0.03, 0.01
    est = GyroBias(samples=40)
    assert not est.add(0.5, 0.1, 0.1)  # a moving sample is rejected
    assert est.rejected == 1
    for _ in range(40):
        est.add(bias + rng.normal(0, sigma), 0.0, 0.0)
    assert est.done
    assert abs(est.bias - bias) < 4 * sigma / math.sqrt(40)
    assert est.variance == pytest.approx(sigma**2, rel=0.5)


@pytest.mark.parametrize("engine", ["structured", "filterpy"])
def test_localiser_removes_the_bias_before_driving(engine: str) -> None:
    # 1 s standing (20 samples), then the weaving drive; without the bias correction the
    # heading drifts by bias·t = 0.9 rad over 30 s
    rng = np.random.default_rng(9)
    bias = 0.03
    opts = KalmanOptions(wheel_base=L, wheel_time_constant=None, bias_samples=20, engine=engine)
    loc = Localiser(opts)
    for _ in range(20):
        held = loc.step(DT, bias + rng.normal(0, 0.005), 0.0, 0.0)
        assert held == Pose(0.0, 0.0, 0.0)
    assert loc.calibrated
    assert loc.ekf.r_gyro == pytest.approx(0.005**2, rel=0.6)
    truth, z = drive(rng, 30.0, bias=bias, sigma_g=0.005, sigma_e=0.004)
    errs = []
    for k in range(len(z)):
        p = loc.step(DT, *z[k])
        errs.append(wrap(p.heading - truth[k, 2]))
    assert max(abs(e) for e in errs) < 0.1  # an uncorrected gyro would be 0.9 rad off


@pytest.mark.parametrize(
    ("settings", "match"),
    [
        ({"wheel_base": 0}, "wheel_base: must be a positive number"),
        ({"q_wheel": -1}, "q_wheel: must be a positive number"),
        ({"wheel_time_constant": 0}, "wheel_time_constant"),
        ({"bias_samples": 0}, "bias_samples: must be at least 1"),
    ],
)
def test_bad_options(settings: dict, match: str) -> None:
    with pytest.raises(schema.Invalid, match=match):
        schema.build(KalmanOptions, settings)


def test_bad_inputs() -> None:
    ekf = DiffDriveEKF()
    with pytest.raises(ValueError, match="dt must be"):
        ekf.predict(0.0)
    with pytest.raises(ValueError, match="non-finite"):
        ekf.update(math.nan, 0.0, 0.0)


def test_prediction_with_the_command_delay_matches_the_emulator_physics() -> None:
    # The emulated eBot's exact physics (lab side, an independent integrator): wheel
    # commands sent at each sample reach the motors 0.03 s later; first-order wheels
    # (τ_w = 0.05 s).  Predicting one sample ahead from the true state with the delay
    # modelled lands on the true next state; without it, the prior heading is off.
    from marabunta.emulators.ebot import DiffDrive, FirmwareOptions

    fw = FirmwareOptions(x=0.0, y=0.0, heading=0.0)
    rng = np.random.default_rng(2)

    def run(delay: float) -> float:
        phys = DiffDrive(fw)
        ekf = DiffDriveEKF(KalmanOptions(wheel_time_constant=fw.wheel_tau, command_delay=delay))
        worst, t = 0.0, 0.0
        for _ in range(200):
            u_l, u_r = rng.uniform(-1, 1, 2).round(2)
            s = phys.s
            ekf.kf.x = np.array([s.x, s.y, s.heading, s.v_r, s.v_l])  # start from the truth
            phys.integrate(t + fw.latency)
            s.u_l, s.u_r = u_l, u_r
            phys.integrate(t + DT)
            t += DT
            ekf.predict(DT, (u_r * fw.top_speed, u_l * fw.top_speed))
            worst = max(worst, abs(wrap(ekf.x[2] - s.heading)))
        return worst

    assert run(fw.latency) < 1e-9  # exact: the same first-order wheels, piece by piece
    assert run(0.0) > 0.01  # rad: the delay matters at 20 Hz


def test_a_command_sent_late_is_predicted_from_its_send_time() -> None:
    # A busy process answers a sample late: the command is sent ``lag`` s into the
    # interval, sometimes after its end (its effect then falls in the next interval).
    # The emulator's physics applies each command at its send time + 0.03 s, in send
    # order.  Given each command's lag, the prediction from the true state is exact;
    # assuming every command went out at the interval's start, it is not.
    from marabunta.emulators.ebot import DiffDrive, FirmwareOptions

    fw = FirmwareOptions(x=0.0, y=0.0, heading=0.0)

    def run(tell_lag: bool) -> tuple[float, int]:
        rng = np.random.default_rng(5)
        phys = DiffDrive(fw)
        ekf = DiffDriveEKF(
            KalmanOptions(wheel_time_constant=fw.wheel_tau, command_delay=fw.latency)
        )
        due: list[tuple[float, float, float]] = []  # (t_apply, u_l, u_r) in send order
        worst, t, sent, late = 0.0, 0.0, -1.0, 0
        for _ in range(300):
            lag = rng.uniform(0.0, 0.12) if rng.random() < 0.2 else rng.uniform(0.0, 0.01)
            sent = max(t + lag, sent + 1e-3)  # one link: commands go out in order
            late += sent - t > DT
            u_l, u_r = rng.uniform(-1, 1, 2).round(2)
            due.append((sent + fw.latency, u_l, u_r))
            s = phys.s
            ekf.kf.x = np.array([s.x, s.y, s.heading, s.v_r, s.v_l])  # from the truth
            while due and due[0][0] <= t + DT:
                at, ul, ur = due.pop(0)
                phys.integrate(at)
                s.u_l, s.u_r = ul, ur
            phys.integrate(t + DT)
            ekf.predict(DT, (u_r * fw.top_speed, u_l * fw.top_speed), sent - t if tell_lag else 0)
            worst = max(worst, abs(wrap(ekf.x[2] - s.heading)))
            t += DT
        return worst, late

    worst, late = run(tell_lag=True)
    assert late > 20  # the case under test: many commands sent after their interval
    assert worst < 1e-9  # exact, the late ones included
    assert run(tell_lag=False)[0] > 0.01  # rad: the send time matters

"""Estimators against their equations: KF (3.13)-(3.21), CF (3.5.3), IMU attitude (3.10)."""

import math

import numpy as np
import pytest

from onboard.estimation.complementary import ComplementaryFilter, complementary_ss
from onboard.estimation.imu_attitude import euler_rates, heading_from_mag, tilt_from_accel
from onboard.estimation.kalman import AttitudeKF, AttitudeKFParams
from onboard.estimation.position import body_gravity, steady_state_gain
from protocol.frames import rotation_matrix


def test_printed_discrete_model_of_3_8_2():
    A, B, C = AttitudeKFParams().matrices()
    assert np.allclose(A, [[1, 0.005, 0], [0, 1, 8], [0, 0, 0.925]])
    assert np.allclose(B.ravel(), [0, 0, 0.075])


def test_scalar_kalman_equals_filterpy():
    rnd = np.random.default_rng(3)
    a, b = AttitudeKF(backend="scalar"), AttitudeKF(backend="filterpy")
    for k in range(2000):
        u = 0.01 * math.sin(k / 50)
        ya, yr = 0.1 * math.sin(k / 40) + rnd.normal(0, 0.014), rnd.normal(0, 0.02)
        xa, xb = a.step(u, ya, yr), b.step(u, ya, yr)
        assert np.allclose(xa, xb, rtol=1e-9, atol=1e-12)
    assert np.allclose(a.P, b.P, rtol=1e-7, atol=1e-12)


def test_kalman_error_variance_matches_its_steady_state_theory():
    """A static vehicle, the noise of 5.8.3 and 3.8.2: the empirical angle-error variance
    equals the Lyapunov solution of the steady-state error dynamics e+ = (I-MC)A e - M v."""
    rnd = np.random.default_rng(4)
    kf = AttitudeKF()
    A, _, C = AttitudeKFParams().matrices()
    for _ in range(3000):      # converge P and M
        kf.step(0.0, 0.0, 0.0)
    P_pred = A @ kf.P @ A.T + 1e-3 * np.eye(3)
    M = P_pred @ C.T @ np.linalg.inv(C @ P_pred @ C.T + 2e-4 * np.eye(2))
    F = (np.eye(3) - M @ C) @ A
    Rv = np.diag([2e-4, 3e-4])
    from scipy.linalg import solve_discrete_lyapunov
    theory = solve_discrete_lyapunov(F, M @ Rv @ M.T)[0, 0]
    kf.reset()
    errs = []
    for k in range(40000):
        x = kf.step(0.0, rnd.normal(0, math.sqrt(2e-4)), rnd.normal(0, math.sqrt(3e-4)))
        if k > 500:
            errs.append(x[0])
    var = np.var(errs)
    assert abs(var - theory) < 0.1 * theory
    assert var < 2e-4  # and it does filter: below the raw accelerometer-angle variance R_K


def test_bilinear_matches_scipy():
    from scipy.signal import cont2discrete
    from onboard.estimation.complementary import bilinear
    A = np.array([[-0.2, 1.0], [-0.01, 0.0]])
    B = np.array([[0.2, 1.0], [0.01, 0.0]])
    C, D = np.array([[1.0, 0.0]]), np.zeros((1, 2))
    ref = cont2discrete((A, B, C, D), 0.005, method="bilinear")[:4]
    for x, y in zip(bilinear(A, B, C, D, 0.005), ref):
        assert np.allclose(x, y, rtol=1e-13, atol=1e-15)


def test_complementary_filters_are_complementary():
    # G_a(s) + s G_g(s) = 1 (section 3.8.2), checked on the discrete filter's frequency response
    Ad, Bd, Cd, Dd = complementary_ss(0.005)
    z = np.exp(1j * np.logspace(-3, 2, 50) * 0.005)
    for zi in z:
        H = Cd @ np.linalg.inv(zi * np.eye(2) - Ad) @ Bd + Dd
        s = 2 / 0.005 * (zi - 1) / (zi + 1)     # bilinear map
        assert abs(H[0, 0] + s * H[0, 1] - 1) < 1e-9


def test_complementary_tracks_true_angle_with_biased_gyro():
    cf = ComplementaryFilter()
    ts = 0.005
    for k in range(int(120 / ts)):
        t = k * ts
        ang = 0.2 * math.sin(0.5 * t)
        rate = 0.1 * math.cos(0.5 * t) + 0.000721   # measured gyro bias of 5.8.3
        est = cf.step(ang, rate)
    assert abs(est - ang) < 0.01


def test_tilt_and_heading_from_ideal_sensors():
    g = 9.81
    B = np.array([0.0, 0.18, -0.52])
    for phi, theta, psi in [(0.1, -0.2, 0.3), (-0.4, 0.3, -2.0), (0.0, 0.0, 1.2)]:
        R = np.array(rotation_matrix(phi, theta, psi))
        f = R.T @ np.array([0, 0, g])         # (3.9)
        assert np.allclose(tilt_from_accel(*f), (phi, theta))
        m = R.T @ B
        assert math.isclose(heading_from_mag(*m, phi, theta), psi, abs_tol=1e-9)


def test_euler_rates_invert_body_rates():
    phi, theta = 0.3, -0.2
    dphi, dtheta, dpsi = 0.1, -0.3, 0.5
    st, ct, sf, cf = math.sin(theta), math.cos(theta), math.sin(phi), math.cos(phi)
    body = (dphi - st * dpsi, cf * dtheta + sf * ct * dpsi, -sf * dtheta + cf * ct * dpsi)
    assert np.allclose(euler_rates(*body, phi, theta), (dphi, dtheta, dpsi))


def test_accelerometer_compensation_recovers_gravity_direction():
    # a tilted, accelerating quadrotor: thrust is the only force along its body axes
    phi, theta, psi = 0.2, -0.1, 0.7
    R = np.array(rotation_matrix(phi, theta, psi))
    thrust = 12.0 / 1.4
    a = thrust * R[:, 2] - np.array([0, 0, 9.81])
    f_body = R.T @ (a + np.array([0, 0, 9.81]))
    assert np.allclose(tilt_from_accel(*f_body), (0.0, 0.0), atol=1e-12)   # raw: reads level
    gb = body_gravity(f_body, a, phi, theta, psi, 9.81)
    assert np.allclose(tilt_from_accel(*gb), (phi, theta))


def test_position_gain_from_dare_is_stable():
    l = steady_state_gain(0.005, 20.0, 1e-3)
    A = np.array([[1, 0.005, 0.5 * 0.005 ** 2], [0, 1, 0.005], [0, 0, 1]])
    L = np.array(l).reshape(3, 1)
    eig = np.linalg.eigvals((np.eye(3) - L @ np.array([[1.0, 0, 0]])) @ A)
    assert np.all(np.abs(eig) < 1)


def _fly_sideways(compensate: bool) -> float:
    """Worst roll/pitch estimation error while the baseline flies 2 m sideways (a navigator
    min-jerk segment), in-process."""
    from onboard.control.base import Reference
    from onboard.trajectory import Segment
    from onboard.control.baseline import BaselineController
    from onboard.estimation.estimator import EstimatorParams, StateEstimator
    from onboard.mixer import mix
    from sitl.qball import QballParams, QballPlant, effective_inputs
    from sitl.sensors import SensorSpec, SensorSuite
    plant = QballPlant([QballParams()])
    plant.set_state(0, p=(0, 0, 1.0), hover=True)
    sens = SensorSuite(SensorSpec(), 11, 0)
    est = StateEstimator(EstimatorParams(accel_compensation=compensate))
    ctl = BaselineController()
    u, worst = (0.0, 0.0, 0.0, 0.0286), 0.0
    seg = Segment.plan((0.0, 0.0, 1.0), (2.0, 0.0, 1.0), 2.0, v_max=1.0, a_max=1.0)
    for k in range(int(12 / 0.005)):
        t = k * 0.005
        st = plant.state(0)
        e = est.update(sens.sample(k * 5000, st, plant.acceleration(0), 9.81), u)
        p, vd, a = seg.sample(t)
        v, _ = mix(ctl.update(e, Reference(p=p, v=vd, a=a)).u)
        u = effective_inputs(v)
        plant.step([v], 0.005)
        if t > 1:
            worst = max(worst, abs(e.euler[0] - st["euler"][0]), abs(e.euler[1] - st["euler"][1]))
        if worst > 1.0:
            break
    return worst


def test_uncompensated_accelerometer_loses_the_attitude_in_flight():
    """(3.9)-(3.10) as printed read 'level' whenever a quadrotor accelerates; with the
    motion-capture acceleration removed first, the estimate stays on the true attitude."""
    assert _fly_sideways(compensate=True) < 0.1
    assert _fly_sideways(compensate=False) > 0.3

"""Generic LQT (3.24)-(3.31) and LQR against closed forms and the ARE."""

import math

import numpy as np

from onboard.control.lqt import (LQTDesign, are_residual, g_dot, lqr, lqt_are, lqt_control,
                                 lqt_feedback_gain, lqt_feedforward_map)


def test_scalar_are_closed_form():
    # x' = a x + b u, y = x: -2aP + b^2 P^2/r - q = 0 -> P = r (a + sqrt(a^2 + b^2 q/r)) / b^2
    for a, b, q, r in [(1.0, 2.0, 3.0, 0.5), (-2.0, 0.3, 10.0, 7.0), (0.0, 1.0, 1.0, 1.0)]:
        P = lqt_are([[a]], [[b]], [[1.0]], [[q]], [[r]])
        assert math.isclose(P[0, 0], r * (a + math.sqrt(a * a + b * b * q / r)) / b ** 2, rel_tol=1e-10)
        assert abs(are_residual(P, [[a]], [[b]], [[1.0]], [[q]], [[r]])[0, 0]) < 1e-9 * q


def test_double_integrator_textbook():
    q, r = 4.0, 0.25
    A = [[0, 1], [0, 0]]
    B = [[0], [1]]
    d = LQTDesign(A, B, [[1, 0]], [[q]], [[r]])
    expect = np.array([[math.sqrt(2) * q ** 0.75 * r ** 0.25, math.sqrt(q * r)],
                       [math.sqrt(q * r), math.sqrt(2) * q ** 0.25 * r ** 0.75]])
    assert np.allclose(d.P, expect, rtol=1e-10)
    assert np.allclose(d.K, [[math.sqrt(q / r), math.sqrt(2 * math.sqrt(q / r))]], rtol=1e-10)
    assert d.residual() < 1e-12
    assert np.all(d.closed_loop_poles().real < 0)


def test_gbar_is_equilibrium_of_329_and_first_column_of_P_for_integrator_chains():
    # (3.1)-like: A has a zero first column, C = e1' -> M = P e1 and K_z = K_1, DC gain 1
    A = [[0, 1, 0], [0, 0, 48 * 25.0], [0, 0, -15]]
    B = [[0], [0], [15]]
    d = LQTDesign(A, B, [[1, 0, 0]], [[100.0]], [[30000.0]])
    assert np.allclose(d.M[:, 0], d.P[:, 0], rtol=1e-9)
    assert math.isclose(d.Kz[0, 0], d.K[0, 0], rel_tol=1e-9)
    z = 0.3
    assert np.abs(g_dot(d.g_bar([z]), [z], d.A, d.B, d.R, d.P, d.C, d.Q)).max() < 1e-8
    assert math.isclose(d.dc_gain()[0, 0], 1.0, rel_tol=1e-9)
    # u* of (3.30) = -K (x - [z,0,0]')
    x = np.array([0.1, -0.2, 0.05])
    assert np.allclose(d.control(x, [z]), -d.K @ (x - np.array([z, 0, 0])).reshape(-1, 1))


def test_gbar_is_only_approximate_without_integrator():
    # x' = -x + u: the approximate g-bar of (3.31) leaves a steady-state error (slowly varying z
    # assumption, not an exact servo): DC gain = K_z/(1 + K) < 1
    d = LQTDesign([[-1.0]], [[1.0]], [[1.0]], [[10.0]], [[1.0]])
    assert np.abs(g_dot(d.g_bar([1.0]), [1.0], d.A, d.B, d.R, d.P, d.C, d.Q)).max() < 1e-10
    dc = d.dc_gain()[0, 0]
    assert 0.5 < dc < 0.99
    assert not np.allclose(d.M[:, 0], d.P[:, 0])


def test_functions_agree_with_design_and_random_systems_have_zero_residual():
    rng = np.random.default_rng(7)
    for _ in range(20):
        n, m = 3, 1
        A = rng.normal(size=(n, n))
        B = rng.normal(size=(n, 1))
        C = rng.normal(size=(m, n))
        Q, R = np.eye(m) * rng.uniform(0.5, 5), np.eye(1) * rng.uniform(0.1, 3)
        P = lqt_are(A, B, C, Q, R)
        res = are_residual(P, A, B, C, Q, R)
        assert np.abs(res).max() < 1e-7 * max(1.0, np.abs(P).max() ** 2)
        K = lqt_feedback_gain(P, B, R)
        assert np.all(np.linalg.eigvals(A - B @ K).real < 0)
        M = lqt_feedforward_map(A, B, C, Q, R, P)
        u = lqt_control(K, np.linalg.solve(R, B.T @ M), np.ones(n), [0.5])
        assert u.shape == (1, 1) and np.isfinite(u).all()


def test_lqr_python_control_style():
    A = np.array([[0.0, 1.0], [2.0, -1.0]])
    B = np.array([[0.0], [1.0]])
    K, P, E = lqr(A, B, np.diag([3.0, 1.0]), [[0.5]])
    assert np.all(E.real < 0)
    assert np.allclose(K, np.linalg.solve([[0.5]], B.T @ P))
    assert np.abs(A.T @ P + P @ A - P @ B @ B.T @ P / 0.5 + np.diag([3.0, 1.0])).max() < 1e-9


def test_tracking_a_slow_reference_in_simulation():
    # double integrator, slowly varying z: the approximate g-bar (3.31) ignores z-dot, so the
    # error is the velocity lag (K2/K1) z-dot = 0.447 * 0.2 ~ 0.089, not zero and not more
    d = LQTDesign([[0, 1], [0, 0]], [[0], [1]], [[1, 0]], [[100.0]], [[1.0]])
    K, Kz = d.K.ravel(), d.Kz.ravel()
    x = np.zeros(2)
    h = 0.001
    worst = 0.0
    for k in range(20000):
        t = k * h
        z = math.sin(0.2 * t)
        u = -K @ x + Kz[0] * z
        x = x + h * np.array([x[1], u])
        if t > 5:
            worst = max(worst, abs(x[0] - z))
    lag = K[1] / K[0] * 0.2
    assert 0.9 * lag < worst < 1.05 * lag

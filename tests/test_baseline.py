"""Benchmark controller 1: its LQR against the printed K_L, closed-loop stability."""

import math

import numpy as np
from scipy.linalg import solve_continuous_are

from onboard.control.baseline import K_L_PRINTED, BaselineController, BaselineGains, attitude_model, lqr_gain
from sitl.qball import QballParams


def test_lqr_reproduces_printed_gain_and_solves_its_riccati_equation():
    P = QballParams()
    A, B = attitude_model(P)
    g = BaselineGains()
    Q = np.diag(g.lqr_q)
    K, X = lqr_gain(A, B, Q, g.lqr_r)
    residual = A.T @ X + X @ A - X @ B @ B.T @ X / g.lqr_r + Q
    assert np.abs(residual).max() < 1e-8 * np.abs(X).max()
    assert np.allclose(K, K_L_PRINTED, rtol=0.01)       # Section 4.7.1, to 1 %
    assert np.all(np.linalg.eigvals(A - B @ K[None, :]).real < 0)


def test_linearised_position_and_altitude_loops_are_stable():
    """Outer PID loops with the printed gains on the linear models (3.4) and p-ddot = a."""
    P = QballParams()
    g = BaselineGains()
    kacc = 4 * P.armature_gain_N / P.mass_kg
    b = P.motor_bandwidth_radps
    # altitude: p_z = (4Kb/m) / (s^2 (s+b)) * PID(s); the hover feed-forward cancels gravity
    num = kacc * b * np.array([g.pos_kd, g.pos_kp, g.pos_ki])
    char = np.polyadd(np.polymul([1, b, 0, 0], [1, 0]) , np.concatenate([[0, 0], num]))
    assert np.all(np.roots(char).real < 0)
    # lateral: the acceleration command is realised by tilting; with an ideal attitude loop
    char = np.array([1, kacc * g.pos_kd, kacc * g.pos_kp, kacc * g.pos_ki])
    assert np.all(np.roots(char).real < 0)


def test_thesis_chapter3_altitude_pid_is_unstable_on_the_thesis_model():
    """Section 3.8.2's Kp=0.006, Ki=0.008, Kd=0.002 on (3.5): Routh fails (documented)."""
    P = QballParams()
    kacc = 4 * P.armature_gain_N / P.mass_kg
    b = P.motor_bandwidth_radps
    num = kacc * b * np.array([0.002, 0.006, 0.008])
    char = np.polyadd([1, b, 0, 0, 0], np.concatenate([[0, 0], num]))
    assert np.any(np.roots(char).real > 0)

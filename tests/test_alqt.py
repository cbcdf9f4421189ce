"""ALQT (3.32)-(3.36): closed-form ARE vs scipy, printed (3.41)/(3.42) vs computed, the loops
around it, and closed-loop flights on the Qball plant."""

import math

import numpy as np
import scipy.linalg as la

import onboard.control.alqt as alqt_mod
from onboard.control.alqt import (PRINTED_ALT_PID, ALQTController, ALQTGains, AltitudePIDGains,
                                  PositionPDGains, alqt_gains, alqt_matrices, alqt_riccati,
                                  angles_from_f1, p_matrix, thesis_gbar_printed_formulas)
from onboard.control.base import Estimate, Reference
from onboard.control.lqt import LQTDesign
from onboard.control.registry import CONTROLLERS
from onboard.mixer import mix
from sitl.qball import QballParams, QballPlant, effective_inputs

NOM = QballParams()
TRUE = NOM.off_nominal(1.3)          # theta* = 1/0.039 = 25.6
Q, R = 100.0, 30000.0


def fly(ctrl, ref_fn, T, p0=(0.0, 0.0, 1.0), true=TRUE, every=1):
    plant = QballPlant([true])
    plant.set_state(0, p=p0, hover=True)
    K = true.armature_gain_N
    u_prev = (0.0, 0.0, 0.0, 0.0)
    log = []
    for k in range(int(round(T / 0.005))):
        t = k * 0.005
        s = plant.state(0)
        est = Estimate(t=t, p=s["p"], v=s["v"], euler=s["euler"], rates=s["w"],
                       thrust_att=tuple(x / K for x in s["T_att"]), thrust_z=s["T_z"] / K,
                       u_prev=u_prev, on_ground=s["on_ground"])
        ref = ref_fn(t)
        cmd = ctrl.update(est, ref)
        assert all(math.isfinite(u) for u in cmd.u)
        pwm, _ = mix(cmd.u)
        u_prev = effective_inputs(pwm)
        plant.step([pwm], 0.005)
        if k % every == 0:
            log.append((t, s, cmd, ref))
    return log


# --- the ARE -----------------------------------------------------------------------------------

def scipy_P(theta):
    A, B, C = alqt_matrices(theta)
    return la.solve_continuous_are(A, B, C.T * Q @ C, np.array([[R]]))


def test_closed_form_matches_scipy_over_the_whole_theta_range():
    worst = 0.0
    for th in np.linspace(10.0, 49.0, 157):
        P = p_matrix(alqt_riccati(th))
        Ps = scipy_P(th)
        worst = max(worst, float(np.max(np.abs(P - Ps) / np.abs(Ps))))
        A, B, C = alqt_matrices(th)
        res = -P @ A - A.T @ P + P @ B @ B.T @ P / R - C.T * Q @ C       # (3.32)
        assert np.abs(res).max() < 1e-8 * Q
        k = np.array(alqt_gains(th))
        assert np.allclose(k, (B.T @ Ps / R).ravel(), rtol=1e-9)
    print(f"ALQT closed-form P-bar: max relative error vs scipy over [10, 49] = {worst:.2e}")
    assert worst < 1e-10


def test_closed_form_satisfies_335_and_340_and_335f_is_misprinted():
    th = 27.0
    P1, P2, P3, P4, P5, P6 = alqt_riccati(th)
    l, K, b = 0.2, 120.0, 15.0
    a = 2 * l * K * th
    r = b ** 2 / R
    printed = [-(P3 ** 2 * b ** 2 / R) + Q,                       # (3.35a)
               -P1 + P3 * P5 * b ** 2 / R,                         # (3.35b)
               -a * P2 + P3 * b + P3 * P6 * b ** 2 / R,            # (3.35c)
               -2 * P2 + P5 ** 2 * b ** 2 / R,                     # (3.35d)
               -a * P4 + P5 * b - P3 + P5 * P6 * b ** 2 / R]       # (3.35e)
    assert max(abs(e) for e in printed) < 1e-9 * Q
    # (3.35f)/(3.39b) as printed, -4lK theta P5 - 2 P6 b + P6^2 b^2/R, has the sign of 2 P6 b
    # wrong: the (3,3) entry of (3.32) is -2 a P5 + 2 b P6 + r P6^2 = 0, and (3.40a) follows
    # from that corrected form, not from the printed one.
    f_printed = -2 * a * P5 - 2 * P6 * b + r * P6 ** 2
    f_true = -2 * a * P5 + 2 * P6 * b + r * P6 ** 2
    assert abs(f_true) < 1e-9 * P6 and abs(f_printed) > 1e3
    # (3.39a)-(3.39b) and (3.40a)
    assert abs(-(l * K * th * P5 ** 2 * b ** 2 / R) + P3 * b + P3 * P6 * b ** 2 / R) < 1e-9 * P6
    assert math.isclose(P5, (2 * P6 * b + P6 ** 2 * b ** 2 / R) / (4 * l * K * th), rel_tol=1e-12)
    # 3.8.2 prints P3 = sqrt((QR)/b) = 115.4701; the value is sqrt(QR)/b (sqrt(QR/b) = 447.2)
    assert math.isclose(P3, 115.4700538, rel_tol=1e-9)
    assert math.isclose(math.sqrt(Q * R) / b, P3, rel_tol=1e-12)
    assert abs(math.sqrt(Q * R / b) - P3) > 300


def test_printed_341_and_342():
    printed = np.array([[20.0886934, 2.0177780, 115.4700538],
                        [2.01777802, 480969.75, 23.19642512],
                        [115.470053, 23.196425, 1727.886987]])
    P = p_matrix(alqt_riccati(33.0))
    rel = np.abs(P - printed) / np.abs(printed)
    mask = np.ones((3, 3), bool)
    mask[1, 1] = False
    assert rel[mask].max() < 0.01                     # every entry but (2,2) within 1 %
    assert math.isclose(P[1, 1], 0.3373, abs_tol=5e-4)  # P-bar(2,2) is ~0.337 ...
    assert printed[1, 1] / P[1, 1] > 1e6               # ... not 480969.75
    # g-bar: (3.33) solved numerically is the first column of P-bar (zero first column of A)
    A, B, C = alqt_matrices(33.0)
    d = LQTDesign(A, B, C, [[Q]], [[R]])
    g = d.M[:, 0]
    assert np.allclose(g, P[:, 0], rtol=1e-8)
    g_printed = np.array([20.08869343750145, 2.017798199381859, 115.4700538758503])
    assert np.max(np.abs(g - g_printed) / g_printed) < 0.01     # (3.42) matches to ~1 %
    # the printed closed forms (3.36a)/(3.36b) do not give these numbers; (3.36c) does
    f1, f2, f3 = thesis_gbar_printed_formulas(alqt_riccati(33.0), 33.0)
    assert math.isclose(f3, g[2], rel_tol=1e-9)
    assert abs(f1 - g[0]) / g[0] > 0.9 and abs(f2 - g[1]) / g[1] > 0.9


def test_gains_are_cheap_and_monotone():
    ks = [alqt_gains(th) for th in (10, 20, 30, 40, 49)]
    assert all(k[0] > 0 and k[1] > 0 and k[2] > 0 for k in ks)
    assert all(a[1] > b[1] for a, b in zip(ks, ks[1:]))       # less rate feedback for larger 1/J


# --- loops around it ---------------------------------------------------------------------------

def altitude_poly(kp, ki, kd, p=NOM):
    # (3.5) p_z = 4Kb/(m s^2 (s+b)) u_z with PID: s^3 (s+b) + c (kd s^2 + kp s + ki) = 0
    c = 4 * p.armature_gain_N * p.motor_bandwidth_radps / p.mass_kg
    return [1.0, p.motor_bandwidth_radps, c * kd, c * kp, c * ki]


def test_printed_altitude_pid_is_unstable_and_ours_is_stable():
    r = np.roots(altitude_poly(*PRINTED_ALT_PID))
    assert r.real.max() > 0.2                                     # RHP pair ~0.27 +- 1.57j
    # Routh: a1 a2 a3 - a1^2 a4 - a3^2 < 0 for the printed set
    a0, a1, a2, a3, a4 = altitude_poly(*PRINTED_ALT_PID)
    assert a3 * (a1 * a2 - a3) - a1 * a1 * a4 < 0
    g = AltitudePIDGains()
    r2 = np.roots(altitude_poly(g.kp, g.ki, g.kd))
    assert r2.real.max() < 0
    zeta = min(-z.real / abs(z) for z in r2)
    assert zeta > 0.3


def linear_cascade_poles(theta_design, theta_true, pd: PositionPDGains, g=9.81, b=15.0):
    """x axis: p'' = g theta; theta loop (3.1) with ALQT gains at theta-hat; (5.15) PD + LPF."""
    k1, k2, k3 = alqt_gains(theta_design)
    a = 2 * 0.2 * 120 * theta_true
    T = pd.lpf_T_s
    A = np.zeros((6, 6))       # p, v, ang, rate, tau, lpf
    A[0, 1] = 1
    A[1, 2] = g
    A[2, 3] = 1
    A[3, 4] = a
    A[4, 4] = -b
    A[5, 1], A[5, 5] = -1 / T, -1 / T
    I = np.eye(6)
    ang_d = -pd.kp_rad_per_m * I[0] + pd.kd_rad_s_per_m * I[5]
    A[4] += b * (-k1 * (I[2] - ang_d) - k2 * I[3] - k3 * I[4])
    return np.linalg.eigvals(A)


def test_position_cascade_stability_of_the_gains_used():
    ours = ALQTGains().pos
    grid = np.linspace(10, 49, 14)
    for th in grid:                                   # matched
        assert linear_cascade_poles(th, th, ours).real.max() < -0.3
        for th_hat in grid[grid <= th]:               # LS approaches from below (theta0 = 10)
            assert linear_cascade_poles(th_hat, th, ours).real.max() < 0
    # the chapter-5 PD on this ALQT loop is unstable for the 1.3x-inertia vehicle
    assert linear_cascade_poles(25.6, 25.6, PositionPDGains(0.7, 0.4)).real.max() > 0


def test_angles_from_f1_inverts_f1_and_respects_the_tilt_bound():
    rng = np.random.default_rng(0)
    for _ in range(200):
        phi, th, psi = rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), rng.uniform(-3, 3)
        f1x = math.cos(phi) * math.sin(th) * math.cos(psi) + math.sin(phi) * math.sin(psi)
        f1y = math.cos(phi) * math.sin(th) * math.sin(psi) - math.sin(phi) * math.cos(psi)
        p2, t2, lim = angles_from_f1(f1x, f1y, psi, 1.0)
        assert not lim and math.isclose(p2, phi, abs_tol=1e-12) and math.isclose(t2, th, abs_tol=1e-12)
    p2, t2, lim = angles_from_f1(2.0, -1.0, 0.4, 0.35)
    assert lim and math.isclose(math.acos(math.cos(p2) * math.cos(t2)), 0.35, rel_tol=1e-9)
    # psi = 0, small: theta_d ~ f1x, phi_d ~ -f1y (the small-angle relation of (5.2))
    p2, t2, _ = angles_from_f1(0.01, 0.02, 0.0, 0.35)
    assert math.isclose(t2, 0.01, rel_tol=1e-3) and math.isclose(p2, -0.02, rel_tol=1e-3)


# --- closed loop -------------------------------------------------------------------------------

def test_attitude_experiment_tracks_and_identifies_inertia():
    """Chapter-3 style: attitude references (square waves), the 1.3x-inertia vehicle."""
    def ref(t):
        s = 0.1 if int(t / 4) % 2 == 0 else -0.1
        return Reference(p=(0.0, 0.0, 1.0), euler=(s, -0.5 * s, 0.2))

    c = ALQTController(NOM)
    log = fly(c, ref, 40.0, every=10)
    th_true = 1 / TRUE.inertia_kgm2[0]
    last = log[-1][2].terms
    assert abs(last["th_phi"] - th_true) < 0.05 * th_true
    assert abs(last["th_theta"] - th_true) < 0.1 * th_true
    # settled error at the end of each 4-s segment (after t = 8 s) below 0.01 rad
    for t, s, cmd, r in log:
        if t > 8 and (t % 4.0) > 3.5:
            assert abs(s["euler"][0] - r.euler[0]) < 0.01
            assert abs(s["euler"][1] - r.euler[1]) < 0.01
    assert abs(log[-1][1]["euler"][2] - 0.2) < 0.02
    assert abs(log[-1][1]["p"][2] - 1.0) < 0.1
    assert {"fb_phi", "ff_phi", "th_phi", "k1_phi"} <= set(last)


def test_position_step_with_yaw():
    def ref(t):
        return Reference(p=(1.0, 0.5, 1.5), psi=0.3) if t > 1 else Reference(p=(0, 0, 1.0))

    c = ALQTController(NOM)
    log = fly(c, ref, 20.0, every=20)
    t, s, cmd, r = log[-1]
    assert math.dist(s["p"], r.p) < 0.02
    assert abs(s["euler"][2] - 0.3) < 0.01
    tilt = max(math.acos(math.cos(x[1]["euler"][0]) * math.cos(x[1]["euler"][1])) for x in log)
    assert tilt < 0.36


def test_registration_and_gain_overrides():
    assert CONTROLLERS["alqt"][0] == 2
    c = CONTROLLERS["alqt"][1](NOM, {"Q": 200.0, "pos.kp_rad_per_m": 0.1, "alt.ki": 0.0})
    assert c.g.Q == 200.0 and c.g.pos.kp_rad_per_m == 0.1 and c.g.alt.ki == 0.0
    assert math.isclose(c.roll.k1, alqt_gains(10.0, Q=200.0)[0])
    c.reset()
    cmd = c.update(Estimate(t=0.0, on_ground=True), Reference())
    assert math.isclose(cmd.u[3], NOM.hover_pwm)         # hover feed-forward, level
    assert alqt_mod.DT_NOMINAL == 0.005


def test_ls_defaults_and_the_printed_set():
    """(3.23): 3.8.2's settings except P0, set by the Kalman-Bucy rule (docs, chapter 3); the
    printed set stays available; warm-up 4/lambda after liftoff (ls_identification)."""
    from onboard.control.ls_identification import CH3_LS, CH3_LS_PRINTED
    g = ALQTGains()
    assert g.ls == CH3_LS and math.isclose(g.ls.P0, 39 ** 2 / 3 / 1.5e-6)
    assert g.ls_warmup_s == 4.0 / g.ls.lam_radps
    c = CONTROLLERS["alqt"][1](NOM, {"ls": CH3_LS_PRINTED, "ls_warmup_s": 0.5})
    assert c.roll.ls.ls.p.P0 == 1e5 and c.roll.ls.warmup_s == 0.5

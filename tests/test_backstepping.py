"""PPB transformation (4.11)-(4.14) and backstepping position control (4.15)-(4.33)."""

import math

import numpy as np
import pytest
import scipy.linalg as la

from onboard.control.adaptive_attitude import (Chapter4Controller, Chapter4Gains, backstepping_T,
                                               input_gains)
from onboard.control.backstepping import (PPB_ALTITUDE_472, PPB_LATERAL_472, PPB_LATERAL_STABLE,
                                          BacksteppingGains, BacksteppingPosition, PPBParams, S,
                                          S_inv, S_inv_printed, S_stated, S_stated_inv, lateral_axis,
                                          ppb_ratio, rho, transform)
from onboard.control.base import Estimate, Reference
from onboard.control.registry import CONTROLLERS
from onboard.mixer import mix
from sitl.qball import QballParams, QballPlant, effective_inputs

NOM = QballParams()
TRUE = NOM.off_nominal(1.3)
M, G, K, B = NOM.mass_kg, NOM.gravity_mps2, NOM.armature_gain_N, NOM.motor_bandwidth_radps


def fly(ctrl, ref_fn, T, p0, true=TRUE, every=20):
    plant = QballPlant([true])
    plant.set_state(0, p=p0, hover=True)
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


def spiral(t):   # (4.59)
    c, s = math.cos(0.04 * t), math.sin(0.04 * t)
    return Reference(p=(10 * c, 10 * s, 0.025 * t), v=(-0.4 * s, 0.4 * c, 0.025),
                     a=(-0.016 * c, -0.016 * s, 0.0))


# --- the transformation ------------------------------------------------------------------------

def test_stated_S_violates_property_iii_and_the_corrected_shift_restores_it():
    du, dl = PPB_ALTITUDE_472.delta_up, PPB_ALTITUDE_472.delta_low        # 1, 0.4
    assert math.isclose(S_stated(0.0, du, dl), du - dl, rel_tol=1e-12)   # 0.6, not 0
    assert S(0.0, du, dl) == pytest.approx(0.0, abs=1e-15)
    vals = [S(e, du, dl) for e in np.linspace(-8, 8, 401)]
    assert all(-dl < v < du for v in vals)                               # (i)
    assert all(b > a for a, b in zip(vals, vals[1:]))                    # strictly increasing
    assert math.isclose(S(60, du, dl), du) and math.isclose(S(-60, du, dl), -dl)  # (ii)


def test_inverse_and_the_printed_413():
    for du, dl in [(1.0, 0.4), (0.7, 0.7), (0.9, 1.0)]:
        for e in np.linspace(-4, 4, 33):
            assert math.isclose(S_inv(S(e, du, dl), du, dl), e, abs_tol=1e-9)
            assert math.isclose(S_stated_inv(S_stated(e, du, dl), du, dl), e, abs_tol=1e-9)
        assert S_inv(0.0, du, dl) == pytest.approx(0.0, abs=1e-15)
    # the printed (4.13) is the inverse only when delta_up = delta_low ...
    for lam in np.linspace(-0.6, 0.6, 13):
        assert math.isclose(S_inv_printed(lam, 0.7, 0.7), S_inv(lam, 0.7, 0.7), abs_tol=1e-12)
    du, dl = 1.0, 0.4
    assert abs(S_inv_printed(0.3, du, dl) - S_inv(0.3, du, dl)) > 0.3
    # ... and is singular at Lambda = delta_low (0.4) instead of delta_up (1)
    with pytest.raises(ValueError):
        S_inv_printed(0.5, du, dl)
    assert math.isfinite(S_inv(0.5, du, dl))


def test_theta_414_is_the_derivative_of_the_inverse():
    du, dl = 1.0, 0.4
    r = 0.7
    for lam in (-0.3, 0.0, 0.2, 0.8):
        h = 1e-6
        num = (S_inv(lam + h, du, dl) - S_inv(lam - h, du, dl)) / (2 * h) / r
        theta = 1 / (2 * r) * (1 / (lam + dl) - 1 / (lam - du))
        assert math.isclose(num, theta, rel_tol=1e-7)
        assert math.isclose(transform(lam * r, 0.0, 0.0, (r, 0, 0, 0), du, dl)[1], theta, rel_tol=1e-12)


def test_transform_time_derivatives_against_finite_differences():
    p = PPB_ALTITUDE_472
    e = lambda t: 0.3 * math.sin(0.9 * t) * math.exp(-0.2 * t) + 0.05 * math.cos(2 * t)
    ed = lambda t: (e(t + 1e-6) - e(t - 1e-6)) / 2e-6
    edd = lambda t: (e(t + 1e-4) - 2 * e(t) + e(t - 1e-4)) / 1e-8
    def f(t):
        return transform(e(t), ed(t), edd(t), rho(t, p), p.delta_up, p.delta_low, order=2)
    h = 1e-4
    for t in (0.5, 1.7, 3.0, 6.0):
        a, b, c = f(t - h), f(t), f(t + h)
        eps, Th, Thd, q, qd, qdd, r, rd, rdd, epsd = b
        d = [(x2 - x0) / (2 * h) for x0, x2 in zip(a, c)]
        assert math.isclose(d[0], epsd, rel_tol=1e-5, abs_tol=1e-7)
        assert math.isclose(d[1], Thd, rel_tol=1e-5, abs_tol=1e-7)
        assert math.isclose(d[3], qd, rel_tol=1e-5, abs_tol=1e-7)
        assert math.isclose(d[4], qdd, rel_tol=1e-3, abs_tol=1e-5)
        assert math.isclose(d[6], rd, rel_tol=1e-5, abs_tol=1e-7)
        assert math.isclose(d[7], rdd, rel_tol=1e-3, abs_tol=1e-5)
    # rho (4.11) and its derivatives
    r0 = rho(0.0, p)
    assert math.isclose(r0[0], p.rho0_m) and math.isclose(rho(1e3, p)[0], p.rho_inf_m)
    assert math.isclose(r0[1], -p.k_1ps * (p.rho0_m - p.rho_inf_m))


def test_ppb_ratio():
    assert ppb_ratio(0.35, 0.5, 0.7, 0.7) == pytest.approx(1.0)
    assert ppb_ratio(-0.2, 0.5, 1.0, 0.4) == pytest.approx(1.0)
    assert ppb_ratio(0.2, 0.5, 1.0, 0.4) == pytest.approx(0.4)


# --- the laws on their ideal models -----------------------------------------------------------

def _ref(t):
    w = 0.3
    return ((math.cos(w * t), math.sin(w * t), 1 + 0.2 * math.sin(0.5 * t)),
            (-w * math.sin(w * t), w * math.cos(w * t), 0.1 * math.cos(0.5 * t)),
            (-w * w * math.cos(w * t), -w * w * math.sin(w * t), -0.05 * math.sin(0.5 * t)))


def test_lateral_and_altitude_error_systems_on_the_ideal_model():
    """Ideal (4.1)-(4.5) with the attitude achieved instantly: the z-dynamics must be
    (4.18)/(4.21)/(4.27)/(4.30)/(4.33), so V_la and V_al decrease as (4.49)/(4.51)."""
    gains = BacksteppingGains()
    bp = BacksteppingPosition(M, G, K, B, gains, PPB_LATERAL_STABLE, PPB_ALTITUDE_472)
    h = 0.0005
    x = [0.6, -0.4, 0.9, 0.0, 0.0, 0.0, M * G / 4]     # px py pz vx vy vz Tz
    prev = None
    n_dec = n = 0
    worst_ratio = 0.0
    for k in range(int(12.0 / h)):
        t = k * h
        pd, vd, ad = _ref(t)
        f1x, f1y, uz, tr = bp.update(t, x[0:3], x[3:6], (0, 0, 0), (0, 0, 0), x[6], pd, vd, ad)
        worst_ratio = max(worst_ratio, tr["ppb_x"], tr["ppb_y"], tr["ppb_z"])
        Vla = 0.5 * (tr["z1x"] ** 2 + tr["z2x"] ** 2)
        Val = 0.5 * (tr["z3"] ** 2 + tr["z4"] ** 2 + tr["z5"] ** 2)
        if prev is not None:
            pt, pVla, pVal, ptr = prev
            # (4.18) and (4.21): finite differences of z against the claimed dynamics
            dz1 = (tr["z1x"] - ptr["z1x"]) / h
            dz2 = (tr["z2x"] - ptr["z2x"]) / h
            Th = transform(x[0] - pd[0], 0.0, 0.0, rho(t, PPB_LATERAL_STABLE), 0.7, 0.7)[1]
            if k % 400 == 0 and t > 0.1:
                assert dz1 == pytest.approx(Th * tr["z2x"] - gains.k1 * tr["z1x"], rel=0.02, abs=2e-3)
                assert dz2 == pytest.approx(-Th * tr["z1x"] - gains.k2 * tr["z2x"], rel=0.02, abs=2e-3)
                assert (tr["a5"] - ptr["a5"]) / h == pytest.approx(tr["a5d"], rel=0.02, abs=0.05)
            n += 1
            n_dec += (Vla <= pVla + 1e-12) and (Val <= pVal + 1e-12)
        prev = (t, Vla, Val, tr)
        # integrate the ideal model one step (u held)
        def f(y):
            return [y[3], y[4], y[5], 4 * y[6] / M * f1x, 4 * y[6] / M * f1y, 4 * y[6] / M - G,
                    -B * y[6] + K * B * uz]
        k1 = f(x)
        k2 = f([a + 0.5 * h * d for a, d in zip(x, k1)])
        k3 = f([a + 0.5 * h * d for a, d in zip(x, k2)])
        k4 = f([a + h * d for a, d in zip(x, k3)])
        x = [a + h / 6 * (d1 + 2 * d2 + 2 * d3 + d4) for a, d1, d2, d3, d4 in zip(x, k1, k2, k3, k4)]
    assert n_dec / n > 0.999                       # Lyapunov functions non-increasing
    assert worst_ratio < 1.0                       # (4.12) held throughout
    pd, _, _ = _ref(12.0)
    assert abs(x[2] - pd[2]) < 0.01 and math.hypot(x[0] - pd[0], x[1] - pd[1]) < 0.05


def test_altitude_hover_without_ppb_is_exact():
    bp = BacksteppingPosition(M, G, K, B, BacksteppingGains())
    _, _, uz, tr = bp.update(0.0, (0, 0, 1), (0, 0, 0), (0, 0, 0), (0, 0, 0), M * G / 4,
                             (0, 0, 1), (0, 0, 0), (0, 0, 0))
    assert math.isclose(uz, NOM.hover_pwm, rel_tol=1e-12)
    assert abs(tr["z5"]) < 1e-12


# --- linearised cascades with the attitude loop ------------------------------------------------

def lateral_cascade_max_re(rho_frozen, du, dl, J, gains=BacksteppingGains(), k6=5.0, k7=5.0, wn=40.0):
    """x axis at hover, psi = 0, rho frozen: plant p'' = g theta, theta'' = d theta' + b T,
    T' = -B T + B T_cmd; (4.20) -> theta_d (small angle) -> command filter -> (4.46), u = T/K."""
    rr = None if rho_frozen is None else (rho_frozen, 0.0, 0.0, 0.0)   # None: no PPB
    def bracket(e, v):
        return lateral_axis(e, v, v, 0.0, 0.0, rr, du, dl, gains.k1, gains.k2)[0]
    h = 1e-7
    ke = (bracket(h, 0) - bracket(-h, 0)) / (2 * h)
    kv = (bracket(0, h) - bracket(0, -h)) / (2 * h)
    abar = 1.0 / (2 * NOM.arm_length_m / NOM.inertia_kgm2[1])          # nominal 1/b
    a1 = NOM.rot_drag_1ps[1] * abar
    bi = 2 * NOM.arm_length_m / J
    d = NOM.rot_drag_1ps[1]
    n = 7  # p v th w T xc xcd
    A = np.zeros((n, n))
    I = np.eye(n)
    A[0, 1] = 1
    A[1, 2] = G
    A[2, 3] = 1
    A[3, 3], A[3, 4] = d, bi
    A[4, 4] = -B
    th_d = (ke * I[0] + kv * I[1]) / G                # f1 = m/(4 Tz) bracket, Tz = mg/4
    A[5, 6] = 1
    A[6] = wn * wn * (th_d - I[5]) - 2 * wn * I[6]
    # backstepping_T is affine in its arguments: evaluate its coefficients
    def T(z6, w, wd, acc):
        return backstepping_T(z6, w, wd, acc, 0.0, a1, 0.0, abar, k6, k7)[0]
    cz, cw, cwd, ca = (T(1, 0, 0, 0), T(0, 1, 0, 0), T(0, 0, 1, 0), T(0, 0, 0, 1))
    A[4] += B * (cz * (I[2] - I[5]) + cw * I[3] + cwd * I[6] + ca * A[6])
    return np.linalg.eigvals(A).real.max()


def test_printed_lateral_funnel_is_unstable_and_the_default_is_stable():
    p = PPB_LATERAL_472
    J13 = TRUE.inertia_kgm2[1]
    assert lateral_cascade_max_re(p.rho_inf_m, p.delta_up, p.delta_low, J13) > 1.0      # 0.08 m
    for J in (NOM.inertia_kgm2[1], J13, 2 * NOM.inertia_kgm2[1]):
        assert lateral_cascade_max_re(PPB_LATERAL_STABLE.rho_inf_m, 0.7, 0.7, J) < -0.1
    # critical rho for the 1.3x vehicle lies between 0.3 and 0.6 m
    assert lateral_cascade_max_re(0.3, 0.7, 0.7, J13) > 0 > lateral_cascade_max_re(0.6, 0.7, 0.7, J13)
    # without PPB (benchmark 2) the cascade is stable
    assert lateral_cascade_max_re(None, 1.0, 1.0, J13) < 0
    assert PPB_LATERAL_STABLE.rho0_m == p.rho0_m and PPB_LATERAL_STABLE.delta_up == p.delta_up


def test_altitude_ppb_is_stable_at_rho_inf_continuous_and_at_200hz():
    pz = PPBParams(PPB_ALTITUDE_472.rho_inf_m * 1.0000001, PPB_ALTITUDE_472.rho_inf_m, 0.3, 1.0, 0.4)
    bp = BacksteppingPosition(M, G, K, B, BacksteppingGains(), None, pz)

    def uz(x):
        bp.reset()
        _, _, u, _ = bp.update(0.0, (0, 0, x[0]), (0, 0, x[1]), (0, 0, 0), (0, 0, 0),
                               M * G / 4 + x[2], (0, 0, 0), (0, 0, 0), (0, 0, 0))
        return u
    Ku = np.array([(uz(np.eye(3)[i] * 1e-7) - uz(-np.eye(3)[i] * 1e-7)) / 2e-7 for i in range(3)])
    A = np.array([[0, 1, 0], [0, 0, 4 / M], [0, 0, -B]])
    Bu = np.array([[0], [0], [K * B]])
    assert np.linalg.eigvals(A + Bu @ Ku[None, :]).real.max() < -10
    Mx = np.zeros((4, 4))
    Mx[:3, :3], Mx[:3, 3:] = A, Bu
    E = la.expm(Mx * 0.005)
    assert np.abs(np.linalg.eigvals(E[:3, :3] + E[:3, 3:] @ Ku[None, :])).max() < 0.97


# --- closed loop on the Qball plant -------------------------------------------------------------

def max_ratio(log):
    return max(max(c.terms.get("ppb_x", 0), c.terms.get("ppb_y", 0), c.terms.get("ppb_z", 0))
               for _, _, c, _ in log)


def test_benchmark2_and_benchmark3_track_the_spiral():
    # plain backstepping (k1 = 0.1, k2 = 0.4: a 1 rad/s, zeta 0.25 lateral loop) lags the
    # 0.4 m/s spiral by ~5 cm; the PPB funnel squeezes the error below 2 cm
    for name, tol in (("benchmark2", 0.1), ("benchmark3", 0.03)):
        c = CONTROLLERS[name][1](NOM)
        log = fly(c, spiral, 30.0, p0=(9.0, 1.0, 0.2))
        t, s, cmd, r = log[-1]
        assert math.dist(s["p"], r.p) < tol, name
        if name == "benchmark3":
            assert 0.2 < max_ratio(log) < 1.0        # inside the funnel, which did bind
            assert {"ppb_x", "ppb_y", "ppb_z", "rho_l", "z1x", "z5"} <= set(cmd.terms)
        else:
            assert "ppb_x" not in cmd.terms


def test_printed_472_funnel_leaves_its_bounds_in_closed_loop():
    g = Chapter4Gains(ppb_lateral=PPB_LATERAL_472)
    c = Chapter4Controller(NOM, g, ppb=True, adaptation="none", name="benchmark3")
    log = fly(c, spiral, 22.0, p0=(9.0, 1.0, 0.2))
    # the error reaches the bound (4.12); the controller then restarts the lateral funnel
    # (backstepping.BacksteppingPosition._funnels) instead of saturating, and counts it
    assert log[-1][2].terms["ppb_restarts_l"] >= 1 and c.pos.restarts_l >= 1
    assert max_ratio(log) > 0.9


def test_funnel_time_starts_at_first_update_after_reset():
    c = CONTROLLERS["benchmark3"][1](NOM)
    est = Estimate(t=100.0, p=(0, 0, 1), thrust_z=NOM.hover_pwm, on_ground=False)
    cmd = c.update(est, Reference(p=(0, 0, 1)))
    assert cmd.terms["rho_l"] == pytest.approx(PPB_LATERAL_STABLE.rho0_m)
    cmd = c.update(Estimate(t=105.0, p=(0, 0, 1), thrust_z=NOM.hover_pwm, on_ground=False),
                   Reference(p=(0, 0, 1)))
    assert cmd.terms["rho_l"] == pytest.approx(rho(5.0, PPB_LATERAL_STABLE)[0])
    c.reset()
    cmd = c.update(Estimate(t=200.0, p=(0, 0, 1), thrust_z=NOM.hover_pwm, on_ground=False),
                   Reference(p=(0, 0, 1)))
    assert cmd.terms["rho_l"] == pytest.approx(PPB_LATERAL_STABLE.rho0_m)
    assert input_gains(NOM)[2] == pytest.approx(4 * 4.0 / (120.0 * 0.04))


# --- in the onboard pipeline: vertical observer, funnel edge, start and restart ----------------

def altitude_loop_radius(rho_frozen, observer_w, kf="sonar", thrust_scale=1.0):
    """Spectral radius of the linearised 200 Hz altitude loop at hover as the pipeline runs it:
    plant (z, v_z, T_z; its thrust gain ``thrust_scale`` x nominal), sensor y = z, the
    estimator's constant-jerk AxisKF (sonar or mocap gain) and its T_z lag model (2.4) driven
    by the applied u, then the position law fed either the KF's (p_z, v_z) (observer_w None)
    or VerticalObserver's. Built from the real classes, Jacobian by central differences."""
    from onboard.control.backstepping import VerticalObserver
    from onboard.estimation.position import AxisKF, PositionKFParams, steady_state_gain
    ts = 0.005
    P = PositionKFParams()
    gain = steady_state_gain(ts, P.jerk_noise_mps3, P.sonar_noise_m if kf == "sonar" else P.mocap_noise_m)
    pz = None if rho_frozen is None else PPBParams(rho_frozen * 1.0000001, rho_frozen, 0.3, 1.0, 0.4)
    bp = BacksteppingPosition(M, G, K, B, BacksteppingGains(), None, pz)
    Ac = np.array([[0, 1, 0], [0, 0, 4 / M], [0, 0, -B]])
    Mx = np.zeros((4, 4))
    Mx[:3, :3], Mx[:3, 3] = Ac, [0, 0, thrust_scale * K * B]
    E = la.expm(Mx * ts)
    Ad, Bd = E[:3, :3], E[:3, 3]
    T0, U0 = M * G / 4, NOM.hover_pwm

    def step(s):      # s = [z v Tz | kf p v a | T_z model | u_prev | obs z v d a_prev], deviations
        ax = AxisKF(ts, gain)
        ax.p, ax.v, ax.a = 1.0 + s[3], s[4], s[5]
        ax.predict()
        ax.correct(1.0 + s[0])
        th = (1 - B * ts) * s[6] + B * ts * K * s[7]               # estimator.py, in newtons
        Tz = T0 + th
        a_m = 4 * Tz / M - G
        o = np.zeros(4)
        if observer_w is None:
            zc, vc, vzd = ax.p, ax.v, None
        else:
            ob = VerticalObserver(observer_w)
            ob.started, ob.z, ob.v, ob.d, ob._a = True, 1.0 + s[8], s[9], s[10], s[11]
            zc, vc, vzd = ob.update(ts, ax.p, ax.v, a_m)
            o = [ob.z - 1.0, ob.v, ob.d, ob._a]
        bp.reset()
        u = bp.update(0.0, (0, 0, zc), (0, 0, vc), (0, 0, 0), (0, 0, 0), Tz, (0, 0, 1.0), (0, 0, 0),
                      (0, 0, 0), vz_dot=vzd)[2] - U0
        x = Ad @ s[0:3] + Bd * u
        return np.concatenate([x, [ax.p - 1.0, ax.v, ax.a, th, u], o])
    n, h = 12, 1e-6
    J = np.column_stack([(step(h * np.eye(n)[i]) - step(-h * np.eye(n)[i])) / (2 * h) for i in range(n)])
    return np.abs(np.linalg.eigvals(J)).max()


def test_altitude_loop_is_unstable_on_the_estimators_velocity_and_stable_with_the_observer():
    """Root cause of the in-pipeline failure: k4 = 20, k5 = 100 close a ~20 rad/s velocity loop;
    the estimator's v_z (constant-jerk filter, no thrust input) lags 30 deg at 10 rad/s and
    100 deg at 20 rad/s, and the loop is unstable even without PPB (benchmark 2)."""
    for kf in ("sonar", "mocap"):
        for r in (None, 0.3, 0.04):
            assert altitude_loop_radius(r, None, kf) > 1.005, (kf, r)
    # VerticalObserver (w = 3 rad/s, the default): stable for every funnel width down to the
    # printed rho_zinf = 0.04 m, and with the true thrust gain 20 % off the model's
    assert BacksteppingGains().vz_obs_radps == 3.0
    for r in (None, 1.25, 0.3, 0.1, 0.04):
        for s in (0.8, 1.0, 1.2):
            assert altitude_loop_radius(r, 3.0, "sonar", s) < 0.995, (r, s)


def test_vertical_observer_follows_the_model_without_lag_and_estimates_the_disturbance():
    from onboard.control.backstepping import VerticalObserver
    ob = VerticalObserver(3.0)
    h, d_true = 0.005, -0.4                      # e.g. drag / thrust-gain error, m/s^2
    z, v = 1.0, 0.0
    ob.update(h, z, v, 0.0)
    worst = 0.0
    for k in range(int(10 / h)):
        t = k * h
        a_m = 2.0 * math.sin(6.0 * t)            # a 6 rad/s thrust excitation, above w
        a = a_m + d_true
        v += h * a
        z += h * v
        zo, vo, ad = ob.update(h, z, v, a_m)
        if t > 4.0:
            worst = max(worst, abs(vo - v))
    assert worst < 0.01 and ob.d == pytest.approx(d_true, abs=0.01) and ad == pytest.approx(a, abs=0.05)
    # on the ground (hold) it is re-seeded from the estimate: no wind-up of d against the floor
    ob.update(h, 0.0, 0.0, -G, hold=True)
    assert (ob.z, ob.v, ob.d) == (0.0, 0.0, 0.0)
    with pytest.raises(ValueError):
        VerticalObserver(0.0)


def test_transform_is_continued_by_its_tangent_beyond_the_margin():
    from onboard.control.backstepping import LAMBDA_MARGIN
    du, dl, R = 1.0, 0.4, 0.1
    rr = (R, 0.0, 0.0, 0.0)
    for sign, d in ((1, du), (-1, dl)):
        Lc = sign * d * (1 - LAMBDA_MARGIN)
        a = transform(Lc * R - sign * 1e-9, 0, 0, rr, du, dl)
        b = transform(Lc * R + sign * 1e-9, 0, 0, rr, du, dl)
        assert b[0] == pytest.approx(a[0], abs=1e-6) and b[1] == pytest.approx(a[1], rel=1e-5)   # C^1
        far = transform(sign * 3 * d * R, 0, 0, rr, du, dl)
        assert math.isfinite(far[0]) and far[1] == pytest.approx(b[1], rel=1e-9)   # Theta bounded
        assert far[0] == pytest.approx(S_inv(Lc, du, dl) + b[1] * (sign * 3 * d * R - Lc * R), rel=1e-9)
    # the old clamp (Lambda held at 1e-3 from the bound) gave ~50x this Theta at the edge
    assert transform(2 * du * R, 0, 0, rr, du, dl)[1] < 12 / R
    # time derivatives stay those of the continued map (finite differences, error outside)
    p = PPB_ALTITUDE_472
    e = lambda t: 1.3 * rho(t, p)[0] + 0.01 * math.sin(3 * t)
    ed = lambda t: (e(t + 1e-6) - e(t - 1e-6)) / 2e-6
    edd = lambda t: (e(t + 1e-4) - 2 * e(t) + e(t - 1e-4)) / 1e-8
    f = lambda t: transform(e(t), ed(t), edd(t), rho(t, p), p.delta_up, p.delta_low, order=2)
    for t in (1.0, 4.0):
        hh = 1e-4
        a, b, c = f(t - hh), f(t), f(t + hh)
        d = [(x2 - x0) / (2 * hh) for x0, x2 in zip(a, c)]
        assert d[0] == pytest.approx(b[9], rel=1e-4) and d[1] == pytest.approx(b[2], rel=1e-4)
        assert d[3] == pytest.approx(b[4], rel=1e-4) and d[4] == pytest.approx(b[5], rel=1e-3)


def test_funnel_start_keeps_the_printed_funnel_or_widens_it_and_restarts_on_violation():
    gains = BacksteppingGains()
    bp = BacksteppingPosition(M, G, K, B, gains, PPB_LATERAL_STABLE, PPB_ALTITUDE_472)
    hover = dict(euler=(0, 0, 0), rates=(0, 0, 0), Tz=M * G / 4, v_d=(0, 0, 0), a_d=(0, 0, 0))

    def upd(t, p, pd=(0.0, 0.0, 1.0), v=(0, 0, 0)):
        return bp.update(t, p, v, hover["euler"], hover["rates"], hover["Tz"], pd, hover["v_d"],
                         hover["a_d"])[3]
    # the thesis's initial error (-1, 1, 0.2) is inside the printed funnels: kept as printed
    tr = upd(0.0, (-1.0, 1.0, 1.2))
    assert bp.run_l is PPB_LATERAL_STABLE and bp.run_z is PPB_ALTITUDE_472
    assert tr["rho_l"] == pytest.approx(3.58) and tr["ppb_restarts_l"] == 0.0
    # a task starting outside: rho_0 raised so that |e(0)| is at lam0_max = 0.5 of its bound
    bp.reset()
    tr = upd(0.0, (3.0, 0.0, 0.0))               # e_z = -1 < -0.4 x 1.25
    assert bp.run_l.rho0_m == pytest.approx(3.0 / (0.5 * 0.7))
    assert bp.run_z.rho0_m == pytest.approx(1.0 / (0.5 * 0.4))
    assert tr["ppb_x"] == pytest.approx(0.5) and tr["ppb_z"] == pytest.approx(0.5)
    assert bp.run_z.rho_inf_m == PPB_ALTITUDE_472.rho_inf_m and (bp.restarts_l, bp.restarts_z) == (0, 0)
    assert all(math.isfinite(x) for x in upd(0.005, (3.0, 0.0, 0.0)).values())
    # mid-task: an error leaving (4.12) restarts that funnel around it (floor rho_inf)
    bp.reset()
    upd(0.0, (0.0, 0.0, 1.0))
    tr = upd(20.0, (0.0, 0.0, 1.0))
    assert tr["rho_z"] == pytest.approx(rho(20.0, PPB_ALTITUDE_472)[0])
    tr = upd(20.005, (0.0, 0.0, 1.0), pd=(0.0, 0.0, 1.3))     # setpoint jump, e_z = -0.3
    assert bp.restarts_z == 1 and tr["ppb_restarts_z"] == 1.0 and bp.restarts_l == 0
    assert bp.run_z.rho0_m == pytest.approx(0.3 / (0.5 * 0.4)) and tr["ppb_z"] == pytest.approx(0.5)
    tr = upd(21.005, (0.0, 0.0, 1.1), pd=(0.0, 0.0, 1.3))
    assert tr["rho_z"] == pytest.approx(rho(1.0, bp.run_z)[0]) and bp.restarts_z == 1

"""Backstepping attitude (4.40)-(4.47), indirect (4.38) and direct (4.55)-(4.57) adaptation, and
the chapter-4 controllers in closed loop."""

import math

import numpy as np
import pytest

from onboard.control.adaptive_attitude import (AXES, CommandFilter, abar, backstepping_T,
                                               direct_update_rate, direct_update_rate_printed,
                                               input_gains, make_ch4_gains, yaw_ls_params)
from onboard.control.base import Estimate, Reference
from onboard.control.ls_identification import CH4_LS
from onboard.control.registry import CONTROLLERS
from onboard.mixer import mix
from sitl.qball import QballParams, QballPlant, effective_inputs

NOM = QballParams()
TRUE = NOM.off_nominal(1.3)
K, B = NOM.armature_gain_N, NOM.motor_bandwidth_radps
K6, K7 = 5.0, 5.0


def fly(ctrl, ref_fn, T, p0=(0.0, 0.0, 1.0), true=TRUE, every=20):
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


def fig8(t, psi=0.3):
    w, A = 0.5, 1.0
    return Reference(p=(A * math.sin(w * t), A * math.sin(2 * w * t) / 2, 1.0),
                     v=(A * w * math.cos(w * t), A * w * math.cos(2 * w * t), 0.0),
                     a=(-A * w * w * math.sin(w * t), -2 * A * w * w * math.sin(2 * w * t), 0.0),
                     psi=psi)


def test_nominal_parameters_of_table_41():
    ab = abar(NOM)
    assert ab[0] == pytest.approx((-0.01 / (0.4 / 0.03), (0.03 - 0.04) / 0.03 / (0.4 / 0.03), 0.075))
    assert ab[1][2] == pytest.approx(0.075) and ab[1][1] == pytest.approx((0.04 - 0.03) / 0.4)
    assert input_gains(NOM)[2] == pytest.approx(4 * 4 / (120 * 0.04))   # per newton of T_psi
    assert ab[2][2] == pytest.approx(0.3)
    yp = yaw_ls_params(CH4_LS, NOM)
    assert yp.lower <= yp.theta0[2] <= yp.upper and yp.upper == pytest.approx(0.75)


def test_446_reading_gives_the_error_dynamics_447():
    """Algebraic identity on the model (4.7) with T applied: z7-dot = -k7 z7 - z6 (exact
    parameters) for our reading of (4.46); the literal k7 a3 z7 reading does not give it."""
    rng = np.random.default_rng(1)
    for _ in range(50):
        J = rng.uniform(0.02, 0.06)
        a1, a2 = rng.uniform(-0.05, 0), rng.uniform(-0.5, 0.5)
        b = 2 * 0.2 / J
        ab = (a1 / b, a2 / b, 1 / b)
        z6, w, wd, acc, f2 = rng.normal(size=5)
        T, zb7, a7d = backstepping_T(z6, w, wd, acc, f2, *ab, K6, K7)
        wdot = a1 * w + a2 * f2 + b * T                       # (4.7)
        z7, z7dot = zb7 / b, (wdot - a7d) / b                 # (4.44)
        assert z7dot == pytest.approx(-K7 * z7 - z6, rel=1e-9, abs=1e-12)
        T_lit = T + K7 * ab[2] * zb7 - K7 * ab[2] * (ab[2] * zb7)   # k7 a3hat z7, z7 = b^-1 zbar7
        z7dot_lit = (a1 * w + a2 * f2 + b * T_lit - a7d) / b
        assert abs(z7dot_lit - (-K7 * z7 - z6)) > 1e-6 * (1 + abs(z7dot_lit))


def _direct_run(printed: bool, T=10.0, h=1e-3, gamma=2.0):
    """Ideal single axis (T applied instantly), theta-hat wrong by 50 %: V of (4.55)."""
    J, a1, a2 = 0.039, -0.02, 0.0
    b = 0.4 / J
    truth = np.array([a1 / b, a2 / b, 1 / b])
    th = truth * np.array([3.0, 1.0, 0.5])
    phi, w = 0.1, 0.0
    Vs = []
    law = direct_update_rate_printed if printed else direct_update_rate
    for k in range(int(T / h)):
        if len(Vs) > 1 and not Vs[-1] < 1e6 * Vs[0]:
            break                                         # diverged (printed sign)
        t = k * h
        pd, pdd, pddd = 0.3 * math.sin(t), 0.3 * math.cos(t), -0.3 * math.sin(t)
        z6 = phi - pd
        Tq, zb7, a7d = backstepping_T(z6, w, pdd, pddd, 0.0, *th, K6, K7)
        z7 = zb7 / b
        tt = th - truth
        Vs.append(0.5 * z6 * z6 + 0.5 * b * z7 * z7 + 0.5 / gamma * float(tt @ tt))
        th = th + h * np.array(law(w, 0.0, zb7, a7d, gamma))
        wdot = a1 * w + b * Tq
        phi, w = phi + h * w, w + h * wdot
    return np.array(Vs), abs(z6)


def test_direct_law_sign_457():
    V, e = _direct_run(printed=False)
    assert np.all(np.diff(V) <= 1e-9 * V[0])         # (4.58): V-dot <= 0
    assert e < 0.01
    Vp, _ = _direct_run(printed=True)
    assert np.any(np.diff(Vp) > 1e-6 * Vp[0])        # printed sign: V grows somewhere
    assert direct_update_rate_printed(1, 2, 3, 4, 0.5) == tuple(-v for v in direct_update_rate(1, 2, 3, 4, 0.5))


def test_command_filter_derivatives_and_yaw_wrap():
    f = CommandFilter(40.0)
    out = [f.update(0.2 if k > 0 else 0.0, 0.005) for k in range(400)]
    assert out[-1][0] == pytest.approx(0.2, abs=1e-6)
    x = np.array([o[0] for o in out])
    xd = np.array([o[1] for o in out])
    xdd = np.array([o[2] for o in out])
    assert np.allclose(np.gradient(x, 0.005)[5:-5], xd[5:-5], atol=0.05 * np.abs(xd).max())
    assert np.allclose(np.gradient(xd, 0.005)[5:-5], xdd[5:-5], atol=0.05 * np.abs(xdd).max())
    y = CommandFilter(40.0, angle=True)
    y.update(3.1, 0.005)
    for _ in range(200):
        a, _, _ = y.update(-3.1, 0.005)       # short way through pi, not back through 0
    assert abs(abs(a) - 3.1) < 1e-3 and all(abs(y.update(-3.1, 0.005)[0]) > 3.0 for _ in range(5))


@pytest.mark.parametrize("axis", [0, 1, 2])
@pytest.mark.parametrize("scale", [1.0, 1.3])
def test_linearised_attitude_loop_with_motor_lag_is_stable(axis, scale):
    """phi'' = d phi' + b_i T, T' = -b T + b T_cmd (u = T_cmd/K), T_cmd from (4.46), nominal abar."""
    true = NOM.off_nominal(scale)
    bi = input_gains(true)[axis]
    d = true.rot_drag_1ps[axis]
    a1, a2, a3 = abar(NOM)[axis]
    c = [backstepping_T(*v, 0.0, a1, a2, a3, K6, K7)[0] for v in
         ((1, 0, 0, 0), (0, 1, 0, 0))]       # coefficients on z6 (= phi) and w
    A = np.array([[0, 1, 0], [0, d, bi], [B * c[0], B * c[1], -B]])
    assert np.linalg.eigvals(A).real.max() < -0.5


def test_ppb_indirect_identifies_inertia_and_tracks():
    c = CONTROLLERS["ppb_indirect"][1](NOM)
    log = fly(c, fig8, 40.0)
    t, s, cmd, r = log[-1]
    truth = abar(TRUE)
    for ax in ("phi", "theta"):
        assert cmd.terms[f"a3_{ax}"] == pytest.approx(truth[AXES.index(ax)][2], rel=0.05)
        # the drag parameter is weakly excited (and biased by the unmodelled gyroscopic and
        # translational coupling): it only has to leave theta0 = -0.75 for the true ~-0.001
        assert cmd.terms[f"a1_{ax}"] == pytest.approx(truth[AXES.index(ax)][0], abs=0.02)
    assert max(math.dist(x[1]["p"], x[3].p) for x in log if x[0] > 30) < 0.05
    assert max(max(x[2].terms["ppb_x"], x[2].terms["ppb_y"], x[2].terms["ppb_z"]) for x in log) < 1
    assert abs(s["euler"][2] - 0.3) < 0.02


def test_ppb_direct_tracks_and_keeps_theta3_in_bounds():
    c = CONTROLLERS["ppb_direct"][1](NOM, {"att.gamma": 1.0})
    log = fly(c, fig8, 30.0)
    assert max(math.dist(x[1]["p"], x[3].p) for x in log if x[0] > 20) < 0.05
    for _, _, cmd, _ in log:
        for ax in ("phi", "theta"):
            assert CH4_LS.lower <= cmd.terms[f"a3_{ax}"] <= CH4_LS.upper
    # it adapted (the gradient law moved theta-hat from the nominal start)
    assert cmd.terms["a3_phi"] != pytest.approx(abar(NOM)[0][2], rel=1e-3)


def test_registration_and_overrides():
    assert {n: CONTROLLERS[n][0] for n in ("ppb_indirect", "ppb_direct", "benchmark2", "benchmark3")} == \
        {"ppb_indirect": 3, "ppb_direct": 4, "benchmark2": 5, "benchmark3": 6}
    c = CONTROLLERS["benchmark2"][1](NOM, {"pos.k1": 0.2, "att.k6": 4.0})
    assert c.g.pos.k1 == 0.2 and c.g.att.k6 == 4.0 and c.name == "benchmark2"
    g = make_ch4_gains({"att.gamma": 0.3})
    assert g.att.gamma == 0.3 and g.pos.k2 == 0.4


def test_unknown_gain_is_refused_by_name():
    with pytest.raises(ValueError, match="k1"):
        CONTROLLERS["benchmark2"][1](NOM, {"k1": 0.2})


def test_vertical_observer_feeds_the_altitude_law_and_is_held_on_the_ground():
    """Chapter4Controller passes p_z, v_z, v_z-dot of backstepping.VerticalObserver to the
    position law (docs/controllers.md, "Chapter 4 in the real pipeline"); 0 switches it off."""
    c = CONTROLLERS["benchmark3"][1](NOM)
    hover = NOM.hover_pwm
    est = Estimate(t=0.0, p=(0, 0, 1.0), v=(0, 0, 0.3), thrust_z=hover, on_ground=False)
    cmd = c.update(est, Reference(p=(0, 0, 1.0)))
    assert cmd.terms["z_obs"] == 1.0 and cmd.terms["vz_obs"] == 0.3       # seeded from the estimate
    # a noisy estimated velocity moves the observer's only through the slow correction
    for k in range(1, 11):
        est = Estimate(t=0.005 * k, p=(0, 0, 1.0 + 0.0015 * k), v=(0, 0, 0.3 + (-1) ** k * 0.2),
                       thrust_z=hover, on_ground=False)
        cmd = c.update(est, Reference(p=(0, 0, 1.0)))
    assert abs(cmd.terms["vz_obs"] - 0.3) < 0.01
    # on the ground it follows the estimate (no disturbance wind-up against the floor)
    g = CONTROLLERS["benchmark3"][1](NOM)
    for k in range(50):
        cmd = g.update(Estimate(t=0.005 * k, p=(0, 0, 0.0), thrust_z=0.004, on_ground=True),
                       Reference(p=(0, 0, 0.0)))
    assert cmd.terms["z_obs"] == 0.0 and cmd.terms["vz_obs"] == 0.0 and cmd.terms["dz_obs"] == 0.0
    off = CONTROLLERS["benchmark3"][1](NOM, gains={"pos.vz_obs_radps": 0.0})
    assert off.vobs is None and "z_obs" not in off.update(est, Reference(p=(0, 0, 1.0))).terms

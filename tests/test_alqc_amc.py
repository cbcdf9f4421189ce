"""Chapter 5: (5.10) LQR, Table 5.1, the gain table of ALQC, AMC bumps/mixing/(5.50), flights."""

import math

import numpy as np
import pytest

from onboard.control.alqc import (FLY_Q, TABLE51_Q, TABLE_5_1, THESIS_Q, THESIS_R, ALQCController,
                                  Chapter5Gains, GainTable, attitude_model, lqr_gain)
from onboard.control.amc import (BUMP_A_583, BUMP_B_583, SUBSETS_583, AMCController, AMCDesign,
                                 MixingStabilityError, bump, closed_loop_poly, hurwitz_matrix,
                                 is_hurwitz, mixing_weights, segment_eigs)
from onboard.control.base import Estimate, Reference
from onboard.control.ls_identification import CH5_LS
from onboard.control.registry import CONTROLLERS
from onboard.mixer import mix
from sitl.qball import QballParams, QballPlant, effective_inputs

NOM = QballParams()
TRUE = NOM.off_nominal(1.3)
SK, B, G = 2 * 0.2 * 120.0, 15.0, 9.81
MIDS = [0.5 * (lo + hi) for lo, hi in SUBSETS_583]


def fly(ctrl, ref_fn, T, p0=(0.0, 0.0, 1.0), true=TRUE, every=20):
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


# --- Table 5.1 and the stated weights ----------------------------------------------------------

def test_table_51_is_not_reproduced_by_the_stated_weights():
    comp = np.array([lqr_gain(th, THESIS_Q, THESIS_R, SK, B, "varsigma") for th in MIDS])
    tab = np.array(TABLE_5_1)
    print("\ncandidate  computed K (Q=diag(150,0,20000,25), R=30000, (5.10))   printed Table 5.1")
    for h, (c, t) in enumerate(zip(comp, tab), 1):
        print(f"  {h:2d} th={MIDS[h - 1]:5.1f}  {np.array2string(c, precision=5)}  {t}")
    # k1 = sqrt(Q11/R) for every theta (integral state), printed 0.018257 = sqrt(10/R)
    assert np.allclose(comp[:, 0], math.sqrt(150 / 30000), rtol=1e-8)
    assert math.isclose(tab[0, 0], math.sqrt(10 / 30000), rel_tol=1e-6)
    assert np.all(np.abs(comp - tab) / tab > 0.5)           # no entry within 50 %
    # and the gains do satisfy the ARE they come from
    A, Bm = attitude_model(33.0, SK, B, "varsigma")
    k = lqr_gain(33.0, THESIS_Q, THESIS_R, SK, B, "varsigma")
    assert np.all(np.linalg.eigvals(A - Bm @ k[None, :]).real < 0)


def test_table_51_is_reproduced_by_q51_on_the_thrust_state_realisation_at_the_bump_centres():
    """Q = diag(10, 100, 0, 22000), R = 30000 on x = [int e, e, phi-dot, T/K] (x4 = T/K, B =
    [0,0,0,b]') at theta^h = a^h (5, 12, ..., 75) gives every printed gain to 1e-7. So the
    thesis computed Table 5.1 with these weights, on the thrust state, at the bump centres."""
    comp = np.array([lqr_gain(a, TABLE51_Q, THESIS_R, SK, B, "tau") for a in BUMP_A_583])
    rel = np.abs(comp / np.array(TABLE_5_1) - 1.0)
    print(f"\nTable 5.1 vs LQR(Q = diag{TABLE51_Q}, tau realisation, theta = a^h): max rel. err {rel.max():.1e}")
    assert rel.max() < 1e-6
    # at the (5.39) midpoints only Omega^1 (7.5) and Omega^11 (73.5) differ
    mid = np.array([lqr_gain(m, TABLE51_Q, THESIS_R, SK, B, "tau") for m in MIDS])
    rel_mid = np.abs(mid / np.array(TABLE_5_1) - 1.0).max(axis=1)
    assert rel_mid[0] > 0.05 and rel_mid[-1] > 0.005 and rel_mid[1:-1].max() < 1e-6
    # and not on (5.10) as printed (varsigma state)
    with pytest.raises(Exception):
        bad = [lqr_gain(a, TABLE51_Q, THESIS_R, SK, B, "varsigma") for a in BUMP_A_583]
        assert np.abs(np.array(bad) / np.array(TABLE_5_1) - 1.0).max() < 1e-3


def cascade_max_re(K, th_design, th_true, realization, kp=0.7, kd=0.4, T=0.05):
    """x axis: p'' = g theta, (5.10) on the true theta with K designed at theta-hat, (5.15) PD."""
    n = 7   # p v xi ang rate tau lpf
    A = np.zeros((n, n))
    I = np.eye(n)
    A[0, 1], A[1, 3] = 1, G
    A[6, 1], A[6, 6] = -1 / T, -1 / T
    ang_d = -kp * I[0] + kd * I[6]
    e = I[3] - ang_d
    A[2] = e
    A[3, 4] = 1
    A[4, 5] = SK * th_true
    A[5, 5] = -B
    x4 = I[5] if realization == "tau" else SK * th_design * I[5]   # varsigma from theta-hat
    A[5] += B * -(K[0] * I[2] + K[1] * e + K[2] * I[4] + K[3] * x4)
    return np.linalg.eigvals(A).real.max()


def test_stated_weights_give_a_slow_attitude_loop_that_the_pd_destabilises():
    for th in (5, 25.6, 77):
        A, Bm = attitude_model(th, SK, B, "varsigma")
        k = lqr_gain(th, THESIS_Q, THESIS_R, SK, B, "varsigma")
        poles = np.linalg.eigvals(A - Bm @ k[None, :])
        assert poles.real.max() > -0.3                       # dominant ~ -0.21 +- 0.21j
        assert cascade_max_re(k, th, th, "varsigma") > 0.3   # PD (0.7, 0.4) on top: unstable
        assert cascade_max_re(k, th, th, "varsigma", kp=0.02, kd=0.05) > 0   # even tiny gains


def test_flight_weights_are_stable_in_cascade():
    grid = [5, 10, 20, 25.6, 35, 49, 63, 77]
    for th in grid:
        k = lqr_gain(th, FLY_Q, THESIS_R, SK, B, "tau")
        A, Bm = attitude_model(th, SK, B, "tau")
        assert np.linalg.eigvals(A - Bm @ k[None, :]).real.max() < 0
        assert cascade_max_re(k, th, th, "tau") < -0.05
        for th_hat in [g for g in grid if g <= th]:          # LS starts at the lower bound 5
            kh = lqr_gain(th_hat, FLY_Q, THESIS_R, SK, B, "tau")
            assert cascade_max_re(kh, th_hat, th, "tau") < 0
    # the fly weights are the printed diagonal with the e / phi-dot entries exchanged
    assert FLY_Q == (THESIS_Q[0], THESIS_Q[2], THESIS_Q[1], THESIS_Q[3])


def test_table_51_design_with_the_printed_pd_is_unstable_and_the_pd_used_is_stable():
    """Linearised cascade (small-angle (5.1)-(5.2), (5.15) with its LPF, attitude loop on the
    true theta with K designed at theta-hat, motor lag)."""
    K = lambda th: lqr_gain(th, TABLE51_Q, THESIS_R, SK, B, "tau")
    # the thesis's own pair: unstable at the true theta* = 33.3 of 5.8 (matched), and more so
    # while theta-hat = 5 (the LS start), and for every heavier vehicle
    assert cascade_max_re(K(33.3), 33.3, 33.3, "tau") > 0.02
    assert cascade_max_re(K(5.0), 5.0, 33.3, "tau") > 0.2
    assert all(cascade_max_re(K(th), th, th, "tau") > 0 for th in (5, 12, 19, 26))
    # used: the chapter-3 PD (0.2, 0.25): stable for every theta-hat in [5, 77] (under- and
    # over-estimates) on every vehicle with J within -23 % / +30 % of nominal
    g = Chapter5Gains()
    assert (g.pos.kp_rad_per_m, g.pos.kd_rad_s_per_m) == (0.2, 0.25)
    worst = max(cascade_max_re(K(h), h, th, "tau", kp=0.2, kd=0.25)
                for th in (25.6, 27.8, 30.3, 33.3, 43.3) for h in np.linspace(5, 77, 13))
    print(f"\nPD (0.2, 0.25) on the Table 5.1 loop: slowest cascade mode {worst:.3f} 1/s")
    assert worst < -0.15
    # while the printed PD fails somewhere in that set
    assert max(cascade_max_re(K(h), h, 33.3, "tau") for h in np.linspace(5, 77, 13)) > 0.2


@pytest.mark.parametrize("design", ["table51", "fly", "thesis"])
def test_gain_table_matches_scipy_over_the_range(design):
    g = Chapter5Gains(design=design)
    tab = GainTable(5.0, 77.0, g.Q, g.R, SK, B, g.realization, step=g.table_step)
    worst = 0.0
    for th in np.linspace(5.0, 77.0, 577):
        ref = lqr_gain(th, g.Q, g.R, SK, B, g.realization)
        worst = max(worst, float(np.max(np.abs(np.array(tab(th)) - ref) / np.abs(ref))))
    print(f"\nALQC gain table ({design}): max relative error vs scipy over [5, 77] = {worst:.2e}")
    assert worst < 1e-5
    assert tab(1.0) == tab(5.0) and tab(100.0) == tab(77.0)   # clamped outside the bounds


# --- AMC -----------------------------------------------------------------------------------------

def test_bumps_and_mixing_weights():
    assert bump(12.0, 12.0, 5.0) == pytest.approx(math.exp(-1))
    assert bump(17.0, 12.0, 5.0) == 0.0 and bump(6.99, 12.0, 5.0) == 0.0
    assert [a - BUMP_B_583 for a in BUMP_A_583[1:]] == [lo for lo, _ in SUBSETS_583[1:]]
    a, b = BUMP_A_583, [BUMP_B_583] * len(BUMP_A_583)
    prev = None
    for th in np.linspace(5.0, 77.0, 2001):
        k = mixing_weights(th, a, b, SUBSETS_583)
        assert sum(k) == pytest.approx(1.0)
        nz = [i for i, v in enumerate(k) if v > 0]
        assert 1 <= len(nz) <= 2 and (len(nz) == 1 or nz[1] == nz[0] + 1)   # (5.44)-(5.45)
        for i in nz:
            lo, hi = SUBSETS_583[i]
            assert lo <= th <= hi                                            # kappa = 0 outside
        if prev is not None:
            assert max(abs(x - y) for x, y in zip(k, prev)) < 0.05           # smooth blending
        prev = k


def test_hurwitz_matrix_and_bialas_segment_test():
    c = np.poly([-1, -2, -3, -4])
    H = hurwitz_matrix(c)
    assert np.allclose(H, [[c[1], c[3], 0, 0], [c[0], c[2], c[4], 0], [0, c[1], c[3], 0],
                           [0, c[0], c[2], c[4]]])
    assert all(np.linalg.det(H[:k, :k]) > 0 for k in range(1, 5))
    assert not all(np.linalg.det(hurwitz_matrix(np.poly([1, -2, -3, -4]))[:k, :k]) > 0 for k in range(1, 5))
    # two Hurwitz quartics whose segment leaves the Hurwitz set (found by search)
    c0 = np.array([1.0, 18.82295505, 3.55141374, 19.21854192, 0.44830436])
    c1 = np.array([1.0, 3.20070859, 10.8250622, 5.41857588, 14.58666765])
    assert is_hurwitz(c0) and is_hurwitz(c1) and not is_hurwitz(0.04 * c0 + 0.96 * c1)
    ev = segment_eigs(c0, c1)
    assert any(abs(e.imag) < 1e-9 and e.real < 0 for e in ev)
    ev2 = segment_eigs(np.poly([-1, -2, -3, -4]), np.poly([-1.1, -2, -3.2, -4]))
    assert all(abs(e.imag) < 1e-9 and e.real > 0 for e in ev2)


def test_amc_design_passes_550_and_candidates_are_table_51():
    d = AMCDesign(NOM, Chapter5Gains())
    assert d.theta_o == [float(a) for a in BUMP_A_583]
    assert np.abs(np.array(d.K) / np.array(TABLE_5_1) - 1).max() < 1e-6     # the printed table
    assert len(d.report) == 5 * (len(SUBSETS_583) - 1)
    assert all(r.bialas_ok and r.all_real_positive for r in d.report)     # eig(W) in (0, inf)
    K, kap = d.gain(33.0)                 # inside Omega^5 only -> K^5
    assert kap[4] == 1.0 and np.allclose(K, d.K[4])
    K, kap = d.gain(16.0)                 # overlap of Omega^2 and Omega^3 -> convex combination
    assert 0 < kap[1] < 1 and kap[1] + kap[2] == pytest.approx(1.0)
    assert np.allclose(K, kap[1] * np.array(d.K[1]) + kap[2] * np.array(d.K[2]))
    # (5.39)'s midpoints are available and also pass; so do the former and the printed weights
    dm = AMCDesign(NOM, Chapter5Gains(), design_at="midpoints")
    assert dm.theta_o == MIDS and all(r.bialas_ok for r in dm.report)
    for h, th in enumerate(MIDS):
        assert np.allclose(dm.K[h], lqr_gain(th, TABLE51_Q, THESIS_R, SK, B, "tau"))
    assert all(r.bialas_ok and r.all_real_positive for r in AMCDesign(NOM, Chapter5Gains(design="fly")).report)
    dt = AMCDesign(NOM, Chapter5Gains(design="thesis"))
    assert all(r.bialas_ok for r in dt.report)
    with pytest.raises(ValueError):
        AMCDesign(NOM, Chapter5Gains(), design_at="centre")


def test_a_candidate_set_that_fails_550_is_refused_naming_the_pair():
    # LQR candidates on (5.10) always passed (generous gain margins), so build two stabilising
    # gains whose closed-loop polynomials at theta = 20 are the Hurwitz pair above with roots
    # scaled by 6: each is Hurwitz, their segment is not.
    c0 = np.array([1.0, 18.82295505, 3.55141374, 19.21854192, 0.44830436])
    c1 = np.array([1.0, 3.20070859, 10.8250622, 5.41857588, 14.58666765])
    th, k = 20.0, 6.0

    def gains_for(c):   # tau realisation: s^4 + b(1+K4) s^3 + g K3 s^2 + g K2 s + g K1, g = b sK th
        a = c * k ** np.arange(5)
        g = B * SK * th
        return [a[4] / g, a[3] / g, a[2] / g, a[1] / B - 1.0]
    bad = [gains_for(c0), gains_for(c1)]
    assert all(is_hurwitz(closed_loop_poly(th, kk, SK, B, "tau")) for kk in bad)
    with pytest.raises(MixingStabilityError) as ei:
        AMCDesign(NOM, Chapter5Gains(), subsets=((5, 20), (20, 30)), bump_a=(12, 25), bump_b=8,
                  candidate_gains=bad)
    assert ei.value.pair == (1, 2) and "(1, 2)" in str(ei.value)
    with pytest.raises(MixingStabilityError):   # subsets that do not overlap
        AMCDesign(NOM, Chapter5Gains(), subsets=((5, 10), (12, 20)), bump_a=(7, 16), bump_b=5)


def test_table_51_gains_destabilise_510_but_not_the_thrust_state_realisation():
    """The printed candidates are unstable on (5.10) as printed (varsigma state) but stable,
    and mixing-stable, on the T/K realisation we fly (evidence the thesis used that state)."""
    with pytest.raises(MixingStabilityError) as ei:
        AMCDesign(NOM, Chapter5Gains(design="thesis"), candidate_gains=TABLE_5_1)
    assert ei.value.pair == (1, 2) and "alone is not Hurwitz" in str(ei.value)
    d = AMCDesign(NOM, Chapter5Gains(), candidate_gains=TABLE_5_1)
    assert all(r.bialas_ok for r in d.report)
    # ... yet with the (5.15) PD (0.7, 0.4) on top, matched at theta* = 25.6, still unstable
    assert cascade_max_re(np.array(TABLE_5_1[3]), 26.0, 25.6, "tau") > 0


# --- flights ------------------------------------------------------------------------------------

def _step(t):
    return Reference(p=(1.0, 0.5, 1.5), psi=0.3) if t > 1 else Reference(p=(0.0, 0.0, 1.0))


@pytest.mark.parametrize("name", ["alqc", "amc"])
def test_flights(name):
    # the plant starts in a steady hover, so the identifier's filters at rest are exact from
    # t = 0 and the warm-up (meant for starts mid-motion and ground contacts) is not needed;
    # with it, the step at 1 s falls in the warm-up and theta-hat learns from its tail only
    c = CONTROLLERS[name][1](NOM, {"ls_warmup_s": 0.0})
    log = fly(c, _step, 20.0)
    t, s, cmd, r = log[-1]
    assert math.dist(s["p"], r.p) < 0.02
    assert abs(s["euler"][2] - 0.3) < 0.01
    th = [x[2].terms["th_phi"] for x in log] + [x[2].terms["th_theta"] for x in log]
    assert min(th) >= CH5_LS.lower and max(th) <= CH5_LS.upper
    assert abs(cmd.terms["th_theta"] - 25.6) < 0.05 * 25.6    # from 5 to theta* = 25.6
    assert abs(cmd.terms["th_phi"] - 25.6) < 0.05 * 25.6
    if name == "amc":
        kap = [v for k, v in cmd.terms.items() if k.startswith("kappa_phi_")]
        assert len(kap) == 11 and sum(kap) == pytest.approx(1.0)


def test_fourth_state_from_the_actuator_model_is_the_true_thrust_state():
    """x4 = T/K from the applied input through (2.4) (``x4_source="model"``): exact up to the
    initialisation; the estimator's T/K (Kalman state) is not used by default."""
    c2 = ALQCController(NOM)
    assert c2.g.x4_source == "model" and c2.g.design == "table51"
    worst = 0.0
    plant = QballPlant([TRUE])
    plant.set_state(0, p=(0, 0, 1.0), hover=True)
    u_prev = (0.0, 0.0, 0.0, 0.0)
    for k in range(1000):
        s = plant.state(0)
        est = Estimate(t=k * 0.005, p=s["p"], v=s["v"], euler=s["euler"], rates=s["w"],
                       thrust_att=(0.0, 0.0, 0.0), thrust_z=s["T_z"] / 120.0, u_prev=u_prev,
                       on_ground=False)
        cmd = c2.update(est, _step(k * 0.005))
        worst = max(worst, abs(c2.roll.tau_m - s["T_att"][0] / 120.0))
        pwm, _ = mix(cmd.u)
        u_prev = effective_inputs(pwm)
        plant.step([pwm], 0.005)
    assert worst < 1e-9          # T/K is reconstructed exactly while the estimate says 0


def test_registration():
    assert CONTROLLERS["alqc"][0] == 7 and CONTROLLERS["amc"][0] == 8
    c = CONTROLLERS["alqc"][1](NOM, {"design": "thesis", "pos.kp_rad_per_m": 0.1})
    assert c.g.Q == THESIS_Q and c.g.pos.kp_rad_per_m == 0.1
    assert isinstance(CONTROLLERS["amc"][1](NOM), AMCController)
    assert isinstance(CONTROLLERS["alqc"][1](NOM), ALQCController)
    for bad in ({"design": "nope"}, {"x4_source": "kf"}):
        for name in ("alqc", "amc"):
            with pytest.raises(ValueError):
                CONTROLLERS[name][1](NOM, bad)

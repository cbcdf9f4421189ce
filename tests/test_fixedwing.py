"""Chapter 6: the fixed-wing plant (2.26)/(2.33), the LQT (6.10)-(6.20), (6.9), (6.7)-(6.8)."""

import math

import numpy as np
import pytest

from onboard.control.fixedwing_lqt import (PRINTED_P, VMAX_BY_ROLE, FixedWingEstimate,
                                           FixedWingLQT, FixedWingLQTGains, FixedWingReference,
                                           first_follower_target, follower_target, heading_error,
                                           lqt_gains_2, lqt_riccati_2, model_matrices,
                                           ordinary_follower_target, reference_heading)
from onboard.control.lqt import LQTDesign, are_residual
from sitl.fixedwing import FixedWingParams, FixedWingPlant, limit_command

ALPHA, Q, R = 100.0, 200.0, 1.0
H = 0.005


def test_printed_P_does_not_satisfy_the_are_and_the_computed_one_does():
    A, B, C = (np.array(m) for m in model_matrices(ALPHA))
    P1, P2, P3 = lqt_riccati_2(ALPHA, Q, R)
    P = np.array([[P1, P2], [P2, P3]])
    d = LQTDesign(A, B, C, [[Q]], [[R]])
    assert np.allclose(P, d.P, rtol=1e-10)
    assert np.abs(are_residual(P, A, B, C, [[Q]], [[R]])).max() < 1e-9
    Pp = np.array(PRINTED_P)
    assert np.abs(are_residual(Pp, A, B, C, [[Q]], [[R]])).max() > 1e4       # (6.10) violated
    assert math.isclose(P2, math.sqrt(Q * R) / ALPHA, rel_tol=1e-12)        # 0.1414, not 1.4142
    assert math.isclose(Pp[0, 1], math.sqrt(Q * R / ALPHA), rel_tol=1e-4)
    # the printed P3, P1 follow from the wrong P2 through (6.13c), (6.13b)
    P3w = (R / ALPHA) * (math.sqrt(1 + 2 * Pp[0, 1] / R) - 1)
    assert math.isclose(P3w, Pp[1, 1], rel_tol=0.01)
    assert math.isclose(ALPHA * Pp[0, 1] + ALPHA ** 2 * Pp[0, 1] * P3w / R, Pp[0, 0], rel_tol=1e-3)
    # g-bar = [P1, P2] z (6.14)/(6.18 structure) and K_z = K1
    assert np.allclose(d.M[:, 0], [P1, P2], rtol=1e-9)
    k1, k2 = lqt_gains_2(ALPHA, Q, R)
    assert np.allclose(d.K, [[k1, k2]]) and math.isclose(d.Kz[0, 0], k1, rel_tol=1e-9)
    assert math.isclose((ALPHA + P3 * ALPHA ** 2 / R) * (R * Q) / (P2 * ALPHA ** 2), P1, rel_tol=1e-12)


def test_notation_61_equals_610_with_alpha_one_over_alpha_v():
    p = FixedWingParams()
    A61 = np.array([[0, 1], [0, -1 / p.alpha_v_s]])
    B61 = np.array([[0], [1 / p.alpha_v_s]])
    A, B, _ = model_matrices(1 / p.alpha_v_s)
    assert np.allclose(A61, A) and np.allclose(B61, B)
    assert math.isclose(1 / p.alpha_v_s, ALPHA) and math.isclose(1 / p.alpha_w_s, ALPHA)


def test_plant_kinematics_lags_altitude_and_limits():
    p = FixedWingParams()
    pl = FixedWingPlant(p)
    pl.set_state(p=(0, 0, 50), v=6.0, psi=0.3)
    for _ in range(400):
        pl.step((6.0, 0.0, 50.0), H)
    s = pl.state()
    assert s["p"][0] == pytest.approx(12 * math.cos(0.3), abs=1e-9)
    assert s["p"][1] == pytest.approx(12 * math.sin(0.3), abs=1e-9)
    # speed lag: first order with alpha_v
    pl = FixedWingPlant(FixedWingParams(alpha_v_s=0.5))
    pl.set_state(v=5.0)
    for _ in range(100):
        pl.step((7.0, 0.0, 0.0), H)
    assert pl.state()["v"] == pytest.approx(7 - 2 * math.exp(-0.5 / 0.5), rel=1e-6)
    # steady turn: radius v/w
    pl = FixedWingPlant(p)
    pl.set_state(v=6.0, w=0.5)
    xs, ys = [], []
    for _ in range(int(2 * math.pi / 0.5 / H)):
        pl.step((6.0, 0.5, 0.0), H)
        xs.append(pl.state()["p"][0])
        ys.append(pl.state()["p"][1])
    assert (max(ys) - min(ys)) / 2 == pytest.approx(6.0 / 0.5, rel=1e-3)
    # altitude (2.33) settles to p_zc
    pl = FixedWingPlant(p)
    pl.set_state(p=(0, 0, 0))
    for _ in range(int(30 / H)):
        pl.step((5.0, 0.0, 10.0), H)
    assert pl.state()["p"][2] == pytest.approx(10.0, abs=1e-3)
    # Table 6.1 limits and NaN handling
    assert limit_command((20.0, 3.0, 1.0), p) == (7.0, 1.2, 1.0)
    assert limit_command((1.0, -3.0, 1.0), FixedWingParams.for_role("ordinary")) == (5.0, -1.2, 1.0)
    assert FixedWingParams.for_role("first").v_max_mps == 7.5 == VMAX_BY_ROLE["first"]
    pl.step((float("nan"), float("inf"), float("nan")), H)
    assert all(math.isfinite(v) for v in pl.x)
    assert pl.state()["u"][0] == 5.0


def test_heading_generator_and_error_wrap():
    assert reference_heading((-1, -1), (0, 0)) == pytest.approx(-3 * math.pi / 4)   # atan2 quadrant
    assert reference_heading((-1, 1), (0, 0)) == pytest.approx(3 * math.pi / 4)
    assert heading_error(3.1, -3.1) == pytest.approx(6.2 - 2 * math.pi)             # short way
    assert abs(heading_error(-3.1, 3.1)) < 0.1


def test_formation_rules_give_the_thesis_triangle():
    p1 = (10.0, 20.0)
    R12 = (-50.0, -50 * math.sqrt(3))
    R13 = (50.0, -50 * math.sqrt(3))
    R23 = (100.0, 0.0)
    p2 = first_follower_target(p1, R12)                    # (6.7)
    p3 = ordinary_follower_target(p1, R13, p2, R23)        # (6.8)
    assert math.dist(p1, p2) == pytest.approx(100) and math.dist(p1, p3) == pytest.approx(100)
    assert math.dist(p2, p3) == pytest.approx(100)
    # (6.8) averages the two neighbour rules
    assert follower_target([((0, 0), (1, 0)), ((2, 0), (1, 2))]) == (2.0, 1.0)
    with pytest.raises(ValueError):
        follower_target([])


def run(ref_fn, T, x0, params=FixedWingParams(), gains=None):
    pl = FixedWingPlant(params)
    pl.set_state(**x0)
    c = FixedWingLQT(gains)
    log = []
    for k in range(int(T / H)):
        t = k * H
        s = pl.state()
        cmd = c.update(FixedWingEstimate(t, s["p"], s["v"], s["psi"], s["w"]), ref_fn(t))
        assert 5.0 <= cmd.v_c <= c.g.v_max_mps and abs(cmd.w_c) <= 1.2
        pl.step((cmd.v_c, cmd.w_c, cmd.p_zc), H)
        if k % 20 == 0:
            log.append((t, s, ref_fn(t), cmd))
    return log


def test_tracks_a_straight_line():
    log = run(lambda t: FixedWingReference(p=(6.0 * t, 20.0), z=100.0), 40.0,
              dict(p=(-10.0, 0.0, 100.0), psi=math.pi / 2))
    k1, k2 = lqt_gains_2(ALPHA, Q, R)
    lag = 6.0 * (1 + k2) / k1            # steady along-track lag of the g-bar LQT (z-dot ignored)
    for t, s, r, cmd in log:
        if t > 25:                                                   # after the catch-up at v_max
            assert abs(s["p"][1] - 20.0) < 0.01                     # cross-track
            assert r.p[0] - s["p"][0] == pytest.approx(lag, rel=0.02)
            assert s["v"] == pytest.approx(6.0, rel=1e-3)
    assert log[-1][1]["p"][2] == pytest.approx(100.0)


def test_tracks_a_turn_and_the_design_alpha_must_match_the_autopilot():
    circ = lambda t: FixedWingReference(p=(60 * math.cos(0.1 * t), 60 * math.sin(0.1 * t)), z=100.0)
    x0 = dict(p=(50.0, -10.0, 100.0), psi=math.pi / 2)

    def steady(log, t0=30):
        return max(math.hypot(s["p"][0] - r.p[0], s["p"][1] - r.p[1]) for t, s, r, _ in log if t > t0)
    log = run(circ, 60.0, x0)
    assert steady(log) < 0.6                         # lag ~0.48 m on the 60 m circle
    assert max(abs(c.terms["e_psi"]) for *_, c in log) <= math.pi
    # a slower turn-rate loop (alpha_w = 0.3 s) under the alpha = 100 design: the heading loop
    # chatters between the +-1.2 rad/s limits (weaving) ...
    slow = FixedWingParams(alpha_v_s=0.3, alpha_w_s=0.3)
    log = run(circ, 60.0, x0, slow)
    assert sum(abs(c.w_c) == 1.2 for t, *_, c in log if t > 30) > 0.5 * sum(1 for x in log if x[0] > 30)
    # ... while the same LQT designed with alpha = 1/alpha_w tracks smoothly
    log = run(circ, 60.0, x0, slow, FixedWingLQTGains(alpha=1 / 0.3))
    assert steady(log) < 1.5
    assert all(abs(c.w_c) < 1.2 for t, *_, c in log if t > 30)


def test_formation_of_three_follows_the_leader():
    R12 = (-50.0, -50 * math.sqrt(3))
    R13, R23 = (50.0, -50 * math.sqrt(3)), (100.0, 0.0)
    roles = ("leader", "first", "ordinary")
    pls = [FixedWingPlant(FixedWingParams.for_role(r)) for r in roles]
    for pl, p0 in zip(pls, ((-0.5, 0.1), (-10.0, -60.0), (50.0, -30.0))):   # 6.6.2
        pl.set_state(p=(p0[0], p0[1], 100.0), psi=0.0)
    cs = [FixedWingLQT(FixedWingLQTGains.for_role(r)) for r in roles]
    for k in range(int(150 / H)):
        t = k * H
        ss = [pl.state() for pl in pls]
        ps = [s["p"][:2] for s in ss]
        targets = [(6.0 * t, 0.0), first_follower_target(ps[0], R12),
                   ordinary_follower_target(ps[0], R13, ps[1], R23)]
        for pl, c, s, tg in zip(pls, cs, ss, targets):
            cmd = c.update(FixedWingEstimate(t, s["p"], s["v"], s["psi"], s["w"]),
                           FixedWingReference(p=tg, z=100.0))
            pl.step((cmd.v_c, cmd.w_c, cmd.p_zc), H)
    ps = [pl.state()["p"][:2] for pl in pls]
    for i, j in ((0, 1), (0, 2), (1, 2)):
        assert math.dist(ps[i], ps[j]) == pytest.approx(100.0, abs=3.0)

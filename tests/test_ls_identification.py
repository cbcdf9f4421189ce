"""LS identifiers (3.22)-(3.23), (4.36)-(4.38), (5.18)-(5.19): filters, exact step, convergence,
projection, robustness."""

import math
import random

from scipy.integrate import solve_ivp

from onboard.control.ls_identification import (CH3_LS, CH3_LS_PRINTED, CH4_LS, CH5_LS,
                                               CH5_LS_PRINTED, EQ_NOISE_INTENSITY,
                                               AngleInertiaLS, AttitudeLS3, DiscreteFilter,
                                               LSParams, RateInertiaLS, ScalarLS, VectorLS,
                                               _poly, prior_covariance)

H = 0.005
L, K, B = 0.2, 120.0, 15.0


def test_presets_are_the_thesis_values():
    P3, P5 = CH3_LS_PRINTED, CH5_LS_PRINTED
    assert (P3.theta0, P3.P0, P3.beta, P3.lower, P3.upper) == ((10.0,), 1e5, 0.001, 10, 49)
    assert (CH4_LS.theta0, CH4_LS.P0, CH4_LS.beta) == ((-0.75, -0.5, 0.05), 1e5, 0.001)
    assert (P5.theta0, P5.P0, P5.beta, P5.lower, P5.upper) == ((5.0,), 1e5, 0.1, 5, 77)
    # Remark 3.6.1: J0 = 2/(lower + upper) ~ 0.03
    assert math.isclose(2 / (P3.lower + P3.upper), 0.0339, rel_tol=1e-2)
    # the defaults differ from the print only in P0, set by the Kalman-Bucy rule with the
    # noise of 5.8.2: N = Var(w) T_s = 0.0003 * 0.005
    assert math.isclose(EQ_NOISE_INTENSITY, 1.5e-6)
    for d, p in ((CH3_LS, P3), (CH5_LS, P5)):
        assert d == LSParams(p.theta0, d.P0, p.beta, p.lower, p.upper, p.proj_index, p.alpha_n,
                             p.lam_radps, p.p_max)
    assert math.isclose(CH3_LS.P0, 39 ** 2 / 3 / 1.5e-6) and math.isclose(CH5_LS.P0, 72 ** 2 / 3 / 1.5e-6)


def test_prior_covariance_is_the_prior_mean_square_error_over_the_noise_intensity():
    # theta* uniform on [lower, upper]: E[(theta* - theta0)^2] by quadrature
    for lo, hi, th0 in ((10, 49, 10), (5, 77, 5), (5, 77, 41), (10, 49, 30)):
        n = 200001
        grid = [lo + (hi - lo) * k / (n - 1) for k in range(n)]
        mse = sum((g - th0) ** 2 for g in grid) / n
        assert math.isclose(prior_covariance(lo, hi, th0, 2.0), mse / 2.0, rel_tol=1e-4)


def test_ls_is_the_kalman_bucy_posterior_of_theta():
    """beta = 0, m = 1: P^-1 theta-hat and P^-1 integrate z Phi and Phi^2 exactly, i.e.
    theta-hat = (theta0/P0 + sum g z Phi) / (1/P0 + sum g Phi^2): the posterior mean of theta
    with prior variance N P0 and white equation error of intensity N (any N)."""
    p = LSParams(theta0=(10.0,), P0=3e3, beta=0.0, lower=-1e9, upper=1e9, alpha_n=1e-12)
    ls = ScalarLS(p)
    rng = random.Random(1)
    a, b = p.theta0[0] / p.P0, 1.0 / p.P0
    for k in range(3000):
        phi = 0.01 * math.sin(0.01 * k) + 0.003 * rng.gauss(0, 1)
        z = 30.0 * phi + 0.01 * rng.gauss(0, 1)
        ls.update(z, phi, H)
        g = H / (1.0 + p.alpha_n * phi * phi)
        a, b = a + g * z * phi, b + g * phi * phi
    assert math.isclose(ls.theta, a / b, rel_tol=1e-9)
    assert math.isclose(ls.P, 1.0 / b, rel_tol=1e-9)


def test_zoh_filter_is_exact_for_held_inputs_and_foh_for_ramps():
    lam = 2.0
    z = DiscreteFilter([1.0], [1.0, lam], H, "zoh")
    f = DiscreteFilter([1.0], [1.0, lam], H, "foh")
    fz = DiscreteFilter([1.0], [1.0, lam], H, "zoh")
    worst_f = worst_fz = 0.0
    f.step(0.0, 0.0)    # the sample at t = 0 (a zero dt only records the input)
    for k in range(1, 401):
        t = k * H
        y = z.step(1.0, H)                       # unit step, held
        assert math.isclose(y, (1 - math.exp(-lam * t)) / lam, rel_tol=1e-11, abs_tol=1e-14)
        exact_ramp = t / lam - (1 - math.exp(-lam * t)) / lam ** 2
        worst_f = max(worst_f, abs(f.step(t, H) - exact_ramp))
        worst_fz = max(worst_fz, abs(fz.step((k - 1) * H, H) - exact_ramp))
    assert worst_f < 1e-12                       # FOH: exact for a piecewise-linear input
    assert worst_fz > 1e-3                       # ZOH on a measured signal lags by ~h/2


def test_proper_filter_and_variable_step():
    lam = 3.0
    f = DiscreteFilter([1.0, 0.0], [1.0, lam], H, "foh")     # s/(s+lambda), D = 1
    assert f.step(1.0, 0.0) == 1.0                             # unit step at t = 0
    for k in range(1, 50):                                     # step response e^{-lambda t}
        assert math.isclose(f.step(1.0, H), math.exp(-lam * k * H), rel_tol=1e-10)
    g = DiscreteFilter([1.0], [1.0, lam], H, "zoh")
    for dt in (0.004, 0.006, 0.0, 0.005):
        g.step(1.0, dt)
    t = 0.015
    assert math.isclose(g.y, (1 - math.exp(-lam * t)) / lam, rel_tol=1e-10)


def test_exact_step_matches_the_continuous_ls_ode():
    p = LSParams(theta0=(1.0,), P0=10.0, beta=0.3, lower=-100, upper=100, alpha_n=0.5)
    ls = ScalarLS(p)
    phi, z = 0.7, 2.1
    for _ in range(200):
        ls.update(z, phi, H)

    def ode(t, y):
        th, P = y
        m2 = 1 + p.alpha_n * phi * phi
        return [P * phi * (z - th * phi) / m2, p.beta * P - P * P * phi * phi / m2]

    sol = solve_ivp(ode, (0, 200 * H), [1.0, 10.0], rtol=1e-12, atol=1e-12)
    assert math.isclose(ls.theta, sol.y[0, -1], rel_tol=1e-8)
    assert math.isclose(ls.P, sol.y[1, -1], rel_tol=1e-8)


def _excitation(t):
    return 0.003 * math.sin(2.0 * t) + 0.002 * math.sin(5.3 * t + 1) + 0.002 * math.sin(0.7 * t)


def _simulate(theta_true, T, dynamics, n_sub=5):
    """Independent truth: RK4 at H/n_sub of the continuous chain, u held over each sample."""
    x = [0.0, 0.0, 0.0]
    h = H / n_sub
    out = []
    for k in range(int(T / H)):
        u = _excitation(k * H)
        for _ in range(n_sub):
            k1 = dynamics(x, u)
            k2 = dynamics([a + 0.5 * h * d for a, d in zip(x, k1)], u)
            k3 = dynamics([a + 0.5 * h * d for a, d in zip(x, k2)], u)
            k4 = dynamics([a + h * d for a, d in zip(x, k3)], u)
            x = [a + h / 6 * (d1 + 2 * d2 + 2 * d3 + d4) for a, d1, d2, d3, d4 in zip(x, k1, k2, k3, k4)]
        out.append((u, list(x)))
    return out


def test_rate_ls_322_converges_to_inverse_inertia():
    th_true = 25.0
    # x = [angle, rate, T/K]: rate' = 2lK theta T/K, (T/K)' = -b T/K + b u
    data = _simulate(th_true, 60.0, lambda x, u: [x[1], 2 * L * K * th_true * x[2], -B * x[2] + B * u])
    ls = RateInertiaLS(2 * L * K, B, CH3_LS)
    hist = []
    for u, x in data:
        hist.append(ls.update(x[1], u, H))
    assert hist[0] >= 10.0 and all(10.0 <= v <= 49.0 for v in hist)
    assert abs(ls.theta - th_true) < 0.01 * th_true
    assert abs(hist[len(hist) // 2] - th_true) < 0.02 * th_true     # already converged at 30 s


def test_angle_ls_518_converges():
    th_true = 40.0
    data = _simulate(th_true, 60.0, lambda x, u: [x[1], 2 * L * K * th_true * x[2], -B * x[2] + B * u])
    ls = AngleInertiaLS(2 * L * K, B, CH5_LS)
    for u, x in data:
        ls.update(x[0], u, H)
    assert abs(ls.theta - th_true) < 0.01 * th_true


def test_three_parameter_ls_438_converges_with_corrected_regressor_signs():
    J, d, a2 = 0.039, -0.05, -0.3
    b = 2 * L / J
    f2 = lambda t: 0.5 * math.sin(1.3 * t) + 0.2 * math.cos(3.1 * t)
    truth = (d / b, a2 / b, 1 / b)
    # x = [time, w, T (N)]: w' = d w + a2 f2(t) + b T, T' = -B T + K B u
    data = _simulate(0, 60.0, lambda x, u: [1.0, d * x[1] + a2 * f2(x[0]) + b * x[2], -B * x[2] + K * B * u])
    ls = AttitudeLS3(K, B, CH4_LS)
    for k, (u, x) in enumerate(data):
        ls.update(x[1], f2((k + 1) * H), u, H)
    th = ls.theta
    assert abs(th[0] - truth[0]) < 2e-4
    assert abs(th[1] - truth[1]) < 0.02 * abs(truth[1])
    assert abs(th[2] - truth[2]) < 0.01 * truth[2]
    # the model z = theta*' Phi holds with our signs; with (4.35)'s printed signs it does not
    z, phi = ls.z, ls.phi
    assert abs(z - sum(t * f for t, f in zip(truth, phi))) < 1e-3 * max(abs(z), 1e-3)
    printed = (phi[0] * -1, phi[1] * -1, phi[2] * -1)  # = [w_f, f2_f, -s/(s+l) w]
    assert abs(z - sum(t * f for t, f in zip(truth, printed))) > 10 * abs(
        z - sum(t * f for t, f in zip(truth, phi)))


def test_projection_keeps_estimates_in_bounds():
    th_true = 70.0  # outside [10, 49]
    data = _simulate(th_true, 20.0, lambda x, u: [x[1], 2 * L * K * th_true * x[2], -B * x[2] + B * u])
    ls = RateInertiaLS(2 * L * K, B, CH3_LS)
    for u, x in data:
        v = ls.update(x[1], u, H)
        assert 10.0 <= v <= 49.0
    assert ls.theta == 49.0 and ls.ls.projected
    # from the boundary, an inward update is accepted again (not frozen forever as printed)
    ls.ls.update(20.0 * 1.0, 1.0, H)
    assert ls.theta < 49.0
    # vector law: theta_3 bounded, the others still adapt
    v = VectorLS(CH4_LS)
    for k in range(2000):
        phi = (math.sin(k * 0.01), math.cos(k * 0.013), math.sin(k * 0.007 + 1))
        z = -0.01 * phi[0] + 0.02 * phi[1] + 0.6 * phi[2]     # theta_3 = 0.6 > upper 0.25
        th = v.update(z, phi, H)
        assert CH4_LS.lower <= th[2] <= CH4_LS.upper
    assert th[2] == CH4_LS.upper


def test_no_nan_and_bounded_covariance_under_garbage_inputs():
    rng = random.Random(3)
    s = ScalarLS(CH5_LS)
    v = VectorLS(CH4_LS)
    for _ in range(5000):
        z = rng.choice([0.0, 1e12, -1e12, rng.gauss(0, 1), float("nan"), float("inf")])
        phi = rng.choice([0.0, 1e-300, 1e9, rng.gauss(0, 1), float("nan")])
        s.update(z, phi, H)
        v.update(z, (phi, rng.gauss(0, 1), 0.0), H)
        assert math.isfinite(s.theta) and CH5_LS.lower <= s.theta <= CH5_LS.upper
        assert 0.0 < s.P <= CH5_LS.P0
        assert all(math.isfinite(t) for t in v.theta)
        assert all(0.0 < v.P[i][i] <= CH4_LS.P0 * (1 + 1e-9) for i in range(3))
    # no excitation for a long time: forgetting would blow P up, the bound holds it at P0
    s2 = ScalarLS(CH5_LS)
    for _ in range(100000):
        s2.update(0.0, 0.0, H)
    assert s2.P <= CH5_LS.P0


def test_identifier_update_without_adaptation_freezes_theta():
    ls = RateInertiaLS(2 * L * K, B, CH3_LS)
    for k in range(100):
        ls.update(0.1 * math.sin(k * H), 0.003, H, adapt=False)
    assert ls.theta == CH3_LS.theta0[0] and ls.ls.P == CH3_LS.P0


def test_tf2ss_matches_scipy():
    import numpy as np
    import scipy.signal as sig
    from onboard.control.ls_identification import tf2ss
    for num, den in (([1.0], [1.0, 2.0]), ([1.0, 0.0], [1.0, 4.0, 4.0]), ([3.0, 1.0, 2.0], [2.0, 1.0, 5.0]),
                     ([1.0, 0.0, 0.0], [1.0, 4.0, 4.0]), ([30.0], [1.0, 19.0, 124.0, 60.0])):
        for x, y in zip(tf2ss(num, den), sig.tf2ss(num, den)):
            assert np.allclose(x, y)


def test_settle_puts_filters_in_their_ramp_steady_state():
    lam = 2.0
    f = DiscreteFilter([1.0, 0.0, 0.0], _poly([-lam, -lam]), H, "foh")   # z of (5.18)
    assert f.settle(0.1, 0.3) == 0.0
    for k in range(1, 200):                      # the ramp continues: z stays exactly 0
        assert abs(f.step(0.1 + 0.3 * k * H, H)) < 1e-12
    g = DiscreteFilter([1.0, 0.0], [1.0, lam], H, "foh")                 # z of (3.22)
    assert g.settle(0.4) == 0.0 and abs(g.step(0.4, H)) < 1e-15
    q = DiscreteFilter([30.0], _poly([-lam, -15.0]), H, "zoh")
    assert math.isclose(q.settle(0.002), 30.0 * 0.002 / (lam * 15.0))   # DC gain times u0


def _moving_start(th_true, T, t0=3.0):
    """A plant already in motion: data from t0 on (the identifier starts mid-flight)."""
    data = _simulate(th_true, T + t0, lambda x, u: [x[1], 2 * L * K * th_true * x[2], -B * x[2] + B * u])
    return data[int(t0 / H):]


def test_warmup_removes_the_start_up_term_that_a_large_p0_would_learn():
    th_true = 30.0
    data = _moving_start(th_true, 6.0)
    cold = RateInertiaLS(2 * L * K, B, CH3_LS, warmup_s=0.0)
    warm = RateInertiaLS(2 * L * K, B, CH3_LS)              # default 4/lambda = 2 s
    assert warm.warmup_s == 2.0
    ec, ew = [], []
    for k, (u, x) in enumerate(data):
        cold.update(x[1], u, H)
        warm.update(x[1], u, H)
        assert warm.adapting == (k * H >= 2.0 - 1e-9) or abs(k * H - 2.0) < 2 * H
        if k * H >= 2.5:
            ec.append(abs(cold.theta - th_true))
            ew.append(abs(warm.theta - th_true))
    assert max(ew) < 0.01 * th_true                          # clean after the warm-up
    assert max(ec) > 5 * max(ew)                             # without it the start-up term persists
    a5 = AngleInertiaLS(2 * L * K, B, CH5_LS)
    assert a5.warmup_s == 3.0                                # 6/lambda for (5.18)


def test_reset_restarts_the_estimate_and_keeps_the_filters_restart_clears_them():
    ls = AngleInertiaLS(2 * L * K, B, CH5_LS_PRINTED, warmup_s=0.1)
    data = _moving_start(33.0, 4.0, t0=0.0)
    for u, x in data:
        ls.update(x[0], u, H, rate=x[1])
    fz, fp = list(ls.fz.x), list(ls.fphi.x)
    assert ls.theta != CH5_LS_PRINTED.theta0[0]
    ls.reset()
    assert ls.theta == CH5_LS_PRINTED.theta0[0] and ls.ls.P == CH5_LS_PRINTED.P0
    assert ls.fz.x == fz and ls.fphi.x == fp and ls.adapting
    ls.restart()
    assert ls.fz.x == [0.0, 0.0] and ls.fphi.x == [0.0, 0.0, 0.0] and not ls.adapting
    # a ground contact (adapt=False) re-arms the warm-up
    w = RateInertiaLS(2 * L * K, B, CH3_LS, warmup_s=0.5)
    for k in range(200):
        w.update(0.0, 0.0, H)
    assert w.adapting
    w.update(0.0, 0.0, H, adapt=False)
    assert not w.adapting


def test_identifier_recovers_from_a_garbage_sample():
    th_true = 30.0
    data = _moving_start(th_true, 20.0, t0=0.0)
    ls = RateInertiaLS(2 * L * K, B, CH3_LS)
    for k, (u, x) in enumerate(data):
        rate = float("nan") if k == 1000 else (float("inf") if k == 1500 else x[1])
        v = ls.update(rate, u, H)
        assert math.isfinite(v) and 10.0 <= v <= 49.0
        assert all(math.isfinite(s) for s in ls.fz.x + ls.fphi.x)
    assert abs(ls.theta - th_true) < 0.02 * th_true

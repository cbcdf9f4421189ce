"""The Qball-X4 plant against its equations: hover, free fall, accuracy, contact."""

import math

import numpy as np
import pytest

from sitl.qball import (PZ, TZ, VZ, QballParams, QballPlant, derivatives, _Coeffs, N_STATES,
                        effective_inputs)

P = QballParams()


def test_hover_is_an_equilibrium():
    plant = QballPlant([P])
    plant.set_state(0, p=(1.0, 2.0, 1.5), hover=True)
    x0 = plant.get_x(0)
    # the hover PWM makes every derivative of (2.10) vanish
    d = derivatives(x0, effective_inputs([P.hover_pwm] * 4), (0, 0, 0), _Coeffs([P], False))
    assert max(abs(v) for v in d) < 1e-12
    for _ in range(2000):  # 10 s
        plant.step([[P.hover_pwm] * 4], 0.005)
    assert np.allclose(plant.get_x(0), x0, atol=1e-9)
    assert math.isclose(P.hover_pwm, 1.4 * 9.81 / 480)


def test_free_fall_then_rests_on_the_floor():
    p = QballParams(lin_drag_Nspm=0.0)
    plant = QballPlant([p])
    h = 2.0
    plant.set_state(0, p=(0.0, 0.0, h))
    t = 0.0
    while t < 0.5:  # RK4 integrates the quadratic exactly
        plant.step([[0.0] * 4], 0.005)
        t += 0.005
        assert math.isclose(plant.get_x(0)[PZ], h - 0.5 * 9.81 * t * t, abs_tol=1e-9)
    for _ in range(400):
        plant.step([[0.0] * 4], 0.005)
        assert plant.get_x(0)[PZ] >= 0.0
    s = plant.state(0)
    assert s["on_ground"] and s["p"][2] == 0.0 and s["v"] == (0.0, 0.0, 0.0)
    assert math.isclose(plant.touchdown_speed_mps[0], math.sqrt(2 * 9.81 * h), rel_tol=0.02)


def test_motor_lag_is_first_order_with_bandwidth_b():
    plant = QballPlant([P])
    plant.set_state(0, p=(0, 0, 5.0))
    pwm = 0.05
    for _ in range(int(round(1 / 15 / 0.005))):  # one time constant 1/b ~ 66.7 ms -> 13 steps
        plant.step([[pwm] * 4], 0.005)
    tz = plant.get_x(0)[TZ]
    t = 13 * 0.005
    assert math.isclose(tz, 120 * pwm * (1 - math.exp(-15 * t)), rel_tol=1e-6)


def _pwm(t):
    """A zero-mean roll/pitch/yaw excitation around a slow climb (angles ~0.1-0.2 rad)."""
    h = P.hover_pwm * 1.02
    a, b = 0.0005 * math.cos(2.0 * t), 0.0004 * math.cos(1.5 * t)  # bounded angles
    return [h + a + 0.0002, h - a + 0.0002, h + b - 0.0002, h - b - 0.0002]


def test_200hz_rk4_matches_fine_step_reference():
    """The error of 5 ms RK4 against a 0.05 ms reference over 4 s of aggressive input."""
    a = QballPlant([P]); a.set_state(0, p=(0, 0, 10.0), hover=True)
    b = QballPlant([P]); b.set_state(0, p=(0, 0, 10.0), hover=True)
    # same zero-order-hold input; the reference takes 100 substeps per 5 ms
    for k in range(800):
        u = _pwm(k * 0.005)
        a.step([u], 0.005)
        for _ in range(100):
            b.step([u], 0.00005)
    xa, xb = np.array(a.get_x(0)), np.array(b.get_x(0))
    err = np.abs(xa - xb)
    assert err[:3].max() < 1e-7     # position, m
    assert err[3:6].max() < 1e-8    # angles, rad
    assert np.abs(xb[3:5]).max() > 0.05 and not a.on_ground[0]  # a real manoeuvre, in the air


def test_vector_and_scalar_paths_agree():
    params = [P, P.off_nominal(1.3, 0.7), QballParams(mass_kg=1.6), P, P]
    vec = QballPlant(params)
    assert vec.vector
    singles = [QballPlant([p]) for p in params]
    for i in range(len(params)):
        vec.set_state(i, p=(i, 0, 3.0), hover=True)
        singles[i].set_state(0, p=(i, 0, 3.0), hover=True)
    for k in range(300):
        pwm = [[0.03 + 0.001 * i, 0.029, 0.0291 + 0.0005 * math.sin(k / 30), 0.0288] for i in range(len(params))]
        vec.step(pwm, 0.005)
        for i, s in enumerate(singles):
            s.step([pwm[i]], 0.005)
    for i, s in enumerate(singles):
        assert np.allclose(vec.get_x(i), s.get_x(0), rtol=0, atol=1e-12)


def test_nan_pwm_is_motor_off_and_state_stays_finite():
    plant = QballPlant([P]); plant.set_state(0, p=(0, 0, 1.0), hover=True)
    plant.step([[math.nan, math.inf, -math.inf, 0.03]], 0.005)
    assert all(math.isfinite(v) for v in plant.get_x(0))


def test_invalid_parameters_are_refused():
    with pytest.raises(ValueError, match="inertia"):
        QballPlant([QballParams(inertia_kgm2=(0.03, -1.0, 0.04))])

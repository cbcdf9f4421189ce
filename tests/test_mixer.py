"""The PWM generator G (2.5) and the effective thrust relations (2.6)-(2.9)."""

import itertools
import math

import numpy as np

from onboard.mixer import G, G_INV, MixerLimits, mix
from sitl.qball import effective_inputs


def test_G_and_2_6_to_2_9_are_inverse():
    assert np.allclose(G_INV @ G, np.eye(4))
    assert np.allclose(G @ G_INV, np.eye(4))
    rnd = np.random.default_rng(0)
    for _ in range(100):
        u = rnd.uniform(-0.01, 0.01, 4) + np.array([0, 0, 0, 0.03])
        v = G @ u
        assert np.allclose(effective_inputs(v), u)


def test_roll_drives_motors_1_2_as_in_2_3():
    # (2.3): phi-ddot ~ T1 - T2, theta-ddot ~ T3 - T4 -- the convention we keep
    v = G @ np.array([0.01, 0.0, 0.0, 0.03])
    assert math.isclose(v[0] - v[1], 0.02) and v[2] == v[3]
    v = G @ np.array([0.0, 0.01, 0.0, 0.03])
    assert math.isclose(v[2] - v[3], 0.02) and v[0] == v[1]


def test_printed_G_swaps_roll_and_pitch():
    printed = np.array([[0, 1, 1, 1], [0, -1, 1, 1], [1, 0, -1, 1], [-1, 0, -1, 1]], float)
    v = printed @ np.array([0.01, 0, 0, 0.03])     # a pure "u_phi" through the printed G
    u = effective_inputs(v)
    assert u[0] == 0.0 and math.isclose(u[1], 0.01)  # ...lands on theta: the documented misprint


def test_saturation_keeps_limits_and_attitude_authority():
    lim = MixerLimits()
    for up, ut, us, uz in itertools.product((-0.05, 0.0, 0.02), (-0.03, 0.01), (-0.02, 0.0, 0.02),
                                            (-0.1, 0.0, 0.03, 0.09, 0.2)):
        v, sat = mix((up, ut, us, uz), lim)
        assert all(lim.pwm_min <= x <= lim.pwm_max for x in v)
    # unsaturated: exact G
    v, sat = mix((0.001, -0.002, 0.0005, 0.03), lim)
    assert not sat and np.allclose(v, G @ np.array([0.001, -0.002, 0.0005, 0.03]))
    # near the top: roll/pitch and yaw kept, collective lowered to fit
    v, sat = mix((0.02, 0.0, 0.02, 0.09), lim)
    u = effective_inputs(v)
    assert sat and math.isclose(u[0], 0.02) and math.isclose(u[2], 0.02) and math.isclose(max(v), 0.1)
    # when roll and yaw cannot both fit the PWM range, yaw gives way
    v, sat = mix((0.025, 0.0, 0.04, 0.05), lim)
    u = effective_inputs(v)
    assert sat and math.isclose(u[0], 0.025) and math.isclose(u[2], 0.025)


def test_non_finite_input_is_motors_off():
    v, sat = mix((math.nan, 0, 0, 0.03))
    assert sat and v == [0.0] * 4

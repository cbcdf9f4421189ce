"""The PWM generator G of (2.5), in the convention of (2.3) and (2.6)-(2.9).

(2.5) as printed sends the *first* attitude input to motors 3/4 and the second to
motors 1/2, while (2.3) rolls the vehicle (phi) with T_1 - T_2 and (2.7) defines
T_phi = (T_1 - T_2)/2. We keep (2.3)/(2.6)-(2.9) and swap G's first two columns:

    v_1 = u_phi + u_psi + u_z        v_3 = u_theta - u_psi + u_z
    v_2 = -u_phi + u_psi + u_z       v_4 = -u_theta - u_psi + u_z

so that applying (2.6)-(2.9) to v = G u returns u exactly (tests/test_mixer.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

# rows: motors 1..4; columns: u_phi, u_theta, u_psi, u_z
G = np.array([
    [1.0, 0.0, 1.0, 1.0],
    [-1.0, 0.0, 1.0, 1.0],
    [0.0, 1.0, -1.0, 1.0],
    [0.0, -1.0, -1.0, 1.0],
])

# (2.6)-(2.9) as a matrix acting on [T_1..T_4] (or on PWM, in steady state)
G_INV = np.array([
    [0.5, -0.5, 0.0, 0.0],
    [0.0, 0.0, 0.5, -0.5],
    [0.25, 0.25, -0.25, -0.25],
    [0.25, 0.25, 0.25, 0.25],
])


@dataclass(frozen=True)
class MixerLimits:
    """Actuator limits: motor PWM range (Section 3.8.3) and attitude-input limit (Remark 3.6.4)."""

    pwm_min: float = 0.0
    pwm_max: float = 0.1
    u_att_max: float = 0.025


def mix(u: Sequence[float], limits: MixerLimits = MixerLimits()) -> tuple[list[float], bool]:
    """u = [u_phi, u_theta, u_psi, u_z] -> motor PWM v_r, saturated.

    Attitude inputs are first limited to +-u_att_max (Remark 3.6.4). If a motor
    would then leave [pwm_min, pwm_max], the yaw input is reduced first (to what the
    roll/pitch spread leaves room for) and the collective is shifted so roll/pitch
    authority is kept, as flight stacks do; only then is each motor clipped.
    Returns (v, saturated). A non-finite input yields all motors at pwm_min.
    """
    up, ut, us, uz = u
    if not math.isfinite(up + ut + us + uz):
        return [limits.pwm_min] * 4, True
    a = limits.u_att_max
    sat = False
    if not -a <= up <= a:
        up, sat = (a if up > 0 else -a), True
    if not -a <= ut <= a:
        ut, sat = (a if ut > 0 else -a), True
    if not -a <= us <= a:
        us, sat = (a if us > 0 else -a), True
    lo, hi = limits.pwm_min, limits.pwm_max
    v = [up + us + uz, -up + us + uz, ut - us + uz, -ut - us + uz]
    if min(v) >= lo and max(v) <= hi:
        return v, sat
    # drop yaw until the roll/pitch spread fits, then recentre the collective
    room = 0.5 * (hi - lo) - max(abs(up), abs(ut))
    us = max(-room, min(room, us)) if room > 0 else 0.0
    v = [up + us + uz, -up + us + uz, ut - us + uz, -ut - us + uz]
    if max(v) > hi:
        uz -= max(v) - hi
    elif min(v) < lo:
        uz += lo - min(v)
    v = [up + us + uz, -up + us + uz, ut - us + uz, -ut - us + uz]
    return [min(hi, max(lo, x)) for x in v], True

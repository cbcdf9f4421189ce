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
    would then leave [pwm_min, pwm_max], the yaw input is sacrificed first and the
    collective is shifted so roll/pitch authority is kept, as flight stacks do;
    only then is each motor clipped. Returns (v, saturated).
    A non-finite input yields all motors at pwm_min (and saturated=True).
    """
    up, ut, us, uz = u
    if not all(math.isfinite(x) for x in (up, ut, us, uz)):
        return [limits.pwm_min] * 4, True
    a = limits.u_att_max
    sat = False
    lim = lambda x: min(a, max(-a, x))
    up2, ut2, us2 = lim(up), lim(ut), lim(us)
    sat = (up2, ut2, us2) != (up, ut, us)
    lo, hi = limits.pwm_min, limits.pwm_max

    def motors(us_, uz_):
        return [up2 + us_ + uz_, -up2 + us_ + uz_, ut2 - us_ + uz_, -ut2 - us_ + uz_]

    v = motors(us2, uz)
    if min(v) < lo or max(v) > hi:
        sat = True
        # drop yaw until the roll/pitch spread fits, then recentre the collective
        spread = max(abs(up2), abs(ut2))
        room = 0.5 * (hi - lo) - spread
        us2 = max(-room, min(room, us2)) if room > 0 else 0.0
        v = motors(us2, uz)
        if max(v) > hi:
            uz -= max(v) - hi
        elif min(v) < lo:
            uz += lo - min(v)
        v = motors(us2, uz)
    return [min(hi, max(lo, x)) for x in v], sat

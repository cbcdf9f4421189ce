"""Attitude from the IMU (Section 3.5.1): accelerometer tilt (3.9)-(3.10), magnetometer
heading (3.11)-(3.12), and body rates -> Euler rates.

The accelerometer gives roll/pitch only while translational acceleration is small
(the assumption behind (3.9)); the filters of 3.5.2/3.5.3 fuse it with the gyro.
"""

from __future__ import annotations

import math


def tilt_from_accel(ax: float, ay: float, az: float) -> tuple[float, float]:
    """(3.10): phi_acc = atan2(a_y, a_z), theta_acc = atan2(-a_x, sqrt(a_y^2 + a_z^2))."""
    return math.atan2(ay, az), math.atan2(-ax, math.sqrt(ay * ay + az * az))


def heading_from_mag(mx: float, my: float, mz: float, phi: float, theta: float) -> float:
    """(3.11)-(3.12) in the thesis frame: level the body field, then take its direction.

    With R = Rz(psi) Ry(theta) Rx(phi), the levelled field h = Ry(theta) Rx(phi) m_b
    equals Rz(psi)^T B; for a field pointing North (B = (0, B_n, B_u) in ENU) that is
    (B_n sin psi, B_n cos psi, B_u), so psi = atan2(h_x, h_y). No declination model.
    """
    cf, sf, ct, st = math.cos(phi), math.sin(phi), math.cos(theta), math.sin(theta)
    hx = ct * mx + st * (sf * my + cf * mz)
    hy = cf * my - sf * mz
    return math.atan2(hx, hy)


def euler_rates(p: float, q: float, r: float, phi: float, theta: float) -> tuple[float, float, float]:
    """Body rates (FLU) -> Z-Y-X Euler-angle rates, the w_varphi of (2.2)."""
    cf, sf = math.cos(phi), math.sin(phi)
    ct = math.cos(theta)
    if abs(ct) < 1e-3:
        ct = math.copysign(1e-3, ct)
    tt = math.sin(theta) / ct
    return (p + (q * sf + r * cf) * tt, q * cf - r * sf, (q * sf + r * cf) / ct)

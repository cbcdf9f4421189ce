"""Position, velocity and acceleration from motion capture (and sonar for altitude):
a constant-gain Kalman filter per axis.

Per axis, x = [p, v, a] with a constant-jerk model

    x[k+1] = [[1, T, T^2/2], [0, 1, T], [0, 0, 1]] x[k] + [T^3/6, T^2/2, T] j[k],   y = p + n,

j white with std ``jerk_noise``. The filter uses motion capture only -- no IMU -- so
its acceleration estimate is independent of the attitude estimate, which is what
lets the attitude filters remove translational acceleration from the accelerometer
(estimator.py). The steady-state gain comes from the discrete Riccati equation,
solved once at start-up (scipy), not per step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import solve_discrete_are


@dataclass(frozen=True)
class PositionKFParams:
    ts_s: float = 0.005
    jerk_noise_mps3: float = 20.0     # bandwidth of the acceleration estimate ~14 rad/s
    mocap_noise_m: float = 1e-3
    sonar_noise_m: float = 6e-3       # 5 mm noise plus 1 cm quantisation


def steady_state_gain(ts: float, sigma_j: float, sigma_y: float) -> tuple[float, float, float]:
    """Kalman gain [l_p, l_v, l_a] of the per-axis model above, from the DARE."""
    A = np.array([[1.0, ts, 0.5 * ts * ts], [0.0, 1.0, ts], [0.0, 0.0, 1.0]])
    G = np.array([[ts ** 3 / 6.0], [0.5 * ts * ts], [ts]])
    C = np.array([[1.0, 0.0, 0.0]])
    P = solve_discrete_are(A.T, C.T, G @ G.T * sigma_j ** 2, np.array([[sigma_y ** 2]]))
    L = P @ C.T / ((C @ P @ C.T)[0, 0] + sigma_y ** 2)
    return float(L[0, 0]), float(L[1, 0]), float(L[2, 0])


class AxisKF:
    """One axis with a precomputed steady-state gain (plain floats per step)."""

    def __init__(self, ts: float, gain: tuple[float, float, float]):
        self.ts = ts
        self.gain = gain
        self.p = self.v = self.a = 0.0

    def reset(self, p: float, v: float = 0.0) -> None:
        self.p, self.v, self.a = p, v, 0.0

    def predict(self) -> None:
        ts = self.ts
        self.p += ts * (self.v + 0.5 * ts * self.a)
        self.v += ts * self.a

    def correct(self, y: float, gain: tuple[float, float, float] | None = None) -> None:
        lp, lv, la = gain if gain is not None else self.gain
        e = y - self.p
        self.p += lp * e
        self.v += lv * e
        self.a += la * e


def body_gravity(f_body, a_world, phi: float, theta: float, psi: float, g: float) -> tuple[float, float, float]:
    """g R^T e_z recovered from the accelerometer: f_b - R^T a, i.e. (3.9) without its
    assumption of zero translational acceleration (a is the world acceleration)."""
    cf, sf = math.cos(phi), math.sin(phi)
    ct, st = math.cos(theta), math.sin(theta)
    cp, sp = math.cos(psi), math.sin(psi)
    ax, ay, az = a_world
    # columns of R (3.8) dotted with a: (R^T a)_k
    r0 = cp * ct * ax + sp * ct * ay - st * az
    r1 = (-sp * cf + cp * st * sf) * ax + (cp * cf + sp * st * sf) * ay + ct * sf * az
    r2 = (sp * sf + cp * st * cf) * ax + (-cp * sf + sp * st * cf) * ay + ct * cf * az
    return f_body[0] - r0, f_body[1] - r1, f_body[2] - r2

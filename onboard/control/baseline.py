"""Benchmark controller 1 of Section 4.7.1: PID position control + LQR attitude control,
with the P yaw law (3.37) and a PID altitude loop -- the stack's baseline.

Position. The thesis gives one PID gain set, K_pb = 0.006, K_ib = 0.01, K_db = 0.008,
in the PWM units of the altitude input (Section 3.7.2 uses the same scale). We read
each axis' PID output u_j as a virtual thrust command in those units, i.e. a desired
acceleration a_j = (4K/m) u_j, the gain of the altitude model (3.4); the lateral
accelerations are then realised by tilting, inverting (2.3)/(2.13) exactly as in
(4.22)-(4.23):

    phi_d   = asin((a_x sin psi - a_y cos psi) / A)
    theta_d = asin((a_x cos psi + a_y sin psi) / (A cos phi_d)),   A = |a + g e_z|

and u_z = m A / (4 K) (the hover feed-forward plus the altitude PID), so that
4 T_z cos(phi) cos(theta) / m = a_z + g in steady state.

Attitude. LQR on the per-axis model (3.1), x = [varphi - varphi_d, varphi-dot, T/K],
u = -K_L x. The thesis prints K_L = [0.0616, 0.0126, 1.1066] without its weights;
inverse LQR shows it is (to 1 %) the LQR gain for Q = diag(113, 0, 21500),
R = 30000 at the nominal J = 0.03, and that is what we solve for (tests/test_baseline.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.linalg import solve_continuous_are

from onboard.control.base import ControlCommand, Estimate, Reference
from onboard.control.pid import PID, yaw_law
from onboard.control.registry import register
from sitl.qball import QballParams

K_L_PRINTED = (0.0616, 0.0126, 1.1066)


def attitude_model(params: QballParams, axis: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(A, B) of (3.1) for roll (axis 0) or pitch (axis 1) at the nominal inertia."""
    J = params.inertia_kgm2[axis]
    b = params.motor_bandwidth_radps
    A = np.array([[0.0, 1.0, 0.0],
                  [0.0, 0.0, 2.0 * params.arm_length_m * params.armature_gain_N / J],
                  [0.0, 0.0, -b]])
    B = np.array([[0.0], [0.0], [b]])
    return A, B


def lqr_gain(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: float) -> tuple[np.ndarray, np.ndarray]:
    """K = R^-1 B^T P with P from the ARE A^T P + P A - P B R^-1 B^T P + Q = 0."""
    P = solve_continuous_are(A, B, Q, np.array([[R]]))
    return (B.T @ P / R).ravel(), P


@dataclass
class BaselineGains:
    """Benchmark 1 gains (Section 4.7.1) and the limits a flight stack needs."""

    pos_kp: float = 0.006
    pos_ki: float = 0.01
    pos_kd: float = 0.008
    pos_i_limit: float = 0.005            # |integral| bound, PWM*s (anti-windup)
    lqr_q: tuple[float, float, float] = (113.0, 0.0, 21500.0)
    lqr_r: float = 30000.0
    yaw_kp: float = 0.015                 # (3.37), Section 3.8.2
    yaw_kd: float = 0.004                 # rate damping (see pid.yaw_law)
    tilt_max_rad: float = 0.35
    accel_max_mps2: float = 4.0           # bound on the lateral acceleration command


class BaselineController:
    """Benchmark controller 1: ``update(estimate, reference) -> ControlCommand``."""

    name = "baseline"

    def __init__(self, params: QballParams = QballParams(), gains: dict | None = None):
        g = BaselineGains()
        if gains:
            g = replace(g, **gains)
        self.params = params
        self.gains = g
        self.acc_gain = 4.0 * params.armature_gain_N / params.mass_kg   # (3.4): p-ddot per PWM
        self.K = []
        for axis in (0, 1):
            A, B = attitude_model(params, axis)
            k, _ = lqr_gain(A, B, np.diag(g.lqr_q), g.lqr_r)
            self.K.append(tuple(float(x) for x in k))
        self.pid = [PID(g.pos_kp, g.pos_ki, g.pos_kd, g.pos_i_limit) for _ in range(3)]
        self.t_last: float | None = None

    def reset(self) -> None:
        for p in self.pid:
            p.reset()
        self.t_last = None

    def update(self, est: Estimate, ref: Reference) -> ControlCommand:
        g, P = self.gains, self.params
        dt = 0.005 if self.t_last is None else min(max(est.t - self.t_last, 1e-4), 0.05)
        self.t_last = est.t
        grav = P.gravity_mps2
        # position PID -> desired acceleration (virtual PWM units times 4K/m), plus feed-forward
        acc = []
        for j in range(3):
            e = ref.p[j] - est.p[j]
            e_dot = ref.v[j] - est.v[j]
            acc.append(ref.a[j] + self.acc_gain * self.pid[j].update(e, e_dot, dt, freeze=est.on_ground))
        ax, ay, az = acc
        n = math.hypot(ax, ay)
        if n > g.accel_max_mps2:
            ax, ay = ax * g.accel_max_mps2 / n, ay * g.accel_max_mps2 / n
        az = max(az, -0.8 * grav)                # never ask for less than 20 % of hover thrust
        psi = est.euler[2]
        A = math.sqrt(ax * ax + ay * ay + (az + grav) ** 2)
        sp, cp = math.sin(psi), math.cos(psi)
        tm = g.tilt_max_rad
        phi_d = math.asin(max(-1.0, min(1.0, (ax * sp - ay * cp) / A)))
        phi_d = max(-tm, min(tm, phi_d))
        theta_d = math.asin(max(-1.0, min(1.0, (ax * cp + ay * sp) / (A * math.cos(phi_d)))))
        theta_d = max(-tm, min(tm, theta_d))
        if ref.euler is not None:                # attitude-only reference
            phi_d, theta_d = ref.euler[0], ref.euler[1]
        # LQR attitude on (3.1)
        u_att = []
        for axis, ang_d in ((0, phi_d), (1, theta_d)):
            k1, k2, k3 = self.K[axis]
            u_att.append(-(k1 * (est.euler[axis] - ang_d) + k2 * est.rates[axis]
                           + k3 * est.thrust_att[axis]))
        u_psi = yaw_law(ref.psi, psi, est.rates[2], g.yaw_kp, g.yaw_kd)
        # altitude: thrust magnitude A along the tilted body axis
        tilt = max(0.5, math.cos(est.euler[0]) * math.cos(est.euler[1]))
        u_z = P.mass_kg * (az + grav) / (4.0 * P.armature_gain_N * tilt)
        return ControlCommand(u=(u_att[0], u_att[1], u_psi, u_z), euler_d=(phi_d, theta_d, ref.psi),
                              terms={"ax_cmd": ax, "ay_cmd": ay, "az_cmd": az,
                                     "ff_z": P.mass_kg * grav / (4.0 * P.armature_gain_N * tilt)})


def _factory(params: QballParams = QballParams(), gains: dict | None = None) -> BaselineController:
    return BaselineController(params, gains)


register("baseline", 1, _factory, BaselineGains)

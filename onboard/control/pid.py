"""Small building blocks shared by the controllers: PID (3.38)/(5.16) and the yaw law (3.37)."""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass
class PID:
    """u = Kp e + Ki int(e) + Kd e-dot, e-dot supplied by the caller (no differentiation of
    noisy measurements), with integrator clamping for anti-windup."""

    kp: float
    ki: float
    kd: float
    i_limit: float = math.inf
    integral: float = 0.0

    def update(self, e: float, e_dot: float, dt: float, freeze: bool = False) -> float:
        if not freeze:
            self.integral = min(self.i_limit, max(-self.i_limit, self.integral + e * dt))
        return self.kp * e + self.ki * self.integral + self.kd * e_dot

    def reset(self) -> None:
        self.integral = 0.0


def yaw_law(psi_d: float, psi: float, psi_dot: float, kp: float = 0.015, kd: float = 0.004) -> float:
    """The P yaw controller (3.37), u_psi = K_p,psi e_psi, plus rate damping -K_d,psi psi-dot.

    On the model of Section 3.2.2 with its motor lag, P alone leaves psi = kp 4K_psi/J
    /(s^2 (s+b)) without damping (unstable with the lag); the damping term, absent from
    (3.37), is what a real Qball gets from rotor drag. kd = 0 recovers (3.37) exactly.
    The error is wrapped to [-pi, pi) so the vehicle turns the short way.
    """
    e = (psi_d - psi + math.pi) % (2.0 * math.pi) - math.pi
    return kp * e - kd * psi_dot

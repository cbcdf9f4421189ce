"""Small fixed-wing (Piccolo-controlled) UAV plant (2.20)-(2.26), one vehicle, RK4, plain floats.

State (2.27), documented in ``state()``:

    X = [p_x, p_y, v, psi, w, p_z, p_z-dot]

    p_x-dot = v cos psi,  p_y-dot = v sin psi                        (2.20)-(2.21)
    v-dot   = (v_c - v)/alpha_v                                       (2.23)
    psi-dot = w,  w-dot = (w_c - w)/alpha_w                           (2.24)-(2.25)
    p_z-ddot = -p_z-dot/alpha_zdot + (p_zc - p_z)/alpha_z             (2.33)

(2.26) writes both altitude coefficients as 1/alpha_z while (2.27)/(2.33) name two parameters
alpha_z and alpha_zdot; we keep the two of (2.33).

Notation: (6.1) writes the speed loop as A = [[0,1],[0,-1/alpha_v]], B = [0, 1/alpha_v]; the
LQT of (6.10) writes A = [[0,1],[0,-alpha]], B = [0, alpha] with alpha = 100. They are the
same model with alpha = 1/alpha_v (and alpha = 1/alpha_w for heading). Defaults here match the
chapter-6 design exactly: alpha_v = alpha_w = 1/100 s, i.e. the autopilot's speed and turn-rate
loops are taken as 10 ms first-order lags (the thesis's choice; real Piccolo loops are slower,
see tests/test_fixedwing.py for a slower-plant robustness run). The altitude hold is not
designed in the thesis; alpha_z = 4 s^2, alpha_zdot = 1 s give a critically damped 0.5 rad/s
response (zeta = sqrt(alpha_z)/(2 alpha_zdot) = 1).

Inputs u = (v_c, w_c, p_zc) are limited to Table 6.1 before integration:
v_c in [v_min, v_max] (v_max 7 / 7.5 / 8 m/s for leader / first / ordinary followers),
w_c in [-1.2, 1.2] rad/s. Non-finite commands hold the previous command.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

VMAX_BY_ROLE = {"leader": 7.0, "first": 7.5, "ordinary": 8.0}   # Table 6.1, m/s


@dataclass(frozen=True)
class FixedWingParams:
    alpha_v_s: float = 0.01          # speed lag time constant, s (alpha = 1/alpha_v = 100 of 6.5)
    alpha_w_s: float = 0.01          # turn-rate lag time constant, s
    alpha_z_s2: float = 4.0          # altitude stiffness parameter of (2.33), s^2
    alpha_zdot_s: float = 1.0        # altitude damping parameter of (2.33), s
    v_min_mps: float = 5.0           # Table 6.1
    v_max_mps: float = 7.0           # Table 6.1, leader
    w_max_radps: float = 1.2         # Table 6.1

    @classmethod
    def for_role(cls, role: str, **kw) -> "FixedWingParams":
        if role not in VMAX_BY_ROLE:
            raise ValueError(f"role must be one of {sorted(VMAX_BY_ROLE)}")
        return cls(v_max_mps=VMAX_BY_ROLE[role], **kw)

    def validate(self) -> None:
        vals = (self.alpha_v_s, self.alpha_w_s, self.alpha_z_s2, self.alpha_zdot_s, self.w_max_radps)
        if not all(math.isfinite(v) and v > 0 for v in vals) or not 0 < self.v_min_mps < self.v_max_mps:
            raise ValueError(f"invalid fixed-wing parameters {self}")


def limit_command(u: Sequence[float], p: FixedWingParams, last=(None, None, None)):
    """Apply the Table 6.1 limits; non-finite entries fall back to ``last`` (or a safe value)."""
    v_c, w_c, z_c = u
    safe = (p.v_min_mps, 0.0, 0.0)
    out = []
    for x, l, s in zip((v_c, w_c, z_c), last, safe):
        out.append(x if math.isfinite(x) else (l if l is not None else s))
    v_c = min(p.v_max_mps, max(p.v_min_mps, out[0]))
    w_c = min(p.w_max_radps, max(-p.w_max_radps, out[1]))
    return v_c, w_c, out[2]


def derivatives(x, u, p: FixedWingParams):
    px, py, v, psi, w, z, zd = x
    v_c, w_c, z_c = u
    return [v * math.cos(psi), v * math.sin(psi), (v_c - v) / p.alpha_v_s, w,
            (w_c - w) / p.alpha_w_s, zd, -zd / p.alpha_zdot_s + (z_c - z) / p.alpha_z_s2]


class FixedWingPlant:
    """``step(u=(v_c, w_c, p_zc), dt)`` with RK4 and the command held over dt."""

    def __init__(self, params: FixedWingParams = FixedWingParams()):
        params.validate()
        self.params = params
        self.t = 0.0
        self.x = [0.0, 0.0, params.v_min_mps, 0.0, 0.0, 0.0, 0.0]
        self.u = (params.v_min_mps, 0.0, 0.0)

    def set_state(self, p=(0.0, 0.0, 0.0), v: float | None = None, psi: float = 0.0,
                  w: float = 0.0, zdot: float = 0.0) -> None:
        v = self.params.v_min_mps if v is None else v
        x = [p[0], p[1], v, psi, w, p[2], zdot]
        if not all(math.isfinite(a) for a in x):
            raise ValueError("state must be finite")
        self.x = [float(a) for a in x]
        self.u = (v, 0.0, p[2])

    def step(self, u: Sequence[float], dt: float) -> None:
        p = self.params
        u = limit_command(u, p, self.u)
        self.u = u
        x = self.x
        k1 = derivatives(x, u, p)
        h = 0.5 * dt
        k2 = derivatives([a + h * k for a, k in zip(x, k1)], u, p)
        k3 = derivatives([a + h * k for a, k in zip(x, k2)], u, p)
        k4 = derivatives([a + dt * k for a, k in zip(x, k3)], u, p)
        s = dt / 6.0
        self.x = [a + s * (b1 + 2.0 * (b2 + b3) + b4) for a, b1, b2, b3, b4 in zip(x, k1, k2, k3, k4)]
        self.t += dt

    def state(self) -> dict:
        """t (s); p = (p_x, p_y, p_z) m (thesis/ENU frame); v m/s (ground speed);
        psi rad (heading from the x axis, counter-clockwise, wrapped to [-pi, pi));
        w rad/s (turn rate); zdot m/s; u = the limited command last applied."""
        px, py, v, psi, w, z, zd = self.x
        return {"t": self.t, "p": (px, py, z), "v": v,
                "psi": (psi + math.pi) % (2.0 * math.pi) - math.pi, "w": w, "zdot": zd,
                "u": self.u}


__all__ = ["FixedWingParams", "FixedWingPlant", "VMAX_BY_ROLE", "limit_command", "derivatives"]


class FixedWingFleet:
    """N fixed-wing plants behind the interface the sitl host drives (as QballPlant):
    ``step(commands, dt)``, ``state(i)`` with the keys the sensor models read, ``acceleration(i)``,
    ``get_x(i)`` padded to the 16 truth-log columns. A command is (v_c, w_c, p_zc, unused),
    carried on the DAQ link in HIL_ACTUATOR_CONTROLS.controls[0..2] (protocol/daq.py). The
    aircraft fly level: roll and pitch are the autopilot's business, not modelled (Section 2.1.2).
    """

    gravity_mps2 = 9.81

    def __init__(self, params: Sequence[FixedWingParams]):
        self.planes = [FixedWingPlant(p) for p in params]
        self.params = [_FleetParams(p) for p in params]
        self.n = len(self.planes)
        self.on_ground = [False] * self.n
        self.touchdown_speed_mps = [0.0] * self.n
        self.t = 0.0

    def set_state(self, i: int, p=(0.0, 0.0, 100.0), euler=(0.0, 0.0, 0.0), v=None, hover=False) -> None:
        self.planes[i].set_state(p=p, psi=euler[2])

    def step(self, commands: Sequence[Sequence[float]], dt: float) -> None:
        if len(commands) != self.n:
            raise ValueError(f"expected commands for {self.n} aircraft, got {len(commands)}")
        for plane, u in zip(self.planes, commands):
            plane.step(u[:3], dt)
        self.t += dt

    def state(self, i: int) -> dict:
        s = self.planes[i].state()
        c, sn = math.cos(s["psi"]), math.sin(s["psi"])
        return {"t": self.t, "p": s["p"], "euler": (0.0, 0.0, s["psi"]),
                "v": (s["v"] * c, s["v"] * sn, s["zdot"]), "w": (0.0, 0.0, s["w"]),
                "speed": s["v"], "u": s["u"], "on_ground": False}

    def acceleration(self, i: int) -> tuple[float, float, float]:
        pl = self.planes[i]
        d = derivatives(pl.x, pl.u, pl.params)
        px, py, v, psi, w, z, zd = pl.x
        c, s = math.cos(psi), math.sin(psi)
        # d/dt (v cos psi, v sin psi) and the altitude acceleration
        return (d[2] * c - v * s * w, d[2] * s + v * c * w, d[6])

    def get_x(self, i: int) -> list[float]:
        """Truth-log row: [p_x, p_y, p_z, 0, 0, psi, v_x, v_y, v_z, 0, 0, w, v, 0, 0, 0]."""
        s = self.state(i)
        return [*s["p"], 0.0, 0.0, s["euler"][2], *s["v"], 0.0, 0.0, s["w"][2], s["speed"], 0.0, 0.0, 0.0]


@dataclass(frozen=True)
class _FleetParams:
    """What the host reads from a vehicle's parameters."""

    plane: FixedWingParams
    gravity_mps2: float = 9.81

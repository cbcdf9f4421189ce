"""The Qball-X4 plant: nonlinear model (2.3)/(2.10), actuator lag (2.4), PWM mixing.

State (2.11), one vehicle, in the thesis frame (ENU global, FLU body, Z-Y-X Euler):

    X = [p (3), varphi (3), v (3), w_varphi (3), T_varphi (3), T_z (1)]   (16)

with p = [p_x, p_y, p_z] (m), varphi = [phi, theta, psi] (rad), v = p-dot (m/s),
w_varphi = varphi-dot (rad/s), T_varphi = [T_phi, T_theta, T_psi] and T_z the
effective attitude/altitude thrusts (2.6)-(2.9) in newtons.

Input: the four motor PWM commands v_r (dimensionless, the thesis's v_r), clamped
to [pwm_min, pwm_max]. Each motor follows T_r = K b/(s+b) v_r (2.4); because the lag
is linear and common to all motors, it is carried by the effective thrusts
T_varphi, T_z exactly as in (2.10).

Where this model departs from the printed equations, and why (docs/thesis-notes.md):

* f_1's third entry is cos(phi)cos(theta) as in (2.3); (2.10) misprints sin(phi)cos(theta).
* Rotational drag enters as ``+ d * rate`` (the A_1 X_4 of (2.10)) with Table 4.1's
  negative d, i.e. damping; (2.3)'s ``- d * rate`` with those values would be anti-damping.
* K_psi (Table 3.2: 4 N m) is read as yaw torque per unit PWM, the only dimensionally
  consistent reading: tau_psi = K_psi (v_1 + v_2 - v_3 - v_4) = 4 K_psi T_psi / K.
* A translational drag/wind force F = c (v_wind - v) is added (not in the thesis): a
  wind force needs one, and it is what lets an accelerometer see tilt in steady flight.
* Ground contact: the vehicle rests on the floor z = ground_z_m; it never falls through.

The right-hand side is written once over "columns" with a pluggable math module,
so the same code integrates one vehicle in plain floats (fast) or N vehicles as
numpy arrays of shape (N,) (vectorised swarm).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Sequence

import numpy as np

N_STATES = 16
# indices into X
PX, PY, PZ, PHI, THETA, PSI, VX, VY, VZ, WPHI, WTHETA, WPSI, TPHI, TTHETA, TPSI, TZ = range(16)


@dataclass(frozen=True)
class QballParams:
    """Physical parameters of one Qball-X4 (Tables 3.2 and 4.1)."""

    mass_kg: float = 1.4                       # m
    arm_length_m: float = 0.2                  # l
    armature_gain_N: float = 120.0             # K: thrust per unit PWM
    yaw_torque_gain_Nm: float = 4.0            # K_psi: yaw torque per unit PWM
    motor_bandwidth_radps: float = 15.0        # b
    inertia_kgm2: tuple[float, float, float] = (0.03, 0.03, 0.04)     # J_phi, J_theta, J_psi
    rot_drag_1ps: tuple[float, float, float] = (-0.01, -0.012, -0.009)  # d_phi, d_theta, d_psi
    gravity_mps2: float = 9.81                 # g
    pwm_min: float = 0.0                       # a motor cannot push (Section 3.8.3 lists +-0.1)
    pwm_max: float = 0.1                       # Section 3.8.3
    lin_drag_Nspm: float = 0.2                 # translational drag c (beyond the thesis)
    ground_z_m: float = 0.0                    # floor height

    def validate(self) -> None:
        bad = [n for n in ("mass_kg", "arm_length_m", "armature_gain_N", "yaw_torque_gain_Nm",
                           "motor_bandwidth_radps", "gravity_mps2")
               if not (math.isfinite(getattr(self, n)) and getattr(self, n) > 0)]
        bad += [f"inertia_kgm2[{i}]" for i, j in enumerate(self.inertia_kgm2)
                if not (math.isfinite(j) and j > 0)]
        bad += [f"rot_drag_1ps[{i}]" for i, d in enumerate(self.rot_drag_1ps) if not math.isfinite(d)]
        if not (math.isfinite(self.lin_drag_Nspm) and self.lin_drag_Nspm >= 0):
            bad.append("lin_drag_Nspm")
        if not (0 <= self.pwm_min < self.pwm_max):
            bad.append("pwm_min/pwm_max")
        if bad:
            raise ValueError("invalid Qball parameters: " + ", ".join(bad))

    @property
    def hover_pwm(self) -> float:
        """PWM per motor that holds a level hover: 4 K v = m g."""
        return self.mass_kg * self.gravity_mps2 / (4.0 * self.armature_gain_N)

    def off_nominal(self, inertia_scale: float = 1.0, drag_scale: float = 1.0) -> "QballParams":
        """The same vehicle with scaled true inertia and rotational drag."""
        return replace(self, inertia_kgm2=tuple(j * inertia_scale for j in self.inertia_kgm2),
                       rot_drag_1ps=tuple(d * drag_scale for d in self.rot_drag_1ps))


def effective_inputs(v: Sequence[float]) -> tuple[float, float, float, float]:
    """(2.6)-(2.9) applied to PWM: v_r -> u = [u_phi, u_theta, u_psi, u_z].

    In steady state T_r = K v_r, so these are the inputs that drive (2.19)/(2.16).
    """
    v1, v2, v3, v4 = v
    return ((v1 - v2) * 0.5, (v3 - v4) * 0.5, (v1 + v2 - v3 - v4) * 0.25,
            (v1 + v2 + v3 + v4) * 0.25)


class _Coeffs:
    """Per-vehicle constants of (2.10), precomputed (floats, or arrays for a swarm)."""

    def __init__(self, params: Sequence[QballParams], vector: bool):
        def col(f):
            vals = [f(p) for p in params]
            return np.array(vals, dtype=float) if vector else vals[0]

        self.inv_m4 = col(lambda p: 4.0 / p.mass_kg)
        self.g = col(lambda p: p.gravity_mps2)
        self.drag_over_m = col(lambda p: p.lin_drag_Nspm / p.mass_kg)
        self.d = [col(lambda p, i=i: p.rot_drag_1ps[i]) for i in range(3)]
        J = [col(lambda p, i=i: p.inertia_kgm2[i]) for i in range(3)]
        # A_2 of (2.10)
        self.a2 = [(J[1] - J[2]) / J[0], (J[2] - J[0]) / J[1], (J[0] - J[1]) / J[2]]
        # B of (2.10), with the yaw entry in the dimensionally consistent reading
        self.B = [col(lambda p: 2.0 * p.arm_length_m / p.inertia_kgm2[0]),
                  col(lambda p: 2.0 * p.arm_length_m / p.inertia_kgm2[1]),
                  col(lambda p: 4.0 * p.yaw_torque_gain_Nm / (p.armature_gain_N * p.inertia_kgm2[2]))]
        self.b = col(lambda p: p.motor_bandwidth_radps)
        self.Kb = col(lambda p: p.armature_gain_N * p.motor_bandwidth_radps)


def derivatives(X, u, wind, c: _Coeffs, m=math):
    """F(X, u) of (2.10) (with the corrections listed in the module docstring).

    ``X`` is 16 columns, ``u`` = [u_phi, u_theta, u_psi, u_z] (effective PWM inputs),
    ``wind`` = 3 wind-velocity columns (m/s). Columns are floats (m=math) or numpy
    arrays (m=numpy).
    """
    phi, theta, psi = X[PHI], X[THETA], X[PSI]
    cf, sf = m.cos(phi), m.sin(phi)
    ct, st = m.cos(theta), m.sin(theta)
    cp, sp = m.cos(psi), m.sin(psi)
    thrust_acc = c.inv_m4 * X[TZ]                 # 4 T_z / m
    vx, vy, vz = X[VX], X[VY], X[VZ]
    wp, wt, ws = X[WPHI], X[WTHETA], X[WPSI]
    b = c.b
    return [
        vx, vy, vz,
        wp, wt, ws,
        thrust_acc * (cf * st * cp + sf * sp) + c.drag_over_m * (wind[0] - vx),
        thrust_acc * (cf * st * sp - sf * cp) + c.drag_over_m * (wind[1] - vy),
        thrust_acc * (cf * ct) - c.g + c.drag_over_m * (wind[2] - vz),
        c.d[0] * wp + c.a2[0] * wt * ws + c.B[0] * X[TPHI],
        c.d[1] * wt + c.a2[1] * wp * ws + c.B[1] * X[TTHETA],
        c.d[2] * ws + c.a2[2] * wp * wt + c.B[2] * X[TPSI],
        -b * X[TPHI] + c.Kb * u[0],
        -b * X[TTHETA] + c.Kb * u[1],
        -b * X[TPSI] + c.Kb * u[2],
        -b * X[TZ] + c.Kb * u[3],
    ]


def rk4_step(X, u, wind, c: _Coeffs, dt: float, m=math):
    """One classical Runge-Kutta step with the input held over [t, t+dt]."""
    k1 = derivatives(X, u, wind, c, m)
    h = 0.5 * dt
    k2 = derivatives([x + h * k for x, k in zip(X, k1)], u, wind, c, m)
    k3 = derivatives([x + h * k for x, k in zip(X, k2)], u, wind, c, m)
    k4 = derivatives([x + dt * k for x, k in zip(X, k3)], u, wind, c, m)
    s = dt / 6.0
    return [x + s * (a + 2.0 * (bb + cc) + d) for x, a, bb, cc, d in zip(X, k1, k2, k3, k4)]


@dataclass
class WindField:
    """Constant wind plus an optional sinusoidal gust, per axis (m/s, ENU)."""

    mean_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gust_amp_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gust_period_s: float = 10.0

    def at(self, t: float) -> tuple[float, float, float]:
        if not any(self.gust_amp_mps):
            return self.mean_mps
        s = math.sin(2.0 * math.pi * t / self.gust_period_s)
        return tuple(mu + a * s for mu, a in zip(self.mean_mps, self.gust_amp_mps))


VECTOR_MIN = 4  # from this many vehicles on, numpy columns beat per-vehicle floats


@dataclass
class QballPlant:
    """N Qball-X4 vehicles integrated together: ``step(pwm, dt)``.

    ``pwm`` is a sequence of N four-element PWM vectors v_r (motor order 1..4 of
    (2.3)). Below VECTOR_MIN vehicles each is integrated in plain floats; above,
    all are integrated at once as numpy columns. Both paths share ``derivatives``.
    """

    params: list[QballParams]
    wind: WindField = field(default_factory=WindField)

    def __post_init__(self) -> None:
        for p in self.params:
            p.validate()
        self.n = len(self.params)
        self.vector = self.n >= VECTOR_MIN
        self._cs = [_Coeffs([p], vector=False) for p in self.params]
        if self.vector:
            self._c = _Coeffs(self.params, vector=True)
            self._X = [np.zeros(self.n) for _ in range(N_STATES)]
        else:
            self._Xs = [[0.0] * N_STATES for _ in range(self.n)]
        self.t = 0.0
        self.on_ground = [True] * self.n
        self.touchdown_speed_mps = [0.0] * self.n
        self._u = [(0.0, 0.0, 0.0, 0.0)] * self.n
        for i in range(self.n):
            self.set_state(i, p=(0.0, 0.0, self.params[i].ground_z_m))

    # -- state access ---------------------------------------------------------
    def get_x(self, i: int) -> list[float]:
        """The 16-state vector X of vehicle i, as floats."""
        if self.vector:
            return [float(col[i]) for col in self._X]
        return list(self._Xs[i])

    def set_x(self, i: int, x: Sequence[float]) -> None:
        if len(x) != N_STATES or not all(math.isfinite(v) for v in x):
            raise ValueError(f"state must be {N_STATES} finite numbers")
        if self.vector:
            for col, v in zip(self._X, x):
                col[i] = v
        else:
            self._Xs[i] = [float(v) for v in x]
        self.on_ground[i] = x[PZ] <= self.params[i].ground_z_m + 1e-9

    def set_state(self, i: int, p=(0.0, 0.0, 0.0), euler=(0.0, 0.0, 0.0),
                  v=(0.0, 0.0, 0.0), hover: bool = False) -> None:
        """Place vehicle i; ``hover`` pre-loads the thrust states for a level hover."""
        x = [0.0] * N_STATES
        x[PX:PZ + 1] = p
        x[PHI:PSI + 1] = euler
        x[VX:VZ + 1] = v
        if hover:
            x[TZ] = self.params[i].mass_kg * self.params[i].gravity_mps2 / 4.0
        self.set_x(i, x)

    def state(self, i: int) -> dict:
        """Documented state dict of vehicle i (thesis frame, SI units)."""
        x = self.get_x(i)
        return {
            "t": self.t,
            "p": tuple(x[PX:PZ + 1]),           # position, m (ENU)
            "euler": tuple(x[PHI:PSI + 1]),     # phi, theta, psi, rad
            "v": tuple(x[VX:VZ + 1]),           # velocity, m/s
            "w": tuple(x[WPHI:WPSI + 1]),       # Euler-angle rates, rad/s
            "T_att": tuple(x[TPHI:TPSI + 1]),   # T_phi, T_theta, T_psi, N
            "T_z": x[TZ],                       # effective altitude thrust, N
            "on_ground": self.on_ground[i],
        }

    def acceleration(self, i: int) -> tuple[float, float, float]:
        """Translational acceleration p-ddot of vehicle i now (for the accelerometer)."""
        if self.on_ground[i]:
            return (0.0, 0.0, 0.0)
        d = derivatives(self.get_x(i), self._u[i], self.wind.at(self.t), self._cs[i])
        return (d[VX], d[VY], d[VZ])

    # -- integration ------------------------------------------------------------
    def _inputs(self, pwm: Sequence[Sequence[float]]) -> list[tuple[float, float, float, float]]:
        if len(pwm) != self.n:
            raise ValueError(f"expected PWM for {self.n} vehicles, got {len(pwm)}")
        us = []
        for p, v in zip(self.params, pwm):
            if len(v) != 4:
                raise ValueError("each vehicle takes four PWM values")
            # NaN/inf are treated as motor off: a broken command must not poison the state
            vs = [min(p.pwm_max, max(p.pwm_min, x)) if math.isfinite(x) else 0.0 for x in v]
            us.append(effective_inputs(vs))
        return us

    def step(self, pwm: Sequence[Sequence[float]], dt: float) -> None:
        """Advance every vehicle by dt seconds with PWM held (zero-order hold)."""
        us = self._inputs(pwm)
        self._u = us
        wind = self.wind.at(self.t)
        if self.vector:
            ucols = [np.array([u[k] for u in us]) for k in range(4)]
            self._X = rk4_step(self._X, ucols, wind, self._c, dt, m=np)
            for i in range(self.n):
                self._contact(i)
        else:
            for i in range(self.n):
                self._Xs[i] = rk4_step(self._Xs[i], us[i], wind, self._cs[i], dt)
                self._contact(i)
        self.t += dt

    def _contact(self, i: int) -> None:
        """Floor contact: the vehicle rests on z = ground, level, with friction."""
        g0 = self.params[i].ground_z_m
        if self.vector:
            z, vz = self._X[PZ][i], self._X[VZ][i]
        else:
            z, vz = self._Xs[i][PZ], self._Xs[i][VZ]
        if z > g0:
            self.on_ground[i] = False
            return
        if not self.on_ground[i]:
            self.touchdown_speed_mps[i] = -vz
        self.on_ground[i] = True
        x = self.get_x(i)
        x[PZ] = g0
        x[VX] = x[VY] = x[VZ] = 0.0
        x[PHI] = x[THETA] = 0.0       # the landing gear levels it
        x[WPHI] = x[WTHETA] = x[WPSI] = 0.0
        if self.vector:
            for k in (PZ, VX, VY, VZ, PHI, THETA, WPHI, WTHETA, WPSI):
                self._X[k][i] = x[k]
        else:
            self._Xs[i] = x

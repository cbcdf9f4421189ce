"""Backstepping attitude control, indirect (4.34)-(4.47) and direct (4.55)-(4.57) adaptive,
and the chapter-4 controllers built on it.

Per attitude axis i (roll, pitch, yaw), with b_i = sigma_i/J_i the input gain of (4.7) and
abar = [a1_i/b_i, a2_i/b_i, 1/b_i]:

    z6 = phi_i - phi_di,  alpha7 = -k6 z6 + phi_di-dot,  zbar7 = w_i - alpha7        (4.40)-(4.42)
    alpha7-dot = -k6 (w_i - phi_di-dot) + phi_di-ddot
    T_i = -a1hat w_i - a2hat f2_i + a3hat alpha7-dot - k7 a3hat zbar7 - z6            (4.46)

Reading of (4.46): it prints "k7 a3hat z7" with z7 = b^-1 zbar7 (4.44). Only the reading
k7 a3hat zbar7 (= k7 z7 with b^-1 replaced by its estimate) gives the z7-dot = -k7 z7 - z6 of
(4.47) and the -k7 b z7^2 of (4.53); the literal one would feed back k7 a3hat^2 zbar7. We use
the former. T_i is a thrust (N) of (4.7); the PWM input is u_i = T_i/K, the steady-state
inverse of the motor lag (4.8) (Remark 4.4.4 treats (4.46) as the PWM signal directly). The
linearised loop including the lag is checked in tests/test_adaptive_attitude.py.

Yaw: (4.46) covers i = 3 too. With K_psi read as yaw torque per unit PWM (sitl/qball.py),
b_3 = 4 K_psi/(K J_psi) per newton of T_psi (the printed 4 K_psi/J_psi would be per unit PWM).

phi_d-dot and phi_d-ddot: phi_d comes out of the position law through (4.22)-(4.23); its
analytic derivatives would need the third derivative of the position error. We pass phi_d
through a critically damped second-order command filter (omega_n = 40 rad/s by default) whose
states give (phi_dc, phi_dc-dot, phi_dc-ddot) consistently (command-filtered backstepping);
the loop tracks phi_dc. No measured signal is differentiated.

Indirect adaptation: ``AttitudeLS3`` (4.36)-(4.38) per axis (sign-corrected regressor, see
ls_identification.py). Direct adaptation (4.55)-(4.57): the Lyapunov derivative (4.56)
contains -theta~' Y with Y = [w zbar7, f2 zbar7, -alpha7-dot zbar7]', so the cancelling law is
theta-hat-dot = +gamma Y. The printed (4.57) has -gamma Y, which doubles the cross term
instead of cancelling it (tests show both). theta-hat_3 is projected onto its bounds (it
multiplies the damping term); Euler integration (gamma is small). gamma = 0.05 by default
(thesis silent; a few seconds of adaptation on the excitation of a position step).

Vertical channel: the position law gets p_z, v_z and v_z-dot from backstepping.VerticalObserver
(driven by the thrust state T_z = K est.thrust_z and the attitude through (4.4), corrected by the
estimated altitude; ``pos.vz_obs_radps``, 0 = use the estimate directly); x/y come from the
estimate. See backstepping.py and docs/controllers.md ("Chapter 4 in the real pipeline").

Controllers registered here (Section 4.7.1):
  ppb_indirect (3) = PPB backstepping position + indirect adaptive attitude (proposed)
  ppb_direct   (4) = PPB backstepping position + direct adaptive attitude (Section 4.6)
  benchmark2   (5) = plain backstepping position + (4.46) with nominal Table 4.1 parameters
  benchmark3   (6) = PPB backstepping position + (4.46) with nominal Table 4.1 parameters
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
import scipy.linalg as la

from onboard.control.alqt import DtClock, angles_from_f1
from onboard.control.gains import with_overrides
from onboard.control.backstepping import (PPB_ALTITUDE_472, PPB_LATERAL_STABLE, BacksteppingGains,
                                          BacksteppingPosition, PPBParams, VerticalObserver)
from onboard.control.base import ControlCommand, Estimate, Reference
from onboard.control.ls_identification import CH4_LS, AttitudeLS3, LSParams
from onboard.control.registry import register
from sitl.qball import QballParams

AXES = ("phi", "theta", "psi")
_KEYS = tuple(("T_" + a, "z6_" + a, "sat_" + a, "a1_" + a, "a2_" + a, "a3_" + a) for a in AXES)


def wrap_pi(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def input_gains(params: QballParams) -> tuple[float, float, float]:
    """b_i of (4.7) per newton of T_i: 2l/J_phi, 2l/J_theta, 4K_psi/(K J_psi)."""
    J = params.inertia_kgm2
    l2 = 2.0 * params.arm_length_m
    return l2 / J[0], l2 / J[1], 4.0 * params.yaw_torque_gain_Nm / (params.armature_gain_N * J[2])


def abar(params: QballParams) -> list[tuple[float, float, float]]:
    """theta*_i = [a1_i/b_i, a2_i/b_i, 1/b_i] of (4.35) for the given (e.g. Table 4.1) values."""
    J = params.inertia_kgm2
    a2 = ((J[1] - J[2]) / J[0], (J[2] - J[0]) / J[1], (J[0] - J[1]) / J[2])
    out = []
    for i, bi in enumerate(input_gains(params)):
        out.append((params.rot_drag_1ps[i] / bi, a2[i] / bi, 1.0 / bi))
    return out


def yaw_ls_params(base: LSParams, params: QballParams) -> LSParams:
    """LS parameters for the yaw axis: theta_3 = K J_psi/(4 K_psi), J_psi in [0.01, 0.1]."""
    s = params.armature_gain_N / (4.0 * params.yaw_torque_gain_Nm)
    lo, hi = 0.01 * s, 0.1 * s
    th0 = list(base.theta0)
    th0[2] = min(hi, max(lo, th0[2]))
    return replace(base, lower=lo, upper=hi, theta0=tuple(th0))


class CommandFilter:
    """x-ddot = wn^2 (r - x) - 2 zeta wn x-dot, exact ZOH; yields (x, x-dot, x-ddot).

    ``angle=True`` feeds the filter the target unwrapped next to its state (yaw).
    """

    def __init__(self, wn: float, zeta: float = 1.0, h: float = 0.005, angle: bool = False):
        self.wn, self.zeta, self.angle = wn, zeta, angle
        self._A = np.array([[0.0, 1.0], [-wn * wn, -2.0 * zeta * wn]])
        self._B = np.array([0.0, wn * wn])
        self._cache: dict = {}
        self._coef = self._disc(h)
        self.h = h
        self.reset()

    def _disc(self, h):
        key = round(h, 9)
        if key not in self._cache:
            M = np.zeros((3, 3))
            M[:2, :2], M[:2, 2] = self._A, self._B
            E = la.expm(M * h)
            self._cache[key] = (float(E[0, 0]), float(E[0, 1]), float(E[1, 0]), float(E[1, 1]),
                                float(E[0, 2]), float(E[1, 2]))
        return self._cache[key]

    def reset(self) -> None:
        self.x = self.xd = 0.0
        self.started = False

    def update(self, r: float, dt: float) -> tuple[float, float, float]:
        if not self.started:
            self.x, self.xd, self.started = r, 0.0, True
        elif self.angle:
            r = self.x + wrap_pi(r - self.x)
        if dt > 0.0 and self.started:
            a, b, c, d, e, f = self._coef if abs(dt - self.h) < 1e-12 else self._disc(dt)
            self.x, self.xd = a * self.x + b * self.xd + e * r, c * self.x + d * self.xd + f * r
        xdd = self.wn * self.wn * (r - self.x) - 2.0 * self.zeta * self.wn * self.xd
        if self.angle:
            self.x = wrap_pi(self.x)
        return self.x, self.xd, xdd


def backstepping_T(z6: float, w: float, w_d: float, acc_d: float, f2: float,
                   a1: float, a2: float, a3: float, k6: float, k7: float):
    """(4.40)-(4.46) for one axis: returns (T_i in N, zbar7, alpha7-dot)."""
    alpha7 = -k6 * z6 + w_d                            # (4.42)
    zb7 = w - alpha7                                   # (4.40)
    a7d = -k6 * (w - w_d) + acc_d                      # chain rule of (4.42)
    T = -a1 * w - a2 * f2 + a3 * a7d - k7 * a3 * zb7 - z6   # (4.46), see module docstring
    return T, zb7, a7d


def direct_update_rate(w: float, f2: float, zb7: float, a7d: float, gamma: float):
    """theta-hat-dot of the direct law: +gamma [w zbar7, f2 zbar7, -alpha7-dot zbar7]."""
    return gamma * w * zb7, gamma * f2 * zb7, -gamma * a7d * zb7


def direct_update_rate_printed(w, f2, zb7, a7d, gamma):
    """(4.57) as printed (leading minus): does not cancel the cross term of (4.56)."""
    return tuple(-v for v in direct_update_rate(w, f2, zb7, a7d, gamma))


@dataclass
class AttitudeBSGains:
    k6: float = 5.0                    # Section 4.7.1
    k7: float = 5.0
    cmd_wn_radps: float = 40.0         # command filter for phi_d derivatives
    cmd_zeta: float = 1.0
    u_att_max: float = 0.025           # Remark 3.6.4
    gamma: float = 0.05                # direct adaptation gain (4.57)
    ls: LSParams = CH4_LS              # indirect: (4.38) parameters of 4.7.1


@dataclass
class Chapter4Gains:
    pos: BacksteppingGains = field(default_factory=BacksteppingGains)
    att: AttitudeBSGains = field(default_factory=AttitudeBSGains)
    ppb_lateral: PPBParams = PPB_LATERAL_STABLE   # 4.7.2 with rho_linf 0.08 -> 0.7 m (backstepping.py)
    ppb_altitude: PPBParams = PPB_ALTITUDE_472


class Chapter4Controller:
    """Backstepping position (plain or PPB) + backstepping attitude (nominal/indirect/direct)."""

    def __init__(self, params: QballParams = QballParams(), gains: Chapter4Gains | None = None,
                 ppb: bool = True, adaptation: str = "indirect", name: str = "ppb_indirect"):
        if adaptation not in ("none", "indirect", "direct"):
            raise ValueError("adaptation must be none, indirect or direct")
        self.name = name
        self.params = params
        self.g = gains or Chapter4Gains()
        self.adaptation = adaptation
        m, g0, K, b = (params.mass_kg, params.gravity_mps2, params.armature_gain_N,
                       params.motor_bandwidth_radps)
        self.K = K
        self.pos = BacksteppingPosition(m, g0, K, b, self.g.pos,
                                        self.g.ppb_lateral if ppb else None,
                                        self.g.ppb_altitude if ppb else None)
        a = self.g.att
        self.cf = [CommandFilter(a.cmd_wn_radps, a.cmd_zeta), CommandFilter(a.cmd_wn_radps, a.cmd_zeta),
                   CommandFilter(a.cmd_wn_radps, a.cmd_zeta, angle=True)]
        self.nominal = abar(params)
        lsp = [a.ls, a.ls, yaw_ls_params(a.ls, params)]
        self.bounds = [(p.lower, p.upper) for p in lsp]
        if adaptation == "indirect":
            self.ls = [AttitudeLS3(K, b, p) for p in lsp]
        self.vobs = VerticalObserver(self.g.pos.vz_obs_radps) if self.g.pos.vz_obs_radps > 0 else None
        self.clock = DtClock()
        self.reset()

    def reset(self) -> None:
        self.pos.reset()
        if self.vobs is not None:
            self.vobs.reset()
        self.clock.reset()
        for f in self.cf:
            f.reset()
        if self.adaptation == "indirect":
            for ls in self.ls:
                ls.reset()
        # the direct law starts from the nominal Table 4.1 values (thesis silent): starting it
        # from the indirect law's theta0 (a1 = -0.75) would be rate *anti*-damping until the
        # slow gradient law corrects it.
        self.theta = [list(t) for t in self.nominal]

    def update(self, est: Estimate, ref: Reference) -> ControlCommand:
        dt = self.clock(est.t)
        a = self.g.att
        phi, th, psi = est.euler
        w = est.rates
        Tz = self.K * est.thrust_z
        p, v, vz_dot = est.p, est.v, None
        if self.vobs is not None:
            m, g0 = self.params.mass_kg, self.params.gravity_mps2
            a_m = 4.0 * math.cos(phi) * math.cos(th) * Tz / m - g0          # (4.4)
            z_o, v_o, vz_dot = self.vobs.update(dt, est.p[2], est.v[2], a_m, hold=est.on_ground)
            p, v = (est.p[0], est.p[1], z_o), (est.v[0], est.v[1], v_o)
        f1x, f1y, uz, terms = self.pos.update(est.t, p, v, est.euler, w, Tz,
                                              ref.p, ref.v, ref.a, vz_dot=vz_dot)
        if self.vobs is not None:
            terms["z_obs"], terms["vz_obs"], terms["dz_obs"] = p[2], v[2], self.vobs.d
        if ref.euler is not None:
            targets = ref.euler
            lim = False
        else:
            phi_d, th_d, lim = angles_from_f1(f1x, f1y, psi, self.g.pos.tilt_max_rad)
            targets = (phi_d, th_d, ref.psi)
        f2 = (w[1] * w[2], w[0] * w[2], w[0] * w[1])
        airborne = not est.on_ground
        u = [0.0, 0.0, 0.0]
        euler_d = []
        ang = (phi, th, psi)
        for i in range(3):
            xd, xdd, xddd = self.cf[i].update(targets[i], dt)
            euler_d.append(xd)
            if self.adaptation == "indirect":
                self.theta[i] = self.ls[i].update(w[i], f2[i], est.u_prev[i], dt, adapt=airborne)
            a1, a2, a3 = self.theta[i]
            z6 = ang[i] - xd if i < 2 else wrap_pi(ang[i] - xd)
            T, zb7, a7d = backstepping_T(z6, w[i], xdd, xddd, f2[i], a1, a2, a3, a.k6, a.k7)
            if self.adaptation == "direct" and airborne and dt > 0.0:
                d1, d2, d3 = direct_update_rate(w[i], f2[i], zb7, a7d, a.gamma)
                t = self.theta[i]
                lo, hi = self.bounds[i]
                self.theta[i] = [t[0] + dt * d1, t[1] + dt * d2, min(hi, max(lo, t[2] + dt * d3))]
            ui = T / self.K
            kT, kz, ks, k1, k2, k3 = _KEYS[i]
            if abs(ui) > a.u_att_max:
                ui = a.u_att_max if ui > 0 else -a.u_att_max
                terms[ks] = 1.0
            u[i] = ui
            terms[kT] = T
            terms[kz] = z6
            if self.adaptation != "none":
                terms[k1], terms[k2], terms[k3] = self.theta[i]
        terms["tilt_lim"] = float(lim)
        return ControlCommand(u=(u[0], u[1], u[2], uz), euler_d=tuple(euler_d), terms=terms)


def make_ch4_gains(gains: dict | None) -> Chapter4Gains:
    """Default chapter-4 gains with dotted-path overrides ('pos.k1', 'att.gamma', 'ppb_lateral.rho_inf_m')."""
    return with_overrides(Chapter4Gains(), gains)


def _mk(ppb: bool, adaptation: str, name: str):
    def factory(params: QballParams = QballParams(), gains: dict | None = None):
        return Chapter4Controller(params, make_ch4_gains(gains), ppb=ppb, adaptation=adaptation,
                                  name=name)
    return factory


register("ppb_indirect", 3, _mk(True, "indirect", "ppb_indirect"), Chapter4Gains)
register("ppb_direct", 4, _mk(True, "direct", "ppb_direct"), Chapter4Gains)
register("benchmark2", 5, _mk(False, "none", "benchmark2"), Chapter4Gains)
register("benchmark3", 6, _mk(True, "none", "benchmark3"), Chapter4Gains)

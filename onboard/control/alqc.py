"""ALQC: adaptive linear quadratic control of roll/pitch, chapter 5 (5.10), (5.19)-(5.26).

Attitude model (5.7)-(5.10) with the integral state, per roll/pitch axis,

    x = [int(phi - phi_d) dt, phi - phi_d, phi-dot, varsigma],  x-dot = A x + B u + d,
    A = [[0,1,0,0],[0,0,1,0],[0,0,0,1],[0,0,0,-b]],  B = [0, 0, 0, sigma K b theta]',

theta = 1/J, sigma = 2l (sigma_psi K = 4 K_psi with K_psi read as yaw torque per unit PWM:
the yaw channel's B would be 4 K_psi b/J_psi = 6000 s^-3 per PWM, not the sigma K b/J =
7.2e5 of a literal (5.10) with sigma_psi = 4 K_psi; yaw uses pid.yaw_law here anyway).
varsigma = phi-ddot = sigma K theta T/K is the fictitious state. The nominal LQR (5.20)-(5.24)
gives K_c(theta); ALQC (5.26) applies K_c(theta-hat) with theta-hat from the LS (5.19).

Findings (tests/test_alqc_amc.py, docs/controllers.md):

* Table 5.1 is not reproduced by the stated Q = diag(150, 0, 20000, 25), R = 30000 on (5.10):
  e.g. k1 = sqrt(Q11/R) = 0.0707 for every theta, printed 0.01826 (= sqrt(10/R)).
* With that Q the optimal attitude loop is very slow (dominant poles -0.21 +- 0.21j rad/s: the
  weight sits on the rate, none on the angle) and the cascade with the reference-angle PD
  (5.15) K_P = 0.7, K_D = 0.4 is unstable for every theta in [5, 77] (linearised cascade
  (5.1)-(5.2) small angle + (5.10) + (5.15)). It is stable only for PD gains too small to fly.
* Nearest stable choice, our default for flight: the printed diagonal with the e / phi-dot
  weights exchanged, Q = diag(150, 20000, 0, 25), and the fourth state taken as the thrust
  state T/K in PWM units (the state the estimator provides, independent of theta-hat), i.e.
  the realisation A[2,3] = sigma K theta, B = [0,0,0,b]' (similar to (5.10) by
  varsigma = sigma K theta T/K). In the varsigma realisation the weight 25 on varsigma^2
  (rad^2/s^4) dominates and the cascade is still unstable; on (T/K)^2 it is negligible.
  Attitude poles then ~ -13 +- 20j, -26, -0.09 at theta = 25.6; the PD cascade is stable for
  every matched theta in [5, 77] and for every under-estimate theta-hat <= theta*.
  ``design="thesis"`` keeps the printed weights and (5.10) literally (for comparison runs).

No ARE is solved per step: ``GainTable`` precomputes K_c on a uniform theta grid with dK/dtheta
(central difference of scipy's ARE) and evaluates a cubic Hermite interpolant, ~2 us.
Its error against scipy over [5, 77] is tested (~1e-6 relative with the default 0.5 step).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg as la

from onboard.control.alqt import (AltitudePID, AltitudePIDGains, DtClock, PositionPDGains,
                                  ReferenceAnglePD, make_gains)
from onboard.control.base import ControlCommand, Estimate, Reference
from onboard.control.ls_identification import CH5_LS, AngleInertiaLS, LSParams
from onboard.control.pid import yaw_law
from onboard.control.registry import register
from sitl.qball import QballParams

THESIS_Q = (150.0, 0.0, 20000.0, 25.0)   # 5.8.3, on [int e, e, phi-dot, varsigma]
THESIS_R = 30000.0
FLY_Q = (150.0, 20000.0, 0.0, 25.0)      # nearest stable choice, on [int e, e, phi-dot, T/K]
TABLE_5_1 = (  # printed candidate gains (k1..k4) for Omega^1..Omega^11
    (0.018257418, 0.066549024, 0.029999841, 0.641136268),
    (0.018257418, 0.063712188, 0.019879852, 0.805576366),
    (0.018257418, 0.062640956, 0.016173044, 0.923532064),
    (0.018257418, 0.062034229, 0.014101452, 1.019855195),
    (0.018257418, 0.061629867, 0.012732009, 1.102934544),
    (0.018257418, 0.061335083, 0.011739312, 1.176831973),
    (0.018257418, 0.061107543, 0.010976320, 1.243882949),
    (0.018257418, 0.060924803, 0.010365603, 1.305577123),
    (0.018257418, 0.060773698, 0.009861993, 1.362933702),
    (0.018257418, 0.060645928, 0.009437131, 1.416686371),
    (0.018257418, 0.060535963, 0.009072189, 1.467384069),
)


def attitude_model(theta: float, sigma_K: float, b: float, realization: str = "varsigma"):
    """(A, B) of (5.10) ('varsigma') or of the equivalent thrust-state realisation ('tau')."""
    A = np.zeros((4, 4))
    A[0, 1] = A[1, 2] = A[2, 3] = 1.0
    A[3, 3] = -b
    B = np.zeros((4, 1))
    if realization == "varsigma":
        B[3, 0] = sigma_K * b * theta
    elif realization == "tau":
        A[2, 3] = sigma_K * theta
        B[3, 0] = b
    else:
        raise ValueError("realization must be 'varsigma' or 'tau'")
    return A, B


def lqr_gain(theta: float, Q, R: float, sigma_K: float, b: float,
             realization: str = "varsigma") -> np.ndarray:
    """K_c = R^-1 B'P of (5.22)-(5.23) at theta (scipy ARE)."""
    A, B = attitude_model(theta, sigma_K, b, realization)
    P = la.solve_continuous_are(A, B, np.diag(np.asarray(Q, dtype=float)), np.array([[R]]))
    return (B.T @ P / R).ravel()


_TABLES: dict = {}


class GainTable:
    """K_c(theta) on a uniform grid with cubic Hermite interpolation (plain floats per call).

    Nodes hold K and dK/dtheta (central difference of two nearby AREs); tables are cached per
    design so that building several controllers costs one table.
    """

    def __init__(self, lo: float, hi: float, Q, R: float, sigma_K: float, b: float,
                 realization: str, step: float = 0.5):
        n = max(2, int(math.ceil((hi - lo) / step)) + 1)
        self.lo, self.hi = lo, hi
        self.h = (hi - lo) / (n - 1)
        self.n = n
        key = (lo, hi, tuple(Q), R, sigma_K, b, realization, n)
        if key not in _TABLES:
            d = 1e-4 * self.h
            ks, dks = [], []
            for i in range(n):
                th = lo + i * self.h
                ks.append([float(v) for v in lqr_gain(th, Q, R, sigma_K, b, realization)])
                kp = lqr_gain(th + d, Q, R, sigma_K, b, realization)
                km = lqr_gain(th - d, Q, R, sigma_K, b, realization)
                dks.append([float(v) * self.h for v in (kp - km) / (2 * d)])   # scaled to a cell
            _TABLES[key] = (ks, dks)
        self.k, self.dk = _TABLES[key]

    def __call__(self, theta: float) -> list[float]:
        x = (min(self.hi, max(self.lo, theta)) - self.lo) / self.h
        i = min(self.n - 2, int(x))
        t = x - i
        t2, t3 = t * t, t * t * t
        h00, h10, h01, h11 = 2 * t3 - 3 * t2 + 1, t3 - 2 * t2 + t, -2 * t3 + 3 * t2, t3 - t2
        k0, k1, d0, d1 = self.k[i], self.k[i + 1], self.dk[i], self.dk[i + 1]
        return [h00 * k0[j] + h10 * d0[j] + h01 * k1[j] + h11 * d1[j] for j in range(4)]


@dataclass
class Chapter5Gains:
    """Section 5.8.3 values; see the module docstring for the attitude weights."""

    design: str = "fly"                    # "fly": FLY_Q on the T/K realisation; "thesis": printed
    R: float = THESIS_R
    ls: LSParams = CH5_LS
    u_att_max: float = 0.025               # Remark 3.6.4
    int_limit_rad_s: float = 0.5           # |int(phi - phi_d)| bound (anti-windup; thesis silent)
    yaw_kp: float = 0.015
    yaw_kd: float = 0.004
    table_step: float = 0.5                # theta grid step of the ALQC gain table
    pos: PositionPDGains = field(default_factory=lambda: PositionPDGains(0.7, 0.4))
    alt: AltitudePIDGains = field(default_factory=AltitudePIDGains)

    @property
    def Q(self):
        return FLY_Q if self.design == "fly" else THESIS_Q

    @property
    def realization(self) -> str:
        return "tau" if self.design == "fly" else "varsigma"


class Chapter5Axis:
    """One roll/pitch axis: LS (5.19), integral state, u = -K(theta-hat) x."""

    def __init__(self, params: QballParams, gains: Chapter5Gains, gain_fn):
        self.sK = 2.0 * params.arm_length_m * params.armature_gain_N
        self.real = gains.realization
        if not gains.ls.lower > 0:
            raise ValueError("theta = 1/J needs a positive lower bound")
        self.ls = AngleInertiaLS(self.sK, params.motor_bandwidth_radps, gains.ls)
        self.gain_fn = gain_fn     # theta -> (K list, extra terms dict)
        self.umax = gains.u_att_max
        self.ilim = gains.int_limit_rad_s
        self.reset()

    def reset(self) -> None:
        self.ls.reset()
        self.xi = 0.0
        self.last_u = 0.0

    def update(self, ang, rate, tau, ang_d, u_applied, dt, airborne):
        th = self.ls.update(ang, u_applied, dt, adapt=airborne)
        e = ang - ang_d
        # conditional integration: not on the ground, not while the output is saturated
        # in the direction the integral would push it further
        if airborne and dt > 0.0 and not (abs(self.last_u) >= self.umax and e * self.last_u < 0.0):
            self.xi = min(self.ilim, max(-self.ilim, self.xi + e * dt))
        K, extra = self.gain_fn(th)
        x4 = tau if self.real == "tau" else self.sK * th * tau    # varsigma = sigma K theta T/K
        u = -(K[0] * self.xi + K[1] * e + K[2] * rate + K[3] * x4)
        sat = abs(u) > self.umax
        if sat:
            u = self.umax if u > 0 else -self.umax
        self.last_u = u
        return u, th, sat, K, extra


class Chapter5Controller:
    """PD reference angle (5.15) + PID altitude (5.16) + yaw_law + an adaptive roll/pitch law."""

    name = "chapter5"

    def __init__(self, params: QballParams, gains: Chapter5Gains, gain_fn_factory):
        self.params = params
        self.g = gains
        self.roll = Chapter5Axis(params, gains, gain_fn_factory(0))
        self.pitch = Chapter5Axis(params, gains, gain_fn_factory(1))
        self.pos = ReferenceAnglePD(gains.pos, params.gravity_mps2)
        self.alt = AltitudePID(gains.alt, params)
        self.clock = DtClock()

    def reset(self) -> None:
        for part in (self.roll, self.pitch, self.pos, self.alt, self.clock):
            part.reset()

    def update(self, est: Estimate, ref: Reference) -> ControlCommand:
        dt = self.clock(est.t)
        phi, th, psi = est.euler
        wp, wt, ws = est.rates
        tp, tt, _ = est.thrust_att
        lim = False
        if ref.euler is not None:
            phi_d, th_d, psi_d = ref.euler
        else:
            phi_d, th_d, _, _, lim = self.pos.update(est.p, est.v, ref.p, ref.v, ref.a, psi, dt)
            psi_d = ref.psi
        air = not est.on_ground
        up, thp, sp, Kp, xp = self.roll.update(phi, wp, tp, phi_d, est.u_prev[0], dt, air)
        ut, tht, st, Kt, xt = self.pitch.update(th, wt, tt, th_d, est.u_prev[1], dt, air)
        us = yaw_law(psi_d, psi, ws, self.g.yaw_kp, self.g.yaw_kd)
        uz, ff_z = self.alt.update(est.p[2], est.v[2], ref.p[2], ref.v[2],
                                   math.cos(phi) * math.cos(th), dt, freeze=est.on_ground)
        terms = {"th_phi": thp, "th_theta": tht, "xi_phi": self.roll.xi, "xi_theta": self.pitch.xi,
                 "ff_z": ff_z, "sat_phi": float(sp), "sat_theta": float(st), "tilt_lim": float(lim)}
        for j in range(4):
            terms[f"k{j + 1}_phi"] = Kp[j]
            terms[f"k{j + 1}_theta"] = Kt[j]
        terms.update(xp)
        terms.update(xt)
        return ControlCommand(u=(up, ut, us, uz), euler_d=(phi_d, th_d, psi_d), terms=terms)


class ALQCController(Chapter5Controller):
    """"alqc": K_c follows theta-hat through the precomputed ``GainTable`` (5.26)."""

    name = "alqc"

    def __init__(self, params: QballParams = QballParams(), gains: Chapter5Gains | None = None):
        gains = gains or Chapter5Gains()
        sK = 2.0 * params.arm_length_m * params.armature_gain_N
        self.table = GainTable(gains.ls.lower, gains.ls.upper, gains.Q, gains.R, sK,
                               params.motor_bandwidth_radps, gains.realization, gains.table_step)
        empty: dict = {}
        super().__init__(params, gains, lambda axis: (lambda th: (self.table(th), empty)))


def make_ch5_gains(gains: dict | None) -> Chapter5Gains:
    return make_gains(Chapter5Gains, gains)


def _factory(params: QballParams = QballParams(), gains: dict | None = None) -> ALQCController:
    return ALQCController(params, make_ch5_gains(gains))


register("alqc", 7, _factory, Chapter5Gains)

"""ALQC: adaptive linear quadratic control of roll/pitch, chapter 5 (5.10), (5.19)-(5.26).

Attitude model (5.7)-(5.10) with the integral state, per roll/pitch axis,

    x = [int(phi - phi_d) dt, phi - phi_d, phi-dot, varsigma],  x-dot = A x + B u + d,
    A = [[0,1,0,0],[0,0,1,0],[0,0,0,1],[0,0,0,-b]],  B = [0, 0, 0, sigma K b theta]',

theta = 1/J, sigma = 2l (sigma_psi K = 4 K_psi with K_psi read as yaw torque per unit PWM:
the yaw channel's B would be 4 K_psi b/J_psi = 6000 s^-3 per PWM, not the sigma K b/J =
7.2e5 of a literal (5.10) with sigma_psi = 4 K_psi; yaw uses pid.yaw_law here anyway).
varsigma = phi-ddot = sigma K theta T/K is the fictitious state. The nominal LQR (5.20)-(5.24)
gives K_c(theta); ALQC (5.26) applies K_c(theta-hat) with theta-hat from the LS (5.19).

Findings (tests/test_alqc_amc.py, tests/test_adaptive_in_pipeline.py, docs/controllers.md):

* Table 5.1 is not reproduced by the stated Q = diag(150, 0, 20000, 25), R = 30000 on (5.10)
  (k1 = sqrt(Q11/R) = 0.0707 for every theta, printed 0.01826 = sqrt(10/R)). It *is*
  reproduced, every entry to 1e-7, by Q = diag(10, 100, 0, 22000), R = 30000 on the
  thrust-state realisation x4 = T/K (A[2,3] = sigma K theta, B = [0,0,0,b]', similar to (5.10)
  by varsigma = sigma K theta T/K) at theta = a^h, the bump centres (5, 12, ..., 75). That is
  the design the thesis computed: ``design="table51"``, the default (TABLE51_Q). Its attitude
  loop is moderate (poles -20.0, -5.6 +- 6.1j, -0.32 at theta = 33) and its gains hardly
  depend on theta (k2 0.0665 .. 0.0605 over [5, 77]).
* With the (5.15) PD K_P = 0.7, K_D = 0.4 of 5.8.3 on top, the linearised cascade is unstable
  at the true theta* = 33.3 of 5.8 (+0.045 1/s) and more so with theta-hat = 5 (+0.21 1/s);
  in the pipeline it limit-cycles at +-0.5 rad. Used instead: the chapter-3 PD (0.2, 0.25),
  stable for every theta-hat in [5, 77] on every vehicle with J within -23 % / +30 % of
  nominal (slowest mode -0.19 1/s).
* The previous default ``design="fly"`` (Q = diag(150, 20000, 0, 25), stable in the linear
  cascade with (0.7, 0.4)) closes a ~25 rad/s attitude loop (k2 = 0.82 PWM/rad, 13x Table 5.1)
  that the estimated attitude cannot support (~70 ms lag in manoeuvres, 0.014 rad noise in
  hover): in the pipeline it turns the vehicle over, even with theta-hat frozen at theta*
  (in the takeoff hover, ~5 s after the motors start). Kept for comparison, as is
  ``design="thesis"`` (printed Q on (5.10) literally).
* x4 = T/K is taken from the actuator model (2.4) driven by the applied input
  (``x4_source="model"``, exact: b and K are known, u is known) rather than from the Kalman
  filter's third state, which with Q_K = 1e-3 is a differentiated gyro (its error, 3e-3 PWM
  rms in hover, exceeds the signal); the estimate's T/K tripled the control's total variation.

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
FLY_Q = (150.0, 20000.0, 0.0, 25.0)      # former default, on [int e, e, phi-dot, T/K]
TABLE51_Q = (10.0, 100.0, 0.0, 22000.0)  # reproduces Table 5.1 exactly, on [int e, e, phi-dot, T/K]
DESIGNS = {"table51": (TABLE51_Q, "tau"), "fly": (FLY_Q, "tau"), "thesis": (THESIS_Q, "varsigma")}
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

    design: str = "table51"                # key of DESIGNS: "table51" (Table 5.1), "fly", "thesis"
    x4_source: str = "model"               # "model": T/K from u_applied by (2.4); "estimate": est.thrust_att
    R: float = THESIS_R
    ls: LSParams = CH5_LS                  # 5.8.3 values, P0 by the Kalman-Bucy rule (1.15e9)
    ls_warmup_s: float = 3.0               # LS warm-up 6/lambda (ls_identification._InertiaLS)
    u_att_max: float = 0.025               # Remark 3.6.4
    int_limit_rad_s: float = 0.5           # |int(phi - phi_d)| bound (anti-windup; thesis silent)
    yaw_kp: float = 0.015
    yaw_kd: float = 0.004
    table_step: float = 0.5                # theta grid step of the ALQC gain table
    # (5.15): 5.8.3 prints K_P = 0.7, K_D = 0.4, unstable on the Table 5.1 loop (see above)
    pos: PositionPDGains = field(default_factory=lambda: PositionPDGains(0.2, 0.25))
    alt: AltitudePIDGains = field(default_factory=AltitudePIDGains)

    def _design(self):
        if self.design not in DESIGNS:
            raise ValueError(f"design must be one of {', '.join(DESIGNS)}, got {self.design!r}")
        return DESIGNS[self.design]

    @property
    def Q(self):
        return self._design()[0]

    @property
    def realization(self) -> str:
        return self._design()[1]


class Chapter5Axis:
    """One roll/pitch axis: LS (5.19), integral state, u = -K(theta-hat) x."""

    def __init__(self, params: QballParams, gains: Chapter5Gains, gain_fn):
        self.sK = 2.0 * params.arm_length_m * params.armature_gain_N
        self.real = gains.realization
        if not gains.ls.lower > 0:
            raise ValueError("theta = 1/J needs a positive lower bound")
        self.ls = AngleInertiaLS(self.sK, params.motor_bandwidth_radps, gains.ls,
                                 warmup_s=gains.ls_warmup_s)
        self.gain_fn = gain_fn     # theta -> (K list, extra terms dict)
        self.umax = gains.u_att_max
        self.ilim = gains.int_limit_rad_s
        self.b = params.motor_bandwidth_radps
        self.x4_model = gains.x4_source == "model"
        self._ed = (None, 0.0)
        self.reset()

    def reset(self) -> None:
        self.ls.reset()
        self.xi = 0.0
        self.last_u = 0.0
        self.tau_m = None

    def update(self, ang, rate, tau, ang_d, u_applied, dt, airborne):
        th = self.ls.update(ang, u_applied, dt, adapt=airborne, rate=rate)
        if self.tau_m is None:
            self.tau_m = tau
        elif dt > 0.0:
            h, e_b = self._ed
            if h != dt:
                e_b = math.exp(-self.b * dt)
                self._ed = (dt, e_b)
            self.tau_m = e_b * self.tau_m + (1.0 - e_b) * u_applied
        if self.x4_model:
            tau = self.tau_m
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
        gains._design()
        if gains.x4_source not in ("model", "estimate"):
            raise ValueError(f"x4_source must be 'model' or 'estimate', got {gains.x4_source!r}")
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

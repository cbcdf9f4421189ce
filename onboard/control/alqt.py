"""ALQT: adaptive linear quadratic tracking of roll/pitch (3.32)-(3.36), chapter 3.

Per roll/pitch axis, the attitude model (3.1) with x = [phi, phi-dot, T/K] (T/K = the thrust
state in PWM units, ``Estimate.thrust_att``) and the estimate theta-hat = 1/J from the LS
law (3.22)-(3.23) give A-hat = [[0,1,0],[0,0,a],[0,0,-b]] with a = 2lK theta-hat, B = [0,0,b]',
C = [1,0,0]. The control is (3.34) u = -R^-1 B'P-bar x + R^-1 B' g-bar, with P-bar of the
adaptive ARE (3.32) and g-bar of (3.33)/(3.36).

P-bar must follow theta-hat every step. The thesis solved (3.39) offline into a lookup table
(Figure 3.5); we solve (3.32) *in closed form*: by the return-difference identity of LQR the
closed-loop polynomial a_c(s) = s^3 + c2 s^2 + c1 s + c0 satisfies

    a_c(s) a_c(-s) = s^4 (b^2 - s^2) + (Q/R) a^2 b^2,

a cubic in w = s^2 (w^3 - b^2 w^2 - k = 0, k = Q a^2 b^2/R) with one positive root w0
(Cardano, no cancellation) and a complex pair w1, w1* with w1 + w1* = b^2 - w0, |w1|^2 = k/w0.
The stable poles are -sqrt(w0) and -s_r +- j s_i with s_r = sqrt((|w1| + Re w1)/2), so

    c2 = sqrt(w0) + 2 s_r,   c1 = 2 s_r sqrt(w0) + |w1|,   c0 = sqrt(w0)|w1| = sqrt(k)

and, matching coefficients of det(sI - A + BK) (K = (b/R)[P3, P5, P6]):
P3 = c0 R/(a b^2), P5 = c1 R/(a b^2), P6 = (c2 - b) R/b^2, then P2, P1, P4 from (3.35d),
(3.35b), (3.35e). Gains: K1 = c0/(ab), K2 = c1/(ab), K3 = (c2 - b)/b. This is exact (tested
against scipy's ARE over the whole theta range, relative error ~1e-13) and costs a few
microseconds, against ~0.5 ms for solve_continuous_are.

theta-hat: ``RateInertiaLS`` (3.22)-(3.23) per axis with ``CH3_LS`` (ls_identification.py:
the printed initial covariance P0 = 1e5 needs 3-14 min to bring theta-hat within 10 % with this
vehicle's excitation; P0 by the Kalman-Bucy rule takes a few seconds) and a 2 s warm-up after
liftoff.

g-bar: since A's first column is zero and C = e1', g-bar = P-bar e1 z (lqt.py), i.e.
g-bar = [P1, P2, P3]' phi_d and R^-1 B' g-bar = K1 phi_d: the law is
u = -K1 (phi - phi_d) - K2 phi-dot - K3 T/K. The printed (3.36a)-(3.36b) do not reduce to
this (see docs/controllers.md); the printed *numbers* (3.42) do.

This module also holds the position/altitude loops shared by the chapter-3/5 controllers:
the reference-angle PD (5.15) with its low-pass filter and the altitude PID (3.38)/(5.16).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace

import numpy as np

from onboard.control.gains import with_overrides
from onboard.control.base import ControlCommand, Estimate, Reference
from onboard.control.ls_identification import CH3_LS, LSParams, RateInertiaLS
from onboard.control.pid import PID, yaw_law
from onboard.control.registry import register
from sitl.qball import QballParams

DT_NOMINAL = 0.005  # s, the 200 Hz sample time (first call, and fallback for bad stamps)


# ---------------------------------------------------------------------------------------------
# closed-form ARE of (3.32)
# ---------------------------------------------------------------------------------------------

def alqt_poly(theta: float, l: float, K: float, b: float, Q: float, R: float):
    """Coefficients (c2, c1, c0) of the optimal closed-loop polynomial of (3.1)/(3.32)."""
    a = 2.0 * l * K * theta
    b2 = b * b
    k = Q * a * a * b2 / R
    # w^3 - b2 w^2 - k = 0, w = t + b2/3: t^3 + p t + q = 0
    p = -b2 * b2 / 3.0
    mq2 = b2 * b2 * b2 / 27.0 + 0.5 * k           # -q/2 > 0
    sq = math.sqrt(b2 * b2 * b2 * k / 27.0 + 0.25 * k * k)
    u = (mq2 + sq) ** (1.0 / 3.0)
    w0 = u + (-p / 3.0) / u + b2 / 3.0             # u v = -p/3, avoids cancellation
    w0 -= (w0 * w0 * (w0 - b2) - k) / (w0 * (3.0 * w0 - 2.0 * b2))  # one Newton polish
    r0 = math.sqrt(w0)
    mod1 = math.sqrt(k / w0)
    re1 = 0.5 * (b2 - w0)
    sr = math.sqrt(0.5 * (mod1 + re1))
    return r0 + 2.0 * sr, 2.0 * sr * r0 + mod1, r0 * mod1


def alqt_riccati(theta: float, l: float = 0.2, K: float = 120.0, b: float = 15.0,
                 Q: float = 100.0, R: float = 30000.0) -> tuple[float, ...]:
    """(P1, P2, P3, P4, P5, P6) of (3.32)/(3.35) in closed form (see module docstring)."""
    a = 2.0 * l * K * theta
    c2, c1, c0 = alqt_poly(theta, l, K, b, Q, R)
    r = b * b / R
    P3 = c0 / (a * r)
    P5 = c1 / (a * r)
    P6 = (c2 - b) / r
    P2 = 0.5 * r * P5 * P5              # (3.35d)
    P1 = r * P3 * P5                    # (3.35b)
    P4 = (b * P5 - P3 + r * P5 * P6) / a  # (3.35e)
    return P1, P2, P3, P4, P5, P6


def alqt_gains(theta: float, l: float = 0.2, K: float = 120.0, b: float = 15.0,
               Q: float = 100.0, R: float = 30000.0) -> tuple[float, float, float]:
    """K = R^-1 B'P-bar = (K1, K2, K3) of (3.34); the feed-forward gain R^-1 B' g-bar/phi_d = K1."""
    a = 2.0 * l * K * theta
    c2, c1, c0 = alqt_poly(theta, l, K, b, Q, R)
    return c0 / (a * b), c1 / (a * b), (c2 - b) / b


def alqt_matrices(theta: float, l: float = 0.2, K: float = 120.0, b: float = 15.0):
    """(A-hat, B, C) of (3.32) for tests and design-time checks (numpy)."""
    A = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 2.0 * l * K * theta], [0.0, 0.0, -b]])
    return A, np.array([[0.0], [0.0], [b]]), np.array([[1.0, 0.0, 0.0]])


def p_matrix(P: tuple[float, ...]) -> np.ndarray:
    P1, P2, P3, P4, P5, P6 = P
    return np.array([[P1, P2, P3], [P2, P4, P5], [P3, P5, P6]])


def thesis_gbar_printed_formulas(P, theta, l=0.2, K=120.0, b=15.0, Q=100.0, R=30000.0):
    """(3.36a)-(3.36c) exactly as printed, per unit phi_d (for the printed-vs-computed test)."""
    P1, P2, P3, P4, P5, P6 = P
    a = 2.0 * l * K * theta
    return (P5 * Q / (P3 * R), (P6 * b * Q + R * Q) / (a * P3), R * Q / (P3 * b * b))


# ---------------------------------------------------------------------------------------------
# shared position / altitude loops (5.15), (3.38)/(5.16)
# ---------------------------------------------------------------------------------------------

def angles_from_f1(f1x: float, f1y: float, psi: float, tilt_max: float) -> tuple[float, float, bool]:
    """Desired (phi_d, theta_d) from the lateral thrust direction f_1l by (4.22)-(4.23).

    f_1l is the horizontal part of R e3 (see (2.13)); |f_1l| = sin(tilt). It is first limited
    to sin(tilt_max). (4.23) divides by cos(psi); we use the equivalent, yaw-regular form
    sin(theta_d) = (cos psi f1x + sin psi f1y)/cos(phi_d), which equals (4.23) whenever
    cos psi != 0. For psi = 0 and small angles: theta_d ~ f1x, phi_d ~ -f1y (cf. (5.2)).
    Returns (phi_d, theta_d, limited).
    """
    n2 = f1x * f1x + f1y * f1y
    smax = math.sin(tilt_max)
    limited = n2 > smax * smax
    if limited:
        s = smax / math.sqrt(n2)
        f1x, f1y = f1x * s, f1y * s
    cp, sp = math.cos(psi), math.sin(psi)
    phi_d = math.asin(sp * f1x - cp * f1y)
    st = (cp * f1x + sp * f1y) / math.cos(phi_d)
    theta_d = math.asin(max(-1.0, min(1.0, st)))
    return phi_d, theta_d, limited


@dataclass
class PositionPDGains:
    """Reference-angle PD (5.15) with the derivative low-pass F(s) = 1/(Ts+1) (Figure 5.3)."""

    kp_rad_per_m: float = 0.7          # K_Pl (5.8.3)
    kd_rad_s_per_m: float = 0.4        # K_Dl (5.8.3)
    lpf_T_s: float = 0.05              # T of F(s); the thesis gives no value
    tilt_max_rad: float = 0.35         # |tilt| bound (~20 deg): keeps the small-angle models valid
    accel_ff: bool = False             # add p_d-ddot/g to f_1l (not in (5.15)); off = thesis


class ReferenceAnglePD:
    """f_1l = K_P (p_ld - p_l) + K_D F(s)(p_ld-dot - p_l-dot) (5.15), then (4.22)-(4.23)."""

    def __init__(self, gains: PositionPDGains, g: float = 9.81):
        self.k = gains
        self.g = g
        self.reset()

    def reset(self) -> None:
        self.dx = self.dy = 0.0
        self._init = False
        self._dt = None
        self._a = 0.0

    def update(self, p, v, p_d, v_d, a_d, psi: float, dt: float):
        k = self.k
        ex, ey = p_d[0] - p[0], p_d[1] - p[1]
        rx, ry = v_d[0] - v[0], v_d[1] - v[1]
        if not self._init:                     # start the filter on the current value
            self.dx, self.dy, self._init = rx, ry, True
        elif dt > 0.0:
            if dt != self._dt:
                self._dt, self._a = dt, 1.0 - math.exp(-dt / k.lpf_T_s)  # exact ZOH of 1/(Ts+1)
            self.dx += self._a * (rx - self.dx)
            self.dy += self._a * (ry - self.dy)
        f1x = k.kp_rad_per_m * ex + k.kd_rad_s_per_m * self.dx
        f1y = k.kp_rad_per_m * ey + k.kd_rad_s_per_m * self.dy
        if k.accel_ff:
            f1x += a_d[0] / self.g
            f1y += a_d[1] / self.g
        phi_d, theta_d, lim = angles_from_f1(f1x, f1y, psi, k.tilt_max_rad)
        return phi_d, theta_d, f1x, f1y, lim


@dataclass
class AltitudePIDGains:
    """Altitude PID (3.38)/(5.16) plus hover feed-forward.

    The printed gains (Kp, Ki, Kd) = (0.006, 0.008, 0.002) of 3.8.2/5.8.3 are *unstable* on
    the thesis's own altitude model (3.5) p_z = 4Kb/(m s^2 (s+b)) u_z: the closed loop
    s^4 + 15 s^3 + 5143 Kd s^2 + 5143 Kp s + 5143 Ki has a right-half-plane pair (Routh;
    tests/test_alqt.py). Stability needs Ki < Kp (15*5143 Kd - 5143 Kp)/225 ~ 0.0033 with the
    printed Kp, Kd. Our default keeps Kp, doubles Kd and lowers Ki to 0.002: all poles in the
    LHP, least damping ratio ~0.34. With the hover feed-forward m g/(4K cos phi cos theta)
    the integral only trims the residual, so a small Ki is enough.
    """

    kp: float = 0.006
    ki: float = 0.002
    kd: float = 0.004
    hover_ff: bool = True
    i_limit_pwm: float = 0.01          # |Ki * integral| bound (anti-windup)
    min_tilt_cos: float = 0.7          # bound on the 1/(cos phi cos theta) compensation


PRINTED_ALT_PID = (0.006, 0.008, 0.002)


class AltitudePID:
    def __init__(self, gains: AltitudePIDGains, params: QballParams):
        self.k = gains
        self.hover = params.hover_pwm
        self.pid = PID(gains.kp, gains.ki, gains.kd,
                       i_limit=gains.i_limit_pwm / gains.ki if gains.ki > 0 else math.inf)

    def reset(self) -> None:
        self.pid.reset()

    def update(self, z, vz, z_d, vz_d, cos_tilt, dt, freeze=False) -> tuple[float, float]:
        u_pid = self.pid.update(z_d - z, vz_d - vz, dt, freeze=freeze)
        ff = 0.0
        if self.k.hover_ff:
            ff = self.hover / max(self.k.min_tilt_cos, cos_tilt)
        return ff + u_pid, ff


class DtClock:
    """dt from successive sensor stamps: first call -> nominal; repeated stamp -> 0;
    negative or > 0.1 s (a restart or a gap) -> nominal, so integrators never see huge steps."""

    def __init__(self, nominal: float = DT_NOMINAL):
        self.nominal = nominal
        self.t_prev: float | None = None

    def reset(self) -> None:
        self.t_prev = None

    def __call__(self, t: float) -> float:
        tp, self.t_prev = self.t_prev, t
        if tp is None:
            return self.nominal
        dt = t - tp
        if dt == 0.0:
            return 0.0
        return dt if 0.0 < dt <= 0.1 else self.nominal


# ---------------------------------------------------------------------------------------------
# ALQT attitude axis and the full controller
# ---------------------------------------------------------------------------------------------

@dataclass
class ALQTGains:
    """Section 3.8.2 design values plus the loops a flight stack needs around them."""

    Q: float = 100.0                   # error weight of (3.6), rad^-2
    R: float = 30000.0                 # input weight of (3.6), PWM^-2
    # (3.23) parameters, theta = 1/J in 1/(kg m^2): 3.8.2's values with P0 by the Kalman-Bucy
    # rule (3.4e8); the printed P0 = 1e5 is CH3_LS_PRINTED (far too slow here, docs chapter 3)
    ls: LSParams = CH3_LS
    ls_warmup_s: float = 2.0           # LS warm-up 4/lambda (ls_identification._InertiaLS)
    u_att_max: float = 0.025           # Remark 3.6.4 limit, PWM
    yaw_kp: float = 0.015              # K_p,psi of 3.8.2
    yaw_kd: float = 0.004              # rate damping added to (3.37), see pid.yaw_law
    # Chapter 3 flew attitude references only, so it prints no position gains. The chapter-5
    # PD (0.7, 0.4) on top of this ALQT loop is unstable on the linearised cascade for
    # theta* <= ~26 (e.g. our 1.3x-inertia test vehicle); (0.2, 0.25) is stable for every
    # matched theta in [10, 49] and for every under-estimate theta-hat <= theta* (the LS starts
    # at the lower bound and approaches from below). tests/test_alqt.py checks both.
    pos: PositionPDGains = field(default_factory=lambda: PositionPDGains(0.2, 0.25))
    alt: AltitudePIDGains = field(default_factory=AltitudePIDGains)
    theta_tol: float = 1e-9            # recompute P-bar when theta-hat moved more than this


class ALQTAxis:
    """One roll/pitch axis: LS (3.23) -> closed-form P-bar (3.32) -> u* (3.34)."""

    def __init__(self, params: QballParams, axis: int, gains: ALQTGains):
        self.l, self.K, self.b = params.arm_length_m, params.armature_gain_N, params.motor_bandwidth_radps
        self.Q, self.R = gains.Q, gains.R
        self.umax = gains.u_att_max
        self.tol = gains.theta_tol
        if not gains.ls.lower > 0:
            raise ValueError("theta = 1/J needs a positive lower bound")
        self.ls = RateInertiaLS(2.0 * self.l * self.K, self.b, gains.ls, warmup_s=gains.ls_warmup_s)
        self.reset()

    def reset(self) -> None:
        self.ls.reset()
        self._set_theta(self.ls.theta)

    def _set_theta(self, th: float) -> None:
        self.theta = th
        self.k1, self.k2, self.k3 = alqt_gains(th, self.l, self.K, self.b, self.Q, self.R)

    def update(self, ang, rate, tau, ang_d, u_applied, dt, adapt=True):
        th = self.ls.update(rate, u_applied, dt, adapt)
        if abs(th - self.theta) > self.tol:
            self._set_theta(th)
        fb = -(self.k1 * ang + self.k2 * rate + self.k3 * tau)   # -R^-1 B'P x
        ff = self.k1 * ang_d                                     # R^-1 B' g-bar
        u = fb + ff
        sat = abs(u) > self.umax
        if sat:
            u = self.umax if u > 0 else -self.umax
        return u, fb, ff, sat


class ALQTController:
    """"alqt": PD reference angle (5.15) + ALQT roll/pitch + yaw_law + altitude PID.

    With ``ref.euler`` set (the chapter-3 attitude experiments) roll/pitch/yaw track it
    directly and the position loop is bypassed; altitude still follows ref.p[2].
    """

    name = "alqt"

    def __init__(self, params: QballParams = QballParams(), gains: ALQTGains | None = None):
        self.params = params
        self.g = gains or ALQTGains()
        self.roll = ALQTAxis(params, 0, self.g)
        self.pitch = ALQTAxis(params, 1, self.g)
        self.pos = ReferenceAnglePD(self.g.pos, params.gravity_mps2)
        self.alt = AltitudePID(self.g.alt, params)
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
        adapt = not est.on_ground   # on the floor the rates are forced to zero: no information
        up, fbp, ffp, sp = self.roll.update(phi, wp, tp, phi_d, est.u_prev[0], dt, adapt)
        ut, fbt, fft, st = self.pitch.update(th, wt, tt, th_d, est.u_prev[1], dt, adapt)
        us = yaw_law(psi_d, psi, ws, self.g.yaw_kp, self.g.yaw_kd)
        uz, ff_z = self.alt.update(est.p[2], est.v[2], ref.p[2], ref.v[2],
                                   math.cos(phi) * math.cos(th), dt, freeze=est.on_ground)
        terms = {
            "th_phi": self.roll.theta, "th_theta": self.pitch.theta,
            "fb_phi": fbp, "ff_phi": ffp, "fb_theta": fbt, "ff_theta": fft,
            "k1_phi": self.roll.k1, "k2_phi": self.roll.k2, "k3_phi": self.roll.k3,
            "k1_theta": self.pitch.k1, "k2_theta": self.pitch.k2, "k3_theta": self.pitch.k3,
            "ff_z": ff_z, "sat_phi": float(sp), "sat_theta": float(st), "tilt_lim": float(lim),
        }
        return ControlCommand(u=(up, ut, us, uz), euler_d=(phi_d, th_d, psi_d), terms=terms)


def make_gains(cls, gains: dict | None):
    """Default gains of ``cls`` with dotted-path overrides ('Q', 'pos.kp_rad_per_m', ...)."""
    return with_overrides(cls(), gains)


def _factory(params: QballParams = QballParams(), gains: dict | None = None) -> ALQTController:
    return ALQTController(params, make_gains(ALQTGains, gains))


register("alqt", 2, _factory, ALQTGains)

"""Backstepping position control with prescribed performance bounds (PPB), (4.11)-(4.33).

Error transformation (4.11)-(4.14), per axis j in {x, y, z}, e_j = p_j - p_jd (4.10):

    rho_j(t) = (rho_j0 - rho_jinf) e^{-k_j t} + rho_jinf                          (4.11)
    -delta_low rho_j < e_j < delta_up rho_j                                         (4.12)
    S(eps) = (delta_up e^{eps+c} - delta_low e^{-(eps+c)}) / (e^{eps+c} + e^{-(eps+c)}),
    Lambda = e/rho,  eps = S^-1(Lambda)                                             (4.13)

Two misprints, found numerically (tests/test_backstepping.py):

* With the printed shift c = ln(delta_up/delta_low)/2, S(0) = delta_up - delta_low, so property
  (iii) S(0) = 0 fails whenever delta_up != delta_low (altitude of 4.7.2: S(0) = 0.6). A
  controller using the exact inverse of that S drives e_z to 0.6 rho_z, not to 0 (observed in
  simulation). Property (iii) holds with c = ln(delta_low/delta_up)/2, which we use.
* With that c, S^-1(Lambda) = 1/2 ln(du (Lambda + dl)) - 1/2 ln(dl (du - Lambda)). The printed
  (4.13), 1/2 ln(du L + du dl) - 1/2 ln(du dl - du L), has du L instead of dl L in its last term:
  it is singular at Lambda = delta_low instead of delta_up and is the inverse of neither S unless
  du = dl. Its derivative (4.14), Theta = 1/(2 rho)(1/(Lambda + dl) - 1/(Lambda - du)), is that
  of the corrected inverse (the shift c is a constant), so (4.14)-(4.33) stand as printed.

Lateral (4.15)-(4.23) for j in {x, y}:
    z1 = eps_j,  alpha1 = -k1 z1/Theta + v_jd + e rho-dot/rho,  z2 = v_j - alpha1,
    f_1j = m/(4 T_z) (-Theta z1 - k2 z2 + alpha1-dot)
and the desired angles from (4.22)-(4.23) (alqt.angles_from_f1, yaw-regular form, tilt bound).

Altitude (4.24)-(4.33):
    z3 = eps_z, alpha4 = -k3 z3/Theta + v_zd + e rho-dot/rho, z4 = v_z - alpha4,
    alpha5 = m/(4 c) (g - k4 z4 + alpha4-dot - Theta z3),  c = cos phi cos theta,  z5 = T_z - alpha5,
    u_z = (b T_z - k5 z5 - 4c/m z4 + alpha5-dot) / (K b).

Derivatives are exact chain rule, not numerical differentiation: every alpha-dot is a
function of the states (p, v, T_z, attitude and rates), the reference (p_d, v_d, a_d) and
rho's analytic derivatives. Where a second derivative of the state is needed (alpha4-ddot in
alpha5-dot) v_z-dot is taken from the model (4.4) with the measured T_z and attitude, or is
passed in (``vz_dot``: the chapter-4 controllers pass VerticalObserver's). The reference
jerk is taken as 0 (``Reference`` carries none). Everything is plain floats.

In the onboard pipeline (docs/controllers.md, "Chapter 4 in the real pipeline"): the
altitude law needs a v_z with little phase lag up to ~20 rad/s (k4 = 20, k5 = 100), which the
estimator's motion-capture/sonar filter does not give; the chapter-4 controllers therefore
feed p_z, v_z and v_z-dot from ``VerticalObserver``, an input-aware observer driven by T_z.

Outside the funnel eps = S^-1(Lambda) is undefined. (a) At the start of a task (first update
after ``reset``) a funnel whose printed rho_0 does not contain e(0) is started with rho_0
raised so that |e(0)| is at ``lam0_max`` (0.5) of its bound. (b) Near the edge,
|Lambda| > (1 - LAMBDA_MARGIN) delta, S^-1 is continued by its tangent (C^1, bounded Theta).
(c) If the estimated error nevertheless leaves (4.12), the guarantee is lost; that funnel is
restarted around the current error and the restart counted (``ppb_restarts_l/z``): keeping the
barrier would saturate u_z bang-bang and diverge. The PPB ratio (e/(delta_up rho) for e >= 0,
-e/(delta_low rho) for e < 0; < 1 inside the funnel) is reported against the funnel in force.

``ppb=None`` gives plain backstepping (benchmark controller 2): eps = e, Theta = 1,
no rho terms.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace


@dataclass(frozen=True)
class PPBParams:
    """Performance function (4.11) and bounds (4.12) of one axis."""

    rho0_m: float
    rho_inf_m: float
    k_1ps: float
    delta_up: float
    delta_low: float

    def validate(self) -> None:
        if not (self.rho0_m > self.rho_inf_m > 0 and self.k_1ps > 0 and self.delta_up > 0
                and self.delta_low > 0):
            raise ValueError(f"invalid PPB parameters {self}")


# Section 4.7.2 (simulation)
PPB_LATERAL_472 = PPBParams(3.58, 0.08, 0.2, 0.7, 0.7)
PPB_ALTITUDE_472 = PPBParams(1.25, 0.04, 0.3, 1.0, 0.4)
# The 4.7.2 lateral funnel is not flyable: linearised about e = 0 at frozen rho, the lateral
# loop (4.15)-(4.20) has stiffness Theta^2 = (D0/rho)^2 (D0 = (1/dl + 1/du)/2) and damping only
# k1 + k2 = 0.5 1/s, and with the backstepping attitude loop (k6 = k7 = 5) and the motor lag in
# the loop it is unstable for rho < rho_crit ~ 0.39 m (nominal J) / 0.47 m (1.3 J) / 0.58 m (2 J)
# (tests/test_backstepping.py). In simulation the error leaves the funnel ~12 s into the 4.7.2
# spiral. Nearest stable choice, used by default: the same parameters with rho_linf = 0.7 m.
PPB_LATERAL_STABLE = PPBParams(3.58, 0.7, 0.2, 0.7, 0.7)
# Section 4.7.3 (experiment)
PPB_LATERAL_473 = PPBParams(2.3, 0.3, 0.2, 0.9, 1.0)
PPB_ALTITUDE_473 = PPBParams(2.3, 0.3, 0.2, 1.0, 0.9)


def rho(t: float, p: PPBParams) -> tuple[float, float, float, float]:
    """rho and its first three time derivatives (4.11), t >= 0 since tracking started."""
    a = (p.rho0_m - p.rho_inf_m) * math.exp(-p.k_1ps * t)
    k = p.k_1ps
    return a + p.rho_inf_m, -k * a, k * k * a, -k * k * k * a


def shift_c(du: float, dl: float) -> float:
    """c that makes S(0) = 0 (property (iii)): ln(delta_low/delta_up)/2 (printed: the reciprocal)."""
    return 0.5 * math.log(dl / du)


def S(eps: float, du: float, dl: float, c: float | None = None) -> float:
    """S_j of Section 4.4.1; ``c=None`` uses the corrected shift (S(0) = 0)."""
    if c is None:
        c = shift_c(du, dl)
    x = eps + c
    if x > 350.0:
        return du
    if x < -350.0:
        return -dl
    ep, em = math.exp(x), math.exp(-x)
    return (du * ep - dl * em) / (ep + em)


def S_stated(eps: float, du: float, dl: float) -> float:
    """S_j with the shift exactly as printed, c = ln(delta_up/delta_low)/2."""
    return S(eps, du, dl, 0.5 * math.log(du / dl))


def S_inv(lam: float, du: float, dl: float) -> float:
    """Inverse of S (corrected shift): 1/2 ln(du (lam + dl)) - 1/2 ln(dl (du - lam)), -dl < lam < du."""
    return 0.5 * math.log(du * (lam + dl) / (dl * (du - lam)))


def S_stated_inv(lam: float, du: float, dl: float) -> float:
    """Exact inverse of ``S_stated`` (for the test that shows S_stated^-1(0) != 0)."""
    return 0.5 * math.log(dl * (lam + dl) / (du * (du - lam)))


def S_inv_printed(lam: float, du: float, dl: float) -> float:
    """(4.13) exactly as printed (equal to S_inv only when du == dl)."""
    return 0.5 * math.log(du * lam + du * dl) - 0.5 * math.log(du * dl - du * lam)


def ppb_ratio(e: float, r: float, du: float, dl: float) -> float:
    """|e| relative to its one-sided bound: e/(du rho) or -e/(dl rho); < 1 inside (4.12)."""
    return e / (du * r) if e >= 0.0 else -e / (dl * r)


LAMBDA_MARGIN = 0.05


def transform(e: float, ed: float, edd: float, rr: tuple[float, float, float, float] | None,
              du: float = 1.0, dl: float = 1.0, order: int = 1, margin: float = LAMBDA_MARGIN):
    """Error transformation and its time derivatives.

    Returns (eps, Theta, Theta_dot, q, q_dot, q_ddot, r, r_dot, r_ddot, eps_dot) where
    q = eps/Theta, r = e rho-dot/rho; with ``rr=None`` the identity transform (no PPB).
    ``order`` = 1 computes what alpha-dot needs; 2 also the second derivatives (altitude).

    Inside [-(1 - margin) dl, (1 - margin) du] eps = S^-1(Lambda) exactly. Beyond it, S^-1 is
    continued by its tangent (C^1): eps grows linearly, dS^-1/dLambda stays at its value at
    the edge, so Theta is bounded and every derivative below is that of the continued map.
    """
    if rr is None:
        return e, 1.0, 0.0, e, ed, edd, 0.0, 0.0, 0.0, ed
    R, Rd, Rdd, Rddd = rr
    L = e / R
    lo, hi = -dl * (1.0 - margin), du * (1.0 - margin)
    Ld = (ed - L * Rd) / R
    Lc = lo if L < lo else hi if L > hi else L
    A = 1.0 / (Lc + dl)
    B = 1.0 / (du - Lc)
    D = 0.5 * (A + B)                                        # dS^-1/dLambda
    eps = 0.5 * math.log(du * (Lc + dl) / (dl * (du - Lc)))  # S_inv
    if Lc != L:                                              # tangent continuation
        eps += D * (L - Lc)
        D1 = D2 = 0.0
    else:
        D1 = 0.5 * (B * B - A * A)
        D2 = A * A * A + B * B * B
    Th = D / R
    Thd = (D1 * Ld - Th * Rd) / R
    epsd = D * Ld
    q = eps / Th
    qd = (epsd - q * Thd) / Th
    kap = Rd / R
    kapd = Rdd / R - kap * kap
    r = e * kap
    rd = ed * kap + e * kapd
    if order < 2:
        return eps, Th, Thd, q, qd, 0.0, r, rd, 0.0, epsd
    Ldd = (edd - 2.0 * Ld * Rd - L * Rdd) / R
    epsdd = D1 * Ld * Ld + D * Ldd
    Thdd = (D2 * Ld * Ld + D1 * Ldd - 2.0 * Thd * Rd - Th * Rdd) / R
    qdd = (epsdd - 2.0 * qd * Thd - q * Thdd) / Th
    kapdd = Rddd / R - kap * Rdd / R - 2.0 * kap * kapd
    rdd = edd * kap + 2.0 * ed * kapd + e * kapdd
    return eps, Th, Thd, q, qd, qdd, r, rd, rdd, epsd


@dataclass
class BacksteppingGains:
    """Benchmark controllers 2/3 of Section 4.7.1 (the attitude gains k6, k7 live in
    adaptive_attitude.py)."""

    k1: float = 0.1
    k2: float = 0.4
    k3: float = 5.0
    k4: float = 20.0
    k5: float = 100.0
    tilt_max_rad: float = 0.35          # bound on the tilt from (4.22)-(4.23)
    min_thrust_frac: float = 0.5        # T_z used in 1/T_z, 1/c floored at this x hover (Rem. 4.4.1)
    min_tilt_cos: float = 0.5           # floor on cos phi cos theta in (4.29)/(4.32) (Rem. 4.4.2)
    vz_obs_radps: float = 3.0           # vertical observer poles (VerticalObserver); 0 = raw estimate
    lam0_max: float = 0.5               # funnel start: |e(0)| placed at most this fraction of its bound


class VerticalObserver:
    """Input-aware observer of the vertical channel, x = [p_z, v_z, d_z]:

        p_z' = v_z,   v_z' = a_m + d_z,   d_z' = 0,   a_m = 4 cos(phi) cos(theta) T_z/m - g   (4.4)

    corrected by the estimator's altitude with gains (3 w, 3 w^2, w^3) (triple pole at -w).
    The altitude law (4.24)-(4.33) closes a ~20 rad/s velocity loop (k4 = 20, k5 = 100); the
    estimator's velocity comes from a constant-jerk filter that knows nothing of the thrust and
    lags by 30 deg at 10 rad/s, 100 deg at 20 rad/s (sonar gains), which destabilises that loop.
    Driven by the thrust state T_z (itself the lag model (2.4) of the applied input), this
    observer has no lag at high frequency (the model carries it), follows the estimate below w,
    and d_z absorbs what (4.4) leaves out (translational drag, thrust-gain error). With
    ``hold`` (on the ground: the floor, not (4.4), sets the acceleration) it is re-seeded from
    the estimate. Euler-discretised gains (w dt << 1); the model acceleration is averaged over
    the frame (trapezoid), as T_z moves during it.
    """

    def __init__(self, omega_radps: float):
        if not omega_radps > 0:
            raise ValueError("observer bandwidth must be positive")
        w = omega_radps
        self.l = (3.0 * w, 3.0 * w * w, w * w * w)
        self.reset()

    def reset(self) -> None:
        self.started = False
        self.z = self.v = self.d = 0.0
        self._a = 0.0

    def update(self, dt: float, z_meas: float, v_meas: float, a_model: float,
               hold: bool = False) -> tuple[float, float, float]:
        """(p_z, v_z, v_z-dot) after this frame."""
        if not self.started or hold or dt <= 0.0:
            if not self.started or hold:
                self.z, self.v, self.d, self.started = z_meas, v_meas, 0.0, True
            self._a = a_model
            return self.z, self.v, a_model + self.d
        a = 0.5 * (self._a + a_model) + self.d
        self._a = a_model
        z = self.z + dt * self.v + 0.5 * dt * dt * a
        v = self.v + dt * a
        e = z_meas - z
        l1, l2, l3 = self.l
        self.z, self.v, self.d = z + l1 * dt * e, v + l2 * dt * e, self.d + l3 * dt * e
        return self.z, self.v, a_model + self.d


def lateral_axis(e, ed, v, v_d, a_d, rr, du, dl, k1, k2):
    """One lateral axis of (4.15)-(4.20): returns (m/(4T_z))-free bracket, z1, z2, alpha1, ratio-free.

    Returns (bracket, z1, z2, alpha1, alpha1_dot) with f_1j = m/(4 T_z) * bracket.
    """
    eps, Th, _, q, qd, _, r, rd, _, _ = transform(e, ed, 0.0, rr, du, dl, order=1)
    alpha1 = -k1 * q + v_d + r                 # (4.17)
    z2 = v - alpha1                            # (4.15)
    alpha1_dot = -k1 * qd + a_d + rd           # chain rule of (4.17)
    return -Th * eps - k2 * z2 + alpha1_dot, eps, z2, alpha1, alpha1_dot


class BacksteppingPosition:
    """Position part of benchmark 2 (``ppb=None``) and of benchmark 3 / the proposed design.

    ``update`` returns (f1x, f1y, u_z, terms); the caller turns f_1l into angles (its attitude
    loop needs phi_d's derivatives anyway). Time since the first update after ``reset`` is the
    t of rho(t).
    """

    def __init__(self, m: float, g: float, K: float, b: float, gains: BacksteppingGains,
                 ppb_lateral: PPBParams | None = None, ppb_altitude: PPBParams | None = None):
        self.m, self.g, self.K, self.b = m, g, K, b
        self.k = gains
        for p in (ppb_lateral, ppb_altitude):
            if p is not None:
                p.validate()
        self.ppb_l, self.ppb_z = ppb_lateral, ppb_altitude
        self.Tz_min = gains.min_thrust_frac * m * g / 4.0
        self.reset()

    def reset(self) -> None:
        self.t0: float | None = None
        self.run_l, self.run_z = self.ppb_l, self.ppb_z     # the funnels in force
        self.t0_l = self.t0_z = 0.0                         # their start times
        self.restarts_l = self.restarts_z = 0

    def _funnel_for(self, p: PPBParams, errs, floor: float) -> PPBParams:
        """p with rho_0 = max(floor, max_j |e_j| / (lam0_max delta_j)), delta_j the bound
        on e_j's side: every e_j at most ``lam0_max`` of its bound at the funnel's start."""
        r0 = floor
        for ej in errs:
            bound = p.delta_up if ej >= 0 else p.delta_low
            r0 = max(r0, abs(ej) / (self.k.lam0_max * bound))
        return p if r0 == p.rho0_m else replace(p, rho0_m=r0)

    def _funnels(self, t: float, e) -> tuple:
        """rho(t) of the lateral and altitude funnels, started / restarted as needed.

        Start (first update after ``reset``: arming, a new task): (4.12) must hold at t = 0;
        the printed funnel is used if it contains e(0) (within the exact region of ``transform``,
        ratio < 1 - LAMBDA_MARGIN), otherwise its rho_0 is raised so that the largest error sits
        at ``lam0_max`` of its bound (``_funnel_for``), everything else as given. Restart: if the estimated error has left
        (4.12) (PPB ratio >= 1: a disturbance or a setpoint jump the funnel cannot absorb)
        the guarantee is already lost, and keeping the barrier would saturate u_z/tilt
        bang-bang and diverge (tested); that funnel restarts from the current error (floor
        rho_inf) and ``restarts_l``/``restarts_z`` count it. The lateral funnel is shared by x
        and y (one rho_l, as in the thesis)."""
        if self.t0 is None:
            self.t0 = self.t0_l = self.t0_z = t
            inside = 1.0 - LAMBDA_MARGIN
            for p, errs, attr in ((self.ppb_l, e[:2], "run_l"), (self.ppb_z, e[2:], "run_z")):
                if p is not None and max(ppb_ratio(ej, p.rho0_m, p.delta_up, p.delta_low)
                                         for ej in errs) >= inside:
                    setattr(self, attr, self._funnel_for(p, errs, p.rho0_m))
        rl = rz = None
        if self.run_l is not None:
            p = self.run_l
            rl = rho(max(0.0, t - self.t0_l), p)
            if max(ppb_ratio(ej, rl[0], p.delta_up, p.delta_low) for ej in e[:2]) >= 1.0:
                self.run_l = self._funnel_for(self.ppb_l, e[:2], self.ppb_l.rho_inf_m)
                self.t0_l, self.restarts_l = t, self.restarts_l + 1
                rl = rho(0.0, self.run_l)
        if self.run_z is not None:
            p = self.run_z
            rz = rho(max(0.0, t - self.t0_z), p)
            if ppb_ratio(e[2], rz[0], p.delta_up, p.delta_low) >= 1.0:
                self.run_z = self._funnel_for(self.ppb_z, e[2:], self.ppb_z.rho_inf_m)
                self.t0_z, self.restarts_z = t, self.restarts_z + 1
                rz = rho(0.0, self.run_z)
        return rl, rz

    def update(self, t, p, v, euler, rates, Tz, p_d, v_d, a_d, vz_dot=None):
        """Tz in newtons (the effective thrust state of (2.6)); ``vz_dot`` overrides the model
        (4.4) value of v_z-dot used in alpha5-dot (e.g. the VerticalObserver's)."""
        ex, ey, ez = p[0] - p_d[0], p[1] - p_d[1], p[2] - p_d[2]
        rl, rz = self._funnels(t, (ex, ey, ez))
        k, m, g = self.k, self.m, self.g
        pl, pz = self.run_l, self.run_z
        du_l, dl_l = (pl.delta_up, pl.delta_low) if pl is not None else (1.0, 1.0)
        du_z, dl_z = (pz.delta_up, pz.delta_low) if pz is not None else (1.0, 1.0)
        Tz_eff = max(Tz, self.Tz_min)
        scale = m / (4.0 * Tz_eff)
        bx, z1x, z2x, _, adx = lateral_axis(ex, v[0] - v_d[0], v[0], v_d[0], a_d[0], rl, du_l, dl_l,
                                            k.k1, k.k2)
        by, z1y, z2y, _, ady = lateral_axis(ey, v[1] - v_d[1], v[1], v_d[1], a_d[1], rl, du_l, dl_l,
                                            k.k1, k.k2)
        f1x, f1y = scale * bx, scale * by                           # (4.20)

        # altitude (4.24)-(4.32)
        phi, th = euler[0], euler[1]
        cf, sf, ct, st = math.cos(phi), math.sin(phi), math.cos(th), math.sin(th)
        c = max(cf * ct, k.min_tilt_cos)
        cdot = -sf * ct * rates[0] - cf * st * rates[1] if cf * ct > k.min_tilt_cos else 0.0
        vz = v[2]
        if vz_dot is None:
            vz_dot = 4.0 * c * Tz / m - g                           # (4.4), measured T_z
        ed = vz - v_d[2]
        edd = vz_dot - a_d[2]
        eps, Th, Thd, q, qd, qdd, r, rd, rdd, epsd = transform(ez, ed, edd, rz, du_z, dl_z, order=2)
        z3 = eps
        alpha4 = -k.k3 * q + v_d[2] + r                             # (4.26)
        z4 = vz - alpha4
        alpha4_d = -k.k3 * qd + a_d[2] + rd
        alpha4_dd = -k.k3 * qdd + 0.0 + rdd                         # reference jerk = 0
        z3_d = epsd
        z4_d = vz_dot - alpha4_d
        W = g - k.k4 * z4 + alpha4_d - Th * z3
        W_d = -k.k4 * z4_d + alpha4_dd - Thd * z3 - Th * z3_d
        alpha5 = m / (4.0 * c) * W                                  # (4.29)
        alpha5_d = m / (4.0 * c) * W_d - m * cdot / (4.0 * c * c) * W
        z5 = Tz - alpha5
        u_z = (self.b * Tz - k.k5 * z5 - 4.0 * c / m * z4 + alpha5_d) / (self.K * self.b)  # (4.32)

        terms = {"z1x": z1x, "z2x": z2x, "z1y": z1y, "z2y": z2y, "z3": z3, "z4": z4, "z5": z5,
                 "a1dx": adx, "a1dy": ady, "a5": alpha5, "a5d": alpha5_d}
        if rl is not None:
            terms["rho_l"] = rl[0]
            terms["ppb_x"] = ppb_ratio(ex, rl[0], du_l, dl_l)
            terms["ppb_y"] = ppb_ratio(ey, rl[0], du_l, dl_l)
            terms["ppb_restarts_l"] = float(self.restarts_l)
        if rz is not None:
            terms["rho_z"] = rz[0]
            terms["ppb_z"] = ppb_ratio(ez, rz[0], du_z, dl_z)
            terms["ppb_restarts_z"] = float(self.restarts_z)
        return f1x, f1y, u_z, terms

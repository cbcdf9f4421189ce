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
function of measured states (p, v, T_z, attitude and rates), the reference (p_d, v_d, a_d) and
rho's analytic derivatives. Where a second derivative of the state is needed (alpha4-ddot in
alpha5-dot) v_z-dot is taken from the model (4.4) with the measured T_z and attitude. The
reference jerk is taken as 0 (``Reference`` carries none). Everything is plain floats.

Outside the funnel (|Lambda| reaching delta) eps is undefined; a flight stack must not NaN,
so Lambda is clamped to (1 - 1e-3) of the bound and the violation is reported through the PPB
ratio (e/(delta_up rho) for e >= 0, -e/(delta_low rho) for e < 0; < 1 inside the funnel).

``ppb=None`` gives plain backstepping (benchmark controller 2): eps = e, Theta = 1,
no rho terms.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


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


LAMBDA_MARGIN = 1e-3


def transform(e: float, ed: float, edd: float, rr: tuple[float, float, float, float] | None,
              du: float = 1.0, dl: float = 1.0, order: int = 1):
    """Error transformation and its time derivatives.

    Returns (eps, Theta, Theta_dot, q, q_dot, q_ddot, r, r_dot, r_ddot, eps_dot) where
    q = eps/Theta, r = e rho-dot/rho; with ``rr=None`` the identity transform (no PPB).
    ``order`` = 1 computes what alpha-dot needs; 2 also the second derivatives (altitude).
    """
    if rr is None:
        return e, 1.0, 0.0, e, ed, edd, 0.0, 0.0, 0.0, ed
    R, Rd, Rdd, Rddd = rr
    L = e / R
    lo, hi = -dl * (1.0 - LAMBDA_MARGIN), du * (1.0 - LAMBDA_MARGIN)
    if L < lo:
        L = lo
    elif L > hi:
        L = hi
    Ld = (ed - L * Rd) / R
    A = 1.0 / (L + dl)
    B = 1.0 / (du - L)
    eps = 0.5 * math.log(du * (L + dl) / (dl * (du - L)))   # S_inv
    D = 0.5 * (A + B)
    D1 = 0.5 * (B * B - A * A)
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
    D2 = A * A * A + B * B * B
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

    def update(self, t, p, v, euler, rates, Tz, p_d, v_d, a_d):
        """Tz in newtons (the effective thrust state of (2.6))."""
        if self.t0 is None:
            self.t0 = t
        tau = max(0.0, t - self.t0)
        k, m, g = self.k, self.m, self.g
        pl, pz = self.ppb_l, self.ppb_z
        rl = rho(tau, pl) if pl is not None else None
        rz = rho(tau, pz) if pz is not None else None
        du_l, dl_l = (pl.delta_up, pl.delta_low) if pl is not None else (1.0, 1.0)
        du_z, dl_z = (pz.delta_up, pz.delta_low) if pz is not None else (1.0, 1.0)
        Tz_eff = max(Tz, self.Tz_min)
        scale = m / (4.0 * Tz_eff)
        ex, ey, ez = p[0] - p_d[0], p[1] - p_d[1], p[2] - p_d[2]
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
        vz_dot = 4.0 * c * Tz / m - g                               # (4.4), measured T_z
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
        if rz is not None:
            terms["rho_z"] = rz[0]
            terms["ppb_z"] = ppb_ratio(ez, rz[0], du_z, dl_z)
        return f1x, f1y, u_z, terms

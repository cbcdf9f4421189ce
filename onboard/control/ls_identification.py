"""Recursive least squares with forgetting and projection, and the thesis's parametric models.

Three identifiers, all "LS with forgetting factor beta and parameter projection" of
Ioannou & Sun [74] applied to a linear parametric model z = theta*' Phi built with stable
filters so that no signal is differentiated:

* ``RateInertiaLS``  - (3.22)-(3.23): z = s/(s+lambda) [phi-dot],
  Phi = 2lKb / ((s+lambda)(s+b)) [u], theta* = 1/J (chapter 3, ALQT).
* ``AttitudeLS3``    - (4.36)-(4.38): three parameters per axis,
  theta* = [a1/b_i, a2/b_i, 1/b_i] (drag, gyroscopic, inertia; chapter 4).
* ``AngleInertiaLS`` - (5.18)-(5.19): z = s^2/(s+lambda)^2 [phi],
  Phi = sigma K b / ((s+lambda)^2 (s+b)) [u], theta* = 1/J (chapter 5, ALQC/AMC).

Discretisation (the controller runs at the sensor rate, nominally 5 ms):

* Filters driven by the applied command u use the *exact zero-order-hold* discretisation:
  u really is held between samples, so the filtered signal is exact at the samples.
* Filters driven by a measured signal (rate, angle, f_2) use the *exact first-order-hold*
  (triangle-hold) discretisation: the signal is taken as piecewise linear between samples,
  which is second-order accurate and has no half-sample lag (ZOH on a measurement would
  bias z against Phi by half a sample).
* The continuous LS ODE  theta-dot = P eps Phi,  P-dot = beta P - P Phi Phi' P / m^2  is
  integrated *exactly* over each step with Phi and z held: in information form
  d(P^-1)/dt = -beta P^-1 + Phi Phi'/m^2 is linear, which gives
      P+ = (e^{-beta h} P^-1 + g Phi Phi')^-1   (Sherman-Morrison, no inversion),
      theta+ = theta + g P+ Phi (z - theta'Phi),   g = (1 - e^{-beta h}) / (beta m^2).
  Forward Euler would be unstable here (P0 = 1e5 gives P Phi^2 h >> 2); this update is
  unconditionally stable, keeps P symmetric positive definite and never divides by ~0.

Projection: the thesis prints (3.23)/(5.19) with "0 otherwise", which taken literally freezes
theta-hat forever once it touches a bound. We use the standard projection of [74]: an update
that stays inside [lower, upper] is accepted (also from the boundary inwards); one that would
leave is clipped to the bound and P is frozen for that step (P-dot = 0 "otherwise", as printed).
For the vector law only one component (the inertia parameter of Assumption 4.4.1) is bounded;
its clipping is the P-metric projection onto the face theta_j = bound.

Covariance bound (the thesis is silent): with forgetting and no excitation P grows as
e^{beta t}. As in [74, LS with forgetting and bounded P] P-dot is set to zero whenever the
forgetting step would push the largest diagonal entry of P above ``p_max`` (default P0).

Initial covariance (docs/controllers.md, chapters 3 and 5). For the scalar law the solution is
explicit: d(P^-1 theta~)/dt = -beta P^-1 theta~, so (m ~ 1, no projection)
    theta~(t) = theta~(0) / (1 + P0 int_0^t e^{beta s} Phi^2 ds):
the speed is P0 times the regressor energy, and P0 is not unit-free (theta^2 / (z^2 s)).
Read as a Kalman-Bucy filter (beta = 0, m = 1; tested exactly), P0 = E[theta~(0)^2] / N with
N the equation-error intensity: ``prior_covariance``. The printed P0 = 1e5 of 3.8.2/5.8.3 with
this vehicle's excitation (Phi ~ 6e-4 in the chapter-3 experiment) gives P0 int Phi^2 ~ 2 after
60 s; the defaults CH3_LS / CH5_LS keep every printed value except P0, set by that rule from
the thesis's own noise figure (5.8.2). The printed sets are CH3_LS_PRINTED / CH5_LS_PRINTED.
The normalisation m^2 = 1 + alpha_n Phi^2 is the one of [74] and irrelevant here
(alpha_n Phi^2 < 2e-5 in flight).

Start-up of the scalar identifiers (``RateInertiaLS``, ``AngleInertiaLS``): see ``_InertiaLS``
(filters survive ``reset()``, settle on the first sample, warm-up after every interruption).

Everything per step is plain Python floats (no numpy); the filter matrices are computed once
with scipy at construction (and again, cached, if the sample time changes).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import scipy.linalg as la


# ---------------------------------------------------------------------------------------------
# filters
# ---------------------------------------------------------------------------------------------

def tf2ss(num, den) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Controller canonical realisation of a proper num(s)/den(s), the same matrices as
    scipy.signal.tf2ss (tested); written out because importing scipy.signal costs about
    a second of process start-up."""
    num = np.atleast_1d(np.asarray(num, float))
    den = np.atleast_1d(np.asarray(den, float))
    if den[0] == 0 or len(num) > len(den):
        raise ValueError("improper or degenerate transfer function")
    num, den = num / den[0], den / den[0]
    n = len(den) - 1
    num = np.concatenate([np.zeros(n + 1 - len(num)), num])
    if n == 0:
        return np.zeros((0, 0)), np.zeros((0, 1)), np.zeros((1, 0)), np.array([[num[0]]])
    A = np.zeros((n, n))
    A[0, :] = -den[1:]
    A[1:, :-1] = np.eye(n - 1)
    B = np.zeros((n, 1))
    B[0, 0] = 1.0
    C = (num[1:] - num[0] * den[1:]).reshape(1, n)
    return A, B, C, np.array([[num[0]]])


class DiscreteFilter:
    """SISO LTI filter num(s)/den(s), discretised exactly for a ZOH or FOH input.

    ``hold='zoh'``: ``step(u, dt)`` advances with u held over the last interval (u = the
    command applied during it). ``hold='foh'``: u is the *new* sample and the input is taken
    linear between the previous and the new sample. Returns the output at the new instant.
    """

    def __init__(self, num, den, h: float, hold: str = "zoh"):
        if hold not in ("zoh", "foh"):
            raise ValueError("hold must be 'zoh' or 'foh'")
        A, B, C, D = tf2ss(num, den)
        self.n = A.shape[0]
        self._A, self._B = A, B
        self.C = [float(c) for c in C.ravel()]
        self.D = float(D.ravel()[0]) if D.size else 0.0
        self.hold = hold
        self._cache: dict[float, tuple] = {}
        self.h = h
        self._coeffs = self._disc(h)
        self.x = [0.0] * self.n
        self.u_last: float | None = None
        self.y = 0.0

    def _disc(self, h: float):
        """(Ad, B0, B1) as flat float tuples; x+ = Ad x + B0 u_prev + B1 u_new (B1 = 0 for ZOH)."""
        key = round(h, 9)
        if key in self._cache:
            return self._cache[key]
        n, A, B = self.n, self._A, self._B
        if self.hold == "zoh":
            M = np.zeros((n + 1, n + 1))
            M[:n, :n], M[:n, n:] = A, B
            E = la.expm(M * h)
            b0, b1 = E[:n, n], np.zeros(n)
        else:
            M = np.zeros((n + 2, n + 2))
            M[:n, :n], M[:n, n:n + 1] = A, B
            M[n, n + 1] = 1.0 / h
            E = la.expm(M * h)
            g1, g2 = E[:n, n], E[:n, n + 1]
            b0, b1 = g1 - g2, g2
        out = (tuple(float(v) for v in E[:n, :n].ravel()), tuple(float(v) for v in b0),
               tuple(float(v) for v in b1))
        self._cache[key] = out
        return out

    def reset(self) -> None:
        self.x = [0.0] * self.n
        self.u_last = None
        self.y = 0.0

    def settle(self, u0: float, du0: float = 0.0) -> float:
        """Put the filter in the state it would have after an infinitely long input ramp
        u(t) = u0 + du0 t ending now: x = -A^-1 B u0 - A^-2 B du0 (the forced response; A is
        Hurwitz for every filter used here). For a numerator with a double zero at s = 0
        (s^2/(s+lambda)^2) the output and its derivative are then zero, for a single zero
        (s/(s+lambda)) the output is zero for du0 = 0. Returns the output."""
        if self.n:
            Ai = np.linalg.inv(self._A)
            b = self._B.ravel()
            x = -Ai @ b * u0 - Ai @ Ai @ b * du0
            self.x = [float(v) for v in x]
        self.u_last = u0 if self.hold == "foh" else None
        self.y = sum(c * v for c, v in zip(self.C, self.x)) + self.D * u0
        return self.y

    def step(self, u: float, dt: float) -> float:
        if dt <= 0.0:  # repeated frame: no time has passed, only the input sample is recorded
            if self.hold == "foh":
                self.u_last = u
            self.y = sum(c * v for c, v in zip(self.C, self.x)) + self.D * u
            return self.y
        Ad, B0, B1 = self._coeffs if abs(dt - self.h) < 1e-12 else self._disc(dt)
        if self.hold == "zoh":
            up = u
        else:
            up = u if self.u_last is None else self.u_last
            self.u_last = u
        x, n, C = self.x, self.n, self.C
        # unrolled for the small orders used here (plain floats are ~10x cheaper than numpy)
        if n == 1:
            x0 = Ad[0] * x[0] + B0[0] * up + B1[0] * u
            self.x = [x0]
            y = C[0] * x0
        elif n == 2:
            x0 = Ad[0] * x[0] + Ad[1] * x[1] + B0[0] * up + B1[0] * u
            x1 = Ad[2] * x[0] + Ad[3] * x[1] + B0[1] * up + B1[1] * u
            self.x = [x0, x1]
            y = C[0] * x0 + C[1] * x1
        elif n == 3:
            a, b, c = x
            x0 = Ad[0] * a + Ad[1] * b + Ad[2] * c + B0[0] * up + B1[0] * u
            x1 = Ad[3] * a + Ad[4] * b + Ad[5] * c + B0[1] * up + B1[1] * u
            x2 = Ad[6] * a + Ad[7] * b + Ad[8] * c + B0[2] * up + B1[2] * u
            self.x = [x0, x1, x2]
            y = C[0] * x0 + C[1] * x1 + C[2] * x2
        else:
            xn = [sum(Ad[i * n + j] * x[j] for j in range(n)) + B0[i] * up + B1[i] * u
                  for i in range(n)]
            self.x = xn
            y = sum(ci * v for ci, v in zip(C, xn))
        self.y = y + self.D * u
        return self.y


def _poly(roots) -> list[float]:
    return [float(c) for c in np.real(np.poly(roots))]


# ---------------------------------------------------------------------------------------------
# least squares cores
# ---------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class LSParams:
    """Design parameters of one LS identifier (units follow the parameter)."""

    theta0: tuple[float, ...]          # initial estimate theta-hat(0)
    P0: float                          # initial covariance, P(0) = P0 * I
    beta: float                        # forgetting factor, 1/s
    lower: float                       # projection bounds of the bounded component
    upper: float
    proj_index: int = 0                # which component is bounded (Assumptions 3.6.1/4.4.1)
    alpha_n: float = 1.0               # normalisation m^2 = 1 + alpha_n Phi'Phi
    lam_radps: float = 2.0             # pole lambda of the 1/(s+lambda) filters (thesis silent)
    p_max: float | None = None         # covariance bound; None -> P0

    def validate(self) -> None:
        if not (self.lower < self.upper and self.P0 > 0 and self.beta >= 0 and self.lam_radps > 0
                and self.alpha_n > 0):
            raise ValueError(f"invalid LS parameters: {self}")
        if not self.lower <= self.theta0[self.proj_index] <= self.upper:
            raise ValueError("theta0 outside the projection bounds")


def prior_covariance(lower: float, upper: float, theta0: float, noise_intensity: float) -> float:
    """Initial covariance P0 of the scalar LS by its Kalman-Bucy reading.

    With beta = 0 and m = 1, (3.23)/(5.19) is the Kalman-Bucy filter of the constant theta
    measured through z = theta Phi + v, v white of intensity N (units of z^2 s), with the
    filter covariance equal to N P. So P(0) = E[(theta* - theta0)^2] / N: the prior's mean
    square error (theta* uniform on [lower, upper], Assumption 3.6.1) over the equation-error
    intensity. Unlike a bare number, this is invariant to the units of u and of the rates
    and to the filter gains (both z and Phi scale with 1/lambda; P0 Phi^2 does not).
    """
    if not (lower < upper and noise_intensity > 0):
        raise ValueError("need lower < upper and a positive noise intensity")
    a, b = lower - theta0, upper - theta0
    return (b ** 3 - a ** 3) / (3.0 * (upper - lower)) / noise_intensity


# Equation-error intensity N of (3.22) and (5.18), (rad/s)^2 s resp. rad^2 s. Both z filters
# pass the measurement noise unattenuated at high frequency (s/(s+lambda) on the rate,
# s^2/(s+lambda)^2 on the angle) and Phi is noise-free, so the residual z - theta* Phi is
# close to white with N = sigma^2 T_s. With the Qball's measured noise of 5.8.2 (5.51),
# Var(w) = 0.0003, which the thesis adds to the attitude, and T_s = 5 ms: N = 1.5e-6.
# Measured in this pipeline (regression of the residual onto Phi in 5-10 s windows,
# N = E[(int r Phi)^2 / int Phi^2]): 0.5e-6 .. 2.1e-6 for (3.22) on ALQT attitude flights,
# 0.7e-6 .. 2.3e-6 for (5.18) on ALQC/AMC spiral flights (tests/test_adaptive_in_pipeline.py).
NOISE_VAR_583 = 0.0003
EQ_NOISE_INTENSITY = NOISE_VAR_583 * 0.005

# Section 3.8.2 / Remark 3.6.1: theta = 1/J in [10, 49], beta = 0.001, P0 = 1e5, theta0 = 10.
CH3_LS_PRINTED = LSParams(theta0=(10.0,), P0=1e5, beta=0.001, lower=10.0, upper=49.0, alpha_n=0.1)
# Default: the printed settings with P0 by the Kalman-Bucy rule, (39^2/3)/1.5e-6 = 3.4e8
# (docs/controllers.md, chapter 3: with this excitation the printed 1e5 needs 3-14 min).
CH3_LS = replace(CH3_LS_PRINTED, P0=prior_covariance(10.0, 49.0, 10.0, EQ_NOISE_INTENSITY))
# Section 4.7.1: beta = 0.001, P0 = 1e5 I3, theta0 = [-0.75, -0.5, 0.05]. Bounds on
# theta_3 = 1/b_i = J/(2l) are not given (Assumption 4.4.1 only says they are known): we take
# J in [0.01, 0.1] kg m^2, i.e. theta_3 in [0.025, 0.25] for roll/pitch.
CH4_LS = LSParams(theta0=(-0.75, -0.5, 0.05), P0=1e5, beta=0.001, lower=0.025, upper=0.25,
                  proj_index=2, alpha_n=1.0)
# Section 5.8.3: beta = 0.1, P(0) = 1e5, theta(0) = 5, 5 <= theta <= 77; m^2 = 1 + Phi^2.
CH5_LS_PRINTED = LSParams(theta0=(5.0,), P0=1e5, beta=0.1, lower=5.0, upper=77.0, alpha_n=1.0)
# Default: the printed settings (beta = 0.1 included) with P0 = (72^2/3)/1.5e-6 = 1.15e9.
CH5_LS = replace(CH5_LS_PRINTED, P0=prior_covariance(5.0, 77.0, 5.0, EQ_NOISE_INTENSITY))


class ScalarLS:
    """theta-dot = Pr(P eps Phi), P-dot = beta P - P^2 Phi^2/m^2, integrated exactly per step."""

    def __init__(self, params: LSParams):
        params.validate()
        self.p = params
        self._pmax = params.P0 if params.p_max is None else params.p_max
        self._eb_cache = (None, 1.0, 0.0)
        self.reset()

    def reset(self) -> None:
        self.theta = float(self.p.theta0[0])
        self.P = float(self.p.P0)
        self.eps = 0.0
        self.projected = False

    def _forget(self, dt: float) -> tuple[float, float]:
        h, eb, gam = self._eb_cache
        if h != dt:
            b = self.p.beta
            eb = math.exp(-b * dt)
            gam = (1.0 - eb) / b if b > 0 else dt
            self._eb_cache = (dt, eb, gam)
        return eb, gam

    def update(self, z: float, phi: float, dt: float) -> float:
        if not (dt > 0.0 and math.isfinite(z) and math.isfinite(phi)):
            return self.theta
        eb, gam = self._forget(dt)
        m2 = 1.0 + self.p.alpha_n * phi * phi
        g = gam / m2
        P = self.P
        c = g * phi * phi
        Pn = P / (eb + c * P)
        if Pn > self._pmax:            # bounded covariance: no forgetting this step
            Pn = P / (1.0 + c * P)
        self.eps = (z - self.theta * phi) / m2
        th = self.theta + gam * Pn * phi * self.eps
        lo, hi = self.p.lower, self.p.upper
        if lo <= th <= hi:
            self.theta, self.P, self.projected = th, Pn, False
        else:                          # projection: clip, freeze P
            self.theta, self.projected = (lo if th < lo else hi), True
        return self.theta


class VectorLS:
    """The n-parameter version (4.38): P is n x n, one component bounded by projection.

    Same exact-step update as ``ScalarLS``; unrolled for n = 3 (the only size the thesis uses).
    """

    def __init__(self, params: LSParams):
        params.validate()
        self.p = params
        self.n = len(params.theta0)
        self._pmax = params.P0 if params.p_max is None else params.p_max
        self._eb = (None, 1.0, 0.0)
        self.reset()

    def reset(self) -> None:
        n = self.n
        self.theta = [float(v) for v in self.p.theta0]
        self.P = [[float(self.p.P0) if i == j else 0.0 for j in range(n)] for i in range(n)]
        self.eps = 0.0
        self.projected = False

    def update(self, z: float, phi, dt: float) -> list[float]:
        if not (dt > 0.0 and math.isfinite(z)):
            return self.theta
        h, eb, gam = self._eb
        if h != dt:
            b = self.p.beta
            eb = math.exp(-b * dt)
            gam = (1.0 - eb) / b if b > 0 else dt
            self._eb = (dt, eb, gam)
        if self.n != 3:
            return self._update_n(z, phi, eb, gam)
        f0, f1, f2 = phi
        if not (math.isfinite(f0) and math.isfinite(f1) and math.isfinite(f2)):
            return self.theta
        (p00, p01, p02), (_, p11, p12), (_, _, p22) = self.P
        m2 = 1.0 + self.p.alpha_n * (f0 * f0 + f1 * f1 + f2 * f2)
        g = gam / m2
        q0 = p00 * f0 + p01 * f1 + p02 * f2          # q = P phi
        q1 = p01 * f0 + p11 * f1 + p12 * f2
        q2 = p02 * f0 + p12 * f1 + p22 * f2
        s = q0 * f0 + q1 * f1 + q2 * f2              # phi'P phi
        # P+ = (e P^-1 + g phi phi')^-1 = (P - k q q')/e, k = (g/e)/(1 + (g/e) s)  (Sherman-Morrison)
        e = eb
        k = (g / e) / (1.0 + (g / e) * s)
        if max(p00 - k * q0 * q0, p11 - k * q1 * q1, p22 - k * q2 * q2) / e > self._pmax:
            e = 1.0                                  # bounded covariance: no forgetting this step
            k = g / (1.0 + g * s)
        t0, t1, t2 = self.theta
        self.eps = (z - (t0 * f0 + t1 * f1 + t2 * f2)) / m2
        c = gam * self.eps * (1.0 - k * s) / e       # theta+ = theta + gam eps P+ phi, P+ phi = q(1-ks)/e
        cand = [t0 + c * q0, t1 + c * q1, t2 + c * q2]
        j = self.p.proj_index
        lo, hi = self.p.lower, self.p.upper
        if lo <= cand[j] <= hi:
            ie = 1.0 / e
            a01, a02, a12 = (p01 - k * q0 * q1) * ie, (p02 - k * q0 * q2) * ie, (p12 - k * q1 * q2) * ie
            self.P = [[(p00 - k * q0 * q0) * ie, a01, a02], [a01, (p11 - k * q1 * q1) * ie, a12],
                      [a02, a12, (p22 - k * q2 * q2) * ie]]
            self.theta = cand
            self.projected = False
        else:
            self._project(cand)
        return self.theta

    def _project(self, cand) -> None:
        """P-metric projection onto the face theta_j = bound; P frozen (P-dot = 0)."""
        P, j, n = self.P, self.p.proj_index, self.n
        bnd = self.p.lower if cand[j] < self.p.lower else self.p.upper
        d = (cand[j] - bnd) / P[j][j]
        cand = [cand[i] - P[i][j] * d for i in range(n)]
        cand[j] = bnd
        self.theta, self.projected = cand, True

    def _update_n(self, z, phi, eb, gam):
        n, P, th = self.n, self.P, self.theta
        if not all(math.isfinite(v) for v in phi):
            return th
        m2 = 1.0 + self.p.alpha_n * sum(v * v for v in phi)
        g = gam / m2
        q = [sum(P[i][j] * phi[j] for j in range(n)) for i in range(n)]
        s = sum(a * f for a, f in zip(q, phi))
        e = eb
        k = (g / e) / (1.0 + (g / e) * s)
        if max((P[i][i] - k * q[i] * q[i]) / e for i in range(n)) > self._pmax:
            e, k = 1.0, g / (1.0 + g * s)
        self.eps = (z - sum(t * f for t, f in zip(th, phi))) / m2
        c = gam * self.eps * (1.0 - k * s) / e
        cand = [th[i] + c * q[i] for i in range(n)]
        j = self.p.proj_index
        if self.p.lower <= cand[j] <= self.p.upper:
            self.theta = cand
            self.P = [[(P[i][jj] - k * q[i] * q[jj]) / e for jj in range(n)] for i in range(n)]
            self.projected = False
        else:
            self._project(cand)
        return self.theta


# ---------------------------------------------------------------------------------------------
# the thesis's identifiers
# ---------------------------------------------------------------------------------------------

class _InertiaLS:
    """Common part of the scalar inertia identifiers (3.22)-(3.23) and (5.18)-(5.19).

    Start-up (the thesis is silent). The parametric models hold exactly only for filters
    whose past is consistent with the model; a filter started on a moving vehicle, or
    carried through a ground contact (the floor's torques are not in (3.1)/(5.17)), adds
    its initial-condition response (the exponentially decaying term of [74]), which decays
    like e^{-lambda t} for (3.22) and (1 + lambda t) e^{-lambda t} for (5.18). Hence:

    * the regression filters are signal history, not an estimate: ``reset()`` restarts the
      *estimate* (theta-hat = theta0, P = P0) and leaves them running, so a reset in flight
      (the pipeline resets the controller when Offboard tracking starts) loses nothing;
      ``restart()`` also clears them (they settle on the next sample, z = 0);
    * adaptation starts only after ``warmup_s`` of uninterrupted ``adapt=True`` (after the
      first sample and after every ground contact): the time for the slowest
      initial-condition mode to fall below 2 %, 4/lambda for (3.22), 6/lambda for (5.18).
      With the printed P0 = 1e5 the start-up term hardly matters; with a covariance of
      ~3e8 (CH3_LS) the first second of data would otherwise dominate theta-hat (tested).
    """

    fz: DiscreteFilter
    fphi: DiscreteFilter
    WARMUP_LAMBDAS = 4.0

    def __init__(self, params: LSParams, warmup_s: float | None):
        if warmup_s is None:
            warmup_s = self.WARMUP_LAMBDAS / params.lam_radps
        if not warmup_s >= 0.0:
            raise ValueError("warmup_s must be >= 0")
        self.ls = ScalarLS(params)
        self.warmup_s = float(warmup_s)
        self.restart()

    @property
    def theta(self) -> float:
        return self.ls.theta

    @property
    def adapting(self) -> bool:
        """True once the warm-up after the last interruption is over."""
        return self._run >= self.warmup_s

    def reset(self) -> None:
        """Restart the estimate (theta0, P0); the filters keep their state."""
        self.ls.reset()

    def restart(self) -> None:
        """Restart everything: estimate, filters (settled on the next sample), warm-up."""
        self.fz.reset()
        self.fphi.reset()
        self.ls.reset()
        self.z = self.phi = 0.0
        self._cold = True
        self._run = 0.0

    def _step(self, sig: float, dsig: float, u_applied: float, dt: float, adapt: bool) -> float:
        if self._cold:
            if not (math.isfinite(sig) and math.isfinite(dsig)):
                return self.ls.theta
            z = self.fz.settle(sig, dsig)
            phi = self.fphi.y
            self._cold = False
            self._run = 0.0
        else:
            z = self.fz.step(sig, dt)
            phi = self.fphi.step(u_applied, dt)
            if not (math.isfinite(z) and math.isfinite(phi)):   # a garbage sample: start over
                self.fz.reset()
                self.fphi.reset()
                self._cold = True
                self.z = self.phi = 0.0
                return self.ls.theta
        self.z, self.phi = z, phi
        if not adapt:
            self._run = 0.0
            return self.ls.theta
        if self._run < self.warmup_s:
            self._run += max(dt, 0.0)
            return self.ls.theta
        return self.ls.update(z, phi, dt)


class RateInertiaLS(_InertiaLS):
    """(3.22)-(3.23): estimate theta = 1/J of one roll/pitch axis from its Euler rate.

    z = s/(s+lambda)[phi-dot] (FOH), Phi = 2lKb/((s+lambda)(s+b))[u] (ZOH), scalar LS.
    ``sigma_K`` is 2lK (thrust-to-torque times armature gain, N m per unit PWM).
    ``warmup_s=None``: 4/lambda (see _InertiaLS).
    """

    WARMUP_LAMBDAS = 4.0

    def __init__(self, sigma_K: float, b: float, params: LSParams = CH3_LS, h: float = 0.005,
                 warmup_s: float | None = None):
        lam = params.lam_radps
        self.fz = DiscreteFilter([1.0, 0.0], [1.0, lam], h, "foh")
        self.fphi = DiscreteFilter([sigma_K * b], _poly([-lam, -b]), h, "zoh")
        super().__init__(params, warmup_s)

    def update(self, rate: float, u_applied: float, dt: float, adapt: bool = True) -> float:
        """``rate`` measured now; ``u_applied`` the input held over the last dt."""
        return self._step(rate, 0.0, u_applied, dt, adapt)


class AngleInertiaLS(_InertiaLS):
    """(5.18)-(5.19): z = s^2/(s+lambda)^2 [phi] (FOH), Phi = sigma K b/((s+lambda)^2 (s+b))[u].

    ``rate`` (optional) settles the z filter on the angle's current slope at a cold start.
    ``warmup_s=None``: 6/lambda (see _InertiaLS).
    """

    WARMUP_LAMBDAS = 6.0

    def __init__(self, sigma_K: float, b: float, params: LSParams = CH5_LS, h: float = 0.005,
                 warmup_s: float | None = None):
        lam = params.lam_radps
        self.fz = DiscreteFilter([1.0, 0.0, 0.0], _poly([-lam, -lam]), h, "foh")
        self.fphi = DiscreteFilter([sigma_K * b], _poly([-lam, -lam, -b]), h, "zoh")
        super().__init__(params, warmup_s)

    def update(self, angle: float, u_applied: float, dt: float, adapt: bool = True,
               rate: float = 0.0) -> float:
        return self._step(angle, rate, u_applied, dt, adapt)


class AttitudeLS3:
    """(4.36)-(4.38) for one attitude axis i: theta* = [a1_i/b_i, a2_i/b_i, 1/b_i].

    From (4.34), with b_i = sigma_i/J_i, T_i = b_i^-1 w-dot - a1bar w - a2bar f2 (the printed
    (4.35) has the opposite sign on every term, which contradicts (4.34) and (4.45); with the
    printed signs the third parameter would be -1/b_i < 0, against Assumption 4.4.1). So

        z   = 1/(s+lambda)[T_i] = K b/((s+lambda)(s+b))[u_i]     (ZOH on the applied u)
        Phi = [-1/(s+lambda)[w_i], -1/(s+lambda)[f2_i], s/(s+lambda)[w_i]]   (FOH)

    gives z = theta*' Phi with theta* exactly the [a1bar, a2bar, a3bar] that (4.45)-(4.46) use.
    T in newtons; ``K`` the armature gain.
    """

    def __init__(self, K: float, b: float, params: LSParams = CH4_LS, h: float = 0.005):
        lam = params.lam_radps
        self.lam = lam
        self.fz = DiscreteFilter([K * b], _poly([-lam, -b]), h, "zoh")
        self.fw = DiscreteFilter([1.0], [1.0, lam], h, "foh")
        self.ff2 = DiscreteFilter([1.0], [1.0, lam], h, "foh")
        self.ls = VectorLS(params)
        self.phi = (0.0, 0.0, 0.0)
        self.z = 0.0

    @property
    def theta(self) -> list[float]:
        return self.ls.theta

    def reset(self) -> None:
        for f in (self.fz, self.fw, self.ff2):
            f.reset()
        self.ls.reset()

    def update(self, w: float, f2: float, u_applied: float, dt: float, adapt: bool = True):
        z = self.fz.step(u_applied, dt)
        xw = self.fw.step(w, dt)
        xf = self.ff2.step(f2, dt)
        self.phi = (-xw, -xf, w - self.lam * xw)
        self.z = z
        return self.ls.update(z, self.phi, dt) if adapt else self.ls.theta

"""AMC: adaptive mixing control of roll/pitch, (5.33)-(5.50), Section 5.8.3.

* Candidate subsets Omega^h (5.34) of [5, 77] (n = 11) and, for each, the nominal LQR gain
  K^h computed at theta^{ho} = the bump centre a^h (default, ``design_at="bump_centres"``:
  with the default design this reproduces Table 5.1 to 1e-7) or at the subset midpoint of
  (5.39) (``design_at="midpoints"``; differs only for Omega^1, 7.5, and Omega^11, 73.5).
* Bump functions (5.40)-(5.41) eta^h = exp(-1/(1 - rho_h^2)) for |rho_h| < 1,
  rho_h = (theta-hat - a^h)/b^h, a = {5, 12, ..., 75}, b = 5; weights (5.42)
  kappa^h = eta^h / sum eta (kappa^h = 0 outside Omega^h); control (5.43)
  u = sum_h kappa^h u^h = -(sum_h kappa^h K^h) x. With the 5.8.3 numbers at most two
  neighbouring bumps overlap, so (5.45) holds with kappa^h + kappa^{h+1} = 1.
* Mixing stability (5.47)-(5.50): for every neighbouring pair and every theta on a grid over
  the overlap Omega^h cap Omega^{h+1}, both closed-loop characteristic polynomials
  c^h(s) = det(sI - A(theta) + B(theta) K^h) must be Hurwitz and the convex combination
  kappa c^h + (1 - kappa) c^{h+1} Hurwitz for all kappa in [0, 1]. By Bialas' theorem [28] the
  latter holds iff W = H(c^h)^-1 H(c^{h+1}) (H = Hurwitz matrix) has no eigenvalue on the
  closed negative real axis; the thesis's "eig(W) in (0, inf]" is that condition when the
  eigenvalues are real, and is what the printed design satisfies (all eigenvalues real and
  positive here; both readings are checked and reported). A candidate set that fails raises
  ``MixingStabilityError`` naming the pair (h, h+1).

The attitude weights and realisation are those of alqc.py (``design="table51"`` by default).
With them the gains vary little over [5, 77], so AMC and ALQC fly alike: in the pipeline their
control total variation differs by < 2 % (tests/test_adaptive_in_pipeline.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from onboard.control.alqc import (Chapter5Controller, Chapter5Gains, attitude_model, lqr_gain,
                                  make_ch5_gains)
from onboard.control.registry import register
from sitl.qball import QballParams

SUBSETS_583 = ((5, 10), (7, 17), (14, 24), (21, 31), (28, 38), (35, 45), (42, 52), (49, 59),
               (56, 66), (63, 73), (70, 77))
BUMP_A_583 = (5, 12, 19, 26, 33, 40, 47, 54, 61, 68, 75)
BUMP_B_583 = 5.0


class MixingStabilityError(ValueError):
    """The mixing condition (5.50) fails for the neighbouring candidates (h, h+1) (1-based)."""

    def __init__(self, pair: tuple[int, int], theta: float, detail: str):
        self.pair = pair
        self.theta = theta
        super().__init__(f"mixing of candidates {pair} is not stable at theta = {theta:g}: {detail}")


def bump(theta: float, a: float, b: float) -> float:
    """(5.40)-(5.41)."""
    r = (theta - a) / b
    r2 = r * r
    return math.exp(-1.0 / (1.0 - r2)) if r2 < 1.0 else 0.0


def mixing_weights(theta: float, a_list, b_list, subsets) -> list[float]:
    """kappa^h of (5.42) (zero outside Omega^h; falls back to the nearest subset if all vanish)."""
    eta = [bump(theta, a, b) if lo <= theta <= hi else 0.0
           for a, b, (lo, hi) in zip(a_list, b_list, subsets)]
    s = sum(eta)
    if s <= 0.0:   # cannot happen for the 5.8.3 set on [5, 77]; keep a defined output anyway
        h = min(range(len(subsets)), key=lambda i: abs(theta - 0.5 * sum(subsets[i])))
        return [1.0 if i == h else 0.0 for i in range(len(subsets))]
    return [v / s for v in eta]


def hurwitz_matrix(c) -> np.ndarray:
    """Hurwitz matrix of a0 s^n + a1 s^(n-1) + ... + an (coefficients highest power first)."""
    c = np.asarray(c, dtype=float)
    n = len(c) - 1
    H = np.zeros((n, n))
    for i in range(n):
        for j in range(n):
            k = 2 * (j + 1) - (i + 1)   # H[i][j] = a_{2j - i} with 1-based indices
            if 0 <= k <= n:
                H[i, j] = c[k]
    return H


def is_hurwitz(c) -> bool:
    return bool(np.all(np.roots(c).real < 0.0))


def segment_eigs(c0, c1) -> np.ndarray:
    """eig(H(c0)^-1 H(c1)) of (5.50)."""
    return np.linalg.eigvals(np.linalg.solve(hurwitz_matrix(c0), hurwitz_matrix(c1)))


def closed_loop_poly(theta: float, Kc, sigma_K: float, b: float, realization: str) -> np.ndarray:
    A, B = attitude_model(theta, sigma_K, b, realization)
    return np.real(np.poly(A - B @ np.asarray(Kc, dtype=float).reshape(1, -1)))


@dataclass
class MixingReport:
    pair: tuple[int, int]
    theta: float
    eigs: np.ndarray
    bialas_ok: bool        # no eigenvalue on (-inf, 0]
    all_real_positive: bool  # the thesis's "(0, inf]" read literally


def check_mixing(gains, subsets, sigma_K, b, realization, n_theta: int = 5) -> list[MixingReport]:
    """(5.50) for every neighbouring pair on a grid over their overlap; raises on failure."""
    reports = []
    for h in range(len(subsets) - 1):
        lo, hi = subsets[h + 1][0], subsets[h][1]
        if lo > hi:
            raise MixingStabilityError((h + 1, h + 2), lo, "subsets do not overlap")
        for th in np.linspace(lo, hi, n_theta):
            c0 = closed_loop_poly(th, gains[h], sigma_K, b, realization)
            c1 = closed_loop_poly(th, gains[h + 1], sigma_K, b, realization)
            for k, c in ((h + 1, c0), (h + 2, c1)):
                if not is_hurwitz(c):
                    raise MixingStabilityError((h + 1, h + 2), float(th),
                                               f"candidate {k} alone is not Hurwitz")
            ev = segment_eigs(c0, c1)
            real_neg = [e for e in ev if abs(e.imag) <= 1e-9 * max(1.0, abs(e)) and e.real <= 0.0]
            ok = not real_neg
            pos = bool(np.all(np.abs(ev.imag) <= 1e-9 * np.maximum(1.0, np.abs(ev))) and np.all(ev.real > 0))
            if not ok:
                raise MixingStabilityError((h + 1, h + 2), float(th),
                                           f"eig(H^-1 H) has non-positive real eigenvalues {real_neg}")
            reports.append(MixingReport((h + 1, h + 2), float(th), ev, ok, pos))
    return reports


class AMCDesign:
    """Candidate gains K^h (at the bump centres, i.e. Table 5.1, or at the (5.39) midpoints),
    bump parameters, checked by (5.50)."""

    def __init__(self, params: QballParams, gains: Chapter5Gains, subsets=SUBSETS_583,
                 bump_a=BUMP_A_583, bump_b=BUMP_B_583, candidate_gains=None,
                 design_at: str = "bump_centres"):
        """``candidate_gains`` replaces the computed K^h (e.g. Table 5.1, for checking).
        ``design_at``: where K^h is computed, "bump_centres" (theta^ho = a^h, where kappa^h = 1:
        this reproduces Table 5.1) or "midpoints" ((5.39); differs only for Omega^1, 7.5 vs 5,
        and Omega^11, 73.5 vs 75)."""
        if not (len(subsets) == len(bump_a)):
            raise ValueError("one bump per subset")
        if design_at not in ("bump_centres", "midpoints"):
            raise ValueError("design_at must be 'bump_centres' or 'midpoints'")
        self.subsets = tuple((float(lo), float(hi)) for lo, hi in subsets)
        self.a = tuple(float(v) for v in bump_a)
        self.b = tuple(float(bump_b) for _ in bump_a) if np.isscalar(bump_b) else tuple(bump_b)
        self.sK = 2.0 * params.arm_length_m * params.armature_gain_N
        self.bw = params.motor_bandwidth_radps
        self.real = gains.realization
        if design_at == "midpoints":
            self.theta_o = [0.5 * (lo + hi) for lo, hi in self.subsets]       # (5.39)
        else:
            self.theta_o = list(self.a)                                       # Table 5.1
        if candidate_gains is None:
            self.K = [[float(v) for v in lqr_gain(t, gains.Q, gains.R, self.sK, self.bw, self.real)]
                      for t in self.theta_o]
        else:
            if len(candidate_gains) != len(self.subsets):
                raise ValueError("one gain vector per subset")
            self.K = [[float(v) for v in k] for k in candidate_gains]
        self.report = check_mixing(self.K, self.subsets, self.sK, self.bw, self.real)

    def weights(self, theta: float) -> list[float]:
        return mixing_weights(theta, self.a, self.b, self.subsets)

    def gain(self, theta: float) -> tuple[list[float], list[float]]:
        kap = self.weights(theta)
        Km = [0.0, 0.0, 0.0, 0.0]
        for k, K in zip(kap, self.K):
            if k:
                for j in range(4):
                    Km[j] += k * K[j]
        return Km, kap


class AMCController(Chapter5Controller):
    """"amc": roll/pitch u = -(sum kappa^h K^h) x (5.43)/(5.45), kappa from theta-hat (5.19)."""

    name = "amc"

    def __init__(self, params: QballParams = QballParams(), gains: Chapter5Gains | None = None,
                 subsets=SUBSETS_583, bump_a=BUMP_A_583, bump_b=BUMP_B_583, candidate_gains=None,
                 design_at: str = "bump_centres"):
        gains = gains or Chapter5Gains()
        self.design = AMCDesign(params, gains, subsets, bump_a, bump_b, candidate_gains, design_at)
        n = len(self.design.subsets)

        def make(axis):
            name = ("phi", "theta")[axis]
            keys = [f"kappa_{name}_{h + 1}" for h in range(n)]

            def fn(th):
                K, kap = self.design.gain(th)
                return K, dict(zip(keys, kap))
            return fn

        super().__init__(params, gains, make)


def _factory(params: QballParams = QballParams(), gains: dict | None = None) -> AMCController:
    return AMCController(params, make_ch5_gains(gains))


register("amc", 8, _factory, Chapter5Gains)

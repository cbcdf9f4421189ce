"""Generic infinite-horizon linear quadratic tracking, (3.24)-(3.31), and plain LQR.

For the plant (3.24)  x-dot = A x + B u,  y = C x,  tracking z(t) with e = z - y and the cost
(3.26)  J = 1/2 int (e'Qe + u'Ru) dt, the infinite-horizon LQT of Section 3.6.2 is

* P-bar, the stabilising solution of the ARE (3.28)
      -P A - A'P + P B R^-1 B'P - C'QC = 0
  (the standard continuous ARE with state weight C'QC; solved by scipy);
* the approximate feed-forward vector (3.31), valid for slowly varying z,
      g-bar = [A' - P B R^-1 B']^-1 (-C'Q z) = M z,
  which is the equilibrium of (3.29) for constant z;
* the control (3.30)  u* = -R^-1 B'P x + R^-1 B' g-bar = -K x + K_z z.

Everything here is numpy/scipy and meant for *design time* (constructors, tables, tests):
a 3x3 ARE costs ~0.5 ms, far too slow for a 200 Hz loop. Controllers precompute K and K_z
(or use closed forms, see alqt.py) and run the per-step law in plain floats.

A fact used by the attitude and fixed-wing designs (tested in tests/test_lqt.py): if the
first column of A is zero and C = [1, 0, ..., 0] (an integrator chain from the output), then
M = P e_1 exactly, so g-bar is the first column of P times z and K_z = K_1: the LQT law is
u = -K (x - [z, 0, ..., 0]'), which tracks constant references without steady-state error.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.linalg as la


def _m(a) -> np.ndarray:
    return np.atleast_2d(np.asarray(a, dtype=float))


def lqt_are(A, B, C, Q, R) -> np.ndarray:
    """P-bar of (3.28): the stabilising solution of -PA - A'P + PBR^-1B'P - C'QC = 0."""
    A, B, C, Q, R = _m(A), _m(B), _m(C), _m(Q), _m(R)
    return la.solve_continuous_are(A, B, C.T @ Q @ C, R)


def are_residual(P, A, B, C, Q, R) -> np.ndarray:
    """Left-hand side of (3.28) at P (zero for the exact solution)."""
    P, A, B, C, Q, R = _m(P), _m(A), _m(B), _m(C), _m(Q), _m(R)
    return -P @ A - A.T @ P + P @ B @ np.linalg.solve(R, B.T) @ P - C.T @ Q @ C


def lqt_feedback_gain(P, B, R) -> np.ndarray:
    """K = R^-1 B' P-bar, the state-feedback gain of (3.30)."""
    return np.linalg.solve(_m(R), _m(B).T @ _m(P))


def lqt_feedforward_map(A, B, C, Q, R, P) -> np.ndarray:
    """M of (3.31): g-bar = M z with M = [A' - P B R^-1 B']^-1 (-C'Q)."""
    A, B, C, Q, R, P = _m(A), _m(B), _m(C), _m(Q), _m(R), _m(P)
    return np.linalg.solve(A.T - P @ B @ np.linalg.solve(R, B.T), -C.T @ Q)


def g_dot(g, z, A, B, R, P, C, Q) -> np.ndarray:
    """Right-hand side of (3.29): g-dot = -[A' - P B R^-1 B'] g - C'Q z (g-bar makes it 0)."""
    A, B, R, P, C, Q = _m(A), _m(B), _m(R), _m(P), _m(C), _m(Q)
    g = np.asarray(g, dtype=float).reshape(-1, 1)
    z = np.asarray(z, dtype=float).reshape(-1, 1)
    return -(A.T - P @ B @ np.linalg.solve(R, B.T)) @ g - C.T @ Q @ z


def lqt_control(K, Kz, x, z) -> np.ndarray:
    """(3.30) with g = g-bar: u = -K x + K_z z."""
    return -_m(K) @ np.asarray(x, dtype=float).reshape(-1, 1) + _m(Kz) @ np.asarray(
        z, dtype=float).reshape(-1, 1)


def lqr(A, B, Q, R) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Continuous LQR (5.21)-(5.24), python-control style: returns (K, P, closed-loop poles)."""
    A, B, Q, R = _m(A), _m(B), _m(Q), _m(R)
    P = la.solve_continuous_are(A, B, Q, R)
    K = np.linalg.solve(R, B.T @ P)
    return K, P, np.linalg.eigvals(A - B @ K)


@dataclass
class LQTDesign:
    """An infinite-horizon LQT design for (3.24): P-bar, K, M and K_z computed at construction."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    P: np.ndarray = field(init=False)
    K: np.ndarray = field(init=False)    # R^-1 B'P: u_fb = -K x
    M: np.ndarray = field(init=False)    # g-bar = M z (3.31)
    Kz: np.ndarray = field(init=False)   # R^-1 B'M: u_ff = K_z z

    def __post_init__(self) -> None:
        self.A, self.B, self.C, self.Q, self.R = (_m(self.A), _m(self.B), _m(self.C), _m(self.Q),
                                                  _m(self.R))
        self.P = lqt_are(self.A, self.B, self.C, self.Q, self.R)
        self.K = lqt_feedback_gain(self.P, self.B, self.R)
        self.M = lqt_feedforward_map(self.A, self.B, self.C, self.Q, self.R, self.P)
        self.Kz = np.linalg.solve(self.R, self.B.T @ self.M)

    def control(self, x, z) -> np.ndarray:
        return lqt_control(self.K, self.Kz, x, z)

    def g_bar(self, z) -> np.ndarray:
        return self.M @ np.asarray(z, dtype=float).reshape(-1, 1)

    def residual(self) -> float:
        """Largest entry of the ARE residual (3.28), relative to the largest term."""
        r = are_residual(self.P, self.A, self.B, self.C, self.Q, self.R)
        scale = max(np.abs(self.C.T @ self.Q @ self.C).max(), np.abs(self.P @ self.A).max(), 1e-300)
        return float(np.abs(r).max() / scale)

    def closed_loop_poles(self) -> np.ndarray:
        return np.linalg.eigvals(self.A - self.B @ self.K)

    def dc_gain(self) -> np.ndarray:
        """Steady-state y/z of the closed loop x-dot = (A - BK)x + B K_z z."""
        Acl = self.A - self.B @ self.K
        return self.C @ np.linalg.solve(-Acl, self.B @ self.Kz)

"""Linear Kalman filter for one attitude axis (Section 3.5.2, (3.13)-(3.21)).

State x = [varphi, varphi-dot, T_varphi/K] of model (3.1), discretised as (3.15)
with the *nominal* inertia (Remark 3.6.1); measurement y = [varphi_acc, varphi-dot]
from the accelerometer (3.10) and the gyro; input u = the attitude input applied.

Two implementations of the same equations:

* ``backend="filterpy"`` -- filterpy.kalman.KalmanFilter, the reference;
* ``backend="scalar"`` (default) -- (3.16)-(3.21) written out in plain floats,
  exploiting the sparsity of A_d and C_d. It costs ~6 us per step instead of ~26 us
  and agrees with filterpy to ~1e-12 (tests/test_estimators.py), which is what lets
  the whole estimator + controller fit the 200 Hz budget in CPython.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class AttitudeKFParams:
    """Section 3.8.2: Q_K = 1e-3 I_3, R_K = 2e-4 I_2, T_s = 5 ms, nominal J = 0.03."""

    ts_s: float = 0.005
    arm_length_m: float = 0.2
    armature_gain_N: float = 120.0
    motor_bandwidth_radps: float = 15.0
    inertia_nominal_kgm2: float = 0.03
    q_k: float = 1e-3
    r_k: float = 2e-4

    def matrices(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """A_d, B_d, C_d of (3.15)."""
        ts, b = self.ts_s, self.motor_bandwidth_radps
        a = 2.0 * self.arm_length_m * self.armature_gain_N / self.inertia_nominal_kgm2 * ts
        A = np.array([[1.0, ts, 0.0], [0.0, 1.0, a], [0.0, 0.0, 1.0 - b * ts]])
        B = np.array([[0.0], [0.0], [b * ts]])
        C = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
        return A, B, C


class AttitudeKF:
    """One axis; ``step(u_prev, y_angle, y_rate)`` = predict with u[k-1], update with y[k]."""

    def __init__(self, params: AttitudeKFParams = AttitudeKFParams(), backend: str = "scalar",
                 p0: float = 1.0):
        if backend not in ("scalar", "filterpy"):
            raise ValueError(f"unknown Kalman backend {backend!r}")
        self.params = params
        self.backend = backend
        A, B, C = params.matrices()
        self._ts = params.ts_s
        self._a = float(A[1, 2])
        self._c = float(A[2, 2])
        self._bts = float(B[2, 0])
        self._q = params.q_k
        self._r = params.r_k
        self._p0 = p0
        if backend == "filterpy":
            from filterpy.kalman import KalmanFilter
            kf = KalmanFilter(dim_x=3, dim_z=2, dim_u=1)
            kf.F, kf.B, kf.H = A, B, C
            kf.Q = params.q_k * np.eye(3)
            kf.R = params.r_k * np.eye(2)
            self._kf = kf
        self.reset()

    def reset(self, angle: float = 0.0, rate: float = 0.0) -> None:
        """States initialised as in Remark 3.5.1 (zero unless told), P = p0 I."""
        p0 = self._p0
        if self.backend == "filterpy":
            self._kf.x = np.array([[angle], [rate], [0.0]])
            self._kf.P = p0 * np.eye(3)
        self.x = [angle, rate, 0.0]
        # symmetric P as its six distinct entries
        self._P = [p0, 0.0, 0.0, p0, 0.0, p0]  # p00 p01 p02 p11 p12 p22

    def step(self, u_prev: float, y_angle: float, y_rate: float) -> tuple[float, float, float]:
        """Predict (3.16)-(3.17) with the input applied since the last frame, then update
        (3.18)-(3.21) with this frame's measurement. Returns x[k|k]."""
        if self.backend == "filterpy":
            kf = self._kf
            kf.predict(u=np.array([[u_prev]]))
            kf.update(np.array([[y_angle], [y_rate]]))
            self.x = [float(kf.x[0, 0]), float(kf.x[1, 0]), float(kf.x[2, 0])]
            return self.x[0], self.x[1], self.x[2]
        ts, a, c, q, r = self._ts, self._a, self._c, self._q, self._r
        x0, x1, x2 = self.x
        p00, p01, p02, p11, p12, p22 = self._P
        # (3.16): x = A_d x + B_d u
        x0, x1, x2 = x0 + ts * x1, x1 + a * x2, c * x2 + self._bts * u_prev
        # (3.17): P = A_d P A_d^T + Q_K, with A_d = [[1,ts,0],[0,1,a],[0,0,c]]
        r00, r01, r02 = p00 + ts * p01, p01 + ts * p11, p02 + ts * p12
        r11, r12 = p11 + a * p12, p12 + a * p22
        p00 = r00 + ts * r01 + q
        p01 = r01 + a * r02
        p02 = c * r02
        p11 = r11 + a * r12 + q
        p12 = c * r12
        p22 = c * c * p22 + q
        # (3.18)-(3.19): innovation and gain M = P C^T (C P C^T + R_K)^-1, C = [I_2 0]
        s00, s01, s11 = p00 + r, p01, p11 + r
        det = s00 * s11 - s01 * s01
        i00, i01, i11 = s11 / det, -s01 / det, s00 / det
        k00, k01 = p00 * i00 + p01 * i01, p00 * i01 + p01 * i11
        k10, k11 = p01 * i00 + p11 * i01, p01 * i01 + p11 * i11
        k20, k21 = p02 * i00 + p12 * i01, p02 * i01 + p12 * i11
        e0, e1 = y_angle - x0, y_rate - x1
        # (3.20)
        x0 += k00 * e0 + k01 * e1
        x1 += k10 * e0 + k11 * e1
        x2 += k20 * e0 + k21 * e1
        # (3.21): P = (I - M C) P
        n00 = p00 - k00 * p00 - k01 * p01
        n01 = p01 - k00 * p01 - k01 * p11
        n02 = p02 - k00 * p02 - k01 * p12
        n11 = p11 - k10 * p01 - k11 * p11
        n12 = p12 - k10 * p02 - k11 * p12
        n22 = p22 - k20 * p02 - k21 * p12
        self._P = [n00, n01, n02, n11, n12, n22]
        self.x = [x0, x1, x2]
        return x0, x1, x2

    def set_angle(self, angle: float) -> None:
        """Overwrite the angle state (rate, thrust and covariance kept): a better fix from
        elsewhere, e.g. the last motion-capture attitude when the accelerometer is unusable."""
        self.x[0] = angle
        if self.backend == "filterpy":
            self._kf.x[0, 0] = angle

    @property
    def P(self) -> np.ndarray:
        if self.backend == "filterpy":
            return np.array(self._kf.P)
        p00, p01, p02, p11, p12, p22 = self._P
        return np.array([[p00, p01, p02], [p01, p11, p12], [p02, p12, p22]])

"""Complementary attitude filter of Section 3.5.3 for one axis.

varphi_hat = G_a(s) varphi_acc + G_g(s) varphi-dot with (Section 3.8.2)

    G_a(s) = (20 s + 1) / (100 s^2 + 20 s + 1)     (low-pass on the accelerometer angle)
    G_g(s) = 100 s / (100 s^2 + 20 s + 1)          (high-pass on the gyro rate)

They are complementary: G_a(s) + s G_g(s) = 1, so for a true angle varphi (rate
s varphi) the estimate passes varphi with unit gain at every frequency, taking the
accelerometer below ~0.1 rad/s and the integrated gyro above.
Discretised once with the bilinear (Tustin) transform at T_s (no scipy.signal: its import
alone costs about a second of process start-up).
"""

from __future__ import annotations

import numpy as np


def complementary_ss(ts: float = 0.005):
    """Discrete state space (Ad, Bd, Cd, Dd) of [G_a G_g] with inputs [angle_acc, rate]."""
    # observable canonical form of the shared denominator s^2 + 0.2 s + 0.01
    A = np.array([[-0.2, 1.0], [-0.01, 0.0]])
    B = np.array([[0.2, 1.0],      # s^1 coefficients of the numerators / 100
                  [0.01, 0.0]])    # s^0 coefficients
    C = np.array([[1.0, 0.0]])
    D = np.zeros((1, 2))
    return bilinear(A, B, C, D, ts)


def bilinear(A, B, C, D, ts: float):
    """Tustin discretisation, s = (2/T)(z-1)/(z+1), in the state-space form scipy.signal
    uses (so the two agree exactly; tested): with M = (I - A T/2)^-1,
    Ad = M (I + A T/2), Bd = M B T, Cd = C M, Dd = D + C M B T/2."""
    n = A.shape[0]
    M = np.linalg.inv(np.eye(n) - 0.5 * ts * A)
    return M @ (np.eye(n) + 0.5 * ts * A), M @ B * ts, C @ M, D + C @ M @ B * (0.5 * ts)


class ComplementaryFilter:
    """One axis; ``step(angle_acc, rate)`` -> angle estimate. Plain floats per step."""

    def __init__(self, ts: float = 0.005):
        Ad, Bd, Cd, Dd = complementary_ss(ts)
        self._A = Ad.tolist()
        self._B = Bd.tolist()
        self._C = Cd[0].tolist()
        self._D = Dd[0].tolist()
        self.reset()

    def reset(self, angle: float = 0.0) -> None:
        """Start at steady state for a constant ``angle`` (zero rate)."""
        # steady state of x = A x + B [angle, 0]: x = (I - A)^-1 B[:,0] angle
        A = np.array(self._A)
        xs = np.linalg.solve(np.eye(2) - A, np.array(self._B)[:, 0] * angle)
        self.x = xs.tolist()

    def step(self, angle_acc: float, rate: float) -> float:
        (a00, a01), (a10, a11) = self._A
        (b00, b01), (b10, b11) = self._B
        x0, x1 = self.x
        y = self._C[0] * x0 + self._C[1] * x1 + self._D[0] * angle_acc + self._D[1] * rate
        self.x = [a00 * x0 + a01 * x1 + b00 * angle_acc + b01 * rate,
                  a10 * x0 + a11 * x1 + b10 * angle_acc + b11 * rate]
        return y

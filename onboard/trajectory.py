"""Smooth point-to-point references for the navigator: minimum-jerk segments.

A segment from p0 to p1 follows p(t) = p0 + (p1 - p0) s(tau), tau = t/T, with the
quintic s = 10 tau^3 - 15 tau^4 + 6 tau^5 (zero velocity and acceleration at both
ends). Its peak speed is 1.875 d/T and peak acceleration 5.774 d/T^2, so the
duration is chosen as T = max(1.875 d / v_max, sqrt(5.774 d / a_max)).
The position loops get p_d, p_d-dot and p_d-ddot, i.e. exact feed-forward.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

Vec3 = tuple[float, float, float]


@dataclass
class Segment:
    p0: Vec3
    p1: Vec3
    t0: float
    duration: float

    @classmethod
    def plan(cls, p0: Vec3, p1: Vec3, t0: float, v_max: float, a_max: float) -> "Segment":
        d = math.dist(p0, p1)
        if d < 1e-9:
            return cls(p0, p1, t0, 0.0)
        T = max(1.875 * d / v_max, math.sqrt(5.774 * d / a_max), 0.2)
        return cls(tuple(p0), tuple(p1), t0, T)

    def done(self, t: float) -> bool:
        return t >= self.t0 + self.duration

    def sample(self, t: float) -> tuple[Vec3, Vec3, Vec3]:
        """(p_d, v_d, a_d) at time t (clamped to the segment's ends)."""
        if self.duration <= 0 or t >= self.t0 + self.duration:
            return self.p1, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
        T = self.duration
        tau = max(0.0, (t - self.t0) / T)
        s = tau ** 3 * (10 - 15 * tau + 6 * tau * tau)
        ds = 30 * tau * tau * (1 - tau) ** 2 / T
        dds = 60 * tau * (1 - tau) * (1 - 2 * tau) / (T * T)
        d = [b - a for a, b in zip(self.p0, self.p1)]
        return (tuple(a + di * s for a, di in zip(self.p0, d)),
                tuple(di * ds for di in d), tuple(di * dds for di in d))


@dataclass
class Ramp:
    """Constant-velocity motion from p0 to p1 (the landing descent)."""

    p0: Vec3
    p1: Vec3
    t0: float
    duration: float

    def done(self, t: float) -> bool:
        return t >= self.t0 + self.duration

    def sample(self, t: float) -> tuple[Vec3, Vec3, Vec3]:
        if self.duration <= 0 or t >= self.t0 + self.duration:
            return self.p1, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
        tau = max(0.0, (t - self.t0) / self.duration)
        p = tuple(a + (b - a) * tau for a, b in zip(self.p0, self.p1))
        v = tuple((b - a) / self.duration for a, b in zip(self.p0, self.p1))
        return p, v, (0.0, 0.0, 0.0)

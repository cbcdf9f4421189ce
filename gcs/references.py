"""Reference trajectories the ground station streams to a vehicle in Offboard mode.

Each has ``sample(t) -> (p, v, a)`` (ENU, t = time since tracking started) or, for
attitude references, ``attitude(t) -> (phi, theta, psi)``; all are analytic, so
velocity and acceleration feed-forwards are exact.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class Spiral:
    """(4.59): p_d(t) = [R cos(w t), R sin(w t), c t] + offset; R = 10 m, w = 0.04 rad/s,
    c = 0.025 m/s in the thesis. ``offset`` lifts it off the floor (see the scenarios)."""

    radius_m: float = 10.0
    omega_radps: float = 0.04
    climb_mps: float = 0.025
    offset: Vec3 = (0.0, 0.0, 0.0)

    def sample(self, t: float) -> tuple[Vec3, Vec3, Vec3]:
        R, w, c = self.radius_m, self.omega_radps, self.climb_mps
        cw, sw = math.cos(w * t), math.sin(w * t)
        ox, oy, oz = self.offset
        return ((ox + R * cw, oy + R * sw, oz + c * t),
                (-R * w * sw, R * w * cw, c),
                (-R * w * w * cw, -R * w * w * sw, 0.0))


@dataclass(frozen=True)
class ArchimedeanSpiral:
    """The surveillance spiral of Section 6.6, read as r = s t at angular rate w:
    p_d(t) = (s t cos(w t), s t sin(w t)) + offset (the printed formula is garbled; s = 3 m/s,
    w = 2 pi / 200 rad/s)."""

    speed_mps: float = 3.0
    omega_radps: float = 2.0 * math.pi / 200.0
    offset: Vec3 = (0.0, 0.0, 0.0)

    def sample(self, t: float) -> tuple[Vec3, Vec3, Vec3]:
        s, w = self.speed_mps, self.omega_radps
        cw, sw = math.cos(w * t), math.sin(w * t)
        ox, oy, oz = self.offset
        return ((ox + s * t * cw, oy + s * t * sw, oz),  # noqa: E501
                (s * cw - s * t * w * sw, s * sw + s * t * w * cw, 0.0),
                (-2 * s * w * sw - s * t * w * w * cw, 2 * s * w * cw - s * t * w * w * sw, 0.0))


@dataclass(frozen=True)
class AttitudeSine:
    """Chapter-3 attitude references: phi_d = A_phi sin(w t), theta_d = A_theta sin(w t + lag),
    psi_d = 0, tracked while the altitude is held."""

    roll_amp_rad: float = 0.05
    pitch_amp_rad: float = 0.05
    omega_radps: float = 2.0 * math.pi / 10.0
    pitch_lag_rad: float = math.pi / 2

    def attitude(self, t: float) -> Vec3:
        w = self.omega_radps
        return (self.roll_amp_rad * math.sin(w * t),
                self.pitch_amp_rad * math.sin(w * t + self.pitch_lag_rad), 0.0)


def reference_from(spec: dict):
    """Build a reference from its scenario table, e.g. {kind = "spiral", offset = [0, 0, 1]}."""
    kinds = {"spiral": Spiral, "archimedean_spiral": ArchimedeanSpiral, "attitude_sine": AttitudeSine}
    kind = spec.get("kind")
    if kind not in kinds:
        raise ValueError(f"reference.kind must be one of {', '.join(kinds)}, got {kind!r}")
    kw = {k: (tuple(v) if isinstance(v, list) else v) for k, v in spec.items() if k != "kind"}
    try:
        return kinds[kind](**kw)
    except TypeError as exc:
        raise ValueError(f"reference ({kind}): {exc}") from None

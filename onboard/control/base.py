"""What every onboard controller consumes and produces.

A controller is pure numerical code (no I/O, no clock): ``update(estimate, reference)``
returns a ``ControlCommand`` with the four effective inputs u = [u_phi, u_theta,
u_psi, u_z] of (2.5), which the mixer G turns into motor PWM. Time comes only from
``Estimate.t`` (sensor time), so the same controller runs in lockstep, in real time,
and offline on a logged sensor stream (``gcs log rerun``).

All quantities are in the thesis frame (ENU world, FLU body, Z-Y-X Euler angles;
see protocol/frames.py) and SI units; u is in the thesis's PWM units.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

Vec3 = tuple[float, float, float]


@dataclass
class Estimate:
    """The onboard state estimate at sensor time ``t``."""

    t: float                                 # s, sensor time of the frame
    p: Vec3 = (0.0, 0.0, 0.0)                # position, m
    v: Vec3 = (0.0, 0.0, 0.0)                # velocity, m/s
    euler: Vec3 = (0.0, 0.0, 0.0)            # phi, theta, psi, rad
    rates: Vec3 = (0.0, 0.0, 0.0)            # phi-dot, theta-dot, psi-dot, rad/s (Euler rates)
    thrust_att: Vec3 = (0.0, 0.0, 0.0)       # estimated T_phi, T_theta, T_psi over K (PWM units)
    thrust_z: float = 0.0                    # estimated T_z over K (PWM units)
    u_prev: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)  # u applied last frame
    on_ground: bool = True                   # land detector


@dataclass
class Reference:
    """Desired motion from the navigator or the formation supervisor."""

    p: Vec3 = (0.0, 0.0, 0.0)                # p_d, m
    v: Vec3 = (0.0, 0.0, 0.0)                # p_d-dot, m/s (feed-forward; zero if unknown)
    a: Vec3 = (0.0, 0.0, 0.0)                # p_d-ddot, m/s^2 (feed-forward)
    psi: float = 0.0                         # psi_d, rad
    euler: Vec3 | None = None                # attitude-only reference (Chapter 3 tests)


@dataclass
class ControlCommand:
    """Controller output plus the internals worth logging."""

    u: tuple[float, float, float, float]     # u_phi, u_theta, u_psi, u_z
    euler_d: Vec3 = (0.0, 0.0, 0.0)          # desired attitude from the position loop
    terms: dict[str, float] = field(default_factory=dict)  # feedback/feed-forward, theta-hat, ...


class Controller(Protocol):
    """A full position + attitude controller for one Qball-X4."""

    name: str

    def update(self, est: Estimate, ref: Reference) -> ControlCommand: ...

    def reset(self) -> None:
        """Forget integrators and estimates (called on arming)."""
        ...

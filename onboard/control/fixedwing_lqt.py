"""Chapter 6: LQT speed and heading control of a Piccolo-controlled fixed-wing UAV, and the
2D formation rules.

Low level (6.10)-(6.20): both sub-models (6.1) (per lateral axis l in {x, y}: x_l = [p_l, v_l],
input v_cl) and (6.2) (x_psi = [psi, w], input w_c) are A = [[0,1],[0,-alpha]], B = [0, alpha],
C = [1, 0] with alpha = 1/alpha_v = 1/alpha_psi = 100 (6.5). The ARE (6.10) gives (6.13):

    P2 = sqrt(QR)/alpha,   P3 = (R/alpha)(sqrt(1 + 2 P2/R) - 1),   P1 = alpha P2 + alpha^2 P2 P3/R.

With Q = 200, R = 1, alpha = 100: P = [[16.02, 0.1414], [0.1414, 0.001326]]. The printed
(6.15)-(6.18) take P2 = sqrt(QR/alpha) = 1.4142 (ten times too large) and then follow (6.13)
consistently (P3 = 0.0096, P1 = 276.71); that matrix does not satisfy (6.10) (tests). We use
the ARE's solution. Since A e1 = 0 and C = e1', g-bar = P e1 z (lqt.py): g-bar = [P1, P2] z,
which (6.14) and (6.18) also state; the control (6.12) is u = -K (x - [z, 0]') with
K = R^-1 B'P = (alpha/R)[P2, P3] = [14.14, 0.1326].

Speed command (Problem 6.2 item 2): each axis's LQT gives a velocity command v_cl; the speed
command is its norm v_c = ||(v_cx, v_cy)|| and the direction is left to the heading loop.
Heading reference (6.9): psi_d = atan2(p_yd - p_y, p_xd - p_x) (quadrant-correct; the printed
tan^-1 of a ratio is not), and the heading error psi - psi_d is wrapped to [-pi, pi) before the
LQT acts on it, so the UAV turns the short way and never sees a 2 pi jump.
Commands are limited to Table 6.1: v_c in [5, v_max] (7 / 7.5 / 8 m/s for leader / first /
ordinary), w_c in [-1.2, 1.2] rad/s. p_zc is the reference altitude (Assumption 6.2.2).

This is not a quadrotor ``Controller``: its own small API is FixedWingEstimate ->
FixedWingLQT.update(est, ref) -> FixedWingCommand(v_c, w_c, p_zc).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

VMAX_BY_ROLE = {"leader": 7.0, "first": 7.5, "ordinary": 8.0}   # Table 6.1

# (6.15)-(6.18) as printed
PRINTED_P = ((276.71, 1.4142), (1.4142, 0.0096))


def lqt_riccati_2(alpha: float, Q: float, R: float) -> tuple[float, float, float]:
    """(P1, P2, P3) solving (6.13) / the ARE (6.10) for A=[[0,1],[0,-alpha]], B=[0,alpha]."""
    P2 = math.sqrt(Q * R) / alpha                               # (6.13a)
    P3 = (R / alpha) * (math.sqrt(1.0 + 2.0 * P2 / R) - 1.0)     # (6.13c), positive root
    P1 = alpha * P2 + alpha * alpha * P2 * P3 / R               # (6.13b)
    return P1, P2, P3


def lqt_gains_2(alpha: float, Q: float, R: float) -> tuple[float, float]:
    """K = R^-1 B'P = (alpha/R)(P2, P3); the feed-forward gain R^-1 B' g-bar/z equals K[0]."""
    _, P2, P3 = lqt_riccati_2(alpha, Q, R)
    return alpha * P2 / R, alpha * P3 / R


def model_matrices(alpha: float):
    """(A, B, C) of (6.10) as nested lists (numpy-free; tests convert)."""
    return [[0.0, 1.0], [0.0, -alpha]], [[0.0], [alpha]], [[1.0, 0.0]]


def wrap_pi(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def reference_heading(p_d: Sequence[float], p: Sequence[float]) -> float:
    """(6.9) with atan2: the heading that points from p to p_d."""
    return math.atan2(p_d[1] - p[1], p_d[0] - p[0])


def heading_error(psi: float, psi_d: float) -> float:
    """psi - psi_d wrapped to [-pi, pi) (the e of the heading LQT, sign of x - z)."""
    return wrap_pi(psi - psi_d)


def follower_target(neighbours: Sequence[tuple[Sequence[float], Sequence[float]]]) -> tuple:
    """Formation rules (6.7)-(6.8): mean over neighbours j of p_j + R*_(j,i).

    First follower: one neighbour (the leader), p_d2 = p_1 + R*_(1,2)          (6.7)
    Ordinary follower: the two previous UAVs, p_di = 1/2 sum_j (p_j + R*_(j,i)) (6.8)
    """
    if not neighbours:
        raise ValueError("a follower needs at least one neighbour")
    n = len(neighbours)
    dim = len(neighbours[0][0])
    return tuple(sum(p[k] + r[k] for p, r in neighbours) / n for k in range(dim))


def first_follower_target(p1, R12) -> tuple:
    return follower_target([(p1, R12)])


def ordinary_follower_target(p_a, R_ai, p_b, R_bi) -> tuple:
    return follower_target([(p_a, R_ai), (p_b, R_bi)])


@dataclass
class FixedWingEstimate:
    t: float                                       # s
    p: tuple[float, float, float] = (0.0, 0.0, 0.0)  # m, thesis frame (x, y horizontal, z up)
    v: float = 0.0                                 # ground speed, m/s
    psi: float = 0.0                               # heading from the x axis, rad
    w: float = 0.0                                 # turn rate, rad/s


@dataclass
class FixedWingReference:
    p: tuple[float, float] = (0.0, 0.0)            # desired horizontal position p_ld, m
    z: float = 0.0                                 # desired altitude, m (-> p_zc)
    psi: float | None = None                       # desired heading; None -> (6.9)


@dataclass
class FixedWingCommand:
    v_c: float                                     # speed command, m/s (limited)
    w_c: float                                     # turn-rate command, rad/s (limited)
    p_zc: float                                    # altitude command, m
    terms: dict[str, float] = field(default_factory=dict)


@dataclass
class FixedWingLQTGains:
    alpha: float = 100.0                           # 1/alpha_v = 1/alpha_psi of 6.5, 1/s
    Q: float = 200.0
    R: float = 1.0
    v_min_mps: float = 5.0
    v_max_mps: float = 7.0                         # leader; VMAX_BY_ROLE for followers
    w_max_radps: float = 1.2

    @classmethod
    def for_role(cls, role: str, **kw) -> "FixedWingLQTGains":
        return cls(v_max_mps=VMAX_BY_ROLE[role], **kw)


class FixedWingLQT:
    """Position LQT per axis (6.19) -> speed command, heading LQT (6.20) with (6.9)."""

    def __init__(self, gains: FixedWingLQTGains | None = None):
        self.g = gains or FixedWingLQTGains()
        self.k1, self.k2 = lqt_gains_2(self.g.alpha, self.g.Q, self.g.R)

    def reset(self) -> None:
        pass   # the law is static

    def update(self, est: FixedWingEstimate, ref: FixedWingReference) -> FixedWingCommand:
        g, k1, k2 = self.g, self.k1, self.k2
        c, s = math.cos(est.psi), math.sin(est.psi)
        vx, vy = est.v * c, est.v * s
        # (6.19): v_cl = -K x_l + K1 z_l = -K1 (p_l - p_ld) - K2 v_l
        vcx = -k1 * (est.p[0] - ref.p[0]) - k2 * vx
        vcy = -k1 * (est.p[1] - ref.p[1]) - k2 * vy
        v_raw = math.hypot(vcx, vcy)
        v_c = min(g.v_max_mps, max(g.v_min_mps, v_raw))
        psi_d = ref.psi if ref.psi is not None else reference_heading(ref.p, est.p)
        e_psi = heading_error(est.psi, psi_d)
        w_raw = -k1 * e_psi - k2 * est.w                          # (6.20)
        w_c = min(g.w_max_radps, max(-g.w_max_radps, w_raw))
        terms = {"vcx": vcx, "vcy": vcy, "v_raw": v_raw, "psi_d": psi_d, "e_psi": e_psi,
                 "w_raw": w_raw, "sat_v": float(v_raw != v_c), "sat_w": float(w_raw != w_c)}
        return FixedWingCommand(v_c=v_c, w_c=w_c, p_zc=ref.z, terms=terms)

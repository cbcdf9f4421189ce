"""Flight metrics computed by the ground station: tracking error against the planned path."""

from __future__ import annotations

import math
from typing import Sequence

Vec3 = tuple[float, float, float]


def distance_to_segment(p: Vec3, a: Vec3, b: Vec3) -> float:
    ab = [bi - ai for ai, bi in zip(a, b)]
    L2 = sum(x * x for x in ab)
    if L2 == 0.0:
        return math.dist(p, a)
    s = max(0.0, min(1.0, sum((pi - ai) * x for pi, ai, x in zip(p, a, ab)) / L2))
    return math.dist(p, [ai + s * x for ai, x in zip(a, ab)])


def distance_to_path(p: Vec3, path: Sequence[Vec3]) -> float:
    """Cross-track error: distance from p to the polyline through ``path``."""
    if len(path) == 1:
        return math.dist(p, path[0])
    return min(distance_to_segment(p, a, b) for a, b in zip(path, path[1:]))


def rms(xs: Sequence[float]) -> float:
    return math.sqrt(sum(x * x for x in xs) / len(xs)) if xs else 0.0

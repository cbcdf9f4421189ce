"""The formation supervisor H_i (Sections 5.5.1 and 6.3): desired positions for every vehicle.

Pure logic: ``update(states) -> {sysid: Target}`` from the vehicles' current positions
(and velocities). The ground station runs it on the swarm bus's states and sends each
vehicle its target as SET_POSITION_TARGET_LOCAL_NED (gcs/swarmfly.py).

* Leader, Algorithm 1: p_d1 = p_r^k; k advances when ||p_1 - p_r^k|| <= delta (k < M).
* First follower (5.12)/(6.7): p_d2 = p_1 + R*_(1,2).
* Second follower (5.13): p_d3 = (p_1 + R*_(1,3) + p_2 + R*_(2,3)) / 2.
* Ordinary followers (5.14)/(6.8): p_di = mean_j (p_j + R*_(j,i)) over the 3 (2D: 2) sensed.

Beyond the thesis, optionally (``velocity_feedforward``, on by default): the followers'
targets carry the mean velocity of the vehicles they sense, so a follower's position
loop need not wait for a position error to build up before it moves with the formation.
A follower whose neighbour's state is missing keeps its last target (reported in
``stale``), never a target computed from stale or absent data. A vehicle declared lost
is taken out of the graph for good (``reform``, gcs/formation.py): the survivors fly a
re-formed minimally persistent formation, a new leader continuing Algorithm 1.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Optional, Sequence

import numpy as np

from gcs.formation import Formation, reform

Vec3 = tuple[float, float, float]


@dataclass
class Target:
    p: Vec3
    v: Vec3 = (0.0, 0.0, 0.0)


@dataclass
class FormationSupervisor:
    formation: Formation
    waypoints: Sequence[Vec3] = ()          # the leader's p_r^1..p_r^M (Assumption 5.4.1)
    k: int = 0                              # Algorithm 1's index (0-based)
    targets: dict[int, Target] = field(default_factory=dict)
    stale: set = field(default_factory=set)

    def __post_init__(self) -> None:
        self.order = [m.id for m in self.formation.members]
        self.leader = self.formation.leader

    @property
    def delta(self) -> float:
        return self.formation.acceptance_m

    def leader_target(self, p1: Optional[np.ndarray]) -> Optional[Target]:
        """Algorithm 1."""
        if not self.waypoints:
            return None
        M = len(self.waypoints)
        if p1 is not None and self.k < M - 1 and np.linalg.norm(p1 - np.asarray(self.waypoints[self.k])) <= self.delta:
            self.k += 1
        return Target(tuple(float(x) for x in self.waypoints[self.k]))

    def reform(self, lost: set[int]) -> None:
        """Take ``lost`` out of the formation (FormationError when too few remain)."""
        self.formation = reform(self.formation, set(lost))
        self.__post_init__()
        self.targets = {i: t for i, t in self.targets.items() if i in self.order}

    def update(self, states: dict[int, tuple[Sequence[float], Sequence[float]]]) -> dict[int, Target]:
        """``states``: sysid -> (position, velocity), ENU. Returns the targets of this step."""
        f = self.formation
        self.stale = set()
        pos = {i: np.asarray(s[0], float) for i, s in states.items() if s is not None}
        vel = {i: np.asarray(s[1], float) for i, s in states.items() if s is not None}
        lt = self.leader_target(pos.get(self.leader))
        if lt is not None:
            self.targets[self.leader] = lt
        for sysid in self.order[1:]:
            edges = f.edges_of(sysid)
            if any(e.neighbour not in pos for e in edges):
                self.stale.add(sysid)
                continue
            p = np.mean([pos[e.neighbour] + np.asarray(e.offset) for e in edges], axis=0)
            v = np.mean([vel[e.neighbour] for e in edges], axis=0) if f.velocity_feedforward else np.zeros(3)
            self.targets[sysid] = Target(tuple(float(x) for x in p), tuple(float(x) for x in v))
        return dict(self.targets)


def spiral_waypoints(ts: float, duration_s: float, radius=10.0, omega=0.04, climb=0.025,
                     offset: Vec3 = (0.0, 0.0, 0.0)) -> list[Vec3]:
    """The leader's waypoints of 5.8.4: p_r^k = (10 cos(0.04 t), 10 sin(0.04 t), 0.025 t), t = T_s k."""
    n = int(round(duration_s / ts)) + 1
    return [(offset[0] + radius * math.cos(omega * k * ts), offset[1] + radius * math.sin(omega * k * ts),
             offset[2] + climb * k * ts) for k in range(n)]

"""Leader-follower formations (Sections 5.3 and 6.2): files, validation, defaults.

A formation file (TOML)::

    [formation]
    name = "ch5"
    dimension = 3                 # 3 (quadrotors, 5.3) or 2 (fixed wing, 6.2)

    [[vehicle]]                   # in hierarchy order: leader, first, second, ordinary...
    id = 1                        # MAVLink system id
    role = "leader"               # leader | first | second (3D only) | ordinary
    spawn = [9.0, 1.0, 0.0]       # optional initial position, m (ENU)

    [[edge]]                      # a directed sensing edge: vehicle `from` senses `to`
    from = 2
    to = 1
    offset = [-2.5, -4.330127, 0.0]   # R*_(to,from): where `from` should be relative to `to`

Conventions. (5.12)-(5.14) write p_d2 = p_1 + R*_(1,2), so R*_(j,i) is the desired
position of V_i relative to V_j, p_i - p_j (Assumption 5.4.2's "R_(j,i) = p_j - p_i" has the
sign the other way round; the numbers of 5.8.4 follow (5.12)).

Validation (``validate``), every failure naming the vehicle or edge at fault:

* ids unique; roles: one leader, one first follower, in 3D one second follower, the rest
  ordinary; every edge's endpoints exist;
* the thesis's structure: the first follower senses the leader; the second senses the
  leader and the first; each ordinary follower senses 3 (3D) or 2 (2D) distinct vehicles
  listed before it -- so |E| = 3|V| - 6 in 3D, 2|V| - 3 in 2D: minimally persistent
  (5.3);
* the offsets are consistent: there are positions realising every edge's R*, i.e. around
  every cycle (every triangle) the offsets sum to zero; and no two vehicles are asked to
  be closer than ``min_separation_m``;
* reported, not refused: whether the desired framework is infinitesimally rigid (the
  rank of its rigidity matrix); the planar formation of 5.8.4 flown in 3D is not (it can
  flex out of its plane), which the thesis does not discuss.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

ROLES_3D = ("leader", "first", "second", "ordinary")
ROLES_2D = ("leader", "first", "ordinary")


class FormationError(ValueError):
    """A formation file that cannot be flown; the message names the vehicle or edge."""


@dataclass
class Edge:
    follower: int        # `from`: the vehicle that senses
    neighbour: int       # `to`: the vehicle sensed
    offset: tuple[float, float, float]   # R*_(neighbour, follower) = p_follower - p_neighbour

    @property
    def distance(self) -> float:
        return math.sqrt(sum(x * x for x in self.offset))


@dataclass
class Member:
    id: int
    role: str
    spawn: Optional[tuple[float, float, float]] = None


@dataclass
class Formation:
    name: str
    dimension: int
    members: list[Member]
    edges: list[Edge]
    velocity_feedforward: bool = True
    acceptance_m: float = 0.3      # Algorithm 1's delta
    rigid: Optional[bool] = None   # set by validate()
    notes: list[str] = field(default_factory=list)

    @property
    def ids(self) -> list[int]:
        return [m.id for m in self.members]

    def member(self, sysid: int) -> Member:
        for m in self.members:
            if m.id == sysid:
                return m
        raise KeyError(sysid)

    @property
    def leader(self) -> int:
        return next(m.id for m in self.members if m.role == "leader")

    def edges_of(self, sysid: int) -> list[Edge]:
        return [e for e in self.edges if e.follower == sysid]

    def desired_positions(self) -> dict[int, np.ndarray]:
        """Positions realising every R* with the leader at the origin (validated formations)."""
        pos = {self.leader: np.zeros(3)}
        for m in self.members:
            if m.id in pos:
                continue
            e = self.edges_of(m.id)[0]
            pos[m.id] = pos[e.neighbour] + np.array(e.offset)
        return pos

    def spawns(self, leader_spawn=(0.0, 0.0, 0.0)) -> dict[int, tuple[float, float, float]]:
        """Initial positions: the file's, or the desired shape about the leader's spawn."""
        lead = self.member(self.leader).spawn or leader_spawn
        rel = self.desired_positions()
        out = {}
        for m in self.members:
            if m.spawn is not None:
                out[m.id] = m.spawn
            else:
                p = np.array(lead) + rel[m.id]
                out[m.id] = (float(p[0]), float(p[1]), float(lead[2]))
        return out


def _vec(v, where: str) -> tuple[float, float, float]:
    if not isinstance(v, list) or len(v) not in (2, 3):
        raise FormationError(f"{where}: expected [x, y] or [x, y, z]")
    out = []
    for x in v:
        if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
            raise FormationError(f"{where}: {x!r} is not a finite number")
        out.append(float(x))
    return (out[0], out[1], out[2] if len(out) == 3 else 0.0)


def from_dict(doc: dict, source: str = "<formation>", min_separation_m: float = 0.5) -> Formation:
    head = doc.get("formation", {})
    dim = head.get("dimension", 3)
    if dim not in (2, 3):
        raise FormationError(f"{source}: formation.dimension must be 2 or 3, got {dim!r}")
    members = []
    for k, v in enumerate(doc.get("vehicle", [])):
        where = f"{source}: vehicle[{k}]"
        if not isinstance(v.get("id"), int) or isinstance(v.get("id"), bool) or not 1 <= v["id"] <= 250:
            raise FormationError(f"{where}: id must be a system id in 1..250")
        members.append(Member(v["id"], v.get("role", ""),
                              _vec(v["spawn"], f"{where}.spawn") if "spawn" in v else None))
    edges = []
    for k, e in enumerate(doc.get("edge", [])):
        where = f"{source}: edge[{k}]"
        for key in ("from", "to", "offset"):
            if key not in e:
                raise FormationError(f"{where}: missing {key!r}")
        edges.append(Edge(int(e["from"]), int(e["to"]), _vec(e["offset"], f"{where}.offset")))
    f = Formation(head.get("name", "formation"), dim, members, edges,
                  bool(head.get("velocity_feedforward", True)), float(head.get("acceptance_m", 0.3)))
    validate(f, source, min_separation_m)
    return f


def load(path: str, min_separation_m: float = 0.5) -> Formation:
    try:
        with open(path, "rb") as fh:
            doc = tomllib.load(fh)
    except OSError as exc:
        raise FormationError(f"{path}: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise FormationError(f"{path}: not valid TOML: {exc}") from None
    return from_dict(doc, path, min_separation_m)


def validate(f: Formation, source: str = "<formation>", min_separation_m: float = 0.5) -> None:
    roles = ROLES_3D if f.dimension == 3 else ROLES_2D
    need = 3 if f.dimension == 3 else 2
    if len(f.members) < (4 if f.dimension == 3 else 3):
        raise FormationError(f"{source}: a {f.dimension}D leader-follower formation needs at least "
                             f"{4 if f.dimension == 3 else 3} vehicles, got {len(f.members)}")
    ids = [m.id for m in f.members]
    dup = {i for i in ids if ids.count(i) > 1}
    if dup:
        raise FormationError(f"{source}: vehicle id {min(dup)} listed twice")
    order = {m.id: k for k, m in enumerate(f.members)}
    for m in f.members:
        if m.role not in roles:
            raise FormationError(f"{source}: vehicle {m.id}: role {m.role!r} is not one of {', '.join(roles)}")
    expect = ["leader", "first"] + (["second"] if f.dimension == 3 else [])
    for k, role in enumerate(expect):
        if f.members[k].role != role:
            raise FormationError(f"{source}: vehicle {f.members[k].id}: position {k + 1} in the hierarchy "
                                 f"must be the {role}, is {f.members[k].role!r}")
    for m in f.members[len(expect):]:
        if m.role != "ordinary":
            raise FormationError(f"{source}: vehicle {m.id}: only one {m.role} follower allowed")
    for e in f.edges:
        for end, what in ((e.follower, "from"), (e.neighbour, "to")):
            if end not in order:
                raise FormationError(f"{source}: edge {e.follower}->{e.neighbour}: vehicle {end} ({what}) does not exist")
        if e.follower == e.neighbour:
            raise FormationError(f"{source}: edge {e.follower}->{e.neighbour}: a vehicle cannot sense itself")
        if order[e.neighbour] >= order[e.follower]:
            raise FormationError(f"{source}: edge {e.follower}->{e.neighbour}: vehicle {e.follower} may only sense "
                                 f"vehicles before it in the hierarchy")
        if e.distance < min_separation_m:
            raise FormationError(f"{source}: edge {e.follower}->{e.neighbour}: desired distance {e.distance:.3f} m "
                                 f"is below the minimum separation {min_separation_m} m")
        if f.dimension == 2 and abs(e.offset[2]) > 1e-9:
            raise FormationError(f"{source}: edge {e.follower}->{e.neighbour}: a 2D formation has no z offsets")
    # the thesis's sensing structure (5.12)-(5.14) / (6.7)-(6.8)
    lead = f.members[0].id
    for k, m in enumerate(f.members):
        out = f.edges_of(m.id)
        nbrs = [e.neighbour for e in out]
        if len(set(nbrs)) != len(nbrs):
            raise FormationError(f"{source}: vehicle {m.id}: senses the same neighbour twice")
        want = {"leader": 0, "first": 1, "second": 2, "ordinary": need}[m.role]
        if len(out) != want:
            raise FormationError(f"{source}: vehicle {m.id} ({m.role}) must sense {want} vehicle(s), senses {len(out)}")
        if m.role == "first" and nbrs != [lead]:
            raise FormationError(f"{source}: vehicle {m.id} (first follower) must sense the leader {lead}")
        if m.role == "second" and set(nbrs) != {lead, f.members[1].id}:
            raise FormationError(f"{source}: vehicle {m.id} (second follower) must sense the leader and the first follower")
    n, ne = len(f.members), len(f.edges)
    persistent = 3 * n - 6 if f.dimension == 3 else 2 * n - 3
    if ne != persistent:
        raise FormationError(f"{source}: {ne} edges for {n} vehicles; minimally persistent needs "
                             f"{persistent} ({'3|V|-6' if f.dimension == 3 else '2|V|-3'})")
    # consistency: every edge agrees with positions propagated from the leader
    pos = {lead: np.zeros(3)}
    for m in f.members[1:]:
        first = f.edges_of(m.id)[0]
        pos[m.id] = pos[first.neighbour] + np.array(first.offset)
    scale = max(1.0, max(e.distance for e in f.edges))
    for e in f.edges:
        gap = np.linalg.norm(pos[e.follower] - pos[e.neighbour] - np.array(e.offset))
        if gap > 1e-6 * scale:
            raise FormationError(f"{source}: edge {e.follower}->{e.neighbour}: offset inconsistent with the rest "
                                 f"of the formation by {gap:.3g} m (offsets around a cycle must sum to zero)")
    ids_sorted = list(pos)
    for a in range(len(ids_sorted)):
        for b in range(a + 1, len(ids_sorted)):
            d = np.linalg.norm(pos[ids_sorted[a]] - pos[ids_sorted[b]])
            if d < min_separation_m:
                raise FormationError(f"{source}: vehicles {ids_sorted[a]} and {ids_sorted[b]} would be {d:.3f} m "
                                     f"apart, below the minimum separation {min_separation_m} m")
    f.rigid = bool(infinitesimally_rigid(f, pos))
    if not f.rigid:
        f.notes.append(f"the desired framework is not infinitesimally rigid in {f.dimension}D "
                       "(e.g. a planar shape flown in 3D can flex out of its plane)")


def infinitesimally_rigid(f: Formation, pos: dict[int, np.ndarray]) -> bool:
    """Rank of the rigidity matrix = d|V| - d(d+1)/2 (3|V|-6 in 3D, 2|V|-3 in 2D)."""
    d = f.dimension
    idx = {m.id: k for k, m in enumerate(f.members)}
    R = np.zeros((len(f.edges), d * len(f.members)))
    for r, e in enumerate(f.edges):
        diff = (pos[e.follower] - pos[e.neighbour])[:d]
        R[r, d * idx[e.follower]:d * idx[e.follower] + d] = diff
        R[r, d * idx[e.neighbour]:d * idx[e.neighbour] + d] = -diff
    return np.linalg.matrix_rank(R, tol=1e-9) == d * len(f.members) - d * (d + 1) // 2


def default(n: int, dimension: int = 3, spacing_m: float = 5.0, first_id: int = 1) -> Formation:
    """The strip of equilateral triangles of 5.8.4 for n vehicles: V_k at
    (-(k-1) s/2, -(s sqrt(3)/2 if k is even), 0) relative to the leader; the first follower
    senses the leader, the second the leader and the first, V_k (k >= 4) the previous three
    (two in 2D): distances s and s sqrt(3), as d* = 5 and 5 sqrt(3) in 5.8.4."""
    s = spacing_m
    rel = [(-(k * s / 2.0), -(s * math.sqrt(3) / 2.0) if k % 2 else 0.0, 0.0) for k in range(n)]
    roles = ROLES_3D if dimension == 3 else ROLES_2D
    members = [Member(first_id + k, roles[min(k, len(roles) - 1)]) for k in range(n)]
    need = 3 if dimension == 3 else 2
    edges = []
    for k in range(1, n):
        for j in range(max(0, k - need), k):
            edges.append(Edge(first_id + k, first_id + j, tuple(a - b for a, b in zip(rel[k], rel[j]))))
    f = Formation(f"default-{n}", dimension, members, edges)
    validate(f, f.name)
    return f


def reform(f: Formation, lost: set[int]) -> Formation:
    """The formation without the ``lost`` vehicles (beyond the thesis: fault tolerance).

    The survivors keep their hierarchy order and their places in the desired shape; the
    first survivor is the leader (so if the leader is lost the first follower takes over),
    the next the first follower, then (3D) the second; every later vehicle senses the 3
    (2D: 2) vehicles before it that are nearest in the desired shape. The sensing graph is
    rebuilt with the thesis's structure, so it stays minimally persistent (3|V|-6, 2|V|-3)
    and every R* is the survivors' desired relative position. Raises FormationError when
    too few vehicles remain for a leader-follower formation in its dimension.
    """
    survivors = [m for m in f.members if m.id not in lost]
    if len(survivors) == len(f.members):
        return f
    minimum = 4 if f.dimension == 3 else 3
    if len(survivors) < minimum:
        raise FormationError(f"{f.name}: {len(survivors)} vehicle(s) left after losing {sorted(lost)}; "
                             f"a {f.dimension}D formation needs at least {minimum}")
    shape = f.desired_positions()
    roles = ROLES_3D if f.dimension == 3 else ROLES_2D
    need = 3 if f.dimension == 3 else 2
    members = [Member(m.id, roles[min(k, len(roles) - 1)], m.spawn) for k, m in enumerate(survivors)]
    edges = []
    for k, m in enumerate(members[1:], start=1):
        before = [b.id for b in members[:k]]
        if m.role == "first":
            sensed = before[:1]
        elif m.role == "second":
            sensed = before[:2]
        else:
            sensed = sorted(before, key=lambda j: (float(np.linalg.norm(shape[m.id] - shape[j])), before.index(j)))[:need]
        for j in sorted(sensed, key=before.index):
            edges.append(Edge(m.id, j, tuple(float(x) for x in shape[m.id] - shape[j])))
    g = Formation(f.name, f.dimension, members, edges, f.velocity_feedforward, f.acceptance_m)
    validate(g, f"{f.name} without {sorted(lost)}", min_separation_m=0.0)
    return g


def edge_errors(f: Formation, positions: dict[int, np.ndarray]) -> dict[tuple[int, int], float]:
    """|d_ij - d*_ij| per edge for measured positions."""
    out = {}
    for e in f.edges:
        d = float(np.linalg.norm(np.asarray(positions[e.follower]) - np.asarray(positions[e.neighbour])))
        out[(e.follower, e.neighbour)] = d - e.distance
    return out

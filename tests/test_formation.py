"""Formation files and the follower rules (5.12)-(5.14), (6.7)-(6.8), Algorithm 1."""

import math
import re

import numpy as np
import pytest

from gcs import formation as F
from gcs.supervisor import FormationSupervisor, spiral_waypoints

CH5 = "formations/ch5_five.toml"


def test_the_thesis_formation_validates_and_realises_its_distances():
    f = F.load(CH5)
    assert f.ids == [1, 2, 3, 4, 5] and len(f.edges) == 3 * 5 - 6
    d = sorted(round(e.distance, 6) for e in f.edges)
    assert d == sorted([5.0] * 7 + [round(5 * math.sqrt(3), 6)] * 2)
    # planar shape flown in 3D: reported as not infinitesimally rigid, not refused
    assert f.rigid is False and f.notes


def doc(**changes):
    import tomllib
    with open(CH5, "rb") as fh:
        d = tomllib.load(fh)
    for k, v in changes.items():
        d[k] = v(d[k]) if callable(v) else v
    return d


@pytest.mark.parametrize("mutate, message", [
    (dict(edge=lambda es: es[:-1]), "vehicle 5 (ordinary) must sense 3"),
    (dict(edge=lambda es: es + [{"from": 5, "to": 1, "offset": [-10.0, 0.0, 0.0]}]), "must sense 3"),
    (dict(edge=lambda es: [dict(e, offset=[-5.0, 0.1, 0.0]) if (e["from"], e["to"]) == (3, 1) else e
                           for e in es]), "edge 3->2: offset inconsistent"),
    (dict(edge=lambda es: [dict(e, to=9) if (e["from"], e["to"]) == (4, 3) else e for e in es]),
     "vehicle 9 (to) does not exist"),
    (dict(edge=lambda es: [dict(e, to=5) if (e["from"], e["to"]) == (4, 3) else e for e in es]),
     "edge 4->5: vehicle 4 may only sense vehicles before it"),
    (dict(vehicle=lambda vs: [dict(v, role="leader") if v["id"] == 2 else v for v in vs]),
     "vehicle 2: position 2 in the hierarchy must be the first"),
    (dict(vehicle=lambda vs: [dict(v, id=4) if v["id"] == 5 else v for v in vs]), "vehicle id 4 listed twice"),
    (dict(vehicle=lambda vs: [dict(v, spawn=[1.0, math.nan]) if v["id"] == 2 else v for v in vs]),
     "vehicle[1].spawn: nan is not a finite number"),
])
def test_bad_formations_are_refused_naming_the_culprit(mutate, message):
    with pytest.raises(F.FormationError, match=re.escape(message)):
        F.from_dict(doc(**mutate), "f")


def test_default_formation_is_minimally_persistent_in_3d_and_2d():
    for n in (4, 5, 10, 20):
        f = F.default(n)
        assert len(f.edges) == 3 * n - 6
    for n in (3, 4, 8):
        f = F.default(n, dimension=2, spacing_m=100.0)
        assert len(f.edges) == 2 * n - 3
        assert f.rigid  # the triangle strip is rigid in the plane


def test_follower_rules_against_hand_computed_positions():
    f = F.load(CH5)
    sup = FormationSupervisor(f, waypoints=[(10.0, 0.0, 1.0), (20.0, 0.0, 1.0)])
    p = {1: (10.0, 0.0, 1.0), 2: (7.0, -4.0, 1.0), 3: (5.5, 0.5, 1.2), 4: (2.0, -4.0, 1.0), 5: (0.0, 0.0, 1.0)}
    v = {i: (1.0, 0.0, 0.0) for i in p}
    t = sup.update({i: (p[i], v[i]) for i in p})
    # (5.12): p_d2 = p_1 + R*_(1,2)
    assert np.allclose(t[2].p, (10 - 2.5, -4.330127018922193, 1.0))
    # (5.13): mean of p_1 + R*_(1,3) and p_2 + R*_(2,3)
    assert np.allclose(t[3].p, ((10 - 5 + 7 - 2.5) / 2, (0 + (-4 + 4.330127018922193)) / 2, (1 + 1) / 2))
    # (5.14): mean over the three sensed
    exp4 = np.mean([np.add(p[1], (-7.5, -4.330127018922193, 0)), np.add(p[2], (-5, 0, 0)),
                    np.add(p[3], (-2.5, -4.330127018922193, 0))], axis=0)
    assert np.allclose(t[4].p, exp4)
    assert np.allclose(t[5].v, (1.0, 0.0, 0.0))   # velocity feed-forward: mean of the sensed
    # Algorithm 1: the leader is within delta of p_r^1, so k advances
    assert t[1].p == (20.0, 0.0, 1.0) and sup.k == 1


def test_two_dimensional_rules_and_missing_states():
    f = F.default(3, dimension=2, spacing_m=100.0)
    sup = FormationSupervisor(f)
    t = sup.update({1: ((0, 0, 100), (5, 0, 0)), 2: ((-60, -80, 100), (5, 0, 0)), 3: None})
    e21 = f.edges_of(2)[0].offset
    assert np.allclose(t[2].p, np.add((0, 0, 100), e21))           # (6.7)
    exp3 = np.mean([np.add((0, 0, 100), f.edges_of(3)[0].offset), np.add((-60, -80, 100), f.edges_of(3)[1].offset)], axis=0)
    assert np.allclose(t[3].p, exp3)                                # (6.8)
    t2 = sup.update({1: ((1, 0, 100), (5, 0, 0)), 2: None, 3: ((0, 0, 100), (5, 0, 0))})
    assert 3 in sup.stale and t2[3] == t[3]                         # keeps its last target


def test_spiral_waypoints_of_5_8_4():
    w = spiral_waypoints(0.05, 10.0)
    assert len(w) == 201 and w[0] == (10.0, 0.0, 0.0)
    assert np.allclose(w[200], (10 * math.cos(0.4), 10 * math.sin(0.4), 0.25))

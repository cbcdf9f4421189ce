"""The thesis-frame <-> NED/FRD conversion, checked against rotation matrices."""

import math
import random

import numpy as np

from protocol import frames


def R_from_euler(r, p, y):
    return np.array(frames.rotation_matrix(r, p, y))


M = np.array([[0, 1, 0], [1, 0, 0], [0, 0, -1]], float)  # ENU -> NED
S = np.diag([1.0, -1.0, -1.0])                            # FLU <-> FRD


def test_euler_conversion_matches_rotation_matrices():
    rnd = random.Random(1)
    for _ in range(200):
        e = (rnd.uniform(-1.4, 1.4), rnd.uniform(-1.4, 1.4), rnd.uniform(-3.1, 3.1))
        R_ned = M @ R_from_euler(*e) @ S
        assert np.allclose(R_ned, R_from_euler(*frames.euler_to_ned(*e)), atol=1e-12)
        back = frames.euler_from_ned(*frames.euler_to_ned(*e))
        assert np.allclose([back[0], back[1]], e[:2]) and abs(frames.wrap_pi(back[2] - e[2])) < 1e-12


def test_quaternion_round_trip_and_matrix():
    rnd = random.Random(2)
    for _ in range(200):
        e = (rnd.uniform(-1.5, 1.5), rnd.uniform(-1.5, 1.5), rnd.uniform(-3.1, 3.1))
        q = frames.quat_from_euler(*e)
        w, x, y, z = q
        Rq = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                       [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                       [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
        assert np.allclose(Rq, R_from_euler(*e), atol=1e-12)
        assert np.allclose(frames.euler_from_quat(q), e, atol=1e-9)


def test_vectors_and_known_cases():
    assert frames.enu_to_ned((1.0, 2.0, 3.0)) == (2.0, 1.0, -3.0)
    assert frames.ned_to_enu(frames.enu_to_ned((1.0, 2.0, 3.0))) == (1.0, 2.0, 3.0)
    # facing East in ENU (psi = 0) is yaw 90 deg in NED
    assert math.isclose(frames.euler_to_ned(0, 0, 0)[2], math.pi / 2)
    # a nose-down pitch in FLU (theta > 0 tilts thrust to +x) is negative pitch in FRD
    assert frames.euler_to_ned(0, 0.1, 0)[1] == -0.1


def test_geodetic_round_trip():
    home = (43.47, -80.54, 330.0)
    p = (123.4, -56.7, 8.9)
    lat, lon, alt = frames.enu_to_geodetic(p, *home)
    assert np.allclose(frames.geodetic_to_enu(lat, lon, alt, *home), p, atol=1e-6)
    assert lat < home[0] and lon > home[1]

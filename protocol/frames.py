"""The one place where the thesis frame meets MAVLink's NED/FRD.

Inside the project everything is in the thesis's frame (Section 2.1.1): a global
frame {O_g, x, y, z} with z up and a body frame {O_b, x_b, y_b, z_b} with z_b along
the thrust. We fix its orientation to the ROS REP-103 convention:

* global: x East, y North, z Up (ENU);
* body:   x_b Forward, y_b Left, z_b Up (FLU);
* attitude: Z-Y-X Euler angles (phi, theta, psi), R_m = Rz(psi) Ry(theta) Rx(phi),
  which is exactly the R_b2i of (3.8).

MAVLink uses a local North-East-Down frame and Forward-Right-Down bodies. With
M = [[0,1,0],[1,0,0],[0,0,-1]] (ENU->NED) and S = diag(1,-1,-1) (FLU<->FRD),
R_ned_frd = M R_enu_flu S = Rz(pi/2 - psi) Ry(-theta) Rx(phi), so

    roll_ned = phi,   pitch_ned = -theta,   yaw_ned = pi/2 - psi.

Every conversion in the code base goes through this module (tested in
tests/test_frames.py).
"""

from __future__ import annotations

import math
from typing import Sequence

EARTH_RADIUS_M = 6378137.0  # WGS-84 equatorial radius, for the flat-earth projection


def wrap_pi(a: float) -> float:
    """Wrap an angle to [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


# --- vectors -----------------------------------------------------------------

def enu_to_ned(v: Sequence[float]) -> tuple[float, float, float]:
    """Global-frame vector (x East, y North, z Up) -> NED."""
    return (v[1], v[0], -v[2])


def ned_to_enu(v: Sequence[float]) -> tuple[float, float, float]:
    """NED vector -> global-frame vector (ENU). The map is its own inverse."""
    return (v[1], v[0], -v[2])


def flu_to_frd(v: Sequence[float]) -> tuple[float, float, float]:
    """Body vector FLU -> FRD (also FRD -> FLU: the map is an involution)."""
    return (v[0], -v[1], -v[2])


frd_to_flu = flu_to_frd


# --- attitude ----------------------------------------------------------------

def euler_to_ned(phi: float, theta: float, psi: float) -> tuple[float, float, float]:
    """Thesis Euler angles (ENU/FLU) -> MAVLink roll, pitch, yaw (NED/FRD)."""
    return (phi, -theta, wrap_pi(0.5 * math.pi - psi))


def euler_from_ned(roll: float, pitch: float, yaw: float) -> tuple[float, float, float]:
    """MAVLink roll, pitch, yaw (NED/FRD) -> thesis Euler angles (ENU/FLU)."""
    return (roll, -pitch, wrap_pi(0.5 * math.pi - yaw))


def euler_rates_to_ned(dphi: float, dtheta: float, dpsi: float) -> tuple[float, float, float]:
    """Euler-angle rates, thesis frame -> NED Euler-angle rates."""
    return (dphi, -dtheta, -dpsi)


def quat_from_euler(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    """Z-Y-X Euler angles -> unit quaternion (w, x, y, z), Hamilton convention."""
    cr, sr = math.cos(0.5 * roll), math.sin(0.5 * roll)
    cp, sp = math.cos(0.5 * pitch), math.sin(0.5 * pitch)
    cy, sy = math.cos(0.5 * yaw), math.sin(0.5 * yaw)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


def euler_from_quat(q: Sequence[float]) -> tuple[float, float, float]:
    """Unit quaternion (w, x, y, z) -> Z-Y-X Euler angles (roll, pitch, yaw)."""
    w, x, y, z = q
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not n > 0.0:
        raise ValueError("zero or non-finite quaternion")
    w, x, y, z = w / n, x / n, y / n, z / n
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    s = max(-1.0, min(1.0, 2.0 * (w * y - z * x)))
    pitch = math.asin(s)
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


def rotation_matrix(phi: float, theta: float, psi: float) -> list[list[float]]:
    """R_m = R_b2i of (3.8): body (FLU) -> global (ENU)."""
    cf, sf = math.cos(phi), math.sin(phi)
    ct, st = math.cos(theta), math.sin(theta)
    cp, sp = math.cos(psi), math.sin(psi)
    return [
        [cp * ct, -sp * cf + cp * st * sf, sp * sf + cp * st * cf],
        [sp * ct, cp * cf + sp * st * sf, -cp * sf + sp * st * cf],
        [-st, ct * sf, ct * cf],
    ]


# --- geodetic ----------------------------------------------------------------

def enu_to_geodetic(p: Sequence[float], home_lat_deg: float, home_lon_deg: float,
                    home_alt_m: float) -> tuple[float, float, float]:
    """Local ENU position -> (lat deg, lon deg, alt m AMSL), flat-earth projection.

    Accurate to centimetres over the few hundred metres a lab or a fixed-wing
    formation covers.
    """
    lat = home_lat_deg + math.degrees(p[1] / EARTH_RADIUS_M)
    lon = home_lon_deg + math.degrees(p[0] / (EARTH_RADIUS_M * math.cos(math.radians(home_lat_deg))))
    return lat, lon, home_alt_m + p[2]


def geodetic_to_enu(lat_deg: float, lon_deg: float, alt_m: float, home_lat_deg: float,
                    home_lon_deg: float, home_alt_m: float) -> tuple[float, float, float]:
    """(lat, lon, alt AMSL) -> local ENU position relative to home; inverse of the above."""
    north = math.radians(lat_deg - home_lat_deg) * EARTH_RADIUS_M
    east = math.radians(lon_deg - home_lon_deg) * EARTH_RADIUS_M * math.cos(math.radians(home_lat_deg))
    return east, north, alt_m - home_alt_m

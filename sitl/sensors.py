"""Seeded sensor models of the Qball-X4 DAQ: ADIS16405 IMU, sonar, motion capture.

Every model draws from its own ``numpy.random.Generator`` seeded by (seed, vehicle),
in fixed-size blocks, so a run with a given seed produces the same sensor stream
however fast it runs.

* IMU (Table 3.1): gyro +-305 deg/s at 0.05 deg/s/LSB, accelerometer +-18 g at
  3.33 mg/LSB, magnetometer +-3.5 gauss at 0.5 mgauss/LSB. Gyro noise as measured
  on the Qball-X4 (Section 5.8.3): mean 0.000721 rad/s, variance 0.0003 (rad/s)^2.
  The accelerometer noise is chosen so that the tilt computed by (3.10) has the
  variance R_K = 2e-4 rad^2 of Section 3.8.2: sigma_a = g sqrt(2e-4).
  The gyro measures body rates (FLU); the plant's Euler rates are converted with
  the Z-Y-X kinematics. The accelerometer measures specific force R^T (p-ddot + g e_z).
* Sonar: slant range to the floor, 1 cm resolution (DISTANCE_SENSOR), valid within
  [min, max] range.
* Motion capture: position and attitude with small Gaussian noise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from protocol.daq import SensorFrame

DEG = math.pi / 180.0
G0 = 9.80665


@dataclass(frozen=True)
class ImuSpec:
    gyro_range_radps: float = 305.0 * DEG
    gyro_lsb_radps: float = 0.05 * DEG
    gyro_noise_mean_radps: float = 0.000721       # Section 5.8.3
    gyro_noise_var_radps2: float = 0.0003         # Section 5.8.3
    accel_range_mps2: float = 18.0 * G0
    accel_lsb_mps2: float = 3.33e-3 * G0
    accel_noise_std_mps2: float = 9.81 * math.sqrt(2e-4)
    mag_range_gauss: float = 3.5
    mag_lsb_gauss: float = 0.5e-3
    mag_noise_std_gauss: float = 2e-3
    earth_field_gauss: tuple[float, float, float] = (0.0, 0.18, -0.52)  # ENU


@dataclass(frozen=True)
class SonarSpec:
    min_range_m: float = 0.15
    max_range_m: float = 6.0
    noise_std_m: float = 0.005


@dataclass(frozen=True)
class MocapSpec:
    pos_noise_std_m: float = 5e-4
    att_noise_std_rad: float = 2e-3


@dataclass(frozen=True)
class SensorSpec:
    imu: ImuSpec = ImuSpec()
    sonar: SonarSpec = SonarSpec()
    mocap: MocapSpec = MocapSpec()
    noise: bool = True


def _quantize(x: float, lsb: float, rng: float) -> float:
    if x > rng:
        x = rng
    elif x < -rng:
        x = -rng
    return round(x / lsb) * lsb


class SensorSuite:
    """Samples one vehicle's DAQ sensors from its true state."""

    BLOCK = 256    # noise samples drawn per refill; fixed, so streams do not depend on timing
    CHANNELS = 16  # gyro 3, accel 3, mag 3, sonar 1, mocap position 3, mocap attitude 3

    def __init__(self, spec: SensorSpec, seed: int, vehicle: int):
        self.spec = spec
        self.rng = np.random.default_rng([seed, vehicle])
        self._noise: list[list[float]] = []
        self._k = self.BLOCK
        imu, son, mc = spec.imu, spec.sonar, spec.mocap
        on = 1.0 if spec.noise else 0.0
        # per-channel noise std (and gyro mean), precomputed
        self._g_std = on * math.sqrt(imu.gyro_noise_var_radps2)
        self._g_mean = on * imu.gyro_noise_mean_radps
        self._a_std = on * imu.accel_noise_std_mps2
        self._m_std = on * imu.mag_noise_std_gauss
        self._s_std = on * son.noise_std_m
        self._p_std = on * mc.pos_noise_std_m
        self._e_std = on * mc.att_noise_std_rad

    def _draw(self) -> list[float]:
        if self._k >= self.BLOCK:
            self._noise = self.rng.standard_normal((self.BLOCK, self.CHANNELS)).tolist()
            self._k = 0
        n = self._noise[self._k]
        self._k += 1
        return n

    def sample(self, time_usec: int, state: dict, accel_world: tuple[float, float, float],
               gravity: float) -> SensorFrame:
        """One DAQ frame for the true ``state`` (QballPlant.state dict) at ``time_usec``."""
        s = self.spec
        imu = s.imu
        n = self._draw()
        phi, theta, psi = state["euler"]
        dphi, dtheta, dpsi = state["w"]
        cf, sf, ct, st = math.cos(phi), math.sin(phi), math.cos(theta), math.sin(theta)
        cp, sp = math.cos(psi), math.sin(psi)
        # columns of R = R_b2i (3.8); body components of a world vector w are (R^T w)_k = col_k . w
        c0 = (cp * ct, sp * ct, -st)
        c1 = (-sp * cf + cp * st * sf, cp * cf + sp * st * sf, ct * sf)
        c2 = (sp * sf + cp * st * cf, -cp * sf + sp * st * cf, ct * cf)
        q = _quantize
        # gyro: body rates from Euler rates (Z-Y-X kinematics), noise of Section 5.8.3
        gm, gs, glsb, grng = self._g_mean, self._g_std, imu.gyro_lsb_radps, imu.gyro_range_radps
        gyro = (q(dphi - st * dpsi + gm + gs * n[0], glsb, grng),
                q(cf * dtheta + sf * ct * dpsi + gm + gs * n[1], glsb, grng),
                q(-sf * dtheta + cf * ct * dpsi + gm + gs * n[2], glsb, grng))
        # accelerometer: specific force R^T (a + g e_z)
        fx, fy, fz = accel_world[0], accel_world[1], accel_world[2] + gravity
        a_s, alsb, arng = self._a_std, imu.accel_lsb_mps2, imu.accel_range_mps2
        accel = (q(c0[0] * fx + c0[1] * fy + c0[2] * fz + a_s * n[3], alsb, arng),
                 q(c1[0] * fx + c1[1] * fy + c1[2] * fz + a_s * n[4], alsb, arng),
                 q(c2[0] * fx + c2[1] * fy + c2[2] * fz + a_s * n[5], alsb, arng))
        bx, by, bz = imu.earth_field_gauss
        m_s, mlsb, mrng = self._m_std, imu.mag_lsb_gauss, imu.mag_range_gauss
        mag = (q(c0[0] * bx + c0[1] * by + c0[2] * bz + m_s * n[6], mlsb, mrng),
               q(c1[0] * bx + c1[1] * by + c1[2] * bz + m_s * n[7], mlsb, mrng),
               q(c2[0] * bx + c2[1] * by + c2[2] * bz + m_s * n[8], mlsb, mrng))
        # sonar: slant range to the floor along -z_b
        p = state["p"]
        tilt = cf * ct
        rng = p[2] / tilt + self._s_std * n[9] if tilt > 0.2 else math.inf
        son = s.sonar
        valid = son.min_range_m <= rng <= son.max_range_m
        sonar = min(max(rng, son.min_range_m), son.max_range_m)
        ps, es = self._p_std, self._e_std
        return SensorFrame(time_usec=time_usec, accel=accel, gyro=gyro, mag=mag,
                           sonar_m=sonar, sonar_valid=valid,
                           mocap_p=(p[0] + ps * n[10], p[1] + ps * n[11], p[2] + ps * n[12]),
                           mocap_euler=(phi + es * n[13], theta + es * n[14], psi + es * n[15]),
                           mocap_valid=True)

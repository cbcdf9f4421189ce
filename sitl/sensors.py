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
from protocol.frames import rotation_matrix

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
    x = max(-rng, min(rng, x))
    return round(x / lsb) * lsb


class SensorSuite:
    """Samples one vehicle's DAQ sensors from its true state."""

    BLOCK = 256  # noise samples drawn per refill; fixed, so streams do not depend on timing
    CHANNELS = 13  # gyro 3, accel 3, mag 3, sonar 1, mocap pos 3 (att uses extra 3 below)

    def __init__(self, spec: SensorSpec, seed: int, vehicle: int):
        self.spec = spec
        self.rng = np.random.default_rng([seed, vehicle])
        self._noise: list[list[float]] = []
        self._k = self.BLOCK

    def _draw(self) -> list[float]:
        if self._k >= self.BLOCK:
            self._noise = self.rng.standard_normal((self.BLOCK, self.CHANNELS + 3)).tolist()
            self._k = 0
        n = self._noise[self._k]
        self._k += 1
        return n

    def sample(self, time_usec: int, state: dict, accel_world: tuple[float, float, float],
               gravity: float) -> SensorFrame:
        """One DAQ frame for the true ``state`` (QballPlant.state dict) at ``time_usec``."""
        s = self.spec
        n = self._draw() if s.noise else [0.0] * (self.CHANNELS + 3)
        phi, theta, psi = state["euler"]
        dphi, dtheta, dpsi = state["w"]
        R = rotation_matrix(phi, theta, psi)
        cf, sf, ct, st = math.cos(phi), math.sin(phi), math.cos(theta), math.sin(theta)
        # body rates from Euler rates (Z-Y-X kinematics)
        rates = (dphi - st * dpsi, cf * dtheta + sf * ct * dpsi, -sf * dtheta + cf * ct * dpsi)
        imu = s.imu
        g_std = math.sqrt(imu.gyro_noise_var_radps2) if s.noise else 0.0
        g_mean = imu.gyro_noise_mean_radps if s.noise else 0.0
        gyro = tuple(_quantize(r + g_mean + g_std * n[k], imu.gyro_lsb_radps, imu.gyro_range_radps)
                     for k, r in enumerate(rates))
        # specific force in the body frame: R^T (a + g e_z)
        f = (accel_world[0], accel_world[1], accel_world[2] + gravity)
        fb = [R[0][k] * f[0] + R[1][k] * f[1] + R[2][k] * f[2] for k in range(3)]
        accel = tuple(_quantize(fb[k] + imu.accel_noise_std_mps2 * n[3 + k], imu.accel_lsb_mps2,
                                imu.accel_range_mps2) for k in range(3))
        B = imu.earth_field_gauss
        mb = [R[0][k] * B[0] + R[1][k] * B[1] + R[2][k] * B[2] for k in range(3)]
        mag = tuple(_quantize(mb[k] + imu.mag_noise_std_gauss * n[6 + k], imu.mag_lsb_gauss,
                              imu.mag_range_gauss) for k in range(3))
        # sonar: slant range to the floor along -z_b
        p = state["p"]
        tilt = cf * ct
        height = p[2]
        if tilt > 0.2:
            rng = height / tilt + s.sonar.noise_std_m * n[9]
        else:
            rng = float("inf")
        valid = s.sonar.min_range_m <= rng <= s.sonar.max_range_m
        sonar = min(max(rng, s.sonar.min_range_m), s.sonar.max_range_m)
        mc = s.mocap
        mp = (p[0] + mc.pos_noise_std_m * n[10], p[1] + mc.pos_noise_std_m * n[11],
              p[2] + mc.pos_noise_std_m * n[12])
        me = (phi + mc.att_noise_std_rad * n[13], theta + mc.att_noise_std_rad * n[14],
              psi + mc.att_noise_std_rad * n[15])
        return SensorFrame(time_usec=time_usec, accel=accel, gyro=gyro, mag=mag,
                           sonar_m=sonar, sonar_valid=valid, mocap_p=mp, mocap_euler=me,
                           mocap_valid=True)

"""The onboard state estimator: one SensorFrame in, one Estimate out.

* roll/pitch: the linear Kalman filter of 3.5.2 (default) or the complementary
  filter of 3.5.3, fed by the accelerometer tilt (3.10) and the gyro. (3.9) assumes
  no translational acceleration; in free flight a quadrotor's thrust is the only
  non-gravitational force along its body axes, so a raw accelerometer reads "level"
  whenever the vehicle is tilted (and hence accelerating) and the filters would
  lose the attitude. With ``accel_compensation`` (default) the translational
  acceleration estimated from motion capture is removed first, f_b - R^T a, so
  (3.10) sees the gravity direction it assumes; off reproduces the thesis as printed;
* yaw: gyro integration (Section 3.5.1: the lab's magnetic disturbances make (3.12)
  unreliable), initialised from motion capture and, optionally, pulled slowly
  toward it (``yaw_mocap_tc_s``; 0 gives pure integration as in the thesis);
* altitude from the sonar (slant range times cos(phi)cos(theta)) when it is in
  range, from motion capture otherwise; x/y position from motion capture; all
  fused with the accelerometer by constant-gain filters (position.py);
* thrust states T/K of model (3.1): the Kalman filter's third state for roll/pitch,
  the motor-lag model (2.4) driven by the applied input for yaw and altitude;
* without motion capture in flight (the mocap-loss failsafe, onboard/failsafe.py) x/y
  are only predicted, their acceleration fading to zero (``MOCAP_LOSS_ACCEL_TAU_S``:
  the velocity then held); roll/pitch restart from the last motion-capture attitude
  and are propagated with the gyro (the filters get the gyro-propagated tilt as their
  angle measurement: with no acceleration estimate to remove, a flying quadrotor's
  accelerometer reads "level" at any tilt); altitude stays on the sonar, and below its
  range the vertical acceleration comes from the accelerometer (R f_b - g e_z), with
  the floor z = 0 as a bound.

In flight, the accelerometer tilt is used only while the gravity it recovers has a
plausible size (``ACCEL_GATE``, 0.7-1.3 g); otherwise (free fall after the DAQ
watchdog cut the motors, a crash) roll/pitch are propagated with the gyro for that
frame. ``reset(from_mocap=True)`` (the DAQ-gap failsafe) re-initialises roll/pitch
from the motion-capture attitude instead of the accelerometer.

Only sensor time is used.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from onboard.control.base import Estimate
from onboard.estimation.complementary import ComplementaryFilter
from onboard.estimation.imu_attitude import euler_rates, tilt_from_accel
from onboard.estimation.kalman import AttitudeKF, AttitudeKFParams
from onboard.estimation.position import AxisKF, PositionKFParams, body_gravity, steady_state_gain
from protocol.daq import SensorFrame
from protocol.frames import wrap_pi

ATTITUDE_FILTERS = ("kalman", "complementary")
MOCAP_LOSS_ACCEL_TAU_S = 0.3   # without mocap the x/y acceleration estimate fades with this time constant
ACCEL_GATE = (0.7, 1.3)        # the tilt (3.10) is used only while |f_b - R^T a| is within these times g


@dataclass(frozen=True)
class EstimatorParams:
    attitude_filter: str = "kalman"
    kf: AttitudeKFParams = AttitudeKFParams()
    kf_backend: str = "scalar"
    pos: PositionKFParams = PositionKFParams()
    accel_compensation: bool = True
    yaw_mocap_tc_s: float = 5.0
    gravity_mps2: float = 9.81
    land_height_m: float = 0.05


class StateEstimator:
    def __init__(self, params: EstimatorParams = EstimatorParams()):
        if params.attitude_filter not in ATTITUDE_FILTERS:
            raise ValueError(f"attitude filter must be one of {ATTITUDE_FILTERS}")
        self.params = params
        ts = params.kf.ts_s
        self._ts = ts
        self._c = 1.0 - params.kf.motor_bandwidth_radps * ts
        self._bts = params.kf.motor_bandwidth_radps * ts
        self.kf = [AttitudeKF(params.kf, params.kf_backend) for _ in range(2)]
        self.cf = [ComplementaryFilter(ts) for _ in range(2)]
        g_mocap = steady_state_gain(ts, params.pos.jerk_noise_mps3, params.pos.mocap_noise_m)
        self._g_sonar = steady_state_gain(ts, params.pos.jerk_noise_mps3, params.pos.sonar_noise_m)
        self.axes = [AxisKF(ts, g_mocap) for _ in range(3)]
        self.reset()

    def reset(self, from_mocap: bool = False) -> None:
        self._initialised = False
        self._init_from_mocap = from_mocap
        self._mocap_att: tuple[float, float] | None = None   # the last frame's mocap roll/pitch
        self.psi = 0.0
        self.thrust = [0.0, 0.0, 0.0, 0.0]    # T_phi, T_theta, T_psi, T_z over K
        self.t_last: float | None = None
        self.sonar_used = False
        self.est = Estimate(t=0.0)

    def _initialise(self, f: SensorFrame) -> None:
        phi_a, theta_a = tilt_from_accel(*f.accel)
        if self._init_from_mocap and f.mocap_valid:
            phi_a, theta_a = f.mocap_euler[0], f.mocap_euler[1]
        for k, ang in zip((self.kf[0], self.kf[1]), (phi_a, theta_a)):
            k.reset(ang, 0.0)
        self.cf[0].reset(phi_a)
        self.cf[1].reset(theta_a)
        self.psi = f.mocap_euler[2] if f.mocap_valid else 0.0
        p = f.mocap_p if f.mocap_valid else (0.0, 0.0, 0.0)
        for ax, x in zip(self.axes, p):
            ax.reset(x)
        self._initialised = True

    def update(self, f: SensorFrame, u_prev: tuple[float, float, float, float]) -> Estimate:
        """Fuse one frame; ``u_prev`` is the effective input applied since the last one."""
        if not self._initialised:
            self._initialise(f)
        t = f.t
        dt = self._ts if self.t_last is None else min(max(t - self.t_last, 0.0), 0.1)
        self.t_last = t
        # motor-lag model (2.4) in PWM units, for the channels the KF does not carry
        c, bts = self._c, self._bts
        th = self.thrust
        for i in range(4):
            th[i] = c * th[i] + bts * u_prev[i]
        # position / velocity / acceleration from motion capture (and sonar)
        for ax in self.axes:
            ax.predict()
        if f.mocap_valid:
            self.axes[0].correct(f.mocap_p[0])
            self.axes[1].correct(f.mocap_p[1])
        else:
            decay = math.exp(-dt / MOCAP_LOSS_ACCEL_TAU_S)
            self.axes[0].a *= decay
            self.axes[1].a *= decay
        phi0, theta0, psi0 = self.est.euler
        tilt = math.cos(phi0) * math.cos(theta0)
        self.sonar_used = f.sonar_valid and tilt > 0.7
        if self.sonar_used:
            self.axes[2].correct(f.sonar_m * tilt, self._g_sonar)
        elif f.mocap_valid:
            self.axes[2].correct(f.mocap_p[2])
        else:
            # no vertical measurement: the accelerometer's world-z specific force minus g
            a = f.accel
            z = self.axes[2]
            z.a = (-math.sin(theta0) * a[0] + math.cos(theta0) * math.sin(phi0) * a[1]
                   + math.cos(theta0) * math.cos(phi0) * a[2] - self.params.gravity_mps2)
            if z.p < 0.0:   # the floor (z = 0): the vehicle rests on it, it never goes through
                z.p, z.v, z.a = 0.0, max(z.v, 0.0), max(z.a, 0.0)
        # roll/pitch
        gb = f.accel
        if self.params.accel_compensation and not self.est.on_ground:
            acc = (self.axes[0].a, self.axes[1].a, self.axes[2].a)
            gb = body_gravity(f.accel, acc, phi0, theta0, psi0, self.params.gravity_mps2)
        phi_a, theta_a = tilt_from_accel(*gb)
        p_, q_, r_ = f.gyro
        dphi_m, dtheta_m, dpsi_m = euler_rates(p_, q_, r_, phi0, theta0)
        gn2 = gb[0] * gb[0] + gb[1] * gb[1] + gb[2] * gb[2]
        g2 = self.params.gravity_mps2 ** 2
        gravity_seen = ACCEL_GATE[0] ** 2 * g2 <= gn2 <= ACCEL_GATE[1] ** 2 * g2
        if (not f.mocap_valid or not gravity_seen) and not self.est.on_ground:
            # no acceleration to take out of the accelerometer: in flight it would read
            # "level" whatever the tilt; the filters get the gyro-propagated tilt instead,
            # from the last motion-capture attitude (more accurate than the filters' own)
            if self._mocap_att is not None:
                phi0, theta0 = self._mocap_att
                self._mocap_att = None
                for k, ang in zip(self.kf, (phi0, theta0)):
                    k.set_angle(ang)
                for c, ang in zip(self.cf, (phi0, theta0)):
                    c.reset(ang)
            phi_a, theta_a = phi0 + dt * dphi_m, theta0 + dt * dtheta_m
        if f.mocap_valid:
            self._mocap_att = (f.mocap_euler[0], f.mocap_euler[1])
        if self.params.attitude_filter == "kalman":
            phi, dphi, tphi = self.kf[0].step(u_prev[0], phi_a, dphi_m)
            theta, dtheta, ttheta = self.kf[1].step(u_prev[1], theta_a, dtheta_m)
            th[0], th[1] = tphi, ttheta
        else:
            phi = self.cf[0].step(phi_a, dphi_m)
            theta = self.cf[1].step(theta_a, dtheta_m)
            dphi, dtheta = dphi_m, dtheta_m
        # yaw: gyro integration, optionally anchored to motion capture
        psi = wrap_pi(self.psi + dt * dpsi_m)
        tc = self.params.yaw_mocap_tc_s
        if tc > 0 and f.mocap_valid:
            psi = wrap_pi(psi + min(1.0, dt / tc) * wrap_pi(f.mocap_euler[2] - psi))
        self.psi = psi
        p = (self.axes[0].p, self.axes[1].p, self.axes[2].p)
        v = (self.axes[0].v, self.axes[1].v, self.axes[2].v)
        self.est = Estimate(t=t, p=p, v=v, euler=(phi, theta, psi), rates=(dphi, dtheta, dpsi_m),
                            thrust_att=(th[0], th[1], th[2]), thrust_z=th[3], u_prev=tuple(u_prev),
                            on_ground=p[2] < self.params.land_height_m)
        return self.est


def with_filter(params: EstimatorParams, name: str) -> EstimatorParams:
    return replace(params, attitude_filter=name)

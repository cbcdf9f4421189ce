"""The DAQ link: what crosses the hardware boundary between a vehicle and its DAQ.

One *sensor frame* every 5 ms, sim-time stamped, goes DAQ -> onboard as three
MAVLink HIL messages, in this order, usually in one datagram:

1. DISTANCE_SENSOR  sonar range (cm, MAV_SENSOR_ORIENTATION_PITCH_270 = down);
   signal_quality 100 when valid, 1 when out of range;
2. ATT_POS_MOCAP    motion-capture position (NED) and attitude quaternion (FRD->NED);
3. HIL_SENSOR       IMU: specific force (m/s^2), body rates (rad/s), magnetic field
                    (gauss), all FRD; ``time_usec`` is the frame's sim time and the
                    arrival of HIL_SENSOR completes the frame.

The onboard process answers every frame with exactly one HIL_ACTUATOR_CONTROLS
carrying the same ``time_usec``: controls[0..3] = motor PWM v_1..v_4 (the thesis's
v_r, 0..0.1), mode = MAV_MODE_FLAG_SAFETY_ARMED when armed. Nothing else is needed
to fly, so a real Qball DAQ bridge only has to speak these four messages.

Values are converted to and from the thesis frame here and only here (through
protocol.frames).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

from pymavlink.dialects.v20 import common as mavlink

from protocol import frames
from protocol.fastcodec import FastCodec

HIL_SENSOR_FIELDS = 0x1FFF  # acc, gyro, mag (9 bits) + pressures, alt, temperature
SONAR_QUALITY_VALID = 100
SONAR_QUALITY_INVALID = 1

DAQ_FAST_CODEC = FastCodec([
    mavlink.MAVLink_hil_sensor_message,
    mavlink.MAVLink_distance_sensor_message,
    mavlink.MAVLink_att_pos_mocap_message,
    mavlink.MAVLink_hil_actuator_controls_message,
])


@dataclass
class SensorFrame:
    """One DAQ sample in the thesis frame (FLU body, ENU world, SI units)."""

    time_usec: int
    accel: tuple[float, float, float]        # specific force, m/s^2, body
    gyro: tuple[float, float, float]         # body rates, rad/s
    mag: tuple[float, float, float]          # magnetic field, gauss, body
    sonar_m: float = 0.0                     # slant range to the floor, m
    sonar_valid: bool = False
    mocap_p: tuple[float, float, float] = (0.0, 0.0, 0.0)       # position, m, ENU
    mocap_euler: tuple[float, float, float] = (0.0, 0.0, 0.0)   # phi, theta, psi
    mocap_valid: bool = False

    @property
    def t(self) -> float:
        return self.time_usec * 1e-6


@dataclass
class ActuatorFrame:
    """The onboard answer to one sensor frame."""

    time_usec: int
    pwm: tuple[float, float, float, float]
    armed: bool


def _pressure_hpa(alt_m: float) -> float:
    """ISA static pressure at altitude (for HIL_SENSOR's barometer fields)."""
    return 1013.25 * (1.0 - 2.25577e-5 * alt_m) ** 5.25588


def sensor_messages(f: SensorFrame) -> list:
    """SensorFrame -> [DISTANCE_SENSOR, ATT_POS_MOCAP, HIL_SENSOR] (in sending order)."""
    out = []
    cm = int(round(f.sonar_m * 100.0))
    cm = max(0, min(65535, cm))
    out.append(mavlink.MAVLink_distance_sensor_message(
        f.time_usec // 1000, 15, 600, cm, mavlink.MAV_DISTANCE_SENSOR_ULTRASOUND, 0,
        mavlink.MAV_SENSOR_ROTATION_PITCH_270, 0, 0.0, 0.0, [0.0, 0.0, 0.0, 0.0],
        SONAR_QUALITY_VALID if f.sonar_valid else SONAR_QUALITY_INVALID))
    if f.mocap_valid:
        n, e, d = frames.enu_to_ned(f.mocap_p)
        q = frames.quat_from_euler(*frames.euler_to_ned(*f.mocap_euler))
        out.append(mavlink.MAVLink_att_pos_mocap_message(
            f.time_usec, list(q), n, e, d, [math.nan] + [0.0] * 20))
    ax, ay, az = frames.flu_to_frd(f.accel)
    gx, gy, gz = frames.flu_to_frd(f.gyro)
    mx, my, mz = frames.flu_to_frd(f.mag)
    alt = f.mocap_p[2]
    out.append(mavlink.MAVLink_hil_sensor_message(
        f.time_usec, ax, ay, az, gx, gy, gz, mx, my, mz, _pressure_hpa(alt), 0.0, alt, 20.0,
        HIL_SENSOR_FIELDS, 0))
    return out


_NAN_COV21 = [math.nan] + [0.0] * 20
_ZERO_Q = [0.0, 0.0, 0.0, 0.0]
_PAD12 = [0.0] * 12


def encode_sensor_frame(codec, f: SensorFrame) -> bytes:
    """The bytes of ``sensor_messages(f)`` packed with ``codec`` -- the 200 Hz hot path,
    without building message objects (byte-identical, tests/test_fastcodec.py)."""
    fc = DAQ_FAST_CODEC
    cm = max(0, min(65535, int(round(f.sonar_m * 100.0))))
    out = fc.pack_fields(codec, mavlink.MAVLink_distance_sensor_message,
                         f.time_usec // 1000, 15, 600, cm, mavlink.MAV_DISTANCE_SENSOR_ULTRASOUND, 0,
                         mavlink.MAV_SENSOR_ROTATION_PITCH_270, 0, 0.0, 0.0, _ZERO_Q,
                         SONAR_QUALITY_VALID if f.sonar_valid else SONAR_QUALITY_INVALID)
    if f.mocap_valid:
        n, e, d = frames.enu_to_ned(f.mocap_p)
        q = frames.quat_from_euler(*frames.euler_to_ned(*f.mocap_euler))
        out += fc.pack_fields(codec, mavlink.MAVLink_att_pos_mocap_message,
                              f.time_usec, q, n, e, d, _NAN_COV21)
    a, g, m = f.accel, f.gyro, f.mag
    alt = f.mocap_p[2]
    out += fc.pack_fields(codec, mavlink.MAVLink_hil_sensor_message,
                          f.time_usec, a[0], -a[1], -a[2], g[0], -g[1], -g[2], m[0], -m[1], -m[2],
                          _pressure_hpa(alt), 0.0, alt, 20.0, HIL_SENSOR_FIELDS, 0)
    return out


def encode_actuator(codec, a: ActuatorFrame) -> bytes:
    """The bytes of ``actuator_message(a)`` packed with ``codec`` (hot path)."""
    return DAQ_FAST_CODEC.pack_fields(codec, mavlink.MAVLink_hil_actuator_controls_message,
                                      a.time_usec, list(a.pwm) + _PAD12,
                                      mavlink.MAV_MODE_FLAG_SAFETY_ARMED if a.armed else 0, 0)


def actuator_message(a: ActuatorFrame):
    controls = list(a.pwm) + [0.0] * 12
    return mavlink.MAVLink_hil_actuator_controls_message(
        a.time_usec, controls, mavlink.MAV_MODE_FLAG_SAFETY_ARMED if a.armed else 0, 0)


def decode_actuator(msg) -> Optional[ActuatorFrame]:
    """HIL_ACTUATOR_CONTROLS -> ActuatorFrame; None if it carries non-finite PWM."""
    pwm = tuple(float(x) for x in msg.controls[:4])
    if not all(math.isfinite(x) for x in pwm):
        return None
    return ActuatorFrame(int(msg.time_usec), pwm, bool(msg.mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED))


def _finite(*xs: float) -> bool:
    """All finite (a sum that overflows counts as not finite: such values are absurd anyway)."""
    return math.isfinite(sum(xs))


class SensorFrameAssembler:
    """Collects the HIL messages of one frame; emits a SensorFrame on HIL_SENSOR.

    Messages with non-finite values are rejected (counted in ``rejected``) and the
    corresponding sensor is marked invalid for that frame; a HIL_SENSOR with
    non-finite IMU values is dropped whole, so the vehicle never integrates NaN.
    """

    def __init__(self) -> None:
        self._sonar: Optional[tuple[int, float, bool]] = None
        self._mocap: Optional[tuple[int, tuple, tuple]] = None
        self.rejected = 0

    def add(self, msg) -> Optional[SensorFrame]:
        mid = msg.get_msgId()
        if mid == mavlink.MAVLINK_MSG_ID_DISTANCE_SENSOR:
            self._sonar = (msg.time_boot_ms, msg.current_distance * 0.01,
                           msg.signal_quality != SONAR_QUALITY_INVALID
                           and msg.min_distance <= msg.current_distance <= msg.max_distance)
        elif mid == mavlink.MAVLINK_MSG_ID_ATT_POS_MOCAP:
            q = msg.q
            if not _finite(msg.x, msg.y, msg.z, *q) or sum(c * c for c in q) < 0.5:
                self.rejected += 1
                self._mocap = None
                return None
            euler = frames.euler_from_ned(*frames.euler_from_quat(q))
            self._mocap = (msg.time_usec, frames.ned_to_enu((msg.x, msg.y, msg.z)), euler)
        elif mid == mavlink.MAVLINK_MSG_ID_HIL_SENSOR:
            vals = (msg.xacc, msg.yacc, msg.zacc, msg.xgyro, msg.ygyro, msg.zgyro,
                    msg.xmag, msg.ymag, msg.zmag)
            if not _finite(*vals):
                self.rejected += 1
                return None
            t = msg.time_usec
            f = SensorFrame(time_usec=t,
                            accel=frames.frd_to_flu(vals[0:3]),
                            gyro=frames.frd_to_flu(vals[3:6]),
                            mag=frames.frd_to_flu(vals[6:9]))
            if self._sonar is not None and self._sonar[0] == t // 1000:
                f.sonar_m, f.sonar_valid = self._sonar[1], self._sonar[2]
            if self._mocap is not None and self._mocap[0] == t:
                f.mocap_p, f.mocap_euler, f.mocap_valid = self._mocap[1], self._mocap[2], True
            self._sonar = self._mocap = None
            return f
        return None

"""The DAQ link: what crosses the hardware boundary between a vehicle and its DAQ.

One *sensor frame* every 5 ms, sim-time stamped, goes DAQ -> onboard as three
MAVLink HIL messages, in this order, usually in one datagram:

1. DISTANCE_SENSOR  sonar range (cm, MAV_SENSOR_ORIENTATION_PITCH_270 = down);
   signal_quality 100 when valid, 1 when out of range;
2. ATT_POS_MOCAP    motion-capture position (NED) and attitude quaternion (FRD->NED);
3. BATTERY_STATUS   optional, in some frames only (the sitl sends it at 10 Hz): the
                    pack voltage in ``voltages[0]`` (mV; the other cells UINT16_MAX)
                    and the current in ``current_battery`` (cA, -1 = not measured),
                    as a power module on the DAQ measures them; ``battery_remaining``
                    is -1 (the vehicle estimates the charge from the voltage);
4. HIL_SENSOR       IMU: specific force (m/s^2), body rates (rad/s), magnetic field
                    (gauss), all FRD; ``time_usec`` is the frame's sim time and the
                    arrival of HIL_SENSOR completes the frame.

Frames without BATTERY_STATUS are the pre-battery format, byte for byte, and a
decoder that does not know the message skips it (it carries no time stamp: it
belongs to the frame whose HIL_SENSOR follows it).

The onboard process answers every frame with exactly one HIL_ACTUATOR_CONTROLS
carrying the same ``time_usec``: controls[0..3] = motor PWM v_1..v_4 (the thesis's
v_r, 0..0.1), mode = MAV_MODE_FLAG_SAFETY_ARMED when armed. Nothing else is needed
to fly, so a real Qball DAQ bridge only has to speak these four messages.

Values are converted to and from the thesis frame here and only here (through
protocol.frames).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from typing import Optional

from pymavlink.dialects.v20 import common as mavlink

from protocol import frames
from protocol.fastcodec import FastCodec, _crc

HIL_SENSOR_FIELDS = 0x1FFF  # acc, gyro, mag (9 bits) + pressures, alt, temperature
SONAR_QUALITY_VALID = 100
SONAR_QUALITY_INVALID = 1

DAQ_FAST_CODEC = FastCodec([
    mavlink.MAVLink_hil_sensor_message,
    mavlink.MAVLink_distance_sensor_message,
    mavlink.MAVLink_att_pos_mocap_message,
    mavlink.MAVLink_hil_actuator_controls_message,
    mavlink.MAVLink_battery_status_message,
])

UINT16_MAX = 65535
_NO_CELLS = [UINT16_MAX] * 9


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
    battery_v: float = math.nan              # pack voltage, V (NaN: no battery reading in this frame)
    battery_a: float = math.nan              # pack current, A (NaN: not measured)

    @property
    def t(self) -> float:
        return self.time_usec * 1e-6

    @property
    def battery_valid(self) -> bool:
        return math.isfinite(self.battery_v)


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
    if f.battery_valid:
        out.append(mavlink.MAVLink_battery_status_message(*_battery_fields(f)))
    ax, ay, az = frames.flu_to_frd(f.accel)
    gx, gy, gz = frames.flu_to_frd(f.gyro)
    mx, my, mz = frames.flu_to_frd(f.mag)
    alt = f.mocap_p[2]
    out.append(mavlink.MAVLink_hil_sensor_message(
        f.time_usec, ax, ay, az, gx, gy, gz, mx, my, mz, _pressure_hpa(alt), 0.0, alt, 20.0,
        HIL_SENSOR_FIELDS, 0))
    return out


def _battery_fields(f: SensorFrame) -> tuple:
    """BATTERY_STATUS constructor values for the frame's battery reading."""
    mv = max(0, min(UINT16_MAX - 1, int(round(f.battery_v * 1000.0))))
    ca = -1 if not math.isfinite(f.battery_a) else max(-32768, min(32767, int(round(f.battery_a * 100.0))))
    return (0, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO, 32767,
            [mv] + _NO_CELLS, ca, -1, -1, -1, 0, 0, [0, 0, 0, 0], 0, 0)


def _battery_reading(voltages0: int, current_ca: int) -> Optional[tuple[float, float]]:
    """BATTERY_STATUS fields -> (V, A), or None when the voltage is unknown."""
    if voltages0 >= UINT16_MAX:
        return None
    return voltages0 * 0.001, (current_ca * 0.01 if current_ca >= 0 else math.nan)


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
    if f.battery_valid:
        out += fc.pack_fields(codec, mavlink.MAVLink_battery_status_message, *_battery_fields(f))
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


def _mocap(x: float, y: float, z: float, q) -> Optional[tuple]:
    """ATT_POS_MOCAP fields -> (position ENU, Euler angles), or None if unusable."""
    if not _finite(x, y, z, *q) or q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3] < 0.5:
        return None
    return frames.ned_to_enu((x, y, z)), frames.euler_from_ned(*frames.euler_from_quat(q))


def _sonar(cm: int, lo: int, hi: int, quality: int) -> tuple[float, bool]:
    return cm * 0.01, quality != SONAR_QUALITY_INVALID and lo <= cm <= hi


_HEAD = struct.Struct("<BBBBBBBHB")
_P_DIST = struct.Struct("<IHHHBBBBff4fB")
_P_MOCAP = struct.Struct("<Q4ffff21f")
_P_HIL = struct.Struct("<QfffffffffffffIB")
_P_ACT = struct.Struct("<QQ16fB")
_P_BAT = mavlink.MAVLink_battery_status_message.unpacker   # wire order: consumed, energy, temp, V[10], I, ...
_CRC_EXTRA = {mavlink.MAVLINK_MSG_ID_DISTANCE_SENSOR: bytes((mavlink.MAVLink_distance_sensor_message.crc_extra,)),
              mavlink.MAVLINK_MSG_ID_ATT_POS_MOCAP: bytes((mavlink.MAVLink_att_pos_mocap_message.crc_extra,)),
              mavlink.MAVLINK_MSG_ID_HIL_SENSOR: bytes((mavlink.MAVLink_hil_sensor_message.crc_extra,)),
              mavlink.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS:
                  bytes((mavlink.MAVLink_hil_actuator_controls_message.crc_extra,)),
              mavlink.MAVLINK_MSG_ID_BATTERY_STATUS:
                  bytes((mavlink.MAVLink_battery_status_message.crc_extra,))}


def _payload(buf: bytes, pos: int, msgid: int, size: int) -> Optional[tuple[bytes, int, int]]:
    """(zero-padded payload, next position, source system) of a plain MAVLink 2 frame with
    id ``msgid`` at ``pos``, or None."""
    if len(buf) - pos < 12 or buf[pos] != 0xFD or buf[pos + 2] != 0:
        return None
    mlen = buf[pos + 1]
    if mlen > size or (buf[pos + 7] | (buf[pos + 8] << 8) | (buf[pos + 9] << 16)) != msgid:
        return None
    end = pos + 12 + mlen
    if end > len(buf):
        return None
    if _crc(_CRC_EXTRA[msgid], _crc(buf[pos + 1:end - 2], 0xFFFF)) != buf[end - 2] | (buf[end - 1] << 8):
        return None
    pl = buf[pos + 10:end - 2]
    return (pl + bytes(size - mlen) if mlen < size else pl), end, buf[pos + 5]


def decode_sensor_datagram(buf: bytes, sysid: Optional[int] = None) -> Optional[SensorFrame]:
    """The 200 Hz fast path: a buffer holding exactly one sensor frame as sent by
    ``encode_sensor_frame`` (DISTANCE_SENSOR, optional ATT_POS_MOCAP, optional
    BATTERY_STATUS, HIL_SENSOR) ->
    SensorFrame, with the checks of SensorFrameAssembler. None for anything else --
    the caller then parses the bytes generically."""
    r = _payload(buf, 0, mavlink.MAVLINK_MSG_ID_DISTANCE_SENSOR, _P_DIST.size)
    if r is None:
        return None
    dist, pos, src = r
    if sysid is not None and src != sysid:
        return None
    d = _P_DIST.unpack(dist)
    mocap = None
    r = _payload(buf, pos, mavlink.MAVLINK_MSG_ID_ATT_POS_MOCAP, _P_MOCAP.size)
    if r is not None:
        m = _P_MOCAP.unpack(r[0])
        pos = r[1]
        mocap = (m[0], _mocap(m[5], m[6], m[7], m[1:5]))
    battery = None
    r = _payload(buf, pos, mavlink.MAVLINK_MSG_ID_BATTERY_STATUS, _P_BAT.size)
    if r is not None:
        b = _P_BAT.unpack(r[0])
        pos = r[1]
        battery = _battery_reading(b[3], b[13])
    r = _payload(buf, pos, mavlink.MAVLINK_MSG_ID_HIL_SENSOR, _P_HIL.size)
    if r is None or r[1] != len(buf):
        return None
    h = _P_HIL.unpack(r[0])
    if not _finite(*h[1:10]):
        return None
    t = h[0]
    a, g, mg = h[1:4], h[4:7], h[7:10]
    f = SensorFrame(time_usec=t, accel=(a[0], -a[1], -a[2]), gyro=(g[0], -g[1], -g[2]),
                    mag=(mg[0], -mg[1], -mg[2]))
    if d[0] == t // 1000:
        f.sonar_m, f.sonar_valid = _sonar(d[3], d[1], d[2], d[14])
    if mocap is not None and mocap[0] == t and mocap[1] is not None:
        f.mocap_p, f.mocap_euler = mocap[1]
        f.mocap_valid = True
    if battery is not None:
        f.battery_v, f.battery_a = battery
    return f


def decode_actuator_datagram(buf: bytes) -> Optional[tuple[int, ActuatorFrame]]:
    """Fast path for one HIL_ACTUATOR_CONTROLS datagram: (source system, ActuatorFrame), or
    None if the buffer is anything else (or carries non-finite PWM)."""
    r = _payload(buf, 0, mavlink.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS, _P_ACT.size)
    if r is None or r[1] != len(buf):
        return None
    v = _P_ACT.unpack(r[0])
    pwm = v[2:6]
    if not _finite(*pwm):
        return None
    return r[2], ActuatorFrame(v[0], pwm, bool(v[18] & mavlink.MAV_MODE_FLAG_SAFETY_ARMED))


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
        self._battery: Optional[tuple[float, float]] = None
        self.rejected = 0

    def add(self, msg) -> Optional[SensorFrame]:
        mid = msg.get_msgId()
        if mid == mavlink.MAVLINK_MSG_ID_DISTANCE_SENSOR:
            self._sonar = (msg.time_boot_ms,) + _sonar(msg.current_distance, msg.min_distance,
                                                        msg.max_distance, msg.signal_quality)
        elif mid == mavlink.MAVLINK_MSG_ID_ATT_POS_MOCAP:
            m = _mocap(msg.x, msg.y, msg.z, msg.q)
            if m is None:
                self.rejected += 1
                self._mocap = None
                return None
            self._mocap = (msg.time_usec,) + m
        elif mid == mavlink.MAVLINK_MSG_ID_BATTERY_STATUS:
            self._battery = _battery_reading(msg.voltages[0], msg.current_battery)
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
            if self._battery is not None:
                f.battery_v, f.battery_a = self._battery
            self._sonar = self._mocap = self._battery = None
            return f
        return None

"""Telemetry messages a vehicle streams to ground stations, built from its state.

All conversions to NED/FRD go through protocol.frames; times are sensor time
(``time_boot_ms`` = milliseconds of sim/sensor time since the DAQ started).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink

from onboard.commander import Commander
from onboard.vehicle import FrameRecord
from protocol import frames
from protocol.modes import FlightMode

VERSION = (0, 1, 0)
FLIGHT_SW_VERSION = (VERSION[0] << 24) | (VERSION[1] << 16) | (VERSION[2] << 8) | 0xFF  # PX4 style



CAPABILITIES = (mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
                | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
                | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY)

S = mavlink  # brevity below
SENSORS = (S.MAV_SYS_STATUS_SENSOR_3D_GYRO | S.MAV_SYS_STATUS_SENSOR_3D_ACCEL
           | S.MAV_SYS_STATUS_SENSOR_3D_MAG | S.MAV_SYS_STATUS_SENSOR_LASER_POSITION
           | S.MAV_SYS_STATUS_SENSOR_VISION_POSITION | S.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
           | S.MAV_SYS_STATUS_SENSOR_YAW_POSITION | S.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
           | S.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL | S.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
           | S.MAV_SYS_STATUS_AHRS | S.MAV_SYS_STATUS_PREARM_CHECK)


@dataclass
class Home:
    lat_deg: float = 43.4723
    lon_deg: float = -80.5449
    alt_m: float = 330.0        # AMSL of the local origin (the floor)


def time_boot_ms(rec: FrameRecord) -> int:
    return (rec.frame.time_usec // 1000) & 0xFFFFFFFF


def heartbeat(cmd: Commander, daq_ok: bool,
              mav_type: int = mavlink.MAV_TYPE_QUADROTOR) -> mavlink.MAVLink_heartbeat_message:
    base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    if cmd.armed:
        base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    main = cmd.mode.value[0]
    if main in (3, 4, 6):
        base |= mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
    if main == 4:
        base |= mavlink.MAV_MODE_FLAG_AUTO_ENABLED
    if not daq_ok:
        state = mavlink.MAV_STATE_CRITICAL
    elif cmd.armed:
        state = mavlink.MAV_STATE_ACTIVE
    else:
        state = mavlink.MAV_STATE_STANDBY
    return mavlink.MAVLink_heartbeat_message(mav_type, mavlink.MAV_AUTOPILOT_PX4,
                                             base, cmd.mode.custom_mode, state, 3)


def sys_status(rec: FrameRecord | None, daq_ok: bool, errors_comm: int, battery_mv: int = 12000,
               battery_pct: int = -1, signing_rejected: int = 0) -> mavlink.MAVLink_sys_status_message:
    """``errors_comm``: malformed frames on the ground-station links; ``signing_rejected``
    goes out as ``errors_count1``: frames refused by MAVLink signing (docs/security.md)."""
    healthy = SENSORS
    if rec is None or not daq_ok:
        healthy = 0
    else:
        f = rec.frame
        if not f.sonar_valid:
            healthy &= ~S.MAV_SYS_STATUS_SENSOR_LASER_POSITION
        if not f.mocap_valid:
            healthy &= ~(S.MAV_SYS_STATUS_SENSOR_VISION_POSITION | S.MAV_SYS_STATUS_PREARM_CHECK)
    return mavlink.MAVLink_sys_status_message(SENSORS, SENSORS, healthy, 0, battery_mv, -1,
                                              battery_pct, 0, min(errors_comm, 65535),
                                              min(signing_rejected, 65535), 0, 0, 0)


def attitude(rec: FrameRecord) -> mavlink.MAVLink_attitude_message:
    r, p, y = frames.euler_to_ned(*rec.est.euler)
    gx, gy, gz = frames.flu_to_frd(rec.frame.gyro)  # body rates, FRD
    return mavlink.MAVLink_attitude_message(time_boot_ms(rec), r, p, y, gx, gy, gz)


def local_position(rec: FrameRecord) -> mavlink.MAVLink_local_position_ned_message:
    n, e, d = frames.enu_to_ned(rec.est.p)
    vn, ve, vd = frames.enu_to_ned(rec.est.v)
    return mavlink.MAVLink_local_position_ned_message(time_boot_ms(rec), n, e, d, vn, ve, vd)


def global_position(rec: FrameRecord, home: Home) -> mavlink.MAVLink_global_position_int_message:
    lat, lon, alt = frames.enu_to_geodetic(rec.est.p, home.lat_deg, home.lon_deg, home.alt_m)
    vn, ve, vd = frames.enu_to_ned(rec.est.v)
    yaw = frames.euler_to_ned(*rec.est.euler)[2]
    hdg = int(round(math.degrees(yaw) * 100)) % 36000
    clamp16 = lambda v: max(-32768, min(32767, int(round(v * 100))))
    return mavlink.MAVLink_global_position_int_message(
        time_boot_ms(rec), int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)),
        int(round(rec.est.p[2] * 1000)), clamp16(vn), clamp16(ve), clamp16(vd), hdg)


def home_position(home: Home, time_usec: int) -> mavlink.MAVLink_home_position_message:
    return mavlink.MAVLink_home_position_message(
        int(round(home.lat_deg * 1e7)), int(round(home.lon_deg * 1e7)), int(round(home.alt_m * 1000)),
        0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, time_usec)


def extended_sys_state(cmd: Commander) -> mavlink.MAVLink_extended_sys_state_message:
    return mavlink.MAVLink_extended_sys_state_message(mavlink.MAV_VTOL_STATE_MC, cmd.landed_state)


def vfr_hud(rec: FrameRecord) -> mavlink.MAVLink_vfr_hud_message:
    v = rec.est.v
    yaw = frames.euler_to_ned(*rec.est.euler)[2]
    thr = int(round(100 * sum(rec.pwm) / 4 / 0.1))
    return mavlink.MAVLink_vfr_hud_message(0.0, math.hypot(v[0], v[1]),
                                           int(round(math.degrees(yaw))) % 360, thr, rec.est.p[2], v[2])


def position_target(rec: FrameRecord) -> mavlink.MAVLink_position_target_local_ned_message:
    n, e, d = frames.enu_to_ned(rec.ref.p)
    vn, ve, vd = frames.enu_to_ned(rec.ref.v)
    an, ae, ad = frames.enu_to_ned(rec.ref.a)
    yaw = frames.euler_to_ned(0.0, 0.0, rec.ref.psi)[2]
    return mavlink.MAVLink_position_target_local_ned_message(
        time_boot_ms(rec), mavlink.MAV_FRAME_LOCAL_NED, mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE,
        n, e, d, vn, ve, vd, an, ae, ad, yaw, 0.0)


def mission_current(cmd: Commander) -> mavlink.MAVLink_mission_current_message:
    nav = cmd.nav
    total = len(nav.mission)
    if total == 0:
        state = mavlink.MISSION_STATE_NO_MISSION
    elif nav.current >= total or (nav.task == "hold" and nav.current == total):
        state = mavlink.MISSION_STATE_COMPLETE
    elif cmd.mode == FlightMode.AUTO_MISSION and cmd.armed:
        state = mavlink.MISSION_STATE_ACTIVE
    else:
        state = mavlink.MISSION_STATE_NOT_STARTED
    seq = min(nav.current, max(total - 1, 0))
    return mavlink.MAVLink_mission_current_message(seq, total, state,
                                                   1 if cmd.mode == FlightMode.AUTO_MISSION else 0)


def autopilot_version(sysid: int) -> mavlink.MAVLink_autopilot_version_message:
    return mavlink.MAVLink_autopilot_version_message(
        CAPABILITIES, FLIGHT_SW_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0x1209, 0x5851,
        0x51BA11_0000 + sysid, [0] * 18)


def protocol_version() -> mavlink.MAVLink_protocol_version_message:
    return mavlink.MAVLink_protocol_version_message(200, 100, 200, [0] * 8, [0] * 8)


def statustext(severity: int, text: str) -> mavlink.MAVLink_statustext_message:
    return mavlink.MAVLink_statustext_message(severity, text.encode()[:50])


def battery_fields(monitor) -> tuple[int, int, int]:
    """(voltage mV, current cA, remaining %) for SYS_STATUS from an
    onboard.battery.BatteryMonitor; UINT16_MAX / -1 / -1 where unknown (MAVLink's values)."""
    if monitor is None or monitor.remaining is None:
        return 65535, -1, -1
    mv = max(0, min(65534, int(round(monitor.voltage * 1000.0))))
    ca = int(round(monitor.current * 100.0)) if math.isfinite(monitor.current) else -1
    return mv, max(-1, min(32767, ca)), max(0, min(100, int(round(100.0 * monitor.remaining))))


def battery_status(monitor) -> mavlink.MAVLink_battery_status_message:
    """BATTERY_STATUS of the flight pack (id 0): voltage in cell 0 (others UINT16_MAX),
    current, the estimated remaining charge; consumed charge and energy unknown (-1)."""
    mv, ca, pct = battery_fields(monitor)
    return mavlink.MAVLink_battery_status_message(
        0, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO, 32767, [mv] + [65535] * 9,
        ca, -1, -1, pct)

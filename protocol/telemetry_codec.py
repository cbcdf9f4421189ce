"""The fast codec for the messages a vehicle streams many times a second (and TIMESYNC,
the lockstep flush), shared by the vehicle, the ground station and the sitl's clock."""

from pymavlink.dialects.v20 import common as mavlink

from protocol.fastcodec import FastCodec

TELEMETRY_FAST_CODEC = FastCodec([
    mavlink.MAVLink_heartbeat_message,
    mavlink.MAVLink_attitude_message,
    mavlink.MAVLink_local_position_ned_message,
    mavlink.MAVLink_global_position_int_message,
    mavlink.MAVLink_position_target_local_ned_message,
    mavlink.MAVLink_timesync_message,
    mavlink.MAVLink_vfr_hud_message,
    mavlink.MAVLink_extended_sys_state_message,
    mavlink.MAVLink_sys_status_message,
    mavlink.MAVLink_mission_current_message,
    mavlink.MAVLink_set_position_target_local_ned_message,
])

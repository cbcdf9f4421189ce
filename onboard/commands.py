"""COMMAND_LONG / COMMAND_INT handling: validate, act through the Commander, answer.

``handle_command`` returns the MAV_RESULT for the COMMAND_ACK, the reason (logged and,
when refused, sent as STATUSTEXT), and any messages the command asked for
(e.g. AUTOPILOT_VERSION). A refused or malformed command changes nothing.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Callable

from pymavlink.dialects.v20 import common as mavlink

from onboard.commander import ACCEPTED, DENIED, UNSUPPORTED, Commander, takeoff_altitude
from onboard.control.base import Estimate
from protocol import frames
from protocol.modes import FlightMode

log = logging.getLogger("onboard.commands")

M = mavlink
FORCE_MAGIC = 21196   # MAV_CMD_COMPONENT_ARM_DISARM param2: force


@dataclass
class CommandOutcome:
    result: int
    reason: str
    replies: list = field(default_factory=list)


@dataclass
class CommandContext:
    """What command handling needs besides the commander."""

    commander: Commander
    est: Callable[[], Estimate]
    home_alt_amsl: Callable[[], float]
    takeoff_alt_rel: Callable[[], float]
    message_factory: Callable[[int], object | None]        # REQUEST_MESSAGE -> message or None
    set_interval: Callable[[int, float], bool]              # SET_MESSAGE_INTERVAL
    set_speed: Callable[[float], bool]                      # DO_CHANGE_SPEED
    home_geodetic: Callable[[], tuple] | None = None        # (lat, lon, alt AMSL) of the ENU origin


GLOBAL_AMSL_FRAMES = (M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_INT)
GLOBAL_RELATIVE_FRAMES = (M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)


def _finite(*xs: float) -> bool:
    return all(math.isfinite(x) for x in xs)


def _reposition(ctx: CommandContext, est: Estimate, p: list[float], frame: int) -> CommandOutcome:
    """MAV_CMD_DO_REPOSITION as PX4 reads it (MAVSDK's Action.goto_location sends it as
    COMMAND_INT, GLOBAL_INT, param2 = CHANGE_MODE, after switching to Hold): param1 ground
    speed (< 0: default), param4 yaw in *radians* (NaN: keep), lat/lon (NaN: here), alt (NaN:
    keep; AMSL, or over home in a RELATIVE_ALT frame)."""
    c = ctx.commander
    if ctx.home_geodetic is None:
        return CommandOutcome(UNSUPPORTED, "reposition: no geodetic home")
    if frame not in GLOBAL_AMSL_FRAMES + GLOBAL_RELATIVE_FRAMES:
        return CommandOutcome(DENIED, f"reposition: frame {frame} not supported (use a global frame)")
    flags = int(p[1]) if _finite(p[1]) else 0
    # PX4 moves the vehicle only in Hold; the CHANGE_MODE flag switches there first
    if not flags & M.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE and c.mode != FlightMode.AUTO_LOITER:
        return CommandOutcome(DENIED, "reposition: not in Hold and param2 lacks CHANGE_MODE")
    lat, lon, alt = p[4], p[5], p[6]
    if any(math.isinf(v) for v in (lat, lon, alt)) or (math.isnan(lat) != math.isnan(lon)):
        return CommandOutcome(DENIED, "reposition: infinite coordinates or only one of lat/lon")
    if not math.isnan(lat) and not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
        return CommandOutcome(DENIED, f"reposition: lat/lon {lat:g}, {lon:g} out of range")
    h_lat, h_lon, h_alt = ctx.home_geodetic()
    here = c.nav._ref_pos(est)  # where the reference is now (NaN components mean "keep")
    if math.isnan(lat):
        e, n = here[0], here[1]
    else:
        e, n, _ = frames.geodetic_to_enu(lat, lon, h_alt, h_lat, h_lon, h_alt)
    if math.hypot(e, n) > REPOSITION_MAX_M:
        return CommandOutcome(DENIED, f"reposition: target {math.hypot(e, n):.0f} m from home, "
                                      f"more than {REPOSITION_MAX_M:g} m")
    if math.isnan(alt):
        u = here[2]
    else:
        u = alt - h_alt if frame in GLOBAL_AMSL_FRAMES else c.nav.home[2] + alt
    speed = p[0] if _finite(p[0]) and 0.05 <= p[0] <= 20.0 else None
    psi = frames.euler_from_ned(0.0, 0.0, p[3])[2] if _finite(p[3]) else None
    return CommandOutcome(*c.reposition(est, (e, n, u), speed, psi))


REPOSITION_MAX_M = 1000.0


def handle_command(ctx: CommandContext, command: int, p: list[float],
                   frame: int = M.MAV_FRAME_GLOBAL) -> CommandOutcome:
    """Dispatch one command; ``p`` = param1..param7 (COMMAND_INT x/y already scaled, unset
    x/y as NaN); ``frame``: COMMAND_INT's frame (COMMAND_LONG positions are GLOBAL, AMSL)."""
    c = ctx.commander
    est = ctx.est()
    try:
        if command == M.MAV_CMD_COMPONENT_ARM_DISARM:
            if not _finite(p[0]) or p[0] not in (0.0, 1.0):
                return CommandOutcome(DENIED, f"arm/disarm: param1 must be 0 or 1, got {p[0]!r}")
            if p[0] == 1.0:
                r, why = c.arm(est)
            else:
                r, why = c.disarm(est, force=p[1] == FORCE_MAGIC)
            return CommandOutcome(r, why)
        if command == M.MAV_CMD_NAV_TAKEOFF:
            alt = takeoff_altitude(p[6], ctx.home_alt_amsl(), ctx.takeoff_alt_rel())
            return CommandOutcome(*c.takeoff(est, alt))
        if command == M.MAV_CMD_NAV_LAND:
            return CommandOutcome(*c.land(est))
        if command == M.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return CommandOutcome(*c.rtl(est))
        if command == M.MAV_CMD_MISSION_START:
            return CommandOutcome(*c.mission_start(est))
        if command == M.MAV_CMD_DO_SET_MODE:
            if not _finite(p[0], p[1], p[2]):
                return CommandOutcome(DENIED, "set mode: non-finite mode parameters")
            if not int(p[0]) & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return CommandOutcome(UNSUPPORTED, "set mode: only PX4 custom modes are supported")
            try:
                mode = FlightMode.from_main_sub(int(p[1]), int(p[2]))
            except ValueError as exc:
                return CommandOutcome(UNSUPPORTED, f"set mode: {exc}")
            return CommandOutcome(*c.set_mode(mode, est))
        if command == M.MAV_CMD_DO_REPOSITION:
            return _reposition(ctx, est, p, frame)
        if command == M.MAV_CMD_DO_CHANGE_SPEED:
            if not _finite(p[1]) or not 0.05 <= p[1] <= 20.0:
                return CommandOutcome(DENIED, f"change speed: {p[1]!r} m/s outside [0.05, 20]")
            ctx.set_speed(p[1])
            return CommandOutcome(ACCEPTED, f"speed {p[1]:g} m/s")
        if command == M.MAV_CMD_REQUEST_MESSAGE:
            if not _finite(p[0]) or not 0 <= p[0] < 1 << 24:
                return CommandOutcome(DENIED, f"request message: bad message id {p[0]!r}")
            msg = ctx.message_factory(int(p[0]))
            if msg is None:
                return CommandOutcome(UNSUPPORTED, f"request message: {int(p[0])} not available")
            return CommandOutcome(ACCEPTED, "sent", [msg])
        if command == M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            return CommandOutcome(ACCEPTED, "sent", [ctx.message_factory(M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)])
        if command == M.MAV_CMD_REQUEST_PROTOCOL_VERSION:
            msg = ctx.message_factory(300)  # PROTOCOL_VERSION; None if the dialect lacks it
            if msg is None:
                return CommandOutcome(UNSUPPORTED, "protocol version: PROTOCOL_VERSION not available")
            return CommandOutcome(ACCEPTED, "sent", [msg])
        if command == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            if not _finite(p[0], p[1]) or not 0 <= p[0] < 1 << 24:
                return CommandOutcome(DENIED, "set message interval: non-finite or bad message id")
            if int(p[0]) == M.MAVLINK_MSG_ID_HEARTBEAT:
                # the liveness signal every ground station watches: nobody may slow or stop it
                return CommandOutcome(DENIED, "set message interval: the HEARTBEAT interval is fixed at 1 s")
            if not ctx.set_interval(int(p[0]), p[1]):
                return CommandOutcome(DENIED, f"set message interval: message {int(p[0])} is not streamed")
            return CommandOutcome(ACCEPTED, "interval set")
    except Exception as exc:  # a bug must not take the vehicle down; refuse the command
        log.exception("command %d failed", command)
        return CommandOutcome(M.MAV_RESULT_FAILED, f"command {command} failed: {exc}")
    return CommandOutcome(UNSUPPORTED, f"command {command} not supported")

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


def _finite(*xs: float) -> bool:
    return all(math.isfinite(x) for x in xs)


def handle_command(ctx: CommandContext, command: int, p: list[float]) -> CommandOutcome:
    """Dispatch one command; ``p`` = param1..param7 (COMMAND_INT x/y already scaled)."""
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
            return CommandOutcome(ACCEPTED, "sent", [ctx.message_factory(M.MAVLINK_MSG_ID_PROTOCOL_VERSION)])
        if command == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            if not _finite(p[0], p[1]) or not 0 <= p[0] < 1 << 24:
                return CommandOutcome(DENIED, "set message interval: non-finite or bad message id")
            if not ctx.set_interval(int(p[0]), p[1]):
                return CommandOutcome(DENIED, f"set message interval: message {int(p[0])} is not streamed")
            return CommandOutcome(ACCEPTED, "interval set")
    except Exception as exc:  # a bug must not take the vehicle down; refuse the command
        log.exception("command %d failed", command)
        return CommandOutcome(M.MAV_RESULT_FAILED, f"command {command} failed: {exc}")
    return CommandOutcome(UNSUPPORTED, f"command {command} not supported")

"""Mission items as uploaded (protocol.mission.MissionItem, MAVLink frames) -> the
navigator's NavItem (local ENU, SI units)."""

from __future__ import annotations

import math

from onboard.navigator import (CMD_CHANGE_SPEED, CMD_DELAY, CMD_LAND, CMD_LOITER_TIME, CMD_RTL,
                               CMD_TAKEOFF, CMD_WAYPOINT, NavItem)
from onboard.telemetry import Home
from protocol.frames import euler_from_ned
from protocol.mission import MissionItem, local_enu


def nav_items(items: list[MissionItem], home: Home) -> list[NavItem]:
    out = []
    for it in items:
        n = NavItem(seq=it.seq, command=it.command)
        if it.command in (CMD_WAYPOINT, CMD_LOITER_TIME, CMD_LAND, CMD_TAKEOFF):
            e, nn, u = local_enu(it, home.lat_deg, home.lon_deg, home.alt_m)
            if math.isnan(e) or math.isnan(nn):
                # "here": keep the altitude if one is given (takeoff), else fly nothing sideways
                n.position = None if math.isnan(u) else (math.nan, math.nan, u)
            else:
                n.position = (e, nn, u if not math.isnan(u) else 0.0)
            if it.command in (CMD_WAYPOINT, CMD_LOITER_TIME):
                n.hold_s = max(0.0, it.param1) if math.isfinite(it.param1) else 0.0
            if it.command == CMD_WAYPOINT:
                n.acceptance_m = it.param2 if math.isfinite(it.param2) and it.param2 > 0 else 0.0
            if it.command in (CMD_WAYPOINT, CMD_TAKEOFF, CMD_LAND) and math.isfinite(it.param4):
                n.yaw_rad = euler_from_ned(0.0, 0.0, math.radians(it.param4))[2]
        elif it.command == CMD_DELAY:
            n.hold_s = max(0.0, it.param1) if math.isfinite(it.param1) else 0.0
        elif it.command == CMD_CHANGE_SPEED:
            n.speed_mps = it.param2 if math.isfinite(it.param2) and it.param2 > 0 else 0.0
        elif it.command != CMD_RTL:
            continue  # validated away by the mission server; never fly the unknown
        out.append(n)
    return out

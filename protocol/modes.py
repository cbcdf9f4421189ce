"""PX4 flight modes as MAVLink custom modes, so QGroundControl and MAVSDK decode them.

HEARTBEAT.custom_mode = (sub_mode << 24) | (main_mode << 16), with
base_mode = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED (| SAFETY_ARMED when armed), and
autopilot = MAV_AUTOPILOT_PX4. Only the modes this stack implements are listed.
"""

from __future__ import annotations

from enum import Enum


class FlightMode(Enum):
    """(main mode, sub mode) pairs of PX4's px4_custom_mode."""

    POSCTL = (3, 0)          # position hold (no sticks in this stack: holds where it is)
    OFFBOARD = (6, 0)        # follow SET_POSITION_TARGET_LOCAL_NED (formation supervisor)
    AUTO_READY = (4, 1)
    AUTO_TAKEOFF = (4, 2)
    AUTO_LOITER = (4, 3)     # "Hold"
    AUTO_MISSION = (4, 4)
    AUTO_RTL = (4, 5)
    AUTO_LAND = (4, 6)

    @property
    def custom_mode(self) -> int:
        main, sub = self.value
        return (sub << 24) | (main << 16)

    @classmethod
    def from_custom_mode(cls, custom_mode: int) -> "FlightMode":
        main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
        return cls.from_main_sub(main, sub)

    @classmethod
    def from_main_sub(cls, main: int, sub: int) -> "FlightMode":
        for m in cls:
            mm, ms = m.value
            if mm == main and (ms == sub or mm != 4):  # only AUTO has sub modes
                return m
        raise ValueError(f"unsupported PX4 mode main={main} sub={sub}")

    @property
    def label(self) -> str:
        return {"POSCTL": "Position", "OFFBOARD": "Offboard", "AUTO_READY": "Ready",
                "AUTO_TAKEOFF": "Takeoff", "AUTO_LOITER": "Hold", "AUTO_MISSION": "Mission",
                "AUTO_RTL": "Return", "AUTO_LAND": "Land"}[self.name]


MODE_BY_NAME = {m.name.lower(): m for m in FlightMode} | {m.label.lower(): m for m in FlightMode}

"""The commander: arming state, flight mode and landed state (PX4's commander, in small).

Pure logic, no I/O. Every request returns ``(MAV_RESULT, reason)`` so the MAVLink
endpoint can answer COMMAND_ACK and log a line naming the problem; a refused
request changes nothing.

Failsafes (onboard/failsafe.py) decide, the commander acts: ``apply_failsafe`` switches
mode and navigator task, and queues the failsafe's text in ``alerts`` (severity, text)
for STATUSTEXT. A ground station's request after a failsafe takes over from it, but
while the vehicle descends without a position (mocap lost) only Land and disarm are
accepted.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Optional

from pymavlink.dialects.v20 import common as mavlink

from onboard.control.base import Estimate, Reference
from onboard.navigator import Navigator
from protocol.modes import FlightMode

log = logging.getLogger("onboard.commander")

ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
DENIED = mavlink.MAV_RESULT_DENIED
TEMP_REJECTED = mavlink.MAV_RESULT_TEMPORARILY_REJECTED
UNSUPPORTED = mavlink.MAV_RESULT_UNSUPPORTED

Result = tuple[int, str]


@dataclass
class CommanderParams:
    disarm_prearm_s: float = 10.0       # COM_DISARM_PRFLT: armed on the ground without taking off
    offboard_loss_s: float = 1.0        # COM_OF_LOSS_T: offboard setpoints stale -> Hold
    max_takeoff_alt_m: float = 50.0


class Commander:
    def __init__(self, nav: Navigator, params: CommanderParams = CommanderParams()):
        self.nav = nav
        self.params = params
        self.armed = False
        self.mode = FlightMode.AUTO_LOITER
        self.sensors_ok = False
        self.armed_at: Optional[float] = None
        self.offboard_t: Optional[float] = None     # sensor time of the last valid setpoint
        self.events: list[str] = []                 # human-readable, for STATUSTEXT and logs
        self.alerts: list[tuple[int, str]] = []     # (MAV_SEVERITY, text): failsafes, for STATUSTEXT
        self.failsafe = None                        # onboard.failsafe.Failsafe, wired by the pipeline

    # -- derived state -----------------------------------------------------------------
    @property
    def motors_active(self) -> bool:
        """Armed and flying a task (otherwise motors idle or off)."""
        return self.armed and self.nav.task != "idle"

    @property
    def landed_state(self) -> int:
        if not self.armed or self.nav.task == "idle" or self.nav.landed:
            return mavlink.MAV_LANDED_STATE_ON_GROUND
        if self.nav.task in ("takeoff", "mission_takeoff"):
            return mavlink.MAV_LANDED_STATE_TAKEOFF
        if self.nav.task in ("land", "rtl") and self.nav.segment is not None \
                and getattr(self.nav.segment, "p1", (0, 0, 1))[2] < self.nav.home[2]:
            return mavlink.MAV_LANDED_STATE_LANDING
        if self.nav.task == "descend":
            return mavlink.MAV_LANDED_STATE_LANDING
        return mavlink.MAV_LANDED_STATE_IN_AIR

    def _note(self, text: str) -> None:
        log.info("%s", text)
        self.events.append(text)

    def _alert(self, severity: int, text: str) -> None:
        (log.warning if severity <= mavlink.MAV_SEVERITY_WARNING else log.info)("%s", text)
        self.alerts.append((severity, text))

    def _user(self, what: str) -> Optional[Result]:
        """A ground station's request: refused while descending without a position;
        otherwise it takes over from any failsafe in force."""
        fs = self.failsafe
        if fs is None:
            return None
        if fs.descending_blind:
            return DENIED, f"{what} refused: no position (mocap lost), descending"
        fs.user_override()
        return None

    # -- failsafes -----------------------------------------------------------------------------
    def apply_failsafe(self, action, est: Estimate) -> None:
        """Carry out one ``onboard.failsafe.FailsafeAction`` (already arbitrated)."""
        self._alert(action.severity, action.text)
        kind = action.action
        if not self.armed or kind in ("info", "warn", "reset"):
            return
        if kind == "descend":
            if self.nav.landed or self.nav.task == "idle":
                return
            self.mode = FlightMode.AUTO_LAND
            rate = self.failsafe.params.descent_mps if self.failsafe is not None else 0.3
            self.nav.start_descend(est, rate)
            return
        if self.nav.landed or self.nav.task == "idle" or self.nav.task == "descend":
            return
        if kind == "hold":
            self.mode = FlightMode.AUTO_LOITER
            self.nav.start_hold_here(est)
        elif kind == "rtl":
            self.mode = FlightMode.AUTO_RTL
            self.nav.start_rtl(est, alt=action.alt)
        elif kind == "land":
            if self.nav.task != "land":
                self.mode = FlightMode.AUTO_LAND
                # after a DAQ gap the old reference means nothing: descend from where it is
                self.nav.start_land(est, from_estimate=action.source == "daq")

    # -- requests --------------------------------------------------------------------------
    def arm(self, est: Estimate) -> Result:
        if self.armed:
            return ACCEPTED, "already armed"
        if not self.sensors_ok:
            return TEMP_REJECTED, "arming refused: DAQ sensor frames not healthy"
        why = self.failsafe.arming_problem() if self.failsafe is not None else None
        if why is not None:
            return DENIED, why
        self.armed = True
        self.armed_at = est.t
        self.nav.task = "idle"
        self.nav.landed = True
        self._note("armed")
        return ACCEPTED, "armed"

    def disarm(self, est: Estimate, force: bool = False) -> Result:
        if not self.armed:
            return ACCEPTED, "already disarmed"
        if self.nav.task != "idle" and not self.nav.landed and not force:
            return DENIED, "disarm refused: vehicle is flying (use force, param2=21196)"
        self._disarm("disarmed" + (" (forced)" if force else ""))
        return ACCEPTED, "disarmed"

    def _disarm(self, why: str) -> None:
        self.armed = False
        self.armed_at = None
        self.nav.task = "idle"
        self.nav.segment = None
        self.nav.landed = True
        self.mode = FlightMode.AUTO_LOITER
        if self.failsafe is not None:
            self.failsafe.disarmed()
        self._note(why)

    def takeoff(self, est: Estimate, alt_rel: Optional[float]) -> Result:
        if alt_rel is not None and not (0.2 <= alt_rel <= self.params.max_takeoff_alt_m):
            return DENIED, f"takeoff refused: altitude {alt_rel:.2f} m outside [0.2, {self.params.max_takeoff_alt_m:g}] m"
        if not self.armed:
            return DENIED, "takeoff refused: not armed"
        if not self.nav.landed:
            return DENIED, "takeoff refused: already flying"
        if self.failsafe is not None and not self.failsafe.position_ok:
            return TEMP_REJECTED, "takeoff refused: no position (mocap)"
        self.mode = FlightMode.AUTO_TAKEOFF
        self.nav.start_takeoff(est, alt_rel)
        self._note(f"takeoff to {self.nav.hold_p[2]:.2f} m")
        return ACCEPTED, "taking off"

    def land(self, est: Estimate) -> Result:
        if not self.armed or self.nav.landed:
            return DENIED, "land refused: not flying"
        if self.nav.task == "descend":
            return ACCEPTED, "descending (no position)"
        if (r := self._user("land")) is not None:
            return r
        self.mode = FlightMode.AUTO_LAND
        self.nav.start_land(est)
        self._note("landing")
        return ACCEPTED, "landing"

    def rtl(self, est: Estimate) -> Result:
        if not self.armed or self.nav.landed:
            return DENIED, "return refused: not flying"
        if (r := self._user("return")) is not None:
            return r
        self.mode = FlightMode.AUTO_RTL
        self.nav.start_rtl(est)
        self._note("returning to launch")
        return ACCEPTED, "returning"

    def mission_start(self, est: Estimate) -> Result:
        if not self.nav.mission:
            return DENIED, "mission start refused: no mission uploaded"
        if not self.armed:
            return DENIED, "mission start refused: not armed"
        if (r := self._user("mission start")) is not None:
            return r
        if self.failsafe is not None and not self.failsafe.position_ok:
            return TEMP_REJECTED, "mission start refused: no position (mocap)"
        self.mode = FlightMode.AUTO_MISSION
        self.nav.start_mission(est)
        self._note(f"mission started at item {self.nav.current}")
        return ACCEPTED, "mission started"

    def reposition(self, est: Estimate, target: tuple[float, float, float], speed: Optional[float] = None,
                   psi: Optional[float] = None) -> Result:
        """DO_REPOSITION (MAVSDK's Action.goto_location): Hold mode, fly to ``target`` (ENU)."""
        if not self.armed or self.nav.landed:
            return DENIED, "reposition refused: not flying"
        alt = target[2] - self.nav.home[2]
        if not 0.2 <= alt <= self.params.max_takeoff_alt_m:
            return DENIED, (f"reposition refused: altitude {alt:.2f} m over home outside "
                            f"[0.2, {self.params.max_takeoff_alt_m:g}] m")
        if (r := self._user("reposition")) is not None:
            return r
        self.mode = FlightMode.AUTO_LOITER
        self.nav.start_goto(est, target, speed, psi)
        self._note(f"going to ({target[0]:.2f}, {target[1]:.2f}, {target[2]:.2f}) m")
        return ACCEPTED, "repositioning"

    def hold(self, est: Estimate) -> Result:
        if self.armed and not self.nav.landed and (r := self._user("hold")) is not None:
            return r
        self.mode = FlightMode.AUTO_LOITER
        if self.armed and not self.nav.landed:
            self.nav.start_hold_here(est)
        return ACCEPTED, "holding"

    def set_mode(self, mode: FlightMode, est: Estimate) -> Result:
        if mode == self.mode and mode != FlightMode.AUTO_MISSION:
            return ACCEPTED, f"already in {mode.label}"
        if mode == FlightMode.AUTO_MISSION:
            if not self.armed:  # PX4 allows selecting Mission on the ground; it starts on arming
                if not self.nav.mission:
                    return DENIED, "mode Mission refused: no mission uploaded"
                self.mode = mode
                return ACCEPTED, "mission selected"
            return self.mission_start(est)
        if mode in (FlightMode.AUTO_LOITER, FlightMode.POSCTL, FlightMode.AUTO_READY):
            r = self.hold(est)
            self.mode = mode
            return r
        if mode == FlightMode.AUTO_LAND:
            return self.land(est)
        if mode == FlightMode.AUTO_RTL:
            return self.rtl(est)
        if mode == FlightMode.AUTO_TAKEOFF:
            return self.takeoff(est, None)
        if mode == FlightMode.OFFBOARD:
            if self.armed and not self.nav.landed and (r := self._user("mode Offboard")) is not None:
                return r
            if self.offboard_t is None or est.t - self.offboard_t > self.params.offboard_loss_s:
                return DENIED, "mode Offboard refused: no recent SET_POSITION_TARGET_LOCAL_NED stream"
            self.mode = mode
            if self.armed:
                if self.nav.landed:
                    self.nav.landed = False
                self.nav.start_offboard()
            self._note("offboard")
            return ACCEPTED, "offboard"
        return UNSUPPORTED, f"mode {mode.label} not supported"

    def offboard_setpoint(self, est: Estimate, ref: Reference) -> None:
        self.offboard_t = est.t
        self.nav.set_offboard(ref, est.t)

    def offboard_attitude(self, est: Estimate, euler: tuple[float, float, float]) -> None:
        self.offboard_t = est.t
        self.nav.set_offboard_attitude(euler, est.t)

    # -- per frame ---------------------------------------------------------------------------
    def on_frame(self, est: Estimate, nav_events: list[tuple[str, int]]) -> None:
        """Consume this frame's navigator events, run the timeouts (all in sensor time)."""
        for kind, _seq in nav_events:
            if kind == "landed" and self.armed:
                self._disarm("landed; disarmed")
            elif kind == "mission_done" and self.mode == FlightMode.AUTO_MISSION:
                self.mode = FlightMode.AUTO_LOITER
                self._note("mission complete; holding")
            elif kind == "takeoff_done" and self.mode == FlightMode.AUTO_TAKEOFF:
                self.mode = FlightMode.AUTO_LOITER
        if self.armed and self.nav.task == "idle" and self.mode == FlightMode.AUTO_MISSION \
                and self.nav.mission:
            self.mission_start(est)
        if (self.armed and self.nav.task == "idle" and self.armed_at is not None
                and est.t - self.armed_at > self.params.disarm_prearm_s):
            self._disarm(f"auto-disarmed: no takeoff within {self.params.disarm_prearm_s:g} s")
        if (self.mode == FlightMode.OFFBOARD and self.armed
                and (self.offboard_t is None or est.t - self.offboard_t > self.params.offboard_loss_s)):
            self.mode = FlightMode.AUTO_LOITER
            self.nav.start_hold_here(est)
            self._note("offboard setpoints lost; holding")


def takeoff_altitude(param7: float, home_alt_amsl: float, default_rel: float) -> Optional[float]:
    """MAV_CMD_NAV_TAKEOFF param7 (AMSL, NaN = default) -> altitude over home, or None."""
    if not math.isfinite(param7):
        return default_rel
    return param7 - home_alt_amsl

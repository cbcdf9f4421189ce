"""The onboard mode for a small Piccolo-controlled fixed-wing UAV (Chapter 6).

The DAQ link is the autopilot's: the same sensor frames as the Qball (motion capture
or an equivalent position source, the IMU), and, in HIL_ACTUATOR_CONTROLS, the
autopilot-level commands (v_c, w_c, p_zc) of (2.26) in controls[0..2] instead of PWM.
The controller is the LQT of (6.10)-(6.20) (onboard/control/fixedwing_lqt.py) with the
reference heading (6.9).

The aircraft is always airborne (the Piccolo model has no take-off or landing):

* disarmed, or armed with nothing to do: the autopilot cruises -- v_min, no turn,
  altitude held where it was;
* Hold / Return: the LQT is pointed at the hold point (home for Return); a fixed-wing
  aircraft cannot stop, so it circles it;
* Mission: each waypoint becomes the LQT's target; *reached* within the acceptance
  radius (NAV_ACC_RAD, 15 m by default for this type), horizontal distance;
* Offboard: the streamed position setpoint is the target (the formation supervisor of
  (6.7)-(6.8) drives the followers this way).

Failsafes: the quadrotor's rules and parameters (onboard/failsafe.py), with the actions an
aircraft that can neither stop nor land can take: *hold* circles where it is; *return*
and *land* circle over home at the current altitude (the pilot or the next command takes
it from there); *descend* (no position: motion capture lost) flies a level, constant-rate
circle at v_min (``LOITER_BLIND_W_RADPS``) with the altitude held, so it stays near where
the position was lost instead of cruising away. A DAQ gap resets the estimator.

``FixedWingPipeline`` has the surface of ``VehiclePipeline`` (``on_frame``, ``est``,
``record``, ``last``, ``commander``, ``nav``) so the MAVLink endpoint, the recorder and
the process shell are shared; its Estimate reports heading as psi and turn rate as
psi-dot, with roll and pitch zero.
"""

from __future__ import annotations

import math
from typing import Optional

from pymavlink.dialects.v20 import common as mavlink

from onboard.commander import ACCEPTED, DENIED, UNSUPPORTED, Commander, Result
from onboard.control.base import ControlCommand, Estimate, Reference
from onboard.control.fixedwing_lqt import (FixedWingEstimate, FixedWingLQT, FixedWingLQTGains,
                                           FixedWingReference)
from onboard.estimation.position import AxisKF, steady_state_gain
from onboard.failsafe import Failsafe, FailsafeInputs
from onboard.navigator import (CMD_CHANGE_SPEED, CMD_DELAY, CMD_LOITER_TIME, CMD_RTL, CMD_WAYPOINT,
                               NavParams)
from onboard.vehicle import FrameRecord
from protocol.daq import ActuatorFrame, SensorFrame
from protocol.frames import wrap_pi
from protocol.modes import FlightMode

FIXEDWING_ACCEPTANCE_M = 15.0
#: the blind loiter's turn rate, rad/s: at v_min = 5 m/s a circle of 25 m radius, within
#: Table 6.1's +-1.2 rad/s
LOITER_BLIND_W_RADPS = 0.2


class FixedWingEstimator:
    """Position and velocity from the position source (constant-gain filter per axis, as for
    the Qball), heading from its attitude, turn rate from the gyro."""

    def __init__(self, ts: float = 0.005):
        gain = steady_state_gain(ts, 20.0, 1e-3)
        self.axes = [AxisKF(ts, gain) for _ in range(3)]
        self.est = Estimate(t=0.0, on_ground=False)
        self._init = False

    def reset(self) -> None:
        self._init = False

    def update(self, f: SensorFrame) -> Estimate:
        if not self._init and f.mocap_valid:
            for ax, x in zip(self.axes, f.mocap_p):
                ax.reset(x)
            self._init = True
        for ax in self.axes:
            ax.predict()
        if f.mocap_valid:
            for ax, x in zip(self.axes, f.mocap_p):
                ax.correct(x)
        psi = f.mocap_euler[2] if f.mocap_valid else self.est.euler[2]
        p = tuple(a.p for a in self.axes)
        v = tuple(a.v for a in self.axes)
        self.est = Estimate(t=f.t, p=p, v=v, euler=(0.0, 0.0, psi), rates=(0.0, 0.0, f.gyro[2]),
                            on_ground=False)
        return self.est


class FixedWingNavigator:
    """Targets for the LQT; the same event vocabulary as the quadrotor navigator."""

    def __init__(self, params: Optional[NavParams] = None, home=(0.0, 0.0, 0.0)):
        self.params = params or NavParams(acceptance_m=FIXEDWING_ACCEPTANCE_M)
        self.home = home
        self.mission: list = []
        self.current = 0
        self.events: list[tuple[str, int]] = []
        self.task = "idle"
        self.target: Optional[tuple] = None
        self.altitude: Optional[float] = None
        self.offboard: Optional[Reference] = None
        self.offboard_t = 0.0
        self.landed = False
        self.psi_d = 0.0
        self.segment = None
        self._hold_until: Optional[float] = None
        self._reached = False

    # the quadrotor navigator's interface, where it makes sense for an aircraft
    @property
    def hold_p(self):
        return self.target if self.target is not None else self.home

    def set_mission(self, items: list) -> None:
        self.mission = list(items)
        self.current = 0
        self.events.append(("current", 0))

    def set_current(self, seq: int) -> bool:
        if not 0 <= seq < max(1, len(self.mission)):
            return False
        self.current, self._reached = seq, False
        self.events.append(("current", seq))
        return True

    def start_hold_here(self, est: Optional[Estimate] = None) -> None:
        if est is not None:
            self.target = est.p
        self.task = "hold"

    def start_mission(self, est: Estimate) -> None:
        if self.mission:
            self.task, self._reached = "mission", False

    def start_rtl(self, est: Estimate) -> None:
        self.target = (self.home[0], self.home[1], est.p[2])
        self.task = "rtl"

    def start_offboard(self) -> None:
        self.task = "offboard"

    def set_offboard(self, ref: Reference, t: float) -> None:
        self.offboard, self.offboard_t = ref, t

    def set_offboard_attitude(self, euler, t: float) -> None:
        pass  # no attitude targets for an aircraft flown through its autopilot

    def target_for(self, est: Estimate) -> Optional[tuple]:
        """The LQT's target now (advancing the mission), or None to cruise."""
        if self.task == "offboard" and self.offboard is not None:
            return self.offboard.p
        if self.task in ("hold", "rtl"):
            return self.target
        if self.task == "mission":
            return self._mission_target(est)
        return None

    def _mission_target(self, est: Estimate):
        t = est.t
        while self.current < len(self.mission):
            it = self.mission[self.current]
            if it.command in (CMD_CHANGE_SPEED,) or it.position is None:
                self._advance()
                continue
            if it.command == CMD_RTL:
                self._advance()
                self.start_rtl(est)
                return self.target
            p = it.position
            if not self._reached:
                if math.hypot(est.p[0] - p[0], est.p[1] - p[1]) <= max(it.acceptance_m, self.params.acceptance_m):
                    self._reached = True
                    self._hold_until = t + (it.hold_s if it.command in (CMD_WAYPOINT, CMD_LOITER_TIME) else 0.0)
                    self.events.append(("reached", it.seq))
                else:
                    return p
            if t >= self._hold_until:
                self.current += 1
                self._reached = False
                if self.current < len(self.mission):
                    self.events.append(("current", self.current))
                continue
            return p
        self.task = "hold"
        self.target = est.p
        self.events.append(("mission_done", len(self.mission) - 1))
        return self.target

    def _advance(self) -> None:
        self.events.append(("reached", self.mission[self.current].seq))
        self.current += 1
        self._reached = False
        if self.current < len(self.mission):
            self.events.append(("current", self.current))


class FixedWingCommander(Commander):
    """Arming engages the LQT (in Hold where it is); no take-off or landing to command."""

    @property
    def motors_active(self) -> bool:
        return self.armed and self.nav.task != "idle"

    @property
    def landed_state(self) -> int:
        return mavlink.MAV_LANDED_STATE_IN_AIR

    def arm(self, est: Estimate) -> Result:
        if self.armed:
            return ACCEPTED, "already armed"
        if not self.sensors_ok:
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED, "arming refused: no position source"
        self.armed = True
        self.armed_at = est.t
        self.mode = FlightMode.AUTO_LOITER
        self.nav.start_hold_here(est)
        self._note("armed; holding")
        return ACCEPTED, "armed"

    def disarm(self, est: Estimate, force: bool = False) -> Result:
        if not self.armed:
            return ACCEPTED, "already disarmed"
        self.armed = False
        self.nav.task = "idle"
        if self.failsafe is not None:
            self.failsafe.disarmed()
        self._note("disarmed; autopilot cruise")
        return ACCEPTED, "disarmed"

    def takeoff(self, est: Estimate, alt_rel) -> Result:
        return UNSUPPORTED, "takeoff: the fixed-wing model is always airborne"

    def land(self, est: Estimate) -> Result:
        return UNSUPPORTED, "land: the fixed-wing model has no landing"

    def rtl(self, est: Estimate) -> Result:
        if not self.armed:
            return DENIED, "return refused: not armed"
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
        self.mode = FlightMode.AUTO_MISSION
        self.nav.start_mission(est)
        self._note(f"mission started at item {self.nav.current}")
        return ACCEPTED, "mission started"

    def reposition(self, est, target, speed=None, yaw=None, change_mode=True) -> Result:
        if not self.armed:
            return DENIED, "reposition refused: not armed"
        if (r := self._user("reposition")) is not None:
            return r
        self.nav.target = target
        self.nav.task = "hold"
        self.mode = FlightMode.AUTO_LOITER
        return ACCEPTED, "repositioning"

    def apply_failsafe(self, action, est: Estimate) -> None:
        """A failsafe action, as an aircraft can carry it out (module docstring); the text
        says what it does instead of descending or landing."""
        kind = action.action
        head = action.text.rsplit(":", 1)[0]
        text = {"descend": f"{head}: circling level", "land": f"{head}: circling home"}.get(kind, action.text)
        self._alert(action.severity, text)
        if (kind == "info" and action.source == "mocap" and self.armed
                and self.nav.task == "loiter_blind"):
            self.nav.start_hold_here(est)      # position back: circle where it is now
            self._note("position regained: holding")
            return
        if not self.armed or kind in ("info", "warn", "reset"):
            return
        if kind == "descend":
            self.mode = FlightMode.AUTO_LOITER
            self.nav.task = "loiter_blind"
        elif kind == "hold":
            self.mode = FlightMode.AUTO_LOITER
            self.nav.start_hold_here(est)
        else:   # rtl, land
            self.mode = FlightMode.AUTO_RTL
            self.nav.start_rtl(est)

    def on_frame(self, est: Estimate, nav_events) -> None:
        for kind, _ in nav_events:
            if kind == "mission_done" and self.mode == FlightMode.AUTO_MISSION:
                self.mode = FlightMode.AUTO_LOITER
                self._note("mission complete; holding")
        if (self.mode == FlightMode.OFFBOARD and self.armed
                and (self.offboard_t is None or est.t - self.offboard_t > self.params.offboard_loss_s)):
            self.mode = FlightMode.AUTO_LOITER
            self.nav.start_hold_here(est)
            self._note("offboard setpoints lost; holding")


class FixedWingPipeline:
    """Sensor frame in, autopilot commands (v_c, w_c, p_zc) out; see the module docstring."""

    vehicle_type = "fixedwing"

    def __init__(self, gains: Optional[FixedWingLQTGains] = None, params: Optional[NavParams] = None,
                 failsafe: Optional[Failsafe] = None):
        self.controller = FixedWingLQT(gains)
        self.estimator = FixedWingEstimator()
        self.nav = FixedWingNavigator(params)
        self.commander = FixedWingCommander(self.nav)
        self.failsafe = failsafe if failsafe is not None else Failsafe()
        self.commander.failsafe = self.failsafe
        self.gcs_heartbeat_t: Optional[float] = None
        self.last: Optional[ActuatorFrame] = None
        self.record: Optional[FrameRecord] = None
        self.frames = 0
        self._cruise_alt: Optional[float] = None
        self._pending: list = []

    @property
    def est(self) -> Estimate:
        return self.estimator.est

    def gcs_heartbeat(self, t: float) -> None:
        """A ground station's HEARTBEAT arrived (sensor time of the last frame)."""
        self.gcs_heartbeat_t = t

    def terms(self) -> list[str]:
        """The controller's term names (for the flight recorder)."""
        fe = FixedWingEstimate(t=0.0, p=(0.0, 0.0, 100.0), v=5.0)
        return sorted(self.controller.update(fe, FixedWingReference(p=(10.0, 0.0), z=100.0)).terms)

    def on_frame(self, frame: SensorFrame) -> Optional[ActuatorFrame]:
        if self.last is not None:
            if frame.time_usec == self.last.time_usec:
                return self.last
            if frame.time_usec < self.last.time_usec:
                return None
        c = self.commander
        actions = self.failsafe.update(frame.t, FailsafeInputs(
            armed=c.armed, airborne=c.motors_active, p=self.estimator.est.p, home=self.nav.home,
            mocap_valid=frame.mocap_valid, gcs_heartbeat_t=self.gcs_heartbeat_t,
            frame_dt=None if self.last is None else (frame.time_usec - self.last.time_usec) * 1e-6))
        if actions and actions[0].action == "reset":
            self.estimator.reset()
        est = self.estimator.update(frame)
        self.commander.sensors_ok = frame.mocap_valid
        events = self.nav.events
        self.nav.events = []
        self.commander.on_frame(est, self._pending + events)
        for a in actions:
            self.commander.apply_failsafe(a, est)
            if a.action != "info":
                events.append(("failsafe", a.code))
        if self._cruise_alt is None:
            self._cruise_alt = est.p[2]
        target = self.nav.target_for(est) if self.commander.motors_active else None
        self._pending = self.nav.events
        events = events + self._pending
        self.nav.events = []
        g = self.controller.g
        if self.commander.motors_active and self.nav.task == "loiter_blind":   # no position: circle
            cmd = ControlCommand(u=(g.v_min_mps, LOITER_BLIND_W_RADPS, self._cruise_alt, 0.0),
                                 euler_d=(0.0, 0.0, est.euler[2]))
            ref = Reference(p=est.p, psi=est.euler[2])
        elif target is None:   # autopilot cruise: slowest speed, straight, altitude held
            cmd = ControlCommand(u=(g.v_min_mps, 0.0, self._cruise_alt, 0.0), euler_d=(0.0, 0.0, est.euler[2]))
            ref = Reference(p=est.p, psi=est.euler[2])
        else:
            self._cruise_alt = target[2]
            speed = math.hypot(est.v[0], est.v[1])
            fe = FixedWingEstimate(t=est.t, p=est.p, v=speed, psi=est.euler[2], w=est.rates[2])
            fc = self.controller.update(fe, FixedWingReference(p=(target[0], target[1]), z=target[2]))
            psi_d = fc.terms.get("psi_d", est.euler[2])
            cmd = ControlCommand(u=(fc.v_c, fc.w_c, fc.p_zc, 0.0), euler_d=(0.0, 0.0, psi_d), terms=fc.terms)
            ref = Reference(p=tuple(target), psi=psi_d)
        out = ActuatorFrame(frame.time_usec, cmd.u, self.commander.armed)
        self.last = out
        self.record = FrameRecord(frame, est, ref, cmd, cmd.u, bool(cmd.terms.get("sat_v") or cmd.terms.get("sat_w")),
                                  events, self.failsafe.code if self.commander.armed else 0)
        self.frames += 1
        return out

"""One vehicle's per-frame pipeline, free of I/O: sensor frame in, actuator frame out.

    frame -> Failsafe -> StateEstimator -> Commander (+ Navigator events, failsafe actions)
          -> Navigator.reference -> Controller.update -> mixer G (2.5) -> PWM

The failsafes (onboard/failsafe.py) look at each frame before the estimator does, so a
gap in the DAQ frames resets the estimate before the frame is fused; their actions are
carried out by the commander after it. The battery charge is estimated from the
frames' BATTERY_STATUS readings (onboard/battery.py); ``gcs_heartbeat`` (called by the
endpoint) tells the link-loss failsafe when a ground station was last heard.

A frame more than ``DAQ_RESTART_S`` older than the last one means the DAQ restarted
(its clock began again): everything restarts with it, disarmed.

Exactly one answer per frame; a repeated frame (same time_usec, e.g. a lockstep
resend) gets the same answer again without running anything, and an older frame
is ignored. The onboard process and ``gcs log rerun`` both drive this class, so a
logged flight can be re-run bit-exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Optional

from onboard.battery import BatteryMonitor
from onboard.commander import Commander
from onboard.control.base import ControlCommand, Controller, Estimate, Reference
from onboard.estimation.estimator import StateEstimator
from onboard.failsafe import CRITICAL, Failsafe, FailsafeInputs
from onboard.mixer import MixerLimits, mix
from onboard.navigator import Navigator
from protocol.daq import ActuatorFrame, SensorFrame
from sitl.qball import effective_inputs

IDLE_PWM = 0.004  # armed on the ground: props turning, well below lift-off (hover ~0.0286)
DAQ_RESTART_S = 1.0


@dataclass
class FrameRecord:
    """Everything one frame produced (for the flight log and telemetry)."""

    frame: SensorFrame
    est: Estimate
    ref: Reference
    cmd: Optional[ControlCommand]
    pwm: tuple[float, float, float, float]
    saturated: bool
    events: list = field(default_factory=list)
    failsafe: int = 0            # the failsafe in force (onboard.failsafe.SOURCES index), 0 none


class VehiclePipeline:
    def __init__(self, controller: Controller, estimator: StateEstimator, navigator: Navigator,
                 commander: Commander, limits: MixerLimits = MixerLimits(),
                 failsafe: Optional[Failsafe] = None, battery: Optional[BatteryMonitor] = None):
        self.controller = controller
        self.estimator = estimator
        self.nav = navigator
        self.commander = commander
        self.limits = limits
        self.u_prev = (0.0, 0.0, 0.0, 0.0)
        self.last: Optional[ActuatorFrame] = None
        self.record: Optional[FrameRecord] = None
        self._was_active = False
        self._pending: list = []
        self._task_prev = "idle"
        self.frames = 0
        self.failsafe = failsafe if failsafe is not None else Failsafe()
        self.battery = battery if battery is not None else BatteryMonitor()
        commander.failsafe = self.failsafe
        self.gcs_heartbeat_t: Optional[float] = None

    @property
    def est(self) -> Estimate:
        return self.estimator.est

    def gcs_heartbeat(self, t: float) -> None:
        """A ground station's HEARTBEAT arrived (sensor time of the last frame)."""
        self.gcs_heartbeat_t = t

    def _daq_restarted(self, frame: SensorFrame) -> None:
        c = self.commander
        c._alert(CRITICAL, f"DAQ restarted (t {self.last.time_usec * 1e-6:.1f} -> {frame.t:.1f} s)"
                           + ("; disarmed" if c.armed else ""))
        if c.armed:
            c._disarm("disarmed: DAQ restarted")
        self.estimator.reset()
        self.controller.reset()
        self.failsafe = Failsafe(self.failsafe.params)
        c.failsafe = self.failsafe
        self.battery = BatteryMonitor(self.battery.params)
        self.gcs_heartbeat_t = None
        self.u_prev = (0.0, 0.0, 0.0, 0.0)
        self.last = None

    def on_frame(self, frame: SensorFrame) -> Optional[ActuatorFrame]:
        if self.last is not None:
            if frame.time_usec == self.last.time_usec:
                return self.last
            if frame.time_usec < self.last.time_usec:
                if self.last.time_usec - frame.time_usec <= DAQ_RESTART_S * 1e6:
                    return None
                self._daq_restarted(frame)
        c, nav = self.commander, self.nav
        if frame.battery_valid:
            self.battery.update(frame.t, frame.battery_v, frame.battery_a)
        actions = self.failsafe.update(frame.t, FailsafeInputs(
            armed=c.armed, airborne=c.armed and nav.task != "idle" and not nav.landed,
            p=self.estimator.est.p, home=nav.home, mocap_valid=frame.mocap_valid,
            gcs_heartbeat_t=self.gcs_heartbeat_t, battery=self.battery.remaining,
            frame_dt=None if self.last is None else (frame.time_usec - self.last.time_usec) * 1e-6))
        if actions and actions[0].action == "reset":
            self.estimator.reset(from_mocap=True)
            self.controller.reset()
        est = self.estimator.update(frame, self.u_prev)
        self.commander.sensors_ok = frame.mocap_valid
        # navigator events reach the commander once (those of the previous frame's
        # reference step one frame late) and the record, for telemetry, exactly once
        events = self.nav.events            # from commands handled between frames
        self.nav.events = []
        self.commander.on_frame(est, self._pending + events)
        for a in actions:
            self.commander.apply_failsafe(a, est)
            if a.action != "info":
                events.append(("failsafe", a.code))
        events += self.nav.events           # from the commander's own actions
        self.nav.events = []
        self._pending = []
        active = self.commander.motors_active
        cmd = None
        ref = Reference(p=est.p, psi=est.euler[2])
        if active:
            # a fresh start when the motors start and when Offboard tracking begins: the
            # controller's time zero (PPB funnels, parameter estimates) is the task's start
            if not self._was_active or (self.nav.task == "offboard" and self._task_prev != "offboard"):
                self.controller.reset()
            ref = self.nav.reference(est)
            self._pending = self.nav.events
            events += self._pending
            self.nav.events = []
            cmd = self.controller.update(est, ref)
            pwm, sat = mix(cmd.u, self.limits)
        elif self.commander.armed:
            pwm, sat = [IDLE_PWM] * 4, False
        else:
            pwm, sat = [0.0] * 4, False
        self._was_active = active
        self._task_prev = self.nav.task
        self.u_prev = effective_inputs(pwm)
        out = ActuatorFrame(frame.time_usec, tuple(pwm), self.commander.armed)
        self.last = out
        self.record = FrameRecord(frame, est, ref, cmd, out.pwm, sat, events,
                                  self.failsafe.code if self.commander.armed else 0)
        self.frames += 1
        return out

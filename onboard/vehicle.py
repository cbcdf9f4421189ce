"""One vehicle's per-frame pipeline, free of I/O: sensor frame in, actuator frame out.

    frame -> StateEstimator -> Commander (+ Navigator events) -> Navigator.reference
          -> Controller.update -> mixer G (2.5) -> PWM

Exactly one answer per frame; a repeated frame (same time_usec, e.g. a lockstep
resend) gets the same answer again without running anything, and an older frame
is ignored. The onboard process and ``gcs log rerun`` both drive this class, so a
logged flight can be re-run bit-exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Optional

from onboard.commander import Commander
from onboard.control.base import ControlCommand, Controller, Estimate, Reference
from onboard.estimation.estimator import StateEstimator
from onboard.mixer import MixerLimits, mix
from onboard.navigator import Navigator
from protocol.daq import ActuatorFrame, SensorFrame
from sitl.qball import effective_inputs

IDLE_PWM = 0.004  # armed on the ground: props turning, well below lift-off (hover ~0.0286)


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


class VehiclePipeline:
    def __init__(self, controller: Controller, estimator: StateEstimator, navigator: Navigator,
                 commander: Commander, limits: MixerLimits = MixerLimits()):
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

    @property
    def est(self) -> Estimate:
        return self.estimator.est

    def on_frame(self, frame: SensorFrame) -> Optional[ActuatorFrame]:
        if self.last is not None:
            if frame.time_usec == self.last.time_usec:
                return self.last
            if frame.time_usec < self.last.time_usec:
                return None
        est = self.estimator.update(frame, self.u_prev)
        self.commander.sensors_ok = frame.mocap_valid
        # navigator events reach the commander once (those of the previous frame's
        # reference step one frame late) and the record, for telemetry, exactly once
        events = self.nav.events            # from commands handled between frames
        self.nav.events = []
        self.commander.on_frame(est, self._pending + events)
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
        self.record = FrameRecord(frame, est, ref, cmd, out.pwm, sat, events)
        self.frames += 1
        return out

"""The navigator: turns the active flight task (takeoff, mission, hold, land, return,
offboard) into the controller's Reference, one frame at a time.

Missions arrive as ``NavItem`` (mission items already converted to the local ENU
frame). Semantics follow PX4 where users expect them:

* a mission started on the ground first climbs vertically to the first item's
  altitude (or the takeoff altitude), then flies the items in order;
* NAV_WAYPOINT / LOITER_TIME: fly a minimum-jerk segment to the point at the cruise
  speed; *reached* when the segment is done and the vehicle is within the
  acceptance radius (param2, or the NAV_ACC_RAD parameter); then hold param1 s;
* NAV_TAKEOFF: climb to its altitude over the current x/y; NAV_LAND: fly to its x/y
  (if given) and land; NAV_RETURN_TO_LAUNCH: fly to home at the current altitude
  and land; NAV_DELAY: wait param1 s; DO_CHANGE_SPEED: set the cruise speed;
* every item, DO items and the last one included, produces a "reached" event
  (MAVSDK only reports a mission finished after MISSION_ITEM_REACHED of the last);
* after the last item the vehicle holds (the commander switches to Hold), unless
  the mission ended by landing;
* ``descend`` (the failsafe descent without a position, onboard/failsafe.py): first a
  brake, open loop, against the velocity the vehicle had when it lost its position
  (``DESCEND_BRAKE_MPS2``, as an attitude reference and as acceleration feed-forward),
  then level attitude (roll/pitch reference zero, the x/y reference following the
  estimate so no controller sees a lateral error); the altitude reference falls at a
  fixed rate from where the vehicle is. Below ``DESCEND_FINAL_M`` (the sonar's range
  ends at 0.15 m) the reference follows the estimate and asks, as feed-forward, for a
  gentle downward acceleration (thrust below hover: the vehicle settles, never
  bounces), and the vehicle counts as landed after the time the remaining height
  takes at the descent rate plus ``DESCEND_SETTLE_S`` (or when the land detector fires).

Events are appended to ``events`` for the commander and the telemetry endpoint.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Optional

from onboard.control.base import Estimate, Reference
from onboard.trajectory import Ramp, Segment

Vec3 = tuple[float, float, float]

CMD_WAYPOINT, CMD_LOITER_TIME, CMD_RTL, CMD_LAND, CMD_TAKEOFF = 16, 19, 20, 21, 22
CMD_DELAY, CMD_CHANGE_SPEED = 93, 178


@dataclass
class NavItem:
    seq: int
    command: int
    position: Optional[Vec3] = None       # ENU, m; None = "here"
    hold_s: float = 0.0
    acceptance_m: float = 0.0             # 0 = use NavParams.acceptance_m
    speed_mps: float = 0.0                # DO_CHANGE_SPEED
    yaw_rad: Optional[float] = None       # desired yaw at the item; None = unchanged


@dataclass
class NavParams:
    cruise_mps: float = 1.0               # MPC_XY_CRUISE
    accel_mps2: float = 1.0
    climb_mps: float = 0.7                # MPC_Z_VEL_MAX_UP
    land_mps: float = 0.4                 # MPC_LAND_SPEED
    acceptance_m: float = 0.1             # NAV_ACC_RAD
    takeoff_alt_m: float = 1.0            # MIS_TAKEOFF_ALT
    land_height_m: float = 0.05
    landed_settle_s: float = 0.5


@dataclass
class Navigator:
    params: NavParams = field(default_factory=NavParams)
    home: Vec3 = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        self.mission: list[NavItem] = []
        self.current = 0
        self.events: list[tuple[str, int]] = []
        self.task = "idle"
        self.segment: Optional[Segment | Ramp] = None
        self._item_started = False
        self.hold_p: Vec3 = self.home
        self.psi_d = 0.0
        self._reached_at: Optional[float] = None
        self._wait_until: Optional[float] = None
        self._landed_since: Optional[float] = None
        self._then_land = False
        self._speed = self.params.cruise_mps
        self.offboard: Optional[Reference] = None
        self.offboard_t = 0.0
        self.landed = True
        self._brake_until = 0.0
        self._brake_a = (0.0, 0.0)
        self._descend_rate = 0.3
        self._final_until = None

    # -- mission management --------------------------------------------------------
    def set_mission(self, items: list[NavItem]) -> None:
        self.mission = list(items)
        self.current = 0
        self.events.append(("current", 0))
        if self.task == "mission":
            self.start_hold_here()

    def set_current(self, seq: int) -> bool:
        if not 0 <= seq < max(1, len(self.mission)):
            return False
        self.current = seq
        self.events.append(("current", seq))
        self._item_started = False
        return True

    # -- task entry points (called by the commander on mode changes) -------------------
    def _ref_pos(self, est: Estimate) -> Vec3:
        """Where the reference currently is (continuity between tasks)."""
        if self.segment is not None:
            return self.segment.sample(est.t)[0]
        return self.hold_p if self.task != "idle" else est.p

    def _fly_to(self, t: float, start: Vec3, target: Vec3, vertical: bool = False) -> None:
        v = self.params.climb_mps if vertical else self._speed
        self.segment = Segment.plan(start, target, t, v, self.params.accel_mps2)
        self.hold_p = target

    def start_takeoff(self, est: Estimate, alt: Optional[float] = None) -> None:
        alt = self.params.takeoff_alt_m if alt is None or not math.isfinite(alt) else alt
        x, y, z = est.p
        self.task = "takeoff"
        self.psi_d = est.euler[2]
        self._fly_to(est.t, (x, y, min(z, 0.0)), (x, y, self.home[2] + alt), vertical=True)
        self.landed = False

    def start_hold_here(self, est: Optional[Estimate] = None) -> None:
        if est is not None:
            p = self._ref_pos(est) if self.task not in ("idle",) else est.p
            self.segment = Segment.plan(p, p, est.t, 1.0, 1.0)
            self.hold_p = p
        self.task = "hold"

    def start_goto(self, est: Estimate, target: Vec3, speed: Optional[float] = None,
                   psi: Optional[float] = None) -> None:
        """Fly to ``target`` and hold there (PX4's DO_REPOSITION, flown in Hold).

        ``speed`` None: the current cruise speed; ``psi`` None: keep the heading."""
        start = self._ref_pos(est)
        if psi is not None:
            self.psi_d = psi
        v = speed if speed is not None else self._speed
        self.segment = Segment.plan(start, target, est.t, v, self.params.accel_mps2)
        self.hold_p = target
        self.task = "hold"

    def start_mission(self, est: Estimate) -> None:
        if not self.mission:
            return
        if self.current >= len(self.mission):
            self.current = 0
        self._item_started = False
        if est.on_ground or self.landed:
            first = next((i.position for i in self.mission[self.current:] if i.position), None)
            alt = first[2] - self.home[2] if first is not None and first[2] - self.home[2] > 0.3 else None
            self.start_takeoff(est, alt)
            self.task = "mission_takeoff"
        else:
            self.task = "mission"

    def start_land(self, est: Estimate, at: Optional[Vec3] = None, alt: Optional[float] = None,
                   from_estimate: bool = False) -> None:
        """Land here, or at ``at``'s x/y after flying there (at ``alt``, default the current altitude).
        The descent starts where the reference is, or (``from_estimate``) where the vehicle is."""
        start = est.p if from_estimate else self._ref_pos(est)
        self.task = "land"
        self._landed_since = None
        if at is not None and math.dist(at[:2], start[:2]) > self.params.acceptance_m:
            self._fly_to(est.t, start, (at[0], at[1], start[2] if alt is None else alt))
            self._then_land = True
        else:
            self._then_land = False
            self._descend(est.t, start)

    def _descend(self, t: float, start: Vec3) -> None:
        # a constant-speed descent that ends 0.5 m below the floor: touchdown is detected,
        # never planned, so a floor slightly off zero still lands
        target = (start[0], start[1], self.home[2] - 0.5)
        d = start[2] - target[2]
        self.segment = Ramp(start, target, t, max(d / self.params.land_mps, 0.1))
        self.hold_p = target

    def start_rtl(self, est: Estimate, alt: Optional[float] = None) -> None:
        """Fly home at the current altitude (or at ``alt``, if lower) and land."""
        start = self._ref_pos(est)
        alt = None if alt is None or alt >= start[2] else alt
        self.start_land(est, at=(self.home[0], self.home[1], start[2]), alt=alt)
        self.task = "rtl"

    DESCEND_BRAKE_MPS2 = 1.0
    DESCEND_BRAKE_MAX_S = 2.0
    DESCEND_FINAL_M = 0.2
    DESCEND_FINAL_MPS2 = 1.0
    DESCEND_SETTLE_S = 1.0

    def start_descend(self, est: Estimate, rate_mps: float) -> None:
        """The failsafe descent without position: brake, level, down at ``rate_mps`` from here."""
        self.task = "descend"
        self._landed_since = None
        self._then_land = False
        vx, vy = est.v[0], est.v[1]
        speed = math.hypot(vx, vy)
        self._brake_until = est.t + min(speed / self.DESCEND_BRAKE_MPS2, self.DESCEND_BRAKE_MAX_S)
        self._brake_a = ((-vx / speed * self.DESCEND_BRAKE_MPS2, -vy / speed * self.DESCEND_BRAKE_MPS2)
                         if speed > 1e-3 else (0.0, 0.0))
        z0 = est.p[2]
        target = (est.p[0], est.p[1], self.home[2] - 0.5)
        self.segment = Ramp((est.p[0], est.p[1], z0), target, est.t, max((z0 - target[2]) / rate_mps, 0.1))
        self.hold_p = target
        self._descend_rate = rate_mps
        self._final_until = None

    def set_offboard(self, ref: Reference, t: float) -> None:
        """A new offboard setpoint, received at sensor time ``t``."""
        self.offboard = ref
        self.offboard_t = t

    def set_offboard_attitude(self, euler: Vec3, t: float) -> None:
        """An attitude target: roll/pitch/yaw tracked by the attitude loop while the
        position reference (altitude hold) stays where it is."""
        p = self.offboard.p if self.offboard is not None else self.hold_p
        self.set_offboard(Reference(p=p, euler=euler, psi=euler[2]), t)

    def start_offboard(self) -> None:
        self.task = "offboard"

    # -- per frame -------------------------------------------------------------------------
    def reference(self, est: Estimate) -> Reference:
        t = est.t
        task = self.task
        if task == "offboard" and self.offboard is not None:
            return self._offboard_reference(t)
        if task in ("land", "rtl"):
            return self._land_step(est)
        if task == "descend":
            return self._descend_step(est)
        if task == "mission":
            self._mission_step(est)
        elif task in ("takeoff", "mission_takeoff"):
            if self.segment is None or (self.segment.done(t) and
                                        abs(est.p[2] - self.hold_p[2]) < 2 * self.params.acceptance_m):
                if task == "mission_takeoff":
                    self.task = "mission"
                    self._mission_step(est)
                else:
                    self.task = "hold"
                    self.events.append(("takeoff_done", -1))
        return self._sample(t)

    OFFBOARD_EXTRAPOLATION_S = 0.2

    def _offboard_reference(self, t: float) -> Reference:
        """The last setpoint, carried forward with its own velocity and acceleration
        between updates (at most 0.2 s), so a 20-50 Hz setpoint stream gives the 200 Hz
        loop a smooth reference rather than steps."""
        r = self.offboard
        self.segment = None
        tau = min(max(t - self.offboard_t, 0.0), self.OFFBOARD_EXTRAPOLATION_S)
        if tau == 0.0 or (not any(r.v) and not any(r.a)):
            self.hold_p = r.p
            return r
        p = tuple(pi + vi * tau + 0.5 * ai * tau * tau for pi, vi, ai in zip(r.p, r.v, r.a))
        v = tuple(vi + ai * tau for vi, ai in zip(r.v, r.a))
        self.hold_p = p
        return Reference(p=p, v=v, a=r.a, psi=r.psi, euler=r.euler)

    def _sample(self, t: float) -> Reference:
        if self.segment is None:
            return Reference(p=self.hold_p, psi=self.psi_d)
        p, v, a = self.segment.sample(t)
        return Reference(p=p, v=v, a=a, psi=self.psi_d)

    def _land_step(self, est: Estimate) -> Reference:
        t = est.t
        if self._then_land and self.segment is not None and self.segment.done(t):
            self._then_land = False
            self._descend(t, self.hold_p)
        elif not self._then_land:
            self._detect_landed(est)
        return self._sample(t)

    def _descend_step(self, est: Estimate) -> Reference:
        t = est.t
        self._detect_landed(est)
        z, vz = est.p[2], 0.0
        if self.segment is not None:
            p, v, _ = self.segment.sample(t)
            z, vz = p[2], v[2]
        psi = self.psi_d
        ax, ay = self._brake_a if t < self._brake_until else (0.0, 0.0)
        az = 0.0
        if self._final_until is None and est.p[2] < self.home[2] + self.DESCEND_FINAL_M:
            self._final_until = t + self.DESCEND_FINAL_M / self._descend_rate + self.DESCEND_SETTLE_S
        if self._final_until is not None:
            z, vz, az = est.p[2], est.v[2], -self.DESCEND_FINAL_MPS2
            if t >= self._final_until and not self.landed:
                self.landed = True
                self.events.append(("landed", -1))
        phi_d = theta_d = 0.0
        if ax or ay:   # the tilt that accelerates (ax, ay) at constant altitude, as (4.22)-(4.23)
            g, yaw = 9.81, est.euler[2]
            sp, cp = math.sin(yaw), math.cos(yaw)
            phi_d = math.asin(max(-1.0, min(1.0, (ax * sp - ay * cp) / g)))
            theta_d = math.asin(max(-1.0, min(1.0, (ax * cp + ay * sp) / (g * math.cos(phi_d)))))
        return Reference(p=(est.p[0], est.p[1], z), v=(est.v[0], est.v[1], vz), a=(ax, ay, az),
                         psi=psi, euler=(phi_d, theta_d, psi))

    def _detect_landed(self, est: Estimate) -> None:
        t = est.t
        low = est.p[2] < self.home[2] + self.params.land_height_m and abs(est.v[2]) < 0.2
        if low:
            if self._landed_since is None:
                self._landed_since = t
            elif t - self._landed_since >= self.params.landed_settle_s and not self.landed:
                self.landed = True
                self.events.append(("landed", -1))
        else:
            self._landed_since = None

    def _mission_step(self, est: Estimate) -> None:
        t = est.t
        while self.current < len(self.mission):
            item = self.mission[self.current]
            if not self._item_started:
                self._item_started = True
                self._reached_at = None
                self._wait_until = None
                if item.yaw_rad is not None and math.isfinite(item.yaw_rad):
                    self.psi_d = item.yaw_rad
                start = self._ref_pos(est)
                if item.command == CMD_CHANGE_SPEED:
                    if item.speed_mps > 0:
                        self._speed = item.speed_mps
                    self._advance(t)
                    continue
                if item.command == CMD_DELAY:
                    self._wait_until = t + max(0.0, item.hold_s)
                    self.segment = Segment.plan(start, start, t, 1.0, 1.0)
                    self.hold_p = start
                elif item.command in (CMD_LAND, CMD_RTL):
                    at = item.position if item.command == CMD_LAND else self.home
                    if at is not None and (math.isnan(at[0]) or math.isnan(at[1])):
                        at = None
                    self.events.append(("reached", item.seq))
                    self.current += 1
                    self.events.append(("current", min(self.current, len(self.mission) - 1)))
                    self.start_land(est, at=at)
                    if item.command == CMD_RTL:
                        self.task = "rtl"
                    return
                else:
                    target = item.position if item.position is not None else start
                    if math.isnan(target[0]) or math.isnan(target[1]):  # "where it is"
                        target = (start[0], start[1], target[2])
                    if item.command == CMD_TAKEOFF:
                        target = (start[0], start[1], target[2])
                    self._fly_to(t, start, target, vertical=item.command == CMD_TAKEOFF)
            if item.command == CMD_DELAY:
                if t >= self._wait_until:
                    self._advance(t)
                    continue
                return
            # positional item: reached when the segment is done and we are close
            if self._reached_at is None:
                acc = item.acceptance_m if item.acceptance_m > 0 else self.params.acceptance_m
                if self.segment.done(t) and math.dist(est.p, self.hold_p) <= acc:
                    self._reached_at = t
                    self.events.append(("reached", item.seq))
                else:
                    return
            if t - self._reached_at >= item.hold_s:
                self.current += 1
                if self.current < len(self.mission):
                    self.events.append(("current", self.current))
                self._item_started = False
                continue
            return
        # past the last item
        self.task = "hold"
        self.events.append(("mission_done", len(self.mission) - 1))

    def _advance(self, t: float) -> None:
        """Finish the current item at once (DO items, delays)."""
        item = self.mission[self.current]
        self.events.append(("reached", item.seq))
        self.current += 1
        if self.current < len(self.mission):
            self.events.append(("current", self.current))
        self._item_started = False

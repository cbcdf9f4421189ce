"""``gcs fly``: launch, upload, fly and land headless in lockstep, then summarise.

The mission script is a state machine advanced once per lockstep clock tick (inside
the sitl's barrier, see gcs/clock.py), so a run with a given seed repeats exactly:
same sensor noise, same commands at the same simulation times, same actuator
stream. Everything it does to the vehicle goes over MAVLink, as any GCS would.
"""

from __future__ import annotations

import math
import os
import tempfile
import time
from dataclasses import dataclass, field
from typing import Optional, Sequence

from pymavlink.dialects.v20 import common as mavlink

from gcs import lockstep
from gcs.clock import Tick
from gcs.launcher import SwarmSpec
from gcs.metrics import distance_to_path, rms
from gcs.session import VehicleSession
from protocol import mission as mp
from gcs.missions import Home
from protocol.mission import MissionItem
from protocol.modes import FlightMode

M = mavlink
WAYPOINT_COMMANDS = (M.MAV_CMD_NAV_WAYPOINT, M.MAV_CMD_NAV_LOITER_TIME)


class FlightError(RuntimeError):
    """The flight could not be completed; the message says where and why."""


def waypoint_positions(items: Sequence[MissionItem], home: Home) -> list[tuple[int, tuple]]:
    """(seq, ENU position) of the waypoints (takeoff and landing are not counted)."""
    out = []
    for it in items:
        if it.command in WAYPOINT_COMMANDS and not mp.horizontal_unset(it):
            out.append((it.seq, mp.local_enu(it, *home)))
    return out


@dataclass
class MissionRun:
    """The mission script for one vehicle: upload, arm, start, wait, land, wait landed."""

    session: VehicleSession
    items: list[MissionItem]
    home: Home
    mission_timeout_s: float = 600.0
    phase: str = "connect"
    t_phase: float = 0.0
    error: Optional[str] = None
    t_start: Optional[float] = None
    t_mission_end: Optional[float] = None
    track_errors: list[float] = field(default_factory=list)
    closest: dict[int, float] = field(default_factory=dict)
    _last_hb: float = -1.0

    def __post_init__(self) -> None:
        self.wps = waypoint_positions(self.items, self.home)
        self.closest = {seq: math.inf for seq, _ in self.wps}
        first_alt = self.wps[0][1][2] if self.wps else 1.0
        # the planned path: straight up from home (the origin), then the waypoints in order
        self.path = [(0.0, 0.0, 0.0), (0.0, 0.0, first_alt)] + [p for _, p in self.wps]
        self.last_seq = self.items[-1].seq if self.items else -1

    def _to(self, phase: str, t: float) -> None:
        self.phase, self.t_phase = phase, t

    def _fail(self, why: str) -> None:
        self.error = why
        self.phase = "failed"

    @property
    def done(self) -> bool:
        return self.phase in ("done", "failed")

    def on_tick(self, tick: Tick) -> None:
        t = tick.t
        s, v = self.session, self.session.view
        conn = s.conn
        if t - self._last_hb >= 1.0:
            conn.heartbeat()
            self._last_hb = t
        truth = tick.truth.get(s.sysid)
        if truth is not None and self.phase == "fly":
            self.track_errors.append(distance_to_path(truth.p, self.path))
            for seq, wp in self.wps:
                self.closest[seq] = min(self.closest[seq], math.dist(truth.p, wp))
        elapsed = t - self.t_phase
        ph = self.phase
        if ph == "connect":
            if v.heartbeat and v.sensors_healthy & M.MAV_SYS_STATUS_PREARM_CHECK:
                self._to("upload", t)
            elif elapsed > 20:
                self._fail("vehicle never reported healthy sensors")
        elif ph == "upload":
            try:
                mp.upload(conn, self.items)
            except mp.MissionError as exc:
                return self._fail(f"mission upload refused: {exc}")
            self._to("arm", t)
        elif ph == "arm":
            r = conn.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            if r == M.MAV_RESULT_ACCEPTED:
                self._to("start", t)
            elif elapsed > 10:
                self._fail(f"arming refused ({r}): {v.texts[-1] if v.texts else ''}")
        elif ph == "start":
            r = conn.command_long(M.MAV_CMD_MISSION_START, 0, 0)
            if r != M.MAV_RESULT_ACCEPTED:
                return self._fail(f"mission start refused ({r})")
            self.t_start = t
            self._to("fly", t)
        elif ph == "fly":
            if self.last_seq in v.reached:
                self.t_mission_end = t
                if v.on_ground and not v.armed:
                    self._to("done", t)          # the mission ended with a landing
                elif self.items[-1].command in (M.MAV_CMD_NAV_LAND, M.MAV_CMD_NAV_RETURN_TO_LAUNCH):
                    self._to("landing", t)
                else:
                    self._to("land", t)
            elif elapsed > self.mission_timeout_s:
                self._fail(f"mission not finished after {self.mission_timeout_s:g} s "
                           f"(reached {v.reached})")
        elif ph == "land":
            r = conn.command_long(M.MAV_CMD_NAV_LAND)
            if r != M.MAV_RESULT_ACCEPTED:
                return self._fail(f"land refused ({r})")
            self._to("landing", t)
        elif ph == "landing":
            if v.on_ground and not v.armed:
                self._to("done", t)
            elif elapsed > 60:
                self._fail("did not land within 60 s")


def summary(run: MissionRun, tick: Optional[Tick], wall_s: float) -> dict:
    sim = tick.t if tick is not None else 0.0
    reached = [seq for seq, _ in run.wps if seq in run.session.view.reached]
    truth = tick.truth.get(run.session.sysid) if tick is not None else None
    return {
        "waypoints_total": len(run.wps),
        "waypoints_reached": len(reached),
        "rms_tracking_error_m": rms(run.track_errors),
        "max_tracking_error_m": max(run.track_errors, default=0.0),
        "closest_approach_m": {str(k): round(d, 4) for k, d in run.closest.items()},
        "mission_time_s": (run.t_mission_end - run.t_start) if run.t_mission_end and run.t_start else None,
        "landed": run.phase == "done" and run.session.view.on_ground and not run.session.view.armed,
        "final_position_m": list(truth.p) if truth is not None else None,
        "error": run.error,
    }


FLY_TICK_HZ = 10.0  # the mission script needs no more; each tick is four extra process wake-ups


def fly(items: list[MissionItem], home: Home, spec: SwarmSpec, tick_timeout_s: float = 30.0) -> dict:
    """Fly ``items`` with one vehicle in lockstep; return the summary dict."""
    spec.tick_hz = FLY_TICK_HZ
    spec.home = tuple(home)
    if spec.log_dir is None:
        spec.log_dir = tempfile.mkdtemp(prefix="qball-fly-")
    holder: dict = {}

    class Script:
        done = False

        def on_tick(self, tick, sessions):
            run = holder.get("run") or holder.setdefault("run", MissionRun(sessions[0], items, home))
            run.on_tick(tick)
            self.done = run.done

    try:
        res = lockstep.run(spec, Script(), tick_timeout_s)
    except lockstep.LockstepError as exc:
        raise FlightError(str(exc)) from None
    run = holder["run"]
    out = summary(run, res.tick, res.wall_s)
    out.update(res.timing())
    out["seed"] = spec.seed
    out["controller"] = spec.controller
    out["attitude_filter"] = spec.attitude_filter
    out["flight_logs"] = [p for p in res.swarm.flight_logs if os.path.exists(p)]
    out["truth_log"] = res.swarm.truth_log
    out["tlog"] = res.tlog
    out["log_dir"] = spec.log_dir
    return out

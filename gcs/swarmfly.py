"""``gcs fly --vehicles N [--formation FILE]``: a formation flight headless, in lockstep.

The leader flies the mission (uploaded to it over the mission protocol, flown by its
own navigator); the ground station's formation supervisor (gcs/supervisor.py) gives
every follower its desired position (5.12)-(5.14) from the vehicles' current states,
as SET_POSITION_TARGET_LOCAL_NED in Offboard mode, once per lockstep tick -- inside the
barrier, so the run repeats exactly for a seed. The states come from the zenoh swarm
bus (protocol/bus.py): every vehicle publishes its estimate there at 50 Hz of sensor
time, and at each tick the supervisor waits for every vehicle's sample of that exact
time (``StateCache.wait_for_time``) -- deterministic whatever the delivery timing.

Sequence: all vehicles arm and take off together where they were spawned (the
formation's shape about the leader), settle, the followers enter Offboard, the leader
starts its mission; when the leader has reached its last item everyone lands.
"""

from __future__ import annotations

import math
import os
import tempfile
from dataclasses import dataclass, field
from typing import Optional

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from gcs import lockstep
from gcs.clock import Tick
from gcs.fly import FlightError, waypoint_positions
from gcs.formation import Formation, edge_errors
from gcs.launcher import SwarmSpec
from gcs.metrics import distance_to_path, rms
from gcs.missions import Home
from gcs.session import VehicleSession
from gcs.supervisor import FormationSupervisor, Target
from protocol import frames
from protocol import mission as mp
from protocol import params
from protocol.mission import MissionItem
from protocol.modes import FlightMode
from protocol.ports import PortPlan

M = mavlink
SWARM_TICK_HZ = 25.0
SETTLE_S = 2.0


def send_target(s: VehicleSession, t: Target) -> None:
    n, e, d = frames.enu_to_ned(t.p)
    vn, ve, vd = frames.enu_to_ned(t.v)
    ignore_acc = 0b111 << 6
    s.conn.send(M.MAVLink_set_position_target_local_ned_message(
        0, s.sysid, 1, M.MAV_FRAME_LOCAL_NED,
        ignore_acc | M.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE, n, e, d, vn, ve, vd,
        0.0, 0.0, 0.0, frames.euler_to_ned(0.0, 0.0, 0.0)[2], 0.0))


@dataclass
class FormationFlight:
    formation: Formation
    items: list[MissionItem]
    home: Home
    altitude_m: float
    mission_timeout_s: float = 900.0
    done: bool = False
    phase: str = "connect"
    t_phase: float = 0.0
    error: Optional[str] = None
    t_start: Optional[float] = None
    t_end: Optional[float] = None
    edge_err: list[dict] = field(default_factory=list)      # per tick: edge -> |d - d*|
    track_err: list[float] = field(default_factory=list)    # leader, cross-track vs the path
    follow_err: dict = field(default_factory=dict)          # follower -> [|p - target|]
    times: list[float] = field(default_factory=list)        # since the formation flight began
    positions: list[dict] = field(default_factory=list)     # per tick: sysid -> position

    cache: object = None                                     # protocol.bus.StateCache; None: telemetry
    bus_period_us: int = 20_000                              # vehicles publish at multiples of this
    # scenario flights (instead of the leader's uploaded mission): the leader in Offboard too,
    # driven by Algorithm 1 over ``waypoints`` or by ``leader_ref(t) -> Target``, for ``duration_s``
    waypoints: Optional[list] = None
    leader_ref: Optional[object] = None
    duration_s: Optional[float] = None
    airborne: bool = False                                   # fixed wing: no takeoff or landing

    @property
    def scripted(self) -> bool:
        return self.duration_s is not None

    def __post_init__(self) -> None:
        self.sup = FormationSupervisor(self.formation, waypoints=self.waypoints or ())
        self.wps = waypoint_positions(self.items, self.home)
        lead_spawn = self.formation.spawns()[self.formation.leader]
        self.path = [(lead_spawn[0], lead_spawn[1], 0.0), (lead_spawn[0], lead_spawn[1], self.altitude_m)] \
            + [p for _, p in self.wps]
        self.last_seq = self.items[-1].seq if self.items else -1
        self._hb = -1.0

    def _to(self, phase: str, t: float) -> None:
        self.phase, self.t_phase = phase, t

    def _fail(self, why: str) -> None:
        self.error, self.phase, self.done = why, "failed", True

    def on_tick(self, tick: Tick, sessions: list[VehicleSession]) -> None:
        t = tick.t
        self._tick = tick
        self.sessions = sessions
        by_id = {s.sysid: s for s in sessions}
        leader = by_id[self.formation.leader]
        followers = [s for s in sessions if s.sysid != self.formation.leader]
        if t - self._hb >= 1.0:
            for s in sessions:
                s.conn.heartbeat()
            self._hb = t
        el = t - self.t_phase
        ph = self.phase
        if ph == "connect":
            if all(s.view.heartbeat and s.view.sensors_healthy & M.MAV_SYS_STATUS_PREARM_CHECK for s in sessions):
                self._to("upload", t)
            elif el > 30:
                self._fail("not every vehicle reported healthy sensors")
        elif ph == "upload":
            if not self.scripted:
                try:
                    mp.upload(leader.conn, self.items)
                except mp.MissionError as exc:
                    return self._fail(f"leader refused the mission: {exc}")
            if not self.airborne:
                for s in sessions:
                    params.set(s.conn, "MIS_TAKEOFF_ALT", self.altitude_m)
            self._to("arm", t)
        elif ph == "arm":
            for s in sessions:
                if not s.view.armed and s.conn.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) != M.MAV_RESULT_ACCEPTED:
                    if el > 10:
                        return self._fail(f"vehicle {s.sysid} refused to arm")
                    return
            if self.airborne:
                return self._to("settle", t)
            for s in sessions:
                r = s.conn.command_long(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, math.nan)
                if r != M.MAV_RESULT_ACCEPTED:
                    return self._fail(f"vehicle {s.sysid} refused takeoff ({r})")
            self._to("climb", t)
        elif ph == "climb":
            if all(s.view.landed_state == M.MAV_LANDED_STATE_IN_AIR and abs(s.view.p[2] - self.altitude_m) < 0.15
                   for s in sessions):
                self._to("settle", t)
            elif el > 40:
                self._fail("not every vehicle reached the formation altitude")
        elif ph == "settle":
            self._supervise(t, sessions, followers, leader=leader)
            if el >= SETTLE_S:
                engage = followers + ([leader] if self.scripted else [])
                for s in engage:
                    r = s.conn.command_long(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                            *FlightMode.OFFBOARD.value)
                    if r != M.MAV_RESULT_ACCEPTED:
                        return self._fail(f"vehicle {s.sysid} refused Offboard ({r})")
                if not self.scripted and leader.conn.command_long(M.MAV_CMD_MISSION_START, 0, 0) != M.MAV_RESULT_ACCEPTED:
                    return self._fail("the leader refused to start its mission")
                self.t_start = t
                self._to("fly", t)
        elif ph == "fly":
            self._supervise(t, sessions, followers, leader=leader, record=True)
            if self.scripted:
                if el >= self.duration_s:
                    self.t_end = t
                    self._to("done", t) if self.airborne else self._to("land", t)
                    self.done = self.airborne
            elif self.last_seq in leader.view.reached:
                self.t_end = t
                self._to("land", t)
            elif el > self.mission_timeout_s:
                self._fail(f"the leader did not finish its mission in {self.mission_timeout_s:g} s")
        elif ph == "land":
            for s in sessions:
                if s.conn.command_long(M.MAV_CMD_NAV_LAND) != M.MAV_RESULT_ACCEPTED and s.view.armed:
                    return self._fail(f"vehicle {s.sysid} refused to land")
            self._to("landing", t)
        elif ph == "landing":
            if all(not s.view.armed and s.view.on_ground for s in sessions):
                self._to("done", t)
                self.done = True
            elif el > 60:
                self._fail("not every vehicle landed within 60 s")

    def _states(self, tick: Tick, sessions) -> dict:
        if self.cache is None:
            return {s.sysid: (s.view.p, s.view.v) for s in sessions if not math.isnan(s.view.p[0])}
        # the newest publication at or before the tick (ticks need not fall on bus periods)
        t_us = tick.t_ns // 1000
        got = self.cache.wait_for_time(self.formation.ids, t_us - t_us % self.bus_period_us, timeout=10.0)
        return {i: (st.p, st.v) for i, st in got.items()}

    def _supervise(self, t: float, sessions, followers, leader=None, record: bool = False) -> None:
        states = self._states(self._tick, sessions)
        targets = self.sup.update(states)
        if self.leader_ref is not None:   # the leader tracks the pre-defined trajectory (6.6)
            tr = self.t_start if self.t_start is not None else t
            targets[self.formation.leader] = self.leader_ref(t - tr)
        if self.scripted and leader is not None and self.formation.leader in targets:
            send_target(leader, targets[self.formation.leader])
        for s in followers:
            if s.sysid in targets:
                send_target(s, targets[s.sysid])
        if not record:
            return
        pos = {i: np.asarray(st[0]) for i, st in states.items()}
        self.times.append(t - self.t_start)
        self.positions.append({i: tuple(float(x) for x in p) for i, p in pos.items()})
        self.edge_err.append(edge_errors(self.formation, pos))
        self.track_err.append(distance_to_path(states[self.formation.leader][0], self.path))
        for s in followers:
            if s.sysid in targets:
                self.follow_err.setdefault(s.sysid, []).append(
                    float(np.linalg.norm(np.asarray(s.view.p) - np.asarray(targets[s.sysid].p))))


def fly_formation(items: list[MissionItem], home: Home, formation: Formation, spec: SwarmSpec,
                  tick_timeout_s: float = 30.0, *, waypoints=None, leader_ref=None,
                  duration_s: Optional[float] = None, altitude_m: Optional[float] = None,
                  world: Optional[dict] = None, tick_hz: float = SWARM_TICK_HZ) -> dict:
    """One formation flight. Default: the leader flies ``items``. Scenario flights give
    ``waypoints`` (Algorithm 1) or ``leader_ref`` and a ``duration_s`` instead; ``world``
    adds sitl world settings (true parameters, ...) to the formation's spawns. The result
    carries the per-tick series under ``series`` (times from the formation's start)."""
    spec.vehicles = len(formation.members)
    spec.tick_hz = tick_hz
    if round(1e6 / tick_hz) % 5000 == 0:
        # the supervisor reads one state per vehicle and tick: publish no more than that
        # (a bus sample costs the onboard ~0.2 ms); same samples, so the same flight
        spec.bus_hz = tick_hz
    spec.home = tuple(home)
    if spec.log_dir is None:
        spec.log_dir = tempfile.mkdtemp(prefix="qball-swarm-")
    if formation.ids != list(range(1, spec.vehicles + 1)):
        raise FlightError("formation vehicles must have system ids 1..N in hierarchy order for a SITL swarm")
    spawns = formation.spawns()
    world_path = os.path.join(spec.log_dir, "world.json")
    os.makedirs(spec.log_dir, exist_ok=True)
    import json
    w = dict(world or {})
    w["vehicle"] = [{"spawn": list(spawns[i + 1])} for i in range(spec.vehicles)]
    with open(world_path, "w") as fh:
        json.dump(w, fh)
    spec.world = world_path
    wps = waypoint_positions(items, home)
    alt = altitude_m if altitude_m is not None else (wps[0][1][2] if wps else 1.0)
    from protocol.bus import BusError, SwarmBus
    spec.bus_swarm = f"fly{os.getpid()}x{spec.port_offset}"
    spec.roles = [m.role for m in formation.members]
    bus = SwarmBus(spec.bus_swarm, listen=[PortPlan(offset=spec.port_offset).bus_endpoint])
    script = FormationFlight(formation, items, home, alt, cache=bus.state_cache(sysids=formation.ids),
                             bus_period_us=int(round(1e6 / spec.bus_hz)),
                             waypoints=waypoints, leader_ref=leader_ref, duration_s=duration_s,
                             airborne=spec.vehicle_type == "fixedwing")
    try:
        res = lockstep.run(spec, script, tick_timeout_s)
    except (lockstep.LockstepError, BusError) as exc:
        raise FlightError(str(exc)) from None
    finally:
        bus.close()
    edges = [(e.follower, e.neighbour) for e in formation.edges]
    ee = np.array([[abs(row[k]) for k in edges] for row in script.edge_err]) if script.edge_err \
        else np.zeros((0, len(edges)))
    views = {s.sysid: s.view for s in getattr(script, "sessions", [])}
    lead_view = views.get(formation.leader)
    reached = [seq for seq, _ in script.wps if lead_view is not None and seq in lead_view.reached]
    truth = res.tick.truth if res.tick is not None else {}
    out = {
        "waypoints_total": len(script.wps),
        "waypoints_reached": len(reached),
        "rms_tracking_error_m": rms(script.track_err),
        "max_tracking_error_m": max(script.track_err, default=0.0),
        "edge_error_max_m": float(ee.max()) if ee.size else None,
        "edge_error_rms_m": float(np.sqrt(np.mean(ee ** 2))) if ee.size else None,
        "edge_error_max_per_edge_m": ({f"{a}-{b}": float(ee[:, k].max()) for k, (a, b) in enumerate(edges)}
                                      if ee.size else {}),
        "landed": script.phase == "done",
        "error": script.error,
        "mission_time_s": (script.t_end - script.t_start) if script.t_end and script.t_start else None,
        "vehicles": [],
    }
    out.update(res.timing())
    for m in formation.members:
        v = views.get(m.id)
        fe = script.follow_err.get(m.id, [])
        out["vehicles"].append({
            "sysid": m.id, "role": m.role,
            "landed": bool(v is not None and v.on_ground and not v.armed),
            "final_position_m": list(truth[m.id].p) if m.id in truth else None,
            "follow_error_rms_m": rms(fe) if fe else None,
            "follow_error_max_m": max(fe) if fe else None,
        })
    out["flight_logs"] = [p for p in res.swarm.flight_logs if os.path.exists(p)]
    out["truth_log"] = res.swarm.truth_log
    out["tlog"] = res.tlog
    out["log_dir"] = spec.log_dir
    out["seed"] = spec.seed
    out["controller"] = spec.controller
    out["formation"] = formation.name
    out["series"] = {"t": script.times,
                     "edge_errors": {f"{a}-{b}": [float(row[(a, b)]) for row in script.edge_err] for a, b in edges},
                     "positions": script.positions}
    return out

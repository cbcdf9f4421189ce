"""Live swarm operations: ``gcs swarm status [--watch]``, ``gcs formation start/stop``.

These act on a running swarm (``gcs swarm launch``), in real time, over MAVLink, as any
ground station would: a session per vehicle on its ground-station port (18570+i).

The real-time formation supervisor runs the same rules as the lockstep one
(gcs/supervisor.py) at a fixed rate on the wall clock. It tolerates late or missing
states: a vehicle whose telemetry is older than ``stale_s`` counts as missing, and the
followers that sense it keep their last target until it is back.
"""

from __future__ import annotations

import json
import math
import os
import signal
import sys
import tempfile
import time
from dataclasses import dataclass
from typing import Optional

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from gcs.formation import Formation, FormationError, edge_errors
from gcs.session import VehicleSession
from gcs.supervisor import FormationSupervisor
from gcs.swarmfly import send_target
from protocol import mission as mission_protocol, params
from protocol.client import CommandTimeout
from protocol.modes import FlightMode
from protocol.ports import PortPlan

M = mavlink
LANDED = {M.MAV_LANDED_STATE_ON_GROUND: "on ground", M.MAV_LANDED_STATE_IN_AIR: "in air",
          M.MAV_LANDED_STATE_TAKEOFF: "taking off", M.MAV_LANDED_STATE_LANDING: "landing"}


def formation_state_path(offset: int = 0) -> str:
    base = os.environ.get("XDG_RUNTIME_DIR") or tempfile.gettempdir()
    return os.path.join(base, f"qball-formation-{os.getuid()}-{offset}.json")


def open_sessions(n: int, ports: PortPlan, timeout: float,
                  keys: Optional[dict[int, Optional[bytes]]] = None, skip=()) -> list[VehicleSession]:
    """``keys``: signing key by system id (gcs/keys.py; missing or None: unsigned);
    ``skip``: system ids not to wait for (their process is known to be gone)."""
    keys = keys or {}
    sessions = [VehicleSession(i, ports, signing_key=keys.get(ports.sysid(i))) for i in range(n)]
    # all in parallel: a vehicle heartbeats at 1 Hz, so one after the other would cost ~N s
    pending = [s for s in sessions if s.sysid not in skip]
    deadline = time.monotonic() + timeout
    last_hb = 0.0
    while pending and time.monotonic() < deadline:
        if time.monotonic() - last_hb >= 0.5:
            for s in pending:
                s.conn.heartbeat()
            last_hb = time.monotonic()
        time.sleep(0.02)
        for s in pending:
            s.drain()
        pending = [s for s in pending if not s.view.heartbeat]
    return sessions


def link_health(s: VehicleSession) -> str:
    hb = s.conn.last_heartbeat
    if hb is None:
        return "no heartbeat"
    age = time.monotonic() - hb
    return "ok" if age < 1.5 else f"lost {age:.0f} s"


def dead_vehicles(offset: int) -> dict[int, int]:
    """System id -> PID of each vehicle whose recorded onboard process is no longer running
    (``gcs swarm launch``'s state file, gcs/launcher.py): reported as dead without waiting."""
    from gcs.launcher import recorded_processes
    return {p["vehicle"]: p["pid"] for p in recorded_processes(offset)
            if p["role"] == "onboard" and not p["running"]}


def status_rows(sessions: list[VehicleSession], formation: Optional[Formation],
                dead: Optional[dict[int, int]] = None) -> list[str]:
    pos = {s.sysid: np.asarray(s.view.p) for s in sessions if not math.isnan(s.view.p[0])}
    edge_err: dict[int, float] = {}
    if formation is not None:
        for e in formation.edges:
            if e.follower in pos and e.neighbour in pos:
                d = abs(float(np.linalg.norm(pos[e.follower] - pos[e.neighbour])) - e.distance)
                for k in (e.follower, e.neighbour):
                    edge_err[k] = max(edge_err.get(k, 0.0), d)
    rows = []
    for s in sessions:
        v = s.view
        role = formation.member(s.sysid).role if formation is not None and s.sysid in formation.ids else "-"
        if dead and s.sysid in dead:
            rows.append(f"{s.sysid:>5} {role:<9} DEAD: onboard process (pid {dead[s.sysid]}) has exited")
            continue
        if not v.heartbeat:
            rows.append(f"{s.sysid:>5} {role:<9} no answer")
            continue
        mode = v.mode.label if v.mode else f"{v.custom_mode:#x}"
        p = "(" + ", ".join(f"{x:6.2f}" for x in v.p) + ")"
        te = f"{v.tracking_error:.2f}" if v.tracking_error is not None else "-"
        fe = f"{edge_err[s.sysid]:.2f}" if s.sysid in edge_err else "-"
        rows.append(f"{s.sysid:>5} {role:<9} {mode:<9} {('armed' if v.armed else 'disarmed'):<9} "
                    f"{LANDED.get(v.landed_state, '?'):<10} {p:<26} {te:>6} {fe:>6}  {link_health(s)}")
    return rows


HEADER = (f"{'sysid':>5} {'role':<9} {'mode':<9} {'state':<9} {'landed':<10} {'position ENU (m)':<26} "
          f"{'track':>6} {'form.':>6}  link")


def status(n: int, ports: PortPlan, formation: Optional[Formation], watch: bool, timeout: float,
           keys: Optional[dict[int, Optional[bytes]]] = None) -> int:
    dead = dead_vehicles(ports.offset)
    # a vehicle whose process is gone is not waited for (it is reported at once)
    sessions = open_sessions(n, ports, timeout, keys, skip=dead)
    try:
        while True:
            deadline = time.monotonic() + 0.5
            while time.monotonic() < deadline:
                for s in sessions:
                    s.drain()
                time.sleep(0.02)
            dead = dead_vehicles(ports.offset)
            rows = status_rows(sessions, formation, dead)
            if watch:
                sys.stdout.write("\x1b[2J\x1b[H")
            print(HEADER)
            print("\n".join(rows))
            sys.stdout.flush()
            if not watch:
                return 0 if all("no answer" not in r and "DEAD" not in r for r in rows) else 3
            for s in sessions:
                s.conn.heartbeat()
            time.sleep(0.5)
    except KeyboardInterrupt:
        return 0
    finally:
        for s in sessions:
            s.close()


@dataclass
class LiveSupervisor:
    """The real-time formation supervisor (``gcs formation start``).

    Ticks at ``rate_hz``; a state older than ``stale_s`` is not used (the follower that
    needs it keeps its last target). A vehicle silent for ``lost_s`` is declared lost and
    the formation re-formed without it (gcs/formation.py ``reform``): if it was the
    leader, the first follower takes over -- the leader's mission (downloaded whenever
    the leader reports a new one) is uploaded to it and resumed at the item the old
    leader was flying, else it holds. Each loss is reported in ``stats["events"]`` with
    its recovery time: from the last state of the lost vehicle until every edge of the
    re-formed formation is within max(delta, 10 % of d*) again.
    """

    formation: Formation
    ports: PortPlan
    altitude_m: float = 1.0
    rate_hz: float = 25.0
    stale_s: float = 0.5
    bus_swarm: Optional[str] = None     # read states from the zenoh bus (else from telemetry)
    keys: Optional[dict] = None         # signing key by system id (gcs/keys.py)
    lost_s: float = 1.5

    def run(self, stop: list, log=print) -> dict:
        f = self.formation
        sessions = open_sessions(len(f.members), self.ports, 5.0, self.keys)
        by_id = {s.sysid: s for s in sessions}
        missing = [s.sysid for s in sessions if not s.view.heartbeat]
        if missing:
            raise RuntimeError(f"vehicle(s) {missing} do not answer; is the swarm running?")
        sup = FormationSupervisor(f)
        stats = {"ticks": 0, "stale_ticks": 0, "late_ticks": 0, "source": "telemetry", "events": []}
        bus = cache = None
        if self.bus_swarm:
            from protocol.bus import SwarmBus
            bus = SwarmBus(self.bus_swarm, listen=[self.ports.bus_endpoint])
            cache = bus.state_cache(sysids=f.ids)
            stats["source"] = "zenoh bus"
        last_seen: dict[int, float] = {}      # only a vehicle seen once can be declared lost
        mission: list = []
        mission_total = 0
        recovering: Optional[dict] = None
        try:
            for s in sessions:
                self._take_off(s, log)
            log(f"formation {f.name}: {len(sessions)} vehicles taking off / airborne; supervising at "
                f"{self.rate_hz:g} Hz (Ctrl-C or 'gcs formation stop' to end)")
            period = 1.0 / self.rate_hz
            t_next = time.monotonic()
            engaged = False
            last_hb = 0.0
            while not stop:
                now = time.monotonic()
                if now - t_next > period:
                    stats["late_ticks"] += 1
                    t_next = now
                live = [by_id[i] for i in sup.order]
                for s in live:
                    s.drain()
                if now - last_hb > 1.0:
                    for s in live:
                        s.conn.heartbeat()
                    last_hb = now
                fresh = {}
                for s in live:
                    if cache is not None:
                        c = cache.latest(s.sysid)
                        t_state, state = (c.recv_time, (c.state.p, c.state.v)) if c is not None else (None, None)
                    else:
                        t_state, state = s.view.t_wall, (s.view.p, s.view.v)
                    if t_state is not None:
                        last_seen[s.sysid] = max(last_seen.get(s.sysid, t_state), t_state)
                        if now - t_state < self.stale_s:
                            fresh[s.sysid] = state
                gone = {i for i in sup.order if i in last_seen and now - last_seen[i] > self.lost_s}
                if gone:
                    recovering = self._reform(sup, gone, by_id, mission, last_seen, now, log)
                    stats["events"].append(recovering)
                    if not recovering["reformed"]:
                        break
                    continue
                leader = by_id[sup.leader]
                if leader.view.mission_total != mission_total:
                    mission_total = leader.view.mission_total
                    mission = self._download(leader, log) if mission_total else []
                targets = sup.update(fresh)
                if sup.stale:
                    stats["stale_ticks"] += 1
                followers = [by_id[i] for i in sup.order[1:]]
                for s in followers:
                    if s.sysid in targets:
                        send_target(s, targets[s.sysid])
                ready = all(x.view.landed_state == M.MAV_LANDED_STATE_IN_AIR for x in live) \
                    and all(s.sysid in targets and s.sysid not in sup.stale for s in followers)
                if not engaged and ready:
                    # setpoints are flowing to every follower: Offboard will be accepted
                    try:
                        results = [s.conn.command_long(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                                       *FlightMode.OFFBOARD.value) for s in followers]
                    except CommandTimeout as exc:   # a lossy link: asked again next tick
                        log(f"Offboard not confirmed yet ({exc})")
                        results = []
                    if results and all(r == M.MAV_RESULT_ACCEPTED for r in results):
                        engaged = True
                        log("followers in Offboard: formation engaged")
                if recovering is not None and len(fresh) == len(sup.order):
                    pos = {i: np.asarray(p) for i, (p, _) in fresh.items()}
                    errs = edge_errors(sup.formation, pos)
                    if all(abs(errs[(e.follower, e.neighbour)]) <= max(sup.delta, 0.1 * e.distance)
                           for e in sup.formation.edges):
                        recovering["recovered_s"] = now - recovering["t_lost"]
                        log(f"formation recovered {recovering['recovered_s']:.1f} s after losing "
                            f"{recovering['lost']}")
                        recovering = None
                stats["ticks"] += 1
                t_next += period
                time.sleep(max(0.0, t_next - time.monotonic()))
        finally:
            for i in sup.order[1:]:   # hand the followers back to Hold where they are
                try:
                    by_id[i].conn.command_long(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                               *FlightMode.AUTO_LOITER.value, retries=1)
                except Exception:  # noqa: BLE001 - best effort on the way out
                    pass
            for s in sessions:
                s.close()
            if bus is not None:
                bus.close()
        stats["formation"] = {"members": [(m.id, m.role) for m in sup.formation.members],
                              "edges": [(e.follower, e.neighbour) for e in sup.formation.edges]}
        return stats

    def _take_off(self, s: VehicleSession, log, attempts: int = 3) -> None:
        """Takeoff altitude, arm, take off -- each step retried on its own and the whole
        sequence ``attempts`` times, so a lossy link delays a vehicle instead of ending the
        supervision; RuntimeError naming the vehicle when it never goes through."""
        for attempt in range(1, attempts + 1):
            s.drain()
            if s.view.armed and not s.view.on_ground:
                return
            try:
                params.set(s.conn, "MIS_TAKEOFF_ALT", self.altitude_m)
                s.conn.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
                s.conn.command_long(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, math.nan)
                return
            except (params.ParamError, CommandTimeout) as exc:
                if attempt == attempts:
                    raise RuntimeError(f"vehicle {s.sysid} could not be sent up after {attempts} "
                                       f"attempts: {exc}") from exc
                log(f"vehicle {s.sysid}: takeoff attempt {attempt} failed ({exc}); again")

    def _download(self, leader: VehicleSession, log) -> list:
        try:
            return mission_protocol.download(leader.conn, timeout=3.0)
        except (mission_protocol.MissionError, TimeoutError) as exc:
            log(f"could not download the leader's mission ({exc}); a new leader would hold")
            return []

    def _reform(self, sup: FormationSupervisor, gone: set, by_id: dict, mission: list,
                last_seen: dict, now: float, log) -> dict:
        """Take ``gone`` out; hand the mission over if the leader is among them. The event."""
        old_leader = sup.leader
        was_mission = by_id[old_leader].view.mode == FlightMode.AUTO_MISSION
        resume_seq = by_id[old_leader].view.mission_current
        t_lost = min(last_seen[i] for i in gone)
        event = {"lost": sorted(gone), "t_lost": t_lost, "detected_after_s": now - t_lost}
        try:
            sup.reform(gone)
        except FormationError as exc:
            log(f"vehicle(s) {sorted(gone)} lost and the formation cannot be re-formed: {exc}; "
                "supervision ends, the survivors hold")
            return {**event, "reformed": False, "error": str(exc)}
        event.update(reformed=True, leader=sup.leader, members=[m.id for m in sup.formation.members],
                     recovered_s=None)
        log(f"vehicle(s) {sorted(gone)} lost (silent {event['detected_after_s']:.1f} s): re-formed as "
            + ", ".join(f"{m.id} {m.role}" for m in sup.formation.members))
        if sup.leader != old_leader:
            new = by_id[sup.leader]
            action = "holds"
            if was_mission and mission:
                try:
                    mission_protocol.upload(new.conn, mission, timeout=5.0)
                    new.conn.send(M.MAVLink_mission_set_current_message(new.sysid, 1, resume_seq))
                    r = new.conn.command_long(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                              *FlightMode.AUTO_MISSION.value)
                    if r == M.MAV_RESULT_ACCEPTED:
                        action = f"continues the mission at item {resume_seq}"
                except (mission_protocol.MissionError, TimeoutError) as exc:
                    log(f"new leader {new.sysid}: mission hand-over failed ({exc})")
            elif not was_mission:
                action = f"holds (the old leader was in {by_id[old_leader].view.mode}, not flying a mission)"
            elif not mission:
                action = "holds (no copy of the leader's mission)"
            if not action.startswith("continues"):
                try:
                    new.conn.command_long(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                          *FlightMode.AUTO_LOITER.value)
                except CommandTimeout as exc:
                    log(f"new leader {new.sysid}: Hold not confirmed ({exc})")
            event["new_leader_action"] = action
            log(f"vehicle {new.sysid} is the new leader and {action}")
        return event


def formation_start(formation: Formation, ports: PortPlan, altitude_m: float, rate_hz: float,
                    bus_swarm: Optional[str] = None, keys: Optional[dict] = None) -> int:
    path = formation_state_path(ports.offset)
    with open(path, "w") as fh:
        json.dump({"pid": os.getpid(), "formation": formation.name}, fh)
    stop: list = []
    signal.signal(signal.SIGTERM, lambda *a: stop.append(1))
    signal.signal(signal.SIGINT, lambda *a: stop.append(1))
    try:
        stats = LiveSupervisor(formation, ports, altitude_m, rate_hz, bus_swarm=bus_swarm, keys=keys).run(stop)
    finally:
        try:
            os.unlink(path)
        except FileNotFoundError:
            pass
    print(f"formation stopped after {stats['ticks']} ticks ({stats['late_ticks']} late, "
          f"{stats['stale_ticks']} with a missing state; states from the {stats['source']}); "
          "followers holding")
    return 0


def formation_stop(offset: int) -> int:
    path = formation_state_path(offset)
    try:
        with open(path) as fh:
            pid = json.load(fh)["pid"]
    except (OSError, ValueError, KeyError):
        print("no formation supervisor is running")
        return 1
    try:
        os.kill(pid, signal.SIGTERM)
    except ProcessLookupError:
        os.unlink(path)
        print("the formation supervisor had already exited")
        return 1
    print(f"formation supervisor (pid {pid}) stopping")
    return 0

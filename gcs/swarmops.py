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

from gcs.formation import Formation
from gcs.session import VehicleSession
from gcs.supervisor import FormationSupervisor
from gcs.swarmfly import send_target
from protocol import params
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
    deadline = time.monotonic() + timeout
    for s in sessions:
        if s.sysid not in skip:
            s.connect(timeout=max(0.2, deadline - time.monotonic()))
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
    """The real-time formation supervisor (``gcs formation start``)."""

    formation: Formation
    ports: PortPlan
    altitude_m: float = 1.0
    rate_hz: float = 25.0
    stale_s: float = 0.5
    bus_swarm: Optional[str] = None     # read states from the zenoh bus (else from telemetry)
    keys: Optional[dict] = None         # signing key by system id (gcs/keys.py)

    def run(self, stop: list, log=print) -> dict:
        f = self.formation
        sessions = open_sessions(len(f.members), self.ports, 5.0, self.keys)
        by_id = {s.sysid: s for s in sessions}
        missing = [s.sysid for s in sessions if not s.view.heartbeat]
        if missing:
            raise RuntimeError(f"vehicle(s) {missing} do not answer; is the swarm running?")
        sup = FormationSupervisor(f)
        followers = [by_id[m.id] for m in f.members if m.role != "leader"]
        stats = {"ticks": 0, "stale_ticks": 0, "late_ticks": 0, "source": "telemetry"}
        bus = cache = None
        if self.bus_swarm:
            from protocol.bus import SwarmBus
            bus = SwarmBus(self.bus_swarm, listen=[self.ports.bus_endpoint])
            cache = bus.state_cache(sysids=f.ids)
            stats["source"] = "zenoh bus"
        try:
            for s in sessions:
                s.drain()
                if not s.view.armed or s.view.on_ground:
                    params.set(s.conn, "MIS_TAKEOFF_ALT", self.altitude_m)
                    s.conn.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
                    s.conn.command_long(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, math.nan)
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
                for s in sessions:
                    s.drain()
                if now - last_hb > 1.0:
                    for s in sessions:
                        s.conn.heartbeat()
                    last_hb = now
                if cache is not None:
                    fresh = {}
                    for i in f.ids:
                        c = cache.latest(i)
                        if c is not None and now - c.recv_time < self.stale_s:
                            fresh[i] = (c.state.p, c.state.v)
                else:
                    fresh = {s.sysid: (s.view.p, s.view.v) for s in sessions
                             if s.view.t_wall is not None and now - s.view.t_wall < self.stale_s}
                targets = sup.update(fresh)
                if sup.stale:
                    stats["stale_ticks"] += 1
                for s in followers:
                    if s.sysid in targets:
                        send_target(s, targets[s.sysid])
                ready = all(x.view.landed_state == M.MAV_LANDED_STATE_IN_AIR for x in sessions) \
                    and all(s.sysid in targets and s.sysid not in sup.stale for s in followers)
                if not engaged and ready:
                    # setpoints are flowing to every follower: Offboard will be accepted
                    results = [s.conn.command_long(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                                   *FlightMode.OFFBOARD.value) for s in followers]
                    if all(r == M.MAV_RESULT_ACCEPTED for r in results):
                        engaged = True
                        log("followers in Offboard: formation engaged")
                stats["ticks"] += 1
                t_next += period
                time.sleep(max(0.0, t_next - time.monotonic()))
        finally:
            for s in followers:   # hand the followers back to Hold where they are
                try:
                    s.conn.command_long(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                        *FlightMode.AUTO_LOITER.value, retries=1)
                except Exception:  # noqa: BLE001 - best effort on the way out
                    pass
            for s in sessions:
                s.close()
            if bus is not None:
                bus.close()
        return stats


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

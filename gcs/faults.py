"""Fault-injection flights: one fault per flight, injected by its real mechanism, in lockstep.

Each ``FaultCase`` launches a sitl and one onboard process (gcs/lockstep.py), flies a
short mission over MAVLink as ``gcs fly`` does, and injects one fault the way it would
happen: the ground station stops sending HEARTBEATs; the sitl drops ATT_POS_MOCAP from
the frames or stops sending frames (world file ``[[fault]]``, sitl/config.py); the
mission leads out of the geofence; the pack starts nearly empty (``[battery]``). The
vehicle's own failsafes (onboard/failsafe.py) must bring it down: ``run_case`` measures
when the failsafe triggered (from the flight log), what it did, how long until it was
landed and disarmed, how far it went, and how it ended (ground truth).
``tests/test_failsafes.py`` asserts on these numbers, ``bench/failsafe_report.py``
tabulates them and draws ``figure``.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from typing import Optional

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from gcs import lockstep
from gcs.clock import Tick
from gcs.launcher import SwarmSpec
from gcs.missions import parse_waypoints
from gcs.session import VehicleSession, VehicleView
from protocol import flightlog
from protocol import mission as mp

M = mavlink

SQUARE = "takeoff 1.0\n2 0 1\n2 2 1\n0 2 1\n0 0 1\nland\n"


@dataclass
class FaultCase:
    name: str
    title: str
    source: str                           # the failsafe expected to act (onboard.failsafe.SOURCES)
    mission: str = SQUARE                 # waypoint list (gcs/missions.py text format)
    world: dict = field(default_factory=dict)    # sitl world file (sitl/config.py), as JSON
    params: list[str] = field(default_factory=list)   # onboard --param NAME=VALUE
    stop_heartbeats_at: Optional[float] = None   # the ground station goes silent then (sim s)
    fault_at: Optional[float] = None      # when the fault is injected (for the report)
    fence_m: Optional[float] = None       # horizontal fence radius, if the case sets one
    timeout_s: float = 90.0               # sim time


CASES: dict[str, FaultCase] = {c.name: c for c in (
    FaultCase("gcs_link", "ground-station link lost", "gcs_link",
              params=["NAV_DLL_ACT=1", "COM_DL_LOSS_T=3", "COM_DLL_HOLD_T=3"],
              stop_heartbeats_at=5.0, fault_at=5.0),
    FaultCase("mocap", "motion capture lost", "mocap",
              world={"fault": [{"kind": "mocap_loss", "at_s": 7.0}]}, fault_at=7.0),
    FaultCase("daq_gap", "DAQ frames stop for 0.4 s", "daq",
              world={"fault": [{"kind": "daq_gap", "at_s": 7.0, "duration_s": 0.4}]}, fault_at=7.0),
    FaultCase("geofence", "mission leaves the geofence", "geofence",
              mission="takeoff 1.0\n4 0 1\n4 4 1\nland\n",
              params=["GF_MAX_HOR_DIST=2.5", "GF_ACTION=3"], fence_m=2.5),
    FaultCase("battery", "nearly empty battery", "battery",
              world={"battery": {"capacity_mah": 300.0, "initial_soc": 0.13}}),
)}


class FaultView(VehicleView):
    """The ground station's view plus what the report needs: STATUSTEXT severities and
    the battery telemetry (BATTERY_STATUS, SYS_STATUS)."""

    def __init__(self, sysid: int):
        super().__init__(sysid)
        self.statustexts: list[tuple[float, int, str]] = []   # (time_boot s, severity, text)
        self.battery_status: Optional[tuple[float, float, int]] = None   # V, A, %
        self.sys_battery: Optional[tuple[int, int]] = None               # mV, %

    def apply(self, msg) -> None:
        super().apply(msg)
        t = msg.get_type()
        if t == "STATUSTEXT":
            text = msg.text if isinstance(msg.text, str) else msg.text.decode(errors="replace")
            self.statustexts.append((self.t_boot_s, msg.severity, text.rstrip("\x00")))
        elif t == "BATTERY_STATUS":
            self.battery_status = (msg.voltages[0] * 1e-3, msg.current_battery * 1e-2, msg.battery_remaining)
        elif t == "SYS_STATUS":
            self.sys_battery = (msg.voltage_battery, msg.battery_remaining)


class FaultScript:
    """Upload, arm, start the mission; heartbeats at 1 Hz until the case silences them;
    then watch until the vehicle is on the ground and disarmed (or the timeout)."""

    def __init__(self, case: FaultCase):
        self.case = case
        self.plan = parse_waypoints(case.mission, source=case.name)
        self.phase = "connect"
        self.t_phase = 0.0
        self.error: Optional[str] = None
        self.done = False
        self.flew = False
        self._last_hb = -1.0
        self.ticks: list[tuple] = []      # (t, x, y, z, phi, theta)
        self.session: Optional[VehicleSession] = None

    def _fail(self, why: str) -> None:
        self.error, self.done = why, True

    def on_tick(self, tick: Tick, sessions: list[VehicleSession]) -> None:
        s = sessions[0]
        if self.session is None:
            self.session = s
            view = FaultView(s.view.sysid)
            for k, val in vars(s.view).items():   # keep what the session saw before the first tick
                setattr(view, k, val)
            s.view = view
        t, v, conn, c = tick.t, s.view, s.conn, self.case
        tr = tick.truth.get(s.sysid)
        if tr is not None:
            self.ticks.append((t, *tr.p, *tr.euler[:2]))
        silent = c.stop_heartbeats_at is not None and t >= c.stop_heartbeats_at
        if not silent and t - self._last_hb >= 1.0:
            conn.heartbeat()
            self._last_hb = t
        if v.landed_state == M.MAV_LANDED_STATE_IN_AIR:
            self.flew = True
        ph, el = self.phase, t - self.t_phase
        if ph == "connect":
            if v.heartbeat and v.sensors_healthy & M.MAV_SYS_STATUS_PREARM_CHECK:
                try:
                    mp.upload(conn, self.plan.mission)
                except mp.MissionError as exc:
                    return self._fail(f"mission upload refused: {exc}")
                self.phase, self.t_phase = "arm", t
            elif el > 20:
                self._fail("vehicle never reported healthy sensors")
        elif ph == "arm":
            r = conn.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            if r == M.MAV_RESULT_ACCEPTED:
                r = conn.command_long(M.MAV_CMD_MISSION_START, 0, 0)
                if r != M.MAV_RESULT_ACCEPTED:
                    return self._fail(f"mission start refused ({r})")
                self.phase, self.t_phase = "fly", t
            elif el > 10:
                self._fail(f"arming refused ({r}): {v.texts[-1] if v.texts else ''}")
        elif ph == "fly":
            if self.flew and v.on_ground and not v.armed:
                self.done = True
            elif el > c.timeout_s:
                self._fail(f"not landed and disarmed {c.timeout_s:g} s after the start")


def run_case(case, port_offset: int, out_dir: str, seed: int = 0) -> dict:
    """Fly ``case`` (a FaultCase or its name); logs in ``out_dir``; the measurements as a dict."""
    case = CASES[case] if isinstance(case, str) else case
    os.makedirs(out_dir, exist_ok=True)
    world = None
    if case.world:
        world = os.path.join(out_dir, "world.json")
        with open(world, "w") as fh:
            json.dump(case.world, fh)
    spec = SwarmSpec(seed=seed, port_offset=port_offset, log_dir=out_dir, world=world,
                     onboard_params=list(case.params), home=tuple(parse_waypoints(case.mission).home))
    spec.tick_hz = 10.0
    script = FaultScript(case)
    err = None
    try:
        res = lockstep.run(spec, script, tick_timeout_s=30.0)
        wall = res.wall_s
    except lockstep.LockstepError as exc:
        err, wall = str(exc), math.nan
    out = measure(case, script, os.path.join(out_dir, "vehicle1.qlog"), os.path.join(out_dir, "truth.qlog"))
    out["error"] = err or script.error
    out["wall_s"] = wall
    return out


def _task_sequence(tasks: np.ndarray, names: list[str]) -> list[str]:
    seq: list[str] = []
    for k in tasks:
        n = names[int(k)] if int(k) < len(names) else "?"
        if not seq or seq[-1] != n:
            seq.append(n)
    return seq


def measure(case: FaultCase, script: FaultScript, log_path: str, truth_path: str) -> dict:
    hdr, d = flightlog.read(log_path)
    meta = hdr.meta
    sources, tasks, events = meta["failsafes"], meta["tasks"], meta["events"]
    code = sources.index(case.source)
    t = d["t"]
    hit = np.flatnonzero(d["failsafe"] == code)
    trigger = float(t[hit[0]]) if hit.size else None
    ev = d["events"].astype(int)
    landed_bit = 1 << events.index("landed")
    action = "-"
    t_landed = None
    if trigger is not None:
        after = d[t >= trigger]
        seq = _task_sequence(after["task"], tasks)
        action = " -> ".join(x for x in seq if x != "idle") or "-"
        disarm = np.flatnonzero((t > trigger) & (d["armed"] == 0))
        landed = np.flatnonzero((t >= trigger) & (ev & landed_bit != 0))
        ends = [float(t[i[0]]) for i in (landed, disarm) if i.size]
        t_landed = min(ends) - trigger if ends else None
    # ground truth of vehicle 1
    _, tr = flightlog.read(truth_path)
    tr = tr[tr["vehicle"] == 0]
    tt, x, y, z = tr["t"], tr["x0"], tr["x1"], tr["x2"]
    hor = np.hypot(x, y)
    drift = None
    if trigger is not None and tt.size:
        k0 = int(np.searchsorted(tt, trigger))
        if k0 < tt.size:
            drift = float(np.max(np.hypot(x[k0:] - x[k0], y[k0:] - y[k0])))
    end_t = script.ticks[-1][0] if script.ticks else (float(tt[-1]) if tt.size else 0.0)
    k_end = max(0, min(int(np.searchsorted(tt, end_t, side="right")) - 1, tt.size - 1))
    final_p = (float(x[k_end]), float(y[k_end]), float(z[k_end])) if tt.size else None
    tilt = (math.degrees(max(abs(float(tr["x3"][k_end])), abs(float(tr["x4"][k_end]))))
            if tt.size else None)
    v = script.session.view if script.session is not None else None
    texts = [(ts, sev, txt) for ts, sev, txt in (v.statustexts if isinstance(v, FaultView) else [])]
    return {
        "case": case.name, "title": case.title, "source": case.source, "fence_m": case.fence_m,
        "fault_t": case.fault_at if case.fault_at is not None else case.stop_heartbeats_at,
        "trigger_t": trigger, "action": action, "time_to_landed_s": t_landed,
        "max_excursion_m": float(hor.max()) if hor.size else None,
        "drift_after_trigger_m": drift,
        "final_position_m": final_p, "final_tilt_deg": tilt,
        "landed": bool(v is not None and v.on_ground and not v.armed and script.flew),
        "inside_fence": (None if case.fence_m is None or final_p is None
                         else bool(math.hypot(final_p[0], final_p[1]) < case.fence_m)),
        "statustexts": texts,
        "battery_status": v.battery_status if isinstance(v, FaultView) else None,
        "sys_status_battery": v.sys_battery if isinstance(v, FaultView) else None,
        "flight_log": log_path, "truth_log": truth_path,
    }


def figure(result: dict, out_path: str) -> str:
    """Altitude, horizontal position and distance from home against time, the fault marked."""
    from gcs.plots import ACTUAL, DESIRED, LIMIT, TRUE, Line, Panel, plot_time_series
    _, d = flightlog.read(result["flight_log"])
    _, tr = flightlog.read(result["truth_log"])
    tr = tr[tr["vehicle"] == 0]
    end = d["t"][-1] if d.size else 0.0
    tr = tr[tr["t"] <= end]
    t = tr["t"]
    marks = []
    if result.get("fault_t") is not None:
        marks.append((result["fault_t"], "fault injected", {"color": "#A2142F", "linestyle": "--", "linewidth": 1.0}))
    if result.get("trigger_t") is not None:
        marks.append((result["trigger_t"], "failsafe triggered", {"color": "#77AC30", "linestyle": "-", "linewidth": 1.0}))

    def vlines(lo, hi):
        return [Line([m, m], [lo, hi], label, style) for m, label, style in marks]

    hor = np.hypot(tr["x0"], tr["x1"])
    zmax = max(1.2, float(np.nanmax(tr["x2"])) + 0.1) if t.size else 1.2
    panels = [
        Panel(r"$p_z$ [m]", [Line(t, tr["x2"], "true", TRUE), Line(d["t"], d["p_z"], "estimate", ACTUAL),
                             Line(d["t"], d["ref_z"], "reference", DESIRED)] + vlines(-0.05, zmax)),
        Panel(r"$p_x, p_y$ [m]", [Line(t, tr["x0"], r"true $p_x$", {"color": "#0072BD"}),
                                  Line(t, tr["x1"], r"true $p_y$", {"color": "#D95319"})]
              + vlines(float(min(tr["x0"].min(), tr["x1"].min(), 0)) - 0.1 if t.size else -1,
                       float(max(tr["x0"].max(), tr["x1"].max(), 0)) + 0.1 if t.size else 1)),
        Panel("from home [m]", [Line(t, hor, "true horizontal distance", {"color": "#0072BD"})]
              + vlines(0.0, float(hor.max()) + 0.2 if t.size else 1.0),
              hlines=[(result["fence_m"], "geofence", LIMIT)] if result.get("fence_m") else []),
    ]
    bv = d["battery_v"]
    ok = np.isfinite(bv)
    if ok.any():
        panels.append(Panel("battery [V]", [Line(d["t"][ok], bv[ok], "pack voltage (DAQ)", ACTUAL)]
                            + vlines(float(bv[ok].min()) - 0.05, float(bv[ok].max()) + 0.05)))
    title = f"Failsafe: {result['title']} ({result['source']}): {result['action']}"
    return plot_time_series(out_path, panels, title)

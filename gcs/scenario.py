"""``gcs run FILE``: the thesis's experiments as scenarios, through the real processes.

A scenario file (TOML, under scenarios/) names an experiment type, a reference, a
world (true parameters away from nominal, wind, spawn) and one or more *cases* --
typically the controllers being compared. Each case is one lockstep flight through
sitl, onboard and the ground station over MAVLink: take off to the start point,
hover, then track the reference in Offboard mode (the ground station streams
SET_POSITION_TARGET_LOCAL_NED or SET_ATTITUDE_TARGET inside the lockstep barrier, at
50 Hz, with exact velocity/acceleration feed-forward). Entering Offboard starts the
controller afresh, so its time zero -- PPB funnels, parameter estimates -- is the
start of tracking, as in the thesis's simulations.

The evaluator of the experiment type (gcs/experiments.py) then reads the flight logs
and the sitl's ground truth, computes the metrics, checks the thesis's claims, and
draws the figures. The result is one JSON object:
``{"scenario", "passed", "metrics", "figures", "claims", "logs"}``.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
import time
import tomllib
from dataclasses import dataclass, field
from typing import Any, Optional

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from gcs import lockstep
from gcs.clock import Tick
from gcs.launcher import SwarmSpec
from gcs.references import AttitudeSine, reference_from
from gcs.session import VehicleSession
from protocol import flightlog, frames, params
from protocol.modes import FlightMode

M = mavlink
STREAM_HZ = 50.0
SETTLE_S = 2.0        # hover at the start point before tracking
PRESTREAM_S = 0.5     # setpoints flow before Offboard is requested (PX4 requires it)


class ScenarioError(ValueError):
    """A bad scenario file; the message names the key."""


@dataclass
class Case:
    name: str
    controller: str = "baseline"
    attitude_filter: str = "kalman"
    params: dict[str, float] = field(default_factory=dict)
    world: dict = field(default_factory=dict)
    label: str = ""


@dataclass
class Scenario:
    path: str
    name: str
    type: str
    description: str
    duration_s: float
    seed: int
    start: tuple[float, float, float]
    world: dict
    reference: Any
    cases: list[Case]
    settings: dict
    vehicle_type: str = "quad"
    formation: Optional[str] = None      # a formation file: every case flies the whole formation
    leader: dict = field(default_factory=dict)   # formation scenarios: how the leader is driven


def _num(v: Any, key: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ScenarioError(f"{key}: {v!r} is not a finite number")
    return float(v)


def load_scenario(path: str) -> Scenario:
    from gcs.experiments import EXPERIMENTS
    try:
        with open(path, "rb") as f:
            doc = tomllib.load(f)
    except OSError as exc:
        raise ScenarioError(f"{path}: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{path}: not valid TOML: {exc}") from None
    try:
        head = doc.get("scenario", {})
        typ = head.get("type")
        if typ not in EXPERIMENTS:
            raise ScenarioError(f"scenario.type must be one of {', '.join(EXPERIMENTS)}, got {typ!r}")
        dur = _num(head.get("duration_s", 60.0), "scenario.duration_s")
        if not 1.0 <= dur <= 3600.0:
            raise ScenarioError("scenario.duration_s must be within [1, 3600]")
        start = head.get("start", [0.0, 0.0, 1.0])
        if not isinstance(start, list) or len(start) != 3:
            raise ScenarioError("scenario.start: expected [x, y, z]")
        start = tuple(_num(x, "scenario.start") for x in start)
        vtype = head.get("vehicle_type", "quad")
        if vtype not in ("quad", "fixedwing"):
            raise ScenarioError("scenario.vehicle_type must be quad or fixedwing")
        if vtype == "quad" and not 0.3 <= start[2] <= 20.0:
            raise ScenarioError("scenario.start: altitude must be within [0.3, 20] m")
        try:
            ref = reference_from(doc.get("reference", {}))
        except ValueError as exc:
            raise ScenarioError(str(exc)) from None
        cases = []
        for i, c in enumerate(doc.get("case", [])):
            unknown = set(c) - {"name", "controller", "attitude_filter", "params", "world", "label"}
            if unknown:
                raise ScenarioError(f"case[{i}]: unknown key(s) {', '.join(sorted(unknown))}")
            if "name" not in c:
                raise ScenarioError(f"case[{i}]: needs a name")
            params = {k: _num(v, f"case[{i}].params.{k}") for k, v in c.get("params", {}).items()}
            cases.append(Case(c["name"], c.get("controller", "baseline"), c.get("attitude_filter", "kalman"),
                              params, c.get("world", {}), c.get("label", c["name"])))
        if not cases:
            raise ScenarioError("no [[case]] given")
        if len({c.name for c in cases}) != len(cases):
            raise ScenarioError("case names must be unique")
        form = head.get("formation")
        if form is not None:
            from gcs import formation as F
            base = os.path.dirname(os.path.abspath(path))
            cand = [form, os.path.join(base, form), os.path.join(base, "..", form)]
            form = next((c for c in cand if os.path.exists(c)), form)
            try:
                F.load(form)
            except F.FormationError as exc:
                raise ScenarioError(f"scenario.formation: {exc}") from None
        leader = doc.get("leader", {})
        if form is not None and leader.get("drive") not in ("algorithm1", "trajectory"):
            raise ScenarioError("leader.drive must be 'algorithm1' (waypoints from the reference) or 'trajectory'")
        return Scenario(path, head.get("name", os.path.splitext(os.path.basename(path))[0]), typ,
                        head.get("description", ""), dur, int(head.get("seed", 0)), start,
                        doc.get("world", {}), ref, cases, doc.get("settings", {}), vtype, form, leader)
    except ScenarioError as exc:
        raise ScenarioError(f"{path}: {exc}") from None


def _merge(a: dict, b: dict) -> dict:
    out = dict(a)
    for k, v in b.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


# --- one case: a lockstep offboard-tracking flight ------------------------------------------

@dataclass
class TrackingRun:
    """Arm, take off to the start point, settle, stream the reference, switch to Offboard,
    track for ``duration`` seconds of simulation time."""

    session: VehicleSession
    reference: Any
    start: tuple[float, float, float]
    duration_s: float
    airborne: bool = False        # a fixed-wing aircraft starts in flight: no takeoff
    phase: str = "connect"
    t_phase: float = 0.0
    t_track: Optional[float] = None
    error: Optional[str] = None
    _last_hb: float = -1.0
    _hb_at_track: int = 0

    @property
    def done(self) -> bool:
        return self.phase in ("done", "failed")

    def _to(self, phase: str, t: float) -> None:
        self.phase, self.t_phase = phase, t

    def _fail(self, why: str) -> None:
        self.error, self.phase = why, "failed"

    def _stream(self, t_ref: float) -> None:
        conn = self.session.conn
        if isinstance(self.reference, AttitudeSine):
            q = frames.quat_from_euler(*frames.euler_to_ned(*self.reference.attitude(t_ref)))
            conn.send(M.MAVLink_set_attitude_target_message(
                0, self.session.sysid, 1, 0b0100_0111, list(q), 0.0, 0.0, 0.0, 0.0))
            return
        p, v, a = self.reference.sample(t_ref)
        n, e, d = frames.enu_to_ned(p)
        vn, ve, vd = frames.enu_to_ned(v)
        an, ae, ad = frames.enu_to_ned(a)
        yaw = frames.euler_to_ned(0.0, 0.0, 0.0)[2]   # psi_d = 0, as in Section 4.4.1
        conn.send(M.MAVLink_set_position_target_local_ned_message(
            0, self.session.sysid, 1, M.MAV_FRAME_LOCAL_NED,
            M.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE, n, e, d, vn, ve, vd, an, ae, ad, yaw, 0.0))

    def on_tick(self, tick: Tick) -> None:
        t = tick.t
        s, v = self.session, self.session.view
        conn = s.conn
        if t - self._last_hb >= 1.0:
            conn.heartbeat()
            self._last_hb = t
        el = t - self.t_phase
        ph = self.phase
        if ph == "connect":
            if v.heartbeat and v.sensors_healthy & M.MAV_SYS_STATUS_PREARM_CHECK:
                self._to("arm", t)
            elif el > 20:
                self._fail("vehicle never reported healthy sensors")
        elif ph == "arm":
            r = conn.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            if r == M.MAV_RESULT_ACCEPTED:
                self._to("prestream" if self.airborne else "takeoff", t)
            elif el > 10:
                self._fail(f"arming refused ({r})")
        elif ph == "takeoff":
            params.set(conn, "MIS_TAKEOFF_ALT", self.start[2])   # then NaN = "the default"
            r = conn.command_long(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, math.nan)
            if r != M.MAV_RESULT_ACCEPTED:
                return self._fail(f"takeoff refused ({r})")
            self._to("climb", t)
        elif ph == "climb":
            if v.landed_state == M.MAV_LANDED_STATE_IN_AIR and abs(v.p[2] - self.start[2]) < 0.1:
                self._to("settle", t)
            elif el > 30:
                self._fail(f"did not reach the start altitude (at {v.p})")
        elif ph == "settle":
            if el >= SETTLE_S:
                self._to("prestream", t)
        elif ph == "prestream":
            self._stream(0.0)
            if el >= PRESTREAM_S:
                r = conn.command_long(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                      *FlightMode.OFFBOARD.value)
                if r != M.MAV_RESULT_ACCEPTED:
                    return self._fail(f"Offboard refused ({r}): {v.texts[-1:] }")
                self.t_track = t
                self._hb_at_track = v.heartbeats
                self._to("track", t)
        elif ph == "track":
            if el >= self.duration_s:
                self._to("done", t)
                return
            if not v.armed and v.heartbeats > self._hb_at_track:   # a heartbeat since tracking began
                return self._fail(f"disarmed during tracking at t={el:.1f} s")
            # the setpoint for the next tick's time: the vehicle extrapolates in between
            self._stream(el + 1.0 / STREAM_HZ)


def fly_case(scn: Scenario, case: Case, out_dir: str, seed: int, port_offset: int,
             tick_timeout_s: float = 30.0) -> dict:
    """One lockstep flight; returns where its logs went and when tracking started."""
    os.makedirs(out_dir, exist_ok=True)
    world = _merge(scn.world, case.world)
    spawn_z = scn.start[2] if scn.vehicle_type == "fixedwing" else 0.0
    world = _merge(world, {"vehicle": [{"spawn": [scn.start[0], scn.start[1], spawn_z]}]}) \
        if "vehicle" not in world else world
    world_path = os.path.join(out_dir, "world.json")
    with open(world_path, "w") as f:
        json.dump(world, f)
    spec = SwarmSpec(vehicles=1, lockstep=True, wait_clock=True, tick_hz=STREAM_HZ, seed=seed,
                     port_offset=port_offset, controller=case.controller,
                     attitude_filter=case.attitude_filter, world=world_path, log_dir=out_dir,
                     onboard_params=[f"{k}={v!r}" for k, v in case.params.items()],
                     vehicle_type=scn.vehicle_type)
    holder: dict = {}

    class Script:
        done = False

        def on_tick(self, tick, sessions):
            run = holder.get("run") or holder.setdefault("run", TrackingRun(
                sessions[0], scn.reference, scn.start, scn.duration_s,
                airborne=scn.vehicle_type == "fixedwing"))
            run.on_tick(tick)
            self.done = run.done

    try:
        res = lockstep.run(spec, Script(), tick_timeout_s)
    except lockstep.LockstepError as exc:
        raise RuntimeError(f"case {case.name}: {exc}") from None
    run, swarm, tick = holder["run"], res.swarm, res.tick
    return {"case": case.name, "error": run.error, "t_track": run.t_track,
            "flight_log": swarm.flight_logs[0], "truth_log": swarm.truth_log, "tlog": res.tlog,
            "world": world,
            **res.timing()}


# --- logs -> aligned arrays ----------------------------------------------------------------------

@dataclass
class CaseData:
    """The tracking window of one case: onboard log and ground truth, frame by frame."""

    name: str
    label: str
    controller: str
    t: np.ndarray              # s since tracking started
    log: np.ndarray            # onboard flight-log records (structured)
    p: np.ndarray              # true position (N, 3)
    euler: np.ndarray          # true attitude (N, 3)
    ref: np.ndarray            # reference position (N, 3)
    euler_d: np.ndarray        # desired attitude (N, 3)
    u: np.ndarray              # (N, 4)
    world: dict

    def term(self, name: str) -> Optional[np.ndarray]:
        key = f"term_{name}"
        return self.log[key] if key in self.log.dtype.names else None


def load_case(run: dict, case: Case) -> CaseData:
    _, log = flightlog.read(run["flight_log"])
    _, truth = flightlog.read(run["truth_log"])
    truth = truth[truth["vehicle"] == 0]
    offboard = np.flatnonzero(log["task"] == 7)   # onboard.recorder.TASKS.index("offboard")
    if offboard.size == 0:
        raise RuntimeError(f"case {case.name}: the vehicle never tracked in Offboard")
    t0_us = int(log["time_usec"][offboard[0]])
    log = log[log["time_usec"] >= t0_us]
    tu = np.round(truth["t"] * 1e6).astype(np.int64)
    idx = np.searchsorted(tu, log["time_usec"].astype(np.int64))
    ok = (idx < len(tu)) & (tu[np.minimum(idx, len(tu) - 1)] == log["time_usec"].astype(np.int64))
    log, idx = log[ok], idx[ok]
    tr = truth[idx]
    col = lambda a, names: np.stack([a[n] for n in names], axis=1).astype(float)
    return CaseData(case.name, case.label, case.controller, (log["time_usec"] - t0_us) * 1e-6, log,
                    col(tr, ("x0", "x1", "x2")), col(tr, ("x3", "x4", "x5")),
                    col(log, ("ref_x", "ref_y", "ref_z")), col(log, ("phi_d", "theta_d", "psi_d")),
                    col(log, ("u_phi", "u_theta", "u_psi", "u_z")), run["world"])


# --- the whole scenario ----------------------------------------------------------------------

def run_scenario(scn: Scenario, out_dir: Optional[str] = None, seed: Optional[int] = None,
                 port_offset: int = 0) -> dict:
    from gcs.experiments import EXPERIMENTS
    out_dir = out_dir or tempfile.mkdtemp(prefix=f"qball-{scn.name}-")
    seed = scn.seed if seed is None else seed
    runs, data = {}, {}
    t0 = time.monotonic()
    if scn.formation is not None:
        return _run_formation_scenario(scn, out_dir, seed, port_offset, t0)
    for k, case in enumerate(scn.cases):
        r = fly_case(scn, case, os.path.join(out_dir, case.name), seed, port_offset)
        runs[case.name] = r
        if r["error"] is None:
            data[case.name] = load_case(r, case)
    failed = {n: r["error"] for n, r in runs.items() if r["error"]}
    metrics, claims, figures = EXPERIMENTS[scn.type](scn, data, out_dir) if not failed else ({}, {}, [])
    return {"scenario": scn.name, "type": scn.type, "passed": bool(claims) and all(claims.values()) and not failed,
            "metrics": metrics, "claims": claims, "figures": figures, "failed_cases": failed,
            "seed": seed, "duration_s": scn.duration_s, "out_dir": out_dir,
            "logs": {n: {"flight_log": r["flight_log"], "truth_log": r["truth_log"], "tlog": r["tlog"]}
                     for n, r in runs.items()},
            "tlog": [r["tlog"] for r in runs.values()],
            "flight_logs": [r["flight_log"] for r in runs.values()],
            "wall_time_s": time.monotonic() - t0}


def _run_formation_scenario(scn: Scenario, out_dir: str, seed: int, port_offset: int, t0: float) -> dict:
    """Every case flies the whole formation (all vehicles with the case's controller)."""
    from gcs import formation as F
    from gcs.experiments import EXPERIMENTS
    from gcs.missions import DEFAULT_HOME
    from gcs.supervisor import Target
    from gcs.swarmfly import FlightError, fly_formation
    form = F.load(scn.formation)
    ref = scn.reference
    lead = scn.leader
    results, failed = {}, {}
    for case in scn.cases:
        kw = {}
        if lead["drive"] == "algorithm1":
            ts = float(lead.get("ts_s", 0.05))
            n = int(round(scn.duration_s / ts)) + 1
            kw["waypoints"] = [ref.sample(k * ts)[0] for k in range(n)]
            kw["tick_hz"] = 1.0 / ts          # Algorithm 1 advances at most one waypoint per instant
        else:
            kw["leader_ref"] = lambda t, r=ref: Target(*[tuple(x) for x in r.sample(t)[:2]])
        spec = SwarmSpec(seed=seed, port_offset=port_offset, controller=case.controller,
                         attitude_filter=case.attitude_filter, log_dir=os.path.join(out_dir, case.name),
                         onboard_params=[f"{k}={v!r}" for k, v in case.params.items()],
                         vehicle_type=scn.vehicle_type)
        try:
            results[case.name] = fly_formation([], DEFAULT_HOME, form, spec, duration_s=scn.duration_s,
                                               altitude_m=scn.start[2], world=_merge(scn.world, case.world), **kw)
        except FlightError as exc:
            failed[case.name] = str(exc)
            continue
        if results[case.name]["error"]:
            failed[case.name] = results[case.name]["error"]
    metrics, claims, figures = (EXPERIMENTS[scn.type](scn, results, out_dir, form) if not failed else ({}, {}, []))
    return {"scenario": scn.name, "type": scn.type, "passed": bool(claims) and all(claims.values()) and not failed,
            "metrics": metrics, "claims": claims, "figures": figures, "failed_cases": failed, "seed": seed,
            "duration_s": scn.duration_s, "out_dir": out_dir,
            "logs": {n: {"flight_logs": r["flight_logs"], "truth_log": r["truth_log"], "tlog": r["tlog"]}
                     for n, r in results.items()},
            "tlog": [r["tlog"] for r in results.values()],
            "flight_logs": [p for r in results.values() for p in r["flight_logs"]],
            "wall_time_s": time.monotonic() - t0}

"""``gcs``: the ground station command line.

    gcs demo                                   fly the default mission headless, summarise
    gcs fly [MISSION] [--seed S] [--json]      the same with your mission / options
    gcs run SCENARIO.toml [--json] [--seed S]  a thesis experiment (scenarios/), figures + claims
    gcs swarm launch --vehicles N [--lockstep | --realtime] [--seed S]
    gcs swarm stop | gcs swarm status
    gcs mission upload FILE --vehicle I        (.plan or plain waypoint list)
    gcs mission download --vehicle I | gcs mission clear --vehicle I | gcs mission start
    gcs arm | disarm | takeoff [--alt M] | land | rtl | mode NAME   [--vehicle I]
    gcs param list | get NAME | set NAME VALUE   [--vehicle I]
    gcs status [--vehicle I]
    gcs log replay FILE.tlog [--speed X] | rerun FILE.qlog | plot FILE... -o DIR | summary FILE...
    gcs keys generate --vehicle I | --vehicles N | list | show --vehicle I | remove

Vehicles are numbered from 0 (MAVLink system id = index + 1). One-shot commands talk
to a running vehicle through its ground-station port 18570+i from an ephemeral port.
Exit codes: 0 success, 1 the vehicle refused or the flight failed, 2 bad input,
3 no answer.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import signal
import tempfile
import sys
import time
from typing import Optional

from pymavlink.dialects.v20 import common as mavlink

from gcs import keys as keystore
from gcs import missions
from gcs.launcher import Swarm, SwarmSpec, stop_recorded, state_path
from gcs.session import VehicleSession
from protocol import mission as mp
from protocol import params as pp, rtsched
from protocol.client import CommandTimeout, result_name
from protocol.modes import MODE_BY_NAME, FlightMode
from protocol.ports import PortPlan

M = mavlink
log = logging.getLogger("gcs")


class CliError(Exception):
    def __init__(self, msg: str, code: int = 2):
        super().__init__(msg)
        self.code = code


# --- helpers ----------------------------------------------------------------------------------

def _signing_key(args, sysid: int) -> Optional[bytes]:
    try:
        return keystore.session_key(sysid, getattr(args, "signing", False), args.port_offset,
                                    getattr(args, "keys_dir", None))
    except keystore.KeyStoreError as exc:
        raise CliError(str(exc), exc.code) from None


def _signing_keys_dir(args, n: int) -> str:
    """``--signing`` on fly / swarm launch: the key store, with keys for vehicles 0..n-1."""
    try:
        return keystore.KeyStore(args.keys_dir).ensure(range(1, n + 1))
    except keystore.KeyStoreError as exc:
        raise CliError(str(exc), exc.code) from None


def _connect(args) -> VehicleSession:
    ports = PortPlan(offset=args.port_offset)
    s = VehicleSession(args.vehicle, ports, signing_key=_signing_key(args, args.vehicle + 1))
    if not s.connect(timeout=args.timeout):
        sig = s.conn.link.signing
        s.close()
        hint = ""
        if sig is not None and sig.stats.rejected:
            hint = (f"; signing with the key store's key, {sig.stats.rejected} frames from it refused "
                    f"({sig.stats.breakdown()}): --no-signing if the vehicle does not sign")
        raise CliError(f"vehicle {args.vehicle} (system id {args.vehicle + 1}) does not answer on "
                       f"udp 127.0.0.1:{ports.gcs_local(args.vehicle)}; is the swarm running?{hint}", 3)
    s.drain()
    return s


def _command(args, cmd: int, *params: float, what: str) -> int:
    s = _connect(args)
    try:
        r = s.conn.command_long(cmd, *params)
    except CommandTimeout as exc:
        raise CliError(str(exc), 3) from None
    finally:
        s.drain()
        s.close()
    texts = s.view.texts[-1:] if r != M.MAV_RESULT_ACCEPTED else []
    print(f"vehicle {args.vehicle}: {what}: {result_name(r)}" + (f" ({texts[0]})" if texts else ""))
    return 0 if r == M.MAV_RESULT_ACCEPTED else 1


def _spec_from(args, vehicles: int) -> SwarmSpec:
    return SwarmSpec(vehicles=vehicles, seed=args.seed, port_offset=args.port_offset,
                     controller=args.controller, attitude_filter=args.attitude_filter,
                     world=args.world, log_dir=getattr(args, "log_dir", None))


# --- fly / demo ---------------------------------------------------------------------------------

def _save_formation(f) -> str:
    """Write a generated formation as a file, so status and the supervisor find it."""
    path = os.path.join(tempfile.mkdtemp(prefix="qball-formation-"), f"{f.name}.toml")
    lines = [f'[formation]\nname = "{f.name}"\ndimension = {f.dimension}\n']
    for m in f.members:
        lines.append(f'[[vehicle]]\nid = {m.id}\nrole = "{m.role}"\n')
    for e in f.edges:
        lines.append(f"[[edge]]\nfrom = {e.follower}\nto = {e.neighbour}\n"
                     f"offset = [{', '.join(repr(x) for x in e.offset)}]\n")
    with open(path, "w") as fh:
        fh.write("\n".join(lines))
    return path


def _write_spawn_world(f, vehicle_type: str) -> str:
    """A sitl world file placing the vehicles in the formation's shape."""
    z0 = 100.0 if vehicle_type == "fixedwing" else 0.0
    spawns = f.spawns(leader_spawn=(0.0, 0.0, z0))
    path = os.path.join(tempfile.mkdtemp(prefix="qball-world-"), "world.json")
    with open(path, "w") as fh:
        json.dump({"vehicle": [{"spawn": list(spawns[m.id])} for m in f.members]}, fh)
    return path


def _load_plan(path: Optional[str]) -> missions.Plan:
    try:
        return missions.load(path) if path else missions.load_default()
    except missions.MissionFileError as exc:
        raise CliError(str(exc)) from None


def cmd_fly(args) -> int:
    from gcs.fly import FlightError, fly
    plan = _load_plan(args.mission)
    if not plan.mission:
        raise CliError(f"{plan.source}: no mission items")
    n = getattr(args, "vehicles", 1)
    spec = _spec_from(args, n)
    spec.serial_daq = getattr(args, "serial", False)
    if getattr(args, "signing", None):
        spec.signing_keys_dir = _signing_keys_dir(args, n)
    try:
        if n > 1 or getattr(args, "formation", None):
            out = _fly_formation(args, plan, spec)
        else:
            out = fly(plan.mission, plan.home, spec)
    except FlightError as exc:
        raise CliError(f"flight failed: {exc}", 1) from None
    out["mission"] = plan.source
    out.pop("series", None)
    if args.json:
        print(json.dumps(out))
    elif "vehicles" in out:
        ok = "all landed" if out["landed"] else f"NOT all landed ({out['error']})"
        print(f"formation {out['formation']} of {len(out['vehicles'])}: leader reached "
              f"{out['waypoints_reached']}/{out['waypoints_total']} waypoints, {ok}")
        print(f"  leader tracking error: rms {out['rms_tracking_error_m']:.3f} m; formation edge error: "
              f"max {out['edge_error_max_m']:.3f} m, rms {out['edge_error_rms_m']:.3f} m")
        for v in out["vehicles"]:
            fe = f", follow error rms {v['follow_error_rms_m']:.3f} m" if v["follow_error_rms_m"] is not None else ""
            print(f"  vehicle {v['sysid']} ({v['role']}): {'landed' if v['landed'] else 'NOT landed'}{fe}")
        print(f"  {out['sim_time_s']:.1f} s simulated in {out['wall_time_s']:.1f} s "
              f"(x{out['real_time_factor']:.1f} real time), seed {out['seed']}")
        return 0 if out["landed"] else 1
    else:
        ok = "landed" if out["landed"] else f"NOT landed ({out['error']})"
        print(f"mission {plan.source}: {out['waypoints_reached']}/{out['waypoints_total']} waypoints "
              f"reached, {ok}")
        print(f"  tracking error: rms {out['rms_tracking_error_m']:.3f} m, "
              f"max {out['max_tracking_error_m']:.3f} m (cross-track, ground truth)")
        print(f"  closest approach per waypoint (m): {out['closest_approach_m']}")
        print(f"  {out['sim_time_s']:.1f} s simulated in {out['wall_time_s']:.1f} s "
              f"(x{out['real_time_factor']:.1f} real time), seed {out['seed']}")
        print(f"  flight logs: {', '.join(out['flight_logs'])}")
    return 0 if out["landed"] and out["waypoints_reached"] == out["waypoints_total"] else 1


def cmd_run(args) -> int:
    from gcs.scenario import ScenarioError, load_scenario, run_scenario
    try:
        scn = load_scenario(args.file)
    except ScenarioError as exc:
        raise CliError(str(exc)) from None
    out = run_scenario(scn, out_dir=args.out_dir, seed=args.seed, port_offset=args.port_offset)
    if args.json:
        print(json.dumps(out))
    else:
        print(f"scenario {out['scenario']} ({scn.description}): {'PASSED' if out['passed'] else 'NOT PASSED'}")
        for name, err in out["failed_cases"].items():
            print(f"  case {name} failed: {err}")
        for claim, ok in out["claims"].items():
            print(f"  {'holds ' if ok else 'FAILS '} {claim}")
        for k, v in out["metrics"].items():
            print(f"  {k:<40} {v}")
        print(f"  figures: {', '.join(out['figures']) or 'none'}")
        print(f"  output: {out['out_dir']} ({out['wall_time_s']:.1f} s wall)")
    return 0 if out["passed"] else 1


def _fly_formation(args, plan, spec):
    from gcs import formation as F
    from gcs.swarmfly import fly_formation
    n = spec.vehicles
    try:
        f = F.load(args.formation) if args.formation else F.default(n, spacing_m=args.spacing)
    except F.FormationError as exc:
        raise CliError(str(exc)) from None
    if args.formation and n > 1 and len(f.members) != n:
        raise CliError(f"--vehicles {n} but {args.formation} has {len(f.members)} vehicles")
    return fly_formation(plan.mission, plan.home, f, spec)


# --- swarm --------------------------------------------------------------------------------------

def cmd_swarm_launch(args) -> int:
    spec = _spec_from(args, args.vehicles)
    spec.lockstep = args.lockstep
    spec.speed = args.speed
    spec.rt_priority = args.rt_priority
    spec.quiet = not args.verbose
    spec.vehicle_type = args.type
    if args.vehicles < 1:
        raise CliError("--vehicles must be at least 1")
    if args.formation or args.vehicles > 1:
        from gcs import formation as F
        try:
            f = (F.load(args.formation) if args.formation else
                 F.default(args.vehicles, dimension=2 if args.type == "fixedwing" else 3,
                           spacing_m=100.0 if args.type == "fixedwing" else 2.0) if args.vehicles >= (3 if args.type == "fixedwing" else 4)
                 else None)
        except F.FormationError as exc:
            raise CliError(str(exc)) from None
        if f is not None:
            if args.formation and len(f.members) != args.vehicles:
                raise CliError(f"--vehicles {args.vehicles} but {args.formation} has {len(f.members)}")
            spec.world = _write_spawn_world(f, args.type)
            spec.formation_path = args.formation or _save_formation(f)
            spec.roles = [m.role for m in f.members]
    spec.bus_swarm = "default"   # every vehicle publishes its state on the zenoh bus
    if args.signing:
        spec.signing_keys_dir = _signing_keys_dir(args, args.vehicles)
    swarm = Swarm(spec)
    stop = []
    signal.signal(signal.SIGTERM, lambda *a: stop.append(1))
    signal.signal(signal.SIGINT, lambda *a: stop.append(1))
    swarm.start()
    p = swarm.ports
    print(f"swarm of {args.vehicles} on {'lockstep' if args.lockstep else 'real time'} sitl "
          f"(seed {args.seed}); Ctrl-C or 'gcs swarm stop' ends it")
    print(f"zenoh swarm bus: swarm {spec.bus_swarm!r}, connect to {p.bus_endpoint} "
          f"(python -m protocol.bus watch --connect {p.bus_endpoint} --swarm {spec.bus_swarm})")
    if spec.signing_keys_dir:
        print(f"MAVLink signing: vehicles accept only frames signed with their keys in "
              f"{spec.signing_keys_dir} (gcs commands use them; MAVSDK cannot sign)")
    print(f"{'vehicle':>7} {'sysid':>5}  {'MAVSDK/API (udpin)':<20} {'QGC/GCS':<24} {'DAQ':<8}")
    for i in range(args.vehicles):
        print(f"{i:>7} {i + 1:>5}  udpin://127.0.0.1:{p.api_remote(i):<6}   "
              f"udp 14550 / {p.host}:{p.gcs_local(i):<6}  {p.daq(i)}")
    sys.stdout.flush()
    try:
        reported: set = set()
        while not stop:
            dead = swarm.dead()
            if swarm.sitl.poll() is not None or (dead and all(p.poll() is not None for p in swarm.onboard)):
                print(f"process(es) exited: {', '.join(dead)}; stopping the swarm", file=sys.stderr)
                break
            for d in dead:   # one vehicle's crash does not take the others down
                if d not in reported:
                    reported.add(d)
                    print(f"process exited: {d}; the other vehicles keep running "
                          f"('gcs swarm status' shows it dead)", file=sys.stderr)
            time.sleep(0.2)
    finally:
        swarm.stop()
    print("swarm stopped")
    return 0


def cmd_swarm_stop(args) -> int:
    pids = stop_recorded(args.port_offset)
    if not pids:
        print(f"no swarm recorded in {state_path(args.port_offset)}")
        return 1
    print(f"stopped {len(pids)} process(es)")
    return 0


def _recorded_swarm(offset: int) -> dict:
    try:
        with open(state_path(offset)) as f:
            return json.load(f)
    except (OSError, ValueError):
        return {}


def _leader_index(offset: int) -> int:
    """The vehicle index of the recorded swarm's formation leader (``--leader``)."""
    from gcs import formation as F
    path = _recorded_swarm(offset).get("formation")
    if not path:
        raise CliError(f"--leader: no formation recorded for a swarm on port offset {offset} "
                       "(launch it with --formation FILE or --vehicles 4 or more)")
    try:
        return F.load(path).leader - 1
    except F.FormationError as exc:
        raise CliError(f"--leader: {exc}") from None


def cmd_status(args) -> int:
    from gcs import formation as F
    from gcs.swarmops import status
    st = _recorded_swarm(args.port_offset)
    n = st.get("vehicles", 1)
    if getattr(args, "vehicle_given", False):
        n = args.vehicle + 1
    form = None
    if st.get("formation"):
        try:
            form = F.load(st["formation"])
        except F.FormationError:
            form = None
    keys = {i + 1: _signing_key(args, i + 1) for i in range(n)}
    return status(n, PortPlan(offset=args.port_offset), form, getattr(args, "watch", False), args.timeout,
                  keys)


def cmd_formation_start(args) -> int:
    from gcs import formation as F
    from gcs.swarmops import formation_start
    rec = _recorded_swarm(args.port_offset)
    path = args.file or rec.get("formation")
    try:
        if path:
            f = F.load(path)
        elif rec.get("vehicles", 0) >= 4:
            f = F.default(rec["vehicles"], spacing_m=2.0)   # what `swarm launch --vehicles N` spawned
        else:
            raise CliError("no formation file given and no swarm of 4 or more vehicles recorded")
    except F.FormationError as exc:
        raise CliError(str(exc)) from None
    try:
        swarm = _recorded_swarm(args.port_offset).get("bus_swarm")
        keys = {m.id: _signing_key(args, m.id) for m in f.members}
        return formation_start(f, PortPlan(offset=args.port_offset), args.altitude, args.rate, swarm, keys)
    except RuntimeError as exc:
        raise CliError(str(exc), 3) from None


def cmd_formation_stop(args) -> int:
    from gcs.swarmops import formation_stop
    return formation_stop(args.port_offset)


# --- mission ------------------------------------------------------------------------------------

def cmd_mission_upload(args) -> int:
    plan = _load_plan(args.file)
    s = _connect(args)
    try:
        mp.upload(s.conn, plan.mission)
        for mtype, items in ((mp.FENCE, plan.fence), (mp.RALLY, plan.rally)):
            if items:
                mp.upload(s.conn, items, mission_type=mtype)
    except mp.MissionError as exc:
        raise CliError(f"vehicle {args.vehicle} refused the mission: {exc}", 1) from None
    finally:
        s.close()
    print(f"vehicle {args.vehicle}: uploaded {len(plan.mission)} mission items from {plan.source}")
    return 0


def cmd_mission_download(args) -> int:
    s = _connect(args)
    try:
        items = mp.download(s.conn)
    except mp.MissionError as exc:
        raise CliError(str(exc), 1) from None
    finally:
        s.close()
    if args.output:
        missions.save_plan(args.output, items, missions.DEFAULT_HOME)
        print(f"vehicle {args.vehicle}: {len(items)} items written to {args.output}")
    else:
        for it in items:
            print(f"{it.seq:3} cmd {it.command:3} frame {it.frame} "
                  f"p=({it.param1:g},{it.param2:g},{it.param3:g},{it.param4:g}) x={it.x} y={it.y} z={it.z:g}")
    return 0


def cmd_mission_clear(args) -> int:
    s = _connect(args)
    try:
        mp.clear(s.conn)
    except mp.MissionError as exc:
        raise CliError(str(exc), 1) from None
    finally:
        s.close()
    print(f"vehicle {args.vehicle}: mission cleared")
    return 0


# --- params -------------------------------------------------------------------------------------

def cmd_param(args) -> int:
    s = _connect(args)
    try:
        if args.action == "list":
            for name, value in pp.list_all(s.conn).items():
                print(f"{name:<16} {value}")
        elif args.action == "get":
            print(f"{args.name} = {pp.get(s.conn, args.name)}")
        else:
            try:
                value = float(args.value)
            except ValueError:
                raise CliError(f"{args.value!r} is not a number") from None
            print(f"{args.name} = {pp.set(s.conn, args.name, value)}")
    except pp.ParamError as exc:
        raise CliError(f"vehicle {args.vehicle}: {exc}", 1) from None
    except TimeoutError as exc:
        raise CliError(str(exc), 3) from None
    finally:
        s.close()
    return 0


# --- parser -------------------------------------------------------------------------------------

def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="gcs", description="Qball-X4 ground station",
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog=__doc__.split("\n\n", 1)[1])
    ap.add_argument("-v", "--verbose", action="store_true")
    sub = ap.add_subparsers(dest="cmd", required=True)

    def common(p, vehicle=True):
        p.add_argument("--port-offset", type=int, default=0, help="shift every port (default 0)")
        p.add_argument("--timeout", type=float, default=3.0, help="seconds to wait for the vehicle")
        if vehicle:
            who = p.add_mutually_exclusive_group()
            who.add_argument("--vehicle", type=int, default=0, help="vehicle index (default 0)")
            who.add_argument("--leader", action="store_true",
                             help="the leader of the running swarm's formation")
            keystore.add_signing_args(p)
        return p

    def sim(p):
        p.add_argument("--seed", type=int, default=0)
        p.add_argument("--controller", default="baseline")
        p.add_argument("--attitude-filter", default="kalman", choices=("kalman", "complementary"))
        p.add_argument("--world", help="sitl world TOML (true parameters, wind, sensors)")
        return p

    for name, help_ in (("demo", "fly the default mission headless and summarise"),
                        ("fly", "launch, upload, fly and land headless in lockstep")):
        p = sim(common(sub.add_parser(name, help=help_), vehicle=False))
        if name == "fly":
            p.add_argument("mission", nargs="?", help=".plan or waypoint list (default: 2 m square)")
            p.add_argument("--json", action="store_true", help="print one JSON object")
            p.add_argument("--serial", action="store_true",
                           help="carry the DAQ link over a pseudo-terminal serial line")
            p.add_argument("--vehicles", type=int, default=1, help="fly a formation of N (the leader flies the mission)")
            p.add_argument("--formation", help="formation TOML (default: the 5.8.4 triangle strip)")
            p.add_argument("--spacing", type=float, default=2.0, help="default formation spacing d*, m (default 2)")
            keystore.add_signing_args(p, launch=True)
        p.add_argument("--log-dir", help="where the flight logs go (default: a new temp dir)")
        p.set_defaults(func=cmd_fly)
        if name == "demo":
            p.set_defaults(mission=None, json=False, serial=False)

    p = common(sub.add_parser("run", help="run a thesis scenario (scenarios/*.toml) in lockstep"), vehicle=False)
    p.add_argument("file")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--seed", type=int, help="override the scenario's seed")
    p.add_argument("-o", "--out-dir", help="where logs and figures go (default: a new temp dir)")
    p.set_defaults(func=cmd_run)

    sw = sub.add_parser("swarm", help="SITL swarm processes").add_subparsers(dest="swarm_cmd", required=True)
    p = sim(common(sw.add_parser("launch", help="start sitl and onboard processes"), vehicle=False))
    p.add_argument("--vehicles", type=int, default=1)
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--lockstep", action="store_true", default=False)
    mode.add_argument("--realtime", dest="lockstep", action="store_false")
    p.add_argument("--speed", type=float, default=1.0, help="real-time speed factor")
    p.add_argument("--rt-priority", type=rtsched.priority_arg, default=rtsched.DEFAULT_PRIORITY, metavar="P",
                   help=f"real time: sitl and onboard loops under SCHED_FIFO at priority P where "
                        f"permitted (default {rtsched.DEFAULT_PRIORITY}; 0: normal scheduling)")
    p.add_argument("--log-dir", help="write flight logs here")
    p.add_argument("--type", choices=("quad", "fixedwing"), default="quad")
    p.add_argument("--formation", help="formation TOML: vehicles spawn in its shape")
    keystore.add_signing_args(p, launch=True)
    p.set_defaults(func=cmd_swarm_launch)
    common(sw.add_parser("stop", help="stop the recorded swarm"), vehicle=False).set_defaults(func=cmd_swarm_stop)
    p = common(sw.add_parser("status", help="one row per vehicle: role, mode, state, position, "
                                         "tracking and formation error, link"), vehicle=False)
    p.add_argument("--watch", action="store_true", help="refresh every second (Ctrl-C ends)")
    keystore.add_signing_args(p)
    p.set_defaults(func=cmd_status)

    fo = sub.add_parser("formation", help="leader-follower formation supervisor (real time)")
    fo = fo.add_subparsers(dest="formation_cmd", required=True)
    p = common(fo.add_parser("start", help="take off, engage the followers, supervise until stopped "
                                          "(states from the zenoh swarm bus)"), vehicle=False)
    p.add_argument("file", nargs="?", help="formation TOML (default: the swarm's own)")
    p.add_argument("--altitude", type=float, default=1.0, help="takeoff altitude, m")
    p.add_argument("--rate", type=float, default=25.0, help="supervisor rate, Hz")
    keystore.add_signing_args(p)
    p.set_defaults(func=cmd_formation_start)
    common(fo.add_parser("stop", help="stop the running supervisor (followers hold)"),
           vehicle=False).set_defaults(func=cmd_formation_stop)

    mi = sub.add_parser("mission", help="mission protocol").add_subparsers(dest="mission_cmd", required=True)
    p = common(mi.add_parser("upload", help="upload a .plan or waypoint list"))
    p.add_argument("file")
    p.set_defaults(func=cmd_mission_upload)
    p = common(mi.add_parser("download", help="download the vehicle's mission"))
    p.add_argument("-o", "--output", help="save as a .plan")
    p.set_defaults(func=cmd_mission_download)
    common(mi.add_parser("clear")).set_defaults(func=cmd_mission_clear)
    common(mi.add_parser("start", help="start the mission (arm first)")).set_defaults(
        func=lambda a: _command(a, M.MAV_CMD_MISSION_START, 0, 0, what="mission start"))

    common(sub.add_parser("arm")).set_defaults(
        func=lambda a: _command(a, M.MAV_CMD_COMPONENT_ARM_DISARM, 1, what="arm"))
    p = common(sub.add_parser("disarm"))
    p.add_argument("--force", action="store_true")
    p.set_defaults(func=lambda a: _command(a, M.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                           21196 if a.force else 0, what="disarm"))
    p = common(sub.add_parser("takeoff"))
    p.add_argument("--alt", type=float, help="altitude over home, m (default MIS_TAKEOFF_ALT)")
    p.set_defaults(func=cmd_takeoff)
    common(sub.add_parser("land")).set_defaults(func=lambda a: _command(a, M.MAV_CMD_NAV_LAND, what="land"))
    common(sub.add_parser("rtl", help="return to launch")).set_defaults(
        func=lambda a: _command(a, M.MAV_CMD_NAV_RETURN_TO_LAUNCH, what="return"))
    p = common(sub.add_parser("mode", help="set flight mode: " + ", ".join(m.label for m in FlightMode)))
    p.add_argument("name")
    p.set_defaults(func=cmd_mode)
    p = common(sub.add_parser("param", help="parameter protocol"))
    p.add_argument("action", choices=("list", "get", "set"))
    p.add_argument("name", nargs="?")
    p.add_argument("value", nargs="?")
    p.set_defaults(func=cmd_param)
    common(sub.add_parser("status", help="vehicle status")).set_defaults(func=cmd_status, vehicle_given=True)
    keystore.add_parser(sub)

    lg = sub.add_parser("log", help="telemetry and flight logs: replay, rerun, plot, summary (docs/logs.md)")
    lg = lg.add_subparsers(dest="log_cmd", required=True)
    p = lg.add_parser("replay", help="play a .tlog back as live MAVLink from the vehicles' own ports")
    p.add_argument("file", help=".tlog")
    p.add_argument("--speed", type=_replay_speed, default=1.0, help="0.1 .. any, or max / 0: as fast as possible")
    p.add_argument("--start", type=float, default=0.0, metavar="T", help="skip the first T seconds of the log")
    p.add_argument("--to", metavar="URL", help="send to this link URL instead (udpout:HOST:PORT, udpin:, udp:, serial:)")
    p.add_argument("--port-offset", type=int, default=0, help="shift the vehicle ports (default 0)")
    p.add_argument("--progress", action="store_true", help="progress bar on stderr even when it is not a terminal")
    p.add_argument("--json", action="store_true", help="print the replay's statistics as one JSON object")
    p.set_defaults(func=cmd_log_replay)
    p = lg.add_parser("rerun", help="re-run a .qlog's sensor frames through the onboard code; check the PWM")
    p.add_argument("file", help="onboard flight log (.qlog)")
    p.add_argument("--controller", help="re-run through this controller instead (open loop)")
    p.add_argument("--param", action="append", default=[], metavar="K=V", help="with other parameters (open loop)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_log_rerun)
    p = lg.add_parser("plot", help="thesis-style PNG figures of a flight")
    p.add_argument("files", nargs="+", help=".qlog files, a log directory, or gcs fly/run --json output")
    p.add_argument("-o", "--out-dir", required=True)
    p.set_defaults(func=cmd_log_plot)
    p = lg.add_parser("summary", help="numbers of a flight (.qlog) and of telemetry logs (.tlog)")
    p.add_argument("files", nargs="+", help=".qlog/.tlog files, a log directory, or gcs fly/run --json output")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_log_summary)
    return ap


# --- log ----------------------------------------------------------------------------------------

def _replay_speed(text: str) -> float:
    if text.lower() in ("max", "0"):
        return 0.0
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: a factor (0.1 and up) or max") from None
    if not (math.isfinite(v) and v >= 0.1 or v == 0):
        raise argparse.ArgumentTypeError(f"{text}: the speed is 0.1x and up, or max (0)")
    return v


def cmd_log_replay(args) -> int:
    from gcs.replay import ReplayError, replay, report
    try:
        st = replay(args.file, speed=args.speed, start_s=args.start, to=args.to,
                    port_offset=args.port_offset, progress=True if args.progress else None)
    except ReplayError as exc:
        raise CliError(str(exc)) from None
    print(json.dumps(st.as_dict()) if args.json else report(st))
    return 0


def cmd_log_rerun(args) -> int:
    from gcs.rerun import RerunError, report, rerun
    try:
        res = rerun(args.file, controller=args.controller, params=args.param)
    except RerunError as exc:
        raise CliError(str(exc)) from None
    print(json.dumps(res.as_dict()) if args.json else report(res))
    return 0 if res.open_loop or res.exact else 1


def cmd_log_plot(args) -> int:
    from gcs import logfiles
    try:
        figs = logfiles.plot(logfiles.resolve(args.files), args.out_dir)
    except (logfiles.LogFilesError, ValueError) as exc:
        raise CliError(str(exc)) from None
    for name, paths in figs.items():
        print(f"{name}: {len(paths)} figures in {os.path.dirname(paths[0]) if paths else args.out_dir}")
        for p in paths:
            print(f"  {p}")
    return 0 if any(figs.values()) else 1


def cmd_log_summary(args) -> int:
    from gcs import logfiles
    try:
        d = logfiles.summary(logfiles.resolve(args.files))
    except (logfiles.LogFilesError, ValueError) as exc:
        raise CliError(str(exc)) from None
    print(json.dumps(d) if args.json else logfiles.summary_text(d))
    return 0


def cmd_takeoff(args) -> int:
    if args.alt is not None and not (math.isfinite(args.alt) and 0.2 <= args.alt <= 50):
        raise CliError(f"--alt {args.alt}: must be within [0.2, 50] m")
    if args.alt is None:
        return _command(args, M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, math.nan,
                        what="takeoff")
    # param7 is AMSL: ask the vehicle for its home altitude first
    s = _connect(args)
    try:
        home = s.conn.wait_for("HOME_POSITION", timeout=3.0)
    finally:
        s.close()
    if home is None:
        raise CliError("the vehicle did not report its home position", 3)
    return _command(args, M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan,
                    home.altitude / 1000.0 + args.alt, what=f"takeoff to {args.alt:g} m")


def cmd_mode(args) -> int:
    m = MODE_BY_NAME.get(args.name.lower())
    if m is None:
        raise CliError(f"unknown mode {args.name!r}; choose one of {', '.join(x.label for x in FlightMode)}")
    main, subm = m.value
    return _command(args, M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, subm,
                    what=f"mode {m.label}")


def main(argv: Optional[list[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING,
                        format="gcs: %(levelname)s %(message)s", stream=sys.stderr)
    if args.cmd == "param" and args.action in ("get", "set") and not args.name:
        print("gcs param: NAME required", file=sys.stderr)
        return 2
    if args.cmd == "param" and args.action == "set" and args.value is None:
        print("gcs param set: VALUE required", file=sys.stderr)
        return 2
    try:
        if getattr(args, "leader", False):
            args.vehicle = _leader_index(args.port_offset)
        return args.func(args)
    except CliError as exc:
        print(f"gcs: {exc}", file=sys.stderr)
        return exc.code
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())

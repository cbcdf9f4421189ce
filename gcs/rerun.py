"""``gcs log rerun``: re-run a logged flight through the onboard code, offline.

The sensor frames of an onboard flight log (``.qlog``) are fed, one by one, through the
vehicle's own wiring -- ``onboard.main.OnboardProcess`` with offline links: the same
pipeline (estimator, commander, navigator, controller, mixer), the same MAVLink
endpoint, mission and parameter servers, built from the parameters in the log's header.
What the ground stations sent the vehicle comes from the companion inputs log
(``vehicle1.inputs.jsonl``, see onboard/recorder.py) and is applied between the same two
frames as in flight: commands, mode changes, setpoints, parameter sets, missions.

* A plain rerun must reproduce the logged actuator output (the four PWM values and the
  armed flag of HIL_ACTUATOR_CONTROLS) exactly, bit for bit; the first frame that
  differs is reported (exit code 1). ``u`` is compared too (``u_exact``).
* ``--controller NAME`` / ``--param K=V`` run the same sensor data through another
  controller or other gains and report how the commands differ (rms/max of PWM and u).
  That is **open loop**: the plant never responded to the new commands, the sensor data
  are those of the flight that was flown.

The log is streamed (``protocol.flightlog.iter_chunks``), the inputs log read line by
line: memory does not grow with the length of the flight.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import time
import warnings
from dataclasses import dataclass, field
from typing import Iterator, Optional, Sequence

from protocol import flightlog
from protocol.daq import SensorFrame
from protocol.links import Link

PWM = ("pwm1", "pwm2", "pwm3", "pwm4")
U = ("u_phi", "u_theta", "u_psi", "u_z")
SENSOR_COLUMNS = ("time_usec", "acc_x", "acc_y", "acc_z", "gyro_x", "gyro_y", "gyro_z",
                  "mag_x", "mag_y", "mag_z", "sonar_m", "sonar_valid", "mocap_x", "mocap_y",
                  "mocap_z", "mocap_phi", "mocap_theta", "mocap_psi", "mocap_valid")
# sensor columns that must be float64 for the rerun to see what the pipeline saw (the IMU
# values cross the DAQ link as float32, so float32 columns hold them exactly)
EXACT_F8 = ("sonar_m", "mocap_x", "mocap_y", "mocap_z", "mocap_phi", "mocap_theta", "mocap_psi")
NOT_PARAMS = ("CTRL_TYPE", "ATT_FILTER")
#: SensorFrame fields restored from the columns above; any other field of the frame (a
#: battery reading, ...) is restored from a column of its own name when the log has one
FRAME_FIELDS = ("time_usec", "accel", "gyro", "mag", "sonar_m", "sonar_valid", "mocap_p", "mocap_euler",
                "mocap_valid")


class RerunError(ValueError):
    """The log cannot be re-run (not an onboard log, unknown controller, ...)."""


class _OfflineLink(Link):
    """A link that sends nowhere and receives nothing (the rerun feeds it)."""

    def send_bytes(self, buf: bytes, peer=None) -> None:
        self.stats.frames_out += 1

    def recv_raw(self) -> list:
        return []

    def fileno(self) -> int:
        return -1

    def close(self) -> None:
        pass


def _open_offline(url: str, source_system: int = 1, source_component: int = 1, fast=None) -> Link:
    return _OfflineLink(source_system=source_system, source_component=source_component, fast=fast)


# --- the inputs log ---------------------------------------------------------------------------

def iter_inputs(path: str) -> Iterator[dict]:
    """The records of an inputs log, streamed; stops at a damaged or cut line with a
    warning naming its byte offset."""
    off = 0
    with open(path, "rb") as f:
        for line in f:
            if not line.endswith(b"\n"):
                warnings.warn(f"{path}: truncated record at byte offset {off} ({len(line)} bytes); "
                              f"inputs read up to it", stacklevel=2)
                return
            try:
                rec = json.loads(line)
                int(rec["f"])
            except (ValueError, KeyError, TypeError):
                warnings.warn(f"{path}: damaged record at byte offset {off}; inputs read up to it",
                              stacklevel=2)
                return
            yield rec
            off += len(line)


def inputs_log_of(path: str, meta: dict) -> Optional[str]:
    name = meta.get("inputs_log")
    if not name:
        return None
    return os.path.join(os.path.dirname(os.path.abspath(path)), name)


# --- building the vehicle -----------------------------------------------------------------------

def onboard_argv(meta: dict, controller: Optional[str] = None) -> tuple[list[str], list[str]]:
    """The ``onboard`` command line of the logged start (``--controller`` swapped in if
    given), and notes about start parameters that no longer exist."""
    from onboard.parameters import VehicleParameters
    oa = meta.get("onboard_args") or {}
    vtype = oa.get("type", meta.get("vehicle_type", "quad"))
    ctrl = controller or oa.get("controller") or meta.get("controller", "baseline")
    if vtype == "fixedwing" and controller:
        raise RerunError("a fixed-wing log flies the LQT of Chapter 6 only; --controller does not apply")
    if vtype == "fixedwing":
        ctrl = oa.get("controller", "baseline")
    af = oa.get("attitude_filter", meta.get("attitude_filter", "kalman"))
    sysid = meta.get("sysid")
    if not isinstance(sysid, int):
        raise RerunError("the log's header has no system id (meta.sysid)")
    argv = ["--sysid", str(sysid), "--type", vtype, "--controller", ctrl, "--attitude-filter", af]
    if oa.get("home"):
        argv += ["--home", oa["home"]]
    elif meta.get("home"):
        argv += ["--home", ",".join(repr(float(x)) for x in meta["home"])]
    try:
        known = VehicleParameters(ctrl, af).store
    except ValueError as exc:
        raise RerunError(str(exc)) from None
    notes = []
    for kv in oa.get("param", []):
        name = kv.partition("=")[0].strip()
        if controller and name == "CTRL_TYPE":
            continue
        if name not in known:
            notes.append(f"start parameter {kv} of the log no longer exists; ignored")
            continue
        argv += ["--param", kv]
    return argv, notes


def _make(argv: list[str]):
    from onboard.main import OnboardProcess, build_parser
    try:
        args = build_parser().parse_args(argv)
        return OnboardProcess(args, open_link=_open_offline)
    except SystemExit:
        raise RerunError(f"bad onboard arguments {argv}") from None
    except ValueError as exc:
        raise RerunError(str(exc)) from None


def build_process(meta: dict, controller: Optional[str] = None, params: Sequence[str] = ()):
    """An ``OnboardProcess`` as the logged one was started (offline links), and notes.

    Only the logged start arguments are applied (setting a parameter to the value it
    already has is not always a no-op: the navigator keeps its float64 defaults until a
    parameter is set). If the parameters that gives differ from those in the log's
    header (a default changed since the flight; a log without ``onboard_args``), the
    process is built again with the logged values as start parameters. ``params``
    (K=V) are applied last."""
    argv, notes = onboard_argv(meta, controller)
    user = [f"{kv}" for kv in params]
    mine = {kv.partition("=")[0].strip() for kv in user}
    proc = _make(argv + [a for kv in user for a in ("--param", kv)])
    now = proc.vparams.snapshot()
    fix = []
    for name, value in (meta.get("params") or {}).items():
        if name in NOT_PARAMS or name in mine:
            continue
        if name not in now:
            notes.append(f"parameter {name} of the log no longer exists; ignored")
        elif now[name] != value:
            if "onboard_args" in meta:
                notes.append(f"parameter {name}: logged {value!r}, default now {now[name]!r}; "
                             "set to the logged value")
            fix += ["--param", f"{name}={value!r}"]
    if fix:
        proc = _make(argv + fix + [a for kv in user for a in ("--param", kv)])
    # missions reach the navigator from the logged acceptances (exact even if a transfer
    # timed out on the wall clock in flight); the servers still see every message
    ms = proc.endpoint.mission_server
    ms.on_changed = None
    ms.on_set_current = None
    return proc, notes


# --- the rerun ----------------------------------------------------------------------------------

@dataclass
class _Diff:
    n: int = 0
    sq: float = 0.0
    mx: float = 0.0
    frames_differing: int = 0

    def add(self, d: float) -> None:
        if d != 0.0:
            self.frames_differing += 1
            a = abs(d)
            self.sq += a * a
            if a > self.mx:
                self.mx = a

    def as_dict(self) -> dict:
        return {"rms": math.sqrt(self.sq / self.n) if self.n else 0.0, "max": self.mx,
                "frames_differing": self.frames_differing}


@dataclass
class RerunResult:
    log: str
    controller: str
    logged_controller: str
    open_loop: bool
    frames: int = 0
    frames_logged: int = 0
    exact: bool = True
    frames_differing: int = 0
    first_difference: Optional[dict] = None
    u_exact: bool = True
    inputs_applied: int = 0
    inputs_log: Optional[str] = None
    sim_s: float = 0.0
    wall_s: float = 0.0
    stopped: Optional[str] = None
    diffs: dict = field(default_factory=dict)
    warnings: list = field(default_factory=list)
    notes: list = field(default_factory=list)

    def as_dict(self) -> dict:
        out = {
            "log": self.log, "controller": self.controller, "logged_controller": self.logged_controller,
            "open_loop": self.open_loop, "frames": self.frames, "frames_logged": self.frames_logged,
            "exact": self.exact, "frames_differing": self.frames_differing,
            "first_difference": self.first_difference, "u_exact": self.u_exact,
            "inputs_log": self.inputs_log, "inputs_applied": self.inputs_applied,
            "sim_time_s": self.sim_s, "wall_time_s": self.wall_s,
            "frames_per_s": self.frames / self.wall_s if self.wall_s > 0 else None,
            "real_time_factor": self.sim_s / self.wall_s if self.wall_s > 0 else None,
            "stopped": self.stopped,
            "differences": {k: d.as_dict() for k, d in self.diffs.items()},
            "warnings": list(self.warnings), "notes": list(self.notes),
        }
        if self.open_loop:
            out["note"] = ("open loop: the logged sensor data were fed to another controller/gains; "
                           "the plant never responded to these commands")
        return out


NAN4 = (math.nan,) * 4
ZERO4 = (0.0, 0.0, 0.0, 0.0)


def _same(a: float, b: float) -> bool:
    return a == b or (a != a and b != b)


def rerun(path: str, controller: Optional[str] = None, params: Sequence[str] = (),
          chunk_records: int = 8192) -> RerunResult:
    """Re-run ``path`` (see the module docstring); raises RerunError for unusable logs."""
    caught: list = []
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = _rerun(path, controller, params, chunk_records)
    for w in caught:
        res.warnings.append(str(w.message))
        warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    return res


def _rerun(path, controller, params, chunk_records) -> RerunResult:
    try:
        hdr = flightlog.read_header(path)
    except (OSError, flightlog.FlightLogError) as exc:
        raise RerunError(str(exc)) from None
    meta = hdr.meta
    if meta.get("source") == "sitl":
        raise RerunError(f"{path} is a sitl truth log; rerun takes an onboard flight log")
    names = [c[0] for c in hdr.columns]
    dtypes = dict(hdr.columns)
    missing = [c for c in SENSOR_COLUMNS + PWM if c not in dtypes]
    if missing:
        raise RerunError(f"{path}: not an onboard flight log (no columns {', '.join(missing)})")
    open_loop = bool(controller) or bool(params)
    logged_ctrl = meta.get("controller", "?")
    res = RerunResult(log=path, controller=controller or logged_ctrl, logged_controller=logged_ctrl,
                      open_loop=open_loop)
    lossy = [c for c in EXACT_F8 if dtypes[c] != "<f8"]
    if lossy:
        res.notes.append(f"columns {', '.join(lossy)} are stored rounded (a log of an older recorder): "
                         "the rerun cannot be bit-exact")
    if "onboard_args" not in meta:
        res.notes.append("the log's header lacks onboard_args (older recorder); rebuilt from controller, "
                         "attitude filter and parameters")
    quiet = [logging.getLogger(n) for n in ("onboard", "protocol")]
    levels = [lg.level for lg in quiet]
    for lg in quiet:
        if not lg.isEnabledFor(logging.DEBUG):
            lg.setLevel(logging.ERROR)      # the flight's own warnings were logged in flight
    try:
        proc, notes = build_process(meta, controller, params)
        res.notes += notes
        _loop(path, hdr, proc, res, names, chunk_records)
    finally:
        for lg, lv in zip(quiet, levels):
            lg.setLevel(lv)
    return res


def _loop(path, hdr, proc, res: RerunResult, names, chunk_records) -> None:
    from protocol.mission import MissionItem
    # only the columns the rerun reads, converted per column (faster than whole rows)
    sf_names = {f.name for f in dataclasses.fields(SensorFrame)}
    wanted = [n for n in names if n in SENSOR_COLUMNS or n in PWM or n in U
              or n in ("inputs", "armed", "mode", "task") or (n in sf_names and n not in FRAME_FIELDS)]
    col = {n: i for i, n in enumerate(wanted)}
    ix = [col[c] for c in SENSOR_COLUMNS]
    (i_tu, i_ax, i_ay, i_az, i_gx, i_gy, i_gz, i_mx, i_my, i_mz, i_sm, i_sv, i_px, i_py, i_pz,
     i_pf, i_pt, i_pp, i_mv) = ix
    p1, p2, p3, p4 = (col[c] for c in PWM)
    i_u = [col[c] for c in U] if all(c in col for c in U) else None
    u1, u2, u3, u4 = i_u if i_u is not None else (0, 0, 0, 0)
    open_loop = res.open_loop
    i_in = col.get("inputs")
    i_armed, i_mode, i_task = col.get("armed"), col.get("mode"), col.get("task")
    extra = []          # (field name, column index, converter) for the frame's other fields
    for fld in dataclasses.fields(SensorFrame):
        if fld.name not in FRAME_FIELDS and fld.name in col:
            conv = {"bool": bool, "int": int}.get(str(fld.type), float)
            extra.append((fld.name, col[fld.name], conv))
    make_frame = _frame_maker()
    pipe = proc.pipeline
    ep = proc.endpoint
    commander = pipe.commander
    alerts = getattr(commander, "alerts", None)
    links = ep.links
    for k in PWM + U:
        res.diffs[k] = _Diff()
    d_pwm = [res.diffs[k] for k in PWM]
    d_u = [res.diffs[k] for k in U]

    in_path = inputs_log_of(path, hdr.meta)
    res.inputs_log = in_path
    if in_path is not None and not os.path.exists(in_path):
        warnings.warn(f"{path}: its inputs log {in_path} is missing; commands cannot be replayed",
                      stacklevel=3)
        inputs: Iterator[dict] = iter(())
    elif in_path is None:
        inputs = iter(())
        res.notes.append("no inputs log named in the header (older recorder): ground-station commands "
                         "are not replayed")
    else:
        inputs = iter_inputs(in_path)
    nxt = next(inputs, None)
    applied = 0
    frame_k = 0
    first_t = last_t = None
    t0 = time.perf_counter()
    exact = res.exact
    u_exact = True
    tasks = hdr.meta.get("tasks") or []

    def apply(rec: dict) -> None:
        if "hex" in rec:
            k = int(rec["link"])
            link = links[k] if 0 <= k < len(links) else links[-1]
            peer = tuple(rec["peer"]) if isinstance(rec["peer"], list) else rec["peer"]
            for msg in link.parse(bytes.fromhex(rec["hex"]), peer):
                ep.handle(link, msg, peer)
        elif "mission" in rec:
            proc._mission_changed(int(rec.get("type", 0)), [MissionItem(*f) for f in rec["mission"]])
        elif "mission_current" in rec:
            proc._mission_set_current(int(rec["mission_current"]))

    for chunk in flightlog.iter_chunks(path, chunk_records):
        rows = zip(*[chunk[n].tolist() for n in wanted])
        for row in rows:
            while nxt is not None and nxt["f"] <= frame_k:
                apply(nxt)
                applied += 1
                nxt = next(inputs, None)
            if i_in is not None and row[i_in] != applied:
                res.stopped = (f"frame {frame_k}: the flight log counts {row[i_in]} inputs before it, the "
                               f"inputs log supplied {applied} (missing or truncated); stopped there")
                warnings.warn(f"{path}: {res.stopped}", stacklevel=3)
                break
            f = make_frame(row[i_tu], (row[i_ax], row[i_ay], row[i_az]), (row[i_gx], row[i_gy], row[i_gz]),
                           (row[i_mx], row[i_my], row[i_mz]), row[i_sm], bool(row[i_sv]),
                           (row[i_px], row[i_py], row[i_pz]), (row[i_pf], row[i_pt], row[i_pp]),
                           bool(row[i_mv]))
            for name, i, conv in extra:
                setattr(f, name, conv(row[i]))
            out = pipe.on_frame(f)
            commander.events.clear()          # what the endpoint does after each frame
            if alerts:
                alerts.clear()
            pwm = out.pwm if out is not None else NAN4
            lp = (row[p1], row[p2], row[p3], row[p4])
            same = (pwm == lp or all(map(_same, pwm, lp))) and (
                i_armed is None or out is None or out.armed == bool(row[i_armed]))
            if i_u is not None:
                rec = pipe.record
                u = rec.cmd.u if rec is not None and rec.cmd is not None else ZERO4
                lu = (row[u1], row[u2], row[u3], row[u4])
                if u_exact and u != lu and not all(map(_same, u, lu)):
                    u_exact = False
            if not same:
                res.frames_differing += 1
                if exact:
                    exact = False
                    fd = {"frame": frame_k, "t": row[i_tu] * 1e-6, "time_usec": row[i_tu],
                          "logged_pwm": list(lp), "rerun_pwm": list(pwm)}
                    if i_u is not None:
                        fd["logged_u"], fd["rerun_u"] = list(lu), list(u)
                    if i_armed is not None:
                        fd["logged_armed"], fd["rerun_armed"] = bool(row[i_armed]), commander.armed
                    if i_mode is not None:
                        fd["logged_mode"], fd["rerun_mode"] = row[i_mode], commander.mode.custom_mode
                    if i_task is not None:
                        lt = row[i_task]
                        fd["logged_task"] = tasks[lt] if lt < len(tasks) else lt
                        fd["rerun_task"] = pipe.nav.task
                    res.first_difference = fd
            if open_loop or not same:
                for d, a, b in zip(d_pwm, pwm, lp):
                    d.add(a - b)
                if i_u is not None:
                    for d, a, b in zip(d_u, u, lu):
                        d.add(a - b)
            frame_k += 1
            last_t = row[i_tu]
            if first_t is None:
                first_t = last_t
        else:
            continue
        break
    res.wall_s = time.perf_counter() - t0
    for d in res.diffs.values():
        d.n = frame_k
    res.frames = frame_k
    res.frames_logged = frame_k if res.stopped is None else _count_records(path, hdr)
    res.exact = exact and res.stopped is None
    res.u_exact = u_exact
    res.inputs_applied = applied
    # the flight time the frames cover (the last frame's 5 ms period included)
    res.sim_s = (last_t - first_t) * 1e-6 + 0.005 if first_t is not None else 0.0


def _frame_maker():
    """SensorFrame from the FRAME_FIELDS values, positionally when they lead the dataclass."""
    order = [f.name for f in dataclasses.fields(SensorFrame)]
    if order[:len(FRAME_FIELDS)] == list(FRAME_FIELDS):
        return SensorFrame
    return lambda *v: SensorFrame(**dict(zip(FRAME_FIELDS, v)))


def _count_records(path: str, hdr) -> int:
    return max(0, (os.path.getsize(path) - hdr.data_offset) // hdr.record_size)


# --- report ---------------------------------------------------------------------------------------

def report(res: RerunResult) -> str:
    L = []
    rt = f"x{res.sim_s / res.wall_s:.0f} real time" if res.wall_s > 0 else ""
    L.append(f"rerun of {res.log}: {res.frames} frames ({res.sim_s:.2f} s of flight) in {res.wall_s:.2f} s "
             f"({res.frames / res.wall_s:.0f} frames/s, {rt}); {res.inputs_applied} ground-station inputs replayed"
             if res.wall_s > 0 else f"rerun of {res.log}: {res.frames} frames")
    for n in res.notes:
        L.append(f"  note: {n}")
    if res.stopped:
        L.append(f"  STOPPED: {res.stopped}")
    if not res.open_loop:
        if res.exact:
            L.append(f"  EXACT: the PWM of all {res.frames} frames reproduced bit for bit "
                     f"(controller {res.controller}{'; u too' if res.u_exact else ''})")
        else:
            fd = res.first_difference
            if fd is not None:
                L.append(f"  NOT EXACT: {res.frames_differing} of {res.frames} frames differ; first at frame "
                         f"{fd['frame']} (t = {fd['t']:.3f} s)")
                L.append(f"    logged PWM {fd['logged_pwm']}")
                L.append(f"    rerun  PWM {fd['rerun_pwm']}")
                for key in ("armed", "mode", "task"):
                    if f"logged_{key}" in fd and fd[f"logged_{key}"] != fd[f"rerun_{key}"]:
                        L.append(f"    {key}: logged {fd[f'logged_{key}']}, rerun {fd[f'rerun_{key}']}")
            else:
                L.append("  NOT EXACT: the rerun stopped before the end of the log")
    else:
        L.append(f"  OPEN LOOP: the logged sensor data through controller {res.controller} "
                 f"(flown: {res.logged_controller}); the plant did not respond to these commands, so "
                 "this shows how the commands differ, not how the flight would have gone")
        L.append(f"  {'':<8} {'rms':>12} {'max':>12} {'frames differing':>17}")
        for k, d in res.diffs.items():
            dd = d.as_dict()
            L.append(f"  {k:<8} {dd['rms']:>12.4g} {dd['max']:>12.4g} {dd['frames_differing']:>17}")
    for w in res.warnings:
        L.append(f"  warning: {w}")
    return "\n".join(L)

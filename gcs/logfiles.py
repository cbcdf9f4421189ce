"""Finding a flight's logs, and ``gcs log plot`` / ``gcs log summary`` on them.

What the commands accept, mixed freely:

* ``.qlog`` files: onboard flight logs, or a sitl truth log (``meta.source == "sitl"``,
  normally ``truth.qlog``), told apart by their header;
* ``.tlog`` files (telemetry);
* a directory: every ``*.qlog`` and ``*.tlog`` in it (a ``gcs fly --log-dir`` or the
  ``log_dir`` of the JSON output);
* the JSON output of ``gcs fly --json`` (its ``flight_logs``, ``truth_log`` and ``tlog``)
  or of ``gcs run --json`` (every case's logs, one set per case).

Files given one by one form one set; each directory or JSON file its own set(s).
The mission a vehicle flew, when its inputs log (onboard/recorder.py) recorded one,
makes the summary's ``waypoints_reached`` exact (``waypoints_reached_source: "mission"``).
"""

from __future__ import annotations

import glob
import json
import os
import warnings
from dataclasses import dataclass, field
from typing import Optional, Sequence

from protocol import flightlog


class LogFilesError(ValueError):
    """A path that is not a log, a log directory or a JSON output."""


@dataclass
class LogSet:
    name: str
    qlogs: list[str] = field(default_factory=list)
    truth: Optional[str] = None
    tlogs: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def empty(self) -> bool:
        return not (self.qlogs or self.truth or self.tlogs)


def is_truth(path: str) -> bool:
    return flightlog.read_header(path).meta.get("source") == "sitl"


def _add_qlog(s: LogSet, path: str) -> None:
    try:
        truth = is_truth(path)
    except (OSError, flightlog.FlightLogError) as exc:
        raise LogFilesError(str(exc)) from None
    if truth:
        if s.truth is not None and os.path.abspath(s.truth) != os.path.abspath(path):
            raise LogFilesError(f"two truth logs in one set: {s.truth} and {path}")
        s.truth = path
    elif path not in s.qlogs:
        s.qlogs.append(path)


def _from_dir(path: str) -> LogSet:
    s = LogSet(os.path.basename(os.path.abspath(path)))
    for q in sorted(glob.glob(os.path.join(path, "*.qlog"))):
        _add_qlog(s, q)
    s.tlogs = sorted(glob.glob(os.path.join(path, "*.tlog")))
    if s.empty():
        raise LogFilesError(f"{path}: no .qlog or .tlog files in this directory")
    return s


def _existing(paths, base: str, s: LogSet) -> list[str]:
    out = []
    for p in paths:
        if not p:
            continue
        q = p if os.path.isabs(p) else os.path.join(base, p)
        if os.path.exists(q):
            out.append(q)
        else:
            s.notes.append(f"{q} (named in the JSON output) does not exist")
    return out


def _from_run(name: str, d: dict, base: str) -> LogSet:
    s = LogSet(name)
    for q in _existing(list(d.get("flight_logs") or []) + ([d["flight_log"]] if d.get("flight_log") else []),
                       base, s):
        _add_qlog(s, q)
    for q in _existing([d.get("truth_log")], base, s):
        s.truth = q
    tl = d.get("tlog")
    s.tlogs = _existing(tl if isinstance(tl, list) else [tl], base, s)
    return s


def _from_json(path: str) -> list[LogSet]:
    try:
        with open(path) as f:
            d = json.load(f)
    except (OSError, ValueError) as exc:
        raise LogFilesError(f"{path}: not a readable JSON file: {exc}") from None
    if not isinstance(d, dict):
        raise LogFilesError(f"{path}: not the JSON output of gcs fly / gcs run")
    base = os.path.dirname(os.path.abspath(path))
    name = os.path.splitext(os.path.basename(path))[0]
    if "flight_logs" in d or "flight_log" in d:
        return [_from_run(name, d, base)]
    if isinstance(d.get("logs"), dict):
        return [_from_run(case, c, base) for case, c in d["logs"].items() if isinstance(c, dict)]
    for key in ("log_dir", "out_dir"):
        if d.get(key) and os.path.isdir(d[key]):
            return [_from_dir(d[key])]
    raise LogFilesError(f"{path}: no flight_logs, logs or log_dir in this JSON output")


def resolve(paths: Sequence[str]) -> list[LogSet]:
    """The log sets named by ``paths`` (see the module docstring)."""
    loose = LogSet("")
    sets: list[LogSet] = []
    for p in paths:
        if os.path.isdir(p):
            sets.append(_from_dir(p))
        elif not os.path.exists(p):
            raise LogFilesError(f"{p}: no such file or directory")
        elif p.endswith(".json"):
            sets += _from_json(p)
        elif p.endswith(".tlog"):
            loose.tlogs.append(p)
        else:
            try:
                _add_qlog(loose, p)
            except LogFilesError:
                raise LogFilesError(f"{p}: not a .qlog flight log, a .tlog, a log directory or a JSON "
                                    "output") from None
    if not loose.empty():
        first = (loose.qlogs + ([loose.truth] if loose.truth else []) + loose.tlogs)[0]
        loose.name = os.path.basename(os.path.dirname(os.path.abspath(first))) or "flight"
        sets.insert(0, loose)
    sets = [s for s in sets if not s.empty()]
    if not sets:
        raise LogFilesError("no logs found")
    return sets


# --- the mission a vehicle flew -------------------------------------------------------------------

def flown_mission(qlog: str):
    """The last mission (MissionItem list) the vehicle accepted, from its inputs log, or None."""
    from gcs.rerun import inputs_log_of, iter_inputs
    from protocol.mission import MISSION, MissionItem
    try:
        meta = flightlog.read_header(qlog).meta
    except (OSError, flightlog.FlightLogError):
        return None
    path = inputs_log_of(qlog, meta)
    if path is None or not os.path.exists(path):
        return None
    last = None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for rec in iter_inputs(path):
            if "mission" in rec and int(rec.get("type", MISSION)) == MISSION:
                last = rec["mission"]
    if not last:
        return None
    try:
        return [MissionItem(*f) for f in last]
    except TypeError:
        return None


# --- plot and summary ---------------------------------------------------------------------------

def plot(sets: list[LogSet], out_dir: str) -> dict[str, list[str]]:
    """Figures of every set with onboard or truth logs: ``out_dir`` for one set, else
    ``out_dir/<set name>``. Returns {set name: [png paths]}."""
    from gcs import plots
    out = {}
    plotted = [s for s in sets if s.qlogs or s.truth]
    if not plotted:
        raise LogFilesError("no .qlog flight logs to plot (a .tlog alone has no figures)")
    for s in plotted:
        d = out_dir if len(plotted) == 1 else os.path.join(out_dir, s.name)
        out[s.name] = plots.plot_flight(s.qlogs, d, truth_path=s.truth)
    return out


def summarize(s: LogSet) -> dict:
    from gcs import plots
    from gcs.tlogstats import tlog_stats
    out: dict = {"name": s.name, "flight": None, "telemetry": [], "warnings": list(s.notes)}
    if s.qlogs or s.truth:
        data = plots.scan(s.qlogs, s.truth)
        for v in data.vehicles.values():
            if v.log and v.mission is None and not v.meta.get("mission"):
                v.mission = flown_mission(v.log)
        out["flight"] = plots.summary(s.qlogs, s.truth, data=data)
        out["warnings"] += out["flight"]["warnings"]
    for t in s.tlogs:
        st = tlog_stats(t)
        out["telemetry"].append(st)
        out["warnings"] += st["warnings"]
    return out


def summary(sets: list[LogSet]) -> dict:
    """One set: ``{"name", "flight", "telemetry", "warnings"}`` (``flight``: gcs.plots.summary
    of its .qlog files or None; ``telemetry``: gcs.tlogstats.tlog_stats per .tlog). Several
    sets (a ``gcs run`` output): ``{"cases": {name: that}}``."""
    if len(sets) == 1:
        return summarize(sets[0])
    return {"cases": {s.name: summarize(s) for s in sets}}


def summary_text(d: dict) -> str:
    if "cases" in d:
        return "\n\n".join(f"== {name} ==\n{summary_text(v)}" for name, v in d["cases"].items())
    from gcs.tlogstats import report as tlog_report
    L = []
    f = d.get("flight")
    if f is not None:
        L.append(f"flight logs: vehicles {f['vehicles']}, controller {f['controller'] or f['controllers']}, "
                 f"{f['duration_s']:.1f} s, {f['waypoints_reached']} waypoints reached"
                 + (f"; truth log {f['truth_log']}" if f.get("truth_log") else ""))
        for sid, v in f["per_vehicle"].items():
            if not v.get("log"):
                continue
            tr = v["tracking"]
            L.append(f"  vehicle {sid}: {v['records']} frames over {v['duration_s']:.2f} s"
                     f" (period {v['frame_period_s']} s), gaps {v['gaps']['count']}"
                     + (" (TRUNCATED)" if v["truncated"] else ""))
            L.append(f"    modes {' -> '.join(v['modes'])}; tasks {' -> '.join(v['tasks'])}; "
                     f"armed {v['armed_s']:.1f} s, flying {v['flight_s']:.1f} s")
            L.append(f"    waypoints reached {v['waypoints_reached']} ({v['waypoints_reached_source']}), "
                     f"items {v['items_reached']}")
            if tr:
                L.append(f"    tracking |p - p_d|: rms {tr['rms_m']:.3f} m, max {tr['max_m']:.3f} m"
                         + (f"; against truth rms {v['tracking_truth']['rms_m']:.3f} m"
                            if v.get("tracking_truth") else ""))
            if v["saturation_fraction"] is not None:
                L.append(f"    saturated {100 * v['saturation_fraction']:.1f}% of flight frames")
    for t in d.get("telemetry", []):
        L.append(tlog_report(t))
    seen = set()
    for w in d.get("warnings", []):
        if w not in seen:
            seen.add(w)
            L.append(f"warning: {w}")
    return "\n".join(L)

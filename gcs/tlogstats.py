"""Statistics of a telemetry log (``.tlog``), streamed: ``gcs log summary FILE.tlog``.

One pass over the records (``gcs.tlog.iter_tlog``; memory does not grow with the log):

* duration, records, bytes, the systems seen and their role (vehicle / ground station,
  from their HEARTBEAT type, as ``gcs log replay`` decides);
* per system: message counts and rates per type (rate = count over the system's own
  span, first to last record), MAVLink sequence numbers lost (per component, from the
  jumps in ``seq``, modulo 256 as pymavlink counts them: a loss of more than 255 frames
  in a row is undercounted), silences (no record at all for more than 1.5 s) and link losses
  (HEARTBEAT gaps over 1.5 s: at 1 Hz at least one heartbeat missed);
* per vehicle: PX4 flight modes from HEARTBEAT ``custom_mode`` (labels of
  ``protocol.modes.FlightMode``) in order of appearance, their transitions and the time
  in each, and arming changes from ``base_mode``.

Times in the lists are seconds from the first record of the log. Lists stop at
``MAX_LISTED`` entries (all are counted).
"""

from __future__ import annotations

import os
import struct
import warnings
from dataclasses import dataclass, field
from datetime import datetime, timezone
from typing import Optional

from gcs.tlog import iter_tlog, msg_name
from protocol.modes import FlightMode

MAV_TYPE_GCS = 6
ARMED_FLAG = 128          # MAV_MODE_FLAG_SAFETY_ARMED
GAP_S = 1.5
MAX_LISTED = 200
_HB = struct.Struct("<IBBBBB")


def mode_label(custom_mode: int) -> str:
    try:
        return FlightMode.from_custom_mode(int(custom_mode)).label
    except ValueError:
        return f"custom:{int(custom_mode):#x}"


class _Listed:
    def __init__(self) -> None:
        self.count = 0
        self.items: list = []

    def add(self, item) -> None:
        self.count += 1
        if len(self.items) < MAX_LISTED:
            self.items.append(item)


@dataclass
class _System:
    sysid: int
    role: Optional[str] = None
    mav_type: Optional[int] = None
    first_us: Optional[int] = None
    last_us: Optional[int] = None
    records: int = 0
    counts: dict = field(default_factory=dict)          # msgid -> count
    seq: dict = field(default_factory=dict)             # compid -> last seq
    seq_lost: int = 0
    seq_repeated: int = 0
    gaps: _Listed = field(default_factory=_Listed)
    largest_gap_s: float = 0.0
    last_hb_us: Optional[int] = None
    heartbeats: int = 0
    losses: _Listed = field(default_factory=_Listed)
    lost_s: float = 0.0
    mode: Optional[int] = None
    mode_since_us: Optional[int] = None
    modes_seen: list = field(default_factory=list)
    transitions: _Listed = field(default_factory=_Listed)
    time_in_mode: dict = field(default_factory=dict)    # label -> s
    armed: Optional[bool] = None
    arming: _Listed = field(default_factory=_Listed)


def tlog_stats(path: str, gap_s: float = GAP_S) -> dict:
    """The statistics of one ``.tlog`` as a JSON-ready dict (see the module docstring)."""
    caught: list = []
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        out = _stats(path, gap_s)
    out["warnings"] = [str(w.message) for w in caught]
    out["truncated"] = bool(caught)
    for w in caught:
        warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    return out


def _stats(path: str, gap_s: float) -> dict:
    systems: dict[int, _System] = {}
    t0 = t_end = None
    n = 0
    bad_order = 0
    gap_us = int(gap_s * 1e6)
    end_off = 0
    for fr in iter_tlog(path):
        t = fr.t_us
        if t0 is None:
            t0 = t
        if t_end is not None and t < t_end:
            bad_order += 1
        t_end = t if t_end is None else max(t_end, t)
        n += 1
        end_off = fr.offset + 8 + len(fr.frame)
        f = fr.frame
        v2 = f[0] == 0xFD
        sysid = f[5] if v2 else f[3]
        compid = f[6] if v2 else f[4]
        seq = f[4] if v2 else f[2]
        msgid = (f[7] | (f[8] << 8) | (f[9] << 16)) if v2 else f[5]
        s = systems.get(sysid)
        if s is None:
            s = systems[sysid] = _System(sysid)
        s.records += 1
        s.counts[msgid] = s.counts.get(msgid, 0) + 1
        if s.last_us is not None and t - s.last_us > gap_us:
            d = (t - s.last_us) * 1e-6
            s.gaps.add({"t": (s.last_us - t0) * 1e-6, "duration_s": d})
            s.largest_gap_s = max(s.largest_gap_s, d)
        if s.first_us is None:
            s.first_us = t
        s.last_us = t
        last = s.seq.get(compid)
        if last is not None:
            if seq == last:
                s.seq_repeated += 1
            else:
                s.seq_lost += (seq - last - 1) % 256     # as pymavlink counts (modulo 256)
        s.seq[compid] = seq
        if msgid == 0:
            _heartbeat(s, fr.payload, t, t0, gap_us)
    for s in systems.values():
        if s.mode is not None and s.mode_since_us is not None and s.last_hb_us is not None:
            lab = mode_label(s.mode)
            s.time_in_mode[lab] = s.time_in_mode.get(lab, 0.0) + (s.last_hb_us - s.mode_since_us) * 1e-6
    duration = (t_end - t0) * 1e-6 if t0 is not None else 0.0
    per = {}
    for sid in sorted(systems):
        s = systems[sid]
        span = (s.last_us - s.first_us) * 1e-6 if s.first_us is not None else 0.0
        msgs = {}
        for mid in sorted(s.counts, key=lambda m: (-s.counts[m], m)):
            c = s.counts[mid]
            msgs[msg_name(mid)] = {"id": mid, "count": c, "rate_hz": c / span if span > 0 else None}
        d = {"role": s.role or ("vehicle" if sid < 245 else "gcs") + " (no heartbeat)",
             "mav_type": s.mav_type, "records": s.records,
             "t_first": (s.first_us - t0) * 1e-6, "t_last": (s.last_us - t0) * 1e-6, "span_s": span,
             "messages": msgs, "heartbeats": s.heartbeats,
             "seq_lost": s.seq_lost, "seq_repeated": s.seq_repeated,
             "gaps": {"threshold_s": gap_s, "count": s.gaps.count, "largest_s": s.largest_gap_s,
                      "list": s.gaps.items},
             "link_losses": {"threshold_s": gap_s, "count": s.losses.count, "lost_s": s.lost_s,
                             "list": s.losses.items}}
        if s.role == "vehicle":
            d.update({"modes": list(s.modes_seen), "mode_transitions": s.transitions.items,
                      "mode_transitions_total": s.transitions.count, "time_in_mode_s": s.time_in_mode,
                      "arming": s.arming.items})
        per[str(sid)] = d
    return {
        "tlog": path, "bytes": os.path.getsize(path), "bytes_read": end_off, "records": n,
        "t_start": t0 * 1e-6 if t0 is not None else None,
        "t_start_utc": (datetime.fromtimestamp(t0 * 1e-6, timezone.utc).isoformat()
                        if t0 is not None else None),
        "duration_s": duration,
        "vehicles": [sid for sid in sorted(systems) if _role(systems[sid]) == "vehicle"],
        "ground_stations": [sid for sid in sorted(systems) if _role(systems[sid]) == "gcs"],
        "out_of_order_records": bad_order,
        "per_system": per,
    }


def _role(s: _System) -> str:
    return s.role or ("vehicle" if s.sysid < 245 else "gcs")


def _heartbeat(s: _System, p: bytes, t: int, t0: int, gap_us: int) -> None:
    custom_mode, mav_type, _autopilot, base_mode, _status, _ver = _HB.unpack_from(p)
    s.heartbeats += 1
    s.mav_type = mav_type
    s.role = "gcs" if mav_type == MAV_TYPE_GCS else "vehicle"
    if s.last_hb_us is not None and t - s.last_hb_us > gap_us:
        d = (t - s.last_hb_us) * 1e-6
        s.losses.add({"t_start": (s.last_hb_us - t0) * 1e-6, "t_end": (t - t0) * 1e-6, "duration_s": d})
        s.lost_s += d
    s.last_hb_us = t
    if s.role != "vehicle":
        return
    if custom_mode != s.mode:
        lab = mode_label(custom_mode)
        if s.mode is not None:
            prev = mode_label(s.mode)
            s.time_in_mode[prev] = s.time_in_mode.get(prev, 0.0) + (t - s.mode_since_us) * 1e-6
            s.transitions.add({"t": (t - t0) * 1e-6, "from": prev, "to": lab})
        if lab not in s.modes_seen:
            s.modes_seen.append(lab)
        s.mode = custom_mode
        s.mode_since_us = t
    armed = bool(base_mode & ARMED_FLAG)
    if armed != s.armed:
        if s.armed is not None or armed:
            s.arming.add({"t": (t - t0) * 1e-6, "armed": armed})
        s.armed = armed


def report(st: dict) -> str:
    L = [f"{st['tlog']}: {st['records']} records, {st['duration_s']:.1f} s"
         + (f" from {st['t_start_utc']}" if st["t_start_utc"] else "")
         + f"; vehicles {st['vehicles'] or 'none'}, ground stations {st['ground_stations'] or 'none'}"]
    for sid, d in st["per_system"].items():
        L.append(f"  system {sid} ({d['role']}): {d['records']} records over {d['span_s']:.1f} s, "
                 f"{d['heartbeats']} heartbeats, {d['seq_lost']} lost by sequence number, "
                 f"{d['gaps']['count']} silences > {d['gaps']['threshold_s']:g} s, "
                 f"{d['link_losses']['count']} link losses ({d['link_losses']['lost_s']:.1f} s)")
        top = list(d["messages"].items())
        L.append("    " + ", ".join(f"{k} {v['count']}" + (f" ({v['rate_hz']:.1f} Hz)" if v["rate_hz"] else "")
                                   for k, v in top))
        if "modes" in d:
            tr = " -> ".join(d["modes"]) if d["modes"] else "none"
            L.append(f"    modes: {tr}; {d['mode_transitions_total']} transitions; "
                     + ", ".join(f"{k} {v:.1f} s" for k, v in d["time_in_mode_s"].items()))
            if d["arming"]:
                L.append("    arming: " + ", ".join(f"{'armed' if a['armed'] else 'disarmed'} at {a['t']:.1f} s"
                                                  for a in d["arming"]))
    for w in st["warnings"]:
        L.append(f"  warning: {w}")
    return "\n".join(L)

"""The onboard high-rate flight log: one record per sensor frame (docs/logs.md).

Columns: the frame's sensor inputs, the estimate, the reference, the controller's
output u and its logged terms (feedback/feed-forward parts, theta-hat, bump weights,
PPB ratios ... whatever the controller reports), the PWM sent, arming, flight mode,
navigator task and events. Term columns are those of the controller the process
started with (``controller_terms``); terms of a controller swapped in later that have
no column are not recorded.

The sensor columns hold exactly what the pipeline consumed (``gcs log rerun`` rebuilds
each SensorFrame from them bit for bit): the IMU values travel as float32 on the DAQ
link, so float32 columns are exact; the sonar range (cm * 0.01) and the Euler angles
computed from the mocap quaternion are float64 and logged as such.

``InputRecorder`` writes the companion *inputs log* (``<stem>.inputs.jsonl``): every
message the ground-station links delivered, and every mission the vehicle accepted,
each tagged with the number of sensor frames processed before it. With it the rerun
replays the commands, mode changes, parameter sets and missions between the same two
frames as in flight. The ``inputs`` column counts the input records written before
the frame, so a missing or truncated inputs log is detected.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import os
from typing import Optional

from onboard.control.base import Controller, Estimate, Reference
from onboard.failsafe import SOURCES as FAILSAFE_SOURCES
from onboard.vehicle import FrameRecord
from protocol.flightlog import FlightLogWriter

TASKS = ["idle", "takeoff", "mission_takeoff", "mission", "hold", "land", "rtl", "offboard", "descend"]
EVENTS = ["reached", "current", "mission_done", "landed", "takeoff_done", "failsafe"]

BASE_COLUMNS = (
    [("t", "<f8"), ("time_usec", "<u8")]
    + [(f"acc_{a}", "<f4") for a in "xyz"] + [(f"gyro_{a}", "<f4") for a in "xyz"]
    + [(f"mag_{a}", "<f4") for a in "xyz"]
    + [("sonar_m", "<f8"), ("sonar_valid", "u1")]
    + [(f"mocap_{a}", "<f8") for a in "xyz"] + [(f"mocap_{a}", "<f8") for a in ("phi", "theta", "psi")]
    + [("mocap_valid", "u1")]
    + [(f"p_{a}", "<f8") for a in "xyz"] + [(f"v_{a}", "<f4") for a in "xyz"]
    + [(a, "<f4") for a in ("phi", "theta", "psi", "dphi", "dtheta", "dpsi")]
    + [(f"thrust_{a}", "<f4") for a in ("phi", "theta", "psi", "z")]
    + [(f"ref_{a}", "<f8") for a in "xyz"] + [(f"ref_v{a}", "<f4") for a in "xyz"]
    + [("ref_psi", "<f4")]
    + [(f"{a}_d", "<f4") for a in ("phi", "theta", "psi")]
    + [(f"u_{a}", "<f8") for a in ("phi", "theta", "psi", "z")]
    + [(f"pwm{i}", "<f8") for i in range(1, 5)]
    + [("saturated", "u1"), ("armed", "u1"), ("mode", "<u4"), ("task", "u1"),
       ("nav_current", "<u2"), ("events", "u1"), ("inputs", "<u4")]
    # failsafes (onboard/failsafe.py): the one in force (index into meta.failsafes, 0 none),
    # and the battery reading of the frame (NaN in frames without one)
    + [("failsafe", "u1"), ("battery_v", "<f8"), ("battery_a", "<f8")]
)

MAX_TERMS = 64


def controller_terms(ctrl: Controller) -> list[str]:
    """The term names a controller reports, from one update of a throw-away copy."""
    probe = copy.deepcopy(ctrl)
    probe.reset()
    est = Estimate(t=0.0, p=(0.0, 0.0, 1.0), on_ground=False)
    return sorted(probe.update(est, Reference(p=(0.0, 0.0, 1.0))).terms)[:MAX_TERMS]


def frame_bytes(msg) -> bytes:
    """The MAVLink frame of a received message."""
    buf = getattr(msg, "_msgbuf", None)
    if buf is not None:
        return bytes(buf)
    from protocol.links import new_codec
    from protocol.telemetry_codec import TELEMETRY_FAST_CODEC
    lay = TELEMETRY_FAST_CODEC.layouts.get(msg.get_msgId())
    if lay is None:
        raise ValueError(f"cannot re-encode {msg.get_type()}")
    codec = new_codec(msg.get_srcSystem(), msg.get_srcComponent())
    codec.seq = msg.get_seq()
    return TELEMETRY_FAST_CODEC.pack_fields(codec, lay.cls, *msg[:len(lay.cls.fieldnames)])


def inputs_path(qlog_path: str) -> str:
    """The inputs log beside a flight log: ``vehicle1.qlog`` -> ``vehicle1.inputs.jsonl``."""
    stem = qlog_path[:-5] if qlog_path.endswith(".qlog") else qlog_path
    return stem + ".inputs.jsonl"


class InputRecorder:
    """The inputs log: one JSON object per line, in the order the vehicle saw them.

    ``{"f": N, "link": L, "peer": [host, port], "hex": "fd..."}``: a message the endpoint
    handled (as the ground-station link L -- 0: API 14580+i, 1: GCS 18570+i -- accepted
    it: well formed and, with signing, correctly signed), after N sensor frames;
    ``{"f": N, "mission": [[seq, frame, command, ...], ...], "type": T}``: a mission list
    accepted by the mission server (``MissionItem`` fields in order); ``{"f": N,
    "mission_current": S}``: MISSION_SET_CURRENT accepted. Every record is flushed at
    once (inputs are rare next to the 200 Hz frames), so it is on disk before the frame
    that follows it is even processed: a flight log cut by ``kill -9`` never has frames
    whose inputs are missing.
    """

    def __init__(self, path: str):
        os.makedirs(os.path.dirname(os.path.abspath(path)) or ".", exist_ok=True)
        self.path = path
        self._f = open(path, "w")
        self.records = 0
        self.frames = 0          # sensor frames processed so far (counted by FlightRecorder)

    def _write(self, obj: dict) -> None:
        self._f.write(json.dumps(obj, separators=(",", ":")) + "\n")
        self._f.flush()
        self.records += 1

    def message(self, link: int, peer, msg) -> None:
        """A message handed to the endpoint: its frame as received (pymavlink keeps the
        bytes; a fast-path record is packed again, byte-identical for a plain frame)."""
        self._write({"f": self.frames, "link": link, "peer": list(peer) if isinstance(peer, tuple) else peer,
                     "hex": frame_bytes(msg).hex()})

    def mission(self, mission_type: int, items) -> None:
        self._write({"f": self.frames, "type": int(mission_type),
                     "mission": [list(dataclasses.astuple(it)) for it in items]})

    def mission_current(self, seq: int) -> None:
        self._write({"f": self.frames, "mission_current": int(seq)})

    def close(self) -> None:
        if not self._f.closed:
            self._f.flush()
            self._f.close()


class FlightRecorder:
    def __init__(self, path: str, meta: dict, terms: list[str], inputs: Optional[InputRecorder] = None):
        self.path = path
        self.terms = list(terms)
        self.inputs = inputs
        meta = dict(meta, tasks=TASKS, events=EVENTS, terms=self.terms, failsafes=list(FAILSAFE_SOURCES))
        if inputs is not None:
            meta["inputs_log"] = os.path.basename(inputs.path)
        self.writer = FlightLogWriter(path, BASE_COLUMNS + [(f"term_{k}", "<f8") for k in self.terms], meta)

    def write(self, rec: FrameRecord, armed: bool, mode: int, task: str, nav_current: int) -> None:
        f, e, r = rec.frame, rec.est, rec.ref
        u = rec.cmd.u if rec.cmd is not None else (0.0, 0.0, 0.0, 0.0)
        ed = rec.cmd.euler_d if rec.cmd is not None else (0.0, 0.0, 0.0)
        ev = 0
        for kind, _ in rec.events:
            if kind in EVENTS:
                ev |= 1 << EVENTS.index(kind)
        terms = rec.cmd.terms if rec.cmd is not None else {}
        vals = [f.t, f.time_usec, *f.accel, *f.gyro, *f.mag, f.sonar_m, int(f.sonar_valid),
                *f.mocap_p, *f.mocap_euler, int(f.mocap_valid),
                *e.p, *e.v, *e.euler, *e.rates, *e.thrust_att, e.thrust_z,
                *r.p, *r.v, r.psi, *ed, *u, *rec.pwm,
                int(rec.saturated), int(armed), mode, TASKS.index(task) if task in TASKS else 255,
                nav_current, ev, self.inputs.records if self.inputs is not None else 0,
                rec.failsafe, f.battery_v, f.battery_a]
        vals += [float(terms.get(k, math.nan)) for k in self.terms]
        self.writer.write(vals)
        if self.inputs is not None:
            self.inputs.frames += 1

    def close(self) -> None:
        self.writer.close()
        if self.inputs is not None:
            self.inputs.close()

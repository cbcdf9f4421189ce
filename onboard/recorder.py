"""The onboard high-rate flight log: one record per sensor frame (docs/logs.md).

Columns: the frame's sensor inputs, the estimate, the reference, the controller's
output u and its logged terms (feedback/feed-forward parts, theta-hat, bump weights,
PPB ratios ... whatever the controller reports), the PWM sent, arming, flight mode,
navigator task and events. Term columns are those of the controller the process
started with (``controller_terms``); terms of a controller swapped in later that have
no column are not recorded.
"""

from __future__ import annotations

import copy
import math
from typing import Optional

from onboard.control.base import Controller, Estimate, Reference
from onboard.vehicle import FrameRecord
from protocol.flightlog import FlightLogWriter

TASKS = ["idle", "takeoff", "mission_takeoff", "mission", "hold", "land", "rtl", "offboard"]
EVENTS = ["reached", "current", "mission_done", "landed", "takeoff_done"]

BASE_COLUMNS = (
    [("t", "<f8"), ("time_usec", "<u8")]
    + [(f"acc_{a}", "<f4") for a in "xyz"] + [(f"gyro_{a}", "<f4") for a in "xyz"]
    + [(f"mag_{a}", "<f4") for a in "xyz"]
    + [("sonar_m", "<f4"), ("sonar_valid", "u1")]
    + [(f"mocap_{a}", "<f8") for a in "xyz"] + [(f"mocap_{a}", "<f4") for a in ("phi", "theta", "psi")]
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
       ("nav_current", "<u2"), ("events", "u1")]
)

MAX_TERMS = 64


def controller_terms(ctrl: Controller) -> list[str]:
    """The term names a controller reports, from one update of a throw-away copy."""
    probe = copy.deepcopy(ctrl)
    probe.reset()
    est = Estimate(t=0.0, p=(0.0, 0.0, 1.0), on_ground=False)
    return sorted(probe.update(est, Reference(p=(0.0, 0.0, 1.0))).terms)[:MAX_TERMS]


class FlightRecorder:
    def __init__(self, path: str, meta: dict, terms: list[str]):
        self.path = path
        self.terms = list(terms)
        meta = dict(meta, tasks=TASKS, events=EVENTS, terms=self.terms)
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
                nav_current, ev]
        vals += [float(terms.get(k, math.nan)) for k in self.terms]
        self.writer.write(vals)

    def close(self) -> None:
        self.writer.close()

"""Failsafes: what the vehicle does on its own when something it depends on goes away.

A pure class, no I/O and no clock: ``Failsafe.update(t, inputs)`` runs once per DAQ
frame, *before* the estimator (so a stale estimate can be reset before it is used),
with the frame's sensor time ``t`` and what the pipeline knows (``FailsafeInputs``),
and returns the actions to take now (``FailsafeAction``, most important first). The
commander carries them out (onboard/commander.py ``apply_failsafe``), the endpoint
sends each one's text as STATUSTEXT with its severity, the flight log marks the frame
(onboard/recorder.py: event ``failsafe``, column ``failsafe``). Every time is sensor
time, so in lockstep the thresholds are in simulated seconds whatever the speed-up.

| failsafe | trigger | action | parameters |
|---|---|---|---|
| ground-station link | no GCS HEARTBEAT for COM_DL_LOSS_T, armed and airborne, once a GCS was seen | NAV_DLL_ACT: 1 hold, then land after COM_DLL_HOLD_T; 2 return; 3 land; 0 off | COM_DL_LOSS_T, NAV_DLL_ACT, COM_DLL_HOLD_T |
| motion capture | no valid mocap position for COM_POS_FS_DELAY while airborne | level attitude, descend at FS_DESC_SPEED on the sonar altitude, land, disarm | COM_POS_FS_DELAY, FS_DESC_SPEED |
| DAQ frames stale | a gap of more than COM_DAQ_GAP_T between frames | reset estimator and controller; land if airborne (the descent above if mocap is gone) | COM_DAQ_GAP_T |
| geofence | farther than GF_MAX_HOR_DIST from home or higher than GF_MAX_VER_DIST over it | GF_ACTION: 1 warn, 2 hold, 3 return (below the fence ceiling), 5 land | GF_ACTION, GF_MAX_HOR_DIST, GF_MAX_VER_DIST |
| battery | estimated charge below BAT_LOW_THR (warn) / BAT_CRIT_THR | COM_LOW_BAT_ACT: 0 warn, 2 land, 3 return | BAT_LOW_THR, BAT_CRIT_THR, COM_LOW_BAT_ACT |

Actions are ranked warn < hold < return < land < descend (the last needs no position);
a failsafe never replaces a stronger action already in force, it only reports itself.
A command from a ground station after a failsafe takes over (``user_override``), except
that nothing needing a position is accepted while the mocap descent is on.

With no DAQ frames at all the vehicle cannot act (the loop is sensor-driven): the DAQ
side's watchdog sets the motors to zero when the vehicle stops answering (sitl/host.py
``watchdog_s``, as the Qball's DAQ does), and the vehicle, when frames come back after a
gap, applies the DAQ rule above. docs/failsafes.md has the whole story.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

from pymavlink.dialects.v20 import common as mavlink

Vec3 = tuple[float, float, float]

WARNING = mavlink.MAV_SEVERITY_WARNING
CRITICAL = mavlink.MAV_SEVERITY_CRITICAL
INFO = mavlink.MAV_SEVERITY_INFO

#: failsafe sources, by their code in the flight log's ``failsafe`` column (0 = none)
SOURCES = ("none", "gcs_link", "mocap", "daq", "geofence", "battery")
#: action strength; an action never replaces a stronger one
RANK = {"info": -1, "warn": 0, "hold": 1, "rtl": 2, "land": 3, "descend": 4}

DLL_OFF, DLL_HOLD_LAND, DLL_RTL, DLL_LAND = 0, 1, 2, 3            # NAV_DLL_ACT
GF_NONE, GF_WARN, GF_HOLD, GF_RTL, GF_TERMINATE, GF_LAND = 0, 1, 2, 3, 4, 5   # GF_ACTION (PX4's)
BAT_WARN, BAT_LAND, BAT_RTL = 0, 2, 3                             # COM_LOW_BAT_ACT
FENCE_CEILING_MARGIN_M = 0.3   # a return after a vertical breach flies this far below the ceiling


@dataclass
class FailsafeParams:
    gcs_loss_s: float = 10.0        # COM_DL_LOSS_T
    gcs_loss_action: int = DLL_OFF  # NAV_DLL_ACT (off by default, as in PX4: one-shot CLI commands are no GCS)
    gcs_hold_s: float = 10.0        # COM_DLL_HOLD_T: hold this long before landing (NAV_DLL_ACT 1)
    mocap_loss_s: float = 0.2       # COM_POS_FS_DELAY
    descent_mps: float = 0.3        # FS_DESC_SPEED
    daq_gap_s: float = 0.1          # COM_DAQ_GAP_T
    fence_action: int = GF_RTL      # GF_ACTION
    fence_hor_m: float = 0.0        # GF_MAX_HOR_DIST, 0 = no limit
    fence_ver_m: float = 0.0        # GF_MAX_VER_DIST, 0 = no limit
    bat_low: float = 0.15           # BAT_LOW_THR
    bat_crit: float = 0.07          # BAT_CRIT_THR
    bat_action: int = BAT_LAND      # COM_LOW_BAT_ACT


@dataclass
class FailsafeInputs:
    """What the failsafes look at, once per frame (sensor time)."""

    armed: bool = False
    airborne: bool = False                   # armed, flying a task, not landed
    p: Vec3 = (0.0, 0.0, 0.0)                # the latest position estimate, ENU
    home: Vec3 = (0.0, 0.0, 0.0)
    mocap_valid: bool = False                # this frame carries a valid mocap position
    gcs_heartbeat_t: Optional[float] = None  # sensor time of the last GCS HEARTBEAT; None: never
    battery: Optional[float] = None          # estimated remaining charge 0..1; None: unknown
    frame_dt: Optional[float] = None         # time since the previous frame; None: first frame


@dataclass(frozen=True)
class FailsafeAction:
    source: str        # one of SOURCES
    action: str        # info | warn | hold | rtl | land | descend | reset
    severity: int      # MAV_SEVERITY_*
    text: str          # STATUSTEXT (at most 50 characters are sent)
    alt: Optional[float] = None   # rtl: the altitude to return at (None: the current one)

    @property
    def code(self) -> int:
        return SOURCES.index(self.source)


class Failsafe:
    def __init__(self, params: Optional[FailsafeParams] = None):
        self.params = params or FailsafeParams()
        self.active: Optional[str] = None          # the source whose action is in force
        self.active_action: Optional[str] = None
        self._mocap_t: Optional[float] = None      # last valid mocap
        self._mocap_lost = False
        self._gcs_lost_at: Optional[float] = None  # sensor time the link-loss action was taken
        self._gcs_land_pending = False
        self._fence_breached = False
        self._bat_warned = False
        self._bat_crit = False
        self.position_ok = False                   # a mocap position within COM_POS_FS_DELAY
        self.battery: Optional[float] = None

    @property
    def code(self) -> int:
        """The failsafe in force, as its index in SOURCES (0: none)."""
        return SOURCES.index(self.active) if self.active else 0

    # -- notifications from the commander ----------------------------------------------------
    def user_override(self) -> None:
        """A ground station commanded a mode: it takes over from the failsafe in force."""
        if self.active not in ("mocap", "daq") or self.position_ok:
            self.active = self.active_action = None
        self._gcs_land_pending = False

    def disarmed(self) -> None:
        self.active = self.active_action = None
        self._gcs_lost_at = None
        self._gcs_land_pending = False
        self._fence_breached = False

    @property
    def descending_blind(self) -> bool:
        """The mocap descent is in force (no position: refuse anything that needs one)."""
        return self.active_action == "descend" and not self.position_ok

    def arming_problem(self) -> Optional[str]:
        p = self.params
        if self.battery is not None and self.battery < p.bat_crit:
            return (f"arming refused: battery {100 * self.battery:.0f} % below "
                    f"BAT_CRIT_THR {100 * p.bat_crit:.0f} %")
        return None

    # -- per frame ---------------------------------------------------------------------------
    def update(self, t: float, x: FailsafeInputs) -> list[FailsafeAction]:
        p = self.params
        out: list[FailsafeAction] = []
        self.battery = x.battery

        # motion capture: position validity, tracked always (arming and commands use it)
        if x.mocap_valid:
            self._mocap_t = t
        self.position_ok = self._mocap_t is not None and t - self._mocap_t <= p.mocap_loss_s

        # DAQ frames stale: the estimate is reset before this frame is used
        if x.frame_dt is not None and x.frame_dt > p.daq_gap_s:
            out.append(FailsafeAction("daq", "reset", CRITICAL,
                                      f"DAQ frames stale ({x.frame_dt:.2f} s gap): estimate reset"))
            if x.airborne:
                if x.mocap_valid:
                    out.append(FailsafeAction("daq", "land", CRITICAL, "DAQ gap in flight: landing"))
                else:
                    out.append(self._descend("daq", "DAQ gap, no mocap: descending level"))

        if x.airborne and not self.position_ok and self._mocap_t is not None and not self._mocap_lost:
            self._mocap_lost = True
            out.append(self._descend("mocap", f"mocap lost {t - self._mocap_t:.1f} s: "
                                              f"descending level {p.descent_mps:g} m/s"))
        elif self._mocap_lost and self.position_ok:
            self._mocap_lost = False
            out.append(FailsafeAction("mocap", "info", INFO, "mocap position regained"))

        # ground-station link
        hb = x.gcs_heartbeat_t
        if p.gcs_loss_action != DLL_OFF and hb is not None:
            lost = t - hb > p.gcs_loss_s
            if lost and x.airborne and self._gcs_lost_at is None:
                self._gcs_lost_at = t
                a = p.gcs_loss_action
                what = {DLL_HOLD_LAND: ("hold", f"GCS link lost {p.gcs_loss_s:g} s: hold, land in "
                                                f"{p.gcs_hold_s:g} s"),
                        DLL_RTL: ("rtl", f"GCS link lost {p.gcs_loss_s:g} s: returning"),
                        DLL_LAND: ("land", f"GCS link lost {p.gcs_loss_s:g} s: landing")}.get(
                    a, ("land", f"GCS link lost {p.gcs_loss_s:g} s: landing"))
                out.append(FailsafeAction("gcs_link", what[0], WARNING, what[1]))
                self._gcs_land_pending = a == DLL_HOLD_LAND
            elif (self._gcs_land_pending and self._gcs_lost_at is not None and lost and x.airborne
                  and t - self._gcs_lost_at >= p.gcs_hold_s and self.active == "gcs_link"):
                self._gcs_land_pending = False
                out.append(FailsafeAction("gcs_link", "land", CRITICAL,
                                          f"GCS link still lost after {p.gcs_hold_s:g} s hold: landing"))
            elif not lost and self._gcs_lost_at is not None:
                self._gcs_lost_at = None
                self._gcs_land_pending = False
                out.append(FailsafeAction("gcs_link", "info", INFO, "GCS link regained"))

        # geofence (needs a position)
        if (p.fence_action != GF_NONE and (p.fence_hor_m > 0 or p.fence_ver_m > 0)
                and x.airborne and self.position_ok):
            hor = math.hypot(x.p[0] - x.home[0], x.p[1] - x.home[1])
            up = x.p[2] - x.home[2]
            over_h = p.fence_hor_m > 0 and hor > p.fence_hor_m
            over_v = p.fence_ver_m > 0 and up > p.fence_ver_m
            if (over_h or over_v) and not self._fence_breached:
                self._fence_breached = True
                where = (f"{hor:.1f} m from home > {p.fence_hor_m:g}" if over_h
                         else f"{up:.1f} m high > {p.fence_ver_m:g}")
                out.append(self._fence_action(where, x, over_v))
            elif self._fence_breached and not (over_h or over_v):
                self._fence_breached = False

        # battery
        b = x.battery
        if b is not None:
            if b < p.bat_low and not self._bat_warned:
                self._bat_warned = True
                out.append(FailsafeAction("battery", "warn", WARNING, f"battery low: {100 * b:.0f} %"))
            if b < p.bat_crit and not self._bat_crit and x.airborne:
                self._bat_crit = True
                act = {BAT_LAND: "land", BAT_RTL: "rtl"}.get(p.bat_action, "warn")
                what = {"land": "landing", "rtl": "returning", "warn": "land now"}[act]
                out.append(FailsafeAction("battery", act, CRITICAL, f"battery critical {100 * b:.0f} %: {what}"))

        return self._arbitrate(out)

    # -- helpers ------------------------------------------------------------------------------
    def _descend(self, source: str, text: str) -> FailsafeAction:
        return FailsafeAction(source, "descend", CRITICAL, text)

    def _fence_action(self, where: str, x: FailsafeInputs, vertical: bool) -> FailsafeAction:
        p = self.params
        a = p.fence_action
        if a == GF_WARN:
            return FailsafeAction("geofence", "warn", WARNING, f"geofence: {where}")
        if a == GF_HOLD:
            return FailsafeAction("geofence", "hold", CRITICAL, f"geofence: {where}: holding")
        if a == GF_RTL:
            alt = None
            if vertical or (p.fence_ver_m > 0 and x.p[2] - x.home[2] > p.fence_ver_m - FENCE_CEILING_MARGIN_M):
                alt = x.home[2] + max(0.3, p.fence_ver_m - FENCE_CEILING_MARGIN_M)
            return FailsafeAction("geofence", "rtl", CRITICAL, f"geofence: {where}: returning", alt)
        # GF_LAND, and GF_TERMINATE (not supported on this vehicle: it lands instead)
        return FailsafeAction("geofence", "land", CRITICAL, f"geofence: {where}: landing")

    def _arbitrate(self, actions: list[FailsafeAction]) -> list[FailsafeAction]:
        """Keep resets and texts; of the flight actions, only those stronger than the one in
        force take effect (the others are reported as warnings)."""
        out = []
        for a in sorted(actions, key=lambda a: -RANK.get(a.action, 10)):
            if a.action in ("reset", "info", "warn"):
                out.append(a)
                continue
            cur = RANK.get(self.active_action, -2) if self.active_action else -2
            if RANK[a.action] > cur:
                self.active, self.active_action = a.source, a.action
                out.append(a)
            else:
                out.append(FailsafeAction(a.source, "warn", a.severity, a.text + " (already " +
                                          {"hold": "holding", "rtl": "returning", "land": "landing",
                                           "descend": "descending"}[self.active_action] + ")"))
        # resets first: they act on the estimate before the frame is used
        out.sort(key=lambda a: a.action != "reset")
        return out

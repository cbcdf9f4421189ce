"""The vehicle's parameters, served over the MAVLink parameter protocol.

The set is fixed at start-up (ground stations cache parameter lists):

* ``CTRL_TYPE`` (INT32): the controller, by its registry number (see
  ``onboard --list-controllers``); ``ATT_FILTER`` (INT32): 0 Kalman (3.5.2),
  1 complementary (3.5.3). Both change only while disarmed.
* PX4-named navigation parameters that existing clients use: ``MIS_TAKEOFF_ALT``
  (MAVSDK reads and sets the takeoff altitude through it), ``MPC_XY_CRUISE``,
  ``MPC_ACC_HOR``, ``MPC_Z_VEL_MAX_UP``, ``MPC_LAND_SPEED``, ``NAV_ACC_RAD``,
  ``COM_DISARM_PRFLT``, ``COM_OF_LOSS_T``.
* Failsafe thresholds and actions (onboard/failsafe.py, docs/failsafes.md), PX4's
  names where PX4 has the parameter: ``COM_DL_LOSS_T``, ``NAV_DLL_ACT``, ``GF_ACTION``,
  ``GF_MAX_HOR_DIST``, ``GF_MAX_VER_DIST``, ``COM_POS_FS_DELAY``, ``BAT_LOW_THR``,
  ``BAT_CRIT_THR``, ``COM_LOW_BAT_ACT``, ``BAT_N_CELLS``, ``BAT_R_INTERNAL``; and this
  stack's own ``COM_DLL_HOLD_T``, ``FS_DESC_SPEED``, ``COM_DAQ_GAP_T``. They act at once,
  also in flight.
* Every controller's gains (REAL32), one per numeric field of its gains dataclass at
  any depth, named ``<PREFIX>_<PATH>`` with units dropped and long paths abbreviated
  to fit 16 characters (``onboard --list-params`` prints the mapping). Setting a gain
  of the active controller rebuilds it with the new gains (integrators restart).
"""

from __future__ import annotations

import logging
from typing import Any, Optional

from onboard.battery import BatteryParams
from onboard.control import registry
from onboard.control.gains import leaves
from onboard.estimation.estimator import ATTITUDE_FILTERS
from onboard.failsafe import FailsafeParams
from onboard.navigator import NavParams
from protocol.params import REAL32, ParamRejected, ParamStore
from pymavlink.dialects.v20 import common as mavlink

log = logging.getLogger("onboard.params")

INT32 = mavlink.MAV_PARAM_TYPE_INT32

NAV_PARAMS = {  # name: (NavParams field, min, max, description)
    "MIS_TAKEOFF_ALT": ("takeoff_alt_m", 0.2, 50.0, "takeoff altitude over home, m"),
    "MPC_XY_CRUISE": ("cruise_mps", 0.1, 5.0, "mission cruise speed, m/s"),
    "MPC_ACC_HOR": ("accel_mps2", 0.1, 5.0, "mission acceleration limit, m/s^2"),
    "MPC_Z_VEL_MAX_UP": ("climb_mps", 0.1, 3.0, "climb speed, m/s"),
    "MPC_LAND_SPEED": ("land_mps", 0.1, 2.0, "landing descent speed, m/s"),
    "NAV_ACC_RAD": ("acceptance_m", 0.02, 100.0, "waypoint acceptance radius, m"),
}


#: name: (object, field, type, min, max, description); object "fs" = FailsafeParams, "bat" = BatteryParams
FAILSAFE_PARAMS = {
    "COM_DL_LOSS_T": ("fs", "gcs_loss_s", REAL32, 1.0, 300.0, "GCS link loss: no GCS HEARTBEAT for this long, s"),
    "NAV_DLL_ACT": ("fs", "gcs_loss_action", INT32, 0, 3,
                    "GCS link loss action: 0 off, 1 hold then land, 2 return, 3 land"),
    "COM_DLL_HOLD_T": ("fs", "gcs_hold_s", REAL32, 0.0, 300.0, "GCS link loss (NAV_DLL_ACT 1): hold, then land, s"),
    "COM_POS_FS_DELAY": ("fs", "mocap_loss_s", REAL32, 0.05, 5.0,
                         "mocap position lost this long: level descent, s"),
    "FS_DESC_SPEED": ("fs", "descent_mps", REAL32, 0.1, 1.0, "failsafe descent speed without position, m/s"),
    "COM_DAQ_GAP_T": ("fs", "daq_gap_s", REAL32, 0.02, 5.0,
                      "DAQ frame gap that makes the estimate stale (reset, land), s"),
    "GF_ACTION": ("fs", "fence_action", INT32, 0, 5,
                  "geofence breach: 0 none, 1 warning, 2 hold, 3 return, 4/5 land"),
    "GF_MAX_HOR_DIST": ("fs", "fence_hor_m", REAL32, 0.0, 10000.0, "geofence radius around home, m (0: none)"),
    "GF_MAX_VER_DIST": ("fs", "fence_ver_m", REAL32, 0.0, 10000.0, "geofence ceiling over home, m (0: none)"),
    "BAT_LOW_THR": ("fs", "bat_low", REAL32, 0.0, 0.5, "battery low warning below this charge (0..1)"),
    "BAT_CRIT_THR": ("fs", "bat_crit", REAL32, 0.0, 0.5, "battery critical below this charge (0..1)"),
    "COM_LOW_BAT_ACT": ("fs", "bat_action", INT32, 0, 3, "battery critical: 0/1 warning, 2 land, 3 return"),
    "BAT_N_CELLS": ("bat", "cells", INT32, 1, 12, "battery cells in series"),
    "BAT_R_INTERNAL": ("bat", "r_internal_ohm", REAL32, 0.0, 1.0,
                       "battery internal resistance (sag compensation), ohm"),
}


_UNIT_SUFFIXES = ("_rad_s_per_m", "_rad_per_m", "_radps", "_rad_s", "_mps2", "_mps", "_1ps", "_pwm",
                  "_rad", "_m", "_s")


def _compact(component: str) -> str:
    for suf in _UNIT_SUFFIXES:
        if component.endswith(suf) and len(component) > len(suf):
            return component[: -len(suf)]
    return component


def param_name(prefix: str, path: str) -> str:
    """A <= 16-character MAVLink parameter id for a controller gain, e.g. AQT_POS_KP."""
    comps = [_compact(c).upper() for c in path.split(".")]
    initials = ["".join(w[:1] for w in c.split("_")) for c in comps[:-1]]
    for name in (f"{prefix}_{'_'.join(comps)}",                       # AQT_POS_KP
                 f"{prefix}_{'_'.join(initials + comps[-1:])}",       # PBI_PL_RHO_INF
                 f"{prefix}_{''.join(initials)}_{comps[-1]}"):        # PBI_AL_THETA0_0
        if len(name) <= 16:
            return name
    return name[:16]


def gain_params(g: Any, prefix: str) -> dict[str, tuple[str, float]]:
    """Parameter id -> (dotted gains path, default) for every numeric gain in dataclass ``g``."""
    out: dict[str, tuple[str, float]] = {}
    for path, v in leaves(g).items():
        name = param_name(prefix, path)
        if name in out:
            log.warning("gain %s of %s collides with %s as parameter %s; not exposed",
                        path, prefix, out[name][0], name)
            continue
        out[name] = (path, float(v))
    return out


def gain_limit(default: float) -> float:
    """A gain parameter may be set within +-max(1000, 10^4 |default|)."""
    return max(1.0e3, 1.0e4 * abs(default))


class VehicleParameters:
    def __init__(self, controller: str = "baseline", attitude_filter: str = "kalman"):
        registry.names()  # load the controller modules
        if controller not in registry.CONTROLLERS:
            raise ValueError(f"unknown controller {controller!r}; choose one of {', '.join(registry.names())}")
        self.controller = controller
        self.attitude_filter = attitude_filter
        self.nav = NavParams()
        self.failsafe = FailsafeParams()
        self.battery = BatteryParams()
        self.proc = None
        self.store = ParamStore(on_change=self._on_change)
        s = self.store
        s.add("CTRL_TYPE", INT32, registry.CONTROLLERS[controller][0], 1,
              max(t for t, _ in registry.CONTROLLERS.values()), "controller (onboard --list-controllers)")
        s.add("ATT_FILTER", INT32, ATTITUDE_FILTERS.index(attitude_filter), 0, len(ATTITUDE_FILTERS) - 1,
              "attitude filter: 0 Kalman (3.5.2), 1 complementary (3.5.3)")
        for name, (field, lo, hi, doc) in NAV_PARAMS.items():
            s.add(name, REAL32, getattr(self.nav, field), lo, hi, doc)
        s.add("COM_DISARM_PRFLT", REAL32, 10.0, 1.0, 120.0, "auto-disarm if no takeoff, s")
        s.add("COM_OF_LOSS_T", REAL32, 1.0, 0.1, 10.0, "offboard setpoint timeout, s")
        for name, (obj, field, typ, lo, hi, doc) in FAILSAFE_PARAMS.items():
            s.add(name, typ, getattr(self._fs_obj(obj), field), lo, hi, doc)
        # gains of every controller, under its registry prefix
        self._gain_params: dict[str, tuple[str, str]] = {}   # param id -> (controller, gains path)
        for cname in registry.names():
            prefix = registry.PREFIX.get(cname, cname[:3].upper())
            for pname, (path, default) in gain_params(registry.GAINS[cname](), prefix).items():
                if pname in s:
                    log.warning("parameter %s of controller %s collides; not exposed", pname, cname)
                    continue
                # bounded (PARAM_SET of a gain to 1e30 was accepted: found by the fuzzer), far
                # beyond any tuning but small enough to keep the controllers' arithmetic finite
                lim = gain_limit(default)
                s.add(pname, REAL32, default, -lim, lim, description=f"{cname} gain {path}")
                self._gain_params[pname] = (cname, path)

    def _fs_obj(self, obj: str):
        return self.failsafe if obj == "fs" else self.battery

    # -- reading ------------------------------------------------------------------------
    def get(self, name: str):
        return self.store[name]

    def snapshot(self) -> dict:
        return self.store.values()

    def nav_params(self) -> NavParams:
        return self.nav

    def controller_gains(self, cname: Optional[str] = None) -> dict:
        """Dotted-path gain overrides for ``registry.create(..., gains=...)``: the values of
        the parameters that differ from the controller's defaults."""
        cname = cname or self.controller
        return {path: self.store[p] for p, (c, path) in self._gain_params.items()
                if c == cname and self.store[p] != self.store.param(p).default}

    def describe(self) -> list[tuple[str, str, str]]:
        """(id, value, description) of every parameter, for ``onboard --list-params``."""
        return [(p.name, repr(p.value), p.description) for p in self.store]

    # -- changing -------------------------------------------------------------------------
    def set_initial(self, name: str, text: str) -> None:
        """``--param NAME=VALUE`` at start-up; ValueError naming the problem."""
        if name not in self.store:
            raise ValueError(f"--param {name}: no such parameter")
        try:
            value = float(text)
        except ValueError:
            raise ValueError(f"--param {name}={text}: not a number") from None
        try:
            self.store.set(name, value)
        except ParamRejected as exc:
            raise ValueError(f"--param {name}={text}: {exc}") from None

    def attach(self, proc) -> None:
        """From now on changes act on the running process (``onboard.main.OnboardProcess``)."""
        self.proc = proc

    def _armed(self) -> bool:
        return self.proc is not None and self.proc.pipeline.commander.armed

    def _on_change(self, name: str, value) -> None:
        if name in NAV_PARAMS:
            setattr(self.nav, NAV_PARAMS[name][0], float(value))
        elif name in FAILSAFE_PARAMS:
            obj, field, typ = FAILSAFE_PARAMS[name][:3]
            setattr(self._fs_obj(obj), field, int(value) if typ == INT32 else float(value))
        elif name == "CTRL_TYPE":
            cname = registry.by_type(int(value))
            if self._armed():
                raise ParamRejected("CTRL_TYPE can only change while disarmed",
                                    mavlink.MAV_PARAM_ERROR_PERMISSION_DENIED)
            self.controller = cname
            if self.proc is not None:
                self.proc.replace_controller(cname)
        elif name == "ATT_FILTER":
            if self._armed():
                raise ParamRejected("ATT_FILTER can only change while disarmed",
                                    mavlink.MAV_PARAM_ERROR_PERMISSION_DENIED)
            self.attitude_filter = ATTITUDE_FILTERS[int(value)]
            if self.proc is not None:
                self.proc.replace_estimator(self.attitude_filter)
        elif name in ("COM_DISARM_PRFLT", "COM_OF_LOSS_T"):
            if self.proc is not None:
                cp = self.proc.pipeline.commander.params
                if name == "COM_DISARM_PRFLT":
                    cp.disarm_prearm_s = float(value)
                else:
                    cp.offboard_loss_s = float(value)
        elif name in self._gain_params:
            cname = self._gain_params[name][0]
            if cname == self.controller and self.proc is not None:
                try:
                    self.proc.replace_controller(cname)
                except (ValueError, TypeError) as exc:
                    raise ParamRejected(f"{name}: the controller refused the gains: {exc}") from None

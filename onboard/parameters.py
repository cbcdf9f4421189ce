"""The vehicle's parameters, served over the MAVLink parameter protocol.

The set is fixed at start-up (ground stations cache parameter lists):

* ``CTRL_TYPE`` (INT32): the controller, by its registry number (see
  ``onboard --list-controllers``); ``ATT_FILTER`` (INT32): 0 Kalman (3.5.2),
  1 complementary (3.5.3). Both change only while disarmed.
* PX4-named navigation parameters that existing clients use: ``MIS_TAKEOFF_ALT``
  (MAVSDK reads and sets the takeoff altitude through it), ``MPC_XY_CRUISE``,
  ``MPC_ACC_HOR``, ``MPC_Z_VEL_MAX_UP``, ``MPC_LAND_SPEED``, ``NAV_ACC_RAD``,
  ``COM_DISARM_PRFLT``, ``COM_OF_LOSS_T``.
* Every controller's gains, ``<PREFIX>_<FIELD>`` (REAL32), from the fields of its
  gains dataclass (tuples become ``_0``, ``_1``, ...). Setting a gain of the active
  controller rebuilds it with the new gains (integrators restart).
"""

from __future__ import annotations

import dataclasses
import logging
from typing import Any, Optional

from onboard.control import registry
from onboard.estimation.estimator import ATTITUDE_FILTERS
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
    "NAV_ACC_RAD": ("acceptance_m", 0.02, 10.0, "waypoint acceptance radius, m"),
}


def gain_fields(ctrl: Any) -> dict[str, tuple[str, Optional[int]]]:
    """Parameter-name suffix -> (gains field, tuple index) for a controller's gains dataclass."""
    g = getattr(ctrl, "gains", None)
    out: dict[str, tuple[str, Optional[int]]] = {}
    if g is None or not dataclasses.is_dataclass(g):
        return out
    for f in dataclasses.fields(g):
        v = getattr(g, f.name)
        if isinstance(v, bool):
            continue
        if isinstance(v, (int, float)):
            out[f.name.upper()] = (f.name, None)
        elif isinstance(v, tuple) and all(isinstance(x, (int, float)) for x in v):
            for k in range(len(v)):
                out[f"{f.name.upper()}_{k}"] = (f.name, k)
    return out


class VehicleParameters:
    def __init__(self, controller: str = "baseline", attitude_filter: str = "kalman"):
        registry.names()  # load the controller modules
        if controller not in registry.CONTROLLERS:
            raise ValueError(f"unknown controller {controller!r}; choose one of {', '.join(registry.names())}")
        self.controller = controller
        self.attitude_filter = attitude_filter
        self.nav = NavParams()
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
        # gains of every controller, under its registry prefix
        self._gain_params: dict[str, tuple[str, str, Optional[int]]] = {}
        for cname in registry.names():
            ctrl = registry.create(cname)
            prefix = registry.PREFIX.get(cname, cname[:3].upper())
            for suffix, (field, k) in gain_fields(ctrl).items():
                pname = f"{prefix}_{suffix}"[:16]
                if pname in s:
                    log.warning("parameter %s of controller %s collides; not exposed", pname, cname)
                    continue
                v = getattr(ctrl.gains, field)
                s.add(pname, REAL32, float(v if k is None else v[k]), description=f"{cname} gain {field}")
                self._gain_params[pname] = (cname, field, k)

    # -- reading ------------------------------------------------------------------------
    def get(self, name: str):
        return self.store[name]

    def snapshot(self) -> dict:
        return self.store.values()

    def nav_params(self) -> NavParams:
        return self.nav

    def controller_gains(self, cname: Optional[str] = None) -> dict:
        """The gains dict for ``registry.create(..., gains=...)`` from the parameters."""
        cname = cname or self.controller
        out: dict[str, Any] = {}
        for pname, (c, field, k) in self._gain_params.items():
            if c != cname:
                continue
            v = self.store[pname]
            if k is None:
                out[field] = v
            else:
                cur = list(out.get(field, ()))
                while len(cur) <= k:
                    cur.append(0.0)
                cur[k] = v
                out[field] = cur
        return {f: tuple(v) if isinstance(v, list) else v for f, v in out.items()}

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

"""SITL world configuration from TOML: true vehicle parameters, spawn poses, wind, sensors.

Example (every key optional)::

    [plant]                       # applies to every vehicle
    inertia_scale = 1.3           # true inertia = nominal * scale (the adaptive laws' uncertainty)
    drag_scale = 0.8
    mass_kg = 1.4
    lin_drag_Nspm = 0.2

    [[vehicle]]                   # per-vehicle overrides, in vehicle order
    spawn = [0.0, 0.0, 0.0]       # m, ENU
    yaw_deg = 0.0
    inertia_kgm2 = [0.04, 0.04, 0.05]

    [wind]
    mean_mps = [0.5, 0.0, 0.0]
    gust_amp_mps = [0.2, 0.0, 0.0]
    gust_period_s = 8.0

    [sensors]
    noise = true

    [battery]                     # the flight pack (sitl/battery.py); reported on the DAQ link
    capacity_mah = 5000.0
    initial_soc = 1.0             # a low value starts the flight on a nearly empty pack
    cells = 3
    r_internal_ohm = 0.03
    enabled = true

    [daq]
    watchdog_s = 0.25             # no actuator answer for this long: motors to zero (0 = off)

    [[fault]]                     # injected faults (docs/failsafes.md), any number
    kind = "mocap_loss"           # mocap_loss: no ATT_POS_MOCAP in the frames;
                                  # daq_gap: no frames at all (the onboard side sees a gap)
    at_s = 8.0                    # sim time it starts
    duration_s = 5.0              # how long (default: to the end; daq_gap needs it)
    vehicle = 0                   # which vehicle (default: every one)

Unknown keys and ill-typed values are refused with a message naming the key.
"""

from __future__ import annotations

import json
import math
import tomllib
from dataclasses import dataclass, field, fields, replace
from typing import Any

from sitl.battery import BatterySpec
from sitl.qball import QballParams, WindField
from sitl.sensors import SensorSpec


class ConfigError(ValueError):
    """A bad world configuration; the message names the offending key."""


FIXEDWING_ROLES = ("leader", "first", "ordinary")


@dataclass
class VehicleSpawn:
    p: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw_rad: float = 0.0


FAULT_KINDS = ("mocap_loss", "daq_gap")
DEFAULT_DAQ_WATCHDOG_S = 0.25


@dataclass(frozen=True)
class Fault:
    """An injected fault: ``kind`` for vehicle ``vehicle`` (None: all) during [at_s, at_s + duration_s)."""

    kind: str
    at_s: float
    duration_s: float = math.inf
    vehicle: int | None = None

    def active(self, t_s: float, vehicle: int) -> bool:
        return ((self.vehicle is None or self.vehicle == vehicle)
                and self.at_s <= t_s < self.at_s + self.duration_s)


@dataclass
class WorldConfig:
    params: list[QballParams] = field(default_factory=list)
    spawns: list[VehicleSpawn] = field(default_factory=list)
    roles: list[str] = field(default_factory=list)   # fixed-wing: Table 6.1 speed limits by role
    wind: WindField = field(default_factory=WindField)
    sensors: SensorSpec = field(default_factory=SensorSpec)
    battery: BatterySpec = field(default_factory=BatterySpec)
    daq_watchdog_s: float = DEFAULT_DAQ_WATCHDOG_S
    faults: list[Fault] = field(default_factory=list)


_PLANT_KEYS = {f.name for f in fields(QballParams)}


def _vec(v: Any, n: int, key: str) -> tuple[float, ...]:
    if not isinstance(v, (list, tuple)) or len(v) != n:
        raise ConfigError(f"{key}: expected a list of {n} numbers")
    out = []
    for x in v:
        if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
            raise ConfigError(f"{key}: {x!r} is not a finite number")
        out.append(float(x))
    return tuple(out)


def _num(v: Any, key: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ConfigError(f"{key}: {v!r} is not a finite number")
    return float(v)


def _plant_overrides(base: QballParams, table: dict, where: str) -> QballParams:
    scale_i = scale_d = None
    kw = {}
    for k, v in table.items():
        key = f"{where}.{k}"
        if k == "inertia_scale":
            scale_i = _num(v, key)
        elif k == "drag_scale":
            scale_d = _num(v, key)
        elif k in ("inertia_kgm2", "rot_drag_1ps"):
            kw[k] = _vec(v, 3, key)
        elif k in _PLANT_KEYS:
            kw[k] = _num(v, key)
        elif k in ("spawn", "yaw_deg", "role"):
            continue
        else:
            raise ConfigError(f"{key}: unknown key")
    p = replace(base, **kw)
    if scale_i is not None or scale_d is not None:
        p = p.off_nominal(scale_i if scale_i is not None else 1.0, scale_d if scale_d is not None else 1.0)
    try:
        p.validate()
    except ValueError as exc:
        raise ConfigError(f"{where}: {exc}") from None
    return p


def world_from_dict(doc: dict, n_vehicles: int) -> WorldConfig:
    unknown = set(doc) - {"plant", "vehicle", "wind", "sensors", "battery", "daq", "fault"}
    if unknown:
        raise ConfigError(f"unknown section(s): {', '.join(sorted(unknown))}")
    base = _plant_overrides(QballParams(), doc.get("plant", {}), "plant")
    per = doc.get("vehicle", [])
    if not isinstance(per, list):
        raise ConfigError("vehicle: expected an array of tables [[vehicle]]")
    if len(per) > n_vehicles:
        raise ConfigError(f"vehicle: {len(per)} entries for {n_vehicles} vehicles")
    w = WorldConfig()
    for i in range(n_vehicles):
        t = per[i] if i < len(per) else {}
        w.params.append(_plant_overrides(base, t, f"vehicle[{i}]"))
        spawn = VehicleSpawn()
        if "spawn" in t:
            spawn.p = _vec(t["spawn"], 3, f"vehicle[{i}].spawn")
        if "yaw_deg" in t:
            spawn.yaw_rad = math.radians(_num(t["yaw_deg"], f"vehicle[{i}].yaw_deg"))
        w.spawns.append(spawn)
        role = t.get("role", "leader" if i == 0 else "first" if i == 1 else "ordinary")
        if role not in FIXEDWING_ROLES:
            raise ConfigError(f"vehicle[{i}].role: must be one of {', '.join(FIXEDWING_ROLES)}")
        w.roles.append(role)
    wind = doc.get("wind", {})
    for k in wind:
        if k not in ("mean_mps", "gust_amp_mps", "gust_period_s"):
            raise ConfigError(f"wind.{k}: unknown key")
    w.wind = WindField(mean_mps=_vec(wind.get("mean_mps", (0, 0, 0)), 3, "wind.mean_mps"),
                       gust_amp_mps=_vec(wind.get("gust_amp_mps", (0, 0, 0)), 3, "wind.gust_amp_mps"),
                       gust_period_s=_num(wind.get("gust_period_s", 10.0), "wind.gust_period_s"))
    if w.wind.gust_period_s <= 0:
        raise ConfigError("wind.gust_period_s: must be positive")
    sens = doc.get("sensors", {})
    for k in sens:
        if k != "noise":
            raise ConfigError(f"sensors.{k}: unknown key")
    if not isinstance(sens.get("noise", True), bool):
        raise ConfigError("sensors.noise: expected true or false")
    w.sensors = SensorSpec(noise=sens.get("noise", True))
    w.battery = _battery(doc.get("battery", {}))
    daq = doc.get("daq", {})
    if not isinstance(daq, dict):
        raise ConfigError("daq: expected a table")
    for k in daq:
        if k != "watchdog_s":
            raise ConfigError(f"daq.{k}: unknown key")
    w.daq_watchdog_s = _num(daq.get("watchdog_s", DEFAULT_DAQ_WATCHDOG_S), "daq.watchdog_s")
    if w.daq_watchdog_s < 0:
        raise ConfigError("daq.watchdog_s: must be >= 0 (0 turns the watchdog off)")
    w.faults = _faults(doc.get("fault", []), n_vehicles)
    return w


def _battery(table: Any) -> BatterySpec:
    if not isinstance(table, dict):
        raise ConfigError("battery: expected a table")
    kw: dict[str, Any] = {}
    names = {f.name for f in fields(BatterySpec)}
    for k, v in table.items():
        if k not in names:
            raise ConfigError(f"battery.{k}: unknown key")
        if k == "enabled":
            if not isinstance(v, bool):
                raise ConfigError("battery.enabled: expected true or false")
            kw[k] = v
        elif k == "cells":
            if isinstance(v, bool) or not isinstance(v, int):
                raise ConfigError("battery.cells: expected an integer")
            kw[k] = v
        else:
            kw[k] = _num(v, f"battery.{k}")
    spec = BatterySpec(**kw)
    try:
        spec.validate()
    except ValueError as exc:
        raise ConfigError(f"battery: {exc}") from None
    return spec


def _faults(entries: Any, n_vehicles: int) -> list[Fault]:
    if not isinstance(entries, list):
        raise ConfigError("fault: expected an array of tables [[fault]]")
    out = []
    for i, t in enumerate(entries):
        where = f"fault[{i}]"
        if not isinstance(t, dict):
            raise ConfigError(f"{where}: expected a table")
        for k in t:
            if k not in ("kind", "at_s", "duration_s", "vehicle"):
                raise ConfigError(f"{where}.{k}: unknown key")
        kind = t.get("kind")
        if kind not in FAULT_KINDS:
            raise ConfigError(f"{where}.kind: must be one of {', '.join(FAULT_KINDS)}")
        if "at_s" not in t:
            raise ConfigError(f"{where}.at_s: required")
        at = _num(t["at_s"], f"{where}.at_s")
        dur = _num(t["duration_s"], f"{where}.duration_s") if "duration_s" in t else math.inf
        if at < 0 or dur <= 0:
            raise ConfigError(f"{where}: at_s must be >= 0 and duration_s > 0")
        if kind == "daq_gap" and not math.isfinite(dur):
            raise ConfigError(f"{where}.duration_s: a daq_gap needs a duration")
        veh = t.get("vehicle")
        if veh is not None and (isinstance(veh, bool) or not isinstance(veh, int) or not 0 <= veh < n_vehicles):
            raise ConfigError(f"{where}.vehicle: must be a vehicle index in 0..{n_vehicles - 1}")
        out.append(Fault(kind, at, dur, veh))
    return out


def load_world(path: str | None, n_vehicles: int) -> WorldConfig:
    """Read a world file: TOML, or the same structure as JSON (``.json``)."""
    if path is None:
        return world_from_dict({}, n_vehicles)
    try:
        with open(path, "rb") as f:
            doc = json.load(f) if path.endswith(".json") else tomllib.load(f)
    except OSError as exc:
        raise ConfigError(f"{path}: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    except ValueError as exc:
        raise ConfigError(f"{path}: not valid JSON: {exc}") from None
    if not isinstance(doc, dict):
        raise ConfigError(f"{path}: expected a table at the top level")
    try:
        return world_from_dict(doc, n_vehicles)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None

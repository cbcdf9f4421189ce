"""Mission files -> ``protocol.mission.MissionItem`` lists, and back to QGroundControl plans.

Two input formats:

1. **QGroundControl ``.plan``** (JSON, ``"fileType": "Plan"``): ``mission.items`` of
   ``"type": "SimpleItem"`` (``command``, ``frame``, ``params[7]`` with params[4..6] =
   lat, lon, alt; ``null`` means NaN), ``mission.plannedHomePosition`` [lat, lon, alt AMSL],
   ``geoFence`` polygons/circles and ``rallyPoints`` (turned into FENCE / RALLY items).
   ``ComplexItem`` entries (surveys, corridor and structure scans) are refused: they are
   QGroundControl-side generators, not MAVLink items; convert them to waypoints first.

2. **Plain waypoint list** in the project's local ENU frame (x East, y North, z Up,
   metres from home), either text (``.txt``, ``.wp``, anything not JSON)::

       # comments run to the end of the line; blank lines are ignored
       takeoff 1.0        # NAV_TAKEOFF over home to 1 m
       2 0 1              # NAV_WAYPOINT at x=2, y=0, z=1
       2 2 1 3.0          # ... with an optional hold time of 3 s
       speed 0.5          # DO_CHANGE_SPEED, ground speed 0.5 m/s
       delay 2            # NAV_DELAY 2 s
       land               # NAV_LAND below the previous waypoint ("land X Y" for elsewhere)
       rtl                # NAV_RETURN_TO_LAUNCH

   or a JSON list of ``[x, y, z]`` / ``[x, y, z, hold_s]`` waypoints.

Positions become MAV_FRAME_GLOBAL_RELATIVE_ALT_INT items (lat/lon from
``protocol.frames.enu_to_geodetic`` about ``home``), what QGroundControl, MAVSDK and PX4
expect; the degE7 integers of MISSION_ITEM_INT resolve ~1.1 cm, so a position comes back
within ~6 mm. ``local=True`` emits MAV_FRAME_LOCAL_ENU items instead (metres*1e4: 0.1 mm).

Every error is a ``MissionFileError`` naming the file, the line or item, and the field.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Optional, Sequence

from pymavlink.dialects.v20 import common as mavlink

from protocol import frames
from protocol.mission import (FENCE, GLOBAL_FRAMES, INT32_MAX, MISSION, RALLY, Limits, MissionItem,
                              check_item, horizontal_unset, local_enu, xy_to_float, xy_to_int)

Home = tuple[float, float, float]

#: Waterloo, Ontario: the default home of the SITL and of plain waypoint lists
DEFAULT_HOME: Home = (43.4723, -80.5449, 330.0)
DEFAULT_PLAN = Path(__file__).with_name("missions") / "square.plan"

M = mavlink
REL_INT = M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
PX4_FIRMWARE = M.MAV_AUTOPILOT_PX4
QUADROTOR = M.MAV_TYPE_QUADROTOR


class MissionFileError(ValueError):
    """A mission file that cannot be used; the message names where and why."""


@dataclass
class Plan:
    """What a mission file holds: the three lists and the home they were planned about."""

    mission: list[MissionItem] = field(default_factory=list)
    fence: list[MissionItem] = field(default_factory=list)
    rally: list[MissionItem] = field(default_factory=list)
    home: Home = DEFAULT_HOME
    source: str = "<plan>"

    def local_positions(self) -> list[Optional[tuple[float, float, float]]]:
        """ENU position of each mission item about ``home`` (None for items without one)."""
        out = []
        for it in self.mission:
            try:
                out.append(local_enu(it, *self.home))
            except ValueError:
                out.append(None)
        return out

    def relocated(self, home: Sequence[float]) -> "Plan":
        """The same plan flown about another home: local offsets kept, lat/lon moved.

        For running a plan made for one field at another (or in a SITL with a different
        home). Relative altitudes are kept; AMSL ones move with the home altitude.
        """
        new_home = (float(home[0]), float(home[1]), float(home[2]))

        def move(items: list[MissionItem]) -> list[MissionItem]:
            out = []
            for it in items:
                if it.frame in GLOBAL_FRAMES and not horizontal_unset(it):
                    e, n, u = local_enu(it, *self.home)
                    lat, lon, alt = frames.enu_to_geodetic((e, n, u), *new_home)
                    z = alt if it.frame in (M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_INT) else it.z
                    it = it.copy(x=_deg_e7(lat), y=_deg_e7(lon), z=z)
                out.append(it)
            return out

        return Plan(move(self.mission), move(self.fence), move(self.rally), new_home, self.source)


def _deg_e7(deg: float) -> int:
    return int(round(deg * 1e7))


def _number(value: Any, where: str, what: str, allow_null: bool = False) -> float:
    if value is None and allow_null:
        return math.nan  # QGroundControl writes NaN as null
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise MissionFileError(f"{where}: {what} must be a number, got {value!r}")
    return float(value)


def _home(value: Any, where: str) -> Home:
    if not isinstance(value, (list, tuple)) or len(value) != 3:
        raise MissionFileError(f"{where}: plannedHomePosition must be [lat, lon, alt], got {value!r}")
    lat, lon, alt = (_number(v, where, f"plannedHomePosition[{i}]") for i, v in enumerate(value))
    if not (math.isfinite(lat) and -90 <= lat <= 90 and math.isfinite(lon) and -180 <= lon <= 180
            and math.isfinite(alt)):
        raise MissionFileError(f"{where}: plannedHomePosition {value!r} is not a valid position")
    return lat, lon, alt


def _global_item(seq: int, command: int, frame: int, params: Sequence[float], lat: float, lon: float,
                 alt: float, home: Home, local: bool, mission_type: int = MISSION,
                 autocontinue: int = 1) -> MissionItem:
    """An item at (lat, lon): degE7, or LOCAL_ENU metres*1e4 when ``local`` (frame 0/3 only)."""
    p = list(params) + [0.0] * (4 - len(params))
    if not (math.isfinite(lat) and math.isfinite(lon)):
        x = y = INT32_MAX  # "unset": takeoff/land where the vehicle is
        return MissionItem(seq, frame, command, int(seq == 0), autocontinue, *p[:4], x, y, alt, mission_type)
    if local and mission_type == MISSION and frame in GLOBAL_FRAMES:
        e, n, u = frames.geodetic_to_enu(lat, lon, alt if frame in (0, 5) else home[2] + alt, *home)
        return MissionItem(seq, M.MAV_FRAME_LOCAL_ENU, command, int(seq == 0), autocontinue, *p[:4],
                           int(round(e * 1e4)), int(round(n * 1e4)), u, mission_type)
    if frame in GLOBAL_FRAMES:
        # unbounded ints on purpose: an absurd latitude is then reported as such by check_item
        x, y = _deg_e7(lat), _deg_e7(lon)
    else:  # MAV_FRAME_MISSION (param5/6 verbatim) or a local frame
        x, y = xy_to_int(lat, frame), xy_to_int(lon, frame)
    return MissionItem(seq, frame, command, int(seq == 0), autocontinue, *p[:4], x, y, alt, mission_type)


def _check(items: list[MissionItem], home: Home, source: str, labels: list[str],
           limits: Limits) -> None:
    for item, label in zip(items, labels):
        p = check_item(item, item.seq, item.mission_type, home, limits)
        if p is not None:
            raise MissionFileError(f"{source}: {label}: {p.field}: {p.reason} ({p.result_name})")


# --- QGroundControl .plan -------------------------------------------------------------------------

def parse_plan(data: Any, source: str = "<plan>", home: Optional[Sequence[float]] = None,
               local: bool = False, limits: Limits = Limits()) -> Plan:
    """A decoded ``.plan`` JSON document -> Plan. ``home`` overrides plannedHomePosition."""
    if not isinstance(data, dict) or data.get("fileType") != "Plan":
        raise MissionFileError(f"{source}: not a QGroundControl plan (fileType must be \"Plan\")")
    mission = data.get("mission")
    if not isinstance(mission, dict):
        raise MissionFileError(f"{source}: no \"mission\" object")
    if home is not None:
        plan_home = (float(home[0]), float(home[1]), float(home[2]))
    elif "plannedHomePosition" in mission:
        plan_home = _home(mission["plannedHomePosition"], source)
    else:
        plan_home = DEFAULT_HOME
    raw_items = mission.get("items", [])
    if not isinstance(raw_items, list):
        raise MissionFileError(f"{source}: mission.items must be a list")
    items: list[MissionItem] = []
    labels: list[str] = []
    for i, raw in enumerate(raw_items):
        where = f"{source}: mission item {i}"
        if not isinstance(raw, dict):
            raise MissionFileError(f"{where}: must be an object")
        kind = raw.get("type")
        if kind == "ComplexItem":
            raise MissionFileError(
                f"{where}: is a ComplexItem ({raw.get('complexItemType', 'unknown')}); surveys, "
                "corridor and structure scans are not supported - convert them to waypoints "
                "in QGroundControl first")
        if kind != "SimpleItem":
            raise MissionFileError(f"{where}: unknown item type {kind!r} (expected \"SimpleItem\")")
        command = raw.get("command")
        frame = raw.get("frame")
        if isinstance(command, bool) or not isinstance(command, int):
            raise MissionFileError(f"{where}: field command must be an integer MAV_CMD, got {command!r}")
        if isinstance(frame, bool) or not isinstance(frame, int):
            raise MissionFileError(f"{where}: field frame must be an integer MAV_FRAME, got {frame!r}")
        params = raw.get("params")
        if not isinstance(params, list) or len(params) != 7:
            raise MissionFileError(f"{where}: field params must be a list of 7 numbers, got {params!r}")
        names = ("param1", "param2", "param3", "param4", "latitude", "longitude", "altitude")
        p = [_number(v, where, f"params[{k}] ({names[k]})", allow_null=True) for k, v in enumerate(params)]
        auto = 1 if raw.get("autoContinue", True) else 0
        seq = len(items)
        item = _global_item(seq, command, frame, p[:4], p[4], p[5], p[6], plan_home, local,
                            autocontinue=auto)
        items.append(item)
        labels.append(f"mission item {i} ({_cmd(command)})")
    _check(items, plan_home, source, labels, limits)
    fence, fence_labels = _parse_fence(data.get("geoFence"), source, plan_home)
    _check(fence, plan_home, source, fence_labels, limits)
    rally, rally_labels = _parse_rally(data.get("rallyPoints"), source, plan_home)
    _check(rally, plan_home, source, rally_labels, limits)
    return Plan(items, fence, rally, plan_home, source)


def _parse_fence(fence: Any, source: str, home: Home) -> tuple[list[MissionItem], list[str]]:
    items: list[MissionItem] = []
    labels: list[str] = []
    if fence is None:
        return items, labels
    if not isinstance(fence, dict):
        raise MissionFileError(f"{source}: geoFence must be an object")
    for k, poly in enumerate(fence.get("polygons", []) or []):
        where = f"{source}: geoFence polygon {k}"
        verts = poly.get("polygon") if isinstance(poly, dict) else None
        if not isinstance(verts, list) or len(verts) < 3:
            raise MissionFileError(f"{where}: field polygon must list at least 3 [lat, lon] vertices")
        cmd = (M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION if poly.get("inclusion", True)
               else M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION)
        for j, v in enumerate(verts):
            if not isinstance(v, list) or len(v) < 2:
                raise MissionFileError(f"{where}: vertex {j} must be [lat, lon], got {v!r}")
            lat = _number(v[0], where, f"vertex {j} latitude")
            lon = _number(v[1], where, f"vertex {j} longitude")
            items.append(_global_item(len(items), cmd, M.MAV_FRAME_GLOBAL_INT, [len(verts)], lat, lon, 0.0,
                                      home, False, FENCE))
            labels.append(f"geoFence polygon {k} vertex {j}")
    for k, circ in enumerate(fence.get("circles", []) or []):
        where = f"{source}: geoFence circle {k}"
        c = circ.get("circle") if isinstance(circ, dict) else None
        if not isinstance(c, dict) or not isinstance(c.get("center"), list) or len(c["center"]) < 2:
            raise MissionFileError(f"{where}: must be {{\"circle\": {{\"center\": [lat, lon], \"radius\": r}}}}")
        lat = _number(c["center"][0], where, "center latitude")
        lon = _number(c["center"][1], where, "center longitude")
        radius = _number(c.get("radius"), where, "radius")
        cmd = (M.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION if circ.get("inclusion", True)
               else M.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION)
        items.append(_global_item(len(items), cmd, M.MAV_FRAME_GLOBAL_INT, [radius], lat, lon, 0.0, home,
                                  False, FENCE))
        labels.append(f"geoFence circle {k}")
    ret = fence.get("breachReturn")
    if isinstance(ret, list) and len(ret) == 3:
        lat, lon, alt = (_number(v, f"{source}: geoFence breachReturn", "coordinate") for v in ret)
        items.append(_global_item(len(items), M.MAV_CMD_NAV_FENCE_RETURN_POINT, M.MAV_FRAME_GLOBAL_INT, [],
                                  lat, lon, alt, home, False, FENCE))
        labels.append("geoFence breachReturn")
    return items, labels


def _parse_rally(rally: Any, source: str, home: Home) -> tuple[list[MissionItem], list[str]]:
    items: list[MissionItem] = []
    labels: list[str] = []
    if rally is None:
        return items, labels
    if not isinstance(rally, dict):
        raise MissionFileError(f"{source}: rallyPoints must be an object")
    for k, pt in enumerate(rally.get("points", []) or []):
        where = f"{source}: rally point {k}"
        if not isinstance(pt, list) or len(pt) != 3:
            raise MissionFileError(f"{where}: must be [lat, lon, alt], got {pt!r}")
        lat, lon, alt = (_number(v, where, n) for v, n in zip(pt, ("latitude", "longitude", "altitude")))
        items.append(_global_item(len(items), M.MAV_CMD_NAV_RALLY_POINT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                  [], lat, lon, alt, home, False, RALLY))
        labels.append(f"rally point {k}")
    return items, labels


def _cmd(cmd: int) -> str:
    e = M.enums["MAV_CMD"].get(cmd)
    return e.name.replace("MAV_CMD_", "") if e is not None else f"command {cmd}"


# --- plain waypoint lists -----------------------------------------------------------------------------

class _Builder:
    """Turns local ENU waypoints into items about ``home``."""

    def __init__(self, source: str, home: Home, local: bool, limits: Limits) -> None:
        self.source, self.home, self.local, self.limits = source, home, local, limits
        self.items: list[MissionItem] = []
        self.labels: list[str] = []
        self.last_xy: Optional[tuple[float, float]] = None
        self.where = source

    def _at(self, command: int, params: Sequence[float], x: float, y: float, z: float, label: str) -> None:
        # range checks in the file's own terms (x east, y north) before converting to lat/lon
        d = math.hypot(x, y)
        if d > self.limits.max_distance_m:
            name = "x" if abs(x) >= abs(y) else "y"
            raise MissionFileError(f"{self.where}: field {name}: ({x:g}, {y:g}) is {d:.0f} m from home, "
                                   f"more than {self.limits.max_distance_m:g} m")
        if abs(z) > self.limits.max_altitude_m:
            raise MissionFileError(f"{self.where}: field z: {z:g} m is more than "
                                   f"{self.limits.max_altitude_m:g} m from home")
        seq = len(self.items)
        if self.local:
            item = MissionItem(seq, M.MAV_FRAME_LOCAL_ENU, command, int(seq == 0), 1, *_pad4(params),
                               int(round(x * 1e4)), int(round(y * 1e4)), z)
        else:
            lat, lon, _ = frames.enu_to_geodetic((x, y, z), *self.home)
            item = MissionItem(seq, REL_INT, command, int(seq == 0), 1, *_pad4(params),
                               _deg_e7(lat), _deg_e7(lon), z)
        self.items.append(item)
        self.labels.append(label)

    def _plain(self, command: int, params: Sequence[float], label: str) -> None:
        seq = len(self.items)
        self.items.append(MissionItem(seq, M.MAV_FRAME_MISSION, command, int(seq == 0), 1, *_pad4(params), 0, 0,
                                      0.0))
        self.labels.append(label)

    def waypoint(self, x: float, y: float, z: float, hold: float, label: str) -> None:
        self._at(M.MAV_CMD_NAV_WAYPOINT, [hold, 0.0, 0.0, math.nan], x, y, z, label)
        self.last_xy = (x, y)

    def takeoff(self, z: float, label: str) -> None:
        x, y = self.last_xy or (0.0, 0.0)
        self._at(M.MAV_CMD_NAV_TAKEOFF, [0.0, 0.0, 0.0, math.nan], x, y, z, label)
        self.last_xy = (x, y)

    def land(self, xy: Optional[tuple[float, float]], label: str) -> None:
        x, y = xy or self.last_xy or (0.0, 0.0)
        self._at(M.MAV_CMD_NAV_LAND, [0.0, 0.0, 0.0, math.nan], x, y, 0.0, label)
        self.last_xy = (x, y)


def _pad4(params: Sequence[float]) -> list[float]:
    return (list(params) + [0.0] * 4)[:4]


def parse_waypoints(text: str, source: str = "<waypoints>", home: Optional[Sequence[float]] = None,
                    local: bool = False, limits: Limits = Limits()) -> Plan:
    """Plain waypoint list (text format or JSON list, see the module docstring) -> Plan."""
    h: Home = tuple(float(v) for v in home) if home is not None else DEFAULT_HOME  # type: ignore[assignment]
    b = _Builder(source, h, local, limits)
    stripped = text.lstrip()
    if stripped.startswith("["):
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise MissionFileError(f"{source}: line {exc.lineno}: invalid JSON: {exc.msg}") from None
        if not isinstance(data, list):
            raise MissionFileError(f"{source}: a JSON waypoint list must be a list of [x, y, z]")
        for i, wp in enumerate(data):
            where = f"{source}: waypoint {i}"
            if not isinstance(wp, list) or len(wp) not in (3, 4):
                raise MissionFileError(f"{where}: must be [x, y, z] or [x, y, z, hold_s], got {wp!r}")
            v = [_number(c, where, n) for c, n in zip(wp, ("x", "y", "z", "hold_s"))]
            _finite_fields(v, ("x", "y", "z", "hold_s"), where)
            b.where = where
            b.waypoint(v[0], v[1], v[2], v[3] if len(v) == 4 else 0.0, f"waypoint {i}")
    else:
        for lineno, line in enumerate(text.splitlines(), 1):
            words = line.split("#", 1)[0].split()
            if words:
                b.where = f"{source}: line {lineno}"
                _text_line(b, words, b.where, f"line {lineno}")
    _check(b.items, h, source, b.labels, limits)
    return Plan(b.items, [], [], h, source)


def _finite_fields(values: Sequence[float], names: Sequence[str], where: str) -> None:
    for v, n in zip(values, names):
        if not math.isfinite(v):
            raise MissionFileError(f"{where}: field {n} is not finite ({v})")


def _floats(words: Sequence[str], names: Sequence[str], where: str) -> list[float]:
    out = []
    for w, n in zip(words, names):
        try:
            v = float(w)
        except ValueError:
            raise MissionFileError(f"{where}: field {n}: {w!r} is not a number") from None
        out.append(v)
    _finite_fields(out, names, where)
    return out


def _text_line(b: _Builder, words: list[str], where: str, label: str) -> None:
    key = words[0].lower()
    args = words[1:]

    def need(n_min: int, n_max: int, usage: str) -> None:
        if not n_min <= len(args) <= n_max:
            raise MissionFileError(f"{where}: expected \"{usage}\", got {' '.join(words)!r}")

    if key == "takeoff":
        need(1, 1, "takeoff ALT")
        (z,) = _floats(args, ("altitude",), where)
        b.takeoff(z, label)
    elif key == "land":
        need(0, 2, "land [X Y]")
        if len(args) == 1:
            raise MissionFileError(f"{where}: expected \"land\" or \"land X Y\", got {' '.join(words)!r}")
        b.land(tuple(_floats(args, ("x", "y"), where)) if args else None, label)  # type: ignore[arg-type]
    elif key == "rtl":
        need(0, 0, "rtl")
        b._plain(M.MAV_CMD_NAV_RETURN_TO_LAUNCH, [], label)
    elif key == "delay":
        need(1, 1, "delay SECONDS")
        (s,) = _floats(args, ("seconds",), where)
        b._plain(M.MAV_CMD_NAV_DELAY, [s, -1.0, -1.0, -1.0], label)
    elif key == "speed":
        need(1, 1, "speed M_PER_S")
        (v,) = _floats(args, ("speed",), where)
        b._plain(M.MAV_CMD_DO_CHANGE_SPEED, [1.0, v, -1.0, 0.0], label)
    else:
        try:
            float(words[0])
        except ValueError:
            raise MissionFileError(f"{where}: unknown keyword {words[0]!r} (expected X Y Z [HOLD_S], takeoff, "
                                   "land, rtl, delay or speed)") from None
        if not 3 <= len(words) <= 4:
            raise MissionFileError(f"{where}: expected \"X Y Z [HOLD_S]\" or a keyword (takeoff, land, "
                                   f"rtl, delay, speed), got {' '.join(words)!r}")
        v = _floats(words, ("x", "y", "z", "hold_s"), where)
        b.waypoint(v[0], v[1], v[2], v[3] if len(v) == 4 else 0.0, label)


# --- files ----------------------------------------------------------------------------------------------

def load(path: str | Path, home: Optional[Sequence[float]] = None, local: bool = False,
         limits: Limits = Limits()) -> Plan:
    """Read a mission file: a QGroundControl ``.plan`` or a plain waypoint list.

    ``home``: for ``.plan`` files it overrides plannedHomePosition (used for validation
    and ``local``); for waypoint lists it is the origin of the local frame (default
    ``DEFAULT_HOME``).
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise MissionFileError(f"{p}: cannot read: {exc.strerror}") from None
    except UnicodeDecodeError:
        raise MissionFileError(f"{p}: not a text file") from None
    src = str(p)
    if p.suffix.lower() == ".plan" or text.lstrip().startswith("{"):
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise MissionFileError(f"{src}: line {exc.lineno}: invalid JSON: {exc.msg}") from None
        return parse_plan(data, src, home, local, limits)
    return parse_waypoints(text, src, home, local, limits)


def load_default(home: Optional[Sequence[float]] = None, local: bool = False) -> Plan:
    """The shipped default mission (gcs/missions/square.plan)."""
    return load(DEFAULT_PLAN, home, local)


def _json_num(v: float) -> Optional[float]:
    return None if not math.isfinite(v) else v


def to_plan(items: Iterable[MissionItem], home: Sequence[float], fence: Iterable[MissionItem] = (),
            rally: Iterable[MissionItem] = (), hover_speed: float = 1.0, cruise_speed: float = 1.0) -> dict:
    """A QGroundControl ``.plan`` document (dict, ``json.dump`` it) for ``items``.

    Global-frame items keep their frame (lat/lon = x/y / 1e7). Local-frame items
    (LOCAL_ENU / LOCAL_NED) become GLOBAL_RELATIVE_ALT items about ``home`` with full
    double-precision lat/lon, so a plan written from local items reproduces the local
    positions exactly. Fence polygons/circles and rally points are written in QGC's
    geoFence / rallyPoints sections.
    """
    h = (float(home[0]), float(home[1]), float(home[2]))
    out_items = []
    for seq, it in enumerate(items):
        frame = it.frame
        if frame in (M.MAV_FRAME_LOCAL_ENU, M.MAV_FRAME_LOCAL_NED):
            e, n, u = local_enu(it, *h)
            if math.isnan(e):
                lat = lon = math.nan
            else:
                lat, lon, _ = frames.enu_to_geodetic((e, n, u), *h)
            alt, frame = u, M.MAV_FRAME_GLOBAL_RELATIVE_ALT
        elif frame in GLOBAL_FRAMES:
            lat = math.nan if it.x == INT32_MAX else it.x / 1e7
            lon = math.nan if it.y == INT32_MAX else it.y / 1e7
            alt = it.z
            # QGC writes the float frames; the _INT variants mean the same thing
            frame = {M.MAV_FRAME_GLOBAL_INT: M.MAV_FRAME_GLOBAL,
                     M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT: M.MAV_FRAME_GLOBAL_RELATIVE_ALT}.get(frame, frame)
        else:
            lat, lon, alt = xy_to_float(it.x, frame), xy_to_float(it.y, frame), it.z
        entry: dict[str, Any] = {
            "autoContinue": bool(it.autocontinue),
            "command": it.command,
            "doJumpId": seq + 1,
            "frame": frame,
            "params": [_json_num(v) for v in (it.param1, it.param2, it.param3, it.param4, lat, lon, alt)],
            "type": "SimpleItem",
        }
        if frame in (M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_RELATIVE_ALT):
            entry["AMSLAltAboveTerrain"] = None
            entry["Altitude"] = _json_num(alt)
            entry["AltitudeMode"] = 1 if frame == M.MAV_FRAME_GLOBAL_RELATIVE_ALT else 2
        out_items.append(entry)
    polygons, circles, ret = [], [], None
    fence_items = list(fence)
    i = 0
    while i < len(fence_items):
        it = fence_items[i]
        if it.command in (M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION):
            n = max(1, int(it.param1))
            verts = fence_items[i:i + n]
            polygons.append({"inclusion": it.command == M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION,
                             "polygon": [[v.x / 1e7, v.y / 1e7] for v in verts], "version": 1})
            i += n
            continue
        if it.command in (M.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION, M.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION):
            circles.append({"circle": {"center": [it.x / 1e7, it.y / 1e7], "radius": it.param1},
                            "inclusion": it.command == M.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION, "version": 1})
        elif it.command == M.MAV_CMD_NAV_FENCE_RETURN_POINT:
            ret = [it.x / 1e7, it.y / 1e7, it.z]
        i += 1
    geofence: dict[str, Any] = {"circles": circles, "polygons": polygons, "version": 2}
    if ret is not None:
        geofence["breachReturn"] = ret
    return {
        "fileType": "Plan",
        "geoFence": geofence,
        "groundStation": "qball-stack",
        "mission": {
            "cruiseSpeed": cruise_speed,
            "firmwareType": PX4_FIRMWARE,
            "globalPlanAltitudeMode": 1,
            "hoverSpeed": hover_speed,
            "items": out_items,
            "plannedHomePosition": list(h),
            "vehicleType": QUADROTOR,
            "version": 2,
        },
        "rallyPoints": {"points": [[r.x / 1e7, r.y / 1e7, r.z] for r in rally], "version": 2},
        "version": 1,
    }


def save_plan(path: str | Path, items: Iterable[MissionItem], home: Sequence[float], **kw) -> None:
    """Write ``to_plan(items, home, **kw)`` as an indented JSON file."""
    Path(path).write_text(json.dumps(to_plan(items, home, **kw), indent=4, allow_nan=False) + "\n",
                          encoding="utf-8")

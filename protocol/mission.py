"""MAVLink mission protocol: items, validation, the vehicle-side server and client transfers.

Implements https://mavlink.io/en/services/mission.html for the three mission types
(MISSION, FENCE, RALLY) with PX4's conventions:

* upload: GCS MISSION_COUNT -> vehicle MISSION_REQUEST_INT(seq) for each item in order
  -> GCS MISSION_ITEM_INT -> ... -> vehicle MISSION_ACK. The vehicle re-requests on
  timeout and cancels (ACK MAV_MISSION_OPERATION_CANCELLED) after ``max_retries``. The
  stored list is replaced atomically only when every item arrived and validated; an
  invalid item ends the transfer with the specific MAV_MISSION_RESULT and the old list
  stays. A new MISSION_COUNT from the same client restarts the transfer.
* download: GCS MISSION_REQUEST_LIST -> MISSION_COUNT -> MISSION_REQUEST_INT(seq) ->
  MISSION_ITEM_INT ... -> GCS MISSION_ACK. Legacy MISSION_REQUEST is answered with legacy
  MISSION_ITEM, as PX4 and ArduPilot do (old pymavlink scripts wait for MISSION_ITEM).
* MISSION_CLEAR_ALL, MISSION_SET_CURRENT.

Coordinates: MISSION_ITEM_INT carries x/y as degE7 for global frames and metres*1e4 for
local frames (legacy MISSION_ITEM: degrees / metres as floats). INT32_MAX in x/y (NaN in a
legacy item) means "not set" (the MAV_CMD convention): NAV_TAKEOFF and NAV_LAND may omit
their horizontal position, meaning "where the vehicle is"; lat = lon = 0 is read the
same way for those two (ArduPilot-style plans).

Every conversion to the project's ENU frame goes through ``protocol.frames``.
"""

from __future__ import annotations

import logging
import math
import struct
import time
from dataclasses import dataclass, field, fields
from typing import Callable, Optional, Sequence

from pymavlink.dialects.v20 import common as mavlink

from protocol import frames
from protocol.client import Connection, Transaction

log = logging.getLogger(__name__)

INT32_MAX = 2**31 - 1
INT32_MIN = -(2**31)

# mission types
MISSION = mavlink.MAV_MISSION_TYPE_MISSION
FENCE = mavlink.MAV_MISSION_TYPE_FENCE
RALLY = mavlink.MAV_MISSION_TYPE_RALLY
ALL_TYPES = mavlink.MAV_MISSION_TYPE_ALL
MISSION_TYPES = (MISSION, FENCE, RALLY)

# results
ACCEPTED = mavlink.MAV_MISSION_ACCEPTED
R = mavlink  # short alias for MAV_MISSION_* below

#: AUTOPILOT_VERSION capability bits the vehicle should advertise for this server
CAPABILITIES = (mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
                | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY)

# frames
AMSL_FRAMES = (mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_INT)
RELATIVE_FRAMES = (mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
GLOBAL_FRAMES = AMSL_FRAMES + RELATIVE_FRAMES
LOCAL_FRAMES = (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_ENU)
POSITION_FRAMES = GLOBAL_FRAMES + LOCAL_FRAMES

LOCAL_SCALE = 1e4  # MISSION_ITEM_INT local x/y: metres * 1e4
DEG_SCALE = 1e7    # MISSION_ITEM_INT global x/y: degrees * 1e7
MAX_TERRAIN_M = 9000.0  # AMSL sanity bound when home is not known


def result_name(result: int) -> str:
    entry = mavlink.enums["MAV_MISSION_RESULT"].get(result)
    return entry.name if entry is not None else f"MAV_MISSION_RESULT {result}"


def type_name(mission_type: int) -> str:
    entry = mavlink.enums["MAV_MISSION_TYPE"].get(mission_type)
    return entry.name if entry is not None else f"mission_type {mission_type}"


def _f32(v: float) -> float:
    """``v`` as it travels in a MAVLink float field."""
    try:
        return struct.unpack("<f", struct.pack("<f", v))[0]
    except (OverflowError, struct.error):
        return math.copysign(math.inf, v)


def _same_float(a: float, b: float) -> bool:
    a, b = _f32(a), _f32(b)
    return a == b or (math.isnan(a) and math.isnan(b))


# --- items -----------------------------------------------------------------------

@dataclass(eq=False)
class MissionItem:
    """One MISSION_ITEM_INT: x/y are degE7 (global frames) or metres*1e4 (local frames).

    Equality compares the values as they travel on the wire (float32, NaN == NaN), so a
    list survives an upload/download round trip equal.
    """

    seq: int
    frame: int
    command: int
    current: int = 0
    autocontinue: int = 1
    param1: float = 0.0
    param2: float = 0.0
    param3: float = 0.0
    param4: float = 0.0
    x: int = 0
    y: int = 0
    z: float = 0.0
    mission_type: int = MISSION

    __hash__ = None  # mutable

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, MissionItem):
            return NotImplemented
        for f in fields(self):
            a, b = getattr(self, f.name), getattr(other, f.name)
            if isinstance(a, float) or isinstance(b, float):
                if not _same_float(float(a), float(b)):
                    return False
            elif a != b:
                return False
        return True

    @property
    def params(self) -> tuple[float, float, float, float]:
        return (self.param1, self.param2, self.param3, self.param4)

    def to_msg(self, target_system: int, target_component: int) -> mavlink.MAVLink_mission_item_int_message:
        """MISSION_ITEM_INT for this item."""
        return mavlink.MAVLink_mission_item_int_message(
            target_system, target_component, self.seq, self.frame, self.command, self.current,
            self.autocontinue, self.param1, self.param2, self.param3, self.param4,
            self.x, self.y, self.z, self.mission_type)

    def to_legacy_msg(self, target_system: int, target_component: int) -> mavlink.MAVLink_mission_item_message:
        """Deprecated float MISSION_ITEM (lat/lon lose precision in float32: ~0.5 m)."""
        return mavlink.MAVLink_mission_item_message(
            target_system, target_component, self.seq, self.frame, self.command, self.current,
            self.autocontinue, self.param1, self.param2, self.param3, self.param4,
            xy_to_float(self.x, self.frame), xy_to_float(self.y, self.frame), self.z,
            self.mission_type)

    @classmethod
    def from_msg(cls, msg) -> "MissionItem":
        """From MISSION_ITEM_INT, or legacy MISSION_ITEM (float degrees / metres converted)."""
        legacy = msg.get_type() == "MISSION_ITEM"
        frame = int(msg.frame)
        x = xy_to_int(msg.x, frame) if legacy else int(msg.x)
        y = xy_to_int(msg.y, frame) if legacy else int(msg.y)
        return cls(seq=int(msg.seq), frame=frame, command=int(msg.command), current=int(msg.current),
                   autocontinue=int(msg.autocontinue), param1=float(msg.param1),
                   param2=float(msg.param2), param3=float(msg.param3), param4=float(msg.param4),
                   x=x, y=y, z=float(msg.z), mission_type=int(getattr(msg, "mission_type", 0) or 0))

    def copy(self, **changes) -> "MissionItem":
        values = {f.name: getattr(self, f.name) for f in fields(self)}
        values.update(changes)
        return MissionItem(**values)


def _scale(frame: int) -> float:
    if frame in GLOBAL_FRAMES:
        return DEG_SCALE
    if frame in LOCAL_FRAMES:
        return LOCAL_SCALE
    return 1.0  # MAV_FRAME_MISSION and others: param5/6 verbatim


def xy_to_int(v: float, frame: int) -> int:
    """Float x/y (legacy MISSION_ITEM: degrees, metres, or raw param5/6) -> MISSION_ITEM_INT.

    NaN or out of int32 range -> INT32_MAX ("unset").
    """
    if not math.isfinite(v):
        return INT32_MAX
    s = round(v * _scale(frame))
    return int(s) if INT32_MIN <= s < INT32_MAX else INT32_MAX


def xy_to_float(v: int, frame: int) -> float:
    """MISSION_ITEM_INT x/y -> legacy float (INT32_MAX -> NaN)."""
    return math.nan if v == INT32_MAX else v / _scale(frame)


# --- positions -----------------------------------------------------------------------

POSITION_OPTIONAL = (mavlink.MAV_CMD_NAV_TAKEOFF, mavlink.MAV_CMD_NAV_LAND)


def horizontal_unset(item: MissionItem) -> bool:
    """True if the item gives no horizontal position (INT32_MAX, or 0/0 for takeoff/land)."""
    if item.x == INT32_MAX or item.y == INT32_MAX:
        return True
    return (item.command in POSITION_OPTIONAL and item.frame in GLOBAL_FRAMES
            and item.x == 0 and item.y == 0)


def local_enu(item: MissionItem, home_lat: float, home_lon: float,
              home_alt: float) -> tuple[float, float, float]:
    """Target of a navigation item in the project's ENU frame (metres from home).

    Frames: GLOBAL(_INT) altitude AMSL; GLOBAL_RELATIVE_ALT(_INT) altitude above home;
    LOCAL_NED (x north, y east, z down) and LOCAL_ENU, x/y in metres*1e4. An unset
    horizontal position (see ``horizontal_unset``) comes back as NaN x/y ("where the
    vehicle is"); a NaN altitude (allowed for NAV_LAND) as NaN z. Raises ValueError for
    a frame without a position (MAV_FRAME_MISSION, terrain frames, body frames).
    """
    unset = horizontal_unset(item)
    f = item.frame
    if f in GLOBAL_FRAMES:
        lat, lon = item.x / DEG_SCALE, item.y / DEG_SCALE
        alt = item.z if f in AMSL_FRAMES else home_alt + item.z
        e, n, u = frames.geodetic_to_enu(lat, lon, alt, home_lat, home_lon, home_alt)
    elif f == mavlink.MAV_FRAME_LOCAL_NED:
        e, n, u = frames.ned_to_enu((item.x / LOCAL_SCALE, item.y / LOCAL_SCALE, item.z))
    elif f == mavlink.MAV_FRAME_LOCAL_ENU:
        e, n, u = item.x / LOCAL_SCALE, item.y / LOCAL_SCALE, item.z
    else:
        raise ValueError(f"item {item.seq}: frame {_frame_name(f)} has no position")
    if unset:
        e = n = math.nan
    return e, n, u


def _frame_name(frame: int) -> str:
    entry = mavlink.enums["MAV_FRAME"].get(frame)
    return entry.name if entry is not None else f"frame {frame}"


# --- validation -----------------------------------------------------------------------

@dataclass
class Limits:
    """Vehicle-side limits applied to uploads."""

    max_items: int = 500             # per mission type; more -> MAV_MISSION_NO_SPACE
    max_distance_m: float = 10_000.0  # horizontal distance of any position from home
    max_altitude_m: float = 10_000.0  # |altitude relative to home|


@dataclass
class Problem:
    """Why an item (or a list) is refused: the MAV_MISSION_RESULT and a readable reason."""

    seq: Optional[int]
    result: int
    field: str
    reason: str

    @property
    def result_name(self) -> str:
        return result_name(self.result)

    @property
    def text(self) -> str:
        where = f"item {self.seq}" if self.seq is not None else "mission"
        return f"{where}: {self.field}: {self.reason}"

    def __str__(self) -> str:
        return f"{self.text} ({self.result_name})"


# Parameter rules: return None if fine, else a reason. "ANY" params are Empty/Reserved
# in the MAV_CMD spec: the receiver ignores them, so NaN (MAVSDK's default) is fine.
Rule = Optional[Callable[[float], Optional[str]]]
ANY: Rule = None


def _finite(v: float) -> Optional[str]:
    return None if math.isfinite(v) else f"{v} is not a finite number"


def _nonneg(v: float) -> Optional[str]:
    return _finite(v) or (None if v >= 0 else f"{v:g} is negative")


def _yaw(v: float) -> Optional[str]:
    # MAV_CMD: "NaN to use the current system yaw heading mode"
    if math.isnan(v):
        return None
    return _finite(v) or (None if -360.0 <= v <= 360.0 else f"yaw {v:g} deg outside +-360")


def _one_of(*allowed: float) -> Callable[[float], Optional[str]]:
    def rule(v: float) -> Optional[str]:
        return None if v in allowed else f"{v} is not one of {', '.join(f'{a:g}' for a in allowed)}"
    return rule


def _speed(v: float) -> Optional[str]:
    # DO_CHANGE_SPEED param2: -1 no change, -2 default
    return _finite(v) or (None if v >= 0 or v in (-1.0, -2.0) else f"speed {v:g} is negative")


def _throttle(v: float) -> Optional[str]:
    return _finite(v) or (None if -2.0 <= v <= 100.0 else f"throttle {v:g} outside -2..100 %")


def _delay(v: float) -> Optional[str]:
    if v == -1.0:
        return "time-of-day delays (-1) are not supported"
    return _nonneg(v)


def _land_mode(v: float) -> Optional[str]:
    return None if v in (0.0, 1.0, 2.0) else f"precision land mode {v} is not 0, 1 or 2"


def _flags(v: float) -> Optional[str]:
    return _finite(v) or (None if v >= 0 and v == int(v) else f"{v:g} is not a bitmask")


def _pitch(v: float) -> Optional[str]:
    return _finite(v) or (None if -90.0 <= v <= 90.0 else f"pitch {v:g} outside +-90 deg")


def _vertex_count(v: float) -> Optional[str]:
    return _finite(v) or (None if v >= 3 and v == int(v) else f"polygon vertex count {v:g} < 3")


def _radius(v: float) -> Optional[str]:
    return _finite(v) or (None if v > 0 else f"radius {v:g} is not positive")


def _group(v: float) -> Optional[str]:
    return _finite(v) or (None if v >= 0 and v == int(v) else f"group {v:g} is not a group id")


def _or_unset(rule: Callable[[float], Optional[str]]) -> Callable[[float], Optional[str]]:
    """``rule``, but NaN ("not set / disabled") passes: what MAVSDK sends for the unused
    params of its takeoff and land items, and what PX4 accepts."""
    return lambda v: None if math.isnan(v) else rule(v)


@dataclass(frozen=True)
class CommandSpec:
    """What a supported MAV_CMD needs: param rules and how it uses x/y/z."""

    name: str
    rules: tuple[Rule, Rule, Rule, Rule]
    position: bool = True            # x/y/z are a position
    horizontal_optional: bool = False
    z_optional: bool = False         # NaN altitude allowed
    z_used: bool = True              # False: z is Reserved (fence vertices, circles)


C = mavlink
COMMANDS: dict[int, dict[int, CommandSpec]] = {
    MISSION: {
        C.MAV_CMD_NAV_WAYPOINT: CommandSpec("NAV_WAYPOINT", (_nonneg, _nonneg, _finite, _yaw)),
        C.MAV_CMD_NAV_LOITER_TIME: CommandSpec("NAV_LOITER_TIME", (_nonneg, ANY, _finite, _yaw)),
        C.MAV_CMD_NAV_RETURN_TO_LAUNCH: CommandSpec("NAV_RETURN_TO_LAUNCH", (ANY, ANY, ANY, ANY),
                                                    position=False),
        C.MAV_CMD_NAV_LAND: CommandSpec("NAV_LAND", (_or_unset(_nonneg), _or_unset(_land_mode), ANY, _yaw),
                                        horizontal_optional=True, z_optional=True),
        C.MAV_CMD_NAV_TAKEOFF: CommandSpec("NAV_TAKEOFF", (_or_unset(_pitch), ANY, _or_unset(_flags), _yaw),
                                           horizontal_optional=True),
        C.MAV_CMD_NAV_DELAY: CommandSpec("NAV_DELAY", (_delay, ANY, ANY, ANY), position=False),
        C.MAV_CMD_DO_CHANGE_SPEED: CommandSpec("DO_CHANGE_SPEED",
                                               (_one_of(0, 1, 2, 3), _speed, _throttle, ANY),
                                               position=False),
    },
    FENCE: {
        C.MAV_CMD_NAV_FENCE_RETURN_POINT: CommandSpec("NAV_FENCE_RETURN_POINT", (ANY, ANY, ANY, ANY)),
        C.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION: CommandSpec(
            "NAV_FENCE_POLYGON_VERTEX_INCLUSION", (_vertex_count, _group, ANY, ANY), z_used=False),
        C.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION: CommandSpec(
            "NAV_FENCE_POLYGON_VERTEX_EXCLUSION", (_vertex_count, ANY, ANY, ANY), z_used=False),
        C.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION: CommandSpec(
            "NAV_FENCE_CIRCLE_INCLUSION", (_radius, _group, ANY, ANY), z_used=False),
        C.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION: CommandSpec(
            "NAV_FENCE_CIRCLE_EXCLUSION", (_radius, ANY, ANY, ANY), z_used=False),
    },
    RALLY: {
        C.MAV_CMD_NAV_RALLY_POINT: CommandSpec("NAV_RALLY_POINT", (ANY, ANY, ANY, ANY)),
    },
}

_PARAM_RESULTS = (R.MAV_MISSION_INVALID_PARAM1, R.MAV_MISSION_INVALID_PARAM2,
                  R.MAV_MISSION_INVALID_PARAM3, R.MAV_MISSION_INVALID_PARAM4)


def check_item(item: MissionItem, seq: Optional[int] = None, mission_type: Optional[int] = None,
               home: Optional[Sequence[float]] = None, limits: Limits = Limits()) -> Optional[Problem]:
    """Check one item; return the first Problem (with its MAV_MISSION_RESULT) or None.

    ``seq``: the sequence number the item must have; ``mission_type``: the list it must
    belong to (default: its own); ``home``: (lat, lon, alt AMSL) for distance checks.
    Never raises, whatever the field values.
    """
    s = item.seq
    if seq is not None and item.seq != seq:
        return Problem(s, R.MAV_MISSION_INVALID_SEQUENCE, "seq", f"expected seq {seq}, got {item.seq}")
    mt = item.mission_type if mission_type is None else mission_type
    if item.mission_type != mt:
        return Problem(s, R.MAV_MISSION_INVALID, "mission_type",
                       f"{type_name(item.mission_type)} item in a {type_name(mt)} list")
    spec = COMMANDS.get(mt, {}).get(item.command)
    if spec is None:
        return Problem(s, R.MAV_MISSION_UNSUPPORTED, "command",
                       f"{_cmd_name(item.command)} is not supported in a {type_name(mt)} list "
                       f"(supported: {', '.join(c.name for c in COMMANDS.get(mt, {}).values())})")
    for i, (rule, value) in enumerate(zip(spec.rules, item.params)):
        if rule is not None:
            why = rule(value)
            if why is not None:
                return Problem(s, _PARAM_RESULTS[i], f"param{i + 1}", f"{spec.name}: {why}")
    if not spec.position:
        if not 0 <= item.frame < mavlink.MAV_FRAME_ENUM_END:
            return Problem(s, R.MAV_MISSION_UNSUPPORTED_FRAME, "frame", f"unknown frame {item.frame}")
        return None
    if item.frame not in POSITION_FRAMES:
        return Problem(s, R.MAV_MISSION_UNSUPPORTED_FRAME, "frame",
                       f"{spec.name} in {_frame_name(item.frame)} is not supported (use "
                       "GLOBAL, GLOBAL_RELATIVE_ALT, LOCAL_NED or LOCAL_ENU)")
    if mt != MISSION and item.frame not in GLOBAL_FRAMES:
        return Problem(s, R.MAV_MISSION_UNSUPPORTED_FRAME, "frame",
                       f"{type_name(mt)} items need a global frame, got {_frame_name(item.frame)}")
    return _check_position(item, spec, home, limits)


def _check_position(item: MissionItem, spec: CommandSpec, home: Optional[Sequence[float]],
                    limits: Limits) -> Optional[Problem]:
    s = item.seq
    unset = horizontal_unset(item)
    if unset and not spec.horizontal_optional:
        return Problem(s, R.MAV_MISSION_INVALID_PARAM5_X, "x",
                       f"{spec.name} needs a horizontal position (x/y are unset)")
    global_frame = item.frame in GLOBAL_FRAMES
    if not unset and global_frame:
        lat, lon = item.x / DEG_SCALE, item.y / DEG_SCALE
        if not -90.0 <= lat <= 90.0:
            return Problem(s, R.MAV_MISSION_INVALID_PARAM5_X, "x (latitude)",
                           f"latitude {lat:.7f} deg outside +-90")
        if not -180.0 <= lon <= 180.0:
            return Problem(s, R.MAV_MISSION_INVALID_PARAM6_Y, "y (longitude)",
                           f"longitude {lon:.7f} deg outside +-180")
    # altitude
    if spec.z_used:
        if not math.isfinite(item.z):
            if not (spec.z_optional and math.isnan(item.z)):
                return Problem(s, R.MAV_MISSION_INVALID_PARAM7, "z (altitude)",
                               f"{spec.name}: altitude {item.z} is not a finite number")
        else:
            if item.frame in AMSL_FRAMES:
                if home is not None:
                    bad = abs(item.z - home[2]) > limits.max_altitude_m
                else:  # no home yet: only an Earth-sized sanity bound
                    bad = not -500.0 <= item.z <= MAX_TERRAIN_M + limits.max_altitude_m
            else:  # relative to home, or local (NED z down / ENU z up): |z| is the height
                bad = abs(item.z) > limits.max_altitude_m
            if bad:
                return Problem(s, R.MAV_MISSION_INVALID_PARAM7, "z (altitude)",
                               f"altitude {item.z:g} m in {_frame_name(item.frame)} is more than "
                               f"{limits.max_altitude_m:g} m from home")
    # horizontal distance from home
    if unset:
        return None
    if global_frame:
        if home is None:
            return None  # no home yet: only the range checks above
        e, n, _ = frames.geodetic_to_enu(item.x / DEG_SCALE, item.y / DEG_SCALE, 0.0,
                                         home[0], home[1], 0.0)
        comp_x, comp_y = n, e  # x is latitude (north), y longitude (east)
        fx, fy = "x (latitude)", "y (longitude)"
    else:
        comp_x, comp_y = item.x / LOCAL_SCALE, item.y / LOCAL_SCALE
        fx, fy = "x", "y"
    d = math.hypot(comp_x, comp_y)
    if d > limits.max_distance_m:
        x_worse = abs(comp_x) >= abs(comp_y)
        return Problem(s, R.MAV_MISSION_INVALID_PARAM5_X if x_worse else R.MAV_MISSION_INVALID_PARAM6_Y,
                       fx if x_worse else fy,
                       f"position {d:.0f} m from home, more than {limits.max_distance_m:g} m")
    return None


def _cmd_name(cmd: int) -> str:
    entry = mavlink.enums["MAV_CMD"].get(cmd)
    return entry.name if entry is not None else f"command {cmd}"


def validate(items: Sequence[MissionItem], mission_type: Optional[int] = None,
             home: Optional[Sequence[float]] = None, limits: Limits = Limits()) -> list[Problem]:
    """Every problem of a whole list (empty list: acceptable).

    Checks the count (MAV_MISSION_NO_SPACE), sequence numbers 0..n-1
    (MAV_MISSION_INVALID_SEQUENCE), each item (``check_item``) and, for fences, that
    polygon vertices come in complete polygons.
    """
    problems: list[Problem] = []
    if mission_type is None:
        mission_type = items[0].mission_type if items else MISSION
    if len(items) > limits.max_items:
        problems.append(Problem(None, R.MAV_MISSION_NO_SPACE, "count",
                                f"{len(items)} items, at most {limits.max_items} fit"))
    for i, item in enumerate(items):
        p = check_item(item, i, mission_type, home, limits)
        if p is not None:
            problems.append(p)
    if mission_type == FENCE and not problems:
        problems.extend(_check_polygons(items))
    return problems


def _check_polygons(items: Sequence[MissionItem]) -> list[Problem]:
    vertex_cmds = (C.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, C.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION)
    i = 0
    while i < len(items):
        it = items[i]
        if it.command not in vertex_cmds:
            i += 1
            continue
        n = int(it.param1)
        run = items[i:i + n]
        if len(run) < n or any(r.command != it.command or r.param1 != it.param1 for r in run):
            return [Problem(it.seq, R.MAV_MISSION_INVALID_PARAM1, "param1",
                            f"polygon starting here declares {n} vertices but they do not follow")]
        i += n
    return []


def statustext_chunks(text: str, severity: int, text_id: int, max_chunks: int = 4) -> list:
    """STATUSTEXT messages for ``text``: one if it fits 50 characters, else MAVLink 2 chunks
    (same ``id``, rising ``chunk_seq``, the last one shorter than 50: NUL-terminated)."""
    data = text.encode("ascii", "replace")[:50 * max_chunks - 1]
    if len(data) <= 50:
        return [mavlink.MAVLink_statustext_message(severity, data, 0, 0)]
    return [mavlink.MAVLink_statustext_message(severity, data[i:i + 50], text_id, k)
            for k, i in enumerate(range(0, len(data) + 1, 50))]


# --- vehicle side ----------------------------------------------------------------------------

@dataclass
class _Upload:
    client: tuple[int, int]
    peer: object
    mission_type: int
    count: int
    items: list = field(default_factory=list)
    sent_at: float = 0.0
    retries: int = 0
    legacy: bool = False  # the client answered with MISSION_ITEM: request with MISSION_REQUEST


@dataclass
class _Done:
    client: tuple[int, int]
    peer: object
    mission_type: int
    count: int
    at: float


class MissionServer:
    """Vehicle side of the mission protocol; I/O-free.

    ``send(msg, peer)`` transmits a reply to the peer a request came from (peers are
    opaque to the server: whatever the caller passes to ``handle``). ``now()`` is a
    monotonic clock in seconds, used only for protocol retries. ``on_changed(type,
    items)`` is called when a list was replaced (upload complete and valid, or cleared),
    before the client is sent MISSION_ACK ACCEPTED; raising ValueError there refuses the
    change (old list restored, ACK MAV_MISSION_ERROR with the reason);
    ``on_set_current(seq)`` on a valid MISSION_SET_CURRENT (the navigator should then
    emit MISSION_CURRENT, as the spec asks). ``home`` (lat, lon, alt AMSL) enables the
    distance checks; set it when the vehicle knows its home.

    Call ``handle`` for every received message (it returns True for mission-protocol
    messages addressed to this vehicle) and ``poll`` regularly (>= 20 Hz) for retries.
    """

    def __init__(self, send: Callable[[object, object], None], sysid: int, compid: int = 1,
                 now: Callable[[], float] = time.monotonic, limits: Optional[Limits] = None,
                 on_changed: Optional[Callable[[int, list[MissionItem]], None]] = None,
                 on_set_current: Optional[Callable[[int], None]] = None,
                 home: Optional[Sequence[float]] = None, retry_interval: float = 0.25,
                 max_retries: int = 10) -> None:
        self._send = send
        self.sysid, self.compid = sysid, compid
        self.now = now
        self.limits = limits or Limits()
        self.on_changed = on_changed
        self.on_set_current = on_set_current
        self.home = tuple(home) if home is not None else None
        self.retry_interval = retry_interval
        self.max_retries = max_retries
        self._lists: dict[int, list[MissionItem]] = {t: [] for t in MISSION_TYPES}
        self._upload: Optional[_Upload] = None
        self._text_id = 0
        self._done: Optional[_Done] = None
        self._handlers = {
            "MISSION_COUNT": self._on_count,
            "MISSION_ITEM_INT": self._on_item,
            "MISSION_ITEM": self._on_item,
            "MISSION_REQUEST_LIST": self._on_request_list,
            "MISSION_REQUEST_INT": self._on_request,
            "MISSION_REQUEST": self._on_request,
            "MISSION_ACK": self._on_ack,
            "MISSION_CLEAR_ALL": self._on_clear,
            "MISSION_SET_CURRENT": self._on_set_current,
        }

    # -- public ------------------------------------------------------------------------
    def items(self, mission_type: int = MISSION) -> list[MissionItem]:
        """A copy of the stored list of ``mission_type``."""
        return list(self._lists.get(mission_type, []))

    def set_items(self, items: Sequence[MissionItem], mission_type: int = MISSION) -> None:
        """Replace a list locally (e.g. a mission loaded at start-up); no validation."""
        self._lists[mission_type] = list(items)

    @property
    def busy(self) -> bool:
        """True while an upload is in progress."""
        return self._upload is not None

    def valid_seq(self, seq: int) -> bool:
        """Whether ``seq`` names an item of the stored mission (for DO_SET_MISSION_CURRENT)."""
        return 0 <= seq < len(self._lists[MISSION])

    def handle(self, msg, peer) -> bool:
        """Process one received message; True if it was a mission message for us."""
        handler = self._handlers.get(msg.get_type())
        if handler is None:
            return False
        if getattr(msg, "target_system", 0) not in (0, self.sysid):
            return False
        if getattr(msg, "target_component", 0) not in (0, self.compid):
            return False
        try:
            handler(msg, peer)
        except Exception:  # hostile input must never take the vehicle down
            log.exception("mission: internal error handling %s", msg.get_type())
        return True

    def poll(self) -> None:
        """Drive upload retries: re-request the awaited item, or give up."""
        up = self._upload
        if up is None:
            return
        if self.now() - up.sent_at < self.retry_interval:
            return
        if up.retries >= self.max_retries:
            log.warning("mission upload (%s) from %s: no item %d after %d requests; cancelled",
                        type_name(up.mission_type), up.client, len(up.items), up.retries + 1)
            self._upload = None
            self._ack(up.client, up.peer, up.mission_type, R.MAV_MISSION_OPERATION_CANCELLED)
            return
        up.retries += 1
        self._request(up)

    # -- replies -----------------------------------------------------------------------
    def _ack(self, client, peer, mission_type: int, result: int) -> None:
        self._send(mavlink.MAVLink_mission_ack_message(client[0], client[1], result, mission_type), peer)

    def _statustext(self, peer, text: str, severity: int = mavlink.MAV_SEVERITY_WARNING) -> None:
        self._text_id = self._text_id % 65535 + 1
        for msg in statustext_chunks(text, severity, self._text_id):
            self._send(msg, peer)

    def _reject(self, client, peer, mission_type: int, result: int, why: str) -> None:
        log.warning("mission %s from %s rejected: %s (%s)", type_name(mission_type), client, why,
                    result_name(result))
        self._statustext(peer, f"Mission rejected: {why}")
        self._ack(client, peer, mission_type, result)

    def _request(self, up: _Upload) -> None:
        seq = len(up.items)
        cls = mavlink.MAVLink_mission_request_message if up.legacy else mavlink.MAVLink_mission_request_int_message
        self._send(cls(up.client[0], up.client[1], seq, up.mission_type), up.peer)
        up.sent_at = self.now()

    # -- handlers -------------------------------------------------------------------------
    @staticmethod
    def _client(msg) -> tuple[int, int]:
        return (msg.get_srcSystem(), msg.get_srcComponent())

    def _on_count(self, msg, peer) -> None:
        client = self._client(msg)
        mt = int(getattr(msg, "mission_type", 0) or 0)
        if mt not in MISSION_TYPES:
            self._reject(client, peer, mt, R.MAV_MISSION_UNSUPPORTED, f"unknown mission type {mt}")
            return
        up = self._upload
        if up is not None and up.client != client:
            # one transfer at a time; the first client keeps it until it ends or times out
            self._reject(client, peer, mt, R.MAV_MISSION_DENIED,
                         f"upload from {up.client} in progress")
            return
        if up is not None:
            log.info("mission upload from %s restarted by a new MISSION_COUNT", client)
            self._upload = None
        count = int(msg.count)
        if count > self.limits.max_items:
            self._reject(client, peer, mt, R.MAV_MISSION_NO_SPACE,
                         f"{count} items, at most {self.limits.max_items}")
            return
        if count == 0:  # an empty list clears (QGC uploads empty fence/rally routinely)
            self._replace(mt, [], client, peer)
            return
        self._upload = _Upload(client, peer, mt, count)
        self._request(self._upload)

    def _on_item(self, msg, peer) -> None:
        client = self._client(msg)
        up = self._upload
        item = MissionItem.from_msg(msg)
        if up is None or up.client != client:
            d = self._done
            if (d is not None and d.client == client and item.mission_type == d.mission_type
                    and item.seq == d.count - 1 and self.now() - d.at < 5.0):
                # our final ACK was lost and the client resent its last item: ack again
                self._ack(client, peer, d.mission_type, ACCEPTED)
            else:
                log.debug("mission: unsolicited item %d from %s ignored", item.seq, client)
            return
        if item.mission_type != up.mission_type:
            log.debug("mission: %s item during a %s upload ignored", type_name(item.mission_type),
                      type_name(up.mission_type))
            return
        expected = len(up.items)
        if item.seq < expected:
            return  # duplicate (our re-request crossed the client's answer)
        if item.seq > expected:
            self._upload = None
            self._reject(client, peer, up.mission_type, R.MAV_MISSION_INVALID_SEQUENCE,
                         f"got item {item.seq}, expected {expected}")
            return
        problem = check_item(item, expected, up.mission_type, self.home, self.limits)
        if problem is not None:
            self._upload = None
            self._reject(client, peer, up.mission_type, problem.result, problem.text)
            return
        up.legacy = msg.get_type() == "MISSION_ITEM"
        up.peer = peer
        up.items.append(item)
        up.retries = 0
        if len(up.items) < up.count:
            self._request(up)
            return
        self._upload = None
        problems = validate(up.items, up.mission_type, self.home, self.limits)
        if problems:
            p = problems[0]
            self._reject(client, peer, up.mission_type, p.result, p.text)
            return
        self._replace(up.mission_type, up.items, client, peer)

    def _replace(self, mt: int, items: list[MissionItem], client, peer) -> None:
        # the new list is in place (and the vehicle told) before the client hears ACCEPTED
        old = self._lists[mt]
        self._lists[mt] = items
        if self.on_changed is not None:
            try:
                self.on_changed(mt, list(items))
            except ValueError as exc:  # the vehicle refuses this list now (e.g. busy)
                self._lists[mt] = old
                self._reject(client, peer, mt, R.MAV_MISSION_ERROR, str(exc))
                return
        self._done = _Done(client, peer, mt, len(items), self.now())
        log.info("mission: %s replaced, %d items from %s", type_name(mt), len(items), client)
        self._ack(client, peer, mt, ACCEPTED)

    def _on_request_list(self, msg, peer) -> None:
        client = self._client(msg)
        mt = int(getattr(msg, "mission_type", 0) or 0)
        if mt not in MISSION_TYPES:
            self._reject(client, peer, mt, R.MAV_MISSION_UNSUPPORTED, f"unknown mission type {mt}")
            return
        self._send(mavlink.MAVLink_mission_count_message(client[0], client[1], len(self._lists[mt]), mt),
                   peer)

    def _on_request(self, msg, peer) -> None:
        client = self._client(msg)
        mt = int(getattr(msg, "mission_type", 0) or 0)
        if mt not in MISSION_TYPES:
            self._reject(client, peer, mt, R.MAV_MISSION_UNSUPPORTED, f"unknown mission type {mt}")
            return
        items = self._lists[mt]
        seq = int(msg.seq)
        if seq >= len(items):
            log.warning("mission download from %s: item %d requested, %s has %d", client, seq,
                        type_name(mt), len(items))
            self._ack(client, peer, mt, R.MAV_MISSION_INVALID_SEQUENCE)
            return
        item = items[seq]
        if msg.get_type() == "MISSION_REQUEST":
            self._send(item.to_legacy_msg(client[0], client[1]), peer)
        else:
            self._send(item.to_msg(client[0], client[1]), peer)

    def _on_ack(self, msg, peer) -> None:
        client = self._client(msg)
        up = self._upload
        if up is not None and up.client == client and int(getattr(msg, "mission_type", 0) or 0) == up.mission_type:
            # the client cancels its upload (spec: ACK with MAV_MISSION_OPERATION_CANCELLED)
            log.info("mission upload from %s cancelled by the client (%s)", client, result_name(msg.type))
            self._upload = None
        # otherwise: the end of a download; nothing to keep

    def _on_clear(self, msg, peer) -> None:
        client = self._client(msg)
        mt = int(getattr(msg, "mission_type", 0) or 0)
        if mt not in MISSION_TYPES and mt != ALL_TYPES:
            self._reject(client, peer, mt, R.MAV_MISSION_UNSUPPORTED, f"unknown mission type {mt}")
            return
        up = self._upload
        if up is not None and up.client != client:
            self._reject(client, peer, mt, R.MAV_MISSION_DENIED, f"upload from {up.client} in progress")
            return
        self._upload = None
        types = MISSION_TYPES if mt == ALL_TYPES else (mt,)
        old = {t: self._lists[t] for t in types}
        for t in types:
            self._lists[t] = []
        if self.on_changed is not None:
            try:
                for t in types:
                    self.on_changed(t, [])
            except ValueError as exc:
                self._lists.update(old)
                self._reject(client, peer, mt, R.MAV_MISSION_ERROR, str(exc))
                return
        log.info("mission: cleared %s for %s", type_name(mt), client)
        self._ack(client, peer, mt, ACCEPTED)

    def _on_set_current(self, msg, peer) -> None:
        seq = int(msg.seq)
        if not self.valid_seq(seq):
            log.warning("MISSION_SET_CURRENT %d refused: mission has %d items", seq,
                        len(self._lists[MISSION]))
            self._statustext(peer, f"Set current refused: no item {seq}")
            return
        if self.on_set_current is not None:
            self.on_set_current(seq)


# --- client side -------------------------------------------------------------------------------

class MissionError(RuntimeError):
    """A mission transfer failed: the vehicle's MAV_MISSION_RESULT, or a timeout (result None)."""

    def __init__(self, text: str, result: Optional[int] = None) -> None:
        super().__init__(text)
        self.result = result

    @property
    def result_name(self) -> Optional[str]:
        return result_name(self.result) if self.result is not None else None


def _mt(msg) -> int:
    return int(getattr(msg, "mission_type", 0) or 0)


class MissionUpload(Transaction):
    """Client upload: MISSION_COUNT, answer each MISSION_REQUEST(_INT), wait for MISSION_ACK.

    MISSION_COUNT is resent every ``retry_interval`` s until the first request arrives
    (``retries`` times); items are sent as often as the vehicle requests them; if the ACK
    does not come after the last item, that item is resent (the vehicle re-acks it).
    """

    def __init__(self, items: Sequence[MissionItem], mission_type: int = MISSION, timeout: float = 10.0,
                 retry_interval: float = 0.5, retries: int = 5) -> None:
        super().__init__()
        # renumber and retag: the caller's list order is the mission
        self.items = [it.copy(seq=i, mission_type=mission_type) for i, it in enumerate(items)]
        self.mission_type = mission_type
        self.timeout = timeout
        self.retry_interval = retry_interval
        self.retries = retries
        self.max_duration = timeout
        self._started = 0.0
        self._sent_at = 0.0
        self._count_sends = 0
        self._requested = False
        self._last_sent: Optional[int] = None
        self._last_legacy = False

    def _what(self) -> str:
        return f"{type_name(self.mission_type)} upload ({len(self.items)} items) to system {self.conn.target_system}"

    def _send_count(self, now: float) -> None:
        c = self.conn
        c.send(mavlink.MAVLink_mission_count_message(c.target_system, c.target_component,
                                                     len(self.items), self.mission_type))
        self._count_sends += 1
        self._sent_at = now

    def _send_item(self, seq: int, legacy: bool, now: float) -> None:
        c = self.conn
        item = self.items[seq]
        msg = (item.to_legacy_msg if legacy else item.to_msg)(c.target_system, c.target_component)
        c.send(msg)
        self._last_sent, self._last_legacy, self._sent_at = seq, legacy, now

    def begin(self, now: float) -> None:
        self._started = now
        self._send_count(now)

    def on_message(self, msg) -> bool:
        t = msg.get_type()
        if t not in ("MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"):
            return False
        if not self.conn.addressed_to_me(msg) or _mt(msg) != self.mission_type:
            return False
        now = self.conn.now()
        if t == "MISSION_ACK":
            if msg.type == ACCEPTED:
                # an ACCEPTED before our last item went out is a stale ack of an earlier transfer
                if not self.items or self._last_sent == len(self.items) - 1:
                    self.finish(ACCEPTED)
                return True
            self.fail(MissionError(f"{self._what()} rejected: {result_name(msg.type)}{self.vehicle_said()}",
                                   int(msg.type)))
            return True
        seq = int(msg.seq)
        if not 0 <= seq < len(self.items):
            log.warning("%s: vehicle requested item %d", self._what(), seq)
            return True
        self._requested = True
        self._send_item(seq, t == "MISSION_REQUEST", now)
        return True

    def on_poll(self, now: float) -> None:
        if now - self._started > self.timeout:
            stage = "no MISSION_REQUEST" if not self._requested else "no MISSION_ACK"
            self.fail(MissionError(f"{self._what()}: timeout after {self.timeout:g} s ({stage})"
                                   f"{self.vehicle_said()}"))
            return
        if now - self._sent_at < self.retry_interval:
            return
        if not self._requested:
            if self._count_sends > self.retries:
                self.fail(MissionError(f"{self._what()}: no MISSION_REQUEST after {self._count_sends} "
                                       f"MISSION_COUNT{self.vehicle_said()}"))
            else:
                self._send_count(now)
        elif self._last_sent == len(self.items) - 1:
            self._send_item(self._last_sent, self._last_legacy, now)


class MissionDownload(Transaction):
    """Client download: MISSION_REQUEST_LIST, MISSION_REQUEST_INT per item, final MISSION_ACK."""

    def __init__(self, mission_type: int = MISSION, timeout: float = 10.0, retry_interval: float = 0.5,
                 retries: int = 5) -> None:
        super().__init__()
        self.mission_type = mission_type
        self.timeout = timeout
        self.retry_interval = retry_interval
        self.retries = retries
        self.max_duration = timeout
        self.count: Optional[int] = None
        self.items: list[MissionItem] = []
        self._started = self._sent_at = 0.0
        self._tries = 0

    def _what(self) -> str:
        return f"{type_name(self.mission_type)} download from system {self.conn.target_system}"

    def _send_next(self, now: float, retry: bool = False) -> None:
        c = self.conn
        if self.count is None:
            msg = mavlink.MAVLink_mission_request_list_message(c.target_system, c.target_component,
                                                               self.mission_type)
        else:
            msg = mavlink.MAVLink_mission_request_int_message(c.target_system, c.target_component,
                                                              len(self.items), self.mission_type)
        c.send(msg)
        self._tries = self._tries + 1 if retry else 1
        self._sent_at = now

    def _ack(self, result: int) -> None:
        c = self.conn
        c.send(mavlink.MAVLink_mission_ack_message(c.target_system, c.target_component, result,
                                                   self.mission_type))

    def begin(self, now: float) -> None:
        self._started = now
        self._send_next(now)

    def on_message(self, msg) -> bool:
        t = msg.get_type()
        if t not in ("MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_ITEM", "MISSION_ACK"):
            return False
        if not self.conn.addressed_to_me(msg) or _mt(msg) != self.mission_type:
            return False
        now = self.conn.now()
        if t == "MISSION_ACK":
            if msg.type != ACCEPTED:
                self.fail(MissionError(f"{self._what()} refused: {result_name(msg.type)}{self.vehicle_said()}",
                                       int(msg.type)))
            return True
        if t == "MISSION_COUNT":
            if self.count is None:
                self.count = int(msg.count)
                if self.count == 0:
                    self._ack(ACCEPTED)
                    self.finish([])
                else:
                    self._send_next(now)
            return True
        if self.count is None or int(msg.seq) != len(self.items):
            return True  # a duplicate
        self.items.append(MissionItem.from_msg(msg))
        if len(self.items) == self.count:
            self._ack(ACCEPTED)
            self.finish(self.items)
        else:
            self._send_next(now)
        return True

    def on_poll(self, now: float) -> None:
        if now - self._started > self.timeout:
            self.fail(MissionError(f"{self._what()}: timeout after {self.timeout:g} s "
                                   f"({len(self.items)}/{self.count} items)"))
            return
        if now - self._sent_at >= self.retry_interval:
            if self._tries > self.retries:
                what = "MISSION_COUNT" if self.count is None else f"item {len(self.items)}"
                self.fail(MissionError(f"{self._what()}: no {what} after {self._tries} requests"))
            else:
                self._send_next(now, retry=True)


class MissionClear(Transaction):
    """MISSION_CLEAR_ALL until MISSION_ACK."""

    def __init__(self, mission_type: int = MISSION, retry_interval: float = 0.5, retries: int = 5) -> None:
        super().__init__()
        self.mission_type = mission_type
        self.retry_interval = retry_interval
        self.retries = retries
        self.max_duration = retry_interval * (retries + 1) + 1.0
        self._sent_at = 0.0
        self._sends = 0

    def _send(self, now: float) -> None:
        c = self.conn
        c.send(mavlink.MAVLink_mission_clear_all_message(c.target_system, c.target_component, self.mission_type))
        self._sends += 1
        self._sent_at = now

    def begin(self, now: float) -> None:
        self._send(now)

    def on_message(self, msg) -> bool:
        if msg.get_type() != "MISSION_ACK" or not self.conn.addressed_to_me(msg) or _mt(msg) != self.mission_type:
            return False
        if msg.type == ACCEPTED:
            self.finish(ACCEPTED)
        else:
            self.fail(MissionError(f"{type_name(self.mission_type)} clear refused: {result_name(msg.type)}"
                                   f"{self.vehicle_said()}", int(msg.type)))
        return True

    def on_poll(self, now: float) -> None:
        if now - self._sent_at >= self.retry_interval:
            if self._sends > self.retries:
                self.fail(MissionError(f"{type_name(self.mission_type)} clear: no MISSION_ACK after "
                                       f"{self._sends} MISSION_CLEAR_ALL"))
            else:
                self._send(now)


def upload(conn: Connection, items: Sequence[MissionItem], mission_type: int = MISSION,
           timeout: float = 10.0) -> None:
    """Upload ``items`` (renumbered 0..n-1) as the vehicle's ``mission_type`` list.

    Raises MissionError (``.result``: the vehicle's MAV_MISSION_RESULT, None on timeout).
    """
    conn.run(MissionUpload(items, mission_type, timeout))


def download(conn: Connection, mission_type: int = MISSION, timeout: float = 10.0) -> list[MissionItem]:
    """Download the vehicle's ``mission_type`` list."""
    return conn.run(MissionDownload(mission_type, timeout))


def clear(conn: Connection, mission_type: int = MISSION) -> None:
    """Clear the vehicle's ``mission_type`` list (MAV_MISSION_TYPE_ALL: every list)."""
    conn.run(MissionClear(mission_type))

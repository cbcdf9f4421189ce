"""The zenoh swarm bus: the data plane where every vehicle publishes its state.

MAVLink stays the vehicle protocol (commands, missions, parameters, HIL). The bus
only fans vehicle state out to the ground station's formation supervisor and any
number of viewers, on one machine or, through zenoh routers, across several
(docs/zenoh.md has the topologies and a TLS router configuration).

Key space (every key starts with ``qball/<swarm>/v1/``)::

    qball/<swarm>/v1/vehicle/<sysid>/state     VehicleState, schema below
    qball/<swarm>/v1/formation/<name>/...      reserved for the formation supervisor

``<swarm>`` is a name of ``[A-Za-z0-9_-]`` (1-64 chars) so that two swarms (or a test
beside a live swarm) share routers without seeing each other; ``<sysid>`` is the
vehicle's MAVLink system id in decimal (1-255, no leading zeros). ``v1`` is the
generation of the key space *and* of the payload family: a breaking schema change
publishes under ``v2`` keys, so an old subscriber never even receives it. The payload
carries its exact layout version too, as a second line of defence against a
misconfigured publisher.

VehicleState payload, schema version 1: 98 bytes, little endian, no padding::

    off size field
      0   2  magic          b"QS"
      2   1  version        1
      3   1  flags          bit 0 = armed; the other bits must be 0
      4   1  sysid          1..255, equal to the <sysid> of the key
      5   1  role           0 none, 1 leader, 2 first, 3 second, 4 ordinary
      6   4  seq            u32, publisher's sample counter (wraps)
     10   8  time_usec      u64, sensor time of the state (the lockstep clock)
     18   4  mode           u32, PX4 custom mode (protocol/modes.py)
     22  72  p, v, euler    9 x f64: position ENU m, velocity ENU m/s,
                            Z-Y-X Euler (phi, theta, psi) rad in the thesis frame
                            (protocol/frames.py); all finite
     94   4  crc            u32, zlib.crc32 of bytes 0..93

``decode`` rejects anything else (length, magic, version, CRC, flags, role, sysid,
non-finite values) with a :class:`SchemaError` naming the problem; subscribers count
and drop such samples and keep running, whatever arrives.

Sessions: :class:`SwarmBus` opens a zenoh session in ``peer`` mode by default, on
explicit endpoints and with multicast scouting disabled (gossip over the links it
has still lets peers find each other). A peer that is not told where to listen
listens on ``tcp/127.0.0.1:0`` (loopback, a port the OS picks) so that peers which
only know a common rendezvous peer can still reach each other directly: in zenoh's
default ``peer_to_peer`` routing a peer never forwards data between two others.
``mode="client"`` connects to a router; ``mode="router"`` (and :class:`SwarmRouter`)
runs a zenoh router inside this process, a stand-in for ``zenohd``.

Threads: zenoh calls subscriber callbacks on its own threads. Everything here is
safe to use from any thread; :class:`StateCache` is the pull-style view for a
synchronous loop, and :meth:`StateCache.wait_for_time` is the lockstep barrier.
Do not close a bus from inside one of its own callbacks.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import numbers
import re
import struct
import sys
import threading
import time
import zlib
from collections import OrderedDict
import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Sequence

import zenoh

log = logging.getLogger(__name__)

__all__ = [
    "BusClosedError", "BusConfigError", "BusError", "BusTimeoutError", "CachedState",
    "MissedSampleError", "ROLES", "SCHEMA_VERSION", "STATE_SIZE", "SchemaError",
    "StateCache", "StatePublisher", "StateSubscription", "SubscriptionStats", "SwarmBus",
    "SwarmRouter", "VehicleState", "decode_state", "encode_state", "formation_key",
    "make_config", "parse_state_key", "state_key", "state_key_expr",
]

# --- errors --------------------------------------------------------------------


class BusError(RuntimeError):
    """Base class of every error raised by the swarm bus."""


class BusConfigError(BusError, ValueError):
    """A bad swarm name, sysid, endpoint, mode or configuration file, or a session
    that zenoh refused to open (port in use, router unreachable, bad certificate)."""


class BusClosedError(BusError):
    """The bus, publisher or cache was used after close()."""


class SchemaError(BusError, ValueError):
    """A payload (or key) that is not a valid VehicleState of this schema version."""


class BusTimeoutError(BusError, TimeoutError):
    """A wait on the bus ran out of time; the message names who was missing."""


class MissedSampleError(BusError, LookupError):
    """A vehicle has already published past the requested time without a sample at
    that time (or that sample fell out of the cache's history): waiting longer
    could never succeed."""


# --- key space -------------------------------------------------------------------

KEY_ROOT = "qball"
KEY_VERSION = "v1"
_SWARM_RE = re.compile(r"[A-Za-z0-9_-]{1,64}")
_SYSID_RE = re.compile(r"[1-9][0-9]{0,2}")
_CHUNK_RE = re.compile(r"[A-Za-z0-9_.-]{1,64}")


def _check_swarm(swarm: str) -> str:
    if not isinstance(swarm, str) or not _SWARM_RE.fullmatch(swarm):
        raise BusConfigError(
            f"invalid swarm name {swarm!r}: use 1-64 characters of [A-Za-z0-9_-]")
    return swarm


def _check_sysid(sysid: int) -> int:
    if isinstance(sysid, bool) or not isinstance(sysid, int) or not 1 <= sysid <= 255:
        raise BusConfigError(f"invalid sysid {sysid!r}: a MAVLink system id is an int in 1..255")
    return sysid


def swarm_prefix(swarm: str) -> str:
    return f"{KEY_ROOT}/{_check_swarm(swarm)}/{KEY_VERSION}"


def state_key(swarm: str, sysid: int) -> str:
    """``qball/<swarm>/v1/vehicle/<sysid>/state``."""
    return f"{swarm_prefix(swarm)}/vehicle/{_check_sysid(sysid)}/state"


def state_key_expr(swarm: str) -> str:
    """The key expression matching every vehicle state of a swarm."""
    return f"{swarm_prefix(swarm)}/vehicle/*/state"


def formation_key(swarm: str, name: str) -> str:
    """``qball/<swarm>/v1/formation/<name>``: reserved for the formation supervisor
    (no schema yet; sub-keys under it are free)."""
    if not isinstance(name, str) or not _CHUNK_RE.fullmatch(name):
        raise BusConfigError(f"invalid formation name {name!r}: use 1-64 of [A-Za-z0-9_.-]")
    return f"{swarm_prefix(swarm)}/formation/{name}"


def parse_state_key(key: str, swarm: str | None = None) -> int:
    """The sysid of a state key; SchemaError if ``key`` is not one (of ``swarm``)."""
    parts = str(key).split("/")
    if (len(parts) != 6 or parts[0] != KEY_ROOT or parts[2] != KEY_VERSION
            or parts[3] != "vehicle" or parts[5] != "state"
            or not _SWARM_RE.fullmatch(parts[1]) or not _SYSID_RE.fullmatch(parts[4])):
        raise SchemaError(f"not a v1 vehicle state key: {str(key)[:120]!r}")
    if swarm is not None and parts[1] != swarm:
        raise SchemaError(f"state key {key!r} belongs to swarm {parts[1]!r}, not {swarm!r}")
    sysid = int(parts[4])
    if sysid > 255:
        raise SchemaError(f"state key {key!r}: sysid {sysid} out of 1..255")
    return sysid


# --- payload schema ----------------------------------------------------------------

MAGIC = b"QS"
SCHEMA_VERSION = 1
ROLES = ("none", "leader", "first", "second", "ordinary")
_ROLE_CODE = {r: i for i, r in enumerate(ROLES)}
_FLAG_ARMED = 0x01
_BODY = struct.Struct("<2sBBBBIQI9d")
_CRC = struct.Struct("<I")
STATE_SIZE = _BODY.size + _CRC.size          # 98
ENCODING = zenoh.Encoding.APPLICATION_OCTET_STREAM.with_schema(
    f"qball.VehicleState.v{SCHEMA_VERSION}")
_U32 = 0xFFFFFFFF
_U64 = 0xFFFFFFFFFFFFFFFF
_isfinite = math.isfinite


def _vec3(name: str, value) -> tuple[float, float, float]:
    try:
        if len(value) != 3:
            raise ValueError(f"VehicleState.{name} must have 3 components, got {len(value)}")
        x = (float(value[0]), float(value[1]), float(value[2]))
    except (TypeError, ValueError, IndexError, KeyError) as e:
        if isinstance(e, ValueError) and "3 components" in str(e):
            raise
        raise ValueError(f"VehicleState.{name} must be 3 numbers, got {value!r}") from None
    if not (_isfinite(x[0]) and _isfinite(x[1]) and _isfinite(x[2])):
        raise ValueError(f"VehicleState.{name} has a non-finite component: {x}")
    return x


def _uint(name: str, value, top: int, low: int = 0) -> int:
    """An int field (numpy integers accepted, bools not) in low..top."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise ValueError(f"VehicleState.{name} must be an int, got {value!r}")
    value = int(value)
    if not low <= value <= top:
        raise ValueError(f"VehicleState.{name}={value} out of range {low}..{top}")
    return value


@dataclass(frozen=True, slots=True)
class VehicleState:
    """One vehicle's state on the bus (schema version 1, see the module docstring).

    ``p``/``v`` are ENU (x East, y North, z Up) in m and m/s, ``euler`` is the thesis
    frame's Z-Y-X (phi, theta, psi) in rad, ``mode`` the PX4 custom mode
    (``FlightMode.custom_mode``), ``role`` one of :data:`ROLES`. The constructor
    validates and normalises (vectors become tuples of float) and raises ValueError.
    """

    sysid: int
    time_usec: int
    p: tuple[float, float, float]
    v: tuple[float, float, float] = (0.0, 0.0, 0.0)
    euler: tuple[float, float, float] = (0.0, 0.0, 0.0)
    mode: int = 0
    armed: bool = False
    role: str = "none"
    seq: int = 0

    def __post_init__(self) -> None:
        s = object.__setattr__
        s(self, "sysid", _uint("sysid", self.sysid, 255, 1))
        s(self, "time_usec", _uint("time_usec", self.time_usec, _U64))
        s(self, "mode", _uint("mode", self.mode, _U32))
        s(self, "seq", _uint("seq", self.seq, _U32))
        s(self, "p", _vec3("p", self.p))
        s(self, "v", _vec3("v", self.v))
        s(self, "euler", _vec3("euler", self.euler))
        if not isinstance(self.role, str) or self.role not in _ROLE_CODE:
            raise ValueError(f"VehicleState.role must be one of {ROLES}, got {self.role!r}")
        s(self, "armed", bool(self.armed))

    def encode(self) -> bytes:
        return encode_state(self)

    @classmethod
    def decode(cls, buf: bytes | bytearray | memoryview) -> "VehicleState":
        return decode_state(buf)

    def replace(self, **changes) -> "VehicleState":
        """A copy with ``changes`` (validated like the constructor)."""
        return dataclasses.replace(self, **changes)


def encode_state(st: VehicleState) -> bytes:
    """The 98-byte schema-1 encoding of ``st``."""
    body = _BODY.pack(MAGIC, SCHEMA_VERSION, _FLAG_ARMED if st.armed else 0, st.sysid,
                      _ROLE_CODE[st.role], st.seq, st.time_usec, st.mode,
                      *st.p, *st.v, *st.euler)
    return body + _CRC.pack(zlib.crc32(body))


_new = object.__new__
_set = object.__setattr__
# the slots' own setters: how decode builds an already-validated (frozen) state fast
(_s_sysid, _s_time, _s_p, _s_v, _s_euler, _s_mode, _s_armed, _s_role,
 _s_seq) = (VehicleState.__dict__[f].__set__ for f in VehicleState.__slots__)
assert VehicleState.__slots__ == ("sysid", "time_usec", "p", "v", "euler", "mode", "armed",
                                  "role", "seq")


def decode_state(buf: bytes | bytearray | memoryview) -> VehicleState:
    """Parse a schema-1 VehicleState; SchemaError names what is wrong otherwise."""
    try:
        n = len(buf)
    except TypeError:
        raise SchemaError(f"payload must be bytes, got {type(buf).__name__}") from None
    if n != STATE_SIZE:
        if n >= 3 and bytes(buf[:2]) == MAGIC and buf[2] != SCHEMA_VERSION:
            raise SchemaError(f"unsupported VehicleState schema version {buf[2]} "
                              f"(this build reads version {SCHEMA_VERSION})")
        raise SchemaError(f"VehicleState payload is {n} bytes, expected {STATE_SIZE}")
    buf = bytes(buf)
    magic, version, flags, sysid, role, seq, t, mode, *x = _BODY.unpack_from(buf)
    if magic != MAGIC:
        raise SchemaError(f"bad magic {magic!r} (expected {MAGIC!r}): not a VehicleState")
    if version != SCHEMA_VERSION:
        raise SchemaError(f"unsupported VehicleState schema version {version} "
                          f"(this build reads version {SCHEMA_VERSION})")
    crc = _CRC.unpack_from(buf, _BODY.size)[0]
    if zlib.crc32(buf[:_BODY.size]) != crc:
        raise SchemaError("VehicleState CRC mismatch: corrupt payload")
    if flags & ~_FLAG_ARMED:
        raise SchemaError(f"VehicleState has unknown flag bits 0x{flags & ~_FLAG_ARMED:02x}")
    if not 1 <= sysid <= 255:
        raise SchemaError(f"VehicleState sysid {sysid} out of 1..255")
    if role >= len(ROLES):
        raise SchemaError(f"VehicleState has unknown role code {role}")
    if not _isfinite(sum(x)) and not all(_isfinite(c) for c in x):
        # (the sum of finite values can overflow: only then is the loop needed)
        raise SchemaError(f"VehicleState of sysid {sysid} has a non-finite value "
                          f"(p, v, euler = {tuple(x)})")
    # fields already validated: build without re-running __post_init__
    st = _new(VehicleState)
    _s_sysid(st, sysid)
    _s_time(st, t)
    _s_p(st, (x[0], x[1], x[2]))
    _s_v(st, (x[3], x[4], x[5]))
    _s_euler(st, (x[6], x[7], x[8]))
    _s_mode(st, mode)
    _s_armed(st, bool(flags & _FLAG_ARMED))
    _s_role(st, ROLES[role])
    _s_seq(st, seq)
    return st


# --- session configuration -----------------------------------------------------------

MODES = ("peer", "client", "router")
_ENDPOINT_RE = re.compile(r"(tcp|udp|tls|quic|ws|unixsock-stream|unixpipe)/\S+")
DEFAULT_PEER_LISTEN = ("tcp/127.0.0.1:0",)


def _endpoints(kind: str, eps) -> list[str]:
    if eps is None:
        return []
    if isinstance(eps, str):
        eps = [eps]
    out = []
    for e in eps:
        if not isinstance(e, str) or not _ENDPOINT_RE.fullmatch(e):
            raise BusConfigError(
                f"invalid {kind} endpoint {e!r}: expected '<proto>/<address>', "
                f"e.g. 'tcp/127.0.0.1:7447' or 'tls/host.example:7448'")
        out.append(e)
    return out


def make_config(mode: str | None = None, listen: Iterable[str] | str | None = None,
                connect: Iterable[str] | str | None = (), *,
                config: "zenoh.Config | str | Path | None" = None) -> zenoh.Config:
    """The zenoh.Config the bus opens: ``config`` (a zenoh.Config, copied, or a
    JSON5/JSON/YAML file) as the base, then ``mode``, ``listen`` and ``connect`` on
    top. ``mode=None`` takes the base's mode, else ``"peer"``.

    Multicast scouting is disabled unless the base file enables it explicitly. In
    peer mode ``listen=None`` means :data:`DEFAULT_PEER_LISTEN` (loopback, OS-chosen
    port) when no base file sets listen endpoints; pass ``listen=[]`` for a peer that
    only connects out. A client never listens and needs at least one connect endpoint.
    """
    if mode is not None and mode not in MODES:
        raise BusConfigError(f"invalid zenoh mode {mode!r}: one of {MODES}")
    if config is None:
        cfg = zenoh.Config()
        base_listen = base_connect = False
        base_multicast = None
    else:
        if isinstance(config, zenoh.Config):
            cfg = zenoh.Config.from_json5(str(config))
        else:
            path = Path(config)
            if not path.is_file():
                raise BusConfigError(f"zenoh configuration file not found: {path}")
            try:
                cfg = zenoh.Config.from_file(str(path))
            except Exception as e:
                raise BusConfigError(f"cannot load zenoh configuration {path}: {e}") from e
        base_listen = isinstance(_get(cfg, "listen/endpoints"), list)
        base_connect = bool(_get(cfg, "connect/endpoints"))
        base_multicast = _get(cfg, "scouting/multicast/enabled")
        if mode is None:
            mode = _get(cfg, "mode")
            if mode is not None and mode not in MODES:
                raise BusConfigError(f"configuration {config}: invalid mode {mode!r}")
    mode = mode or "peer"
    connect_l = _endpoints("connect", connect)
    listen_l = None if listen is None else _endpoints("listen", listen)
    if mode == "client":
        if listen_l:
            raise BusConfigError(f"a zenoh client does not listen; got listen={listen_l}")
        if not connect_l and not base_connect:
            raise BusConfigError("client mode needs at least one connect endpoint "
                                 "(a router, e.g. 'tcp/127.0.0.1:7447'): multicast "
                                 "scouting is disabled")
        listen_l = []
    elif mode == "router":
        if not listen_l and not base_listen:
            raise BusConfigError("router mode needs at least one listen endpoint, "
                                 "e.g. 'tcp/127.0.0.1:7447'")
    elif listen_l is None and not base_listen:
        listen_l = list(DEFAULT_PEER_LISTEN)
    try:
        cfg.insert_json5("mode", json.dumps(mode))
        if listen_l is not None:
            cfg.insert_json5("listen/endpoints", json.dumps(listen_l))
        if connect_l or not base_connect:
            cfg.insert_json5("connect/endpoints", json.dumps(connect_l))
        if base_multicast is None:
            cfg.insert_json5("scouting/multicast/enabled", "false")
    except zenoh.ZError as e:
        raise BusConfigError(f"invalid zenoh configuration: {e}") from e
    return cfg


def _get(cfg: zenoh.Config, key: str):
    """A configuration value as a Python object (Config.get_json returns JSON text)."""
    try:
        return json.loads(cfg.get_json(key))
    except (zenoh.ZError, ValueError, TypeError):
        return None


def _open_session(cfg: zenoh.Config, what: str) -> zenoh.Session:
    try:
        return zenoh.open(cfg)
    except zenoh.ZError as e:
        mode = _get(cfg, "mode")
        listen = _get(cfg, "listen/endpoints")
        connect = _get(cfg, "connect/endpoints")
        msg = str(e).split(" at /")[0]      # drop the Rust source location
        if "Unable to connect" in msg and any(str(c).startswith(("tls/", "quic/"))
                                              for c in connect or ()):
            msg += (" (over TLS this is also how a refused or unverifiable certificate "
                    "shows: check root_ca_certificate, connect_certificate/_private_key, "
                    "and that the endpoint's host name is in the server certificate; "
                    "RUST_LOG=debug with zenoh.try_init_log_from_env() shows the cause)")
        raise BusConfigError(f"cannot open the zenoh {what} (mode={mode}, listen={listen}, "
                             f"connect={connect}): {msg}") from e


def _wait_connected(session: zenoh.Session, peers: int, routers: int, timeout: float,
                    what: str) -> None:
    deadline = time.monotonic() + timeout
    while True:
        np, nr = len(session.info.peers_zid()), len(session.info.routers_zid())
        if np >= peers and nr >= routers:
            return
        if time.monotonic() >= deadline:
            raise BusTimeoutError(f"{what}: connected to {np} peer(s) and {nr} router(s) "
                                  f"after {timeout:g} s, wanted {peers} and {routers}")
        time.sleep(0.005)


class _Closes:
    """``with`` closes it (every bus object has an idempotent ``close``)."""

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# --- publishing --------------------------------------------------------------------

_CONGESTION = {"block": zenoh.CongestionControl.BLOCK, "drop": zenoh.CongestionControl.DROP}


class StatePublisher(_Closes):
    """Publishes one vehicle's states on ``qball/<swarm>/v1/vehicle/<sysid>/state``.

    Obtained from :meth:`SwarmBus.publisher`. ``put`` is thread-safe.
    """

    def __init__(self, bus: "SwarmBus", sysid: int, auto_seq: bool) -> None:
        self.sysid = _check_sysid(sysid)
        self.key = state_key(bus.swarm, sysid)
        self._bus = bus
        self._auto_seq = auto_seq
        self._seq = 0
        self._lock = threading.Lock()
        self._closed = False
        self.count = 0
        self._pub = bus._session.declare_publisher(
            self.key, encoding=ENCODING, congestion_control=_CONGESTION[bus.congestion],
            priority=zenoh.Priority.DATA_HIGH, express=bus.express,
            reliability=zenoh.Reliability.RELIABLE)

    def put(self, state: VehicleState) -> VehicleState:
        """Publish ``state`` (its sysid must be this publisher's). With ``auto_seq``
        the publisher numbers the samples itself. Returns the state as sent."""
        if not isinstance(state, VehicleState):
            raise TypeError(f"put() takes a VehicleState, got {type(state).__name__}")
        if state.sysid != self.sysid:
            raise ValueError(f"state of sysid {state.sysid} put on the publisher of "
                             f"sysid {self.sysid} ({self.key})")
        with self._lock:
            if self._closed:
                raise BusClosedError(f"publisher {self.key} is closed")
            if self._auto_seq:
                state = _with_seq(state, self._seq)
                self._seq = (self._seq + 1) & _U32
            payload = encode_state(state)
            try:
                self._pub.put(payload)
            except zenoh.ZError as e:
                raise BusClosedError(f"publisher {self.key}: {e}") from e
            self.count += 1
        return state

    @property
    def has_subscribers(self) -> bool:
        """Whether zenoh knows a subscriber matching this key (local or remote)."""
        return not self._closed and self._pub.matching_status.matching

    def wait_for_subscribers(self, timeout: float = 5.0) -> None:
        """Block until some subscriber matches (a sample put before that is lost:
        the bus keeps no history); BusTimeoutError after ``timeout`` s."""
        deadline = time.monotonic() + timeout
        while not self.has_subscribers:
            if self._closed:
                raise BusClosedError(f"publisher {self.key} is closed")
            if time.monotonic() >= deadline:
                raise BusTimeoutError(f"no subscriber for {self.key} after {timeout:g} s")
            time.sleep(0.002)

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
        try:
            self._pub.undeclare()
        except zenoh.ZError:
            pass



def _with_seq(st: VehicleState, seq: int) -> VehicleState:
    c = _new(VehicleState)
    for f in VehicleState.__slots__:
        _set(c, f, getattr(st, f))
    _s_seq(c, seq)
    return c


# --- subscribing ----------------------------------------------------------------------

MAX_PAYLOAD = 4096          # anything bigger is dropped before being copied


@dataclass
class SubscriptionStats:
    """Counters of one subscription; ``dropped`` by reason:

    * ``bad_key``: the key is not a v1 state key of this swarm;
    * ``malformed``: the payload failed :func:`decode_state` (see ``last_error``);
    * ``sysid_mismatch``: the payload's sysid differs from the key's;
    * ``not_put``: a DELETE sample (the bus has no deletes);
    * ``callback_error``: the user callback raised (the state was decoded).
    """

    received: int = 0
    accepted: int = 0
    dropped: dict[str, int] = field(default_factory=dict)
    dropped_by_sysid: dict[int, int] = field(default_factory=dict)
    last_error: str | None = None

    @property
    def total_dropped(self) -> int:
        return sum(self.dropped.values())


class StateSubscription(_Closes):
    """A live subscription to every vehicle state of a swarm (see
    :meth:`SwarmBus.subscribe_states`). ``stats`` is a snapshot of its counters."""

    def __init__(self, bus: "SwarmBus", callback: Callable[[VehicleState], object],
                 sysids: Iterable[int] | None = None) -> None:
        self._bus = bus
        self._swarm = bus.swarm
        self._callback = callback
        self._only = None if sysids is None else frozenset(_check_sysid(s) for s in sysids)
        self._lock = threading.Lock()
        self._stats = SubscriptionStats()
        self._closed = False
        self.key_expr = state_key_expr(bus.swarm)
        self._sub = bus._session.declare_subscriber(self.key_expr, self._on_sample)

    def _drop(self, reason: str, sysid: int | None, err: str | None = None) -> None:
        with self._lock:
            d = self._stats.dropped
            d[reason] = d.get(reason, 0) + 1
            if sysid is not None:
                b = self._stats.dropped_by_sysid
                b[sysid] = b.get(sysid, 0) + 1
            if err is not None:
                self._stats.last_error = err

    def _on_sample(self, sample: zenoh.Sample) -> None:
        # Runs on a zenoh thread. Nothing may escape from here, whatever arrived.
        try:
            with self._lock:
                self._stats.received += 1
            try:
                key_sysid = parse_state_key(str(sample.key_expr), self._swarm)
            except SchemaError as e:
                self._drop("bad_key", None, str(e))
                return
            if self._only is not None and key_sysid not in self._only:
                return
            if sample.kind != zenoh.SampleKind.PUT:
                self._drop("not_put", key_sysid, f"{sample.kind} sample on {sample.key_expr}")
                return
            payload = sample.payload
            if len(payload) > MAX_PAYLOAD:
                self._drop("malformed", key_sysid, f"{len(payload)}-byte payload on "
                           f"{sample.key_expr}, expected {STATE_SIZE}")
                return
            try:
                state = decode_state(payload.to_bytes())
            except SchemaError as e:
                self._drop("malformed", key_sysid, f"{sample.key_expr}: {e}")
                return
            if state.sysid != key_sysid:
                self._drop("sysid_mismatch", key_sysid, f"state of sysid {state.sysid} "
                           f"published on {sample.key_expr}")
                return
            try:
                self._callback(state)
            except Exception as e:  # a viewer bug must not kill the subscription
                self._drop("callback_error", key_sysid, f"callback raised {e!r}")
                log.exception("swarm bus callback failed on %s", sample.key_expr)
                return
            with self._lock:
                self._stats.accepted += 1
        except Exception as e:  # pragma: no cover - belt and braces
            try:
                self._drop("internal", None, repr(e))
            except Exception:
                pass

    @property
    def stats(self) -> SubscriptionStats:
        with self._lock:
            s = self._stats
            return SubscriptionStats(s.received, s.accepted, dict(s.dropped),
                                     dict(s.dropped_by_sysid), s.last_error)

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
        try:
            self._sub.undeclare()      # may wait for a running callback: no lock held
        except zenoh.ZError:
            pass



@dataclass(frozen=True, slots=True)
class CachedState:
    """A state as the cache received it: ``recv_time`` is ``time.monotonic()`` on
    arrival, ``count`` how many states of that sysid had arrived by then."""

    state: VehicleState
    recv_time: float
    count: int


class StateCache(_Closes):
    """Latest state per sysid, for a synchronous loop (see :meth:`SwarmBus.state_cache`).

    Keeps, per sysid, the last ``history`` states by ``time_usec`` so that
    :meth:`wait_for_time` can still hand out time T after a vehicle has moved on.
    "Latest" is the last to arrive: zenoh delivers one publisher's samples in order.

    ``StateCache(None)`` is a detached cache, fed by hand with :meth:`feed` (a
    supervisor in the same process as the plant, a replay, a test).
    """

    def __init__(self, bus: "SwarmBus | None", sysids: Iterable[int] | None = None,
                 history: int = 256) -> None:
        if history < 1:
            raise ValueError("StateCache history must be >= 1")
        self._history = history
        self._cond = threading.Condition()
        self._latest: dict[int, CachedState] = {}
        self._hist: dict[int, OrderedDict[int, CachedState]] = {}
        self._counts: dict[int, int] = {}
        self._seq_gaps: dict[int, int] = {}
        self._closed = False
        self._only = None if sysids is None else frozenset(_check_sysid(s) for s in sysids)
        self._sub = None if bus is None else StateSubscription(bus, self.feed, sysids)

    def feed(self, st: VehicleState) -> None:
        """Record a state as if it had arrived now (what the subscription calls)."""
        if self._only is not None and st.sysid not in self._only:
            return
        now = time.monotonic()
        with self._cond:
            n = self._counts.get(st.sysid, 0) + 1
            self._counts[st.sysid] = n
            prev = self._latest.get(st.sysid)
            if prev is not None and st.seq != (prev.state.seq + 1) & _U32:
                self._seq_gaps[st.sysid] = self._seq_gaps.get(st.sysid, 0) + 1
            c = CachedState(st, now, n)
            self._latest[st.sysid] = c
            h = self._hist.get(st.sysid)
            if h is None:
                h = self._hist[st.sysid] = OrderedDict()
            h[st.time_usec] = c
            h.move_to_end(st.time_usec)
            while len(h) > self._history:
                h.popitem(last=False)
            self._cond.notify_all()

    # --- pull API ---
    def latest(self, sysid: int) -> CachedState | None:
        with self._cond:
            return self._latest.get(sysid)

    def get(self, sysid: int) -> VehicleState | None:
        c = self.latest(sysid)
        return None if c is None else c.state

    def at(self, sysid: int, time_usec: int) -> VehicleState | None:
        """The state of ``sysid`` at exactly ``time_usec``, if still in the history."""
        with self._cond:
            c = self._hist.get(sysid, {}).get(time_usec)
            return None if c is None else c.state

    def snapshot(self) -> dict[int, CachedState]:
        with self._cond:
            return dict(sorted(self._latest.items()))

    def sysids(self) -> list[int]:
        with self._cond:
            return sorted(self._latest)

    def counts(self) -> dict[int, int]:
        """States received per sysid."""
        with self._cond:
            return dict(sorted(self._counts.items()))

    def seq_gaps(self) -> dict[int, int]:
        """Per sysid, how many times ``seq`` did not follow the previous one (lost
        samples, or a publisher restart)."""
        with self._cond:
            return dict(self._seq_gaps)

    @property
    def stats(self) -> SubscriptionStats:
        """The subscription's counters (all zero for a detached cache)."""
        return SubscriptionStats() if self._sub is None else self._sub.stats

    @property
    def drops(self) -> dict[str, int]:
        """Dropped samples by reason (see :class:`SubscriptionStats`)."""
        return self.stats.dropped

    @property
    def drops_by_sysid(self) -> dict[int, int]:
        return self.stats.dropped_by_sysid

    # --- barriers ---
    def _wait(self, pred, timeout: float, on_timeout: Callable[[], str]):
        if timeout is None or not timeout > 0 or not math.isfinite(timeout):
            raise ValueError(f"a bus wait needs a finite timeout > 0 s, got {timeout!r}")
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                if self._closed:
                    raise BusClosedError("state cache closed while waiting")
                r = pred()
                if r is not None:
                    return r
                left = deadline - time.monotonic()
                if left <= 0:
                    raise BusTimeoutError(on_timeout())
                self._cond.wait(left)

    def _describe(self, sysids: Sequence[int]) -> str:
        parts = []
        for s in sysids:
            c = self._latest.get(s)
            parts.append(f"{s}: never heard" if c is None else
                         f"{s}: latest time_usec={c.state.time_usec} "
                         f"{time.monotonic() - c.recv_time:.3f} s ago")
        return "; ".join(parts)

    def wait_for_vehicles(self, sysids: Iterable[int], timeout: float) -> dict[int, VehicleState]:
        """Block until every sysid has published something; their latest states."""
        want = sorted({_check_sysid(s) for s in sysids})

        def pred():
            if all(s in self._latest for s in want):
                return {s: self._latest[s].state for s in want}
            return None

        def msg():
            missing = [s for s in want if s not in self._latest]
            return f"no state from sysid(s) {missing} within {timeout:g} s"
        return self._wait(pred, timeout, msg)

    def wait_for_time(self, sysids: Iterable[int], time_usec: int,
                      timeout: float) -> dict[int, VehicleState]:
        """The lockstep barrier: block until every sysid's state with exactly
        ``time_usec`` has arrived and return them, ordered by sysid.

        Raises BusTimeoutError after ``timeout`` s (naming the missing vehicles and
        their latest time), and MissedSampleError at once if a vehicle's latest state
        is already past ``time_usec`` and its state at ``time_usec`` is not in the
        history (it skipped that time or was evicted): no wait could succeed then.
        """
        want = sorted({_check_sysid(s) for s in sysids})
        if not want:
            raise ValueError("wait_for_time needs at least one sysid")
        t = _uint("time_usec", time_usec, _U64)

        def pred():
            out = {}
            for s in want:
                c = self._hist.get(s, {}).get(t)
                if c is None:
                    last = self._latest.get(s)
                    if last is not None and last.state.time_usec > t:
                        raise MissedSampleError(
                            f"sysid {s} has no state at time_usec={t}: its latest is "
                            f"time_usec={last.state.time_usec} and time {t} is not in "
                            f"the last {self._history} states")
                    return None
                out[s] = c.state
            return out

        def msg():
            missing = [s for s in want if t not in self._hist.get(s, {})]
            return (f"no state with time_usec={t} from sysid(s) {missing} within "
                    f"{timeout:g} s ({self._describe(missing)})")
        return self._wait(pred, timeout, msg)

    def close(self) -> None:
        """Stop receiving; a thread blocked in a wait gets BusClosedError."""
        if self._sub is not None:
            self._sub.close()
        with self._cond:
            self._closed = True
            self._cond.notify_all()



# --- the bus -----------------------------------------------------------------------------


class SwarmBus(_Closes):
    """One process's zenoh session on the swarm bus.

    ``SwarmBus("alpha", listen=["tcp/127.0.0.1:7460"])`` is a peer others connect to;
    ``SwarmBus("alpha", connect=["tcp/127.0.0.1:7460"])`` a peer that connects to it
    (and listens on loopback for the rest of the mesh); ``SwarmBus("alpha",
    mode="client", connect=["tcp/127.0.0.1:7447"])`` a client of a router. ``config``
    (file or zenoh.Config) is a base for TLS and other settings (docs/zenoh.md).

    ``congestion="block"`` (default) makes a publisher wait rather than drop when a
    link's queue is full: what a lockstep run needs; real-time runs that would
    rather lose a sample than stall may pass ``"drop"``. ``express=True`` sends each
    sample at once instead of batching (lower latency).
    """

    def __init__(self, swarm: str = "default", *, mode: str | None = None,
                 listen: Iterable[str] | str | None = None,
                 connect: Iterable[str] | str | None = (),
                 config: "zenoh.Config | str | Path | None" = None,
                 congestion: str = "block", express: bool = True) -> None:
        self.swarm = _check_swarm(swarm)
        if congestion not in _CONGESTION:
            raise BusConfigError(f"invalid congestion {congestion!r}: 'block' or 'drop'")
        self.congestion = congestion
        self.express = bool(express)
        cfg = make_config(mode, listen, connect, config=config)
        self.mode: str = _get(cfg, "mode")
        self._lock = threading.Lock()
        self._owned: list = []
        self._closed = False
        self._session = _open_session(cfg, f"swarm bus session of swarm {swarm!r}")

    # --- factories ---
    def _own(self, obj):
        with self._lock:
            if self._closed:
                obj.close()
                raise BusClosedError("swarm bus is closed")
            self._owned = [o for o in self._owned if not o._closed]
            self._owned.append(obj)
        return obj

    def _check_open(self) -> None:
        if self._closed:
            raise BusClosedError("swarm bus is closed")

    def publisher(self, sysid: int, *, auto_seq: bool = False) -> StatePublisher:
        """A publisher for vehicle ``sysid``'s states."""
        self._check_open()
        return self._own(StatePublisher(self, sysid, auto_seq))

    def subscribe_states(self, callback: Callable[[VehicleState], object], *,
                         sysids: Iterable[int] | None = None) -> StateSubscription:
        """Call ``callback(state)`` (on a zenoh thread) for every valid state of the
        swarm (or of ``sysids``); bad samples are counted in ``.stats`` and dropped."""
        self._check_open()
        if not callable(callback):
            raise TypeError("subscribe_states needs a callable")
        return self._own(StateSubscription(self, callback, sysids))

    def state_cache(self, *, sysids: Iterable[int] | None = None,
                    history: int = 256) -> StateCache:
        """A :class:`StateCache` fed by this bus."""
        self._check_open()
        return self._own(StateCache(self, sysids, history))

    # --- connectivity ---
    @property
    def zid(self) -> str:
        return str(self._session.zid())

    def peers(self) -> list[str]:
        self._check_open()
        return sorted(str(z) for z in self._session.info.peers_zid())

    def routers(self) -> list[str]:
        self._check_open()
        return sorted(str(z) for z in self._session.info.routers_zid())

    def wait_connected(self, *, peers: int = 0, routers: int = 0, timeout: float = 5.0) -> None:
        """Block until this session has at least ``peers`` peers and ``routers`` routers."""
        self._check_open()
        _wait_connected(self._session, peers, routers, timeout, f"swarm bus {self.swarm!r}")

    # --- teardown ---
    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        """Undeclare everything and close the session (idempotent)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            owned, self._owned = self._owned, []
        for obj in reversed(owned):
            try:
                obj.close()
            except Exception:  # pragma: no cover
                log.exception("closing %r", obj)
        try:
            self._session.close()
        except zenoh.ZError:  # pragma: no cover
            pass


    def __repr__(self) -> str:
        return f"SwarmBus(swarm={self.swarm!r}, mode={self.mode!r}, closed={self._closed})"


class SwarmRouter(_Closes):
    """A zenoh router in this process (``mode: "router"``), a stand-in for ``zenohd``
    where it is not installed. It carries any key, not only one swarm's."""

    def __init__(self, listen: Iterable[str] | str | None = None,
                 connect: Iterable[str] | str | None = (), *,
                 config: "zenoh.Config | str | Path | None" = None) -> None:
        cfg = make_config("router", listen, connect, config=config)
        self._session = _open_session(cfg, "router")
        self._closed = False

    @property
    def zid(self) -> str:
        return str(self._session.zid())

    def peers(self) -> list[str]:
        return sorted(str(z) for z in self._session.info.peers_zid())

    def routers(self) -> list[str]:
        return sorted(str(z) for z in self._session.info.routers_zid())

    def sessions(self) -> int:
        """Sessions (clients, peers, routers) currently attached."""
        return len(self._session.info.transports())

    def wait_connected(self, *, peers: int = 0, routers: int = 0, timeout: float = 5.0) -> None:
        _wait_connected(self._session, peers, routers, timeout, "router")

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._session.close()



# --- command line: a router and a viewer ---------------------------------------------------


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m protocol.bus",
                                 description="zenoh swarm bus tools (docs/zenoh.md)")
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("router", help="run a zenoh router in this process (zenohd stand-in)")
    r.add_argument("--listen", action="append", default=None)
    r.add_argument("--connect", action="append", default=[])
    r.add_argument("--config", help="JSON5 base configuration, e.g. docs/zenoh-router.json5")
    w = sub.add_parser("watch", help="print the states of a swarm")
    w.add_argument("--swarm", default="default")
    w.add_argument("--mode", choices=MODES, default=None)
    w.add_argument("--listen", action="append", default=None)
    w.add_argument("--connect", action="append", default=[])
    w.add_argument("--config")
    w.add_argument("--period", type=float, default=1.0)
    a = ap.parse_args(argv)
    try:
        if a.cmd == "router":
            with SwarmRouter(a.listen, a.connect, config=a.config) as router:
                print(f"router {router.zid} up; Ctrl-C to stop", flush=True)
                while True:
                    time.sleep(1.0)
        with SwarmBus(a.swarm, mode=a.mode, listen=a.listen, connect=a.connect,
                      config=a.config) as bus, bus.state_cache() as cache:
            while True:
                time.sleep(a.period)
                for sysid, c in cache.snapshot().items():
                    s = c.state
                    print(f"{sysid:3d} t={s.time_usec / 1e6:10.3f}s p=({s.p[0]:7.2f},"
                          f"{s.p[1]:7.2f},{s.p[2]:7.2f}) {s.role:8s} "
                          f"{'armed' if s.armed else 'disarmed'} seq={s.seq}")
                if cache.drops:
                    print(f"dropped: {cache.drops}", flush=True)
    except BusError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 0


if __name__ == "__main__":
    sys.exit(main())

"""MAVLink parameter protocol: a typed store, the vehicle-side server and client calls.

Implements https://mavlink.io/en/services/parameter.html with PX4's *byte-wise*
encoding: an integer parameter travels in PARAM_VALUE.param_value / PARAM_SET.param_value
as its little-endian bytes reinterpreted as a float32 (MAVSDK and QGroundControl decode
it that way from a PX4-type autopilot; advertise MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE,
``CAPABILITIES``). REAL32 parameters travel as themselves.

Why this module touches raw bytes: a float32 whose bits are a *signalling* NaN does not
survive a round trip through a Python float (the conversion to double quiets it), and
some integers are exactly such bit patterns (e.g. INT32 -5000000, or anything in
[-8388607, -4194305]). So outgoing PARAM_VALUE / PARAM_SET are packed from the exact
4 bytes (``_RawParamValue`` / ``_RawParamSet``) and incoming ones are decoded from the
received frame's bytes (``raw_value``), not from pymavlink's float.

Server behaviour (PX4-compatible, plus PARAM_ERROR from the current MAVLink spec):

* PARAM_REQUEST_LIST: every parameter as PARAM_VALUE with param_index/param_count,
  streamed ``burst`` per ``poll()``;
* PARAM_REQUEST_READ: by index when param_index >= 0, else by name;
* PARAM_SET accepted -> value set, ``on_change`` called, PARAM_VALUE with the new
  value; refused (unknown id, type mismatch, NaN/inf, outside [min, max], read-only, or
  the callback raised ValueError) -> value unchanged, PARAM_ERROR then PARAM_VALUE with
  the current value (how a refused set is signalled), and a log line.
"""

from __future__ import annotations

import logging
import math
import struct
import weakref
from dataclasses import dataclass, field
from typing import Callable, Iterator, Optional, Union

from pymavlink.dialects.v20 import common as mavlink

from protocol.client import Connection, Transaction

log = logging.getLogger(__name__)

Number = Union[int, float]

UINT8 = mavlink.MAV_PARAM_TYPE_UINT8
INT8 = mavlink.MAV_PARAM_TYPE_INT8
UINT16 = mavlink.MAV_PARAM_TYPE_UINT16
INT16 = mavlink.MAV_PARAM_TYPE_INT16
UINT32 = mavlink.MAV_PARAM_TYPE_UINT32
INT32 = mavlink.MAV_PARAM_TYPE_INT32
REAL32 = mavlink.MAV_PARAM_TYPE_REAL32

#: struct format, min, max of each integer type
INT_TYPES: dict[int, tuple[str, int, int]] = {
    UINT8: ("<B", 0, 2**8 - 1), INT8: ("<b", -(2**7), 2**7 - 1),
    UINT16: ("<H", 0, 2**16 - 1), INT16: ("<h", -(2**15), 2**15 - 1),
    UINT32: ("<I", 0, 2**32 - 1), INT32: ("<i", -(2**31), 2**31 - 1),
}
SUPPORTED_TYPES = tuple(INT_TYPES) + (REAL32,)

#: AUTOPILOT_VERSION capability bit for this encoding
CAPABILITIES = mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE

ERR_DOES_NOT_EXIST = mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST
ERR_VALUE_OUT_OF_RANGE = mavlink.MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE
ERR_PERMISSION_DENIED = mavlink.MAV_PARAM_ERROR_PERMISSION_DENIED
ERR_READ_ONLY = mavlink.MAV_PARAM_ERROR_READ_ONLY

MAX_NAME = 16


def type_name(ptype: int) -> str:
    entry = mavlink.enums["MAV_PARAM_TYPE"].get(ptype)
    return entry.name if entry is not None else f"MAV_PARAM_TYPE {ptype}"


def error_name(code: int) -> str:
    entry = mavlink.enums["MAV_PARAM_ERROR"].get(code)
    return entry.name if entry is not None else f"MAV_PARAM_ERROR {code}"


# --- encoding -----------------------------------------------------------------------------

def encode_bytes(ptype: int, value: Number) -> bytes:
    """The 4 bytes of param_value for ``value`` of ``ptype`` (byte-wise; zero padded)."""
    if ptype == REAL32:
        return struct.pack("<f", float(value))
    if ptype not in INT_TYPES:
        raise ValueError(f"unsupported parameter type {type_name(ptype)}")
    fmt, lo, hi = INT_TYPES[ptype]
    v = int(value)
    if not lo <= v <= hi:
        raise ValueError(f"{v} does not fit {type_name(ptype)}")
    return struct.pack(fmt, v).ljust(4, b"\0")


def decode_bytes(ptype: int, raw: bytes) -> Number:
    """Inverse of ``encode_bytes``."""
    raw = bytes(raw[:4]).ljust(4, b"\0")
    if ptype == REAL32:
        return struct.unpack("<f", raw)[0]
    if ptype not in INT_TYPES:
        raise ValueError(f"unsupported parameter type {type_name(ptype)}")
    fmt = INT_TYPES[ptype][0]
    return struct.unpack_from(fmt, raw)[0]


def encode_value(ptype: int, value: Number) -> float:
    """``value`` as the float32 ``param_value`` PX4 puts on the wire (byte-wise for ints).

    Caveat: for the few ints whose bytes are a signalling-NaN pattern, the returned
    Python float no longer holds the exact bits (use ``encode_bytes`` for those).
    """
    return struct.unpack("<f", encode_bytes(ptype, value))[0]


def decode_value(ptype: int, value: float) -> Number:
    """A received float32 ``param_value`` -> the parameter's value (byte-wise for ints)."""
    return decode_bytes(ptype, struct.pack("<f", value))


def raw_value(msg) -> bytes:
    """The exact 4 bytes of param_value in a received PARAM_VALUE or PARAM_SET.

    param_value is the first payload field of both messages, so it is read from the
    frame bytes (MAVLink 2 header 10 bytes, MAVLink 1 header 6); trailing-zero truncation
    only ever removes zeros. Falls back to pymavlink's float.
    """
    fallback = struct.pack("<f", msg.param_value)
    raw = getattr(msg, "_raw", None)  # our own outgoing messages
    if raw is not None:
        return raw
    buf = msg.get_msgbuf() if hasattr(msg, "get_msgbuf") else None
    if not buf or len(buf) < 8:
        return fallback
    if buf[0] == 0xFD:
        head, mlen = 10, buf[1]
    elif buf[0] == 0xFE:
        head, mlen = 6, buf[1]
    else:
        return fallback
    payload = bytes(buf[head:head + min(mlen, 4)]).ljust(4, b"\0")
    f = struct.unpack("<f", payload)[0]
    # consistency check: unless it is a NaN (whose bits Python may have changed), the
    # frame must agree with the decoded field; otherwise msgbuf is not this message's
    if not math.isnan(f) and f != msg.param_value:
        return fallback
    return payload


def _param_id(text: str) -> bytes:
    return text.encode("ascii")[:MAX_NAME]


def _name_of(msg) -> str:
    """param_id of a received message as str; non-ASCII bytes become U+FFFD."""
    pid = msg.param_id
    if isinstance(pid, (bytes, bytearray)):
        pid = bytes(pid).split(b"\0", 1)[0].decode("ascii", "replace")
    return str(pid).split("\0", 1)[0]


class _RawParamValue(mavlink.MAVLink_param_value_message):
    """PARAM_VALUE whose param_value is packed from exact bytes."""

    def __init__(self, param_id: str, raw: bytes, ptype: int, count: int, index: int) -> None:
        super().__init__(_param_id(param_id), struct.unpack("<f", raw)[0], ptype, count, index)
        self._raw = raw

    def pack(self, mav, force_mavlink1: bool = False) -> bytes:
        payload = bytearray(self.unpacker.pack(0.0, self.param_count, self.param_index,
                                               self._param_id_raw, self.param_type))
        payload[0:4] = self._raw
        return self._pack(mav, self.crc_extra, bytes(payload), force_mavlink1=force_mavlink1)


class _RawParamSet(mavlink.MAVLink_param_set_message):
    """PARAM_SET whose param_value is packed from exact bytes."""

    def __init__(self, target_system: int, target_component: int, param_id: str, raw: bytes,
                 ptype: int) -> None:
        super().__init__(target_system, target_component, _param_id(param_id),
                         struct.unpack("<f", raw)[0], ptype)
        self._raw = raw

    def pack(self, mav, force_mavlink1: bool = False) -> bytes:
        payload = bytearray(self.unpacker.pack(0.0, self.target_system, self.target_component,
                                               self._param_id_raw, self.param_type))
        payload[0:4] = self._raw
        return self._pack(mav, self.crc_extra, bytes(payload), force_mavlink1=force_mavlink1)


# --- the store ---------------------------------------------------------------------------------

class ParamRejected(ValueError):
    """A value refused by the store (or by an on_change callback); ``code`` is a MAV_PARAM_ERROR."""

    def __init__(self, reason: str, code: int = ERR_VALUE_OUT_OF_RANGE) -> None:
        super().__init__(reason)
        self.code = code


@dataclass
class Param:
    """One parameter: MAVLink type, default, optional [min, max], description."""

    name: str
    type: int
    default: Number
    min: Optional[Number] = None
    max: Optional[Number] = None
    description: str = ""
    read_only: bool = False
    value: Number = field(init=False)

    def __post_init__(self) -> None:
        self.value = self.default

    def raw(self) -> bytes:
        return encode_bytes(self.type, self.value)


def _valid_name(name: str) -> bool:
    return (isinstance(name, str) and 0 < len(name) <= MAX_NAME
            and all(32 < ord(c) < 127 for c in name))


class ParamStore:
    """Typed parameters with stable indices (insertion order), as the protocol needs.

    ``on_change(name, value)`` runs after a value is committed, so it can read the whole
    new configuration from the store; if it raises ValueError the value is restored and
    the set is refused (raise ``ParamRejected`` to choose the MAV_PARAM_ERROR code).
    """

    def __init__(self, on_change: Optional[Callable[[str, Number], None]] = None) -> None:
        self.on_change = on_change
        self._params: list[Param] = []
        self._index: dict[str, int] = {}

    # -- definition ----------------------------------------------------------------
    def add(self, name: str, type: int, default: Number, min: Optional[Number] = None,
            max: Optional[Number] = None, description: str = "", read_only: bool = False) -> Param:
        """Define a parameter (programming errors raise ValueError)."""
        if not _valid_name(name):
            raise ValueError(f"parameter name {name!r}: 1-{MAX_NAME} printable ASCII characters, no spaces")
        if name in self._index:
            raise ValueError(f"parameter {name} defined twice")
        if type not in SUPPORTED_TYPES:
            raise ValueError(f"parameter {name}: unsupported type {type_name(type)}")
        p = Param(name, type, default, min, max, description, read_only)
        p.value = p.default = self._coerce(p, default)
        if min is not None and max is not None and min > max:
            raise ValueError(f"parameter {name}: min {min} > max {max}")
        self._index[name] = len(self._params)
        self._params.append(p)
        return p

    # -- access ---------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self._params)

    def __contains__(self, name: object) -> bool:
        return name in self._index

    def __iter__(self) -> Iterator[Param]:
        return iter(self._params)

    def __getitem__(self, name: str) -> Number:
        return self.param(name).value

    def get(self, name: str, default: Optional[Number] = None) -> Optional[Number]:
        i = self._index.get(name)
        return self._params[i].value if i is not None else default

    def param(self, name: str) -> Param:
        i = self._index.get(name)
        if i is None:
            raise KeyError(name)
        return self._params[i]

    def index(self, name: str) -> int:
        return self._index[name]

    def at(self, index: int) -> Param:
        return self._params[index]

    def names(self) -> list[str]:
        return [p.name for p in self._params]

    def values(self) -> dict[str, Number]:
        return {p.name: p.value for p in self._params}

    # -- changing ---------------------------------------------------------------------
    def _coerce(self, p: Param, value: Number) -> Number:
        """``value`` converted to ``p``'s type and checked, or ParamRejected."""
        if isinstance(value, bool):
            value = int(value)
        if p.type == REAL32:
            try:
                v = float(value)
            except (TypeError, ValueError):
                raise ParamRejected(f"{p.name}: {value!r} is not a number") from None
            if not math.isfinite(v):
                raise ParamRejected(f"{p.name}: {v} is not a finite number")
            try:
                v = struct.unpack("<f", struct.pack("<f", v))[0]  # the value as it is stored on the wire
            except OverflowError:
                raise ParamRejected(f"{p.name}: {v} does not fit a float32") from None
        else:
            if isinstance(value, float):
                if not math.isfinite(value):
                    raise ParamRejected(f"{p.name}: {value} is not a finite number")
                if value != int(value):
                    raise ParamRejected(f"{p.name}: {value} is not an integer ({type_name(p.type)})")
            try:
                v = int(value)
            except (TypeError, ValueError):
                raise ParamRejected(f"{p.name}: {value!r} is not an integer") from None
            _, lo, hi = INT_TYPES[p.type]
            if not lo <= v <= hi:
                raise ParamRejected(f"{p.name}: {v} does not fit {type_name(p.type)}")
        if p.min is not None and v < p.min:
            raise ParamRejected(f"{p.name}: {v} is below the minimum {p.min}")
        if p.max is not None and v > p.max:
            raise ParamRejected(f"{p.name}: {v} is above the maximum {p.max}")
        return v

    def set(self, name: str, value: Number) -> Number:
        """Set and return the stored value; ParamRejected (value unchanged) if refused."""
        i = self._index.get(name)
        if i is None:
            raise ParamRejected(f"no parameter {name!r}", ERR_DOES_NOT_EXIST)
        p = self._params[i]
        if p.read_only:
            raise ParamRejected(f"{name} is read-only", ERR_READ_ONLY)
        v = self._coerce(p, value)
        old = p.value
        p.value = v
        if self.on_change is not None:
            try:
                self.on_change(name, v)
            except ParamRejected as exc:
                p.value = old
                raise
            except ValueError as exc:
                p.value = old
                raise ParamRejected(f"{name}: {exc}") from exc
        return v

    def reset(self, name: Optional[str] = None) -> None:
        """Back to the default(s), without calling on_change."""
        for p in self._params if name is None else [self.param(name)]:
            p.value = p.default


# --- vehicle side -------------------------------------------------------------------------------

@dataclass
class _Stream:
    peer: object
    next_index: int = 0


class ParamServer:
    """Vehicle side of the parameter protocol; I/O-free like ``MissionServer``.

    ``send(msg, peer)`` transmits to the peer a request came from (``peer=None`` is used
    by ``announce`` for "every GCS"). Call ``handle`` for every received message and
    ``poll`` regularly: it streams PARAM_REQUEST_LIST answers, ``burst`` per call.
    """

    def __init__(self, store: ParamStore, send: Callable[[object, object], None], sysid: int,
                 compid: int = 1, burst: int = 20, max_streams: int = 4) -> None:
        self.store = store
        self._send = send
        self.sysid, self.compid = sysid, compid
        self.burst = burst
        self.max_streams = max_streams
        self._streams: list[_Stream] = []
        self._handlers = {
            "PARAM_REQUEST_LIST": self._on_list,
            "PARAM_REQUEST_READ": self._on_read,
            "PARAM_SET": self._on_set,
        }

    @property
    def streaming(self) -> bool:
        return bool(self._streams)

    def handle(self, msg, peer) -> bool:
        """Process one received message; True if it was a parameter request for us."""
        handler = self._handlers.get(msg.get_type())
        if handler is None:
            return False
        if msg.target_system not in (0, self.sysid) or msg.target_component not in (0, self.compid):
            return False
        try:
            handler(msg, peer)
        except Exception:  # hostile input must never take the vehicle down
            log.exception("params: internal error handling %s", msg.get_type())
        return True

    def poll(self) -> None:
        """Send the next ``burst`` PARAM_VALUEs of pending list requests."""
        budget = self.burst
        n = len(self.store)
        while budget > 0 and self._streams:
            s = self._streams[0]
            while budget > 0 and s.next_index < n:
                self._value(s.next_index, s.peer)
                s.next_index += 1
                budget -= 1
            if s.next_index >= n:
                self._streams.pop(0)

    def announce(self, name: str, peer: object = None) -> None:
        """Send PARAM_VALUE for ``name`` (e.g. after the vehicle changed it itself)."""
        self._value(self.store.index(name), peer)

    # -- replies ----------------------------------------------------------------------------
    def _value(self, index: int, peer) -> None:
        p = self.store.at(index)
        self._send(_RawParamValue(p.name, p.raw(), p.type, len(self.store), index), peer)

    def _error(self, msg, peer, name: str, index: int, code: int) -> None:
        self._send(mavlink.MAVLink_param_error_message(
            msg.get_srcSystem(), msg.get_srcComponent(), name.encode("ascii", "replace")[:MAX_NAME],
            max(-1, min(index, 2**15 - 1)), code), peer)

    # -- handlers -------------------------------------------------------------------------------
    def _on_list(self, msg, peer) -> None:
        self._streams = [s for s in self._streams if s.peer != peer]
        if len(self._streams) >= self.max_streams:
            self._streams.pop(0)
        self._streams.append(_Stream(peer))
        self.poll()  # the first burst right away

    def _on_read(self, msg, peer) -> None:
        index = int(msg.param_index)
        if index >= 0:
            if index >= len(self.store):
                log.warning("PARAM_REQUEST_READ: no parameter with index %d (%d defined)", index, len(self.store))
                self._error(msg, peer, "", index, ERR_DOES_NOT_EXIST)
                return
            self._value(index, peer)
            return
        name = _name_of(msg)
        if name not in self.store:
            log.warning("PARAM_REQUEST_READ: no parameter %r", name)
            self._error(msg, peer, name, -1, ERR_DOES_NOT_EXIST)
            return
        self._value(self.store.index(name), peer)

    def _on_set(self, msg, peer) -> None:
        name = _name_of(msg)
        if name not in self.store:
            log.warning("PARAM_SET %r refused: no such parameter", name)
            self._error(msg, peer, name, -1, ERR_DOES_NOT_EXIST)
            return
        index = self.store.index(name)
        p = self.store.at(index)
        ptype = int(msg.param_type)
        try:
            if ptype != p.type:
                raise ParamRejected(f"{name} is {type_name(p.type)}, PARAM_SET sent {type_name(ptype)}")
            value = decode_bytes(ptype, raw_value(msg))
            old = p.value
            new = self.store.set(name, value)
        except ParamRejected as exc:
            log.warning("PARAM_SET refused: %s (%s kept at %r)", exc, name, p.value)
            self._error(msg, peer, name, index, exc.code)
            self._value(index, peer)  # the unchanged value: how a refused set is signalled
            return
        if new != old:
            log.info("param %s = %r (was %r)", name, new, old)
        self._value(index, peer)


# --- client side ----------------------------------------------------------------------------------

class ParamError(RuntimeError):
    """A parameter operation failed: refused by the vehicle (``code``) or timed out."""

    def __init__(self, text: str, code: Optional[int] = None) -> None:
        super().__init__(text)
        self.code = code


# parameter types learned per connection (PARAM_VALUE carries them)
_TYPES: "weakref.WeakKeyDictionary[Connection, dict[str, int]]" = weakref.WeakKeyDictionary()


def known_types(conn: Connection) -> dict[str, int]:
    """name -> MAV_PARAM_TYPE of every parameter seen on ``conn``."""
    return _TYPES.setdefault(conn, {})


class _ParamTx(Transaction):
    def __init__(self, name: str, timeout: float, retries: int) -> None:
        super().__init__()
        if not _valid_name(name):
            raise ValueError(f"bad parameter name {name!r}")
        self.name = name
        self.timeout = timeout
        self.retries = retries
        self.max_duration = timeout * (retries + 1) + 1.0
        self._sent_at = 0.0
        self._sends = 0

    def _request(self) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def _resend(self, now: float) -> None:
        self._request()
        self._sends += 1
        self._sent_at = now

    def begin(self, now: float) -> None:
        self._resend(now)

    def on_poll(self, now: float) -> None:
        if now - self._sent_at >= self.timeout:
            if self._sends > self.retries:
                self.fail(ParamError(f"{type(self).__name__[5:].lower()} {self.name} on system "
                                     f"{self.conn.target_system}: no PARAM_VALUE after {self._sends} tries"))
            else:
                self._resend(now)

    def _error_for_me(self, msg) -> bool:
        return (msg.get_type() == "PARAM_ERROR" and self.conn.addressed_to_me(msg)
                and _name_of(msg) == self.name)


class ParamGet(_ParamTx):
    """PARAM_REQUEST_READ by name until the PARAM_VALUE; result: the decoded value."""

    def __init__(self, name: str, timeout: float = 0.5, retries: int = 4) -> None:
        super().__init__(name, timeout, retries)

    def _request(self) -> None:
        c = self.conn
        c.send(mavlink.MAVLink_param_request_read_message(c.target_system, c.target_component,
                                                          _param_id(self.name), -1))

    def on_message(self, msg) -> bool:
        if self._error_for_me(msg):
            self.fail(ParamError(f"get {self.name}: {error_name(msg.error)}", int(msg.error)))
            return True
        if msg.get_type() == "PARAM_VALUE" and _name_of(msg) == self.name:
            ptype = int(msg.param_type)
            known_types(self.conn)[self.name] = ptype
            self.finish(decode_bytes(ptype, raw_value(msg)) if ptype in SUPPORTED_TYPES else msg.param_value)
            return True
        return False


class ParamSet(_ParamTx):
    """PARAM_SET until the echoing PARAM_VALUE; refused if it differs or PARAM_ERROR came.

    Ordering subtleties: after a PARAM_ERROR the vehicle's trailing PARAM_VALUE (the kept
    value) is awaited for ``grace`` s and consumed, so it cannot be mistaken for the echo
    of a later set; a PARAM_VALUE with another value is only taken as a refusal if no
    matching echo follows within ``grace`` (it may be a stale copy, e.g. from a list).
    """

    def __init__(self, name: str, value: Number, ptype: int, timeout: float = 0.5, retries: int = 4,
                 grace: float = 0.15) -> None:
        super().__init__(name, timeout, retries)
        self.ptype = ptype
        self.raw = encode_bytes(ptype, value)  # raises ValueError for values the type cannot hold
        self.value = decode_bytes(ptype, self.raw)
        self.grace = grace
        self._refusal: Optional[ParamError] = None
        self._refused_at: Optional[float] = None
        self._error_seen = False
        self._mismatched_sends: frozenset[int] = frozenset()  # sends answered with another value

    def _request(self) -> None:
        c = self.conn
        c.send(_RawParamSet(c.target_system, c.target_component, self.name, self.raw, self.ptype))

    def _refuse(self, error: ParamError, from_param_error: bool) -> None:
        if self._refusal is None or from_param_error:  # PARAM_ERROR's reason wins
            self._refusal = error
        if self._refused_at is None:
            self._refused_at = self.conn.now()
        self._error_seen = self._error_seen or from_param_error

    def on_message(self, msg) -> bool:
        if self._error_for_me(msg):
            self._refuse(ParamError(f"set {self.name} = {self.value!r} refused: {error_name(msg.error)}"
                                    f"{self.vehicle_said()}", int(msg.error)), True)
            return True
        if msg.get_type() == "PARAM_VALUE" and _name_of(msg) == self.name:
            ptype = int(msg.param_type)
            raw = raw_value(msg)
            got = decode_bytes(ptype, raw) if ptype in SUPPORTED_TYPES else msg.param_value
            known_types(self.conn)[self.name] = ptype
            if ptype == self.ptype and raw == self.raw and not self._error_seen:
                self.finish(got)
            elif self._error_seen:
                self.fail(self._refusal)  # the trailing PARAM_VALUE of a refused set
            else:
                self._mismatched_sends |= {self._sends}
                self._refuse(ParamError(f"set {self.name} = {self.value!r} refused: the vehicle kept "
                                        f"{got!r} ({type_name(ptype)}){self.vehicle_said()}"), False)
            return True
        return False

    def on_poll(self, now: float) -> None:
        if self._refusal is not None:
            if now - self._refused_at < self.grace:
                return
            if self._error_seen or len(self._mismatched_sends) >= 2 or self._sends > self.retries:
                self.fail(self._refusal)
            else:  # one mismatch may be stale: ask again before calling it a refusal
                self._refused_at = None
                self._refusal = None
                self._resend(now)
            return
        super().on_poll(now)


class ParamList(Transaction):
    """PARAM_REQUEST_LIST; missing indices are re-read one by one (as QGroundControl does)."""

    def __init__(self, timeout: float = 10.0, retry_interval: float = 0.5, retries: int = 4) -> None:
        super().__init__()
        self.timeout = timeout
        self.retry_interval = retry_interval
        self.retries = retries
        self.max_duration = timeout
        self.count: Optional[int] = None
        self.values: dict[int, tuple[str, Number]] = {}
        self._started = self._last_rx = 0.0
        self._list_sends = 0

    def _send_list(self, now: float) -> None:
        c = self.conn
        c.send(mavlink.MAVLink_param_request_list_message(c.target_system, c.target_component))
        self._list_sends += 1
        self._last_rx = now

    def begin(self, now: float) -> None:
        self._started = now
        self._send_list(now)

    def on_message(self, msg) -> bool:
        if msg.get_type() != "PARAM_VALUE":
            return False
        count, index = int(msg.param_count), int(msg.param_index)
        if self.count is None:
            self.count = count
        if count != self.count or index >= count:
            return False  # an echo outside the list (param_index 65535) or a changed set
        name, ptype = _name_of(msg), int(msg.param_type)
        known_types(self.conn)[name] = ptype
        value = decode_bytes(ptype, raw_value(msg)) if ptype in SUPPORTED_TYPES else msg.param_value
        self.values[index] = (name, value)
        self._last_rx = self.conn.now()
        if len(self.values) == self.count:
            self.finish({self.values[i][0]: self.values[i][1] for i in range(self.count)})
        return True

    def on_poll(self, now: float) -> None:
        if now - self._started > self.timeout:
            got = len(self.values)
            self.fail(ParamError(f"parameter list from system {self.conn.target_system}: timeout, "
                                 f"{got}/{self.count if self.count is not None else '?'} received"))
            return
        if now - self._last_rx < self.retry_interval:
            return
        if self.count is None:
            if self._list_sends > self.retries:
                self.fail(ParamError(f"parameter list from system {self.conn.target_system}: "
                                     f"no PARAM_VALUE after {self._list_sends} requests"))
            else:
                self._send_list(now)
            return
        c = self.conn
        missing = [i for i in range(self.count) if i not in self.values][:10]
        for i in missing:
            c.send(mavlink.MAVLink_param_request_read_message(c.target_system, c.target_component, b"", i))
        self._last_rx = now


def get(conn: Connection, name: str, timeout: float = 0.5, retries: int = 4) -> Number:
    """Read one parameter; ParamError if the vehicle does not have it or does not answer."""
    return conn.run(ParamGet(name, timeout, retries))


def set(conn: Connection, name: str, value: Number, type: Optional[int] = None,
        timeout: float = 0.5, retries: int = 4) -> Number:  # noqa: A001 - the brief's name
    """Set a parameter and return the value the vehicle reports.

    ``type`` defaults to the parameter's type as the vehicle reported it (read first if
    unknown). Raises ParamError if the vehicle refused (PARAM_ERROR, or the echoed value
    is not the one sent) or did not answer, ValueError if ``value`` does not fit ``type``.
    """
    if type is None:
        type = known_types(conn).get(name)
        if type is None:
            get(conn, name, timeout, retries)
            type = known_types(conn)[name]
    return conn.run(ParamSet(name, value, type, timeout, retries))


def list_all(conn: Connection, timeout: float = 10.0) -> dict[str, Number]:
    """Every parameter of the vehicle, name -> value, in index order."""
    return conn.run(ParamList(timeout))

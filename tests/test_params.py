"""Parameter protocol: ParamStore, byte-wise encoding, ParamServer against the client, over UDP."""

from __future__ import annotations

import logging
import math
import select
import struct
import threading
import time
from typing import Callable

import pytest
from pymavlink.dialects.v20 import common as M

from protocol import params
from protocol.client import Connection
from protocol.links import UdpLink
from protocol.params import (INT8, INT16, INT32, REAL32, UINT8, UINT16, UINT32, ParamError, ParamRejected,
                             ParamServer, ParamStore, decode_bytes, decode_value, encode_bytes, encode_value)

NAN = math.nan


def eventually(cond: Callable[[], bool], timeout: float = 1.0) -> None:
    """Wait for the vehicle thread to get there."""
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, "condition not reached"
        time.sleep(0.002)


def make_store(on_change=None) -> ParamStore:
    s = ParamStore(on_change)
    s.add("MIS_TAKEOFF_ALT", REAL32, 2.5, 0.0, 100.0, "takeoff altitude above home (m)")
    s.add("ATT_Q", REAL32, 100.0, 0.0, 1e6, "LQT state weight")
    s.add("CTRL_TYPE", INT32, 0, 0, 5, "controller")
    s.add("BIG_NEG", INT32, -5_000_000)  # a signalling-NaN bit pattern as float32
    s.add("COM_FLAGS", UINT8, 255)
    s.add("OFFSET", INT16, -32768)
    s.add("SERIAL", UINT32, 2**32 - 1)
    s.add("TRIM", INT8, -1)
    s.add("RATE", UINT16, 65535)
    s.add("SYS_VERSION", INT32, 42, read_only=True)
    return s


class Vehicle:
    """The vehicle end: a UDP link and a ParamServer, pumped in a thread."""

    def __init__(self, store: ParamStore, sysid: int = 1, burst: int = 3) -> None:
        self.link = UdpLink(bind=("127.0.0.1", 0), source_system=sysid, source_component=1)
        self.drop: Callable[[object], bool] = lambda msg: False
        self.sent: list = []
        self.server = ParamServer(store, self.send, sysid, burst=burst)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def send(self, msg, peer) -> None:
        if self.drop(msg):
            return
        self.sent.append(msg)
        self.link.send(msg, peer)

    def _run(self) -> None:
        while not self._stop.is_set():
            select.select([self.link.fileno()], [], [], 0.005)
            for msg, peer in self.link.recv():
                self.server.handle(msg, peer)
            self.server.poll()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(1.0)
        self.link.close()


@pytest.fixture
def changes():
    return []


@pytest.fixture
def store(changes):
    return make_store(lambda name, value: changes.append((name, value)))


@pytest.fixture
def vehicle(store):
    v = Vehicle(store)
    yield v
    v.close()


@pytest.fixture
def conn(vehicle):
    c = Connection(UdpLink(default_peer=vehicle.link.local_address), target_system=1)
    yield c
    c.close()


# --- encoding ---------------------------------------------------------------------------

def test_bytewise_encoding_matches_px4():
    # PX4/MAVSDK: the int's little-endian bytes *are* the float32 param_value
    assert encode_bytes(INT32, 1) == b"\x01\x00\x00\x00"
    assert encode_value(INT32, 1) == struct.unpack("<f", b"\x01\x00\x00\x00")[0] == pytest.approx(1.4e-45)
    assert encode_bytes(INT32, -1) == b"\xff\xff\xff\xff"
    assert encode_bytes(UINT8, 200) == b"\xc8\x00\x00\x00"
    assert encode_bytes(INT8, -2) == b"\xfe\x00\x00\x00"  # only the first byte carries it
    assert encode_bytes(INT16, -2) == b"\xfe\xff\x00\x00"
    assert encode_bytes(REAL32, 1.5) == struct.pack("<f", 1.5)
    assert encode_value(INT32, 7) != 7.0  # not a C cast


@pytest.mark.parametrize("ptype, values", [
    (INT32, [0, 1, -1, 7, 2**31 - 1, -2**31, 123456789, -5_000_000, -4194305, 2139095041]),
    (UINT32, [0, 1, 2**32 - 1, 0x7F800001, 0xFF800001]),
    (INT16, [-32768, 32767, -1]), (UINT16, [0, 65535]), (INT8, [-128, 127]), (UINT8, [0, 255]),
    (REAL32, [0.0, -2.5, 2.0**-126, 2.0**127, 0.375]),  # float32-exact values
])
def test_encode_decode_round_trip(ptype, values):
    for v in values:
        assert decode_bytes(ptype, encode_bytes(ptype, v)) == v
    for v in values:  # the float path is exact except for signalling-NaN patterns
        f = encode_value(ptype, v)
        if not math.isnan(f):
            assert decode_value(ptype, f) == v


def test_encode_rejects_values_outside_the_type():
    for ptype, v in ((UINT8, 256), (INT8, -129), (INT32, 2**31), (UINT32, -1)):
        with pytest.raises(ValueError):
            encode_bytes(ptype, v)


# --- the store ------------------------------------------------------------------------------

def test_store_definitions_and_coercion(store, changes):
    assert len(store) == 10 and store.index("CTRL_TYPE") == 2 and store.at(0).name == "MIS_TAKEOFF_ALT"
    assert store.set("CTRL_TYPE", 3.0) == 3 and isinstance(store["CTRL_TYPE"], int)
    assert store.set("ATT_Q", 0.1) == struct.unpack("<f", struct.pack("<f", 0.1))[0]  # stored as float32
    assert changes == [("CTRL_TYPE", 3), ("ATT_Q", store["ATT_Q"])]
    for name, value, code in [
        ("CTRL_TYPE", 3.5, params.ERR_VALUE_OUT_OF_RANGE),   # not an integer
        ("CTRL_TYPE", 6, params.ERR_VALUE_OUT_OF_RANGE),     # above max
        ("ATT_Q", NAN, params.ERR_VALUE_OUT_OF_RANGE),
        ("ATT_Q", math.inf, params.ERR_VALUE_OUT_OF_RANGE),
        ("ATT_Q", -1.0, params.ERR_VALUE_OUT_OF_RANGE),
        ("COM_FLAGS", 256, params.ERR_VALUE_OUT_OF_RANGE),
        ("SYS_VERSION", 1, params.ERR_READ_ONLY),
        ("NOPE", 1, params.ERR_DOES_NOT_EXIST),
    ]:
        before = store.get(name)
        with pytest.raises(ParamRejected) as err:
            store.set(name, value)
        assert err.value.code == code and store.get(name) == before
    for bad in ("", "X" * 17, "HAS SPACE", "NON_ASCII_\u00e9"):
        with pytest.raises(ValueError):
            ParamStore().add(bad, REAL32, 0.0)
    with pytest.raises(ValueError):
        store.add("CTRL_TYPE", INT32, 0)
    with pytest.raises(ValueError):
        ParamStore().add("X", INT32, 10, 0, 5)  # default outside [min, max]


def test_callback_can_refuse_and_sees_the_new_value():
    seen = []

    def on_change(name, value):
        seen.append(s[name])  # the store already holds the new value
        if value > 50:
            raise ValueError("unstable gain")

    s = ParamStore(on_change)
    s.add("GAIN", REAL32, 1.0)
    s.set("GAIN", 10.0)
    with pytest.raises(ParamRejected, match="unstable"):
        s.set("GAIN", 60.0)
    assert s["GAIN"] == 10.0 and seen == [10.0, 60.0]


# --- over UDP --------------------------------------------------------------------------------

def test_list_get_set(vehicle, conn, store, changes):
    values = params.list_all(conn)
    assert values == store.values() and list(values) == store.names()  # all, in index order
    assert params.get(conn, "MIS_TAKEOFF_ALT") == 2.5
    assert params.set(conn, "MIS_TAKEOFF_ALT", 1.25) == 1.25  # MAVSDK's set_param_float
    assert store["MIS_TAKEOFF_ALT"] == 1.25 and changes[-1] == ("MIS_TAKEOFF_ALT", 1.25)
    assert params.set(conn, "CTRL_TYPE", 4) == 4
    assert store["CTRL_TYPE"] == 4
    # PARAM_VALUE carries index and count
    pv = [m for m in vehicle.sent if m.get_type() == "PARAM_VALUE" and m.param_id == "CTRL_TYPE"][-1]
    assert (pv.param_index, pv.param_count, pv.param_type) == (2, len(store), INT32)


@pytest.mark.parametrize("name, value", [
    ("BIG_NEG", -5_000_001), ("BIG_NEG", -4194305), ("BIG_NEG", 2139095041), ("CTRL_TYPE", 1),
    ("COM_FLAGS", 7), ("OFFSET", 12345), ("SERIAL", 0xFF800001), ("TRIM", -128), ("RATE", 1),
])
def test_bytewise_int_round_trip_over_udp(vehicle, conn, store, name, value):
    assert params.get(conn, name) == store[name]
    assert params.set(conn, name, value) == value
    assert store[name] == value and isinstance(store[name], int)
    assert params.get(conn, name) == value
    # on the wire the float field holds exactly the int's bytes
    pv = [m for m in vehicle.sent if m.get_type() == "PARAM_VALUE" and m.param_id == name][-1]
    buf = pv.get_msgbuf()
    assert bytes(buf[10:14]) == encode_bytes(store.param(name).type, value)


def test_bytewise_int_seen_by_a_plain_pymavlink_client(vehicle, conn):
    """A pymavlink script decoding PX4-style by hand gets the int back."""
    conn.send(M.MAVLink_param_request_read_message(1, 1, b"CTRL_TYPE", -1))
    pv = conn.wait_for("PARAM_VALUE", 1.0)
    assert pv.param_type == INT32
    assert struct.unpack("<i", struct.pack("<f", pv.param_value))[0] == 0
    params.set(conn, "CTRL_TYPE", 5)
    conn.send(M.MAVLink_param_request_read_message(1, 1, b"", 2))  # by index
    pv = conn.wait_for("PARAM_VALUE", 1.0)
    assert pv.param_id == "CTRL_TYPE" and struct.unpack("<i", struct.pack("<f", pv.param_value))[0] == 5


@pytest.mark.parametrize("name, value, ptype, error", [
    ("MIS_TAKEOFF_ALT", 500.0, REAL32, "MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE"),   # above max
    ("MIS_TAKEOFF_ALT", NAN, REAL32, "MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE"),
    ("MIS_TAKEOFF_ALT", -math.inf, REAL32, "MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE"),
    ("MIS_TAKEOFF_ALT", 3, INT32, "MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE"),        # type mismatch
    ("CTRL_TYPE", 2.0, REAL32, "MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE"),           # type mismatch
    ("CTRL_TYPE", 9, INT32, "MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE"),
    ("SYS_VERSION", 43, INT32, "MAV_PARAM_ERROR_READ_ONLY"),
])
def test_refused_set_leaves_value_unchanged(vehicle, conn, store, changes, name, value, ptype, error, caplog):
    caplog.set_level(logging.WARNING, logger="protocol.params")
    before = store[name]
    with pytest.raises(ParamError) as err:
        params.set(conn, name, value, ptype)
    assert error in str(err.value)
    assert store[name] == before and changes == []
    # PARAM_ERROR first, then the unchanged PARAM_VALUE (how MAVLink signals a refused set)
    def replies():
        return [m for m in vehicle.sent if m.get_type() in ("PARAM_ERROR", "PARAM_VALUE")]

    eventually(lambda: replies()[-1].get_type() == "PARAM_VALUE")
    replies = replies()
    assert [m.get_type() for m in replies[-2:]] == ["PARAM_ERROR", "PARAM_VALUE"]
    assert decode_bytes(store.param(name).type, params.raw_value(replies[-1])) == before
    assert any("refused" in r.getMessage() and name in r.getMessage() for r in caplog.records)
    assert params.get(conn, name) == before


def test_unknown_parameter(vehicle, conn, store):
    with pytest.raises(ParamError) as err:
        params.get(conn, "NO_SUCH_PARAM")
    assert err.value.code == params.ERR_DOES_NOT_EXIST
    with pytest.raises(ParamError) as err:
        params.set(conn, "NO_SUCH_PARAM", 1.0, REAL32)
    assert err.value.code == params.ERR_DOES_NOT_EXIST
    assert "NO_SUCH_PARAM" not in store


def test_callback_refusal_over_udp():
    def on_change(name, value):
        if value > 10:
            raise ValueError("gain would destabilise the loop")

    s = make_store(on_change)
    v = Vehicle(s)
    c = Connection(UdpLink(default_peer=v.link.local_address), 1)
    try:
        with pytest.raises(ParamError, match="VALUE_OUT_OF_RANGE"):
            params.set(c, "ATT_Q", 20.0)
        assert s["ATT_Q"] == 100.0
        assert params.set(c, "ATT_Q", 5.0) == 5.0
    finally:
        c.close()
        v.close()


def test_echo_differs_means_refused_without_param_error(vehicle, conn, store):
    """A PX4 vehicle answers a refused set with the old PARAM_VALUE only: still a ParamError."""
    vehicle.drop = lambda m: m.get_type() == "PARAM_ERROR"
    with pytest.raises(ParamError, match="kept 2.5"):
        params.set(conn, "MIS_TAKEOFF_ALT", 1000.0)
    assert store["MIS_TAKEOFF_ALT"] == 2.5


def test_list_recovers_dropped_values(vehicle, conn, store):
    dropped = []

    def drop(m):
        if m.get_type() == "PARAM_VALUE" and m.param_index in (1, 7) and m.param_index not in dropped:
            dropped.append(m.param_index)
            return True
        return False

    vehicle.drop = drop
    assert params.list_all(conn) == store.values()
    assert sorted(dropped) == [1, 7]  # re-read by index


def lose_first_param_set(conn, instead=None) -> list:
    """The connection's first PARAM_SET is lost (``instead`` is sent in its place, if given)."""
    real = conn.link.send
    lost = []

    def lossy(msg, peer=None):
        if msg.get_type() == "PARAM_SET" and not lost:
            lost.append(msg)
            if instead is not None:
                real(instead, peer)
            return
        real(msg, peer)

    conn.link.send = lossy
    return lost


def test_set_retries_a_lost_param_set(vehicle, conn, store):
    lost = lose_first_param_set(conn)
    assert params.set(conn, "MIS_TAKEOFF_ALT", 3.0, REAL32, timeout=0.05) == 3.0
    assert lost and store["MIS_TAKEOFF_ALT"] == 3.0


def test_a_stale_value_while_the_set_was_lost_is_not_a_refusal(vehicle, conn, store):
    """Lossy, reordering link: the PARAM_SET is lost and an old PARAM_VALUE (here: the answer to
    a read) arrives instead; the set is asked again and succeeds."""
    lost = lose_first_param_set(conn, instead=M.MAVLink_param_request_read_message(1, 1, b"MIS_TAKEOFF_ALT", -1))
    assert params.set(conn, "MIS_TAKEOFF_ALT", 3.0, REAL32) == 3.0
    assert lost and store["MIS_TAKEOFF_ALT"] == 3.0


def test_hostile_messages_change_nothing(vehicle, conn, store, changes, caplog):
    caplog.set_level(logging.DEBUG, logger="protocol.params")
    before = store.values()
    hostile = [
        M.MAVLink_param_set_message(7, 1, b"ATT_Q", 1.0, REAL32),          # another system
        M.MAVLink_param_set_message(1, 99, b"ATT_Q", 1.0, REAL32),         # another component
        M.MAVLink_param_set_message(1, 1, b"ATT_Q", NAN, REAL32),
        M.MAVLink_param_set_message(1, 1, b"ATT_Q", 1.0, 200),             # no such type
        M.MAVLink_param_set_message(1, 1, b"\xff\xfe\x00junk", 1.0, REAL32),
        M.MAVLink_param_set_message(1, 1, b"", 1.0, REAL32),
        M.MAVLink_param_set_message(1, 1, b"CTRL_TYPE", struct.unpack("<f", b"\x00\x00\xc0\x7f")[0], INT32),
        M.MAVLink_param_request_read_message(1, 1, b"", 30000),
        M.MAVLink_param_request_read_message(1, 1, b"\x80\x81", -1),
        M.MAVLink_param_request_read_message(1, 1, b"", -32768),
        M.MAVLink_param_request_list_message(9, 9),
    ]
    for msg in hostile:
        conn.send(msg)
    errors = []
    while (m := conn.recv(0.15)) is not None:
        if m.get_type() == "PARAM_ERROR":
            errors.append((m.param_id, m.error))
    assert store.values() == before and changes == []
    assert ("", params.ERR_DOES_NOT_EXIST) in errors                 # index 30000
    assert ("ATT_Q", params.ERR_VALUE_OUT_OF_RANGE) in errors        # NaN and bad type
    assert ("CTRL_TYPE", params.ERR_VALUE_OUT_OF_RANGE) in errors    # 0x7fc00000 > max 5
    assert not any(r.levelno >= logging.ERROR for r in caplog.records)
    # the targeted-elsewhere messages got no answer at all: only 7 requests produced errors
    assert params.get(conn, "ATT_Q") == 100.0

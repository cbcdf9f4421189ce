"""Mission protocol: MissionServer (vehicle) against the client transfers, over real UDP.

Both ends live in the test: the vehicle's UDP link and servers are pumped in a thread,
the client is a protocol.client.Connection on its own ephemeral port.
"""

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

from gcs.missions import DEFAULT_HOME, load_default
from protocol import frames, mission
from protocol.client import Connection
from protocol.links import UdpLink
from protocol.mission import (FENCE, INT32_MAX, MISSION, RALLY, Limits, MissionError, MissionItem,
                              MissionServer, check_item, local_enu, validate)

HOME = DEFAULT_HOME
REL = M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
NAN = math.nan


class Vehicle:
    """The vehicle end: a UDP link and a MissionServer, pumped in a thread."""

    def __init__(self, sysid: int = 1, **kw) -> None:
        self.link = UdpLink(bind=("127.0.0.1", 0), source_system=sysid, source_component=1)
        self.drop: Callable[[object], bool] = lambda msg: False
        self.sent: list = []
        self.changes: list = []
        self.current: list[int] = []
        kw.setdefault("home", HOME)
        self.server = MissionServer(self.send, sysid, on_changed=lambda t, items: self.changes.append((t, items)),
                                    on_set_current=self.current.append, **kw)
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

    def sent_types(self, name: str) -> list:
        return [m for m in self.sent if m.get_type() == name]

    def close(self) -> None:
        self._stop.set()
        self._thread.join(1.0)
        self.link.close()


@pytest.fixture
def vehicle():
    v = Vehicle()
    yield v
    v.close()


@pytest.fixture
def conn(vehicle):
    c = Connection(UdpLink(default_peer=vehicle.link.local_address), target_system=1)
    yield c
    c.close()


def wp(x_east: float, y_north: float, z: float, **kw) -> MissionItem:
    """A NAV_WAYPOINT at local ENU (x, y), z above home, in GLOBAL_RELATIVE_ALT_INT."""
    lat, lon, _ = frames.enu_to_geodetic((x_east, y_north, z), *HOME[:2], HOME[2])
    fields = dict(seq=0, frame=REL, command=M.MAV_CMD_NAV_WAYPOINT, param4=NAN,
                  x=int(round(lat * 1e7)), y=int(round(lon * 1e7)), z=z)
    fields.update(kw)
    return MissionItem(**fields)


def every_command() -> list[MissionItem]:
    """One item of each supported MISSION command, as MAVSDK / QGC would send them."""
    items = [
        wp(0, 0, 1.0, command=M.MAV_CMD_NAV_TAKEOFF, current=1),
        wp(2, 0, 1.0, param1=0.5, param2=1.0),  # MAVSDK: hold 0.5 s, acceptance 1 m, yaw NaN
        MissionItem(0, M.MAV_FRAME_MISSION, M.MAV_CMD_DO_CHANGE_SPEED, param1=1.0, param2=0.5,
                    param3=-1.0, param4=0.0, z=NAN),  # MAVSDK's speed item, z NaN
        wp(2, 2, 1.5, command=M.MAV_CMD_NAV_LOITER_TIME, param1=3.0, param4=NAN),
        MissionItem(0, M.MAV_FRAME_MISSION, M.MAV_CMD_NAV_DELAY, param1=2.0, param2=-1, param3=-1, param4=-1),
        wp(0, 2, 1.0, param4=90.0),
        MissionItem(0, M.MAV_FRAME_MISSION, M.MAV_CMD_NAV_RETURN_TO_LAUNCH, param1=NAN, param2=NAN,
                    param3=NAN, param4=NAN),  # MAVSDK's RTL item: NaN in the Empty params
        wp(0, 0, 0.0, command=M.MAV_CMD_NAV_LAND),
    ]
    return [it.copy(seq=i) for i, it in enumerate(items)]


# --- items and frames -------------------------------------------------------------------

def test_local_enu_for_each_frame():
    lat, lon, alt = frames.enu_to_geodetic((3.0, -4.0, 2.5), *HOME)
    amsl = MissionItem(0, M.MAV_FRAME_GLOBAL_INT, 16, x=round(lat * 1e7), y=round(lon * 1e7), z=alt)
    rel = amsl.copy(frame=M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, z=2.5)
    ned = MissionItem(0, M.MAV_FRAME_LOCAL_NED, 16, x=-40000, y=30000, z=-2.5)  # north -4, east 3, down -2.5
    enu = MissionItem(0, M.MAV_FRAME_LOCAL_ENU, 16, x=30000, y=-40000, z=2.5)
    for item, tol in ((amsl, 0.01), (rel, 0.01), (ned, 1e-9), (enu, 1e-9)):
        e, n, u = local_enu(item, *HOME)
        assert abs(e - 3.0) < tol and abs(n + 4.0) < tol and abs(u - 2.5) < 1e-6, item.frame
    with pytest.raises(ValueError):
        local_enu(MissionItem(0, M.MAV_FRAME_MISSION, 16), *HOME)
    # unset horizontal position (INT32_MAX, or 0/0 for takeoff) -> NaN x/y, "where the vehicle is"
    e, n, u = local_enu(MissionItem(0, REL, M.MAV_CMD_NAV_TAKEOFF, x=INT32_MAX, y=INT32_MAX, z=1.0), *HOME)
    assert math.isnan(e) and math.isnan(n) and u == 1.0
    e, n, _ = local_enu(MissionItem(0, REL, M.MAV_CMD_NAV_TAKEOFF, x=0, y=0, z=1.0), *HOME)
    assert math.isnan(e) and math.isnan(n)


def test_from_msg_converts_legacy_float_items():
    lat, lon = 43.4723125, -80.5449875
    g = M.MAVLink_mission_item_message(1, 1, 3, M.MAV_FRAME_GLOBAL_RELATIVE_ALT, 16, 0, 1, 0, 0, 0, NAN,
                                       lat, lon, 5.0, 0)
    item = MissionItem.from_msg(g)
    assert item.frame == M.MAV_FRAME_GLOBAL_RELATIVE_ALT and item.seq == 3
    assert item.x == round(lat * 1e7) and item.y == round(lon * 1e7)
    loc = M.MAVLink_mission_item_message(1, 1, 0, M.MAV_FRAME_LOCAL_NED, 16, 0, 1, 0, 0, 0, 0,
                                         2.5, -1.25, -3.0, 0)
    assert (MissionItem.from_msg(loc).x, MissionItem.from_msg(loc).y) == (25000, -12500)  # metres*1e4
    nan = M.MAVLink_mission_item_message(1, 1, 0, 3, 22, 0, 1, 0, 0, 0, 0, NAN, math.inf, 1.0, 0)
    assert MissionItem.from_msg(nan).x == INT32_MAX and MissionItem.from_msg(nan).y == INT32_MAX
    # and back: to_msg keeps the ints, to_legacy_msg divides by the frame's scale
    i = MissionItem.from_msg(loc)
    assert i.to_msg(1, 1).x == 25000
    assert i.to_legacy_msg(1, 1).x == pytest.approx(2.5)


def test_item_equality_is_wire_equality():
    a = wp(1, 1, 1.0, param2=0.1)
    b = a.copy(param2=struct.unpack("<f", struct.pack("<f", 0.1))[0])
    assert a == b  # float32 rounding and NaN (param4) compare equal
    assert a != a.copy(x=a.x + 1)
    assert a != a.copy(param4=0.0)


def test_validate_names_item_and_field():
    items = every_command()
    assert validate(items, MISSION, HOME) == []
    bad = [it.copy() for it in items]
    bad[3] = bad[3].copy(param1=-1.0)
    problems = validate(bad, MISSION, HOME)
    assert len(problems) == 1 and problems[0].seq == 3 and problems[0].field == "param1"
    assert problems[0].result == M.MAV_MISSION_INVALID_PARAM1 and "item 3" in str(problems[0])
    swapped = [items[1].copy(seq=0), items[0].copy(seq=1)]
    assert not validate(swapped, MISSION, HOME)
    out_of_order = [items[0], items[1].copy(seq=5)]
    assert validate(out_of_order, MISSION, HOME)[0].result == M.MAV_MISSION_INVALID_SEQUENCE
    assert validate(items * 100, MISSION, HOME, Limits(max_items=500))[0].result == M.MAV_MISSION_NO_SPACE


def test_fence_polygon_must_be_complete():
    lat, lon = round(HOME[0] * 1e7), round(HOME[1] * 1e7)
    vertex = MissionItem(0, M.MAV_FRAME_GLOBAL_INT, M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION,
                         param1=4, x=lat, y=lon, mission_type=FENCE)
    square = [vertex.copy(seq=i, x=lat + 100 * (i in (1, 2)), y=lon + 100 * (i >= 2)) for i in range(4)]
    assert validate(square, FENCE, HOME) == []
    p = validate(square[:3], FENCE, HOME)
    assert p and p[0].result == M.MAV_MISSION_INVALID_PARAM1 and p[0].seq == 0


# --- transfers over UDP -------------------------------------------------------------------------

def test_upload_download_round_trip(vehicle, conn):
    items = every_command()
    t0 = time.monotonic()
    mission.upload(conn, items)
    assert vehicle.server.items() == items
    assert vehicle.changes == [(MISSION, items)]
    assert mission.download(conn) == items
    assert time.monotonic() - t0 < 2.0  # ~10 ms on loopback
    # the vehicle asked with MISSION_REQUEST_INT for every item, in order
    assert [m.seq for m in vehicle.sent_types("MISSION_REQUEST_INT")] == list(range(len(items)))


def test_default_plan_upload_positions(vehicle, conn):
    plan = load_default()
    mission.upload(conn, plan.mission)
    got = mission.download(conn)
    expected = [(0, 0, 1), (2, 0, 1), (2, 2, 1), (0, 2, 1), (0, 0, 1), (0, 0, 0)]
    for item, want in zip(got, expected):
        e, n, u = local_enu(item, *HOME)
        # MISSION_ITEM_INT's degE7 resolution is ~1.1 cm: within 6 mm of the plan
        assert abs(e - want[0]) < 6e-3 and abs(n - want[1]) < 6e-3 and abs(u - want[2]) < 1e-6


@pytest.mark.parametrize("change, result", [
    (dict(command=M.MAV_CMD_NAV_LOITER_UNLIM), M.MAV_MISSION_UNSUPPORTED),
    (dict(command=60000), M.MAV_MISSION_UNSUPPORTED),
    (dict(frame=M.MAV_FRAME_BODY_NED), M.MAV_MISSION_UNSUPPORTED_FRAME),
    (dict(frame=M.MAV_FRAME_MISSION), M.MAV_MISSION_UNSUPPORTED_FRAME),
    (dict(frame=M.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT), M.MAV_MISSION_UNSUPPORTED_FRAME),
    (dict(x=95 * 10**7), M.MAV_MISSION_INVALID_PARAM5_X),               # latitude > 90
    (dict(y=-190 * 10**7), M.MAV_MISSION_INVALID_PARAM6_Y),             # longitude < -180
    (dict(x=round((HOME[0] + 0.2) * 1e7)), M.MAV_MISSION_INVALID_PARAM5_X),  # 22 km north of home
    (dict(y=round((HOME[1] - 0.2) * 1e7)), M.MAV_MISSION_INVALID_PARAM6_Y),  # 16 km west of home
    (dict(x=INT32_MAX), M.MAV_MISSION_INVALID_PARAM5_X),                # a waypoint needs a position
    (dict(z=NAN), M.MAV_MISSION_INVALID_PARAM7),
    (dict(z=math.inf), M.MAV_MISSION_INVALID_PARAM7),
    (dict(z=1e6), M.MAV_MISSION_INVALID_PARAM7),
    (dict(param1=NAN), M.MAV_MISSION_INVALID_PARAM1),                   # hold time: NaN not allowed
    (dict(param1=-2.0), M.MAV_MISSION_INVALID_PARAM1),
    (dict(param2=NAN), M.MAV_MISSION_INVALID_PARAM2),                   # acceptance radius
    (dict(param3=math.inf), M.MAV_MISSION_INVALID_PARAM3),
    (dict(param4=720.0), M.MAV_MISSION_INVALID_PARAM4),                 # yaw: NaN ok, 720 deg not
    (dict(frame=M.MAV_FRAME_LOCAL_ENU, x=20_000 * 10**4, y=0), M.MAV_MISSION_INVALID_PARAM5_X),
    (dict(frame=M.MAV_FRAME_LOCAL_NED, x=0, y=-15_000 * 10**4), M.MAV_MISSION_INVALID_PARAM6_Y),
    (dict(command=M.MAV_CMD_DO_CHANGE_SPEED, frame=M.MAV_FRAME_MISSION, param1=7.0), M.MAV_MISSION_INVALID_PARAM1),
    (dict(command=M.MAV_CMD_DO_CHANGE_SPEED, frame=M.MAV_FRAME_MISSION, param1=1.0, param2=NAN),
     M.MAV_MISSION_INVALID_PARAM2),
    (dict(command=M.MAV_CMD_NAV_DELAY, frame=M.MAV_FRAME_MISSION, param1=-1.0), M.MAV_MISSION_INVALID_PARAM1),
    (dict(command=M.MAV_CMD_NAV_LAND, param2=5.0), M.MAV_MISSION_INVALID_PARAM2),
])
def test_bad_item_rejected_old_mission_kept(vehicle, conn, change, result, caplog):
    good = every_command()
    mission.upload(conn, good)
    bad = [it.copy() for it in good]
    bad[3] = good[3].copy(**{**dict(command=M.MAV_CMD_NAV_WAYPOINT, param1=0.0), **change})
    caplog.set_level(logging.WARNING, logger="protocol.mission")
    with pytest.raises(MissionError) as err:
        mission.upload(conn, bad)
    assert err.value.result == result, str(err.value)
    assert mission.result_name(result) in str(err.value)
    assert "item 3" in str(err.value)  # the vehicle's STATUSTEXT names the item
    assert vehicle.server.items() == good
    assert len(vehicle.changes) == 1
    assert any("rejected" in r.getMessage() and "item 3" in r.getMessage() for r in caplog.records)
    # the vehicle stopped requesting at the bad item
    assert max(m.seq for m in vehicle.sent_types("MISSION_REQUEST_INT")) == len(good) - 1
    assert mission.download(conn) == good


def test_nan_and_unset_where_the_spec_allows_them(vehicle, conn):
    items = [
        MissionItem(0, REL, M.MAV_CMD_NAV_TAKEOFF, param4=NAN, x=INT32_MAX, y=INT32_MAX, z=1.0),
        wp(1, 1, 1.0, seq=1, param4=NAN),
        MissionItem(2, REL, M.MAV_CMD_NAV_LAND, param4=NAN, x=INT32_MAX, y=INT32_MAX, z=NAN),
    ]
    mission.upload(conn, items)
    assert vehicle.server.items() == items


def test_too_many_items_no_space(vehicle, conn):
    items = [wp(0, 0, 1.0, seq=i) for i in range(501)]
    with pytest.raises(MissionError) as err:
        mission.upload(conn, items)
    assert err.value.result == M.MAV_MISSION_NO_SPACE
    assert not vehicle.sent_types("MISSION_REQUEST_INT")  # refused at MISSION_COUNT
    mission.upload(conn, items[:500])
    assert len(vehicle.server.items()) == 500


# --- raw protocol exchanges -------------------------------------------------------------------

def _expect(conn: Connection, mtype: str, timeout: float = 1.0, pred=lambda m: True):
    msg = conn.wait_for(lambda m: m.get_type() == mtype and pred(m), timeout)
    assert msg is not None, f"no {mtype}"
    return msg


def test_wrong_sequence_invalid_sequence(vehicle, conn):
    items = every_command()[:3]
    conn.send(M.MAVLink_mission_count_message(1, 1, 3, MISSION))
    assert _expect(conn, "MISSION_REQUEST_INT").seq == 0
    conn.send(items[0].to_msg(1, 1))
    assert _expect(conn, "MISSION_REQUEST_INT").seq == 1
    conn.send(items[2].to_msg(1, 1))  # skips item 1
    ack = _expect(conn, "MISSION_ACK")
    assert ack.type == M.MAV_MISSION_INVALID_SEQUENCE
    assert vehicle.server.items() == [] and not vehicle.changes


def test_new_count_restarts_the_transfer(vehicle, conn):
    items = every_command()
    conn.send(M.MAVLink_mission_count_message(1, 1, 3, MISSION))
    _expect(conn, "MISSION_REQUEST_INT")
    conn.send(items[0].to_msg(1, 1))
    assert _expect(conn, "MISSION_REQUEST_INT").seq == 1
    conn.send(M.MAVLink_mission_count_message(1, 1, 2, MISSION))  # start over with 2 items
    assert _expect(conn, "MISSION_REQUEST_INT").seq == 0
    conn.send(items[1].copy(seq=0).to_msg(1, 1))
    assert _expect(conn, "MISSION_REQUEST_INT").seq == 1
    conn.send(items[2].copy(seq=1).to_msg(1, 1))
    assert _expect(conn, "MISSION_ACK").type == M.MAV_MISSION_ACCEPTED
    assert vehicle.server.items() == [items[1].copy(seq=0), items[2].copy(seq=1)]


def test_vehicle_gives_up_with_operation_cancelled():
    v = Vehicle(retry_interval=0.02, max_retries=3)
    c = Connection(UdpLink(default_peer=v.link.local_address), 1)
    try:
        v.server.set_items(every_command())
        c.send(M.MAVLink_mission_count_message(1, 1, 4, MISSION))
        ack = _expect(c, "MISSION_ACK")  # the client never answers
        assert ack.type == M.MAV_MISSION_OPERATION_CANCELLED
        reqs = v.sent_types("MISSION_REQUEST_INT")
        assert len(reqs) == 4 and all(r.seq == 0 for r in reqs)  # first request + 3 retries
        assert v.server.items() == every_command() and not v.server.busy
    finally:
        c.close()
        v.close()


def test_second_client_denied_during_upload(vehicle, conn):
    other = Connection(UdpLink(default_peer=vehicle.link.local_address), 1, source_system=254)
    try:
        conn.send(M.MAVLink_mission_count_message(1, 1, 3, MISSION))
        _expect(conn, "MISSION_REQUEST_INT")
        other.send(M.MAVLink_mission_count_message(1, 1, 1, MISSION))
        assert _expect(other, "MISSION_ACK").type == M.MAV_MISSION_DENIED
        assert vehicle.server.busy
    finally:
        other.close()


def test_legacy_mission_request_gets_legacy_item(vehicle, conn):
    items = every_command()
    mission.upload(conn, items)
    conn.send(M.MAVLink_mission_request_list_message(1, 1, MISSION))
    assert _expect(conn, "MISSION_COUNT").count == len(items)
    conn.send(M.MAVLink_mission_request_message(1, 1, 1, MISSION))
    item = _expect(conn, "MISSION_ITEM")  # an old pymavlink script waits for MISSION_ITEM
    assert item.seq == 1 and abs(item.x - items[1].x / 1e7) < 1e-5 and abs(item.y - items[1].y / 1e7) < 1e-5
    conn.send(M.MAVLink_mission_ack_message(1, 1, 0, MISSION))


def test_legacy_client_uploads_float_items(vehicle, conn):
    lat, lon, _ = frames.enu_to_geodetic((1.0, 2.0, 0), *HOME)
    conn.send(M.MAVLink_mission_count_message(1, 1, 2, MISSION))
    assert _expect(conn, "MISSION_REQUEST_INT").seq == 0
    conn.send(M.MAVLink_mission_item_message(1, 1, 0, M.MAV_FRAME_GLOBAL_RELATIVE_ALT, 16, 1, 1,
                                             0, 0, 0, NAN, lat, lon, 2.0, MISSION))
    # having seen a legacy item, the vehicle asks with legacy MISSION_REQUEST (as PX4 does)
    assert _expect(conn, "MISSION_REQUEST").seq == 1
    conn.send(M.MAVLink_mission_item_message(1, 1, 1, M.MAV_FRAME_LOCAL_ENU, 16, 0, 1,
                                             0, 0, 0, NAN, 1.5, -0.25, 1.0, MISSION))
    assert _expect(conn, "MISSION_ACK").type == M.MAV_MISSION_ACCEPTED
    a, b = vehicle.server.items()
    assert abs(a.x - lat * 1e7) < 40 and abs(a.y - lon * 1e7) < 40  # float32 degrees: ~4e-6 deg
    assert (b.x, b.y) == (15000, -2500)


# --- lossy links -----------------------------------------------------------------------------

class LossyOnce:
    """A drop filter: drops the first message matching ``pred`` and counts it."""

    def __init__(self, pred: Callable[[object], bool]) -> None:
        self.pred = pred
        self.dropped = 0

    def __call__(self, msg) -> bool:
        if self.dropped == 0 and self.pred(msg):
            self.dropped += 1
            return True
        return False


def test_dropped_mission_request_is_reissued(vehicle, conn):
    vehicle.drop = LossyOnce(lambda m: m.get_type() == "MISSION_REQUEST_INT" and m.seq == 2)
    items = every_command()
    mission.upload(conn, items)
    assert vehicle.drop.dropped == 1
    assert [m.seq for m in vehicle.sent_types("MISSION_REQUEST_INT")].count(2) == 1  # the re-request
    assert vehicle.server.items() == items


def test_dropped_item_from_client_is_rerequested(vehicle, conn):
    link = conn.link
    real_send = link.send
    drop = LossyOnce(lambda m: m.get_type() == "MISSION_ITEM_INT" and m.seq == 4)
    link.send = lambda msg, peer=None: None if drop(msg) else real_send(msg, peer)
    items = every_command()
    mission.upload(conn, items)
    assert drop.dropped == 1
    assert [m.seq for m in vehicle.sent_types("MISSION_REQUEST_INT")].count(4) == 2
    assert vehicle.server.items() == items


def test_dropped_count_and_final_ack_recovered(vehicle, conn):
    link = conn.link
    real_send = link.send
    drop_count = LossyOnce(lambda m: m.get_type() == "MISSION_COUNT")
    link.send = lambda msg, peer=None: None if drop_count(msg) else real_send(msg, peer)
    vehicle.drop = LossyOnce(lambda m: m.get_type() == "MISSION_ACK")
    items = every_command()[:3]
    mission.upload(conn, items)  # COUNT resent after 0.5 s; last item resent, the vehicle re-acks
    assert drop_count.dropped == 1 and vehicle.drop.dropped == 1
    assert len(vehicle.sent_types("MISSION_ACK")) == 1  # the re-ack (the first one was dropped)
    assert vehicle.server.items() == items


def test_timeout_when_vehicle_silent():
    silent = UdpLink(bind=("127.0.0.1", 0))
    c = Connection(UdpLink(default_peer=silent.local_address), 1)
    try:
        t0 = time.monotonic()
        with pytest.raises(MissionError) as err:
            c.run(mission.MissionUpload(every_command(), timeout=1.0, retry_interval=0.05, retries=3))
        assert err.value.result is None and "no MISSION_REQUEST" in str(err.value)
        assert time.monotonic() - t0 < 1.5  # 4 COUNTs 50 ms apart
    finally:
        c.close()
        silent.close()


# --- fence, rally, clear, set current -------------------------------------------------------------

def test_empty_fence_and_rally_uploads_acked(vehicle, conn):
    items = every_command()
    mission.upload(conn, items)
    mission.upload(conn, [], FENCE)  # what QGroundControl does after every mission upload
    mission.upload(conn, [], RALLY)
    assert mission.download(conn, FENCE) == [] and mission.download(conn, RALLY) == []
    assert vehicle.server.items(MISSION) == items
    acks = vehicle.sent_types("MISSION_ACK")
    assert [(a.mission_type, a.type) for a in acks] == [(MISSION, 0), (FENCE, 0), (RALLY, 0)]


def test_fence_items_stored_apart_from_the_mission(vehicle, conn):
    lat, lon = round(HOME[0] * 1e7), round(HOME[1] * 1e7)
    circle = MissionItem(0, M.MAV_FRAME_GLOBAL_INT, M.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION, param1=20.0,
                         x=lat, y=lon, z=NAN, mission_type=FENCE)
    rally = MissionItem(0, REL, M.MAV_CMD_NAV_RALLY_POINT, x=lat + 50, y=lon, z=2.0, mission_type=RALLY)
    mission.upload(conn, [circle], FENCE)
    mission.upload(conn, [rally], RALLY)
    assert vehicle.server.items(FENCE) == [circle] and vehicle.server.items(RALLY) == [rally]
    assert vehicle.server.items(MISSION) == []
    assert mission.download(conn, FENCE) == [circle]
    # a waypoint is not a fence item
    with pytest.raises(MissionError) as err:
        mission.upload(conn, [wp(1, 1, 1)], FENCE)
    assert err.value.result == M.MAV_MISSION_UNSUPPORTED and vehicle.server.items(FENCE) == [circle]


def test_clear_all_and_set_current(vehicle, conn):
    items = every_command()
    mission.upload(conn, items)
    conn.send(M.MAVLink_mission_set_current_message(1, 1, 2))
    conn.send(M.MAVLink_mission_set_current_message(1, 1, 99))  # out of range
    text = _expect(conn, "STATUSTEXT")
    assert "99" in text.text
    assert vehicle.current == [2]
    mission.clear(conn)
    assert vehicle.server.items() == [] and vehicle.changes[-1] == (MISSION, [])
    assert mission.download(conn) == []


def test_on_changed_may_refuse_a_list():
    def on_changed(mt, items):
        if len(items) > 2:
            raise ValueError("mission is being flown")

    v = Vehicle()
    v.server.on_changed = on_changed
    c = Connection(UdpLink(default_peer=v.link.local_address), 1)
    try:
        mission.upload(c, every_command()[:2])
        with pytest.raises(MissionError, match="being flown") as err:
            mission.upload(c, every_command())
        assert err.value.result == M.MAV_MISSION_ERROR
        assert v.server.items() == every_command()[:2]
    finally:
        c.close()
        v.close()


# --- hostile input ------------------------------------------------------------------------------

def test_hostile_messages_change_nothing(vehicle, conn, caplog):
    caplog.set_level(logging.DEBUG, logger="protocol.mission")
    items = every_command()
    mission.upload(conn, items)
    n_changes = len(vehicle.changes)
    hostile = [
        # targeted at another system: must be ignored entirely
        M.MAVLink_mission_clear_all_message(7, 1, MISSION),
        M.MAVLink_mission_count_message(7, 1, 0, MISSION),
        M.MAVLink_mission_clear_all_message(1, 42, MISSION),  # another component
        # out-of-range enums and counts
        M.MAVLink_mission_count_message(1, 1, 65535, MISSION),
        M.MAVLink_mission_count_message(1, 1, 3, 200),
        M.MAVLink_mission_request_list_message(1, 1, 77),
        M.MAVLink_mission_request_int_message(1, 1, 65535, MISSION),
        M.MAVLink_mission_clear_all_message(1, 1, 99),
        M.MAVLink_mission_set_current_message(1, 1, 65535),
        # unsolicited items: NaN / inf everywhere, absurd enums
        M.MAVLink_mission_item_int_message(1, 1, 0, 255, 65535, 9, 9, NAN, NAN, NAN, NAN,
                                           -2**31, 2**31 - 1, NAN, 200),
        M.MAVLink_mission_item_message(1, 1, 65535, 3, 16, 0, 1, math.inf, NAN, 0, 0, math.inf, -math.inf, NAN, 0),
        M.MAVLink_mission_ack_message(1, 1, 250, 200),
    ]
    for msg in hostile:
        conn.send(msg)
    replies = []
    while (m := conn.recv(0.15)) is not None:
        replies.append(m)
    acks = [(a.mission_type, a.type) for a in replies if a.get_type() == "MISSION_ACK"]
    assert (MISSION, M.MAV_MISSION_NO_SPACE) in acks and (200, M.MAV_MISSION_UNSUPPORTED) in acks
    assert (MISSION, M.MAV_MISSION_INVALID_SEQUENCE) in acks  # download of item 65535
    assert not any(r.get_type() == "MISSION_REQUEST_INT" for r in replies), [str(r) for r in replies]
    # an upload with a NaN-laden item after a huge count
    conn.send(M.MAVLink_mission_count_message(1, 1, 2, MISSION))
    _expect(conn, "MISSION_REQUEST_INT", pred=lambda m: m.seq == 0)
    conn.send(M.MAVLink_mission_item_int_message(1, 1, 0, REL, 16, 0, 1, NAN, NAN, NAN, NAN, 0, 0, NAN, MISSION))
    ack = _expect(conn, "MISSION_ACK", pred=lambda m: m.mission_type == MISSION and m.type != 0)
    assert ack.type == M.MAV_MISSION_INVALID_PARAM1
    time.sleep(0.05)
    assert vehicle.server.items() == items and len(vehicle.changes) == n_changes
    assert not any(r.levelno >= logging.ERROR for r in caplog.records), [r.getMessage() for r in caplog.records]
    # and the server still works
    mission.upload(conn, items[:2])
    assert vehicle.server.items() == items[:2]


def test_check_item_never_raises_on_garbage():
    import random
    rnd = random.Random(7)
    values = [NAN, math.inf, -math.inf, 0.0, -1.0, 1e30, -1e-30, 3.0, 361.0]
    ints = [0, 1, -1, INT32_MAX, -2**31, 10**7 * 91, 123456789]
    for _ in range(3000):
        item = MissionItem(rnd.randrange(0, 70000), rnd.choice([0, 1, 2, 3, 4, 5, 6, 8, 10, 21, 255]),
                           rnd.choice([16, 19, 20, 21, 22, 93, 178, 17, 5001, 5003, 5100, 65535]),
                           rnd.randrange(0, 256), rnd.randrange(0, 256),
                           *(rnd.choice(values) for _ in range(4)), rnd.choice(ints), rnd.choice(ints),
                           rnd.choice(values), rnd.choice([0, 1, 2, 200]))
        for mt in (MISSION, FENCE, RALLY):
            p = check_item(item, None, mt, HOME if rnd.random() < 0.5 else None)
            assert p is None or isinstance(p.result, int) and p.reason


def test_mavsdk_takeoff_and_land_items_with_nan_params_are_accepted():
    """MAVSDK's VehicleAction.TAKEOFF/LAND items leave pitch, flags, abort altitude and
    precision-land mode as NaN ("not set"); PX4 accepts them, so must we."""
    from protocol.mission import MissionItem, check_item
    nan = float("nan")
    from pymavlink.dialects.v20 import common as mavlink
    F = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
    home = (43.4723, -80.5449, 330.0)
    to = MissionItem(0, F, mavlink.MAV_CMD_NAV_TAKEOFF, 0, 1, nan, nan, nan, nan, 434723000, -805449000, 1.0)
    ld = MissionItem(1, F, mavlink.MAV_CMD_NAV_LAND, 0, 1, nan, nan, nan, nan, 434723000, -805449000, 0.0)
    assert check_item(to, 0, home=home) is None and check_item(ld, 1, home=home) is None
    bad = MissionItem(0, F, mavlink.MAV_CMD_NAV_TAKEOFF, 0, 1, 200.0, nan, nan, nan, 434723000, -805449000, 1.0)
    assert check_item(bad, 0, home=home) is not None   # a pitch of 200 deg is still refused

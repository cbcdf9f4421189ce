"""Bad input against a flying vehicle: every kind is rejected with a clear answer and a
log line, no process crashes, and the flight does not change.

One real-time flight: take off, hover, then throw junk at the ground-station ports
and the sitl's DAQ port, malformed and unknown frames, NaN and out-of-range commands
and setpoints, invalid and oversized missions, NaN parameters. The vehicle must keep
hovering where it was and still obey a normal command afterwards.
"""

import math
import os
import random
import socket
import time

import pytest
from pymavlink.dialects.v20 import common as M

from gcs.launcher import Swarm, SwarmSpec
from gcs.session import VehicleSession
from protocol import mission as mp
from protocol import params as pp
from protocol.links import new_codec
from protocol.mission import MissionItem

pytestmark = pytest.mark.timeout(180)
OFFSET = 170


def wait(session, pred, timeout, what):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        session.drain()
        if pred(session.view):
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}; view={session.view}")


def hover_error(session, p0, seconds):
    """Max distance from p0 seen in telemetry over the next ``seconds``."""
    worst = 0.0
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        session.drain()
        worst = max(worst, math.dist(session.view.p, p0))
        time.sleep(0.02)
    return worst


@pytest.fixture(scope="module")
def flying(tmp_path_factory):
    log_dir = tmp_path_factory.mktemp("hostile")
    sw = Swarm(SwarmSpec(lockstep=False, port_offset=OFFSET, log_dir=str(log_dir), seed=3))
    sw.start()
    s = VehicleSession(0, sw.ports)
    try:
        assert s.connect(timeout=15)
        wait(s, lambda v: v.sensors_healthy & M.MAV_SYS_STATUS_PREARM_CHECK, 10, "healthy sensors")
        assert s.conn.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
        assert s.conn.command_long(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan,
                                   math.nan) == M.MAV_RESULT_ACCEPTED
        wait(s, lambda v: v.landed_state == M.MAV_LANDED_STATE_IN_AIR and abs(v.p[2] - 1.0) < 0.05, 15, "hover")
        time.sleep(2.0)
        s.drain()
        yield sw, s, log_dir
    finally:
        s.close()
        sw.stop()


def test_junk_and_bad_input_change_nothing(flying):
    sw, s, log_dir = flying
    p0 = s.view.p
    ports = sw.ports
    rnd = random.Random(1)
    junk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    targets = [(ports.host, ports.gcs_local(0)), (ports.host, ports.api_local(0)), (ports.host, ports.daq(0))]
    tx = new_codec(255, 190)
    good_hb = M.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(tx)
    frames = []
    for _ in range(300):
        frames.append(bytes(rnd.getrandbits(8) for _ in range(rnd.randint(1, 300))))      # noise
        b = bytearray(good_hb)
        b[rnd.randrange(len(b))] ^= 1 << rnd.randrange(8)
        frames.append(bytes(b))                                                            # bit flip / bad CRC
        frames.append(good_hb[:rnd.randint(1, len(good_hb) - 1)])                          # truncated
        frames.append(bytes([0xFD, 9, 0, 0, 0, 255, 190, 0x34, 0x12, 0x00]) + bytes(11))  # unknown msg id
    # a spoofed actuator stream on the sitl's DAQ port, from the wrong address and system id
    spoof = new_codec(1, 1)
    frames.append(M.MAVLink_hil_actuator_controls_message(0, [0.1] * 16, 128, 0).pack(spoof))
    for f in frames:
        for t in targets:
            junk.sendto(f, t)
    # NaN and out-of-range commands: refused with an ACK, never acted on
    c = s.conn
    assert c.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, math.nan) == M.MAV_RESULT_DENIED
    assert c.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 0) == M.MAV_RESULT_DENIED   # flying: no disarm
    assert c.command_long(M.MAV_CMD_DO_SET_MODE, math.nan, 4, 6) == M.MAV_RESULT_DENIED
    assert c.command_long(M.MAV_CMD_DO_SET_MODE, 1, 99, 0) == M.MAV_RESULT_UNSUPPORTED
    assert c.command_long(M.MAV_CMD_DO_CHANGE_SPEED, 1, math.inf) == M.MAV_RESULT_DENIED
    assert c.command_long(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 1e6) == M.MAV_RESULT_DENIED
    assert c.command_long(31337) == M.MAV_RESULT_UNSUPPORTED
    # setpoints with NaN / absurd values: ignored (Offboard needs a valid stream, so it is refused too)
    for x in (math.nan, math.inf, 1e9):
        c.send(M.MAVLink_set_position_target_local_ned_message(
            0, 1, 1, M.MAV_FRAME_LOCAL_NED, 0b110111111000, x, 0, -1, 0, 0, 0, 0, 0, 0, 0, 0))
    assert c.command_long(M.MAV_CMD_DO_SET_MODE, 1, 6, 0) == M.MAV_RESULT_DENIED
    # invalid missions: refused with the right MAV_MISSION_RESULT; the stored mission unchanged
    before = mp.download(c)
    bad = [MissionItem(0, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_CMD_NAV_WAYPOINT, 0, 1, 0, 0, 0, 0,
                       int(95 * 1e7), 0, 1.0)]
    with pytest.raises(mp.MissionError) as e:
        mp.upload(c, bad)
    assert "INVALID" in e.value.result_name
    c.send(M.MAVLink_mission_count_message(1, 1, 60000, 0))
    ack = c.wait_for(lambda m: m.get_type() == "MISSION_ACK", timeout=3)
    assert ack is not None and ack.type == M.MAV_MISSION_NO_SPACE
    assert mp.download(c) == before
    # NaN parameter: refused, value unchanged
    old = pp.get(c, "MPC_XY_CRUISE")
    with pytest.raises(pp.ParamError):
        pp.set(c, "MPC_XY_CRUISE", math.nan)
    assert pp.get(c, "MPC_XY_CRUISE") == old
    # ...and the vehicle is still hovering where it was, both processes alive
    assert hover_error(s, p0, 3.0) < 0.1
    assert sw.dead() == []
    s.drain()
    assert s.view.armed and s.view.landed_state == M.MAV_LANDED_STATE_IN_AIR
    # it still obeys: land
    assert c.command_long(M.MAV_CMD_NAV_LAND) == M.MAV_RESULT_ACCEPTED
    wait(s, lambda v: not v.armed and v.landed_state == M.MAV_LANDED_STATE_ON_GROUND, 20, "landing")
    # the rejections were logged with their reasons
    text = open(os.path.join(log_dir, "onboard1.stderr")).read()
    assert "rejected" in text and "SET_POSITION_TARGET_LOCAL_NED rejected" in text
    assert "x is not finite" in text or "x=" in text

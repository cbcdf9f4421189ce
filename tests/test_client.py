"""protocol.client.Connection over real UDP: heartbeats, filtering, commands and acks,
and pumping without threads (the lockstep ground station's way)."""

from __future__ import annotations

import math
import select
import threading
import time
from typing import Callable, Optional

import pytest
from pymavlink.dialects.v20 import common as M

from gcs.missions import load_default
from protocol import mission, params
from protocol.client import CommandTimeout, CommandTransaction, Connection
from protocol.links import UdpLink
from protocol.mission import MissionServer
from protocol.params import ParamServer, ParamStore

ARM = M.MAV_CMD_COMPONENT_ARM_DISARM


class Responder:
    """A tiny vehicle: heartbeats on demand and a scripted COMMAND_ACK policy.

    ``policy(msg, n)`` returns the list of COMMAND_ACK (result, progress) tuples to send
    for the n-th (0-based) command received, or None for "stay silent".
    """

    def __init__(self, sysid: int = 1, policy: Optional[Callable] = None, threaded: bool = True) -> None:
        self.link = UdpLink(bind=("127.0.0.1", 0), source_system=sysid, source_component=1)
        self.policy = policy or (lambda msg, n: [(M.MAV_RESULT_ACCEPTED, 0)])
        self.commands: list = []
        self.heartbeats: list = []
        self.extra: Optional[Callable] = None  # more handlers (mission server...)
        self._stop = threading.Event()
        self._thread = None
        if threaded:
            self._thread = threading.Thread(target=self._run, daemon=True)
            self._thread.start()

    def heartbeat(self, peer=None) -> None:
        self.link.send(M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, 0, 0,
                                                   M.MAV_STATE_STANDBY, 3), peer)

    def step(self) -> None:
        for msg, peer in self.link.recv():
            t = msg.get_type()
            if t == "HEARTBEAT":
                self.heartbeats.append(msg)
            elif t in ("COMMAND_LONG", "COMMAND_INT"):
                n = len(self.commands)
                self.commands.append(msg)
                for result, progress in self.policy(msg, n) or []:
                    self.link.send(M.MAVLink_command_ack_message(msg.command, result, progress, 0,
                                                                 msg.get_srcSystem(), msg.get_srcComponent()), peer)
            elif self.extra is not None:
                self.extra(msg, peer)

    def _run(self) -> None:
        while not self._stop.is_set():
            select.select([self.link.fileno()], [], [], 0.005)
            self.step()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(1.0)
        self.link.close()


@pytest.fixture
def responder():
    r = Responder()
    yield r
    r.close()


@pytest.fixture
def conn(responder):
    c = Connection(UdpLink(default_peer=responder.link.local_address), target_system=1)
    yield c
    c.close()


def test_heartbeat_exchange_learns_the_vehicle(responder, conn):
    conn.heartbeat()
    deadline = time.monotonic() + 1.0
    while not responder.heartbeats and time.monotonic() < deadline:
        time.sleep(0.005)
    hb = responder.heartbeats[0]
    assert hb.type == M.MAV_TYPE_GCS and hb.get_srcSystem() == 255 and hb.get_srcComponent() == 190
    assert not conn.is_alive()
    responder.heartbeat()  # to every peer the vehicle link has learned: our client
    msg = conn.wait_heartbeat(1.0)
    assert msg is not None and msg.autopilot == M.MAV_AUTOPILOT_PX4
    assert conn.is_alive() and conn.latest["HEARTBEAT"] is msg
    assert conn.peer == responder.link.local_address


def test_other_systems_are_filtered(responder, conn):
    other = Responder(sysid=2, threaded=False)
    try:
        conn.heartbeat()
        time.sleep(0.02)
        # system 2 writes to our client's port directly
        other.link.send(M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR, 12, 0, 0, 3, 3),
                        conn.link.local_address)
        assert conn.recv(0.1) is None
        assert "HEARTBEAT" not in conn.latest and conn.dropped_other_systems == 1
        responder.heartbeat()
        assert conn.recv(0.5).get_srcSystem() == 1
    finally:
        other.close()


def test_wait_for_predicate_and_timeout(responder, conn):
    conn.heartbeat()
    time.sleep(0.02)
    responder.link.send(M.MAVLink_statustext_message(M.MAV_SEVERITY_INFO, b"hello"))
    responder.heartbeat()
    hb = conn.wait_for(lambda m: m.get_type() == "HEARTBEAT", 1.0)
    assert hb is not None
    assert "STATUSTEXT" in conn.latest  # consumed by wait_for, but kept as latest
    t0 = time.monotonic()
    assert conn.wait_for(("ATTITUDE", "GPS_RAW_INT"), 0.1) is None
    assert 0.09 < time.monotonic() - t0 < 0.5


def test_command_long_accepted(responder, conn):
    assert conn.command_long(ARM, 1.0, 21196.0) == M.MAV_RESULT_ACCEPTED
    (cmd,) = responder.commands
    assert cmd.get_type() == "COMMAND_LONG" and cmd.command == ARM
    assert (cmd.param1, cmd.param2, cmd.param7) == (1.0, 21196.0, 0.0)
    assert cmd.target_system == 1 and cmd.target_component == 1 and cmd.confirmation == 0


def test_command_result_is_returned_not_raised(responder, conn):
    responder.policy = lambda msg, n: [(M.MAV_RESULT_DENIED, 0)]
    assert conn.command_long(ARM, 1.0) == M.MAV_RESULT_DENIED


def test_command_resent_until_acked(responder, conn):
    responder.policy = lambda msg, n: None if n < 2 else [(M.MAV_RESULT_ACCEPTED, 0)]
    assert conn.command_long(ARM, 1.0, timeout=0.05, retries=4) == M.MAV_RESULT_ACCEPTED
    assert [c.confirmation for c in responder.commands] == [0, 1, 2]  # the spec's resend counter


def test_command_in_progress_then_final(responder, conn):
    def policy(msg, n):
        def later():
            time.sleep(0.15)
            responder.link.send(M.MAVLink_command_ack_message(msg.command, M.MAV_RESULT_ACCEPTED, 100, 0,
                                                              255, 190))
        threading.Thread(target=later, daemon=True).start()
        return [(M.MAV_RESULT_IN_PROGRESS, 10), (M.MAV_RESULT_IN_PROGRESS, 50)]

    responder.policy = policy
    tx = CommandTransaction(M.MAV_CMD_PREFLIGHT_CALIBRATION, [1.0], timeout=0.05, retries=4)
    assert conn.run(tx) == M.MAV_RESULT_ACCEPTED
    assert tx.progress == 50
    assert len(responder.commands) == 1  # IN_PROGRESS stopped the resending (3 timeouts passed)


def test_command_timeout_names_the_command():
    silent = Responder(policy=lambda msg, n: None)
    c = Connection(UdpLink(default_peer=silent.link.local_address), 1)
    try:
        t0 = time.monotonic()
        with pytest.raises(CommandTimeout) as err:
            c.command_long(ARM, 1.0, timeout=0.05, retries=3)
        assert "MAV_CMD_COMPONENT_ARM_DISARM" in str(err.value) and "4 attempts" in str(err.value)
        assert 0.15 < time.monotonic() - t0 < 1.0
        assert len(silent.commands) == 4
    finally:
        c.close()
        silent.close()


def test_command_int_carries_integer_position(responder, conn):
    lat, lon = 434723000, -805449000
    r = conn.command_int(M.MAV_CMD_DO_REPOSITION, -1.0, 0, 0, math.nan, lat, lon, 12.5,
                         frame=M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
    assert r == M.MAV_RESULT_ACCEPTED
    (cmd,) = responder.commands
    assert cmd.get_type() == "COMMAND_INT" and (cmd.x, cmd.y, cmd.z) == (lat, lon, 12.5)
    assert cmd.frame == M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT and math.isnan(cmd.param4)


def test_acks_for_others_are_ignored(responder, conn):
    # the vehicle acks the right command to another GCS (sysid 42), then to us
    responder.policy = lambda msg, n: None
    conn.heartbeat()
    time.sleep(0.02)
    tx = conn.start_command_long(ARM, 1.0, timeout=0.5, retries=0)
    peer = conn.link.local_address
    responder.link.send(M.MAVLink_command_ack_message(ARM, M.MAV_RESULT_DENIED, 0, 0, 42, 190), peer)
    responder.link.send(M.MAVLink_command_ack_message(M.MAV_CMD_NAV_LAND, M.MAV_RESULT_DENIED, 0, 0, 255, 190), peer)
    time.sleep(0.05)
    conn.pump()
    assert not tx.done  # neither the foreign ack nor another command's ack ended it
    responder.link.send(M.MAVLink_command_ack_message(ARM, M.MAV_RESULT_ACCEPTED, 0, 0, 255, 190), peer)
    deadline = time.monotonic() + 1.0
    while not tx.done and time.monotonic() < deadline:
        conn.recv(0.01)
    assert tx.done and tx.result == M.MAV_RESULT_ACCEPTED


def test_pumped_without_threads_on_a_simulated_clock():
    """The lockstep ground station: one thread, one tick at a time, retries on sim time."""
    sim_t = [0.0]
    vehicle = Responder(threaded=False)
    store = ParamStore()
    store.add("MIS_TAKEOFF_ALT", params.REAL32, 2.5)
    vsend = lambda m, p: vehicle.link.send(m, p)  # noqa: E731
    ms = MissionServer(vsend, 1, now=lambda: sim_t[0])
    ps = ParamServer(store, vsend, 1)
    vehicle.extra = lambda m, p: ms.handle(m, p) or ps.handle(m, p)
    c = Connection(UdpLink(default_peer=vehicle.link.local_address), 1, now=lambda: sim_t[0])
    try:
        # the first command is "lost": the vehicle ignores it
        vehicle.policy = lambda msg, n: None if n == 0 else [(M.MAV_RESULT_ACCEPTED, 0)]
        cmd = c.start_command_long(ARM, 1.0, timeout=0.5, retries=4)
        up = c.start(mission.MissionUpload(load_default().mission))
        ticks = 0
        while not (cmd.done and up.done):
            ticks += 1
            assert ticks < 500, "lockstep exchange did not finish"
            sim_t[0] += 0.005  # one 200 Hz frame
            time.sleep(0.0005)  # let loopback UDP deliver
            vehicle.step()
            ms.poll()
            c.pump()
        assert cmd.result == M.MAV_RESULT_ACCEPTED and up.error is None
        assert [x.confirmation for x in vehicle.commands] == [0, 1]
        assert 0.5 <= sim_t[0] < 1.0  # the resend came after 0.5 s of *simulated* time
        assert ms.items() == load_default().mission
        tx = c.start(params.ParamSet("MIS_TAKEOFF_ALT", 1.5, params.REAL32))
        while not tx.done:
            sim_t[0] += 0.005
            time.sleep(0.0005)
            vehicle.step()
            ps.poll()
            c.pump()
        assert tx.result == 1.5 and store["MIS_TAKEOFF_ALT"] == 1.5
    finally:
        c.close()
        vehicle.close()


def test_run_has_a_wall_clock_safety_net():
    """A frozen ``now`` never times a transaction out; run() still returns."""
    silent = Responder(policy=lambda msg, n: None)
    c = Connection(UdpLink(default_peer=silent.link.local_address), 1, now=lambda: 0.0)
    try:
        t0 = time.monotonic()
        with pytest.raises(TimeoutError):
            c.run(CommandTransaction(ARM, [1.0]), wall_timeout=0.2)
        assert time.monotonic() - t0 < 0.6
    finally:
        c.close()
        silent.close()

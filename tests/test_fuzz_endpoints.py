"""Hostile input against every endpoint (bench/fuzz_endpoints.py, docs/security.md).

In process, with hypothesis strategies built from the dialect's field types (failures
shrink to one message): the links never raise on any bytes; the vehicle's endpoint, fed
any message made invalid for a disarmed vehicle (``constrain_for_vehicle``), changes no
state; any message at all does not raise; the DAQ decoding plus the frame guard never hand
the pipeline an absurd frame; the sitl's DAQ handling never lets absurd or foreign frames
steer the plant; the ground station's view and status rows survive any telemetry.

Regressions for what the fuzzer found (each fixed in the code under test): a cut frame
swallowing the next datagram; unknown message ids counted as malformed; one far-future or
absurd DAQ frame freezing the vehicle; SET_MESSAGE_INTERVAL stopping the HEARTBEAT; gain
parameters accepting 1e30; a spoofed sender taking over the sitl's DAQ link; absurd finite
PWM driving the plant.

Through real processes: a few thousand frames per endpoint with the seeded generator --
no crash, no state change, heartbeats never stop (the bench script runs >= 100k).
"""

import os
import sys
import time

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as M

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "bench"))
import fuzz_endpoints as fz  # noqa: E402

from protocol.daq import DAQ_FAST_CODEC, SensorFrameAssembler, decode_sensor_datagram, encode_sensor_frame  # noqa: E402
from protocol.links import Link, UdpLink, new_codec  # noqa: E402
from protocol.telemetry_codec import TELEMETRY_FAST_CODEC  # noqa: E402

pytestmark = pytest.mark.timeout(120)
message_strategy, any_message = fz.strategies()
FAST = settings(max_examples=150, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture,
                                       HealthCheck.data_too_large])
PEER = ("127.0.0.1", 9)


def packed(cls, values, src=(255, 190), seq=0):
    try:
        msg = fz.build(cls, values)
    except Exception:      # pymavlink refuses the value at construction: nothing to send
        return None
    return fz.pack(msg, src, seq)


# --- links ----------------------------------------------------------------------------------

@FAST
@given(st.lists(st.one_of(st.binary(max_size=400),
                          any_message.map(lambda cm: packed(*cm) or b"")), max_size=6))
def test_links_never_raise_on_any_bytes(datagrams):
    udp = UdpLink(bind=("127.0.0.1", 0), fast=TELEMETRY_FAST_CODEC)
    daq = UdpLink(bind=("127.0.0.1", 0), fast=DAQ_FAST_CODEC)
    stream = Link()            # the byte-stream (serial) parser, without a device
    try:
        for d in datagrams:
            for link in (udp, daq, stream):
                for m in link.parse(d, PEER):
                    assert m.get_msgId() >= 0
        stream.parse(b"".join(datagrams), PEER)
    finally:
        udp.close()
        daq.close()


def test_a_cut_frame_does_not_swallow_the_next_datagram():
    """Found by the fuzzer: a truncated frame stayed in the peer's parser and ate the start
    of the next datagram, so the valid HEARTBEAT after junk was lost."""
    link = UdpLink(bind=("127.0.0.1", 0), fast=TELEMETRY_FAST_CODEC)
    hb = M.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3).pack(new_codec(1, 1))
    try:
        assert link.parse(hb[:7], PEER) == []
        (m,) = link.parse(hb, PEER)
        assert m.get_type() == "HEARTBEAT" and link.stats.bad_frames == 1
        # unknown ids are counted as such (pymavlink reports them with id -2)
        link.parse(bytes((0xFD, 1, 0, 0, 0, 1, 1, 0x56, 0x34, 0x12, 0, 0, 0)), PEER)
        assert link.stats.unknown_messages == 1 and link.stats.bad_frames == 1
    finally:
        link.close()
    # a byte stream may split a frame anywhere: there it continues
    stream = Link()
    assert stream.parse(hb[:7], ("serial", "x")) == [] and len(stream.parse(hb[7:], ("serial", "x"))) == 1


# --- the vehicle's endpoint, in process ---------------------------------------------------------

@pytest.fixture(scope="module")
def vehicle():
    """An onboard process's wiring (its sockets bound at a private port offset, its loop
    not running), fed realistic sensor frames until healthy, with a 3-item mission."""
    from onboard.main import OnboardProcess, build_parser
    from protocol.mission import MissionItem
    proc = OnboardProcess(build_parser().parse_args(["--sysid", "1", "--port-offset", "460"]))
    frame = fz._daq_frames(0)
    t = [0]

    def step(n=1):
        for _ in range(n):
            t[0] += 5000
            if proc.pipeline.on_frame(frame(t[0])) is not None:
                proc.endpoint.after_frame(proc.pipeline.record)
    step(200)
    assert proc.pipeline.commander.sensors_ok
    items = [MissionItem(k, M.MAV_FRAME_LOCAL_ENU, M.MAV_CMD_NAV_WAYPOINT, 0, 1, 0, 0.2, 0, 0,
                         int(x * 1e4), 0, 1.0) for k, x in enumerate((0.0, 1.0, 2.0))]
    proc.endpoint.mission_server.set_items(items)
    yield proc, step
    for link in proc.endpoint.links + [proc.daq]:
        link.close()


def vehicle_state(proc):
    c, e, ms = proc.pipeline.commander, proc.endpoint, proc.endpoint.mission_server
    return (c.armed, c.mode, proc.pipeline.nav.task, dict(e.rates_hz), proc.vparams.snapshot(),
            [ms.items(k) for k in (0, 1, 2)], proc.pipeline.nav._speed)


def feed(proc, buf):
    link = proc.endpoint.links[1]
    for m in link.parse(buf, PEER):
        proc.endpoint.handle(link, m, PEER)


@FAST
@given(any_message, st.randoms(use_true_random=False), st.integers(0, 255))
def test_invalid_messages_change_nothing_on_the_vehicle(vehicle, cm, rnd, seq):
    proc, step = vehicle
    cls, values = cm
    ptypes = {n: (M.MAV_PARAM_TYPE_REAL32 if isinstance(v, float) else M.MAV_PARAM_TYPE_INT32)
              for n, v in proc.vparams.store.values().items()}
    values = fz.constrain_for_vehicle(cls, dict(values), rnd, 3, ptypes)
    buf = packed(cls, values, seq=seq)
    if buf is None:
        return
    before = vehicle_state(proc)
    feed(proc, buf)
    step(2)
    for ps in (proc.endpoint.mission_server, proc.endpoint.param_server):
        ps.poll()
    assert vehicle_state(proc) == before


@FAST
@given(any_message, st.sampled_from([(255, 190), (1, 1), (0, 0), (42, 7)]))
def test_any_message_at_all_does_not_raise(vehicle, cm, src):
    proc, step = vehicle
    buf = packed(*cm, src=src)
    if buf is not None:
        feed(proc, buf)
        step(1)
        proc.endpoint.mission_server.poll()
        proc.endpoint.param_server.poll()
    # whatever a valid message did (arm, a mode...), put the vehicle back on the ground, disarmed
    c = proc.pipeline.commander
    if c.armed:
        c._disarm("test reset")


def test_heartbeat_interval_cannot_be_changed(vehicle):
    """Found by the fuzzer: SET_MESSAGE_INTERVAL(HEARTBEAT, -1 or 1e30) stopped the heartbeats."""
    from onboard.commands import handle_command
    proc, _ = vehicle
    for interval in (-1.0, 1e30, 0.5, 0.0):
        out = handle_command(proc.endpoint.ctx, M.MAV_CMD_SET_MESSAGE_INTERVAL, [0.0, interval, 0, 0, 0, 0, 0])
        assert out.result == M.MAV_RESULT_DENIED and "HEARTBEAT" in out.reason
    assert proc.endpoint.rates_hz[M.MAVLINK_MSG_ID_HEARTBEAT] == 1.0
    out = handle_command(proc.endpoint.ctx, M.MAV_CMD_SET_MESSAGE_INTERVAL,
                         [float(M.MAVLINK_MSG_ID_ATTITUDE), 1e5, 0, 0, 0, 0, 0])
    assert out.result == M.MAV_RESULT_ACCEPTED        # other streams: as before
    proc.endpoint.set_interval(M.MAVLINK_MSG_ID_ATTITUDE, 0)


def test_gain_parameters_are_bounded():
    """Found by the fuzzer: PARAM_SET of BL_POS_KP (and every controller gain) to 1e30 was accepted."""
    from onboard.parameters import VehicleParameters, gain_limit
    from protocol.params import ParamRejected
    vp = VehicleParameters()
    kp = vp.store.param("BL_POS_KP")
    assert kp.max == gain_limit(kp.default) and kp.min == -kp.max
    for bad in (1e30, -1e30, 3.4e38):
        with pytest.raises(ParamRejected):
            vp.store.set("BL_POS_KP", bad)
    vp.store.set("BL_POS_KP", 2 * kp.default)          # tuning still works
    assert all(vp.store.param(p).max is not None for p in vp._gain_params)


# --- the DAQ link -------------------------------------------------------------------------------

DAQ_MSG = st.sampled_from(fz.DAQ_CLASSES[:4]).flatmap(message_strategy)


@FAST
@given(st.lists(DAQ_MSG, min_size=1, max_size=4))
def test_daq_decoding_and_guard_pass_only_plausible_frames(msgs):
    from onboard.frame_guard import ACCEL_MAX_MPS2, GYRO_MAX_RADPS, MAG_MAX_GAUSS, MAX_STEP_US, FrameGuard
    sample = fz._daq_frames(1)
    guard, asm = FrameGuard(), SensorFrameAssembler()
    link = UdpLink(bind=("127.0.0.1", 0), fast=DAQ_FAST_CODEC)
    codec = new_codec(1, 200)
    t = 1_000_000
    try:
        for k in range(3):
            assert guard.accept(decode_sensor_datagram(encode_sensor_frame(codec, sample(t + k * 5000))))
        t_last = guard.last_usec
        junk = b"".join(b for b in (packed(c, v, src=(1, 200)) for c, v in msgs) if b)
        frames = [decode_sensor_datagram(junk)] if junk else []
        frames = [f for f in frames if f is not None] or [
            f for f in (asm.add(m) for m in link.parse(junk, PEER)) if f is not None]
        for f in frames:
            if guard.accept(f):
                assert all(abs(x) <= ACCEL_MAX_MPS2 for x in f.accel)
                assert all(abs(x) <= GYRO_MAX_RADPS for x in f.gyro)
                assert all(abs(x) <= MAG_MAX_GAUSS for x in f.mag)
                assert f.time_usec - t_last <= MAX_STEP_US
        # the next real frame is always accepted
        assert guard.accept(decode_sensor_datagram(encode_sensor_frame(codec, sample(guard.last_usec + 5000))))
    finally:
        link.close()


def test_one_absurd_daq_frame_does_not_freeze_the_vehicle():
    """Found by the fuzzer: a HIL_SENSOR stamped weeks ahead (or with accel 1e30) went into
    the pipeline, which then ignored every real frame as older."""
    from onboard.frame_guard import FrameGuard
    sample = fz._daq_frames(2)
    g = FrameGuard()
    assert g.accept(sample(5000))
    far = sample(5000 + 4 * 10**12)
    assert not g.accept(far) and g.rejected_time == 1
    assert g.accept(sample(10000))                       # the real stream goes on
    bad = sample(15000)
    bad.accel = (7.7e29, 0.0, 9.8)
    assert not g.accept(bad) and g.rejected_values == 1
    mocap = sample(20000)
    mocap.mocap_p = (1e30, 0.0, 0.0)
    assert g.accept(mocap) and not mocap.mocap_valid     # only its motion capture is dropped
    # a DAQ that really jumped ahead (paused, resumed) is followed from its second frame on
    assert not g.accept(sample(20000 + 5_000_000))
    assert g.accept(sample(20000 + 5_005_000)) and g.last_usec == 20000 + 5_005_000


# --- the sitl's DAQ side, in process --------------------------------------------------------------

class QueueLink(UdpLink):
    """A bound UDP link whose received datagrams are injected by the test."""

    def __init__(self):
        super().__init__(bind=("127.0.0.1", 0), fast=DAQ_FAST_CODEC, learn_peers=False)
        self.inbox = []

    def recv_raw(self):
        out, self.inbox = self.inbox, []
        return out


def make_host(plant_type="quad"):
    from sitl.fixedwing import FixedWingFleet, FixedWingParams
    from sitl.host import SimVehicle, SitlHost
    from sitl.qball import QballParams, QballPlant
    from sitl.sensors import SensorSpec, SensorSuite
    plant = QballPlant([QballParams()]) if plant_type == "quad" else FixedWingFleet([FixedWingParams()])
    link = QueueLink()
    v = SimVehicle(0, link, SensorSuite(SensorSpec(), 0, 0))
    host = SitlHost(plant, [v], lockstep=False)
    onboard = ("127.0.0.1", 40001)
    link.inbox.append((M.MAVLink_heartbeat_message(2, 12, 0, 0, 0, 3).pack(new_codec(1, 1)), onboard))
    host._on_daq(v)
    assert link.peers == [onboard]
    return host, v, onboard


def act(pwm, t=0, src=(1, 1)):
    return M.MAVLink_hil_actuator_controls_message(t, list(pwm) + [0.0] * (16 - len(pwm)), 128, 0).pack(new_codec(*src))


@FAST
@given(message_strategy(M.MAVLink_hil_actuator_controls_message), st.randoms(use_true_random=False),
       st.sampled_from(["absurd", "wrong_sysid", "spoofer"]))
def test_sitl_ignores_absurd_and_foreign_actuator_frames(cm, rnd, how):
    host, v, onboard = make_host()
    cls, values = cm
    if how == "absurd":
        values = fz.constrain_for_sitl(cls, dict(values), rnd)
        values["controls"] = [x if not -1.0 <= x <= 1.0 else 5.0 for x in values["controls"][:4]] \
            + list(values["controls"][4:])
    buf = packed(cls, values, src=(2, 1) if how == "wrong_sysid" else (1, 1))
    try:
        if buf is None:
            return
        v.link.inbox.append((buf, ("127.0.0.1", 40002) if how == "spoofer" else onboard))
        host._on_daq(v)
        assert v.pwm == (0.0, 0.0, 0.0, 0.0) and v.link.peers == [onboard]
    finally:
        v.link.close()


def test_sitl_daq_link_cannot_be_taken_from_a_live_vehicle():
    """Found by the fuzzer: any valid frame with the vehicle's system id from another address
    re-bound the DAQ link (a full-thrust spoof moved the plant 43 m)."""
    from sitl.host import REBIND_S
    host, v, onboard = make_host()
    spoofer = ("127.0.0.1", 40002)
    v.link.inbox += [(act([0.0] * 4), onboard), (act([0.1] * 4), spoofer)]
    host._on_daq(v)
    assert v.pwm == (0.0, 0.0, 0.0, 0.0) and v.link.peers == [onboard] and v.rejected == 1
    # a restarted onboard process (new address) takes over once the old one is silent
    host._heard[0] = time.monotonic() - REBIND_S - 0.1
    v.link.inbox.append((act([0.02] * 4), spoofer))
    host._on_daq(v)
    assert v.link.peers == [spoofer] and v.pwm == (pytest.approx(0.02),) * 4
    v.link.close()


def test_sitl_rejects_absurd_finite_pwm_but_not_fixed_wing_commands():
    host, v, onboard = make_host()
    v.link.inbox.append((act([1e30, 0.05, 0.05, 0.05]), onboard))
    host._on_daq(v)
    assert v.pwm == (0.0, 0.0, 0.0, 0.0) and v.rejected == 1
    v.link.close()
    host, v, onboard = make_host("fixedwing")
    v.link.inbox.append((act([25.0, 0.1, 100.0, 0.0]), onboard))     # airspeed, turn rate, altitude
    host._on_daq(v)
    assert v.pwm[0] == 25.0 and v.pwm[2] == 100.0
    v.link.close()


# --- the ground station's view --------------------------------------------------------------------

@FAST
@given(st.lists(any_message, min_size=1, max_size=5), st.sampled_from([(1, 1), (1, 0), (2, 1)]))
def test_ground_station_view_survives_any_telemetry(msgs, src):
    from gcs.session import VehicleView
    from gcs.swarmops import status_rows
    from protocol.client import CommandTransaction, Connection
    link = UdpLink(bind=("127.0.0.1", 0), fast=TELEMETRY_FAST_CODEC)
    conn = Connection(link, 1)
    view = VehicleView(1)
    conn.start(CommandTransaction(M.MAV_CMD_COMPONENT_ARM_DISARM, [1.0]))   # acks get fuzzed too
    try:
        for cls, values in msgs:
            buf = packed(cls, values, src=src)
            if buf is None:
                continue
            for m in link.parse(buf, PEER):
                if m.get_srcSystem() == 1:
                    view.apply(m)
                    for tx in conn.transactions:
                        tx.feed(m)
                        tx.poll(conn.now())

        class S:                 # what status_rows reads of a session
            sysid = 1
        S.view, S.conn = view, conn
        assert len(status_rows([S], None)) == 1
        _ = view.mode, view.tracking_error, view.on_ground
    finally:
        link.close()


# --- through real processes ---------------------------------------------------------------------------

@pytest.mark.parametrize("endpoint", list(fz.ENDPOINTS))
def test_live_endpoint_survives_fuzzing(endpoint, tmp_path):
    frames = 3000
    (rep,) = fz.run([endpoint], frames=frames, seed=11, base_offset=470, rate=4000.0, workdir=str(tmp_path))
    print(f"{rep.endpoint}: {rep.frames} frames, crashes {rep.crashes}, problems {rep.problems}, "
          f"heartbeat max gap {rep.heartbeat_max_gap_s} s, rejections {rep.rejections}")
    assert rep.frames == frames and sum(rep.kinds.values()) >= frames
    assert not rep.crashes, rep.crashes
    assert not rep.problems, rep.problems
    assert rep.heartbeats >= 2 and rep.heartbeat_max_gap_s is not None

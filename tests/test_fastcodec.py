"""The fast DAQ codec must be byte-identical to pymavlink, both ways."""

import math

import numpy as np

from pymavlink.dialects.v20 import common as mavlink

from protocol.daq import (DAQ_FAST_CODEC, ActuatorFrame, SensorFrame, SensorFrameAssembler,
                          actuator_message, encode_actuator, encode_sensor_frame, sensor_messages)
from protocol.fastcodec import split_fast
from protocol.links import new_codec


def sample_frame():
    return SensorFrame(time_usec=123456789, accel=(0.1, -0.2, 9.8), gyro=(0.01, 0.0, -0.03),
                    mag=(0.2, 0.0, -0.4), sonar_m=1.23, sonar_valid=True,
                    mocap_p=(1.0, 2.0, 3.0), mocap_euler=(0.1, -0.2, 0.3), mocap_valid=True)


ACTS = [ActuatorFrame(5000, (0.03, 0.0, 0.1, 0.0286), True), ActuatorFrame(0, (0.0, 0.0, 0.0, 0.0), False)]


def sample_messages():
    f = sample_frame()
    return sensor_messages(f) + [actuator_message(ActuatorFrame(5000, (0.03, 0.0, 0.1, 0.0286), True)),
                                 actuator_message(ActuatorFrame(0, (0.0, 0.0, 0.0, 0.0), False))]


def test_pack_is_byte_identical_to_pymavlink():
    a, b = new_codec(7, 1), new_codec(7, 1)
    for seq in (0, 1, 200, 255):
        a.seq = b.seq = seq
        for m in sample_messages():
            assert DAQ_FAST_CODEC.pack(a, m) == m.pack(b)
            b.seq = (b.seq + 1) % 256
        assert a.seq == b.seq


def test_direct_frame_encoders_match_message_objects():
    a, b = new_codec(4, 200), new_codec(4, 200)
    f = sample_frame()
    for valid in (True, False):
        f.mocap_valid = f.sonar_valid = valid
        ref = b"".join(DAQ_FAST_CODEC.pack(b, m) for m in sensor_messages(f))
        assert encode_sensor_frame(a, f) == ref
    for act in ACTS:
        assert encode_actuator(a, act) == DAQ_FAST_CODEC.pack(b, actuator_message(act))


def test_fast_decode_round_trip_through_the_assembler():
    f = sample_frame()
    recs, rest = split_fast(DAQ_FAST_CODEC, encode_sensor_frame(new_codec(1, 200), f))
    assert rest == b"" and [r.get_type() for r in recs] == ["DISTANCE_SENSOR", "ATT_POS_MOCAP", "HIL_SENSOR"]
    asm = SensorFrameAssembler()
    out = [asm.add(r) for r in recs][-1]
    assert out.time_usec == f.time_usec and out.sonar_valid and out.mocap_valid
    assert all(math.isclose(x, y, abs_tol=1e-6) for x, y in zip(out.accel + out.gyro + out.mag,
                                                                f.accel + f.gyro + f.mag))
    assert all(math.isclose(x, y, abs_tol=1e-6) for x, y in zip(out.mocap_euler, f.mocap_euler))
    assert out.mocap_p == f.mocap_p and abs(out.sonar_m - f.sonar_m) < 0.005

def test_decode_matches_pymavlink_and_rejects_bad_crc():
    tx = new_codec(3, 1)
    for m in sample_messages():
        buf = m.pack(tx)
        ref = new_codec(9, 1).parse_buffer(buf)[0]
        got, end = DAQ_FAST_CODEC.decode_one(buf, 0)
        assert isinstance(got, tuple)  # a light record, not a pymavlink object
        assert end == len(buf)
        assert got.get_type() == ref.get_type()
        assert got.get_srcSystem() == 3 and got.get_seq() == ref.get_seq()
        for name in ref.get_fieldnames():
            assert nan_equal(getattr(got, name), getattr(ref, name)), name
        bad = bytearray(buf)
        bad[12] ^= 0x40
        assert DAQ_FAST_CODEC.decode_one(bytes(bad), 0) is None


def test_unknown_and_signed_frames_fall_back():
    tx = new_codec(3, 1)
    hb = mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3).pack(tx)
    assert DAQ_FAST_CODEC.decode_one(hb, 0) is None


def nan_equal(a, b):
    if isinstance(a, (list, tuple)):
        return all(nan_equal(x, y) for x, y in zip(a, b)) and len(a) == len(b)
    return (isinstance(a, float) and math.isnan(a) and math.isnan(b)) or a == b


def test_fast_path_is_taken_for_messages_with_an_id_field():
    """HIL_SENSOR and DISTANCE_SENSOR have a payload field called ``id``: dispatch must use the
    message id, not that attribute (both must go through the fast packer)."""
    calls = []
    saved = {}
    for lay in DAQ_FAST_CODEC.layouts.values():
        saved[lay] = lay.payload
        lay.payload = (lambda orig, name: lambda v: calls.append(name) or orig(v))(lay.payload, lay.cls.msgname)
    try:
        for m in sample_messages():
            DAQ_FAST_CODEC.pack(new_codec(1, 1), m)
    finally:
        for lay, orig in saved.items():
            lay.payload = orig
    assert calls.count("HIL_SENSOR") == 1 and calls.count("DISTANCE_SENSOR") == 1


def test_datagram_fast_paths_agree_with_the_generic_parser():
    from protocol.daq import decode_actuator_datagram, decode_sensor_datagram
    f = sample_frame()
    for valid in (True, False):
        f.mocap_valid = f.sonar_valid = valid
        buf = encode_sensor_frame(new_codec(2, 200), f)
        fast = decode_sensor_datagram(buf, sysid=2)
        asm = SensorFrameAssembler()
        slow = [asm.add(m) for m in new_codec(1, 1).parse_buffer(buf)][-1]
        assert fast == slow
        assert decode_sensor_datagram(buf, sysid=3) is None          # another vehicle's frame
        bad = bytearray(buf)
        bad[-5] ^= 0x10
        assert decode_sensor_datagram(bytes(bad)) is None            # bad CRC
        assert decode_sensor_datagram(buf[:-1]) is None              # truncated
        assert decode_sensor_datagram(buf + buf[:3]) is None         # trailing bytes
    for act in ACTS:
        buf = encode_actuator(new_codec(5, 1), act)
        src, got = decode_actuator_datagram(buf)
        f32 = tuple(float(np.float32(x)) for x in act.pwm)   # PWM travels as float32
        assert src == 5 and got == ActuatorFrame(act.time_usec, f32, act.armed)
    nan = encode_actuator(new_codec(5, 1), ActuatorFrame(0, (math.nan, 0.0, 0.0, 0.0), True))
    assert decode_actuator_datagram(nan) is None

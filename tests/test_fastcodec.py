"""The fast DAQ codec must be byte-identical to pymavlink, both ways."""

import math

from pymavlink.dialects.v20 import common as mavlink

from protocol.daq import DAQ_FAST_CODEC, SensorFrame, actuator_message, ActuatorFrame, sensor_messages
from protocol.links import new_codec


def sample_messages():
    f = SensorFrame(time_usec=123456789, accel=(0.1, -0.2, 9.8), gyro=(0.01, 0.0, -0.03),
                    mag=(0.2, 0.0, -0.4), sonar_m=1.23, sonar_valid=True,
                    mocap_p=(1.0, 2.0, 3.0), mocap_euler=(0.1, -0.2, 0.3), mocap_valid=True)
    return sensor_messages(f) + [actuator_message(ActuatorFrame(5000, (0.03, 0.0, 0.1, 0.0286), True)),
                                 actuator_message(ActuatorFrame(0, (0.0, 0.0, 0.0, 0.0), False))]


def test_pack_is_byte_identical_to_pymavlink():
    a, b = new_codec(7, 1), new_codec(7, 1)
    for seq in (0, 1, 200):
        a.seq = b.seq = seq
        for m in sample_messages():
            assert DAQ_FAST_CODEC.pack(a, m) == m.pack(b)


def test_decode_matches_pymavlink_and_rejects_bad_crc():
    tx = new_codec(3, 1)
    for m in sample_messages():
        buf = m.pack(tx)
        ref = new_codec(9, 1).parse_buffer(buf)[0]
        got, end = DAQ_FAST_CODEC.decode_one(buf, 0)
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
    if isinstance(a, list):
        return all(nan_equal(x, y) for x, y in zip(a, b)) and len(a) == len(b)
    return (isinstance(a, float) and math.isnan(a) and math.isnan(b)) or a == b


def test_fast_path_is_taken_for_messages_with_an_id_field():
    """HIL_SENSOR and DISTANCE_SENSOR have a payload field called ``id``: dispatch must use the
    message id, not that attribute (both must go through the fast packer)."""
    from protocol import fastcodec
    calls = []
    orig = fastcodec._Layout.payload
    fastcodec._Layout.payload = lambda self, m: calls.append(m.get_type()) or orig(self, m)
    try:
        for m in sample_messages():
            DAQ_FAST_CODEC.pack(new_codec(1, 1), m)
    finally:
        fastcodec._Layout.payload = orig
    assert calls.count("HIL_SENSOR") == 1 and calls.count("DISTANCE_SENSOR") == 1

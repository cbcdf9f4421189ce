"""MAVLink 2 signing on the ground-station links (protocol/signing.py, docs/security.md).

Unit level: frames interoperate with pymavlink's signing; unsigned, wrongly signed,
replayed, stale and reflected frames are refused and counted, and a forged frame cannot
poison a stream; timestamps are wall-clock based and strictly increasing; the key store's
files and permissions; ``gcs keys``.

Through real processes (a signing vehicle in real time): unsigned and wrong-key commands
are not acted on and are counted (log line, STATUSTEXT, SYS_STATUS.errors_count1); a
captured signed command replayed later and a correctly signed frame with an old
timestamp are refused; a signed session arms, takes off, hovers and lands, with
heartbeats flowing throughout; ``gcs fly --signing`` flies a mission in lockstep.
"""

import json
import math
import os
import socket
import stat
import subprocess
import sys
import time

import pytest
from pymavlink.dialects.v20 import common as M

from gcs import keys as keystore
from gcs.launcher import Swarm, SwarmSpec
from gcs.session import VehicleSession
from protocol.client import CommandTimeout
from protocol.links import UdpLink, new_codec
from protocol.signing import (NEW_STREAM_WINDOW, KeyFileError, LinkSigning, Signer, SigningClock,
                              encode_key, key_path, load_key_file, wall_timestamp)

pytestmark = pytest.mark.timeout(180)
OFFSET = 400
KEY = bytes(range(1, 33))
OTHER = bytes(range(101, 133))


class FixedClock(SigningClock):
    """A clock that signs with a chosen timestamp (to build old or future frames)."""

    def __init__(self, t: int):
        super().__init__()
        self.t = t

    def next(self) -> int:
        return self.t


def frame(msg=None, src=(255, 190)):
    msg = msg or M.MAVLink_command_long_message(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    return msg.pack(new_codec(*src))


def parsed(buf):
    (m,) = new_codec(1, 1).parse_buffer(buf)
    return m


def signed(key=KEY, ts=None, link_id=0, msg=None, src=(255, 190)):
    s = Signer(key, clock=FixedClock(ts) if ts is not None else SigningClock())
    return s.sign(frame(msg, src), link_id)


# --- the frame format ----------------------------------------------------------------------

def test_frames_interoperate_with_pymavlink():
    buf = signed(link_id=3)
    assert len(buf) == len(frame()) + 13 and buf[2] & 1
    rx = new_codec(1, 1)
    rx.signing.secret_key = KEY
    rx.signing.timestamp = wall_timestamp()
    (m,) = rx.parse_buffer(buf)
    assert m.get_signed() and m.get_link_id() == 3 and rx.signing.goodsig_count == 1
    # and the other way: a frame signed by pymavlink passes our check
    tx = new_codec(255, 190)
    tx.signing.secret_key, tx.signing.sign_outgoing = KEY, True
    tx.signing.timestamp, tx.signing.link_id = wall_timestamp(), 7
    assert Signer(KEY).check(parsed(M.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(tx))) is None


def test_unsigned_wrong_key_replayed_stale_reflected_refused_and_counted():
    v = Signer(KEY, own_sysid=1)
    now = wall_timestamp()
    assert v.check(parsed(frame())) == "unsigned"
    assert v.check(parsed(signed(key=OTHER))) == "bad_signature"
    good = parsed(signed(ts=now))
    assert v.check(good) is None
    assert v.check(good) == "replayed"                                   # the same frame again
    assert v.check(parsed(signed(ts=now - 1))) == "replayed"              # an older timestamp
    assert v.check(parsed(signed(ts=now + 1))) is None                    # newer: fine
    assert v.check(parsed(signed(ts=now - 2 * NEW_STREAM_WINDOW, link_id=9))) == "stale"   # new stream, 2 min old
    assert v.check(parsed(signed(ts=now - NEW_STREAM_WINDOW // 2, link_id=10))) is None    # 30 s old: accepted
    assert v.check(parsed(signed(src=(1, 1)))) == "own_sysid"             # our own frame reflected back
    st = v.stats
    assert (st.unsigned, st.bad_signature, st.replayed, st.stale, st.own_sysid, st.accepted) == (1, 1, 2, 1, 1, 3)
    assert st.rejected == 6


def test_a_forged_frame_cannot_poison_the_stream():
    """pymavlink stores a stream's timestamp before checking the signature; we do not."""
    v = Signer(KEY)
    future = wall_timestamp() + 10 ** 9
    assert v.check(parsed(signed(key=OTHER, ts=future))) == "bad_signature"
    assert v.check(parsed(signed())) is None          # the genuine stream still goes through
    # ...whereas pymavlink's own check is poisoned by the forgery
    rx = new_codec(1, 1)
    rx.signing.secret_key = KEY
    rx.signing.timestamp = wall_timestamp()
    rx.parse_buffer(signed(key=OTHER, ts=future))
    (m,) = rx.parse_buffer(signed())
    assert m.get_msgId() < 0   # MAVLink_bad_data: "Invalid signature"


def test_pymavlink_allow_unsigned_callback_admits_wrong_key_frames_ours_does_not():
    """Why the links check signatures themselves: pymavlink consults allow_unsigned_callback
    for *badly* signed frames too, so a permissive callback lets a forgery through."""
    rx = new_codec(1, 1)
    rx.signing.secret_key = KEY
    rx.signing.timestamp = wall_timestamp()
    rx.signing.allow_unsigned_callback = lambda mav, msgid: True
    (m,) = rx.parse_buffer(signed(key=OTHER))
    assert m.get_msgId() == M.MAVLINK_MSG_ID_COMMAND_LONG            # pymavlink admitted it
    a = UdpLink(bind=("127.0.0.1", 0), source_system=1)
    a.signing = LinkSigning(Signer(KEY, own_sysid=1), 0)
    assert a.parse(signed(key=OTHER), ("127.0.0.1", 1)) == []
    assert a.signing.stats.bad_signature == 1
    a.close()


def test_timestamps_follow_the_wall_clock_and_strictly_increase():
    c = SigningClock()
    ts = [c.next() for _ in range(1000)]
    assert all(b > a for a, b in zip(ts, ts[1:]))
    assert abs(ts[0] - (time.time() - 1420070400) * 1e5) < 1e5          # within 1 s of the spec's epoch time
    c.observe(ts[-1] + 10 ** 8)                                            # a newer accepted frame
    assert c.next() > ts[-1] + 10 ** 8


def test_signed_link_refuses_unsigned_datagrams_and_does_not_learn_their_sender():
    a = UdpLink(bind=("127.0.0.1", 0), source_system=1)
    a.signing = LinkSigning(Signer(KEY, own_sysid=1), 0)
    junk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    junk.bind(("127.0.0.1", 0))
    b = UdpLink(default_peer=a.local_address, learn_peers=False, only_default_peer=True,
                source_system=255, source_component=190)
    b.signing = LinkSigning(Signer(KEY, own_sysid=255), 5)
    try:
        junk.sendto(frame(), a.local_address)
        junk.sendto(signed(key=OTHER), a.local_address)
        time.sleep(0.05)
        assert a.recv() == [] and a.peers == []
        b.send(M.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))
        time.sleep(0.05)
        (m, peer), = a.recv()
        assert m.get_type() == "HEARTBEAT" and a.peers == [peer] and peer == b.local_address
        assert (a.signing.stats.unsigned, a.signing.stats.bad_signature) == (1, 1)
    finally:
        for x in (a, b):
            x.close()
        junk.close()


# --- key store ---------------------------------------------------------------------------------

def test_key_store_files_permissions_and_format(tmp_path):
    d = tmp_path / "keys"
    ks = keystore.KeyStore(str(d))
    k1, created = ks.generate(1)
    assert created and len(k1) == 32
    assert stat.S_IMODE(os.stat(d).st_mode) == 0o700
    path = ks.path(1)
    assert os.path.basename(path) == "sysid-1.key" and stat.S_IMODE(os.stat(path).st_mode) == 0o600
    assert open(path).read() == k1.hex() + "\n" == encode_key(k1)
    assert ks.generate(1) == (k1, False)                      # kept
    k2, created = ks.generate(1, force=True)
    assert created and k2 != k1 and load_key_file(path) == k2
    ks.generate(3)
    assert ks.sysids() == [1, 3]
    os.chmod(path, 0o644)
    with pytest.raises(KeyFileError, match="too open"):
        load_key_file(path)
    os.chmod(path, 0o600)
    with open(tmp_path / "zero.key", "w") as fh:
        fh.write("00" * 32)
    os.chmod(tmp_path / "zero.key", 0o600)
    with pytest.raises(KeyFileError, match="zeros"):
        load_key_file(str(tmp_path / "zero.key"))
    assert ks.remove(3) and not ks.remove(3) and ks.sysids() == [1]


def test_gcs_keys_cli_never_prints_a_secret_unless_shown(tmp_path, monkeypatch, capsys):
    from gcs.cli import main
    monkeypatch.setenv("QBALL_KEYS_DIR", str(tmp_path / "ks"))
    assert main(["keys", "generate", "--vehicles", "2"]) == 0
    out = capsys.readouterr().out
    secrets = [load_key_file(key_path(str(tmp_path / "ks"), s)).hex() for s in (1, 2)]
    assert "system id 1" in out and "system id 2" in out and not any(k in out for k in secrets)
    assert main(["keys", "list"]) == 0
    out = capsys.readouterr().out
    assert "0600" in out and not any(k in out for k in secrets)
    assert main(["keys", "show", "--vehicle", "1"]) == 0
    assert capsys.readouterr().out.strip() == secrets[1]
    assert main(["keys", "generate", "--vehicle", "0"]) == 0            # kept, not replaced
    assert "kept" in capsys.readouterr().out
    assert main(["keys", "remove", "--vehicle", "1"]) == 0
    assert main(["keys", "show", "--vehicle", "1"]) == 2
    assert "no signing key" in capsys.readouterr().err
    assert main(["keys", "remove", "--all"]) == 0
    assert main(["keys", "list"]) == 0 and "no keys" in capsys.readouterr().out


def test_which_sessions_sign(tmp_path, monkeypatch):
    monkeypatch.setenv("QBALL_KEYS_DIR", str(tmp_path / "ks"))
    offset = 47                         # no swarm recorded there
    assert keystore.session_key(1, None, offset) is None               # auto, no key: unsigned
    with pytest.raises(keystore.KeyStoreError, match="no key"):
        keystore.session_key(1, True, offset)                          # --signing needs a key
    key, _ = keystore.KeyStore().generate(1)
    assert keystore.session_key(1, None, offset) == key                # auto, key: signed
    assert keystore.session_key(1, False, offset) is None              # --no-signing


# --- a signing vehicle -----------------------------------------------------------------------------

def wait(s, pred, timeout, what):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        s.drain()
        if pred(s.view):
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}; view={s.view}")


def sys_status(s):
    s.conn.latest.pop("SYS_STATUS", None)
    deadline = time.monotonic() + 3
    while time.monotonic() < deadline:
        s.drain()
        if "SYS_STATUS" in s.conn.latest:
            return s.conn.latest["SYS_STATUS"]
        time.sleep(0.05)
    raise AssertionError("no SYS_STATUS")


@pytest.fixture(scope="module")
def vehicle(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("signing")
    kdir = str(tmp / "keys")
    key, _ = keystore.KeyStore(kdir).generate(1)
    sw = Swarm(SwarmSpec(lockstep=False, port_offset=OFFSET, log_dir=str(tmp / "logs"), seed=2,
                         signing_keys_dir=kdir))
    sw.start()
    s = VehicleSession(0, sw.ports, signing_key=key)
    try:
        assert s.connect(timeout=15), "a signed session must hear the signing vehicle"
        wait(s, lambda v: v.sensors_healthy & M.MAV_SYS_STATUS_PREARM_CHECK, 10, "healthy sensors")
        yield sw, s, key, tmp
    finally:
        s.close()
        sw.stop()


def test_unsigned_and_wrong_key_commands_are_rejected_and_counted(vehicle):
    sw, s, key, tmp = vehicle
    before = sys_status(s).errors_count1
    mode0 = s.view.custom_mode
    # an unsigned ground station and one with the wrong key: nothing they send is acted on
    plain = VehicleSession(0, sw.ports)
    wrong = VehicleSession(0, sw.ports, signing_key=OTHER)
    try:
        for g in (plain, wrong):
            with pytest.raises(CommandTimeout):
                g.conn.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, timeout=0.2, retries=2)
            with pytest.raises(CommandTimeout):
                g.conn.command_long(M.MAV_CMD_DO_SET_MODE, 1, 4, 4, timeout=0.2, retries=1)
        # neither is ever answered, so neither hears a heartbeat
        assert not wrong.connect(timeout=1.0) and not plain.connect(timeout=0.5)
    finally:
        plain.close()
        wrong.close()
    time.sleep(1.2)   # the rate-limited report
    wait(s, lambda v: any(t.startswith("signing:") for t in v.texts), 5, "the signing STATUSTEXT")
    assert not s.view.armed and s.view.custom_mode == mode0
    after = sys_status(s).errors_count1
    assert after - before >= 5 * 2 + 1     # 5 commands x (1 + retries) from each, and heartbeats
    text = open(os.path.join(tmp, "logs", "onboard1.stderr")).read()
    assert "MAVLink signing rejected" in text and "unsigned" in text and "bad signature" in text
    assert "COMMAND_LONG from" in text
    assert sw.dead() == []


def test_replayed_command_and_old_timestamp_are_rejected(vehicle):
    sw, s, key, tmp = vehicle
    captured = []
    s.conn.link.tap = lambda d, data, peer: captured.append(data) if d == "out" else None
    assert s.conn.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    s.conn.link.tap = None
    arm = [b for b in captured if parsed(b).get_type() == "COMMAND_LONG"][0]
    assert arm[2] & 1
    assert s.conn.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 0) == M.MAV_RESULT_ACCEPTED
    wait(s, lambda v: not v.armed, 3, "disarmed")
    # replay the captured (correctly signed) ARM from another socket: refused as a replay
    before = sys_status(s).errors_count1
    r = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    r.sendto(arm, (sw.ports.host, sw.ports.gcs_local(0)))
    # a correctly signed ARM on the session's own stream with an older timestamp (newer than
    # the captured ARM's, older than the DISARM that followed it)
    link_id = s.conn.link.signing.link_id
    old = signed(key, ts=int.from_bytes(arm[-12:-6], "little") + 1, link_id=link_id,
                 msg=M.MAVLink_command_long_message(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
    r.sendto(old, (sw.ports.host, sw.ports.gcs_local(0)))
    # and a new stream whose timestamp is more than a minute old
    stale = signed(key, ts=wall_timestamp() - 2 * NEW_STREAM_WINDOW, link_id=(link_id + 1) & 0xFF)
    r.sendto(stale, (sw.ports.host, sw.ports.gcs_local(0)))
    r.close()
    time.sleep(1.5)
    s.drain()
    assert not s.view.armed
    assert sys_status(s).errors_count1 >= before + 3
    text = open(os.path.join(tmp, "logs", "onboard1.stderr")).read()
    assert "replayed" in text and "stale 1" in text


def test_signed_session_arms_takes_off_and_lands_with_heartbeats_flowing(vehicle):
    sw, s, key, tmp = vehicle
    hb0, t0 = s.view.heartbeats, time.monotonic()
    assert s.conn.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    assert s.conn.command_long(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan,
                               math.nan) == M.MAV_RESULT_ACCEPTED
    wait(s, lambda v: v.landed_state == M.MAV_LANDED_STATE_IN_AIR and abs(v.p[2] - 1.0) < 0.1, 15, "hover")
    assert s.conn.command_long(M.MAV_CMD_NAV_LAND) == M.MAV_RESULT_ACCEPTED
    wait(s, lambda v: not v.armed and v.on_ground, 20, "landed")
    dt = time.monotonic() - t0
    assert s.view.heartbeats - hb0 >= int(dt) - 2      # 1 Hz, all verified
    st = s.conn.link.signing.stats
    assert st.accepted > 100 and st.rejected == 0
    assert sw.dead() == []


def test_gcs_fly_signing_lockstep(tmp_path):
    """``gcs fly --signing``: keys generated in the store, passed to the vehicle by directory,
    the lockstep mission script signs; the telemetry log holds signed frames."""
    mission = tmp_path / "short.txt"
    mission.write_text("0 0 1\n0.5 0 1\n")
    env = dict(os.environ, QBALL_KEYS_DIR=str(tmp_path / "keys"))
    p = subprocess.run([sys.executable, "-m", "gcs.cli", "fly", str(mission), "--signing", "--json",
                        "--port-offset", str(OFFSET + 10), "--log-dir", str(tmp_path / "logs")],
                       capture_output=True, text=True, timeout=150, env=env)
    assert p.returncode == 0, p.stderr[-2000:]
    out = json.loads(p.stdout)
    assert out["landed"] and out["waypoints_reached"] == out["waypoints_total"] == 2
    assert os.path.exists(tmp_path / "keys" / "sysid-1.key")
    err = open(tmp_path / "logs" / "onboard1.stderr").read()
    assert "MAVLink signing on the ground-station links" in err and "signing rejected 0" in err
    # every frame in the telemetry log (both directions) is signed
    from pymavlink import mavutil
    mlog = mavutil.mavlink_connection(out["tlog"])
    flags = []
    while (m := mlog.recv_msg()) is not None:
        if m.get_type() != "BAD_DATA":
            flags.append(m.get_msgbuf()[2] & 1)
    assert len(flags) > 100 and all(flags)

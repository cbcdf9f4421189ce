"""``gcs log``: replay, rerun, plot, summary on a real ``gcs fly`` flight (docs/logs.md).

Port offsets 710..749 are this file's (the flight 710, replays 720..740).
"""

import json
import os
import pty
import select
import shutil
import struct
import subprocess
import sys
import time
import warnings
import zlib

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from gcs import logfiles, missions
from gcs.fly import fly
from gcs.launcher import SwarmSpec
from gcs.replay import replay, spread
from gcs.rerun import inputs_log_of, rerun
from gcs.tlog import iter_tlog
from gcs.tlogstats import tlog_stats
from protocol import flightlog
from protocol.ports import PortPlan

pytestmark = pytest.mark.timeout(240)

FLIGHT_OFFSET = 710


def gcs(*args, timeout=120, **kw):
    return subprocess.run([sys.executable, "-m", "gcs.cli", *args], capture_output=True, text=True,
                          timeout=timeout, **kw)


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("logs")
    plan = missions.load_default()
    out = fly(plan.mission, plan.home, SwarmSpec(seed=5, port_offset=FLIGHT_OFFSET, log_dir=str(tmp / "fly")))
    assert out["landed"] and out["waypoints_reached"] == 4
    with open(tmp / "fly.json", "w") as f:
        json.dump(out, f)
    out["json"] = str(tmp / "fly.json")
    out["tmp"] = tmp
    return out


def recorded(tlog):
    """Our own parse of the tlog: [(t_us, frame bytes)]."""
    return [(fr.t_us, fr.frame) for fr in iter_tlog(tlog)]


# --- the tlog -------------------------------------------------------------------------------------

def test_tlog_is_read_intact_by_pymavlink(flight):
    ours = recorded(flight["tlog"])
    assert len(ours) > 2000
    m = mavutil.mavlink_connection(flight["tlog"])
    theirs = []
    while True:
        msg = m.recv_match()
        if msg is None:
            break
        assert msg.get_type() != "BAD_DATA", msg
        theirs.append((round(msg._timestamp * 1e6), bytes(msg.get_msgbuf())))
    assert len(theirs) == len(ours)
    for (ta, fa), (tb, fb) in zip(ours, theirs):
        assert fa == fb                  # every frame, CRC included, byte for byte
        assert abs(ta - tb) <= 1         # pymavlink's float seconds
    types = {mavlink.mavlink_map[fr[7] | fr[8] << 8 | fr[9] << 16].msgname for _, fr in ours}
    assert {"HEARTBEAT", "LOCAL_POSITION_NED", "ATTITUDE", "COMMAND_LONG", "COMMAND_ACK"} <= types


# --- replay -----------------------------------------------------------------------------------------

def lpn_recorded(tlog, start_s=0.0):
    """The vehicle's LOCAL_POSITION_NED and HEARTBEAT frames a replay from ``start_s`` sends
    (records sharing a lockstep tick's stamp are spread over the tick: gcs.replay.spread)."""
    out, hb = [], []
    t0 = None
    for ts, fr in spread(iter_tlog(tlog)):
        t0 = fr.t_us if t0 is None else t0
        if fr.sysid != 1 or ts < t0 + start_s * 1e6:
            continue
        if fr.msgid == mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            out.append(fr.frame)
        elif fr.msgid == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            hb.append(fr.frame)
    return out, hb


def test_replay_is_received_by_a_mavlink_client_from_the_vehicle_ports(flight):
    off = 720
    ports = PortPlan(offset=off)
    client = mavutil.mavlink_connection(f"udpin:127.0.0.1:{ports.api_remote(0)}")   # where MAVSDK listens
    try:
        p = subprocess.Popen([sys.executable, "-m", "gcs.cli", "log", "replay", flight["tlog"], "--speed", "10",
                              "--start", "12", "--port-offset", str(off), "--json"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        got_lpn, got_hb, senders = [], [], set()
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            msg = client.recv_match(blocking=True, timeout=0.5)
            if msg is None:
                if p.poll() is not None:
                    break
                continue
            senders.add(msg.get_srcSystem())
            if msg.get_type() == "LOCAL_POSITION_NED":
                got_lpn.append((msg.get_srcSystem(), bytes(msg.get_msgbuf()), msg.x, msg.y, msg.z))
            elif msg.get_type() == "HEARTBEAT":
                got_hb.append((msg.get_srcSystem(), bytes(msg.get_msgbuf()), msg.custom_mode, msg.base_mode))
        out, err = p.communicate(timeout=30)
        assert p.returncode == 0, err
        sources = set(client.clients)           # every datagram's source address
    finally:
        client.close()
    st = json.loads(out)
    want_lpn, want_hb = lpn_recorded(flight["tlog"], 12.0)
    assert senders == {1}                                   # the vehicle only, never the recorded GCS
    assert sources == {("127.0.0.1", ports.api_local(0))}   # from the vehicle's own API port
    assert [g[1] for g in got_lpn] == want_lpn              # every position, bytes as recorded
    assert [g[1] for g in got_hb] == want_hb
    for _, raw, x, y, z in got_lpn:                         # values equal to the recorded ones
        rec = mavlink.MAVLink(None).decode(bytearray(raw))
        assert (x, y, z) == (rec.x, rec.y, rec.z)
    assert any(m == mavlink_mission_mode() for _, _, m, _ in got_hb)
    assert st["frames_sent"] == st["vehicles"]["1"] and st["frames_skipped"] > 0
    assert 5 < st["real_time_factor"] < 15


def mavlink_mission_mode():
    from protocol.modes import FlightMode
    return FlightMode.AUTO_MISSION.custom_mode


def test_gcs_status_sees_the_replayed_vehicle(flight):
    off = 725
    p = subprocess.Popen([sys.executable, "-m", "gcs.cli", "log", "replay", flight["tlog"], "--start", "8",
                          "--port-offset", str(off)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        time.sleep(1.5)
        r = gcs("status", "--port-offset", str(off), timeout=30)
    finally:
        p.terminate()
        p.communicate(timeout=30)
    assert r.returncode == 0, r.stderr
    row = r.stdout.splitlines()[1]
    assert row.split()[0] == "1" and "Mission" in row and "armed" in row and "in air" in row and "ok" in row


def test_replay_max_speed_and_to_url(flight):
    sink = mavutil.mavlink_connection("udpin:127.0.0.1:0")
    port = sink.port.getsockname()[1]
    sink.port.setsockopt(__import__("socket").SOL_SOCKET, __import__("socket").SO_RCVBUF, 1 << 23)
    st = replay(flight["tlog"], speed=0, to=f"udpout:127.0.0.1:{port}", progress=False, interactive=False)
    n = 0
    while sink.recv_match(blocking=True, timeout=0.2) is not None:
        n += 1
    sink.close()
    vehicle_frames = sum(1 for fr in iter_tlog(flight["tlog"]) if fr.sysid == 1)
    assert st.frames_sent == vehicle_frames and n == vehicle_frames
    assert st.as_dict()["real_time_factor"] > 20


def test_replay_pauses_and_quits_on_keys_and_restores_the_terminal(flight):
    import termios
    pid, fd = pty.fork()
    if pid == 0:   # the child: stdin/stdout/stderr are the pty
        os.execv(sys.executable, [sys.executable, "-m", "gcs.cli", "log", "replay", flight["tlog"],
                                  "--port-offset", "730", "--speed", "0.5"])
    out = b""

    def read_for(s):
        nonlocal out
        end = time.monotonic() + s
        while time.monotonic() < end:
            r, _, _ = select.select([fd], [], [], 0.05)
            if r:
                try:
                    out += os.read(fd, 65536)
                except OSError:
                    return

    before = termios.tcgetattr(fd)
    read_for(2.0)
    cbreak = termios.tcgetattr(fd)
    assert not cbreak[3] & termios.ICANON          # the replay switched the terminal to cbreak
    os.write(fd, b" ")
    read_for(1.5)
    assert b"paused" in out
    os.write(fd, b"q")
    read_for(2.0)
    _, status = os.waitpid(pid, 0)
    assert os.WEXITSTATUS(status) == 0
    assert b"stopped early" in out and b"[" in out and b"%" in out    # progress bar on a terminal
    after = termios.tcgetattr(fd)
    assert after[3] & termios.ICANON and after[3] == before[3]       # restored
    os.close(fd)


# --- rerun ------------------------------------------------------------------------------------------

def test_rerun_reproduces_the_pwm_bit_for_bit(flight):
    qlog = flight["flight_logs"][0]
    res = rerun(qlog)
    hdr, data = flightlog.read(qlog)
    assert res.exact and res.u_exact and res.frames == len(data) > 3000
    assert res.inputs_applied > 100           # commands, mission upload, heartbeats, TIMESYNCs
    r = gcs("log", "rerun", qlog, "--json")
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert d["exact"] and d["first_difference"] is None and d["open_loop"] is False


def _rewrite(src, dst, k, column, value):
    """Copy a qlog with one value of record k changed (its CRC fixed)."""
    hdr = flightlog.read_header(src)
    raw = bytearray(open(src, "rb").read())
    names = [c[0] for c in hdr.columns]
    off = hdr.data_offset + k * hdr.record_size
    pos = off + hdr.dtype.fields[column][1]
    fmt = {"<f4": "<f", "<f8": "<d"}[dict(hdr.columns)[column]]
    struct.pack_into(fmt, raw, pos, value)
    body = bytes(raw[off:off + hdr.record_size - 4])
    struct.pack_into("<I", raw, off + hdr.record_size - 4, zlib.crc32(body))
    open(dst, "wb").write(raw)
    assert names


def test_rerun_reports_the_first_frame_that_differs(flight, tmp_path):
    qlog = flight["flight_logs"][0]
    hdr, data = flightlog.read(qlog)
    k = 2000
    assert data["armed"][k]
    dst = tmp_path / "vehicle1.qlog"
    shutil.copy(inputs_log_of(qlog, hdr.meta), tmp_path / os.path.basename(inputs_log_of(qlog, hdr.meta)))
    _rewrite(qlog, str(dst), k, "gyro_x", float(data["gyro_x"][k]) + 0.5)
    r = gcs("log", "rerun", str(dst))
    assert r.returncode == 1
    assert f"first at frame {k}" in r.stdout
    d = json.loads(gcs("log", "rerun", str(dst), "--json").stdout)
    assert not d["exact"] and d["first_difference"]["frame"] == k


def test_rerun_needs_the_recorded_commands(flight, tmp_path):
    qlog = flight["flight_logs"][0]
    dst = tmp_path / "vehicle1.qlog"
    shutil.copy(qlog, dst)        # without its inputs log: the arming and mission never happen
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = rerun(str(dst))
    assert not res.exact and res.stopped is not None and "missing" in " ".join(res.warnings)


def test_rerun_with_another_controller_reports_the_difference_open_loop(flight):
    qlog = flight["flight_logs"][0]
    r = gcs("log", "rerun", qlog, "--controller", "alqt")
    assert r.returncode == 0, r.stderr
    assert "OPEN LOOP" in r.stdout and "did not respond" in r.stdout
    d = json.loads(gcs("log", "rerun", qlog, "--controller", "alqt", "--json").stdout)
    assert d["open_loop"] and d["controller"] == "alqt" and d["logged_controller"] == "baseline"
    assert d["differences"]["pwm1"]["max"] > 1e-4 and d["differences"]["u_z"]["rms"] > 0
    same = json.loads(gcs("log", "rerun", qlog, "--param", "BL_POS_KP=0.006", "--json").stdout)
    assert same["open_loop"] and same["differences"]["pwm1"]["max"] < 1e-9   # the flown gain: same commands


# --- damaged logs -----------------------------------------------------------------------------------

def test_truncated_and_corrupt_tlog_play_up_to_the_damage(flight, tmp_path):
    frames = list(iter_tlog(flight["tlog"]))
    raw = open(flight["tlog"], "rb").read()
    cut = tmp_path / "cut.tlog"
    cut.write_bytes(raw[:-5])
    with pytest.warns(UserWarning, match=f"truncated record at byte offset {frames[-1].offset}"):
        st = replay(str(cut), speed=0, port_offset=735, progress=False, interactive=False)
    assert st.frames_sent == sum(1 for f in frames[:-1] if f.sysid == 1)
    bad = tmp_path / "bad.tlog"
    k = len(frames) // 2
    b = bytearray(raw)
    b[frames[k].offset + 8 + 11] ^= 0xFF            # a payload byte: the CRC no longer matches
    bad.write_bytes(bytes(b))
    with pytest.warns(UserWarning, match=f"damaged record at byte offset {frames[k].offset}"):
        s = tlog_stats(str(bad))
    assert s["truncated"] and s["records"] == k and str(frames[k].offset) in s["warnings"][0]
    r = gcs("log", "summary", str(cut), "--json")
    assert r.returncode == 0 and "truncated record at byte offset" in r.stderr
    assert json.loads(r.stdout)["telemetry"][0]["truncated"]


def test_truncated_qlog_reruns_and_summarises_up_to_the_damage(flight, tmp_path):
    qlog = flight["flight_logs"][0]
    hdr = flightlog.read_header(qlog)
    n = (os.path.getsize(qlog) - hdr.data_offset) // hdr.record_size
    dst = tmp_path / "vehicle1.qlog"
    raw = open(qlog, "rb").read()
    dst.write_bytes(raw[:hdr.data_offset + (n - 10) * hdr.record_size + 17])   # cut inside a record
    inp = inputs_log_of(qlog, hdr.meta)
    shutil.copy(inp, tmp_path / os.path.basename(inp))
    off = hdr.data_offset + (n - 10) * hdr.record_size
    with pytest.warns(UserWarning, match=f"truncated record at byte offset {off}"):
        res = rerun(str(dst))
    assert res.exact and res.frames == n - 10
    r = gcs("log", "summary", str(dst), "--json")
    assert r.returncode == 0
    d = json.loads(r.stdout)
    assert d["flight"]["per_vehicle"]["1"]["truncated"] and f"byte offset {off}" in " ".join(d["warnings"])


# --- plot and summary ------------------------------------------------------------------------------

def test_log_plot_makes_pngs(flight, tmp_path):
    r = gcs("log", "plot", flight["json"], "-o", str(tmp_path / "figs"))
    assert r.returncode == 0, r.stderr
    pngs = sorted(os.listdir(tmp_path / "figs"))
    assert {"trajectory_3d.png", "position_tracking_v1.png", "motor_pwm_v1.png",
            "attitude_estimation_v1.png"} <= set(pngs)
    for p in pngs:
        with open(tmp_path / "figs" / p, "rb") as f:
            assert f.read(8) == b"\x89PNG\r\n\x1a\n"
    r2 = gcs("log", "plot", *flight["flight_logs"], "-o", str(tmp_path / "figs2"))
    assert r2.returncode == 0 and "attitude_estimation_v1.png" not in os.listdir(tmp_path / "figs2")  # no truth


def test_log_summary_json_shape(flight):
    r = gcs("log", "summary", flight["log_dir"], "--json")
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert set(d) == {"name", "flight", "telemetry", "warnings"}
    f = d["flight"]
    assert f["vehicles"] == [1] and f["truth_log"] == flight["truth_log"]
    v = f["per_vehicle"]["1"]
    assert v["waypoints_reached"] == 4 and v["waypoints_reached_source"] == "mission"   # from the inputs log
    assert "Mission" in v["modes"] and v["records"] > 3000
    (t,) = d["telemetry"]
    assert t["vehicles"] == [1] and t["ground_stations"] == [255] and not t["truncated"]
    assert abs(t["duration_s"] - flight["sim_time_s"]) < 0.2
    s1 = t["per_system"]["1"]
    assert s1["role"] == "vehicle" and s1["link_losses"]["count"] == 0 and s1["seq_lost"] == 0
    assert abs(s1["messages"]["HEARTBEAT"]["rate_hz"] - 1.0) < 0.1
    assert abs(s1["messages"]["LOCAL_POSITION_NED"]["rate_hz"] - 50.0) < 2
    assert s1["modes"][:2] == ["Hold", "Mission"]
    assert [a["armed"] for a in s1["arming"]] == [True, False]
    assert any(tr["to"] == "Mission" for tr in s1["mode_transitions"])
    assert "COMMAND_LONG" in t["per_system"]["255"]["messages"]
    txt = gcs("log", "summary", flight["json"])
    assert txt.returncode == 0 and "link losses" in txt.stdout and "waypoints reached 4" in txt.stdout


def test_tlog_link_losses_from_heartbeat_gaps(flight, tmp_path):
    """A tlog with 3 s of the vehicle's records removed: one link loss, one silence."""
    frames = list(iter_tlog(flight["tlog"]))
    t0 = frames[0].t_us
    keep = [f for f in frames if not (f.sysid == 1 and 10e6 <= f.t_us - t0 < 13e6)]
    p = tmp_path / "gap.tlog"
    p.write_bytes(b"".join(struct.pack(">Q", f.t_us) + f.frame for f in keep))
    s = tlog_stats(str(p))["per_system"]["1"]
    assert s["link_losses"]["count"] == 1 and 3.0 <= s["link_losses"]["lost_s"] <= 4.1
    assert s["gaps"]["count"] == 1 and s["seq_lost"] > 0


def test_tlog_reading_is_streamed(tmp_path):
    """A 43 MB tlog (1.2 million records) read in bounded memory (no whole-file load):
    the peak RSS of the summary grows by far less than the file's size."""
    hb = mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3)
    codec = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    lpn = mavlink.MAVLink_local_position_ned_message(0, 1.0, 2.0, -1.0, 0, 0, 0).pack(codec)
    beat = hb.pack(codec)
    block = b"".join(struct.pack(">Q", 1_700_000_000_000_000 + k * 20_000) + (beat if k % 50 == 0 else lpn)
                     for k in range(20_000))
    p = tmp_path / "big.tlog"
    with open(p, "wb") as f:
        for _ in range(60):
            f.write(block)
    assert os.path.getsize(p) > 40e6
    probe = ("import json, resource, sys; from gcs.tlogstats import tlog_stats; "
             "s = tlog_stats(sys.argv[1]) if sys.argv[1] != '-' else {'records': 0}; "
             "print(json.dumps([s['records'], resource.getrusage(resource.RUSAGE_SELF).ru_maxrss]))")
    runs = [json.loads(subprocess.run([sys.executable, "-c", probe, arg], capture_output=True, text=True,
                                      timeout=200, check=True).stdout) for arg in ("-", str(p))]
    (_, base_kb), (records, peak_kb) = runs
    assert records == 1_200_000
    assert peak_kb - base_kb < 15_000, (base_kb, peak_kb)


def test_logfiles_resolve_directory_and_json(flight):
    (a,) = logfiles.resolve([flight["log_dir"]])
    (b,) = logfiles.resolve([flight["json"]])
    for s in (a, b):
        assert s.qlogs == flight["flight_logs"] and s.truth == flight["truth_log"] and s.tlogs == [flight["tlog"]]
    with pytest.raises(logfiles.LogFilesError):
        logfiles.resolve([flight["json"] + ".missing"])


def test_mavsdk_sees_the_replayed_vehicle(flight):
    pytest.importorskip("mavsdk")
    from mavsdk import ComponentType, Configuration, ConnectionResult, Mavsdk
    from mavsdk.plugins.telemetry import FlightMode, Telemetry
    off = 740
    m = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    p = subprocess.Popen([sys.executable, "-m", "gcs.cli", "log", "replay", flight["tlog"], "--start", "6",
                          "--port-offset", str(off)], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        assert m.add_any_connection(f"udpin://127.0.0.1:{PortPlan(offset=off).api_remote(0)}") == \
            ConnectionResult.SUCCESS
        system = m.first_autopilot(10.0)
        assert system is not None
        t = Telemetry(system)
        pos, modes = [], []
        t.subscribe_position(lambda q, _u: pos.append(q.relative_altitude_m))
        t.subscribe_flight_mode(lambda fm, _u: modes.append(FlightMode(fm)))
        time.sleep(3.0)
        assert len(pos) >= 10 and abs(pos[-1] - 1.0) < 0.2          # the square is flown at 1 m
        assert FlightMode.MISSION in modes and t.armed() and t.in_air()
    finally:
        p.terminate()
        p.communicate(timeout=30)
        m.destroy()


def test_replay_refuses_ports_a_live_vehicle_holds(flight):
    import socket
    held = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    held.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)     # as the vehicle's links bind
    held.bind(("127.0.0.1", PortPlan(offset=745).gcs_local(0)))
    try:
        r = gcs("log", "replay", flight["tlog"], "--port-offset", "745", "--speed", "max")
    finally:
        held.close()
    assert r.returncode == 2 and "in use" in r.stderr

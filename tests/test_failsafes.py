"""Failsafes (onboard/failsafe.py, docs/failsafes.md): the pure rules, the battery and
fault plumbing, and every failsafe flown through the real processes in lockstep.

Each flight injects its fault by the real mechanism -- the ground station stops its
heartbeats, the sitl drops ATT_POS_MOCAP or stops sending frames (world ``[[fault]]``),
the mission leaves the fence, the pack starts nearly empty -- and must end landed,
disarmed and upright, without a fly-away, with a STATUSTEXT of the right severity and
the failsafe marked in the flight log. Port offsets 800..849 are this file's.
"""

import math

import pytest
from pymavlink.dialects.v20 import common as M

from gcs.faults import CASES, figure, run_case
from onboard.battery import BatteryMonitor, BatteryParams
from onboard.failsafe import Failsafe, FailsafeInputs, FailsafeParams
from protocol import flightlog
from protocol.daq import (DAQ_FAST_CODEC, SensorFrame, SensorFrameAssembler, decode_sensor_datagram,
                          encode_sensor_frame)
from protocol.fastcodec import split_fast
from protocol.links import new_codec
from sitl.battery import Battery, BatterySpec
from sitl.config import ConfigError, world_from_dict


# --- the pure rules ---------------------------------------------------------------------------

def flying(**kw):
    base = dict(armed=True, airborne=True, p=(0.0, 0.0, 1.0), mocap_valid=True, frame_dt=0.005)
    base.update(kw)
    return FailsafeInputs(**base)


def run(fs, t0, t1, **kw):
    """Frames every 5 ms over [t0, t1); every action with its time."""
    out = []
    for k in range(int(round((t1 - t0) / 0.005))):
        t = t0 + 0.005 * k
        x = flying(**{k2: (v(t) if callable(v) else v) for k2, v in kw.items()})
        out += [(round(t, 3), a) for a in fs.update(t, x)]
    return out


def test_gcs_link_loss_holds_then_lands_only_when_seen_and_airborne():
    p = FailsafeParams(gcs_loss_action=1, gcs_loss_s=3.0, gcs_hold_s=2.0)
    # never seen: nothing, however long
    assert run(Failsafe(p), 0, 10, gcs_heartbeat_t=None) == []
    # seen at t=1, on the ground: nothing
    assert run(Failsafe(p), 0, 10, gcs_heartbeat_t=1.0, airborne=False) == []
    acts = run(Failsafe(p), 0, 10, gcs_heartbeat_t=1.0)
    assert [a.action for _, a in acts] == ["hold", "land"]
    assert [t for t, _ in acts] == pytest.approx([4.0, 6.0], abs=0.006)
    assert acts[0][1].severity == M.MAV_SEVERITY_WARNING and acts[1][1].severity == M.MAV_SEVERITY_CRITICAL
    # regained during the hold: no landing, an INFO
    acts = run(Failsafe(p), 0, 10, gcs_heartbeat_t=lambda t: 1.0 if t < 5 else t)
    assert [a.action for _, a in acts] == ["hold", "info"]
    # off by default (PX4's NAV_DLL_ACT 0)
    assert run(Failsafe(), 0, 30, gcs_heartbeat_t=1.0) == []


def test_mocap_loss_descends_after_the_delay_and_reports_regain():
    fs = Failsafe(FailsafeParams(mocap_loss_s=0.2))
    acts = run(fs, 0, 3, mocap_valid=lambda t: not 1.0 <= t < 2.0)
    assert [(a.source, a.action) for _, a in acts] == [("mocap", "descend"), ("mocap", "info")]
    assert [t for t, _ in acts] == pytest.approx([1.2, 2.0], abs=0.006)
    assert acts[0][1].severity == M.MAV_SEVERITY_CRITICAL
    assert not Failsafe().descending_blind
    # on the ground: no descent (arming needs mocap anyway)
    assert run(Failsafe(), 0, 3, mocap_valid=lambda t: t < 1.0, airborne=False) == []


def test_daq_gap_resets_and_lands_or_descends():
    fs = Failsafe(FailsafeParams(daq_gap_s=0.1))
    assert fs.update(1.0, flying(frame_dt=0.05)) == []
    acts = fs.update(1.5, flying(frame_dt=0.4))
    assert [(a.source, a.action) for a in acts] == [("daq", "reset"), ("daq", "land")]
    fs = Failsafe()
    fs.update(1.0, flying())
    acts = fs.update(1.5, flying(frame_dt=0.4, mocap_valid=False))
    assert [(a.source, a.action) for a in acts] == [("daq", "reset"), ("daq", "descend"), ("mocap", "warn")]
    assert [a.action for a in Failsafe().update(1.5, flying(frame_dt=0.4, airborne=False))] == ["reset"]


@pytest.mark.parametrize("action,expect", [(1, "warn"), (2, "hold"), (3, "rtl"), (4, "land"), (5, "land")])
def test_geofence_actions(action, expect):
    fs = Failsafe(FailsafeParams(fence_action=action, fence_hor_m=2.0, fence_ver_m=3.0))
    acts = run(fs, 0, 2, p=lambda t: (1.5 * t, 0.0, 1.0))
    assert [a.action for _, a in acts] == [expect]
    assert acts[0][0] == pytest.approx(2.0 / 1.5, abs=0.006)


def test_geofence_ceiling_returns_below_it_and_needs_a_position():
    fs = Failsafe(FailsafeParams(fence_action=3, fence_ver_m=2.0))
    acts = run(fs, 0, 1, p=(0.0, 0.0, 2.5))
    assert acts[0][1].action == "rtl" and acts[0][1].alt == pytest.approx(1.7)
    # no fence action without a position (only the mocap descent)
    acts = run(Failsafe(FailsafeParams(fence_hor_m=1.0)), 0, 1, p=(5.0, 0.0, 1.0), mocap_valid=False)
    assert all(a.source != "geofence" for _, a in acts)


def test_battery_warns_then_lands_once_and_blocks_arming():
    fs = Failsafe(FailsafeParams(bat_low=0.15, bat_crit=0.07, bat_action=2))
    acts = run(fs, 0, 3, battery=lambda t: 0.2 - 0.06 * t)
    assert [(a.action, a.severity) for _, a in acts] == [("warn", M.MAV_SEVERITY_WARNING),
                                                         ("land", M.MAV_SEVERITY_CRITICAL)]
    assert "arming refused" in fs.arming_problem()


def test_a_weaker_action_never_replaces_a_stronger_one():
    fs = Failsafe(FailsafeParams(gcs_loss_action=1, gcs_loss_s=1.0, fence_hor_m=1.0, fence_action=3))
    run(fs, 0, 1.5, mocap_valid=lambda t: t < 0.5, gcs_heartbeat_t=0.0)   # descending blind
    assert fs.active_action == "descend" and fs.descending_blind
    acts = run(fs, 1.5, 3.0, mocap_valid=False, gcs_heartbeat_t=0.0)
    assert all(a.action in ("warn", "info") for _, a in acts)
    fs.user_override()            # refused while blind: still descending
    assert fs.active_action == "descend"


# --- battery model and estimate ----------------------------------------------------------------

def test_battery_estimate_follows_the_charge_under_load():
    b = Battery(BatterySpec(capacity_mah=300, initial_soc=0.5))
    mon = BatteryMonitor(BatteryParams(cells=3, r_internal_ohm=0.03, tau_s=0.5))
    hover = (0.0286,) * 4
    t = 0.0
    for k in range(4000):          # 20 s of hover at ~10 A
        b.step(hover, 0.005)
        t += 0.005
        if k % 20 == 0:
            mon.update(t, round(b.voltage, 3), round(b.current, 2))
    assert 8.0 < b.current < 12.0
    assert b.soc == pytest.approx(0.5 - b.consumed_mah / 300, abs=1e-9)
    assert mon.remaining == pytest.approx(b.soc, abs=0.02)
    sag = b.spec.cells * 3.8 - b.voltage                     # under load it reads lower ...
    assert sag > 0.2
    b.step((0.0,) * 4, 0.005)
    assert b.voltage > 3 * 3.7                               # ... and recovers at rest


def test_daq_frames_carry_the_battery_and_stay_backward_compatible():
    f = SensorFrame(time_usec=5_000_000, accel=(0.0, 0.0, 9.8), gyro=(0.0, 0.0, 0.0), mag=(0.2, 0.0, -0.4),
                    sonar_m=1.0, sonar_valid=True, mocap_p=(1.0, 2.0, 1.0), mocap_valid=True)
    old = encode_sensor_frame(new_codec(1, 200), f)
    recs, _ = split_fast(DAQ_FAST_CODEC, old)
    assert [r.get_type() for r in recs] == ["DISTANCE_SENSOR", "ATT_POS_MOCAP", "HIL_SENSOR"]
    assert not decode_sensor_datagram(old).battery_valid
    f.battery_v, f.battery_a = 11.432, 9.81
    new = encode_sensor_frame(new_codec(1, 200), f)
    recs, _ = split_fast(DAQ_FAST_CODEC, new)
    assert [r.get_type() for r in recs] == ["DISTANCE_SENSOR", "ATT_POS_MOCAP", "BATTERY_STATUS", "HIL_SENSOR"]
    g = decode_sensor_datagram(new)
    assert g.battery_v == pytest.approx(11.432) and g.battery_a == pytest.approx(9.81)
    assert g.mocap_valid and g.sonar_valid
    # a decoder that knows nothing of BATTERY_STATUS (pymavlink + an assembler ignoring it) still
    # gets the frame; ours gets the battery too
    msgs = new_codec(9, 1).parse_buffer(new)
    asm = SensorFrameAssembler()
    out = [asm.add(m) for m in msgs][-1]
    assert out.time_usec == f.time_usec and out.battery_v == pytest.approx(11.432)


def test_world_file_battery_faults_watchdog_and_their_errors():
    w = world_from_dict({"battery": {"capacity_mah": 300, "initial_soc": 0.2}, "daq": {"watchdog_s": 0.1},
                         "fault": [{"kind": "mocap_loss", "at_s": 3, "vehicle": 1},
                                   {"kind": "daq_gap", "at_s": 5, "duration_s": 0.2}]}, 2)
    assert w.battery.capacity_mah == 300 and w.daq_watchdog_s == 0.1
    assert w.faults[0].active(3.5, 1) and not w.faults[0].active(3.5, 0) and w.faults[1].active(5.1, 0)
    assert not w.faults[1].active(5.2, 0)
    for doc, what in [({"battery": {"initial_soc": 2}}, "initial_soc"), ({"battery": {"volts": 1}}, "battery.volts"),
                      ({"fault": [{"kind": "fire", "at_s": 1}]}, "kind"),
                      ({"fault": [{"kind": "daq_gap", "at_s": 1}]}, "duration"),
                      ({"fault": [{"kind": "mocap_loss", "at_s": 1, "vehicle": 3}]}, "vehicle"),
                      ({"daq": {"watchdog_s": -1}}, "watchdog")]:
        with pytest.raises(ConfigError, match=what):
            world_from_dict(doc, 2)


# --- through the real processes ------------------------------------------------------------------

OFFSETS = {"gcs_link": 800, "mocap": 810, "daq_gap": 820, "geofence": 830, "battery": 840}


@pytest.fixture(scope="module")
def flights(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("failsafes")
    return {name: run_case(name, OFFSETS[name], str(tmp / name)) for name in CASES}


def texts(r, source_words):
    return [(sev, txt) for _, sev, txt in r["statustexts"] if source_words in txt]


def check_safe_end(r, max_excursion):
    assert r["error"] is None, r["error"]
    assert r["landed"], r
    assert r["final_position_m"][2] < 0.05
    assert r["final_tilt_deg"] < 10.0
    assert r["max_excursion_m"] < max_excursion
    # the flight log marks the failsafe
    hdr, d = flightlog.read(r["flight_log"])
    bit = 1 << hdr.meta["events"].index("failsafe")
    code = hdr.meta["failsafes"].index(r["source"])
    assert (d["events"].astype(int) & bit).any() and (d["failsafe"] == code).any()


def test_gcs_link_loss_in_flight_holds_then_lands(flights):
    r = flights["gcs_link"]
    check_safe_end(r, 2.6)
    # heartbeats stop after t=4 (1 Hz, silent from 5 s); COM_DL_LOSS_T 3 s, sim time
    assert 7.0 <= r["trigger_t"] <= 7.3
    assert r["action"] == "hold -> land"
    sev = texts(r, "GCS link")
    assert sev[0][0] == M.MAV_SEVERITY_WARNING and sev[1][0] == M.MAV_SEVERITY_CRITICAL
    assert 3.0 < r["time_to_landed_s"] < 8.0        # 3 s hold, then the descent
    assert r["drift_after_trigger_m"] < 0.5          # it held where it was


def test_mocap_loss_descends_level_without_flying_away(flights):
    r = flights["mocap"]
    check_safe_end(r, 2.6)
    assert 7.15 <= r["trigger_t"] <= 7.3             # COM_POS_FS_DELAY 0.2 s after the loss at 7 s
    assert r["action"] == "descend"
    assert texts(r, "mocap lost")[0][0] == M.MAV_SEVERITY_CRITICAL
    assert r["drift_after_trigger_m"] < 1.0           # no position feedback: bounded drift
    assert r["time_to_landed_s"] < 8.0


def test_daq_gap_resets_the_estimate_and_lands(flights):
    r = flights["daq_gap"]
    check_safe_end(r, 2.8)
    assert r["trigger_t"] == pytest.approx(7.405, abs=0.006)   # the first frame after the gap
    assert r["action"] == "land"
    assert texts(r, "DAQ frames stale")[0][0] == M.MAV_SEVERITY_CRITICAL
    sitl_log = open(r["flight_log"].replace("vehicle1.qlog", "sitl.stderr")).read()
    assert "motors off (DAQ watchdog)" in sitl_log and "motors on" in sitl_log


def test_geofence_breach_returns_inside_the_fence(flights):
    r = flights["geofence"]
    check_safe_end(r, 2.5 + 0.6)                      # braking from cruise speed past the fence
    assert r["action"].startswith("rtl")
    assert texts(r, "geofence")[0][0] == M.MAV_SEVERITY_CRITICAL
    assert r["inside_fence"] and math.hypot(*r["final_position_m"][:2]) < 0.3


def test_low_battery_lands_and_is_reported(flights):
    r = flights["battery"]
    check_safe_end(r, 2.6)
    assert r["action"] == "land"
    assert texts(r, "battery critical")[0][0] == M.MAV_SEVERITY_CRITICAL
    v, a, pct = r["battery_status"]
    assert 9.5 < v < 11.5 and 0 <= pct < 10           # BATTERY_STATUS to the ground station
    mv, spct = r["sys_status_battery"]
    assert abs(mv - 1000 * v) < 300 and 0 <= spct < 10  # and SYS_STATUS's battery fields


def test_every_case_draws_its_figure(flights, tmp_path):
    for name, r in flights.items():
        path = figure(r, str(tmp_path / f"{name}.png"))
        assert open(path, "rb").read(8) == b"\x89PNG\r\n\x1a\n"

"""The whole stack through real processes and sockets: sitl + onboard + ground station.

These are the flights of the end-to-end issue: the 2 m square in lockstep with every
waypoint reached within 0.15 m, bit-identical actuator streams for one seed, and the
same flight over a pseudo-terminal serial DAQ link.
"""

import numpy as np
import pytest

from gcs import missions
from gcs.fly import fly
from gcs.launcher import SwarmSpec
from protocol import flightlog

pytestmark = pytest.mark.timeout(240)


def run(tmp_path, name, offset, seed=7, serial=False):
    plan = missions.load_default()
    spec = SwarmSpec(seed=seed, port_offset=offset, log_dir=str(tmp_path / name), serial_daq=serial)
    return fly(plan.mission, plan.home, spec)


@pytest.fixture(scope="module")
def flights(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("flights")
    return {"a": run(tmp, "a", 110), "b": run(tmp, "b", 120), "serial": run(tmp, "serial", 130, serial=True)}


def pwm(out):
    """PWM per frame up to the end of the flight (the ground station's last tick); frames
    after that depend on when the processes were stopped, not on the flight."""
    _, d = flightlog.read(out["flight_logs"][0])
    d = d[d["time_usec"] <= int(round(out["sim_time_s"] * 1e6))]
    return np.stack([d[f"pwm{i}"] for i in range(1, 5)], axis=1), d["time_usec"]


def test_square_mission_every_waypoint_within_15cm(flights):
    out = flights["a"]
    assert out["error"] is None
    assert out["waypoints_total"] == 4 and out["waypoints_reached"] == 4
    assert max(out["closest_approach_m"].values()) < 0.15
    assert out["landed"]
    assert out["rms_tracking_error_m"] < 0.1 and out["max_tracking_error_m"] < 0.3
    assert abs(out["final_position_m"][0]) < 0.15 and abs(out["final_position_m"][1]) < 0.15


def test_same_seed_gives_identical_actuator_streams(flights):
    (pa, ta), (pb, tb) = pwm(flights["a"]), pwm(flights["b"])
    assert len(ta) > 2000 and np.array_equal(ta, tb)
    assert np.array_equal(pa, pb)
    assert pa.max() > 0.02  # it flew


def test_serial_daq_link_flies_the_same_mission(flights):
    s = flights["serial"]
    assert s["waypoints_reached"] == 4 and s["landed"]
    (pa, ta), (ps, ts) = pwm(flights["a"]), pwm(s)
    # same bytes over another transport: the flight is the same, frame for frame
    assert np.array_equal(ta, ts) and np.array_equal(pa, ps)


def test_a_different_seed_gives_a_different_stream(tmp_path):
    out = run(tmp_path, "c", 140, seed=8)
    assert out["waypoints_reached"] == 4
    p7 = pwm(out)[0]
    assert p7.shape[1] == 4 and not np.array_equal(p7[:2000], pwm(run(tmp_path, "d", 150, seed=9))[0][:2000])

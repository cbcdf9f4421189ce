"""A 4-vehicle leader-follower formation through the real processes (sitl, 4 onboard,
ground station with the supervisor inside the lockstep barrier)."""

import pytest

from gcs import formation, missions
from gcs.launcher import SwarmSpec
from gcs.swarmfly import fly_formation

pytestmark = pytest.mark.timeout(300)


def test_four_quadrotors_hold_formation_while_the_leader_flies_the_square(tmp_path):
    plan = missions.load_default()
    f = formation.default(4, spacing_m=2.0)
    out = fly_formation(plan.mission, plan.home, f, SwarmSpec(port_offset=190, seed=4, log_dir=str(tmp_path)))
    assert out["error"] is None and out["landed"]
    assert out["waypoints_reached"] == out["waypoints_total"] == 4
    assert all(v["landed"] for v in out["vehicles"])
    # every edge stays within 0.6 m of d* = 2 m (or 2 sqrt(3)) while the leader flies at 1 m/s
    assert out["edge_error_max_m"] < 0.6 and out["edge_error_rms_m"] < 0.25
    # and the followers end where the formation puts them about the leader's landing point
    lead = out["vehicles"][0]["final_position_m"]
    want = f.desired_positions()
    for v in out["vehicles"][1:]:
        d = [v["final_position_m"][k] - lead[k] for k in range(2)]
        assert abs(d[0] - want[v["sysid"]][0]) < 0.35 and abs(d[1] - want[v["sysid"]][1]) < 0.35
    assert len(out["flight_logs"]) == 4

"""Formation faults (beyond the thesis): a lost follower or leader, the graph re-formed.

In-process: the re-formed graph against hand-derived structure. Through the real
processes in real time: six Qballs in the default strip of triangles, the leader flying a
mission; a follower's onboard process is killed, then the leader's; the supervisor
re-forms the formation each time and the first follower finishes the mission.
"""

import json
import math
import os
import signal
import threading
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as M

from gcs import formation as F
from gcs.launcher import Swarm, SwarmSpec
from gcs.session import VehicleSession
from gcs.supervisor import FormationSupervisor
from gcs.swarmops import LiveSupervisor
from protocol import mission as mp
from protocol.ports import PortPlan

FIVE = "formations/ch5_five.toml"


def test_a_lost_follower_is_cut_out_and_the_rest_stay_minimally_persistent():
    f = F.load(FIVE)
    g = F.reform(f, {4})
    assert [(m.id, m.role) for m in g.members] == [(1, "leader"), (2, "first"), (3, "second"), (5, "ordinary")]
    assert len(g.edges) == 3 * 4 - 6
    # V5 now senses the three survivors before it; its offsets are the shape's differences
    shape = f.desired_positions()
    for e in g.edges_of(5):
        assert np.allclose(e.offset, shape[5] - shape[e.neighbour])
    assert sorted(e.neighbour for e in g.edges_of(5)) == [1, 2, 3]


def test_a_lost_leader_hands_over_to_the_first_follower():
    f = F.load(FIVE)
    g = F.reform(f, {1})
    assert [(m.id, m.role) for m in g.members] == [(2, "leader"), (3, "first"), (4, "second"), (5, "ordinary")]
    assert [(e.follower, e.neighbour) for e in g.edges_of(3)] == [(3, 2)]
    assert np.allclose(g.edges_of(3)[0].offset, (-2.5, 4.330127018922193, 0.0))   # R*(1,3) - R*(1,2)
    sup = FormationSupervisor(f, waypoints=[(0, 0, 1), (5, 0, 1)])
    sup.k = 1
    sup.update({i: (p, (0, 0, 0)) for i, p in f.desired_positions().items()})
    sup.reform({1})
    assert sup.leader == 2 and sup.k == 1 and 1 not in sup.targets


def test_too_few_survivors_is_refused_by_count():
    with pytest.raises(F.FormationError, match="2 vehicle\\(s\\) left.*at least 4"):
        F.reform(F.load(FIVE), {1, 2, 3})
    with pytest.raises(F.FormationError, match="at least 3"):
        F.reform(F.load("formations/ch6_three.toml"), {3})


@pytest.mark.timeout(240)
def test_killing_a_follower_then_the_leader_mid_flight(tmp_path):
    f = F.default(6, spacing_m=2.0)
    offset = 860
    world = tmp_path / "world.json"
    world.write_text(json.dumps({"vehicle": [{"spawn": list(f.spawns()[m.id])} for m in f.members]}))
    spec = SwarmSpec(vehicles=6, seed=4, port_offset=offset, lockstep=False, log_dir=str(tmp_path),
                     world=str(world), bus_swarm=f"faults{os.getpid()}", roles=[m.role for m in f.members])
    swarm = Swarm(spec)
    swarm.start()
    ports = PortPlan(offset=offset)
    stop: list = []
    lines: list[str] = []
    out: dict = {}
    sup = LiveSupervisor(f, ports, altitude_m=1.5, rate_hz=20.0, bus_swarm=spec.bus_swarm)
    th = threading.Thread(target=lambda: out.update(sup.run(stop, log=lines.append)), daemon=True)
    leader = VehicleSession(0, ports)
    try:
        assert leader.connect(timeout=30)
        for i in range(1, 6):      # every process up (start-up is slow on a loaded machine)
            probe = VehicleSession(i, ports)
            assert probe.connect(timeout=30), f"vehicle {i + 1} not up"
            probe.close()
        th.start()

        def wait_for(pred, timeout, what):
            deadline = time.monotonic() + timeout
            while time.monotonic() < deadline:
                leader.drain()
                if pred():
                    return
                time.sleep(0.1)
            raise AssertionError(f"{what} within {timeout} s; supervisor said: {lines}")

        wait_for(lambda: any("engaged" in x for x in lines), 60, "formation engaged")
        # a slow leg east for the leader (on its local frame: home is its spawn)
        home = leader.conn.wait_for("HOME_POSITION", timeout=5)
        lat0, lon0, alt0 = home.latitude * 1e-7, home.longitude * 1e-7, home.altitude * 1e-3
        items = []
        for k, east in enumerate((0.0, 3.0, 6.0, 9.0)):
            lat = lat0
            lon = lon0 + math.degrees(east / (6378137.0 * math.cos(math.radians(lat0))))
            items.append(mp.MissionItem(k, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_CMD_NAV_WAYPOINT,
                                        int(k == 0), 1, 0.0, 0.5, 0.0, math.nan, int(round(lat * 1e7)),
                                        int(round(lon * 1e7)), 1.5))
        mp.upload(leader.conn, items)
        assert leader.conn.command_long(M.MAV_CMD_MISSION_START, 0, 0) == M.MAV_RESULT_ACCEPTED
        wait_for(lambda: 1 in leader.view.reached, 40, "the leader reached item 1")

        swarm.onboard[5].send_signal(signal.SIGKILL)           # follower V6
        wait_for(lambda: any("recovered" in x for x in lines), 40, "re-formed and recovered after losing V6")
        swarm.onboard[0].send_signal(signal.SIGKILL)           # the leader V1
        leader.close()
        leader = VehicleSession(1, ports)                       # watch the new leader
        assert leader.connect(timeout=5)
        wait_for(lambda: 3 in leader.view.reached, 90, "the new leader V2 finished the mission")
        wait_for(lambda: sum("recovered" in x for x in lines) >= 2, 40, "recovered after losing V1")
    finally:
        stop.append(1)
        th.join(timeout=15)
        leader.close()
        swarm.stop()
    ev = out["events"]
    assert [e["lost"] for e in ev] == [[6], [1]], ev
    assert all(e["reformed"] for e in ev)
    assert ev[1]["leader"] == 2 and ev[1]["new_leader_action"].startswith("continues the mission")
    for e in ev:
        assert e["detected_after_s"] < 2.5                      # lost_s = 1.5 s plus a tick
        assert e["recovered_s"] is not None and e["recovered_s"] < 30.0
    assert out["formation"]["members"] == [(2, "leader"), (3, "first"), (4, "second"), (5, "ordinary")]
    assert len(out["formation"]["edges"]) == 3 * 4 - 6

"""Mission files: QGroundControl .plan and plain waypoint lists -> MissionItems, and back."""

from __future__ import annotations

import json
import math

import pytest
from pymavlink.dialects.v20 import common as M

from gcs.missions import (DEFAULT_HOME, DEFAULT_PLAN, MissionFileError, load, load_default, parse_plan,
                          parse_waypoints, save_plan, to_plan)
from protocol import frames
from protocol.mission import FENCE, RALLY, local_enu, validate

SQUARE = [(0, 0, 1), (2, 0, 1), (2, 2, 1), (0, 2, 1), (0, 0, 1), (0, 0, 0)]


def test_default_plan_is_the_documented_square():
    data = json.loads(DEFAULT_PLAN.read_text())
    mission = data["mission"]
    assert data["fileType"] == "Plan" and isinstance(data["groundStation"], str)
    assert mission["plannedHomePosition"] == [43.4723, -80.5449, 330.0]
    items = mission["items"]
    assert [i["command"] for i in items] == [22, 16, 16, 16, 16, 21]  # takeoff, 4 waypoints, land
    assert all(i["frame"] == M.MAV_FRAME_GLOBAL_RELATIVE_ALT and i["type"] == "SimpleItem" for i in items)
    home = mission["plannedHomePosition"]
    for item, want in zip(items, SQUARE):
        lat, lon, alt = item["params"][4:7]
        e, n, u = frames.geodetic_to_enu(lat, lon, home[2] + alt, *home)
        # the file's lat/lon reproduce the local square to far better than 1 mm
        assert math.dist((e, n, u), want) < 1e-6, (item, want)
    assert items[0]["params"][3] is None  # yaw NaN ("keep heading") is null in QGC's JSON


def test_default_plan_loads_and_validates():
    plan = load_default()
    assert plan.home == DEFAULT_HOME and plan.fence == [] and plan.rally == []
    assert validate(plan.mission, home=plan.home) == []
    for pos, want in zip(plan.local_positions(), SQUARE):
        assert math.dist(pos, want) < 6e-3  # degE7 quantisation of MISSION_ITEM_INT
    local = load_default(local=True)  # LOCAL_ENU items: metres*1e4
    assert all(it.frame == M.MAV_FRAME_LOCAL_ENU for it in local.mission)
    for it, want in zip(local.mission, SQUARE):
        assert math.dist(local_enu(it, *DEFAULT_HOME), want) < 1e-4


def _plan_with(*items, home=(47.3977, 8.5456, 488.0)):
    return {"fileType": "Plan", "groundStation": "QGroundControl", "version": 1,
            "mission": {"items": list(items), "plannedHomePosition": list(home), "version": 2}}


def _simple(cmd=16, frame=3, params=None):
    return {"type": "SimpleItem", "command": cmd, "frame": frame, "autoContinue": True, "doJumpId": 1,
            "params": params if params is not None else [0, 0, 0, None, 47.3978, 8.5457, 10]}


def test_qgc_plan_items_and_home():
    plan = parse_plan(_plan_with(_simple(22), _simple(), _simple(20, 2, [0] * 7)))
    assert plan.home == (47.3977, 8.5456, 488.0)
    a, b, c = plan.mission
    assert (a.command, a.seq, a.current) == (22, 0, 1) and (b.seq, b.current) == (1, 0)
    assert (b.x, b.y, b.z) == (473978000, 85457000, 10.0) and math.isnan(b.param4)
    assert c.command == M.MAV_CMD_NAV_RETURN_TO_LAUNCH and c.frame == M.MAV_FRAME_MISSION


def test_complex_item_refused_by_name():
    survey = {"type": "ComplexItem", "complexItemType": "survey", "version": 5}
    with pytest.raises(MissionFileError) as err:
        parse_plan(_plan_with(_simple(22), survey), source="field.plan")
    msg = str(err.value)
    assert "field.plan" in msg and "mission item 1" in msg and "ComplexItem" in msg and "survey" in msg


@pytest.mark.parametrize("mutate, expect", [
    (lambda d: d.update(fileType="Mission"), "not a QGroundControl plan"),
    (lambda d: d["mission"]["items"][1]["params"].__setitem__(4, "abc"), "mission item 1: params[4] (latitude)"),
    (lambda d: d["mission"]["items"][1].update(params=[0, 0, 0]), "mission item 1: field params"),
    (lambda d: d["mission"]["items"][1].update(command="16"), "mission item 1: field command"),
    (lambda d: d["mission"]["items"][0]["params"].__setitem__(4, 95.0), "mission item 0 (NAV_TAKEOFF): x (latitude)"),
    (lambda d: d["mission"]["items"][1].update(command=M.MAV_CMD_NAV_LOITER_UNLIM), "mission item 1 (NAV_LOITER_UNLIM): command"),
    (lambda d: d["mission"]["items"][1]["params"].__setitem__(6, None), "mission item 1 (NAV_WAYPOINT): z (altitude)"),
    (lambda d: d["mission"]["items"][1]["params"].__setitem__(5, 9.5), "y (longitude)"),  # ~73 km east
    (lambda d: d["mission"]["items"][1].update(type="Weird"), "unknown item type"),
    (lambda d: d["mission"].update(plannedHomePosition=[1, 2]), "plannedHomePosition"),
])
def test_plan_errors_name_item_and_field(mutate, expect):
    doc = _plan_with(_simple(22), _simple())
    mutate(doc)
    with pytest.raises(MissionFileError) as err:
        parse_plan(doc, source="x.plan")
    assert expect in str(err.value)


def test_fence_and_rally_sections():
    doc = _plan_with(_simple(22))
    doc["geoFence"] = {"version": 2, "polygons": [
        {"inclusion": True, "version": 1,
         "polygon": [[47.3976, 8.5455], [47.3976, 8.5458], [47.3979, 8.5458], [47.3979, 8.5455]]}],
        "circles": [{"inclusion": False, "version": 1, "circle": {"center": [47.3978, 8.5456], "radius": 5.0}}]}
    doc["rallyPoints"] = {"version": 2, "points": [[47.3980, 8.5457, 15.0]]}
    plan = parse_plan(doc)
    assert [f.command for f in plan.fence] == [5001] * 4 + [5004]
    assert all(f.mission_type == FENCE for f in plan.fence) and plan.fence[0].param1 == 4
    assert plan.fence[4].param1 == 5.0
    assert [(r.command, r.mission_type, r.z) for r in plan.rally] == [(5100, RALLY, 15.0)]
    assert validate(plan.fence, FENCE, plan.home) == [] and validate(plan.rally, RALLY, plan.home) == []
    # and back
    back = parse_plan(to_plan(plan.mission, plan.home, plan.fence, plan.rally))
    assert back.fence == plan.fence and back.rally == plan.rally


def test_to_plan_round_trip(tmp_path):
    plan = load_default()
    path = tmp_path / "copy.plan"
    save_plan(path, plan.mission, plan.home)
    text = path.read_text()
    assert "NaN" not in text and "null" in text  # strict JSON, QGC's NaN convention
    again = load(path)
    assert again.mission == plan.mission and again.home == plan.home
    doc = json.loads(text)
    for key in ("cruiseSpeed", "hoverSpeed", "firmwareType", "vehicleType", "plannedHomePosition", "items"):
        assert key in doc["mission"]


def test_relocated_keeps_local_offsets():
    plan = load_default()
    moved = plan.relocated((47.3977, 8.5456, 488.0))
    assert moved.home == (47.3977, 8.5456, 488.0)
    for a, b in zip(plan.local_positions(), moved.local_positions()):
        assert math.dist(a, b) < 1.2e-2  # two degE7 quantisations
    assert moved.mission[1].x != plan.mission[1].x


WAYPOINTS_TXT = """\
# a square, written by hand
takeoff 1.0
2 0 1        # east
2 2 1 3.0    # hold 3 s
speed 0.5
0 2 1
delay 2
0 0 1
land
"""


def test_text_waypoints():
    plan = parse_waypoints(WAYPOINTS_TXT, "square.txt")
    cmds = [it.command for it in plan.mission]
    assert cmds == [22, 16, 16, 178, 16, 93, 16, 21]
    assert plan.mission[2].param1 == 3.0 and plan.mission[3].param2 == 0.5
    assert plan.mission[5].param1 == 2.0
    pos = [p for p, it in zip(plan.local_positions(), plan.mission) if it.frame != M.MAV_FRAME_MISSION]
    for p, want in zip(pos, [(0, 0, 1), (2, 0, 1), (2, 2, 1), (0, 2, 1), (0, 0, 1), (0, 0, 0)]):
        assert math.dist(p, want) < 6e-3
    assert validate(plan.mission, home=plan.home) == []
    # about another home the same local square
    other = parse_waypoints(WAYPOINTS_TXT, home=(47.3977, 8.5456, 488.0), local=True)
    assert other.mission[1].frame == M.MAV_FRAME_LOCAL_ENU and (other.mission[1].x, other.mission[1].y) == (20000, 0)


@pytest.mark.parametrize("text, expect", [
    ("1 2\n", "line 1: expected \"X Y Z [HOLD_S]\""),
    ("1 2 3\n1 abc 3\n", "line 2: field y: 'abc' is not a number"),
    ("takeoff\n", "line 1: expected \"takeoff ALT\""),
    ("0 0 1\nland 3\n", "line 2"),
    ("fly 1 2 3\n", "line 1: unknown keyword 'fly'"),
    ("1 2 nan\n", "line 1: field z is not finite"),
    ("0 0 1\n99999 0 1\n", "line 2: field x: (99999, 0) is 99999 m from home"),
    ("0 0 1\n0 -20000 1\n", "line 2: field y:"),
    ("[[0, 0, 1], [0, 0, 20000]]", "waypoint 1: field z: 20000 m"),
    ("0 0 1 -4\n", "line 1: param1: NAV_WAYPOINT: -4 is negative"),
    ("[[1, 2, 3], [1, 2]]", "waypoint 1: must be [x, y, z]"),
    ("[[1, 2, \"3\"]]", "waypoint 0: z must be a number"),
])
def test_waypoint_errors_name_line_and_field(text, expect):
    with pytest.raises(MissionFileError) as err:
        parse_waypoints(text, "wp.txt")
    assert expect in str(err.value) and "wp.txt" in str(err.value)


def test_json_waypoint_list(tmp_path):
    path = tmp_path / "wps.json"
    path.write_text("[[2, 0, 1], [2, 2, 1, 1.5]]")
    plan = load(path)
    assert [it.command for it in plan.mission] == [16, 16] and plan.mission[1].param1 == 1.5
    assert math.dist(plan.local_positions()[1], (2, 2, 1)) < 6e-3


def test_load_reports_unreadable_files(tmp_path):
    with pytest.raises(MissionFileError, match="cannot read"):
        load(tmp_path / "missing.plan")
    bad = tmp_path / "bad.plan"
    bad.write_text('{"fileType": "Plan",\n "mission": }')
    with pytest.raises(MissionFileError, match="bad.plan: line 2: invalid JSON"):
        load(bad)

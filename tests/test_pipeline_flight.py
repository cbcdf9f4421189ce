"""The onboard pipeline flies the plant in-process: arm, mission (square), land, disarm."""

import math

from onboard.commander import Commander
from onboard.control import registry
from onboard.estimation.estimator import EstimatorParams, StateEstimator
from onboard.navigator import CMD_CHANGE_SPEED, CMD_WAYPOINT, NavItem, Navigator
from onboard.vehicle import VehiclePipeline
from protocol.modes import FlightMode
from sitl.qball import QballParams, QballPlant
from sitl.sensors import SensorSpec, SensorSuite

SQUARE = [(2.0, 0.0, 1.0), (2.0, 2.0, 1.0), (0.0, 2.0, 1.0), (0.0, 0.0, 1.0)]


def make(filter_name="kalman", inertia_scale=1.0):
    nav = Navigator()
    pipe = VehiclePipeline(registry.create("baseline"), StateEstimator(EstimatorParams(attitude_filter=filter_name)),
                           nav, Commander(nav))
    plant = QballPlant([QballParams().off_nominal(inertia_scale)])
    return pipe, plant, SensorSuite(SensorSpec(), 5, 0)


def step(pipe, plant, sens, k):
    f = sens.sample(k * 5000, plant.state(0), plant.acceleration(0), 9.81)
    out = pipe.on_frame(f)
    plant.step([out.pwm], 0.005)
    return f


def test_square_mission_in_process():
    pipe, plant, sens = make(inertia_scale=1.2)
    items = []
    for i, p in enumerate(SQUARE):
        items.append(NavItem(seq=len(items), command=CMD_WAYPOINT, position=p))
        items.append(NavItem(seq=len(items), command=CMD_CHANGE_SPEED, speed_mps=1.0))
    pipe.nav.set_mission(items)
    reached, closest = [], [math.inf] * 4
    k = 0
    step(pipe, plant, sens, k)
    c = pipe.commander
    assert c.arm(pipe.est)[0] == 0
    assert c.mission_start(pipe.est)[0] == 0
    while k < 200 * 60:
        k += 1
        step(pipe, plant, sens, k)
        reached += [s for kind, s in pipe.record.events if kind == "reached"]
        p = plant.state(0)["p"]
        closest = [min(c_, math.dist(p, w)) for c_, w in zip(closest, SQUARE)]
        if c.mode == FlightMode.AUTO_LOITER and pipe.nav.task == "hold":
            break
    assert reached == list(range(len(items)))          # every item, the last included
    assert max(closest) < 0.15                         # every waypoint flown within 0.15 m
    assert c.land(pipe.est)[0] == 0
    for _ in range(200 * 20):
        k += 1
        step(pipe, plant, sens, k)
        if not c.armed:
            break
    st = plant.state(0)
    assert not c.armed and st["on_ground"]
    assert abs(st["euler"][0]) < 0.1 and abs(st["euler"][1]) < 0.1
    assert plant.touchdown_speed_mps[0] < 0.6


def test_duplicate_frame_gets_the_same_answer_and_changes_nothing():
    pipe, plant, sens = make()
    f = sens.sample(0, plant.state(0), (0, 0, 0), 9.81)
    a = pipe.on_frame(f)
    n = pipe.frames
    assert pipe.on_frame(f) is a and pipe.frames == n
    older = sens.sample(0, plant.state(0), (0, 0, 0), 9.81)
    f2 = sens.sample(5000, plant.state(0), (0, 0, 0), 9.81)
    pipe.on_frame(f2)
    assert pipe.on_frame(older) is None

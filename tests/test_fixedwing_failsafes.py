"""Fixed-wing failsafes (onboard/fixedwing.py): the quadrotor's rules with an aircraft's
actions -- circle where it is, circle over home instead of landing, a level blind circle
without a position. Closed loop in-process (the chapter-6 plant, the onboard pipeline), and
once through the real processes. Port offset 1160 is this file's."""

import math

from pymavlink.dialects.v20 import common as M

from gcs import lockstep
from gcs.launcher import SwarmSpec
from gcs.missions import parse_waypoints
from onboard.failsafe import DLL_HOLD_LAND, Failsafe, FailsafeParams
from onboard.fixedwing import LOITER_BLIND_W_RADPS, FixedWingPipeline
from protocol import flightlog
from protocol import mission as mp
from protocol.daq import SensorFrame
from protocol.modes import FlightMode
from sitl.fixedwing import FixedWingParams, FixedWingPlant

H = 0.005
ALT = 100.0


class Flight:
    """The plant flown by the pipeline; ``mocap`` and ``gcs`` switch the position source and
    the ground station's heartbeats."""

    def __init__(self, params: FailsafeParams):
        self.plant = FixedWingPlant(FixedWingParams())
        self.plant.set_state(p=(0.0, 0.0, ALT), psi=0.0)
        self.pipe = FixedWingPipeline(failsafe=Failsafe(params))
        self.k = 0
        self.mocap = self.gcs = True
        self.track: list[tuple[float, tuple, tuple]] = []   # (t, true p, command)

    def fly(self, seconds: float) -> None:
        for _ in range(int(round(seconds / H))):
            s = self.plant.state()
            f = SensorFrame(self.k * 5000, accel=(0.0, 0.0, 9.81), gyro=(0.0, 0.0, s["w"]), mag=(1.0, 0.0, 0.0),
                            mocap_p=s["p"], mocap_euler=(0.0, 0.0, s["psi"]), mocap_valid=self.mocap)
            if self.gcs:
                self.pipe.gcs_heartbeat(f.t)
            out = self.pipe.on_frame(f)
            u = out.pwm[:3]
            assert 5.0 <= u[0] <= 8.0 and abs(u[1]) <= 1.2, u          # Table 6.1
            self.plant.step(u, H)
            self.track.append((f.t, s["p"], u))
            self.k += 1

    def texts(self) -> list[str]:
        """Everything the vehicle would have sent as STATUSTEXT (never drained here)."""
        c = self.pipe.commander
        return [t for _, t in c.alerts] + list(c.events)

    def horizontal_from(self, c, since_s: float) -> float:
        t_end = self.track[-1][0]
        return max(math.hypot(p[0] - c[0], p[1] - c[1]) for t, p, _ in self.track if t >= t_end - since_s)


def start(params: FailsafeParams, target=(250.0, 0.0, ALT)) -> Flight:
    fl = Flight(params)
    fl.fly(0.1)
    c = fl.pipe.commander
    assert c.arm(fl.pipe.est)[0] == M.MAV_RESULT_ACCEPTED
    assert c.reposition(fl.pipe.est, target)[0] == M.MAV_RESULT_ACCEPTED
    return fl


def test_gcs_link_loss_circles_where_it_is_then_over_home_instead_of_landing():
    fl = start(FailsafeParams(gcs_loss_action=DLL_HOLD_LAND, gcs_loss_s=5.0, gcs_hold_s=20.0))
    fl.fly(30.0)                       # out towards (250, 0)
    fl.gcs = False
    lost_at = fl.track[-1][1]
    fl.fly(5.5)
    c = fl.pipe.commander
    assert c.mode == FlightMode.AUTO_LOITER and any("GCS link lost" in t for t in fl.texts())
    fl.fly(19.5)                       # holding: circling near where the link went
    assert fl.horizontal_from(lost_at, 15.0) < 80.0
    fl.fly(120.0)                      # the hold's 20 s are over: home, and circle there
    assert c.mode == FlightMode.AUTO_RTL and c.armed
    assert "GCS link still lost after 20 s hold: circling home" in fl.texts()
    assert fl.horizontal_from((0.0, 0.0), 40.0) < 80.0
    assert all(abs(p[2] - ALT) < 2.0 for _, p, _ in fl.track)
    assert fl.pipe.record.failsafe == 1                           # gcs_link in the flight log


def test_mocap_loss_flies_a_level_blind_circle_then_holds_when_the_position_returns():
    fl = start(FailsafeParams())
    fl.fly(20.0)
    fl.mocap = False
    lost_at = fl.track[-1][1]
    fl.fly(60.0)
    c = fl.pipe.commander
    assert fl.pipe.nav.task == "loiter_blind" and any(t.endswith("circling level") for t in fl.texts())
    v_c, w_c, z_c = fl.track[-1][2]
    assert (v_c, w_c) == (5.0, LOITER_BLIND_W_RADPS) and abs(z_c - ALT) < 1.0
    radius = 5.0 / LOITER_BLIND_W_RADPS
    assert fl.horizontal_from(lost_at, 55.0) < 2 * radius + 10.0      # no fly-away
    assert c.rtl(fl.pipe.est)[0] == M.MAV_RESULT_DENIED             # needs a position
    fl.mocap = True
    fl.fly(1.0)
    assert fl.pipe.nav.task == "hold" and any("regained" in t for t in fl.texts())
    assert c.rtl(fl.pipe.est)[0] == M.MAV_RESULT_ACCEPTED


def test_geofence_returns_home():
    fl = start(FailsafeParams(fence_hor_m=150.0))
    fl.fly(60.0)
    c = fl.pipe.commander
    assert c.mode == FlightMode.AUTO_RTL and any("geofence" in t for t in fl.texts())
    assert max(math.hypot(p[0], p[1]) for _, p, _ in fl.track) < 150.0 + 60.0
    fl.fly(60.0)
    assert fl.horizontal_from((0.0, 0.0), 30.0) < 80.0


class SilentGroundStation:
    """Lockstep script: upload a waypoint far out, arm, start the mission, heartbeat until
    ``silent_at``, then listen only."""

    def __init__(self, silent_at: float, end_at: float):
        self.silent_at, self.end_at = silent_at, end_at
        self.plan = parse_waypoints("300 0 100\n", source="test")
        self.phase = "connect"
        self.done = False
        self.truth: list[tuple[float, tuple]] = []
        self.modes: list[tuple[float, object]] = []
        self._hb = -1.0

    def on_tick(self, tick, sessions):
        s = sessions[0]
        tr = tick.truth.get(s.sysid)
        if tr is not None:
            self.truth.append((tick.t, tr.p))
        self.modes.append((tick.t, s.view.mode))
        if tick.t < self.silent_at and tick.t - self._hb >= 1.0:
            s.conn.heartbeat()
            self._hb = tick.t
        if self.phase == "connect" and s.view.heartbeat and s.view.sensors_healthy & M.MAV_SYS_STATUS_PREARM_CHECK:
            mp.upload(s.conn, self.plan.mission)
            assert s.conn.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
            assert s.conn.command_long(M.MAV_CMD_MISSION_START, 0, 0) == M.MAV_RESULT_ACCEPTED
            self.phase = "fly"
        self.done = tick.t >= self.end_at


def test_through_the_processes_a_silent_ground_station_sends_the_aircraft_home(tmp_path):
    """sitl + onboard --type fixedwing in lockstep, NAV_DLL_ACT 2 (return) set by --param:
    the ground station goes silent on the way out; the aircraft turns for home and circles it."""
    world = tmp_path / "world.json"
    world.write_text('{"vehicle": [{"spawn": [0.0, 0.0, 100.0]}]}')
    spec = SwarmSpec(port_offset=1160, log_dir=str(tmp_path), world=str(world), vehicle_type="fixedwing",
                     onboard_params=["NAV_DLL_ACT=2", "COM_DL_LOSS_T=3"], tick_hz=10.0,
                     home=tuple(parse_waypoints("300 0 100\n").home))
    script = SilentGroundStation(silent_at=25.0, end_at=150.0)
    lockstep.run(spec, script, tick_timeout_s=30.0)
    far = max(p[0] for t, p in script.truth if t <= 25.0)
    assert far > 80.0, "it never flew out"
    lost = [t for t, m in script.modes if m == FlightMode.AUTO_RTL]
    assert lost and 27.0 < lost[0] < 30.0, lost[:3]               # ~1 s heartbeat + 3 s COM_DL_LOSS_T
    end = [p for t, p in script.truth if t >= 110.0]
    assert max(math.hypot(p[0], p[1]) for p in end) < 80.0          # circling home
    assert all(abs(p[2] - ALT) < 3.0 for _, p in script.truth)
    hdr, d = flightlog.read(str(tmp_path / "vehicle1.qlog"))
    assert (d["failsafe"] == hdr.meta["failsafes"].index("gcs_link")).any()

"""MAVSDK interoperability: the native ``mavsdk`` 4.x binding flies our SITL vehicle.

A real-time SITL swarm of one vehicle (port offset 60, so a developer's swarm on the
default ports is left alone) and MAVSDK listening where PX4 clients listen, on
udp 14540 + offset. MAVSDK must discover the system, read telemetry and parameters,
upload a square mission with the Mission plugin, fly it to "finished", land with
Action and see the vehicle landed and disarmed; and Action.takeoff() must climb to
MIS_TAKEOFF_ALT, Action.goto_location() must reposition, Action.land() must land.

Every wait has a wall-clock deadline derived from the simulated duration and the
speed factor; MAVSDK's own timeouts are wall-clock (commands fail after ~2 s), so the
speed factor is kept modest.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import pytest

mavsdk = pytest.importorskip("mavsdk")
if int(getattr(mavsdk, "__version__", "0").split(".")[0] or 0) < 4:  # pragma: no cover
    pytest.skip("needs the native mavsdk >= 4 binding (not the gRPC MAVSDK-Python)",
                allow_module_level=True)

from mavsdk import ComponentType, Configuration, ConnectionResult, LogLevel, Mavsdk  # noqa: E402
from mavsdk.plugins.action import Action  # noqa: E402
from mavsdk.plugins.info import Info  # noqa: E402
from mavsdk.plugins.mission import Mission, MissionItem, MissionPlan  # noqa: E402
from mavsdk.plugins.param import Param  # noqa: E402
from mavsdk.plugins.telemetry import FlightMode, LandedState, Telemetry  # noqa: E402

from gcs.launcher import Swarm, SwarmSpec  # noqa: E402
from onboard.control import registry  # noqa: E402
from onboard.telemetry import Home  # noqa: E402
from protocol.ports import PortPlan  # noqa: E402

OFFSET = 60                 # ports 14600 (MAVSDK), 14640 (vehicle), 4620 (DAQ), ...
SPEED = 2.0                 # simulation runs at 2x wall clock
EARTH_R = 6_371_000.0       # independent of protocol.frames on purpose (flat earth is plenty)
SQUARE_NE = [(0.6, 0.6), (0.6, -0.6), (-0.6, -0.6), (-0.6, 0.6)]   # north, east (m) from home
ALT_REL = 1.0


def wall(sim_s: float, margin_s: float = 3.0) -> float:
    """Wall-clock budget for something that takes ``sim_s`` of simulated time."""
    return sim_s / SPEED + margin_s


def wait_until(pred: Callable[[], Any], timeout_s: float, what: str, poll_s: float = 0.05,
               state: Callable[[], str] = lambda: "") -> Any:
    deadline = time.monotonic() + timeout_s
    while True:
        v = pred()
        if v:
            return v
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s:.1f} s waiting for {what}. {state()}")
        time.sleep(poll_s)


def ne_from_home(lat: float, lon: float, home) -> tuple[float, float]:
    n = math.radians(lat - home.latitude_deg) * EARTH_R
    e = math.radians(lon - home.longitude_deg) * EARTH_R * math.cos(math.radians(home.latitude_deg))
    return n, e


def latlon_at(n: float, e: float, home) -> tuple[float, float]:
    lat = home.latitude_deg + math.degrees(n / EARTH_R)
    lon = home.longitude_deg + math.degrees(e / (EARTH_R * math.cos(math.radians(home.latitude_deg))))
    return lat, lon


@dataclass
class Vehicle:
    """One SITL vehicle seen through MAVSDK, with what its subscriptions recorded."""

    swarm: Swarm
    mavsdk: Mavsdk
    system: Any
    telemetry: Telemetry
    action: Action
    param: Param
    mission: Mission
    info: Info
    positions: list = field(default_factory=list)    # (wall t, lat, lon, relative alt)
    modes: list = field(default_factory=list)
    landed: list = field(default_factory=list)
    progress: list = field(default_factory=list)     # (current, total)
    log: list = field(default_factory=list)          # MAVSDK log lines

    def state(self) -> str:
        t = self.telemetry
        p = t.position()
        pr = self.mission.mission_progress()
        return (f"MAVSDK sees: armed={t.armed()} mode={FlightMode(t.flight_mode()).name} "
                f"landed={LandedState(t.landed_state()).name} in_air={t.in_air()} "
                f"rel_alt={p.relative_altitude_m:.2f} progress={pr.current}/{pr.total}; "
                f"dead processes: {self.swarm.dead() or 'none'}; "
                f"last MAVSDK log: {self.log[-5:]}")

    def wait(self, pred, timeout_s, what):
        return wait_until(pred, timeout_s, what, state=self.state)

    def ne(self, lat: float, lon: float) -> tuple[float, float]:
        return ne_from_home(lat, lon, self.telemetry.home())

    def wait_landed_disarmed(self, sim_s: float) -> None:
        t = self.telemetry
        self.wait(lambda: not t.armed() and t.landed_state() == LandedState.ON_GROUND
                  and not t.in_air(), wall(sim_s), "landed and disarmed")


@pytest.fixture
def vehicle():
    ports = PortPlan(offset=OFFSET)
    swarm = Swarm(SwarmSpec(vehicles=1, lockstep=False, speed=SPEED, port_offset=OFFSET))
    log: list = []

    def on_log(level, message, file, line):
        log.append(f"{level.name}: {message}")
        return level < LogLevel.WARN   # keep warnings and errors on stderr, swallow the rest

    mavsdk.log_subscribe(on_log)
    m = None
    try:
        swarm.start()
        m = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        # where PX4 API clients listen (udpin://0.0.0.0:14540+offset works too; loopback is enough here)
        url = f"udpin://127.0.0.1:{ports.api_remote(0)}"
        r = m.add_any_connection(url)
        assert r == ConnectionResult.SUCCESS, f"MAVSDK could not listen on {url}: {r!r} (port in use?)"
        system = m.first_autopilot(15.0)
        assert system is not None, f"MAVSDK discovered no autopilot on {url}; dead: {swarm.dead()}; log: {log[-5:]}"
        v = Vehicle(swarm, m, system, Telemetry(system), Action(system), Param(system), Mission(system),
                    Info(system), log=log)
        v.telemetry.subscribe_position(
            lambda p, _ud: v.positions.append((time.monotonic(), p.latitude_deg, p.longitude_deg,
                                                p.relative_altitude_m)))
        v.telemetry.subscribe_flight_mode(lambda fm, _ud: v.modes.append(FlightMode(fm)))
        v.telemetry.subscribe_landed_state(lambda ls, _ud: v.landed.append(LandedState(ls)))
        v.mission.subscribe_mission_progress(lambda pr, _ud: v.progress.append((pr.current, pr.total)))
        # ready: home known, local position valid, arming checks pass (DAQ frames flowing)
        v.wait(lambda: (lambda h: h.is_home_position_ok and h.is_local_position_ok and h.is_armable)(
            v.telemetry.health()), 10.0, "health: home, local position, armable")
        yield v
    finally:
        if m is not None:
            m.destroy()
        mavsdk.log_unsubscribe()
        swarm.stop()


def _dedup(seq):
    out = []
    for x in seq:
        if not out or out[-1] != x:
            out.append(x)
    return out


@pytest.mark.timeout(80)
def test_mavsdk_flies_a_mission(vehicle):
    v = vehicle
    t, act, par, mis = v.telemetry, v.action, v.param, v.mission
    t_start = time.monotonic()

    # -- discovery and telemetry on the ground -------------------------------------------
    assert v.system.get_system_id() == 1
    # MAVSDK's speed factor (ATTITUDE time stamps vs its wall clock); its first samples include
    # the start-up burst of frames, so give its averaging window a moment
    v.wait(lambda: abs(v.info.get_speed_factor() - SPEED) < 0.15 * SPEED, 3.0, f"speed factor {SPEED:g}")
    home = t.home()
    ref = Home()
    assert home.latitude_deg == pytest.approx(ref.lat_deg, abs=1e-6)
    assert home.longitude_deg == pytest.approx(ref.lon_deg, abs=1e-6)
    assert home.absolute_altitude_m == pytest.approx(ref.alt_m, abs=0.01)
    p = t.position()
    assert math.hypot(*ne_from_home(p.latitude_deg, p.longitude_deg, home)) < 0.1
    assert abs(p.relative_altitude_m) < 0.1
    assert not t.armed()
    assert t.landed_state() == LandedState.ON_GROUND and not t.in_air()
    assert t.flight_mode() == FlightMode.HOLD

    # -- parameters: a REAL32 read/set, an INT32 read (byte-wise encoding) --------------
    assert par.get_param_float("MIS_TAKEOFF_ALT") == pytest.approx(1.0)
    par.set_param_float("MIS_TAKEOFF_ALT", 1.2)
    assert par.get_param_float("MIS_TAKEOFF_ALT") == pytest.approx(1.2)
    assert act.get_takeoff_altitude() == pytest.approx(1.2)   # MAVSDK reads MIS_TAKEOFF_ALT for PX4
    registry.names()
    assert par.get_param_int("CTRL_TYPE") == registry.CONTROLLERS["baseline"][0]

    # -- upload: 4 waypoints of a 1.2 m square around home at 1 m ---------------------------
    wps = [latlon_at(n, e, home) for n, e in SQUARE_NE]
    items = [MissionItem(latitude_deg=lat, longitude_deg=lon, relative_altitude_m=ALT_REL,
                         speed_m_s=1.0, is_fly_through=False, acceptance_radius_m=0.15)
             for lat, lon in wps]
    mis.upload_mission(MissionPlan(items))     # MAVSDK adds DO_CHANGE_SPEED after each: 8 items
    got = mis.download_mission().mission_items
    assert len(got) == len(items)
    for a, b in zip(got, items):
        assert a.latitude_deg == pytest.approx(b.latitude_deg, abs=2e-7)
        assert a.longitude_deg == pytest.approx(b.longitude_deg, abs=2e-7)
        assert a.relative_altitude_m == pytest.approx(ALT_REL)
        assert a.speed_m_s == pytest.approx(1.0)

    # -- arm, start (DO_SET_MODE AUTO.MISSION), fly to "finished" ----------------------------
    act.arm()
    v.wait(t.armed, 3.0, "armed")
    n_pos = len(v.positions)
    mis.start_mission()
    v.wait(mis.is_mission_finished, wall(40.0), "MAVSDK to report the mission finished")
    flown = v.positions[n_pos:]

    assert v.progress and v.progress[-1] == (len(items), len(items))
    currents = [c for c, _ in v.progress if c >= 0]
    assert currents == sorted(currents)                        # never went backwards
    assert set(range(len(items) + 1)) <= set(currents)         # every item became current, then done
    assert FlightMode.MISSION in v.modes
    assert LandedState.TAKING_OFF in v.landed and LandedState.IN_AIR in v.landed
    assert t.in_air()
    # every waypoint flown through, at the commanded altitude (MAVSDK's own position telemetry)
    for (lat, lon), (n_wp, e_wp) in zip(wps, SQUARE_NE):
        d, alt = min((math.hypot(*(a - b for a, b in zip(ne_from_home(la, lo, home), (n_wp, e_wp)))), ra)
                     for _, la, lo, ra in flown)
        assert d < 0.2, f"waypoint ({n_wp}, {e_wp}) missed by {d:.2f} m"
        assert alt == pytest.approx(ALT_REL, abs=0.15)
    # it holds at the last waypoint once finished
    n, e = v.ne(t.position().latitude_deg, t.position().longitude_deg)
    assert math.hypot(n - SQUARE_NE[-1][0], e - SQUARE_NE[-1][1]) < 0.25

    # -- land with Action ----------------------------------------------------------------------
    act.land()
    v.wait(lambda: LandedState.LANDING in v.landed, wall(3.0), "landed state LANDING")
    v.wait_landed_disarmed(15.0)
    p = t.position()
    assert abs(p.relative_altitude_m) < 0.1
    n, e = v.ne(p.latitude_deg, p.longitude_deg)
    assert math.hypot(n - SQUARE_NE[-1][0], e - SQUARE_NE[-1][1]) < 0.3   # landed where it was
    assert _dedup(v.landed)[-1] == LandedState.ON_GROUND
    assert time.monotonic() - t_start < 60


@pytest.mark.timeout(60)
def test_mavsdk_takeoff_goto_land(vehicle):
    v = vehicle
    t, act, par = v.telemetry, v.action, v.param
    home = t.home()

    act.set_takeoff_altitude(1.3)              # PX4 flavour: sets MIS_TAKEOFF_ALT
    assert par.get_param_float("MIS_TAKEOFF_ALT") == pytest.approx(1.3)
    act.arm()
    v.wait(t.armed, 3.0, "armed")
    n_pos = len(v.positions)
    act.takeoff()                              # NAV_TAKEOFF, NaN params -> MIS_TAKEOFF_ALT
    v.wait(lambda: t.flight_mode() == FlightMode.HOLD and abs(t.position().relative_altitude_m - 1.3) < 0.08,
           wall(10.0), "takeoff to 1.3 m, then Hold")
    assert FlightMode.TAKEOFF in v.modes
    assert LandedState.TAKING_OFF in v.landed
    v.wait(lambda: t.landed_state() == LandedState.IN_AIR, wall(2.0), "landed state IN_AIR")
    top = max(ra for _, _, _, ra in v.positions[n_pos:])
    assert top < 1.3 + 0.15, f"takeoff overshoot to {top:.2f} m"
    p = t.position()
    assert math.hypot(*ne_from_home(p.latitude_deg, p.longitude_deg, home)) < 0.15  # climbed straight up

    # goto_location: Hold, then DO_REPOSITION (COMMAND_INT, GLOBAL_INT, AMSL altitude)
    lat, lon = latlon_at(0.5, -0.3, home)
    act.goto_location(lat, lon, home.absolute_altitude_m + 1.0, 90.0)

    def there():
        q = t.position()
        n, e = ne_from_home(q.latitude_deg, q.longitude_deg, home)
        return math.hypot(n - 0.5, e + 0.3) < 0.1 and abs(q.relative_altitude_m - 1.0) < 0.1
    v.wait(there, wall(8.0), "goto_location target reached")
    v.wait(lambda: abs(((t.heading().heading_deg - 90.0) + 180.0) % 360.0 - 180.0) < 10.0,
           wall(4.0), "heading 90 deg")
    assert t.flight_mode() == FlightMode.HOLD

    act.land()
    v.wait_landed_disarmed(12.0)
    assert FlightMode.LAND in v.modes
    assert abs(t.position().relative_altitude_m) < 0.1


def test_reposition_semantics_in_process():
    """DO_REPOSITION as MAVSDK and QGroundControl send it, without a SITL (fast)."""
    from pymavlink.dialects.v20 import common as M

    from onboard.commander import Commander
    from onboard.commands import CommandContext, handle_command
    from onboard.control.base import Estimate
    from onboard.navigator import Navigator

    home = Home()
    nav = Navigator()
    c = Commander(nav)
    c.sensors_ok = True
    est = Estimate(t=0.0)
    ctx = CommandContext(commander=c, est=lambda: est, home_alt_amsl=lambda: home.alt_m,
                         takeoff_alt_rel=lambda: 1.0, message_factory=lambda i: None,
                         set_interval=lambda i, us: False, set_speed=lambda v: True,
                         home_geodetic=lambda: (home.lat_deg, home.lon_deg, home.alt_m))
    nan = math.nan
    change_mode = float(M.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE)
    lat, lon = home.lat_deg + math.degrees(1.0 / EARTH_R), home.lon_deg   # ~1 m north
    repo = lambda p, frame=M.MAV_FRAME_GLOBAL_INT: handle_command(ctx, M.MAV_CMD_DO_REPOSITION, p, frame)

    # on the ground: refused, nothing changes
    assert c.arm(est)[0] == M.MAV_RESULT_ACCEPTED
    assert repo([-1, change_mode, 0, nan, lat, lon, home.alt_m + 1.0]).result == M.MAV_RESULT_DENIED
    assert nav.task == "idle"
    assert c.takeoff(est, 1.0)[0] == M.MAV_RESULT_ACCEPTED
    est = Estimate(t=5.0, p=(0.0, 0.0, 1.0), on_ground=False)
    nav.reference(est)                                     # takeoff done -> hold
    # GLOBAL_INT: AMSL altitude; yaw NaN keeps the heading
    out = repo([-1, change_mode, 0, nan, lat, lon, home.alt_m + 1.5])
    assert out.result == M.MAV_RESULT_ACCEPTED, out.reason
    assert c.mode.name == "AUTO_LOITER" and nav.task == "hold"
    e, n, u = nav.hold_p
    assert (e, u) == (pytest.approx(0.0, abs=1e-6), pytest.approx(1.5))
    assert n == pytest.approx(1.0, rel=0.01)               # 1 m north (independent earth radius)
    est = Estimate(t=20.0, p=(e, n, u), on_ground=False)   # there
    # RELATIVE_ALT frame, lat/lon NaN: climb in place; yaw (radians, as PX4 reads it) applied
    out = repo([0.5, change_mode, 0, math.pi / 2, nan, nan, 2.0], M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
    assert out.result == M.MAV_RESULT_ACCEPTED, out.reason
    assert nav.hold_p[2] == pytest.approx(2.0) and nav.hold_p[1] == pytest.approx(n, rel=0.01)
    assert nav.psi_d == pytest.approx(0.0, abs=1e-9)       # NED yaw 90 deg (east) = ENU psi 0
    # refusals: below 0.2 m, local frames, no CHANGE_MODE outside Hold
    assert repo([-1, change_mode, 0, nan, lat, lon, home.alt_m + 0.05]).result == M.MAV_RESULT_DENIED
    assert repo([-1, change_mode, 0, nan, 1.0, 1.0, 1.0], M.MAV_FRAME_LOCAL_NED).result == M.MAV_RESULT_DENIED
    assert c.land(est)[0] == M.MAV_RESULT_ACCEPTED
    assert repo([-1, 0, 0, nan, lat, lon, home.alt_m + 1.0]).result == M.MAV_RESULT_DENIED
    assert nav.task == "land"

"""Every registered controller flown through the real onboard pipeline, in-process.

Seeded sensors (sitl/sensors.py, sonar quantised to 1 cm as the DAQ link carries it,
protocol/daq.py) -> StateEstimator (Kalman attitude, sonar/mocap altitude, mocap position)
-> Commander/Navigator -> controller -> mixer -> plant with true inertia 1.3x and rotational
drag 1.5x nominal (the controllers use the nominal Table 4.1 values).

* every controller: arm, takeoff to 1.2 m, 10 s hover: altitude held, nothing diverges;
* chapter-4 controllers and baseline: from that hover at p(0) = (9, 1, 1.2) the lifted
  spiral p_d(t) = [10 cos 0.04t, 10 sin 0.04t, 1 + 0.025t] (the thesis's initial error
  (-1, 1, 0.2) of 4.7.2), flown in Offboard, the controller reset at tracking start (the
  PPB funnels restart there), 60 s: RMS/max error bounds, and for benchmark3 and
  ppb_indirect the thesis's claim that the *true* error stays inside the (4.12) funnel;
* the root cause these controllers failed with before (docs/controllers.md, "Chapter 4 in
  the real pipeline"): without the vertical observer benchmark2 cannot hover;
* a setpoint jump the funnel cannot absorb restarts the funnel instead of diverging.

One flight per controller is cached and shared by the hover and tracking tests.
"""

from __future__ import annotations

import math
from dataclasses import replace
from functools import lru_cache

import numpy as np
import pytest

from onboard.commander import Commander
from onboard.control import registry
from onboard.control.backstepping import PPB_ALTITUDE_472, PPB_LATERAL_STABLE, ppb_ratio
from onboard.control.base import Reference
from onboard.estimation.estimator import EstimatorParams, StateEstimator
from onboard.navigator import Navigator
from onboard.vehicle import VehiclePipeline
from protocol.modes import FlightMode
from sitl.qball import QballParams, QballPlant
from sitl.sensors import SensorSpec, SensorSuite

TRUE = QballParams().off_nominal(1.3, 1.5)
CH4 = ("ppb_indirect", "ppb_direct", "benchmark2", "benchmark3")
PPB = ("ppb_indirect", "ppb_direct", "benchmark3")
SPIRAL = CH4 + ("baseline",)
START = (9.0, 1.0)
ALT = 1.2
HOVER_S = 10.0
TRACK_S = 60.0
FPS = 200


def spiral(tau: float) -> Reference:
    c, s = math.cos(0.04 * tau), math.sin(0.04 * tau)
    return Reference(p=(10.0 * c, 10.0 * s, 1.0 + 0.025 * tau), v=(-0.4 * s, 0.4 * c, 0.025),
                     a=(-0.016 * c, -0.016 * s, 0.0))


class Flight:
    def __init__(self, name: str, gains: dict | None = None, seed: int = 5):
        nav = Navigator()
        self.ctrl = registry.create(name, gains=gains) if gains else registry.create(name)
        self.pipe = VehiclePipeline(self.ctrl, StateEstimator(EstimatorParams()), nav, Commander(nav))
        self.plant = QballPlant([TRUE])
        self.plant.set_state(0, p=(START[0], START[1], 0.0))
        self.sens = SensorSuite(SensorSpec(), seed, 0)
        self.k = 0
        self.frame()

    def frame(self) -> dict:
        """One 5 ms frame; returns the true state the frame's estimate and command belong to."""
        s = self.plant.state(0)
        f = self.sens.sample(self.k * 5000, s, self.plant.acceleration(0), 9.81)
        f = replace(f, sonar_m=round(f.sonar_m * 100.0) / 100.0)     # 1 cm, as on the DAQ link
        out = self.pipe.on_frame(f)
        self.plant.step([out.pwm], 0.005)
        self.k += 1
        return s

    @property
    def rec(self):
        return self.pipe.record

    def takeoff_and_hover(self, hover_s: float = HOVER_S) -> dict:
        c, nav = self.pipe.commander, self.pipe.nav
        assert c.arm(self.pipe.est)[0] == 0 and c.takeoff(self.pipe.est, ALT)[0] == 0
        z_ratio = 0.0
        n = 0
        while not (nav.task == "hold" and n > FPS) and n < 8 * FPS:       # climb
            s = self.frame()
            n += 1
            z_ratio = max(z_ratio, self._z_ratio(s))
        assert nav.task == "hold", "takeoff did not complete"
        dz, dxy, tilt = [], [], []
        for _ in range(int(hover_s * FPS)):
            s = self.frame()
            p = s["p"]
            dz.append(p[2] - ALT)
            dxy.append(math.hypot(p[0] - START[0], p[1] - START[1]))
            tilt.append(max(abs(s["euler"][0]), abs(s["euler"][1])))
            z_ratio = max(z_ratio, self._z_ratio(s))
        dz = np.array(dz)
        late = dz[len(dz) // 2:]
        return {"z_max": float(np.abs(dz).max()), "z_rms": float(np.sqrt(np.mean(dz ** 2))),
                "z_max_late": float(np.abs(late).max()), "z_rms_late": float(np.sqrt(np.mean(late ** 2))),
                "xy_max": float(max(dxy)), "tilt_max": float(max(tilt)), "z_ratio": z_ratio}

    def _z_ratio(self, s) -> float:
        """True altitude error against the funnel in force (0 for non-PPB controllers)."""
        t = self.rec.cmd.terms if self.rec.cmd is not None else {}
        if "rho_z" not in t:
            return 0.0
        p = self.ctrl.pos.run_z
        return ppb_ratio(s["p"][2] - self.rec.ref.p[2], t["rho_z"], p.delta_up, p.delta_low)

    def track_spiral(self, track_s: float = TRACK_S) -> dict:
        c, pipe = self.pipe.commander, self.pipe
        t0 = pipe.est.t
        c.offboard_setpoint(pipe.est, spiral(0.0))
        assert c.set_mode(FlightMode.OFFBOARD, pipe.est)[0] == 0
        pipe.controller.reset()                  # tracking starts: the funnels restart
        err, ratio = [], []
        for i in range(int(track_s * FPS)):
            if i % 4 == 0:                       # a 50 Hz setpoint stream
                c.offboard_setpoint(pipe.est, spiral(pipe.est.t - t0))
            s = self.frame()
            e = np.subtract(s["p"], spiral(self.rec.est.t - t0).p)      # (4.10), true state
            assert np.all(np.isfinite(e)) and np.abs(e).max() < 5.0, f"diverged at {i / FPS} s"
            err.append(e)
            t = self.rec.cmd.terms
            if "rho_l" in t:
                pl, pz = self.ctrl.pos.run_l, self.ctrl.pos.run_z
                ratio.append((ppb_ratio(e[0], t["rho_l"], pl.delta_up, pl.delta_low),
                              ppb_ratio(e[1], t["rho_l"], pl.delta_up, pl.delta_low),
                              ppb_ratio(e[2], t["rho_z"], pz.delta_up, pz.delta_low)))
        err = np.array(err)
        late = err[10 * FPS:]
        out = {"rms": np.sqrt(np.mean(err ** 2, axis=0)), "rms10": np.sqrt(np.mean(late ** 2, axis=0)),
               "max10": np.abs(late).max(axis=0), "final": np.abs(err[-FPS:]).max(axis=0)}
        if ratio:
            out["ratio_max"] = np.array(ratio).max(axis=0)
            out["restarts"] = (self.ctrl.pos.restarts_l, self.ctrl.pos.restarts_z)
            out["funnels"] = (self.ctrl.pos.run_l, self.ctrl.pos.run_z)
        return out


@lru_cache(maxsize=None)
def flight(name: str) -> dict:
    f = Flight(name)
    res = {"hover": f.takeoff_and_hover()}
    if name in SPIRAL:
        res["track"] = f.track_spiral()
    return res


# --- every controller: takeoff and hover --------------------------------------------------------

@pytest.mark.parametrize("name", registry.names())
def test_takeoff_and_hover_in_the_pipeline(name):
    h = flight(name)["hover"]
    assert h["z_max"] < 0.35 and h["xy_max"] < 0.2 and h["tilt_max"] < 0.1, h     # no divergence
    assert h["z_max_late"] < 0.02 and h["z_rms_late"] < 0.01, h                   # settled at 1.2 m
    if name in SPIRAL:
        # the hover window starts when the navigator declares the takeoff done; alqt, alqc
        # and amc share the chapter-3 altitude PID (docs/controllers.md finding 3), which
        # overshoots the climb by ~0.29 m and settles within ~5 s, hence only the late bound
        assert h["z_max"] < 0.03 and h["z_rms"] < 0.01, h
    if name in PPB:
        # the altitude funnel started at takeoff (the controller reset when the motors
        # start) holds for the true error through the climb and the hover
        assert h["z_ratio"] < 1.0, h


# --- chapter 4 and baseline: the lifted spiral -------------------------------------------------

# RMS over the whole run (including the initial error (-1, 1, 0.2)) and RMS / max after 10 s.
# Plain backstepping (k1 = 0.1, k2 = 0.4) lags the 0.4 m/s spiral laterally by ~5 cm; PPB
# squeezes that; the altitude loop holds a few mm.
BOUNDS = {   # rms (x, y, z), rms after 10 s, max after 10 s
    "ppb_indirect": ((0.25, 0.2, 0.02), (0.03, 0.03, 0.003), (0.06, 0.06, 0.008)),
    "ppb_direct": ((0.25, 0.2, 0.02), (0.03, 0.03, 0.003), (0.06, 0.06, 0.008)),
    "benchmark3": ((0.25, 0.2, 0.02), (0.03, 0.03, 0.003), (0.06, 0.06, 0.008)),
    "benchmark2": ((0.25, 0.2, 0.02), (0.07, 0.05, 0.003), (0.15, 0.15, 0.008)),
    "baseline": ((0.2, 0.2, 0.04), (0.03, 0.02, 0.003), (0.05, 0.05, 0.008)),
}


@pytest.mark.parametrize("name", SPIRAL)
def test_spiral_tracking_in_the_pipeline(name):
    tr = flight(name)["track"]
    rms, rms10, max10 = BOUNDS[name]
    assert np.all(tr["rms"] < rms), tr
    assert np.all(tr["rms10"] < rms10), tr
    assert np.all(tr["max10"] < max10), tr
    if name in PPB:
        # nothing was restarted or widened: the printed funnels (4.7.2 altitude, lateral
        # with rho_linf = 0.7 m) from tracking start are the ones in force
        assert tr["restarts"] == (0, 0), tr
        assert tr["funnels"] == (PPB_LATERAL_STABLE, PPB_ALTITUDE_472)


@pytest.mark.parametrize("name", ["benchmark3", "ppb_indirect"])
def test_true_error_stays_inside_the_412_funnel(name):
    """The thesis's claim (Theorem 4.6.1: (4.12) holds), for the true error, in the pipeline,
    with rho_zinf = 0.04 m as printed (a lower bound of 1.6 cm against a 1 cm sonar)."""
    tr = flight(name)["track"]
    assert tr["ratio_max"].max() < 1.0, tr
    # the initial error takes 0.4 of the lateral bounds (1 m against 0.7 x 3.58 m) and the
    # steady altitude error well under half of its 1.6 cm floor
    assert tr["ratio_max"][2] < 0.6, tr


# --- the root cause, and a jump the funnel cannot absorb ----------------------------------------

def test_without_the_vertical_observer_benchmark2_cannot_hover():
    """The estimator's velocity lags too much for k4 = 20, k5 = 100 (linear analysis in
    tests/test_backstepping.py): fed directly, u_z goes bang-bang and the altitude swings."""
    f = Flight("benchmark2", gains={"pos.vz_obs_radps": 0.0})
    c = f.pipe.commander
    c.arm(f.pipe.est)
    c.takeoff(f.pipe.est, ALT)
    z, sat = [], 0
    for i in range(int(8 * FPS)):
        s = f.frame()
        if i > 4 * FPS:
            z.append(s["p"][2])
            sat += f.rec.saturated
    assert max(z) - min(z) > 0.1 and sat > 0.3 * len(z)


def test_setpoint_jump_outside_the_funnel_restarts_it_and_recovers():
    f = Flight("benchmark3")
    f.takeoff_and_hover(hover_s=0.5)
    c, pipe = f.pipe.commander, f.pipe
    hold = Reference(p=(START[0], START[1], ALT))
    c.offboard_setpoint(pipe.est, hold)
    c.set_mode(FlightMode.OFFBOARD, pipe.est)
    for _ in range(int(8 * FPS)):                # the altitude funnel shrinks to ~0.15 m
        c.offboard_setpoint(pipe.est, hold)
        f.frame()
    assert f.ctrl.pos.restarts_z == 0
    jump = Reference(p=(START[0], START[1], ALT + 0.3))       # e_z = -0.3 m < -0.4 rho_z
    zs = []
    for i in range(int(6 * FPS)):
        c.offboard_setpoint(pipe.est, jump)
        s = f.frame()
        if i > 3 * FPS:
            zs.append(s["p"][2])
            assert not f.rec.saturated
    assert f.ctrl.pos.restarts_z == 1 and f.rec.cmd.terms["ppb_restarts_z"] == 1.0
    assert max(abs(z - ALT - 0.3) for z in zs) < 0.02

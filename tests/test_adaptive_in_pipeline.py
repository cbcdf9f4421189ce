"""Chapters 3 and 5 adaptive controllers flown through the real onboard pipeline, in-process.

Seeded sensors (sitl/sensors.py) -> StateEstimator (Kalman attitude filter of 3.5.2 unless
stated) -> Commander/Navigator -> controller -> mixer -> plant. Each flight: arm, take off to
1.2 m, hover 2 s, stream the reference as the ground station does (50 Hz, Offboard), switch
to Offboard (the pipeline resets the controller there, as in the scenarios), track.

* ALQT (chapter 3, scenarios/ch3_attitude.toml): phi_d = 0.05 sin(2 pi t/10), theta_d =
  0.05 cos(...), true inertia 1.1x (theta* = 30.3). With the default LS (CH3_LS: the 3.8.2
  settings, P0 by the Kalman-Bucy rule) theta-hat is within 10 % of theta* from 5 s on;
  with the printed P0 = 1e5 it is not even after 40 s, exactly as the closed-form solution
  theta-hat(t) = theta* + (theta0 - theta*) / (1 + P0 int e^{beta s} Phi^2 ds) predicts from
  the logged regressor: the data are fine, the printed P0 is 3400x too small for them.
* ALQC and AMC (chapter 5, scenarios/ch5_transient.toml): the lifted spiral from
  p(0) = (9, 1, 1.2) (initial error 1.42 m), true theta* = 33.3. Default design (Table 5.1
  reproduced, PD (0.2, 0.25), T/K from the actuator model, CH5_LS): the error never grows
  beyond the initial one, no saturation, theta-hat within 15 % from 5 s on. With the
  printed LS (P0 = 1e5) theta-hat stays poor for the whole minute and both still fly. AMC's
  control is *not* measurably smoother than ALQC's (total variation within 3 %).
* Root causes of the previous failure, flown: the former defaults turn the vehicle over; the
  stiff attitude design ("fly") does so even with theta-hat = theta* (estimator lag and noise),
  so the under-estimate was not the cause; the thesis's own combination (Table 5.1 gains with
  the (5.15) PD K_P = 0.7, K_D = 0.4) limit-cycles.
"""

from __future__ import annotations

import math
from dataclasses import replace
from functools import lru_cache

import numpy as np
import pytest

from onboard.commander import Commander
from onboard.control import registry
from onboard.control.base import Reference
from onboard.control.ls_identification import (CH3_LS, CH3_LS_PRINTED, CH5_LS, CH5_LS_PRINTED,
                                               EQ_NOISE_INTENSITY, LSParams)
from onboard.estimation.estimator import EstimatorParams, StateEstimator
from onboard.navigator import Navigator
from onboard.vehicle import VehiclePipeline
from protocol.modes import FlightMode
from sitl.qball import QballParams, QballPlant
from sitl.sensors import SensorSpec, SensorSuite

H = 0.005
ALT = 1.2


def attitude_ref(t):
    w = 2.0 * math.pi / 10.0
    return 0.05 * math.sin(w * t), 0.05 * math.cos(w * t), 0.0


def spiral(t):
    c, s = math.cos(0.04 * t), math.sin(0.04 * t)
    return ((10.0 * c, 10.0 * s, 1.0 + 0.025 * t), (-0.4 * s, 0.4 * c, 0.025),
            (-0.016 * c, -0.016 * s, 0.0))


def fly(controller: str, gains: dict | None, T: float, start=(0.0, 0.0), inertia=1.0,
        seed: int = 5, attitude=False, filt: str = "kalman") -> dict:
    """Take off, hover, track in Offboard for T s; per-frame arrays of the tracking window.
    ``attitude``: False (the spiral), True (the chapter-3 sines) or a function t -> euler_d."""
    att_fn = attitude if callable(attitude) else attitude_ref
    nav = Navigator()
    ctrl = registry.create(controller, gains=gains)
    pipe = VehiclePipeline(ctrl, StateEstimator(EstimatorParams(attitude_filter=filt)), nav,
                           Commander(nav))
    true = QballParams().off_nominal(inertia)
    plant = QballPlant([true])
    plant.set_state(0, p=(start[0], start[1], 0.0))
    sens = SensorSuite(SensorSpec(), seed, 0)
    k = 0
    tilt = [0.0]                    # max |roll|, |pitch| over the whole flight (takeoff included)

    def step():
        nonlocal k
        f = sens.sample(k * 5000, plant.state(0), plant.acceleration(0), 9.81)
        out = pipe.on_frame(f)
        plant.step([out.pwm], H)
        tilt[0] = max(tilt[0], *map(abs, plant.state(0)["euler"][:2]))
        k += 1

    step()
    c = pipe.commander
    assert c.arm(pipe.est)[0] == 0 and c.takeoff(pipe.est, ALT)[0] == 0
    for _ in range(200 * 30):
        step()
        if pipe.nav.task == "hold" and abs(plant.state(0)["p"][2] - ALT) < 0.1:
            break
    for _ in range(400):
        step()

    def stream(t):
        if attitude:
            c.offboard_attitude(pipe.est, att_fn(t))
        else:
            c.offboard_setpoint(pipe.est, Reference(*spiral(t)))

    stream(0.0)
    step()
    stream(0.0)
    assert c.set_mode(FlightMode.OFFBOARD, pipe.est)[0] == 0
    cols = {n: [] for n in ("t", "p", "pd", "euler", "ed", "u", "th", "z", "phi", "sat")}
    for i in range(int(round(T / H))):
        t = i * H
        if i % 4 == 0:
            stream(t + 0.02)        # 50 Hz, the setpoint for the next tick (as gcs/scenario.py)
        step()
        st, rec = plant.state(0), pipe.record
        axes = (pipe.controller.roll, pipe.controller.pitch)
        cols["t"].append(t)
        cols["p"].append(st["p"])
        cols["pd"].append(spiral(t + H)[0])
        cols["euler"].append(st["euler"][:2])
        cols["ed"].append(att_fn(t + H)[:2] if attitude else rec.cmd.euler_d[:2])
        cols["u"].append(rec.cmd.u[:2])
        cols["th"].append([a.ls.theta for a in axes])
        cols["z"].append([a.ls.z for a in axes])
        cols["phi"].append([a.ls.phi for a in axes])
        cols["sat"].append(rec.cmd.terms["sat_phi"] + rec.cmd.terms["sat_theta"] > 0)
        if st["p"][2] < 0.2:
            break                   # on (or through) the floor
    out = {n: np.array(v) for n, v in cols.items()}
    out["theta_true"] = 1.0 / true.inertia_kgm2[0]
    out["e"] = np.linalg.norm(out["p"] - out["pd"], axis=1)
    out["tv"] = float(np.abs(np.diff(out["u"], axis=0)).sum())
    out["params"] = (ctrl.roll.ls.ls.p, ctrl.roll.ls.warmup_s)
    out["tilt_flight"] = tilt[0]
    return out


def noise_intensity(d, window_s=5.0):
    """N = E[(int r Phi)^2 / int Phi^2] over windows, r = z - theta* Phi (per axis, mean)."""
    t, z, ph, th = d["t"], d["z"], d["phi"], d["theta_true"]
    r = z - th * ph
    n = []
    for s in np.arange(5.0, t[-1] - window_s, window_s):
        w = (t >= s) & (t < s + window_s)
        n.append((np.sum(r[w] * ph[w], axis=0) * H) ** 2 / (np.sum(ph[w] ** 2, axis=0) * H))
    return float(np.mean(n))


@lru_cache(maxsize=None)
def ch3(ls_name: str) -> dict:
    ls = {"default": CH3_LS, "printed": CH3_LS_PRINTED}[ls_name]
    return fly("alqt", {"ls": ls}, 40.0, inertia=1.1, seed=3, attitude=True)


@lru_cache(maxsize=None)
def ch5(name: str, ls_name: str = "default", pd=None, design=None, T: float = 60.0,
        x4: str = "model") -> dict:
    g = {"ls": {"default": CH5_LS, "printed": CH5_LS_PRINTED}[ls_name], "x4_source": x4}
    if pd is not None:
        g.update({"pos.kp_rad_per_m": pd[0], "pos.kd_rad_s_per_m": pd[1]})
    if design is not None:
        g["design"] = design
    return fly(name, g, T, start=(9.0, 1.0), seed=5)


# --- chapter 3: ALQT, theta-hat convergence ----------------------------------------------------

def test_alqt_theta_hat_converges_within_5_s_with_the_kalman_bucy_covariance():
    d = ch3("default")
    t, th, ts = d["t"], d["th"], d["theta_true"]
    assert d["params"] == (CH3_LS, 2.0)
    late = t >= 5.0
    err = np.abs(th[late] - ts) / ts
    print(f"\nALQT, P0 = {CH3_LS.P0:.3g}: theta-hat at 5/10/20/40 s = "
          f"{[np.round(th[np.searchsorted(t, x) - 1], 2).tolist() for x in (5, 10, 20, 40)]}, "
          f"theta* = {ts:.2f}, max rel. error after 5 s {err.max():.3f}")
    assert err.max() < 0.10                                  # within 10 % from 5 s on
    assert np.all(np.abs(th[t >= 30.0].mean(axis=0) - ts) < 0.03 * ts)
    mse = np.mean((d["euler"][t >= 10] - d["ed"][t >= 10]) ** 2, axis=0)
    assert np.all(mse < 1e-4) and not d["sat"].any()


def test_alqt_printed_p0_is_too_small_for_this_excitation_and_the_ls_does_exactly_what_it_should():
    d = ch3("printed")
    t, th, ph, ts = d["t"], d["th"], d["phi"], d["theta_true"]
    p = CH3_LS_PRINTED
    # closed-form solution of the continuous law (3.23) (beta > 0, m ~ 1, no projection):
    # d(P^-1 theta~)/dt = -beta P^-1 theta~  =>  theta~(t) = theta~(0) / (1 + P0 int e^{bs} Phi^2)
    info = np.cumsum(np.exp(p.beta * t)[:, None] * ph ** 2, axis=0) * H
    pred = ts + (p.theta0[0] - ts) / (1.0 + p.P0 * info)
    print(f"\nALQT, printed P0 = 1e5: theta-hat(40 s) = {th[-1].round(2)}, predicted "
          f"{pred[-1].round(2)}; P0 int Phi^2 = {(p.P0 * info[-1]).round(2)} (90 % needs 9); "
          f"Phi rms {np.sqrt(np.mean(ph ** 2, axis=0))}")
    assert np.abs(th - pred).max() < 1.0                     # the LS is exactly as slow as it must be
    assert p.alpha_n * (ph ** 2).max() < 3e-6                # m^2 = 1 + alpha_n Phi^2 is inert here
    assert np.all(th[-1] < 0.9 * ts)                         # not within 10 % after 40 s
    # the data themselves are informative and unbiased: batch LS on the same signals
    batch = np.sum(d["z"] * ph, axis=0) / np.sum(ph ** 2, axis=0)
    assert np.all(np.abs(batch - ts) < 0.02 * ts)


def test_equation_error_intensity_matches_the_documented_value():
    """P0 = E[(theta* - theta0)^2] / N rests on N = Var(w) T_s = 1.5e-6 (5.8.2 noise)."""
    n3 = noise_intensity(ch3("printed"))
    n5 = noise_intensity(ch5("alqc"))
    print(f"\nmeasured N: (3.22) {n3:.2e}, (5.18) {n5:.2e}; documented {EQ_NOISE_INTENSITY:.2e}")
    for n in (n3, n5):
        assert EQ_NOISE_INTENSITY / 3 < n < 3 * EQ_NOISE_INTENSITY


# --- chapter 5: ALQC and AMC on the spiral from the initial error ------------------------------

@pytest.mark.parametrize("name", ["alqc", "amc"])
def test_spiral_from_the_initial_error_default_design(name):
    d = ch5(name)
    t, e, th, ts = d["t"], d["e"], d["th"], d["theta_true"]
    assert t[-1] > 59.9                                      # flew the whole minute
    tilt = np.abs(d["euler"]).max()
    print(f"\n{name}: peak error {e.max():.3f} m (initial {e[0]:.3f}), rms after 10 s "
          f"{np.sqrt(np.mean(e[t >= 10] ** 2)):.3f} m, max tilt {tilt:.3f} rad, saturated "
          f"{d['sat'].mean():.3f}, TV {d['tv']:.2f}, theta-hat at 1/3/10/60 s "
          f"{[th[np.searchsorted(t, x) - 1].round(1).tolist() for x in (1, 3, 10, 60)]}")
    assert e.max() <= e[0] + 0.02                            # the error never exceeds the initial one
    assert np.sqrt(np.mean(e[t >= 10] ** 2)) < 0.05
    assert e[t >= 10].max() < 0.08
    assert tilt < 0.3 and d["p"][:, 2].min() > 0.9
    assert d["sat"].mean() < 0.01                            # no sustained saturation (in fact none)
    assert np.all(np.abs(th[t >= 5] - ts) < 0.15 * ts)        # converged in the transient


def test_amc_is_not_measurably_smoother_than_alqc():
    """Claim of 5.8.4 checked on this run: with gains that hardly change over [5, 77] (Table
    5.1) mixing and certainty equivalence give the same control within noise."""
    for ls in ("default", "printed"):
        a, m = ch5("alqc", ls), ch5("amc", ls)
        ratio = m["tv"] / a["tv"]
        print(f"\nLS {ls}: TV ALQC {a['tv']:.3f}, AMC {m['tv']:.3f} (ratio {ratio:.3f}); peak error "
              f"{a['e'].max():.3f} / {m['e'].max():.3f} m")
        assert abs(ratio - 1.0) < 0.03
        assert abs(a["e"].max() - m["e"].max()) < 0.01


@pytest.mark.parametrize("name", ["alqc", "amc"])
def test_printed_ls_stays_poor_for_the_whole_minute_and_the_design_still_flies(name):
    d = ch5(name, "printed")
    t, e, th, ts = d["t"], d["e"], d["th"], d["theta_true"]
    print(f"\n{name}, printed LS: theta-hat at 3/10/60 s "
          f"{[th[np.searchsorted(t, x) - 1].round(1).tolist() for x in (3, 10, 60)]}, peak error "
          f"{e.max():.3f} m, rms after 10 s {np.sqrt(np.mean(e[t >= 10] ** 2)):.3f} m")
    assert np.all(th[-1] < 0.7 * ts)                         # far from theta* after 60 s
    assert e.max() <= e[0] + 0.02 and np.sqrt(np.mean(e[t >= 10] ** 2)) < 0.05
    assert d["sat"].mean() < 0.01


# --- the previous failure, flown ------------------------------------------------------------------

def test_table_51_gains_with_the_printed_pd_limit_cycle():
    d = ch5("alqc", pd=(0.7, 0.4), T=30.0)
    t = d["t"]
    late = t >= 15
    amp = np.abs(d["euler"][late]).max()
    print(f"\nTable 5.1 + PD (0.7, 0.4): tilt amplitude after 15 s {amp:.2f} rad, error after 15 s "
          f"up to {d['e'][late].max():.2f} m")
    assert amp > 0.2 and d["e"][late].max() > 0.1            # a sustained oscillation, not tracking


def test_former_defaults_turn_the_vehicle_over():
    """'fly' design, PD (0.7, 0.4), estimated T/K, printed LS: the former defaults."""
    d = ch5("alqc", "printed", pd=(0.7, 0.4), design="fly", T=10.0, x4="estimate")
    print(f"\nformer defaults: max |angle| {np.abs(d['euler']).max():.2f} rad, "
          f"flight ended at {d['t'][-1]:.2f} s")
    assert np.abs(d["euler"]).max() > 1.0


def test_stiff_design_fails_with_the_true_theta_and_table_51_does_not():
    """theta-hat frozen at theta* = 33.3 (so no under-estimate anywhere): the former 'fly'
    design turns the vehicle over on the estimated attitude already in the takeoff and hover
    (~5 s after the motors start), Table 5.1 takes off, hovers and holds a 0.05 rad roll step."""
    frozen = {"ls": LSParams(theta0=(33.3,), P0=1e-12, beta=0.0, lower=5.0, upper=77.0)}
    step = lambda t: (0.05 if t >= 0.5 else 0.0, 0.0, 0.0)
    fly_ = fly("alqc", dict(frozen, design="fly"), 4.0, seed=5, attitude=step)
    t51 = fly("alqc", frozen, 4.0, seed=5, attitude=step)
    late = t51["t"] >= 2.5
    err = np.abs(t51["euler"][late, 0] - 0.05).max()
    print(f"\ntheta-hat = 33.3: 'fly' max |angle| over the flight {fly_['tilt_flight']:.2f} rad; "
          f"table51 max {t51['tilt_flight']:.3f} rad, roll-step error after 2.5 s {err:.3f} rad, "
          f"saturated {t51['sat'].mean():.3f}")
    assert fly_["tilt_flight"] > 1.0
    assert t51["tilt_flight"] < 0.1 and t51["t"][-1] > 3.9
    assert err < 0.02 and t51["sat"].mean() < 0.01 and np.abs(t51["euler"][:, 1]).max() < 0.05

"""Per-step cost of every controller in a closed-loop run (not a test).

    .venv/bin/python bench/bench_controllers.py [--steps 4000] [--only alqt,amc]

Each quadrotor controller flies the Qball plant (sitl.qball, 1.3x true inertia) at 200 Hz on
a slow circle at 1 m (a trajectory every controller here tracks), with the Estimate built
from the true plant state; only ``update()`` is timed (time.perf_counter_ns). The fixed-wing
LQT flies sitl.fixedwing on a circle. Prints median and p99 in microseconds.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time

import onboard.control.adaptive_attitude  # noqa: F401  (registers ppb_*, benchmark2/3)
import onboard.control.alqc  # noqa: F401
import onboard.control.alqt  # noqa: F401
import onboard.control.amc  # noqa: F401
from onboard.control.base import Estimate, Reference
from onboard.control.fixedwing_lqt import FixedWingEstimate, FixedWingLQT, FixedWingReference
from onboard.control.registry import CONTROLLERS
from onboard.mixer import mix
from sitl.fixedwing import FixedWingPlant
from sitl.qball import QballParams, QballPlant, effective_inputs

try:  # the baseline (benchmark 1) lives in another module, maybe not written yet
    import onboard.control.baseline  # noqa: F401
except ImportError:
    pass


def circle(t: float) -> Reference:
    w, r = 0.3, 0.5
    c, s = math.cos(w * t), math.sin(w * t)
    return Reference(p=(r * c, r * s, 1.0), v=(-r * w * s, r * w * c, 0.0),
                     a=(-r * w * w * c, -r * w * w * s, 0.0))


def bench_quad(name: str, steps: int) -> tuple[list[int], float]:
    nominal = QballParams()
    true = nominal.off_nominal(1.3)
    ctrl = CONTROLLERS[name][1](nominal)
    plant = QballPlant([true])
    plant.set_state(0, p=(0.5, 0.0, 1.0), hover=True)
    K = true.armature_gain_N
    u_prev = (0.0, 0.0, 0.0, 0.0)
    times = []
    err = 0.0
    for k in range(steps):
        t = k * 0.005
        s = plant.state(0)
        est = Estimate(t=t, p=s["p"], v=s["v"], euler=s["euler"], rates=s["w"],
                       thrust_att=tuple(x / K for x in s["T_att"]), thrust_z=s["T_z"] / K,
                       u_prev=u_prev, on_ground=s["on_ground"])
        ref = circle(t)
        t0 = time.perf_counter_ns()
        cmd = ctrl.update(est, ref)
        times.append(time.perf_counter_ns() - t0)
        pwm, _ = mix(cmd.u)
        u_prev = effective_inputs(pwm)
        plant.step([pwm], 0.005)
        err = max(err, math.dist(s["p"], ref.p)) if k * 0.005 > 10.0 else err
    return times, err


def bench_fixedwing(steps: int) -> tuple[list[int], float]:
    plant = FixedWingPlant()
    plant.set_state(p=(55.0, 0.0, 100.0), psi=math.pi / 2)
    ctrl = FixedWingLQT()
    times, err = [], 0.0
    for k in range(steps):
        t = k * 0.005
        s = plant.state()
        est = FixedWingEstimate(t, s["p"], s["v"], s["psi"], s["w"])
        ref = FixedWingReference(p=(60 * math.cos(0.1 * t), 60 * math.sin(0.1 * t)), z=100.0)
        t0 = time.perf_counter_ns()
        cmd = ctrl.update(est, ref)
        times.append(time.perf_counter_ns() - t0)
        plant.step((cmd.v_c, cmd.w_c, cmd.p_zc), 0.005)
        if t > 10.0:
            err = max(err, math.hypot(s["p"][0] - ref.p[0], s["p"][1] - ref.p[1]))
    return times, err


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=4000)
    ap.add_argument("--only", default="")
    a = ap.parse_args(argv)
    names = sorted(CONTROLLERS, key=lambda n: CONTROLLERS[n][0])
    if a.only:
        names = [n for n in names if n in a.only.split(",")]
    rows = []
    for n in names:
        ts, err = bench_quad(n, a.steps)
        rows.append((n, CONTROLLERS[n][0], ts, err))
    if not a.only or "fixedwing_lqt" in a.only:
        ts, err = bench_fixedwing(a.steps)
        rows.append(("fixedwing_lqt", "-", ts, err))
    print(f"{'controller':<14} {'type':>4} {'median us':>10} {'p99 us':>8} {'max err m':>10}   "
          f"({a.steps} steps, 200 Hz closed loop)")
    for n, ct, ts, err in rows:
        ts = sorted(ts)
        med = statistics.median(ts) / 1000.0
        p99 = ts[min(len(ts) - 1, int(0.99 * len(ts)))] / 1000.0
        print(f"{n:<14} {ct!s:>4} {med:>10.1f} {p99:>8.1f} {err:>10.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

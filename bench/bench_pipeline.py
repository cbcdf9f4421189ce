"""Per-frame compute time of the onboard pipeline with each controller, as the loop runs it.

    python bench/bench_pipeline.py [--log-dir DIR]

``VehiclePipeline.on_frame`` is what the onboard process runs for every 200 Hz DAQ frame:
failsafes, the state estimator (Kalman filter of 3.5.2 or complementary filter of 3.5.3,
mocap/sonar position filter), commander and navigator, the controller, the mixer G. A
real flight's logged sensor frames and ground-station commands are fed through it
(``gcs log rerun``) once per controller -- bit-exact for the flown one, open loop for the
others -- and each call is timed (time.perf_counter_ns). Prints median and p99 in
microseconds over the armed frames (where the controller runs), for both attitude
filters. Budget: 5000 us per frame at 200 Hz; aim: at most 100 us.
"""

from __future__ import annotations

import argparse
import glob
import os
import statistics
import sys
import tempfile
import time
import warnings

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from gcs import missions  # noqa: E402
from gcs.fly import fly  # noqa: E402
from gcs.launcher import SwarmSpec  # noqa: E402
from gcs.rerun import rerun  # noqa: E402
from onboard.control import registry  # noqa: E402
from onboard.vehicle import VehiclePipeline  # noqa: E402

QUAD_CONTROLLERS = [n for n in registry.names()]


def timed_rerun(path: str, controller: str) -> list[float]:
    """Microseconds per armed frame."""
    samples: list[float] = []
    orig = VehiclePipeline.on_frame

    def on_frame(self, frame):
        t0 = time.perf_counter_ns()
        out = orig(self, frame)
        dt = time.perf_counter_ns() - t0
        if out is not None and out.armed:
            samples.append(dt * 1e-3)
        return out

    VehiclePipeline.on_frame = on_frame
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            rerun(path, controller=controller)
    finally:
        VehiclePipeline.on_frame = orig
    return samples


def p99(xs: list[float]) -> float:
    s = sorted(xs)
    return s[min(len(s) - 1, int(0.99 * len(s)))]


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--log-dir", help="logs of a gcs fly (default: fly the default mission per filter)")
    a = ap.parse_args()
    print(f"{'controller':<14} {'filter':<14} {'median us':>9} {'p99 us':>8} {'frames':>7}")
    for filt in ("kalman", "complementary"):
        d = a.log_dir
        if d is None:
            d = tempfile.mkdtemp(prefix="qball-bench-pipe-")
            plan = missions.load_default()
            out = fly(plan.mission, plan.home, SwarmSpec(seed=1, port_offset=960, log_dir=d, attitude_filter=filt))
            if not out["landed"]:
                print(f"flight failed: {out['error']}")
                return 1
        path = sorted(glob.glob(os.path.join(d, "vehicle*.qlog")))[0]
        for name in QUAD_CONTROLLERS:
            xs = timed_rerun(path, name)
            print(f"{name:<14} {filt:<14} {statistics.median(xs):9.1f} {p99(xs):8.1f} {len(xs):7d}", flush=True)
        if a.log_dir:
            break
    return 0


if __name__ == "__main__":
    sys.exit(main())

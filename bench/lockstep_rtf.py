"""Lockstep real-time factor of ``gcs fly`` with one vehicle, against this machine's floor.

    python bench/lockstep_rtf.py [--runs 3] [--frames 4000]

Flies the default mission headless (sitl + onboard + ground station, real processes
and sockets, the ground station inside the lockstep barrier) and prints, as medians
over the runs: the real-time factor of the whole command (start-up included) and of
the lockstep loop alone; then the floor -- a bare two-process pymavlink UDP echo of
the same DAQ messages (bench/echo_floor.py) -- and the ratios.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import echo_floor  # noqa: E402

from gcs import missions  # noqa: E402
from gcs.fly import fly  # noqa: E402
from gcs.launcher import SwarmSpec  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--frames", type=int, default=4000, help="echo-floor exchanges")
    a = ap.parse_args()
    plan = missions.load_default()
    total, loop = [], []
    for k in range(a.runs):
        out = fly(plan.mission, plan.home, SwarmSpec(seed=k, port_offset=900))
        if not out["landed"]:
            print(f"run {k}: flight failed: {out['error']}")
            return 1
        total.append(out["real_time_factor"])
        loop.append(out["loop_real_time_factor"])
        print(f"run {k}: {out['sim_time_s']:.1f} s sim, {out['wall_time_s']:.2f} s wall: "
              f"x{out['real_time_factor']:.1f} overall, x{out['loop_real_time_factor']:.1f} lockstep loop")
    floor = echo_floor.run(a.frames)
    f = floor["floor_real_time_factor"]
    print(f"gcs fly (1 vehicle, 200 Hz lockstep): median x{statistics.median(total):.1f} real time "
          f"overall, x{statistics.median(loop):.1f} in the lockstep loop")
    print(f"floor (pymavlink two-process UDP echo of the DAQ messages): {floor['exchanges_per_s']:.0f} "
          f"exchanges/s = x{f:.1f} real time at 200 Hz (p50 {floor['p50_us']:.0f} us)")
    print(f"ratio gcs-fly / floor: {statistics.median(total) / f:.2f} overall, "
          f"{statistics.median(loop) / f:.2f} loop")
    return 0


if __name__ == "__main__":
    sys.exit(main())

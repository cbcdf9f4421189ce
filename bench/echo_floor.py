"""The machine's floor for the lockstep path: a bare two-process pymavlink UDP echo of the
DAQ messages (DISTANCE_SENSOR + ATT_POS_MOCAP + HIL_SENSOR out, HIL_ACTUATOR_CONTROLS back),
with mavutil on both ends and no computation. Prints exchanges/s and the real-time factor
this would allow at 200 Hz.

    python bench/echo_floor.py [--frames 4000]
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import subprocess
import sys
import time

PORT = 47560


def echo_server(port: int, frames: int) -> None:
    from pymavlink import mavutil
    m = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=1)
    n = 0
    while n < frames:
        msg = m.recv_msg()
        if msg is None:
            m.select(1.0)
            continue
        if msg.get_type() == "HIL_SENSOR":
            m.mav.hil_actuator_controls_send(msg.time_usec, [0.03] * 4 + [0.0] * 12, 128, 0)
            n += 1


def run(frames: int) -> dict:
    from pymavlink import mavutil
    srv = subprocess.Popen([sys.executable, __file__, "--serve", str(frames + 10)])
    try:
        m = mavutil.mavlink_connection(f"udpout:127.0.0.1:{PORT}", source_system=200)
        time.sleep(0.8)
        lat = []
        for k in range(frames):
            t0 = time.perf_counter()
            t = k * 5000
            m.mav.distance_sensor_send(t // 1000, 15, 600, 100, 1, 0, 25, 0)
            m.mav.att_pos_mocap_send(t, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, -1.0)
            m.mav.hil_sensor_send(t, 0.0, 0.0, -9.8, 0.0, 0.0, 0.0, 0.2, 0.0, 0.4, 1013.0, 0.0, 0.0, 20.0, 0x1FFF)
            while True:
                msg = m.recv_match(type="HIL_ACTUATOR_CONTROLS", blocking=True, timeout=2.0)
                if msg is None:
                    raise RuntimeError("echo server stopped answering")
                if msg.time_usec == t:
                    break
            lat.append(time.perf_counter() - t0)
        lat = lat[100:]
        per = statistics.median(lat)
        total = sum(lat)
        return {"exchanges_per_s": len(lat) / total, "p50_us": per * 1e6,
                "p99_us": sorted(lat)[int(0.99 * len(lat))] * 1e6,
                "floor_real_time_factor": (len(lat) / total) / 200.0}
    finally:
        srv.kill()
        srv.wait()


if __name__ == "__main__":
    if len(sys.argv) > 2 and sys.argv[1] == "--serve":
        echo_server(PORT, int(sys.argv[2]))
        sys.exit(0)
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=4000)
    r = run(ap.parse_args().frames)
    print(f"echo floor: {r['exchanges_per_s']:.0f} exchanges/s, p50 {r['p50_us']:.0f} us, "
          f"p99 {r['p99_us']:.0f} us -> at most x{r['floor_real_time_factor']:.1f} real time at 200 Hz")

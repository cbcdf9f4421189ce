"""Swarm scaling: the lockstep real-time factor against N, and real-time deadlines.

    python bench/swarm_rtf.py [--sizes 1,5,10,20] [--realtime 10] [--hover 30]
    python bench/swarm_rtf.py --sizes "" --realtime 10 [--rt-priority 0]   # real-time run only

Lockstep: for each N, ``gcs fly --vehicles N`` (N = 1: the single-vehicle mission; N > 1:
the default leader-follower formation, the leader flying the default mission, the
supervisor in the barrier and states on the zenoh bus) through the real processes.
Prints the real-time factor of the whole run and of the lockstep loop, and the CPU
seconds of the sitl host, of all onboard processes together and of the ground station,
as shares of the total.

Real time: N vehicles launched at x1 real time, every vehicle armed and hovering at its takeoff altitude
for ``--hover`` s, then the sitl's count of missed 5 ms deadlines (a vehicle's actuator
answer to a frame not in before the next frame, so the last PWM held) and of late frames.
The loops run under SCHED_FIFO (``--rt-priority``, protocol/rtsched.py) where the OS
grants it; the line says which scheduling they actually got.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from pymavlink.dialects.v20 import common as M  # noqa: E402

from gcs import formation as F, missions  # noqa: E402
from gcs.fly import fly  # noqa: E402
from gcs.launcher import Swarm, SwarmSpec  # noqa: E402
from gcs.session import VehicleSession  # noqa: E402
from gcs.swarmfly import fly_formation  # noqa: E402
from protocol import rtsched  # noqa: E402


def lockstep_row(n: int, offset: int) -> dict:
    plan = missions.load_default()
    spec = SwarmSpec(vehicles=n, seed=1, port_offset=offset, log_dir=tempfile.mkdtemp(prefix=f"bench-swarm{n}-"))
    out = (fly(plan.mission, plan.home, spec) if n == 1
           else fly_formation(plan.mission, plan.home, F.default(n), spec))
    if out.get("error"):
        raise SystemExit(f"N={n}: flight failed: {out['error']}")
    return out


def realtime_row(n: int, hover_s: float, offset: int, rt_priority: int) -> dict:
    log_dir = tempfile.mkdtemp(prefix=f"bench-rt{n}-")
    form = F.default(n) if n >= 4 else None
    world = None
    if form is not None:
        world = os.path.join(log_dir, "world.json")
        with open(world, "w") as fh:
            json.dump({"vehicle": [{"spawn": list(form.spawns()[m.id])} for m in form.members]}, fh)
    spec = SwarmSpec(vehicles=n, seed=1, port_offset=offset, lockstep=False, log_dir=log_dir, world=world,
                     rt_priority=rt_priority)
    swarm = Swarm(spec)
    swarm.start()
    sessions = [VehicleSession(i, swarm.ports) for i in range(n)]
    try:
        for s in sessions:
            if not s.connect(timeout=15.0):
                raise SystemExit(f"vehicle {s.sysid} did not answer")
        fifo = [os.sched_getscheduler(p.pid) == os.SCHED_FIFO for p in [swarm.sitl, *swarm.onboard]]
        for s in sessions:
            deadline = time.monotonic() + 15.0     # the estimate must settle before arming
            while s.conn.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) != M.MAV_RESULT_ACCEPTED:
                s.drain()
                if time.monotonic() > deadline:
                    raise SystemExit(f"vehicle {s.sysid} refused to arm: {s.view.texts[-3:]}")
                time.sleep(0.5)
            nan = float("nan")      # default takeoff altitude (MIS_TAKEOFF_ALT)
            if s.conn.command_long(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, nan, nan, nan, nan) != M.MAV_RESULT_ACCEPTED:
                raise SystemExit(f"vehicle {s.sysid} refused to take off")
        t_end = time.monotonic() + hover_s
        while time.monotonic() < t_end:       # keep the ground-station link alive
            for s in sessions:
                s.conn.heartbeat()
                s.drain()
            time.sleep(0.5)
        alt = [round(s.view.p[2], 2) for s in sessions]
    finally:
        for s in sessions:
            s.close()
        swarm.stop()
    with open(os.path.join(log_dir, "sitl_stats.json")) as fh:
        st = json.load(fh)
    return {"vehicles": n, "hover_s": hover_s, "altitudes_m": alt,
            "scheduling": (f"SCHED_FIFO {rt_priority}" if all(fifo) else
                           "normal" if not any(fifo) else f"SCHED_FIFO for {sum(fifo)} of {len(fifo)} processes"),
            **st}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", default="1,5,10,20")
    ap.add_argument("--realtime", type=int, default=10, help="vehicles in the real-time run (0: skip)")
    ap.add_argument("--hover", type=float, default=30.0, help="real-time hover, s")
    ap.add_argument("--rt-priority", type=int, default=rtsched.DEFAULT_PRIORITY,
                    help="SCHED_FIFO priority of the real-time run's loops (0: normal scheduling)")
    a = ap.parse_args()
    print(f"{'N':>3} {'sim s':>6} {'wall s':>7} {'RTF':>6} {'loop RTF':>8}  "
          f"{'sitl':>12} {'onboard':>13} {'gcs':>12}")
    for k, n in enumerate(int(x) for x in a.sizes.split(",") if x.strip()):
        out = lockstep_row(n, 950 + 30 * k)
        cpu = out["cpu_s"] or {}
        tot = sum(cpu.values()) or 1.0
        cells = "  ".join(f"{cpu.get(p, 0):6.1f}s {100 * cpu.get(p, 0) / tot:3.0f}%" for p in ("sitl", "onboard", "gcs"))
        print(f"{n:>3} {out['sim_time_s']:6.1f} {out['wall_time_s']:7.1f} x{out['real_time_factor']:5.2f} "
              f"x{out['loop_real_time_factor']:7.2f}  {cells}", flush=True)
    if a.realtime:
        r = realtime_row(a.realtime, a.hover, 1100, a.rt_priority)
        pct = 100.0 * r["answers_missed"] / max(1, r["answers_due"])
        print(f"real time ({r['scheduling']}), {r['vehicles']} vehicles hovering {r['hover_s']:g} s: "
              f"{r['answers_missed']} of "
              f"{r['answers_due']} actuator answers missed their 5 ms deadline ({pct:.3f} %), "
              f"{r['late_frames']} of {r['frames']} frames emitted late, max lateness "
              f"{1e3 * r['max_lateness_s']:.2f} ms; altitudes {r['altitudes_m']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

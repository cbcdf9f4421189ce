"""Throughput of ``gcs log replay`` (as fast as possible) and ``gcs log rerun``.

    python bench/log_throughput.py                      # flies the default mission first
    python bench/log_throughput.py --log-dir DIR        # or use a gcs fly --log-dir
    python bench/log_throughput.py --repeat 30 --json

Replay: the flight's ``.tlog`` is concatenated ``--repeat`` times (time stamps shifted)
into a longer log and played with ``--speed max`` to a bound UDP sink; frames/s and the
multiple of real time (log seconds per wall second). Rerun: the vehicle's ``.qlog``
through the onboard pipeline (best of ``--runs``), frames/s and multiple of real time
(200 frames per simulated second), for the flown controller (bit-exact check included)
and, open loop, for a few others. Set-up (imports, building the vehicle) is not counted.
The load average is printed: other processes on the machine slow every figure.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import struct
import sys
import tempfile
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from gcs.replay import replay  # noqa: E402
from gcs.rerun import rerun  # noqa: E402
from gcs.tlog import iter_tlog  # noqa: E402


def fly_once(port_offset: int) -> str:
    from gcs import missions
    from gcs.fly import fly
    from gcs.launcher import SwarmSpec
    d = tempfile.mkdtemp(prefix="qball-bench-logs-")
    plan = missions.load_default()
    out = fly(plan.mission, plan.home, SwarmSpec(seed=1, port_offset=port_offset, log_dir=d))
    if not out["landed"]:
        raise SystemExit(f"the benchmark flight failed: {out['error']}")
    return d


def long_tlog(src: str, dst: str, repeat: int) -> tuple[int, float]:
    """``src`` played ``repeat`` times back to back; (records, log seconds)."""
    frames = list(iter_tlog(src))
    t0, t1 = frames[0].t_us, frames[-1].t_us
    span = t1 - t0 + 100_000
    n = 0
    with open(dst, "wb") as f:
        for r in range(repeat):
            shift = r * span
            f.write(b"".join(struct.pack(">Q", fr.t_us + shift) + fr.frame for fr in frames))
            n += len(frames)
    return n, (repeat * span) * 1e-6


def bench_replay(tlog: str, repeat: int) -> dict:
    dst = tlog + f".x{repeat}.tlog"
    records, log_s = long_tlog(tlog, dst, repeat)
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    sink.bind(("127.0.0.1", 0))           # bound, never read: the kernel drops what does not fit
    port = sink.getsockname()[1]
    try:
        t = time.perf_counter()
        st = replay(dst, speed=0, to=f"udpout:127.0.0.1:{port}", progress=False, interactive=False)
        wall = time.perf_counter() - t
    finally:
        sink.close()
        os.unlink(dst)
    return {"records": records, "frames_sent": st.frames_sent, "log_s": log_s, "wall_s": wall,
            "frames_per_s": st.frames_sent / wall, "x_real_time": st.log_s / wall,
            "bytes": os.path.getsize(tlog) * repeat}


def bench_rerun(qlog: str, runs: int, controller=None) -> dict:
    best = None
    for _ in range(runs):
        r = rerun(qlog, controller=controller)
        if best is None or r.wall_s < best.wall_s:
            best = r
    return {"controller": best.controller, "open_loop": best.open_loop, "exact": best.exact,
            "frames": best.frames, "sim_s": best.sim_s, "wall_s": best.wall_s,
            "frames_per_s": best.frames / best.wall_s, "x_real_time": best.sim_s / best.wall_s}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--log-dir", help="a gcs fly --log-dir (default: fly one now)")
    ap.add_argument("--port-offset", type=int, default=760, help="for the flight (default 760)")
    ap.add_argument("--repeat", type=int, default=20, help="copies of the tlog in the replay log (default 20)")
    ap.add_argument("--runs", type=int, default=3, help="reruns per controller, best taken (default 3)")
    ap.add_argument("--controllers", default="alqt,ppb_indirect",
                    help="also rerun (open loop) through these (default alqt,ppb_indirect; '' for none)")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    d = a.log_dir or fly_once(a.port_offset)
    tlog, qlog = os.path.join(d, "session.tlog"), os.path.join(d, "vehicle1.qlog")
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    out = {"log_dir": d, "load_average_1min": load, "cpus": os.cpu_count(),
           "replay": bench_replay(tlog, a.repeat), "rerun": [bench_rerun(qlog, a.runs)]}
    for c in [c for c in a.controllers.split(",") if c]:
        out["rerun"].append(bench_rerun(qlog, a.runs, c))
    if a.json:
        print(json.dumps(out))
        return 0
    rp = out["replay"]
    print(f"logs: {d} (load average {load:.1f} on {out['cpus']} CPUs)" if load is not None else f"logs: {d}")
    print(f"replay --speed max: {rp['frames_sent']} frames ({rp['log_s']:.0f} s of log, {rp['bytes'] / 1e6:.1f} MB) "
          f"in {rp['wall_s']:.2f} s: {rp['frames_per_s']:,.0f} frames/s, x{rp['x_real_time']:,.0f} real time")
    for r in out["rerun"]:
        what = "open loop" if r["open_loop"] else ("bit-exact" if r["exact"] else "NOT EXACT")
        print(f"rerun {r['controller']:<13} ({what:<9}): {r['frames']} frames ({r['sim_s']:.1f} s) in "
              f"{r['wall_s']:.3f} s: {r['frames_per_s']:,.0f} frames/s, x{r['x_real_time']:.0f} real time")
    return 0 if out["rerun"][0]["exact"] else 1


if __name__ == "__main__":
    sys.exit(main())

"""``sitl``: the Qball-X4 DAQ emulator process (one process hosts the whole swarm).

    sitl --vehicles 3 --lockstep --seed 7
    sitl --vehicles 1 --realtime --speed 2
    sitl --vehicles 1 --daq serial:/dev/pts/4      # vehicle 0's DAQ on a serial line

Exit codes: 0 normal end, 2 bad arguments or configuration, 3 lockstep timeout.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys

from protocol.daq import DAQ_FAST_CODEC
from protocol.flightlog import FlightLogWriter
from protocol.links import LinkURLError, open_link
from protocol import rtsched
from protocol.ports import PortPlan
from protocol.telemetry_codec import TELEMETRY_FAST_CODEC
from sitl.battery import Battery
from sitl.config import ConfigError, load_world
from sitl.host import TRUTH_COLUMNS, LockstepTimeout, SimVehicle, SitlHost
from sitl.fixedwing import FixedWingFleet, FixedWingParams
from sitl.qball import QballPlant
from sitl.sensors import SensorSuite

SITL_SYSID = 250
FIXEDWING_DEFAULT_ALT_M = 100.0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="sitl", description=__doc__.split("\n\n")[0])
    ap.add_argument("--vehicles", type=int, default=1, help="number of plants (default 1)")
    ap.add_argument("--type", choices=("quad", "fixedwing"), default="quad",
                    help="Qball-X4 quadrotors (default) or Piccolo-controlled fixed-wing aircraft")
    mode = ap.add_mutually_exclusive_group()
    mode.add_argument("--lockstep", dest="lockstep", action="store_true", default=True,
                      help="wait for every vehicle's answer each frame (default)")
    mode.add_argument("--realtime", dest="lockstep", action="store_false",
                      help="pace frames by the wall clock, never wait")
    ap.add_argument("--speed", type=float, default=1.0, help="real-time speed factor (default 1)")
    ap.add_argument("--seed", type=int, default=0, help="sensor-noise seed (default 0)")
    ap.add_argument("--config", help="world TOML (true parameters, spawns, wind, sensors)")
    ap.add_argument("--duration", type=float, help="stop after this much sim time, s")
    ap.add_argument("--port-offset", type=int, default=0, help="shift every port (default 0)")
    ap.add_argument("--daq", action="append", default=[], metavar="URL",
                    help="DAQ link URL for vehicle 0, 1, ... (default udpin:127.0.0.1:4560+i)")
    ap.add_argument("--clock", action="store_true",
                    help="serve the lockstep clock on udp 4555 (ground-station barrier)")
    ap.add_argument("--wait-clock", action="store_true",
                    help="do not start until a clock client has attached (implies --clock)")
    ap.add_argument("--tick-hz", type=float, default=50.0, help="clock tick rate, Hz (default 50)")
    ap.add_argument("--timeout", type=float, default=10.0, help="lockstep wait timeout, s")
    ap.add_argument("--truth-log", help="write ground truth and PWM per frame to this .qlog")
    ap.add_argument("--stats", metavar="FILE", help="write the run's statistics (frames, late frames, "
                    "missed answers, wall times) to this JSON file at exit")
    rtsched.add_argument(ap)
    ap.add_argument("-v", "--verbose", action="store_true")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="sitl: %(levelname)s %(message)s", stream=sys.stderr)
    log = logging.getLogger("sitl")
    if args.vehicles < 1:
        log.error("--vehicles must be at least 1")
        return 2
    if not args.speed > 0:
        log.error("--speed must be positive")
        return 2
    if not 0 < args.tick_hz <= 200:
        log.error("--tick-hz must be in (0, 200]")
        return 2
    if len(args.daq) > args.vehicles:
        log.error("%d --daq URLs for %d vehicles", len(args.daq), args.vehicles)
        return 2
    try:
        world = load_world(args.config, args.vehicles)
    except ConfigError as exc:
        log.error("%s", exc)
        return 2
    ports = PortPlan(offset=args.port_offset)
    if args.type == "quad":
        plant = QballPlant(world.params, wind=world.wind)
    else:
        plant = FixedWingFleet([FixedWingParams.for_role(r) for r in world.roles])
    vehicles = []
    try:
        for i in range(args.vehicles):
            url = args.daq[i] if i < len(args.daq) else ports.daq_url_sitl(i)
            link = open_link(url, source_system=i + 1, source_component=200, fast=DAQ_FAST_CODEC)
            if hasattr(link, "learn_peers"):
                link.learn_peers = False  # the host binds the vehicle's address itself
            s = world.spawns[i]
            p = s.p
            if args.type == "fixedwing" and p[2] <= 0.0:
                p = (p[0], p[1], FIXEDWING_DEFAULT_ALT_M)   # aircraft spawn in flight
            plant.set_state(i, p=p, euler=(0.0, 0.0, s.yaw_rad))
            battery = Battery(world.battery) if args.type == "quad" and world.battery.enabled else None
            vehicles.append(SimVehicle(i, link, SensorSuite(world.sensors, args.seed, i), battery=battery,
                                       faults=[f for f in world.faults if f.vehicle in (None, i)]))
        clock = None
        if args.clock or args.wait_clock:
            clock = open_link(f"udpin:{ports.host}:{ports.clock}", source_system=SITL_SYSID,
                              fast=TELEMETRY_FAST_CODEC)
    except LinkURLError as exc:
        log.error("%s", exc)
        return 2
    truth = None
    if args.truth_log:
        truth = FlightLogWriter(args.truth_log, TRUTH_COLUMNS,
                                meta={"source": "sitl", "seed": args.seed, "vehicles": args.vehicles})
    host = SitlHost(plant, vehicles, lockstep=args.lockstep, speed=args.speed, clock=clock,
                    wait_clock=args.wait_clock, tick_every=max(1, int(round(200 / args.tick_hz))),
                    timeout_s=args.timeout, duration_s=args.duration, truth_log=truth,
                    watchdog_s=world.daq_watchdog_s)
    host.install_signal_handlers()
    log.info("%d vehicle(s), %s, seed %d; DAQ on %s", args.vehicles,
             "lockstep" if args.lockstep else f"real time x{args.speed:g}", args.seed,
             ", ".join(args.daq[i] if i < len(args.daq) else ports.daq_url_sitl(i)
                       for i in range(args.vehicles)))
    if args.rt_priority:
        rtsched.request_fifo(args.rt_priority)
    try:
        st = host.run()
    except LockstepTimeout as exc:
        log.error("%s", exc)
        return 3
    log.info("stopped at t=%.3f s after %d frames in %.2f s wall (x%.1f real time after start-up)%s",
             host.t_usec * 1e-6, st.frames, st.wall_s,
             (host.t_usec * 1e-6) / st.loop_wall_s if st.loop_wall_s > 0 else 0.0,
             f", {st.late_frames} late frames, {st.answers_missed} of {st.answers_due} answers missed"
             if not args.lockstep else "")
    if args.stats:
        with open(args.stats, "w") as fh:
            json.dump({**dataclasses.asdict(st), "sim_time_s": host.t_usec * 1e-6}, fh)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""``onboard``: the per-vehicle controller process.

    onboard --sysid 1 --daq udpout:127.0.0.1:4560          # against the sitl
    onboard --sysid 1 --daq serial:/dev/ttyUSB0:921600     # against a real DAQ bridge

It runs unchanged against the emulator or real hardware: only the DAQ link URL
differs. The loop is driven by DAQ sensor frames and uses their time stamps only;
the wall clock serves the link housekeeping (DAQ contact, heartbeats while the DAQ
is silent), never control.
"""

from __future__ import annotations

import argparse
import gc
import logging
import math
import selectors
import signal
import sys
import time
from typing import Optional

from onboard.battery import BatteryMonitor
from onboard.commander import Commander, CommanderParams
from onboard.control import registry
from onboard.endpoint import GroundEndpoint, Peer
from onboard.mission_items import nav_items
from onboard.estimation.estimator import ATTITUDE_FILTERS, EstimatorParams, StateEstimator
from onboard.failsafe import Failsafe
from onboard.fixedwing import FIXEDWING_ACCEPTANCE_M, FixedWingPipeline
from onboard.frame_guard import FrameGuard
from onboard.navigator import NavParams, Navigator
from onboard.parameters import VehicleParameters
from onboard.recorder import FlightRecorder, InputRecorder, controller_terms, inputs_path
from onboard.telemetry import Home
from onboard.vehicle import VehiclePipeline
from protocol.daq import DAQ_FAST_CODEC, SensorFrameAssembler, decode_sensor_datagram, encode_actuator
from protocol.links import LinkURLError, open_link
from protocol.signing import LinkSigning, Signer, fingerprint, key_path, load_key_file
from protocol.mission import MISSION, MissionServer
from protocol.params import ParamServer
from protocol import rtsched
from protocol.ports import PortPlan
from protocol.telemetry_codec import TELEMETRY_FAST_CODEC
from pymavlink.dialects.v20 import common as mavlink
from sitl.qball import QballParams

log = logging.getLogger("onboard")

DAQ_CONTACT_S = 0.5     # heartbeat on the DAQ link until frames flow (the DAQ learns our address)
DAQ_STALE_S = 1.0       # no frame for this long (wall) -> DAQ unhealthy, wall-clock heartbeats


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="onboard", description=__doc__.split("\n\n")[0])
    ap.add_argument("--sysid", type=int, required=True, help="MAVLink system id (vehicle index + 1)")
    ap.add_argument("--daq", help="DAQ link URL (default udpout:127.0.0.1:4560+i)")
    ap.add_argument("--type", choices=("quad", "fixedwing"), default="quad",
                    help="vehicle type: Qball-X4 quadrotor (default) or Piccolo-controlled fixed wing")
    ap.add_argument("--controller", default="baseline", help="controller (see --list-controllers)")
    ap.add_argument("--list-controllers", action="store_true")
    ap.add_argument("--list-params", action="store_true", help="print every parameter and exit")
    ap.add_argument("--attitude-filter", choices=ATTITUDE_FILTERS, default="kalman")
    ap.add_argument("--port-offset", type=int, default=0)
    ap.add_argument("--no-gcs-links", action="store_true", help="no ground-station links (DAQ only)")
    ap.add_argument("--signing-key", metavar="FILE", help="MAVLink 2 signing key (64 hex digits, mode 0600): "
                    "sign everything sent to ground stations, accept only frames signed with it")
    ap.add_argument("--signing-keys", metavar="DIR", help="key store directory: use DIR/sysid-<N>.key "
                    "(docs/security.md)")
    ap.add_argument("--log", help="write the high-rate flight log (.qlog) here")
    ap.add_argument("--bus", metavar="ENDPOINT", help="publish the state on the zenoh swarm bus via this peer "
                    "(e.g. tcp/127.0.0.1:7447)")
    ap.add_argument("--bus-swarm", default="default", help="swarm name on the bus")
    ap.add_argument("--bus-hz", type=float, default=50.0, help="state publication rate, Hz (default 50)")
    ap.add_argument("--role", default="none", help="formation role published with the state")
    rtsched.add_argument(ap)
    ap.add_argument("--home", default="43.4723,-80.5449,330.0", help="home LAT,LON,ALT_AMSL")
    ap.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                    help="set a parameter at start (repeatable)")
    ap.add_argument("-v", "--verbose", action="store_true")
    return ap


class OnboardProcess:
    """Wires the links to the pure pipeline; see module docstring.

    ``open_link`` opens the DAQ and ground-station links from their URLs; ``gcs log
    rerun`` passes one that returns offline links, so a logged flight is re-run through
    exactly this wiring (pipeline, endpoint, mission and parameter servers)."""

    def __init__(self, args: argparse.Namespace, open_link=open_link):
        self.args = args
        self.sysid = args.sysid
        i = self.sysid - 1
        ports = PortPlan(offset=args.port_offset)
        lat, lon, alt = (float(x) for x in args.home.split(","))
        self.home = Home(lat, lon, alt)
        self.vparams = VehicleParameters(controller=args.controller, attitude_filter=args.attitude_filter)
        if args.type == "fixedwing":
            self.vparams.set_initial("NAV_ACC_RAD", str(FIXEDWING_ACCEPTANCE_M))
        for kv in args.param:
            name, _, value = kv.partition("=")
            self.vparams.set_initial(name.strip(), value.strip())
        self.pipeline = self._build_pipeline()
        self.daq = open_link(args.daq or ports.daq_url_onboard(i), source_system=self.sysid,
                             source_component=1, fast=DAQ_FAST_CODEC)
        self.assembler = SensorFrameAssembler()
        self.frame_guard = FrameGuard()   # absurd values, time jumps (onboard/frame_guard.py)
        links = [] if args.no_gcs_links else [
            open_link(ports.api_url(i), self.sysid, 1, fast=TELEMETRY_FAST_CODEC),
            open_link(ports.gcs_url(i), self.sysid, 1, fast=TELEMETRY_FAST_CODEC)]
        self.endpoint = GroundEndpoint(self.sysid, links, self.pipeline, self.home,
                                       takeoff_alt_rel=lambda: self.vparams.get("MIS_TAKEOFF_ALT"),
                                       mav_type=(mavlink.MAV_TYPE_FIXED_WING if args.type == "fixedwing"
                                                 else mavlink.MAV_TYPE_QUADROTOR))
        self.signer = _signer(args, self.sysid)
        if self.signer is not None:
            # one Signer for both ports: a frame captured on one and replayed on the other
            # is still a replay; the link id (the spec's channel) tells them apart
            for k, link in enumerate(links):
                link.signing = LinkSigning(self.signer, link_id=k)
            self.endpoint.signer = self.signer
        self.vparams.attach(self)
        send = lambda msg, peer: (self.endpoint.reply(peer, msg) if isinstance(peer, Peer)
                                  else self.endpoint.broadcast(msg))
        self.endpoint.mission_server = MissionServer(
            send, self.sysid, home=(lat, lon, alt), on_changed=self._mission_changed,
            on_set_current=self._mission_set_current)
        self.endpoint.param_server = ParamServer(self.vparams.store, send, self.sysid)
        terms = (self.pipeline.terms() if args.type == "fixedwing"
                 else controller_terms(self.pipeline.controller)) if args.log else []
        self.inputs = InputRecorder(inputs_path(args.log)) if args.log else None
        if self.inputs is not None:
            # every message the endpoint handles (what the links accepted: well formed and,
            # with signing, correctly signed), tagged with the frame count, so the rerun
            # applies it between the same two frames
            self.endpoint.handle = self._recording_handle(self.endpoint.handle, links)
        self.recorder = FlightRecorder(args.log, {"sysid": self.sysid, "vehicle_type": args.type,
                                                  "controller": "fixedwing_lqt" if args.type == "fixedwing"
                                                  else args.controller,
                                                  "attitude_filter": args.attitude_filter,
                                                  "params": self.vparams.snapshot(),
                                                  # what gcs log rerun needs to rebuild this process
                                                  "onboard_args": {"controller": args.controller,
                                                                   "attitude_filter": args.attitude_filter,
                                                                   "type": args.type, "home": args.home,
                                                                   "param": list(args.param)},
                                                  "home": [lat, lon, alt]},
                                       terms, self.inputs) if args.log else None
        self._stop = False
        self.bus = self.bus_pub = None
        if args.bus:
            from protocol.bus import SwarmBus
            self.bus = SwarmBus(args.bus_swarm, connect=[args.bus])
            self.bus_pub = self.bus.publisher(self.sysid, auto_seq=True)
            self._bus_period_us = int(round(1e6 / args.bus_hz))

    def _publish_state(self, rec) -> None:
        """On the bus at sensor times that are multiples of the period, so a lockstep
        supervisor ticking at a divisor of the rate always finds the sample of its tick."""
        from protocol.bus import VehicleState
        if rec.frame.time_usec % self._bus_period_us:
            return
        e, c = rec.est, self.pipeline.commander
        try:
            self.bus_pub.put(VehicleState(self.sysid, rec.frame.time_usec, e.p, e.v, e.euler,
                                          c.mode.custom_mode, c.armed, self.args.role))
        except ValueError as exc:   # a non-finite estimate: never publish it
            log.warning("state not published: %s", exc)

    def _build_pipeline(self):
        vp = self.vparams
        if self.args.type == "fixedwing":
            return FixedWingPipeline(params=vp.nav_params(), failsafe=Failsafe(vp.failsafe))
        nav = Navigator(vp.nav_params())
        ctrl = registry.create(vp.controller, params=QballParams(), gains=vp.controller_gains())
        est = StateEstimator(EstimatorParams(attitude_filter=vp.attitude_filter))
        return VehiclePipeline(ctrl, est, nav, Commander(nav, CommanderParams()),
                               failsafe=Failsafe(vp.failsafe), battery=BatteryMonitor(vp.battery))

    def _recording_handle(self, handle, links):
        index = {id(link): k for k, link in enumerate(links)}
        record = self.inputs.message

        def recorded(link, msg, addr):
            record(index.get(id(link), -1), addr, msg)
            handle(link, msg, addr)
        return recorded

    def _mission_changed(self, mission_type: int, items) -> None:
        if self.inputs is not None:
            self.inputs.mission(mission_type, items)
        if mission_type == MISSION:
            self.pipeline.nav.set_mission(nav_items(items, self.home))
            log.info("mission of %d items accepted", len(items))

    def _mission_set_current(self, seq: int) -> None:
        if self.inputs is not None:
            self.inputs.mission_current(seq)
        self.pipeline.nav.set_current(seq)

    def replace_estimator(self, attitude_filter: str) -> None:
        if self.args.type == "fixedwing":
            raise ValueError("the fixed-wing mode has no attitude filter to choose")
        self.pipeline.estimator = StateEstimator(EstimatorParams(attitude_filter=attitude_filter))

    def replace_controller(self, name: str) -> None:
        """Swap the controller (CTRL_TYPE parameter); refused while flying by the caller."""
        if self.args.type == "fixedwing":
            raise ValueError("the fixed-wing mode flies the LQT of Chapter 6 only")
        self.pipeline.controller = registry.create(name, params=QballParams(),
                                                   gains=self.vparams.controller_gains())

    def stop(self, *_a) -> None:
        self._stop = True

    def run(self) -> int:
        # everything built so far (modules, gain tables) lives for the whole flight: keep it
        # out of the cyclic collector, whose full passes over it would stall a 5 ms frame
        gc.collect()
        gc.freeze()
        sel = selectors.DefaultSelector()
        sel.register(self.daq.fileno(), selectors.EVENT_READ, None)
        for link in self.endpoint.links:
            sel.register(link.fileno(), selectors.EVENT_READ, link)
        last_frame_wall: Optional[float] = None
        last_contact = last_hb = 0.0
        ms, ps = self.endpoint.mission_server, self.endpoint.param_server
        daq_lost = False
        empty_wakeups = 0
        while not self._stop:
            for key, _ in sel.select(0.1):
                if key.data is None:
                    if self._on_daq():
                        last_frame_wall = time.monotonic()
                        empty_wakeups = 0
                    elif self._daq_datagrams == 0:
                        # readable with nothing in it, again and again: a hung-up serial line
                        # (or an ICMP storm); back off instead of spinning
                        empty_wakeups += 1
                        if empty_wakeups > 20:
                            time.sleep(0.05)
                    else:
                        empty_wakeups = 0
                else:
                    link = key.data
                    for msg, addr in link.recv():
                        self.endpoint.handle(link, msg, addr)
            if self.signer is not None:
                self.endpoint.report_signing()
            if ms is not None:
                ms.poll()
            if ps is not None:
                ps.poll()
            now = time.monotonic()
            stale = last_frame_wall is None or now - last_frame_wall > DAQ_STALE_S
            self.endpoint.daq_ok = not stale
            if stale != daq_lost and last_frame_wall is not None:
                # the vehicle cannot act without frames (docs/failsafes.md): the DAQ's watchdog
                # stops the motors; when frames return after a gap the DAQ failsafe applies
                daq_lost = stale
                text = (f"DAQ link lost: no sensor frames for {DAQ_STALE_S:g} s" if stale
                        else "DAQ sensor frames again")
                (log.error if stale else log.info)("%s", text)
                self.endpoint.statustext(mavlink.MAV_SEVERITY_CRITICAL if stale else mavlink.MAV_SEVERITY_INFO,
                                         text)
            if stale:
                if now - last_contact > DAQ_CONTACT_S:
                    self.daq.send(mavlink.MAVLink_heartbeat_message(
                        mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0,
                        mavlink.MAV_STATE_BOOT, 3))
                    last_contact = now
                if now - last_hb > 1.0:
                    self.endpoint.heartbeat_without_daq()
                    last_hb = now
        self._log_link_stats()
        if self.recorder is not None:
            self.recorder.close()
        if self.bus is not None:
            self.bus.close()
        return 0

    def _log_link_stats(self) -> None:
        """One line at exit: what the links received and refused (the fuzzer reads it)."""
        gl = self.endpoint.links
        es = self.endpoint.stats
        log.info("link stats: ground frames in %d, malformed %d, unknown ids %d, foreign %d; "
                 "endpoint commands %d, rejected %d, ignored %d; signing rejected %d; "
                 "DAQ frames in %d, DAQ malformed %d, sensor frames rejected %d",
                 sum(l.stats.frames_in for l in gl), sum(l.stats.bad_frames for l in gl),
                 sum(l.stats.unknown_messages for l in gl), sum(l.stats.foreign_datagrams for l in gl),
                 es.commands, es.rejected, es.ignored, self.endpoint.signing_rejected,
                 self.daq.stats.frames_in, self.daq.stats.bad_frames,
                 self.assembler.rejected + self.frame_guard.rejected)

    def _frames(self):
        """Sensor frames from the DAQ link: whole-frame datagrams take the fast path,
        anything else (serial byte streams, other messages) the generic parser."""
        link = self.daq
        batch = link.recv_raw()
        self._daq_datagrams = len(batch)
        for data, peer in batch:
            f = decode_sensor_datagram(data) if link.parser_idle(peer) else None
            if f is not None:
                link.stats.frames_in += 3
                yield f
                continue
            for msg in link.parse(data, peer):
                f = self.assembler.add(msg)
                if f is not None:
                    yield f

    def _on_daq(self) -> bool:
        got = False
        for frame in self._frames():
            if not self.frame_guard.accept(frame):
                continue
            before = self.pipeline.last
            out = self.pipeline.on_frame(frame)
            if out is None:
                continue
            self.daq.send_bytes(encode_actuator(self.daq.codec, out))
            got = True
            if out is before:
                continue  # a resent frame: answered again, nothing new happened
            rec = self.pipeline.record
            self.endpoint.daq_ok = True
            self.endpoint.after_frame(rec)
            if self.recorder is not None:
                c = self.pipeline.commander
                self.recorder.write(rec, c.armed, c.mode.custom_mode, c.nav.task, c.nav.current)
            if self.bus_pub is not None:
                self._publish_state(rec)
        return got


def _signer(args: argparse.Namespace, sysid: int) -> Optional[Signer]:
    """The vehicle's Signer from --signing-key FILE / --signing-keys DIR, or None."""
    one, store = getattr(args, "signing_key", None), getattr(args, "signing_keys", None)
    if one and store:
        raise ValueError("give --signing-key or --signing-keys, not both")
    path = one or (key_path(store, sysid) if store else None)
    if path is None:
        return None
    return Signer(load_key_file(path), own_sysid=sysid)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format=f"onboard[{args.sysid}]: %(levelname)s %(message)s", stream=sys.stderr)
    if args.list_controllers:
        print("\n".join(f"{registry.CONTROLLERS[n][0]}  {n}" for n in registry.names()))
        return 0
    if args.list_params:
        for name, value, doc in VehicleParameters(args.controller, args.attitude_filter).describe():
            print(f"{name:<16} {value:<14} {doc}")
        return 0
    if not 1 <= args.sysid <= 250:
        log.error("--sysid must be in 1..250")
        return 2
    if not (math.isfinite(args.bus_hz) and args.bus_hz > 0) or round(1e6 / args.bus_hz) % 5000:
        # states go out on sensor frames (every 5 ms): the period must be a whole number of them
        log.error("--bus-hz must divide the 200 Hz sensor rate (200, 100, 50, 40, 25, ...), got %g", args.bus_hz)
        return 2
    try:
        proc = OnboardProcess(args)
    except (LinkURLError, ValueError) as exc:
        log.error("%s", exc)
        return 2
    if proc.signer is not None:
        log.info("MAVLink signing on the ground-station links (key %s): unsigned or wrongly signed "
                 "frames are rejected", fingerprint(proc.signer.key))
    signal.signal(signal.SIGTERM, proc.stop)
    signal.signal(signal.SIGINT, proc.stop)
    log.info("controller %s, attitude filter %s, DAQ %s", args.controller, args.attitude_filter,
             args.daq or PortPlan(offset=args.port_offset).daq_url_onboard(args.sysid - 1))
    if args.rt_priority:
        rtsched.request_fifo(args.rt_priority)   # after set-up: gain tables are not real-time work
    return proc.run()


if __name__ == "__main__":
    sys.exit(main())

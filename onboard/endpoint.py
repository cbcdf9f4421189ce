"""The vehicle's MAVLink endpoint toward ground stations and API clients.

It owns the ground-station links (PX4's ports: telemetry to 14540+i from 14580+i and
to 14550 from 18570+i, answering whoever writes to those ports), streams telemetry
scheduled in *sensor* time, and dispatches what arrives:

* COMMAND_LONG / COMMAND_INT -> onboard.commands (COMMAND_ACK to the sender);
* the mission protocol -> protocol.mission.MissionServer, the parameter protocol ->
  protocol.params.ParamServer;
* SET_POSITION_TARGET_LOCAL_NED -> validated offboard setpoints;
* TIMESYNC requests -> answered at once with the vehicle's time (the ground
  station's lockstep flush relies on this: a TIMESYNC answer proves every message
  sent before it on that link has been processed);
* PING requests -> answered to the sender (as PX4 does; MAVSDK pings every 5 s).

Every rejection is counted in ``rejected`` and logged with the reason; malformed or
foreign-targeted messages change nothing.

With MAVLink signing (``signer``, set by onboard.main from ``--signing-key``), the links
drop every frame that is not correctly signed before it gets here; ``report_signing``
turns their count into a rate-limited log line and STATUSTEXT, and SYS_STATUS carries
the total in ``errors_count1`` (docs/security.md).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import Callable, Optional

from pymavlink.dialects.v20 import common as mavlink

from onboard import telemetry as tm
from onboard.commander import Commander
from onboard.commands import CommandContext, handle_command
from onboard.control.base import Reference
from onboard.vehicle import FrameRecord, VehiclePipeline
from protocol import frames
from protocol.links import Link

log = logging.getLogger("onboard.endpoint")

M = mavlink
DEFAULT_RATES_HZ = {
    M.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    M.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 5.0,
    M.MAVLINK_MSG_ID_ATTITUDE: 50.0,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 50.0,
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 10.0,
    M.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
    M.MAVLINK_MSG_ID_MISSION_CURRENT: 1.0,
    M.MAVLINK_MSG_ID_VFR_HUD: 4.0,
    M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: 10.0,
    M.MAVLINK_MSG_ID_BATTERY_STATUS: 1.0,
}

PROTOCOL_VERSION_ID = 300   # not in every pymavlink common dialect
INT32_MAX = 2**31 - 1

SETPOINT_POS_MAX_M = 1000.0
SETPOINT_VEL_MAX_MPS = 20.0
SETPOINT_ACC_MAX_MPS2 = 20.0


@dataclass
class EndpointStats:
    commands: int = 0
    rejected: int = 0
    setpoints: int = 0
    ignored: int = 0


@dataclass
class Peer:
    """Where to answer: the link a message came in on and the sender's address."""

    link: Link
    addr: tuple


class GroundEndpoint:
    def __init__(self, sysid: int, links: list[Link], pipeline: VehiclePipeline, home: tm.Home,
                 takeoff_alt_rel: Callable[[], float] = lambda: 1.0, compid: int = 1,
                 mav_type: int = M.MAV_TYPE_QUADROTOR):
        self.sysid = sysid
        self.compid = compid
        self.mav_type = mav_type
        self.links = links
        self.pipeline = pipeline
        self.commander: Commander = pipeline.commander
        self.home = home
        self.takeoff_alt_rel = takeoff_alt_rel
        self.stats = EndpointStats()
        self.rates_hz = dict(DEFAULT_RATES_HZ)
        self._next_due: dict[int, float] = {}
        self.mission_server = None   # protocol.mission.MissionServer, wired by onboard.main
        self.param_server = None     # protocol.params.ParamServer
        self.last_gcs_heartbeat_t: Optional[float] = None
        self.daq_ok = False
        self._last_mission_current: Optional[tuple] = None
        self._reject_log: dict[str, tuple[float, int]] = {}
        self.signer = None           # protocol.signing.Signer when the links sign
        self._sig_reported = 0
        self._sig_warned_at = -math.inf
        self.ctx = CommandContext(
            commander=self.commander, est=lambda: self.pipeline.est,
            home_alt_amsl=lambda: self.home.alt_m, takeoff_alt_rel=self.takeoff_alt_rel,
            message_factory=self.message_by_id, set_interval=self.set_interval,
            set_speed=self._set_speed,
            home_geodetic=lambda: (self.home.lat_deg, self.home.lon_deg, self.home.alt_m))

    # -- outgoing -----------------------------------------------------------------------
    def broadcast(self, msg) -> None:
        """Encode once per link, send to every peer of every link."""
        for link in self.links:
            link.send(msg)

    def reply(self, peer: Peer, msg) -> None:
        peer.link.send(msg, peer.addr)

    def statustext(self, severity: int, text: str) -> None:
        self.broadcast(tm.statustext(severity, text))

    def _set_speed(self, v: float) -> bool:
        self.pipeline.nav._speed = v
        return True

    def set_interval(self, msg_id: int, interval_us: float) -> bool:
        if msg_id not in DEFAULT_RATES_HZ:
            return False
        if interval_us == 0:
            self.rates_hz[msg_id] = DEFAULT_RATES_HZ[msg_id]
        elif interval_us < 0:
            self.rates_hz[msg_id] = 0.0
        else:
            self.rates_hz[msg_id] = min(200.0, 1e6 / interval_us)
        self._next_due.pop(msg_id, None)
        return True

    def message_by_id(self, msg_id: int):
        rec = self.pipeline.record
        t_us = rec.frame.time_usec if rec is not None else 0
        if msg_id == M.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return tm.autopilot_version(self.sysid)
        if msg_id == PROTOCOL_VERSION_ID:
            # pymavlink's common dialect may lack PROTOCOL_VERSION (300); then it is
            # "not available" (UNSUPPORTED), never an AttributeError that fails the command
            return tm.protocol_version() if hasattr(M, "MAVLink_protocol_version_message") else None
        if msg_id == M.MAVLINK_MSG_ID_HOME_POSITION:
            return tm.home_position(self.home, t_us)
        if msg_id in DEFAULT_RATES_HZ:
            return self._build(msg_id, rec)
        return None

    def _build(self, msg_id: int, rec: Optional[FrameRecord]):
        c = self.commander
        if msg_id == M.MAVLINK_MSG_ID_HEARTBEAT:
            return tm.heartbeat(c, self.daq_ok, self.mav_type)
        if msg_id == M.MAVLINK_MSG_ID_SYS_STATUS:
            errors = sum(l.stats.bad_frames for l in self.links)
            mv, ca, pct = tm.battery_fields(getattr(self.pipeline, "battery", None))
            msg = tm.sys_status(rec, self.daq_ok, errors, mv, pct, signing_rejected=self.signing_rejected)
            msg.current_battery = ca
            return msg
        if msg_id == M.MAVLINK_MSG_ID_BATTERY_STATUS:
            mon = getattr(self.pipeline, "battery", None)
            return tm.battery_status(mon) if mon is not None and mon.remaining is not None else None
        if msg_id == M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            return tm.extended_sys_state(c)
        if msg_id == M.MAVLINK_MSG_ID_MISSION_CURRENT:
            return tm.mission_current(c)
        if msg_id == M.MAVLINK_MSG_ID_HOME_POSITION:
            return tm.home_position(self.home, rec.frame.time_usec if rec else 0)
        if rec is None:
            return None
        if msg_id == M.MAVLINK_MSG_ID_ATTITUDE:
            return tm.attitude(rec)
        if msg_id == M.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            return tm.local_position(rec)
        if msg_id == M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            return tm.global_position(rec, self.home)
        if msg_id == M.MAVLINK_MSG_ID_VFR_HUD:
            return tm.vfr_hud(rec)
        if msg_id == M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED:
            return tm.position_target(rec)
        return None

    def after_frame(self, rec: FrameRecord) -> None:
        """Stream what is due at this frame's sensor time and announce events."""
        t = rec.frame.t
        for kind, seq in rec.events:
            if kind == "reached":
                self.broadcast(M.MAVLink_mission_item_reached_message(seq))
            elif kind == "current":
                self._send_mission_current()
        for text in self.commander.events:
            self.statustext(M.MAV_SEVERITY_INFO, text)
        self.commander.events.clear()
        for severity, text in self.commander.alerts:   # failsafes (onboard/failsafe.py)
            self.statustext(severity, text)
        self.commander.alerts.clear()
        for msg_id, hz in self.rates_hz.items():
            if hz <= 0:
                continue
            due = self._next_due.get(msg_id)
            if due is None or t >= due - 1e-9:
                msg = self._build(msg_id, rec)
                if msg is not None:
                    self.broadcast(msg)
                period = 1.0 / hz
                self._next_due[msg_id] = t + period if due is None or t - due > period else due + period

    def _send_mission_current(self) -> None:
        self.broadcast(tm.mission_current(self.commander))

    def heartbeat_without_daq(self) -> None:
        """Called by the main loop on the wall clock when no DAQ frames arrive."""
        self.broadcast(tm.heartbeat(self.commander, False, self.mav_type))
        self.broadcast(tm.sys_status(self.pipeline.record, False,
                                     sum(l.stats.bad_frames for l in self.links),
                                     signing_rejected=self.signing_rejected))

    # -- signing ----------------------------------------------------------------------------
    @property
    def signing_rejected(self) -> int:
        """Frames the links refused for their signature (0 without signing)."""
        return self.signer.stats.rejected if self.signer is not None else 0

    def report_signing(self, now: Optional[float] = None) -> None:
        """At most once a second (wall clock), if frames were refused by signing since the
        last report: a log line with the reasons and a STATUSTEXT warning."""
        total = self.signing_rejected
        if total == self._sig_reported:
            return
        now = time.monotonic() if now is None else now
        if now - self._sig_warned_at < 1.0:
            return
        st = self.signer.stats
        new = total - self._sig_reported
        log.warning("vehicle %d: MAVLink signing rejected %d frame(s) (total %d: %s); last: %s",
                    self.sysid, new, total, st.breakdown(), st.last_rejection)
        self.statustext(M.MAV_SEVERITY_WARNING, f"signing: {new} frames rejected ({total} total)")
        self._sig_reported, self._sig_warned_at = total, now

    # -- incoming -------------------------------------------------------------------------
    def _for_us(self, msg) -> bool:
        ts = getattr(msg, "target_system", 0)
        return ts in (0, self.sysid)

    def handle(self, link: Link, msg, addr) -> None:
        mid = msg.get_msgId()
        peer = Peer(link, addr)
        if mid == M.MAVLINK_MSG_ID_HEARTBEAT:
            if msg.type == M.MAV_TYPE_GCS:
                self.last_gcs_heartbeat_t = self.pipeline.est.t
                if hasattr(self.pipeline, "gcs_heartbeat"):   # the link-loss failsafe
                    self.pipeline.gcs_heartbeat(self.pipeline.est.t)
            return
        if mid == M.MAVLINK_MSG_ID_TIMESYNC:
            if msg.tc1 == 0 and self._for_us(msg):
                # our time in ns; at least 1, since tc1 = 0 marks a request
                now_ns = max(1, (self.pipeline.last.time_usec * 1000) if self.pipeline.last else 0)
                self.reply(peer, M.MAVLink_timesync_message(now_ns, msg.ts1))
            return
        if mid == M.MAVLINK_MSG_ID_PING:
            # a ping request (target 0/0) is answered to its sender, as PX4 does (MAVSDK
            # pings every 5 s to measure link latency)
            if msg.target_system == 0 and msg.target_component == 0:
                self.reply(peer, M.MAVLink_ping_message(msg.time_usec, msg.seq, msg.get_srcSystem(),
                                                        msg.get_srcComponent()))
            return
        if not self._for_us(msg):
            self.stats.ignored += 1
            return
        if mid in (M.MAVLINK_MSG_ID_COMMAND_LONG, M.MAVLINK_MSG_ID_COMMAND_INT):
            self._on_command(peer, msg)
        elif mid == M.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED:
            self._on_setpoint(msg)
        elif mid == M.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET:
            self._on_attitude_target(msg)
        elif self.mission_server is not None and self.mission_server.handle(msg, peer):
            return
        elif self.param_server is not None and self.param_server.handle(msg, peer):
            return
        else:
            self.stats.ignored += 1

    def _on_command(self, peer: Peer, msg) -> None:
        self.stats.commands += 1
        if getattr(msg, "target_component", 0) not in (0, self.compid):
            self.stats.ignored += 1
            return
        frame = M.MAV_FRAME_GLOBAL  # COMMAND_LONG positions: lat/lon deg, alt AMSL
        if msg.get_msgId() == M.MAVLINK_MSG_ID_COMMAND_INT:
            # x/y are degE7 in the global frames (the only ones our commands take);
            # INT32_MAX means "not set" (e.g. DO_REPOSITION: stay here), passed on as NaN
            xy = [math.nan if v == INT32_MAX else v * 1e-7 for v in (msg.x, msg.y)]
            params = [msg.param1, msg.param2, msg.param3, msg.param4, xy[0], xy[1], msg.z]
            frame = msg.frame
        else:
            params = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
        out = handle_command(self.ctx, msg.command, params, frame)
        if out.result != M.MAV_RESULT_ACCEPTED:
            self.stats.rejected += 1
            log.warning("vehicle %d: command %d rejected (%d): %s", self.sysid, msg.command,
                        out.result, out.reason)
            if out.result != M.MAV_RESULT_UNSUPPORTED:
                self.statustext(M.MAV_SEVERITY_WARNING, out.reason)
        self.reply(peer, M.MAVLink_command_ack_message(
            msg.command, out.result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()))
        for r in out.replies:
            if r is not None:
                self.reply(peer, r)

    def _reject(self, what: str, reason: str) -> None:
        """Count and log a refused message; a stream of them is logged once per second."""
        self.stats.rejected += 1
        now = time.monotonic()
        last, n = self._reject_log.get(what, (0.0, 0))
        if now - last >= 1.0:
            more = f" (and {n} more in the last second)" if n else ""
            log.warning("vehicle %d: %s rejected: %s%s", self.sysid, what, reason, more)
            self._reject_log[what] = (now, 0)
        else:
            self._reject_log[what] = (last, n + 1)

    def _on_setpoint(self, msg) -> None:
        reason = setpoint_problem(msg)
        if reason is not None:
            return self._reject("SET_POSITION_TARGET_LOCAL_NED", reason)
        self.stats.setpoints += 1
        self.commander.offboard_setpoint(self.pipeline.est, setpoint_reference(msg, self.pipeline.nav.psi_d))

    def _on_attitude_target(self, msg) -> None:
        reason = attitude_target_problem(msg)
        if reason is not None:
            return self._reject("SET_ATTITUDE_TARGET", reason)
        self.stats.setpoints += 1
        euler = frames.euler_from_ned(*frames.euler_from_quat(msg.q))
        self.commander.offboard_attitude(self.pipeline.est, euler)


IGN_POS = 0b111
IGN_VEL = 0b111 << 3
IGN_ACC = 0b111 << 6
IGN_YAW = 1 << 10


def setpoint_problem(msg) -> Optional[str]:
    """Why a SET_POSITION_TARGET_LOCAL_NED cannot be flown, or None if it can."""
    if msg.coordinate_frame != M.MAV_FRAME_LOCAL_NED:
        return f"coordinate frame {msg.coordinate_frame} not supported (use MAV_FRAME_LOCAL_NED)"
    m = msg.type_mask
    if m & IGN_POS:
        return "position must be given (type_mask ignores x/y/z)"
    checks = [("x", msg.x, SETPOINT_POS_MAX_M), ("y", msg.y, SETPOINT_POS_MAX_M),
              ("z", msg.z, SETPOINT_POS_MAX_M)]
    if not m & IGN_VEL:
        checks += [("vx", msg.vx, SETPOINT_VEL_MAX_MPS), ("vy", msg.vy, SETPOINT_VEL_MAX_MPS),
                   ("vz", msg.vz, SETPOINT_VEL_MAX_MPS)]
    if not m & IGN_ACC:
        checks += [("afx", msg.afx, SETPOINT_ACC_MAX_MPS2), ("afy", msg.afy, SETPOINT_ACC_MAX_MPS2),
                   ("afz", msg.afz, SETPOINT_ACC_MAX_MPS2)]
    if not m & IGN_YAW:
        checks.append(("yaw", msg.yaw, 4 * math.pi))
    for name, v, lim in checks:
        if not math.isfinite(v):
            return f"{name} is not finite"
        if abs(v) > lim:
            return f"{name}={v:g} outside +-{lim:g}"
    if msg.z > 1.0:
        return f"z={msg.z:g} m is below the floor (NED z positive down)"
    return None


ATT_IGNORE_ATTITUDE = 1 << 7
MAX_TILT_TARGET_RAD = 0.6


def attitude_target_problem(msg) -> Optional[str]:
    """Why a SET_ATTITUDE_TARGET cannot be flown, or None. Only the attitude is used
    (roll/pitch tracked by the attitude loop, altitude held); rates and thrust are ignored."""
    if msg.type_mask & ATT_IGNORE_ATTITUDE:
        return "attitude must be given (type_mask ignores it)"
    q = msg.q
    if not all(math.isfinite(c) for c in q):
        return "quaternion is not finite"
    n = math.sqrt(sum(c * c for c in q))
    if abs(n - 1.0) > 0.05:
        return f"quaternion norm {n:.3f} is not 1"
    roll, pitch, _ = frames.euler_from_quat(q)
    if max(abs(roll), abs(pitch)) > MAX_TILT_TARGET_RAD:
        return f"tilt of {math.degrees(max(abs(roll), abs(pitch))):.0f} deg exceeds {math.degrees(MAX_TILT_TARGET_RAD):.0f} deg"
    return None


def setpoint_reference(msg, psi_default: float) -> Reference:
    m = msg.type_mask
    p = frames.ned_to_enu((msg.x, msg.y, msg.z))
    v = frames.ned_to_enu((msg.vx, msg.vy, msg.vz)) if not m & IGN_VEL else (0.0, 0.0, 0.0)
    a = frames.ned_to_enu((msg.afx, msg.afy, msg.afz)) if not m & IGN_ACC else (0.0, 0.0, 0.0)
    psi = frames.euler_from_ned(0.0, 0.0, msg.yaw)[2] if not m & IGN_YAW else psi_default
    return Reference(p=p, v=v, a=a, psi=psi)

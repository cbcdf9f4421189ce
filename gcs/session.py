"""The ground station's view of one vehicle over MAVLink (what any GCS would see).

``VehicleSession`` talks to vehicle i through its ground-station port (18570+i),
from an ephemeral local port, so it never holds 14540+i or 14550 and coexists with
QGroundControl or MAVSDK. ``flush`` is the lockstep barrier: a TIMESYNC request
answered by the vehicle proves that every message we sent before it has been
processed and that every message it sent before the answer has arrived.
"""

from __future__ import annotations

import itertools
import math
import os
import time
from dataclasses import dataclass, field
from typing import Optional

from pymavlink.dialects.v20 import common as mavlink

from protocol import frames
from protocol.client import Connection
from protocol.telemetry_codec import TELEMETRY_FAST_CODEC
from protocol.links import UdpLink
from protocol.modes import FlightMode
from protocol.ports import PortPlan
from protocol.signing import LinkSigning, Signer

M = mavlink
_tokens = itertools.count(1)


class FlushTimeout(TimeoutError):
    pass


@dataclass
class VehicleView:
    """Telemetry-derived state of one vehicle (thesis frame)."""

    sysid: int
    heartbeat: bool = False
    armed: bool = False
    custom_mode: int = 0
    system_status: int = 0
    landed_state: int = M.MAV_LANDED_STATE_UNDEFINED
    p: tuple[float, float, float] = (math.nan, math.nan, math.nan)
    v: tuple[float, float, float] = (0.0, 0.0, 0.0)
    euler: tuple[float, float, float] = (0.0, 0.0, 0.0)
    t_boot_s: float = 0.0
    sensors_healthy: int = 0
    mission_current: int = 0
    mission_total: int = 0
    reached: list[int] = field(default_factory=list)
    texts: list[str] = field(default_factory=list)
    messages: int = 0
    heartbeats: int = 0
    target: Optional[tuple[float, float, float]] = None   # POSITION_TARGET_LOCAL_NED, ENU
    t_wall: Optional[float] = None                        # monotonic time of the last position

    @property
    def tracking_error(self) -> Optional[float]:
        if self.target is None or math.isnan(self.p[0]):
            return None
        return math.dist(self.p, self.target)

    @property
    def mode(self) -> Optional[FlightMode]:
        try:
            return FlightMode.from_custom_mode(self.custom_mode)
        except ValueError:
            return None

    def apply(self, msg) -> None:
        self.messages += 1
        t = msg.get_type()
        if t == "HEARTBEAT":
            self.heartbeat = True
            self.heartbeats += 1
            self.armed = bool(msg.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
            self.custom_mode = msg.custom_mode
            self.system_status = msg.system_status
        elif t == "LOCAL_POSITION_NED":
            self.p = frames.ned_to_enu((msg.x, msg.y, msg.z))
            self.v = frames.ned_to_enu((msg.vx, msg.vy, msg.vz))
            self.t_boot_s = msg.time_boot_ms * 1e-3
            self.t_wall = time.monotonic()
        elif t == "POSITION_TARGET_LOCAL_NED":
            self.target = frames.ned_to_enu((msg.x, msg.y, msg.z))
        elif t == "ATTITUDE":
            self.euler = frames.euler_from_ned(msg.roll, msg.pitch, msg.yaw)
        elif t == "EXTENDED_SYS_STATE":
            self.landed_state = msg.landed_state
        elif t == "SYS_STATUS":
            self.sensors_healthy = msg.onboard_control_sensors_health
        elif t == "MISSION_CURRENT":
            self.mission_current, self.mission_total = msg.seq, msg.total
        elif t == "MISSION_ITEM_REACHED":
            if msg.seq not in self.reached:
                self.reached.append(msg.seq)
        elif t == "STATUSTEXT":
            self.texts.append(msg.text)

    @property
    def on_ground(self) -> bool:
        return self.landed_state == M.MAV_LANDED_STATE_ON_GROUND


class VehicleSession:
    """``signing_key``: MAVLink 2 signing (docs/security.md): everything we send is signed
    with it, and only frames correctly signed with it are accepted from the vehicle."""

    def __init__(self, index: int, ports: PortPlan = PortPlan(), source_system: int = 255,
                 signing_key: Optional[bytes] = None):
        self.index = index
        self.sysid = ports.sysid(index)
        # telemetry decoded on the fast path: the lockstep barrier waits for this process
        link = UdpLink(default_peer=(ports.host, ports.gcs_local(index)), learn_peers=False,
                       only_default_peer=True, fast=TELEMETRY_FAST_CODEC)
        if signing_key is not None:
            # link id: this process's (the pid's low byte), so two ground-station processes
            # with the same system id are separate signing streams at the vehicle
            link.signing = LinkSigning(Signer(signing_key, own_sysid=source_system),
                                       link_id=os.getpid() & 0xFF)
        self.conn = Connection(link, self.sysid, source_system=source_system)
        self.view = VehicleView(self.sysid)

    def connect(self, timeout: float = 5.0) -> bool:
        """Announce ourselves (GCS heartbeats, 2 Hz) until the vehicle's heartbeat arrives."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.conn.heartbeat()
            hb = self.conn.wait_for("HEARTBEAT", timeout=min(0.5, max(0.0, deadline - time.monotonic())))
            if hb is not None:
                self.view.apply(hb)
                return True
        return False

    def drain(self) -> None:
        """Apply everything received so far to the view (non-blocking)."""
        self.conn.pump()
        while self.conn.queue:
            self.view.apply(self.conn.queue.popleft())

    def flush(self, timeout: float = 10.0) -> None:
        """TIMESYNC round trip; all telemetry up to the answer lands in ``view``."""
        self.wait_flush(self.send_flush(), timeout)

    def send_flush(self) -> int:
        token = next(_tokens)
        self.conn.send(M.MAVLink_timesync_message(0, token))
        return token

    def wait_flush(self, token: int, timeout: float = 10.0) -> None:
        deadline = time.monotonic() + timeout
        last = time.monotonic()
        while True:
            msg = self.conn.recv(0.05)
            if msg is not None:
                self.view.apply(msg)
                if msg.get_type() == "TIMESYNC" and msg.tc1 != 0 and msg.ts1 == token:
                    return
            now = time.monotonic()
            if now > deadline:
                raise FlushTimeout(f"vehicle {self.sysid} did not answer TIMESYNC within {timeout:g} s")
            if now - last > 0.5:  # a lost datagram: ask again (same token)
                self.conn.send(M.MAVLink_timesync_message(0, token))
                last = now

    def close(self) -> None:
        self.conn.close()

"""The ground station's side of the sitl's lockstep clock (see sitl/host.py).

Each tick brings ground truth for every vehicle and a TIMESYNC(tc1=0, ts1=t_ns);
the sitl integrates no further until we echo it. Whatever the ground station does
for the vehicles in between (mission script, formation supervisor) therefore
happens at a fixed simulation time, which is what makes lockstep runs repeat.
"""

from __future__ import annotations

import selectors
import time
from dataclasses import dataclass, field
from typing import Optional

from pymavlink.dialects.v20 import common as mavlink

from protocol import frames
from protocol.links import UdpLink
from protocol.ports import PortPlan
from protocol.telemetry_codec import TELEMETRY_FAST_CODEC

M = mavlink


class ClockTimeout(TimeoutError):
    pass


@dataclass
class Truth:
    """Ground truth of one vehicle at a tick, in the thesis frame (ENU)."""

    p: tuple[float, float, float] = (0.0, 0.0, 0.0)
    v: tuple[float, float, float] = (0.0, 0.0, 0.0)
    euler: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass
class Tick:
    t_ns: int
    truth: dict[int, Truth] = field(default_factory=dict)   # by system id

    @property
    def t(self) -> float:
        return self.t_ns * 1e-9


class ClockClient:
    def __init__(self, ports: PortPlan = PortPlan(), source_system: int = 254):
        self.link = UdpLink(default_peer=(ports.host, ports.clock), learn_peers=False,
                            only_default_peer=True, fast=TELEMETRY_FAST_CODEC,
                            source_system=source_system, source_component=mavlink.MAV_COMP_ID_MISSIONPLANNER)
        self._sel = selectors.DefaultSelector()
        self._sel.register(self.link.fileno(), selectors.EVENT_READ)
        self._truth: dict[int, Truth] = {}
        self.last: Optional[Tick] = None

    def attach(self) -> None:
        self.link.send(M.MAVLink_heartbeat_message(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0,
                                                   M.MAV_STATE_ACTIVE, 3))

    def detach(self) -> None:
        self.link.send(M.MAVLink_heartbeat_message(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0,
                                                   M.MAV_STATE_POWEROFF, 3))

    def wait_tick(self, timeout: float = 30.0, reattach_s: float = 0.5) -> Tick:
        """Block until the next tick (re-announcing ourselves until the first one)."""
        deadline = time.monotonic() + timeout
        last_attach = time.monotonic()
        while True:
            for msg, _ in self.link.recv():
                sysid = msg.get_srcSystem()
                if msg.get_msgId() == M.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
                    tr = self._truth.setdefault(sysid, Truth())
                    tr.p = frames.ned_to_enu((msg.x, msg.y, msg.z))
                    tr.v = frames.ned_to_enu((msg.vx, msg.vy, msg.vz))
                elif msg.get_msgId() == M.MAVLINK_MSG_ID_ATTITUDE:
                    tr = self._truth.setdefault(sysid, Truth())
                    tr.euler = frames.euler_from_ned(msg.roll, msg.pitch, msg.yaw)
                elif msg.get_msgId() == M.MAVLINK_MSG_ID_TIMESYNC and msg.tc1 == 0:
                    tick = Tick(msg.ts1, {k: Truth(v.p, v.v, v.euler) for k, v in self._truth.items()})
                    self.last = tick
                    return tick
            now = time.monotonic()
            if now > deadline:
                raise ClockTimeout(f"no lockstep tick from the sitl within {timeout:.0f} s")
            if self.last is None and now - last_attach > reattach_s:
                self.attach()
                last_attach = now
            self._sel.select(min(0.1, max(0.0, deadline - now)))

    def ack(self, tick: Tick) -> None:
        self.link.send(M.MAVLink_timesync_message(1, tick.t_ns))

    def close(self) -> None:
        self.link.close()

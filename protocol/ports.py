"""Where every vehicle is reachable: PX4's port conventions (see docs/architecture.md).

Vehicle i (0-based, MAVLink system id i+1):

* sends telemetry to 127.0.0.1:14540+i from local port 14580+i (an offboard/API
  client such as MAVSDK listens on 14540+i);
* sends telemetry to 127.0.0.1:14550 from local port 18570+i (QGroundControl or
  our ground station listens there, or writes to 18570+i from anywhere);
* exchanges its DAQ/HIL frames with the sitl on 4560+i (the sitl binds it).

The sitl's lockstep clock (ticks for the ground station, see sitl/host.py) is on
4555; the zenoh swarm bus's ground-station peer listens on 7447. ``offset`` shifts every port by the same amount so that two independent
stacks (e.g. tests running beside a live swarm) never collide.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class PortPlan:
    offset: int = 0
    host: str = "127.0.0.1"

    def sysid(self, i: int) -> int:
        return i + 1

    def daq(self, i: int) -> int:
        return 4560 + i + self.offset

    def api_remote(self, i: int) -> int:
        return 14540 + i + self.offset

    def api_local(self, i: int) -> int:
        return 14580 + i + self.offset

    @property
    def gcs_remote(self) -> int:
        return 14550 + self.offset

    def gcs_local(self, i: int) -> int:
        return 18570 + i + self.offset

    @property
    def clock(self) -> int:
        return 4555 + self.offset

    @property
    def bus(self) -> int:
        """The zenoh swarm bus: the ground station's peer listens here (protocol/bus.py)."""
        return 7447 + self.offset

    @property
    def bus_endpoint(self) -> str:
        return f"tcp/{self.host}:{self.bus}"

    # URLs ------------------------------------------------------------------
    def daq_url_sitl(self, i: int) -> str:
        return f"udpin:{self.host}:{self.daq(i)}"

    def daq_url_onboard(self, i: int) -> str:
        return f"udpout:{self.host}:{self.daq(i)}"

    def api_url(self, i: int) -> str:
        return f"udp:{self.host}:{self.api_local(i)}>{self.host}:{self.api_remote(i)}"

    def gcs_url(self, i: int) -> str:
        return f"udp:{self.host}:{self.gcs_local(i)}>{self.host}:{self.gcs_remote}"

    def vehicle_url_for_clients(self, i: int) -> str:
        """How a ground-station client reaches vehicle i without holding 14550."""
        return f"udpout:{self.host}:{self.gcs_local(i)}"

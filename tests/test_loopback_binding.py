"""Nothing listens beyond loopback unless configured (docs/security.md).

A live swarm (sitl + onboard in real time, publishing on the zenoh bus) and a ground-station
session: every UDP and TCP socket owned by those processes, found through /proc/<pid>/fd and
/proc/net/{udp,tcp}{,6} (no psutil), must be bound to 127.0.0.1 (or ::1), and the default
ports of the port plan must be among them.
"""

import os
import sys
import time

import pytest

from gcs.launcher import Swarm, SwarmSpec
from gcs.session import VehicleSession

pytestmark = [pytest.mark.timeout(60),
              pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")]
OFFSET = 430
LOOPBACK = {"127.0.0.1", "::1"}


def _addr(hexaddr: str) -> tuple[str, int]:
    host, port = hexaddr.split(":")
    if len(host) == 8:        # IPv4, little-endian
        ip = ".".join(str(int(host[i:i + 2], 16)) for i in (6, 4, 2, 0))
    else:                     # IPv6: four little-endian 32-bit words
        raw = b"".join(bytes.fromhex(host[i:i + 8])[::-1] for i in range(0, 32, 8))
        if raw == bytes(15) + b"\x01":
            ip = "::1"
        elif raw == bytes(16):
            ip = "::"
        elif raw[:12] == bytes(10) + b"\xff\xff":
            ip = ".".join(str(b) for b in raw[12:])
        else:
            ip = raw.hex()
    return ip, int(port, 16)


def proc_net() -> dict[int, tuple[str, str, int]]:
    """socket inode -> (protocol, local ip, local port) for every socket on the host."""
    out = {}
    for proto in ("udp", "udp6", "tcp", "tcp6"):
        try:
            lines = open(f"/proc/net/{proto}").read().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            f = line.split()
            ip, port = _addr(f[1])
            out[int(f[9])] = (proto, ip, port)
    return out


def sockets_of(pid: int) -> list[int]:
    inodes = []
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            target = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.append(int(target[8:-1]))
    return inodes


def test_every_socket_of_the_stack_is_on_loopback(tmp_path):
    sw = Swarm(SwarmSpec(lockstep=False, port_offset=OFFSET, log_dir=str(tmp_path), bus_swarm="loopback"))
    sw.start()
    s = VehicleSession(0, sw.ports)
    try:
        assert s.connect(timeout=15)
        time.sleep(1.0)     # the bus sessions are up
        assert sw.dead() == []
        net = proc_net()
        seen: dict[str, list] = {}
        procs = [("sitl", sw.sitl.pid)] + [(f"onboard{i + 1}", p.pid) for i, p in enumerate(sw.onboard)]
        for name, pid in procs:
            for inode in sockets_of(pid):
                if inode in net:
                    proto, ip, port = net[inode]
                    seen.setdefault(name, []).append((proto, ip, port))
                    assert ip in LOOPBACK, f"{name} has a {proto} socket on {ip}:{port}"
        # the ground station's session socket
        ip, port = s.conn.link.local_address
        assert ip == "127.0.0.1"
        p = sw.ports
        bound = {(n, port) for n, socks in seen.items() for _, _, port in socks}
        assert ("sitl", p.daq(0)) in bound
        assert ("onboard1", p.gcs_local(0)) in bound and ("onboard1", p.api_local(0)) in bound
        # the onboard process has more sockets than its three MAVLink links: the zenoh bus's
        assert len(seen["onboard1"]) > 3
    finally:
        s.close()
        sw.stop()

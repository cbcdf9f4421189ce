"""Start and stop a SITL swarm: one sitl process hosting every plant, one onboard
process per vehicle, no orphans.

Children are started with ``PR_SET_PDEATHSIG`` (Linux) so they die with the launcher
even if it is killed with SIGKILL, and in their own process group so a terminal's
Ctrl-C reaches the launcher only, which then stops them in order. A state file
records the PIDs so ``gcs swarm stop`` from another terminal can end a swarm (and
clean up after a crashed launcher).
"""

from __future__ import annotations

import ctypes
import json
import logging
import os
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from typing import Optional

from protocol.ports import PortPlan

log = logging.getLogger("gcs.launcher")

PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:  # runs in the child between fork and exec
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    except OSError:
        pass
    os.setpgrp()


def state_path(offset: int = 0) -> str:
    base = os.environ.get("XDG_RUNTIME_DIR") or tempfile.gettempdir()
    return os.path.join(base, f"qball-swarm-{os.getuid()}-{offset}.json")


@dataclass
class SwarmSpec:
    vehicles: int = 1
    lockstep: bool = True
    speed: float = 1.0
    seed: int = 0
    port_offset: int = 0
    controller: str = "baseline"
    controllers: Optional[list[str]] = None      # per vehicle, overrides ``controller``
    attitude_filter: str = "kalman"
    world: Optional[str] = None                  # sitl --config TOML
    wait_clock: bool = False
    tick_hz: float = 50.0
    log_dir: Optional[str] = None                # onboard flight logs and sitl truth log
    onboard_params: list[str] = field(default_factory=list)
    daq_urls: Optional[list[str]] = None         # sitl side, per vehicle
    onboard_daq_urls: Optional[list[str]] = None
    quiet: bool = True
    duration: Optional[float] = None
    home: Optional[tuple[float, float, float]] = None   # onboard --home (lat, lon, alt AMSL)
    serial_daq: bool = False     # DAQ links over pseudo-terminal serial lines (protocol/ptybridge.py)
    vehicle_type: str = "quad"   # or "fixedwing"
    formation_path: Optional[str] = None   # recorded for `gcs swarm status`
    bus_swarm: Optional[str] = None        # publish states on the zenoh bus under this swarm name
    bus_hz: float = 50.0                   # state publication rate on the bus, Hz of sensor time
    roles: Optional[list[str]] = None      # formation role of each vehicle (published with the state)


class Swarm:
    """The processes of one SITL swarm."""

    def __init__(self, spec: SwarmSpec):
        self.spec = spec
        self.ports = PortPlan(offset=spec.port_offset)
        self.sitl: Optional[subprocess.Popen] = None
        self.onboard: list[subprocess.Popen] = []
        self.bridges: list[subprocess.Popen] = []
        self.flight_logs: list[str] = []
        self.truth_log: Optional[str] = None
        self._stderr_files: list = []

    # -- commands -----------------------------------------------------------------
    def sitl_cmd(self) -> list[str]:
        s = self.spec
        cmd = [sys.executable, "-m", "sitl.main", "--vehicles", str(s.vehicles), "--seed", str(s.seed),
               "--port-offset", str(s.port_offset), "--tick-hz", str(s.tick_hz)]
        cmd.append("--lockstep" if s.lockstep else "--realtime")
        cmd += ["--type", s.vehicle_type]
        if not s.lockstep:
            cmd += ["--speed", str(s.speed)]
        cmd.append("--wait-clock" if s.wait_clock else "--clock")
        if s.world:
            cmd += ["--config", s.world]
        if s.duration is not None:
            cmd += ["--duration", str(s.duration)]
        for url in s.daq_urls or []:
            cmd += ["--daq", url]
        if s.log_dir:
            self.truth_log = os.path.join(s.log_dir, "truth.qlog")
            cmd += ["--truth-log", self.truth_log]
        return cmd

    def onboard_cmd(self, i: int) -> list[str]:
        s = self.spec
        ctrl = s.controllers[i] if s.controllers else s.controller
        cmd = [sys.executable, "-m", "onboard.main", "--sysid", str(i + 1), "--controller", ctrl,
               "--attitude-filter", s.attitude_filter, "--port-offset", str(s.port_offset),
               "--type", s.vehicle_type]
        if s.onboard_daq_urls and i < len(s.onboard_daq_urls):
            cmd += ["--daq", s.onboard_daq_urls[i]]
        if s.log_dir:
            path = os.path.join(s.log_dir, f"vehicle{i + 1}.qlog")
            self.flight_logs.append(path)
            cmd += ["--log", path]
        for p in s.onboard_params:
            cmd += ["--param", p]
        if s.home is not None:
            cmd += ["--home", ",".join(repr(float(x)) for x in s.home)]
        if s.bus_swarm:
            cmd += ["--bus", self.ports.bus_endpoint, "--bus-swarm", s.bus_swarm, "--bus-hz", repr(s.bus_hz)]
        if s.roles:
            cmd += ["--role", s.roles[i]]
        return cmd

    def _spawn(self, cmd: list[str], name: str) -> subprocess.Popen:
        if self.spec.log_dir:
            f = open(os.path.join(self.spec.log_dir, f"{name}.stderr"), "wb")
        else:
            f = subprocess.DEVNULL if self.spec.quiet else None
        if hasattr(f, "close"):
            self._stderr_files.append(f)
        return subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=f, stderr=f,
                                preexec_fn=_die_with_parent, close_fds=True)

    # -- lifecycle ----------------------------------------------------------------
    def start(self) -> None:
        if self.spec.log_dir:
            os.makedirs(self.spec.log_dir, exist_ok=True)
        self.sitl = self._spawn(self.sitl_cmd(), "sitl")
        if self.spec.serial_daq:
            self.spec.onboard_daq_urls = [f"serial:{self._start_bridge(i)}" for i in range(self.spec.vehicles)]
        for i in range(self.spec.vehicles):
            self.onboard.append(self._spawn(self.onboard_cmd(i), f"onboard{i + 1}"))
        self._write_state()

    def _start_bridge(self, i: int) -> str:
        p = subprocess.Popen([sys.executable, "-m", "protocol.ptybridge", "--udp",
                              f"{self.ports.host}:{self.ports.daq(i)}"],
                             stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                             preexec_fn=_die_with_parent, close_fds=True)
        self.bridges.append(p)
        line = p.stdout.readline().decode().strip()
        if not line.startswith("/dev/"):
            raise RuntimeError(f"pty bridge for vehicle {i} did not start ({line!r})")
        return line

    def processes(self) -> list[subprocess.Popen]:
        return ([self.sitl] if self.sitl else []) + self.onboard + self.bridges

    def dead(self) -> list[str]:
        """Processes that have exited, each with its exit code and last stderr line."""
        out = []
        if self.sitl and self.sitl.poll() is not None:
            out.append(f"sitl (exit {self.sitl.returncode}{self._last_words('sitl')})")
        out += [f"onboard {i + 1} (exit {p.returncode}{self._last_words(f'onboard{i + 1}')})"
                for i, p in enumerate(self.onboard) if p.poll() is not None]
        return out

    def _last_words(self, name: str) -> str:
        if not self.spec.log_dir:
            return ""
        try:
            with open(os.path.join(self.spec.log_dir, f"{name}.stderr"), "rb") as fh:
                fh.seek(0, os.SEEK_END)
                fh.seek(max(0, fh.tell() - 400))
                lines = fh.read().decode("utf-8", "replace").strip().splitlines()
        except OSError:
            return ""
        return f": {lines[-1].strip()}" if lines else ""

    def stop(self, timeout: float = 5.0) -> None:
        """SIGTERM everyone (vehicles first, then the sitl), SIGKILL stragglers."""
        procs = self.onboard + ([self.sitl] if self.sitl else []) + self.bridges
        for p in procs:
            if p.poll() is None:
                try:
                    p.send_signal(signal.SIGTERM)
                except ProcessLookupError:
                    pass
        deadline = time.monotonic() + timeout
        for p in procs:
            try:
                p.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        for f in self._stderr_files:
            f.close()
        self._stderr_files.clear()
        try:
            os.unlink(state_path(self.spec.port_offset))
        except FileNotFoundError:
            pass

    def _write_state(self) -> None:
        st = {"launcher": os.getpid(), "sitl": self.sitl.pid if self.sitl else None,
              "onboard": [p.pid for p in self.onboard] + [p.pid for p in self.bridges],
              "vehicles": self.spec.vehicles,
              "port_offset": self.spec.port_offset, "lockstep": self.spec.lockstep,
              "formation": os.path.abspath(self.spec.formation_path) if self.spec.formation_path else None,
              "bus_swarm": self.spec.bus_swarm,
              "started": time.time()}
        with open(state_path(self.spec.port_offset), "w") as f:
            json.dump(st, f)

    def __enter__(self) -> "Swarm":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def stop_recorded(offset: int = 0, timeout: float = 5.0) -> list[int]:
    """``gcs swarm stop``: end the swarm recorded in the state file. Returns PIDs signalled."""
    path = state_path(offset)
    try:
        with open(path) as f:
            st = json.load(f)
    except (FileNotFoundError, ValueError):
        return []
    pids = [p for p in [st.get("launcher")] + st.get("onboard", []) + [st.get("sitl")] if p]
    signalled = []
    for pid in pids:
        try:
            os.kill(pid, signal.SIGTERM)
            signalled.append(pid)
        except (ProcessLookupError, PermissionError):
            pass
    deadline = time.monotonic() + timeout
    for pid in signalled:
        while time.monotonic() < deadline:
            try:
                os.kill(pid, 0)
            except ProcessLookupError:
                break
            time.sleep(0.05)
        else:
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
    try:
        os.unlink(path)
    except FileNotFoundError:
        pass
    return signalled

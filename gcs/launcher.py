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

from protocol import rtsched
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
    signing_keys_dir: Optional[str] = None  # MAVLink signing: onboard --signing-keys DIR (gcs/keys.py)
    rt_priority: int = rtsched.DEFAULT_PRIORITY  # SCHED_FIFO for sitl and onboard in real time (0: off)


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
            cmd += ["--speed", str(s.speed)] + self._rt_args()
        cmd.append("--wait-clock" if s.wait_clock else "--clock")
        if s.world:
            cmd += ["--config", s.world]
        if s.duration is not None:
            cmd += ["--duration", str(s.duration)]
        for url in s.daq_urls or []:
            cmd += ["--daq", url]
        if s.log_dir:
            self.truth_log = os.path.join(s.log_dir, "truth.qlog")
            cmd += ["--truth-log", self.truth_log, "--stats", os.path.join(s.log_dir, "sitl_stats.json")]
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
        if s.signing_keys_dir:
            cmd += ["--signing-keys", s.signing_keys_dir]   # the directory, never the secret
        return cmd + self._rt_args()

    def _rt_args(self) -> list[str]:
        """Real-time scheduling only where deadlines are wall-clock ones (protocol/rtsched.py)."""
        s = self.spec
        return ["--rt-priority", str(s.rt_priority)] if s.rt_priority and not s.lockstep else []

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

    def cpu_seconds(self) -> Optional[dict[str, float]]:
        """CPU time (user + system, s) used so far by the sitl and by all onboard processes
        together, from /proc (Linux); None elsewhere or once they have been reaped."""
        def cpu(p) -> float:
            with open(f"/proc/{p.pid}/stat") as fh:
                f = fh.read().rsplit(")", 1)[1].split()
            return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")
        try:
            return {"sitl": cpu(self.sitl) if self.sitl else 0.0,
                    "onboard": sum(cpu(p) for p in self.onboard)}
        except (OSError, ValueError, IndexError):
            return None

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
                    p.send_signal(signal.SIGCONT)   # a stopped (SIGSTOP) child acts on it too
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
              "signing": bool(self.spec.signing_keys_dir),
              "started": time.time()}
        with open(state_path(self.spec.port_offset), "w") as f:
            json.dump(st, f)

    def __enter__(self) -> "Swarm":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def _cmdline(pid: int) -> Optional[list[str]]:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as fh:
            return [a.decode(errors="replace") for a in fh.read().split(b"\0") if a]
    except OSError:
        return None


def is_running(pid: Optional[int]) -> bool:
    """The process exists and is not a zombie (an exited child not yet reaped is gone)."""
    if not pid:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return os.path.exists(f"/proc/{pid}") or not os.path.isdir("/proc")


def _is_ours(pid: int, module: str, offset: Optional[int]) -> bool:
    """``pid`` still runs ``module`` (with ``--port-offset offset``): a PID recorded before a
    crash may have been reused by another program since, which must not be signalled."""
    cmd = _cmdline(pid)
    if cmd is None:
        return not os.path.isdir("/proc")   # no /proc: trust the record
    if not any(a == module or a.endswith(f"/{module}") or a.endswith(f"{module}.py") for a in cmd):
        return False
    if offset is None:
        return True
    try:
        return cmd[cmd.index("--port-offset") + 1] == str(offset)
    except (ValueError, IndexError):
        return offset == 0


def recorded_processes(offset: int = 0) -> list[dict]:
    """The processes of the swarm recorded for ``offset`` (``gcs swarm status``/``stop``):
    ``{"role": "launcher" | "sitl" | "onboard" | "bridge", "vehicle": sysid or None,
    "pid": P, "running": bool}``; ``running`` is False for an exited process and for a
    PID now used by something else."""
    try:
        with open(state_path(offset)) as f:
            st = json.load(f)
    except (FileNotFoundError, ValueError):
        return []
    n = int(st.get("vehicles", 0))
    out = []
    launcher = st.get("launcher")
    if launcher:
        cmd = _cmdline(launcher) or []
        ours = "swarm" in cmd and "launch" in cmd   # `gcs swarm launch`, not a script using Swarm
        out.append({"role": "launcher", "vehicle": None, "pid": launcher,
                    "running": ours and is_running(launcher)})
    if st.get("sitl"):
        pid = st["sitl"]
        out.append({"role": "sitl", "vehicle": None, "pid": pid,
                    "running": is_running(pid) and _is_ours(pid, "sitl.main", offset)})
    for k, pid in enumerate(st.get("onboard", [])):
        if k < n:
            out.append({"role": "onboard", "vehicle": k + 1, "pid": pid,
                        "running": is_running(pid) and _is_ours(pid, "onboard.main", offset)})
        else:
            out.append({"role": "bridge", "vehicle": k - n + 1, "pid": pid,
                        "running": is_running(pid) and _is_ours(pid, "protocol.ptybridge", None)})
    return out


def stop_recorded(offset: int = 0, timeout: float = 5.0) -> list[int]:
    """``gcs swarm stop``: end the swarm recorded in the state file. Returns PIDs signalled.

    Works after crashes too: only processes that still run what was recorded are
    signalled (a reused PID is left alone); SIGCONT follows SIGTERM so a stopped process
    acts on it; whatever is left after ``timeout`` gets SIGKILL, with its process group
    (each child leads its own)."""
    path = state_path(offset)
    procs = [p for p in recorded_processes(offset) if p["running"]]
    signalled = []
    for p in procs:
        for sig in (signal.SIGTERM, signal.SIGCONT):
            try:
                os.kill(p["pid"], sig)
            except (ProcessLookupError, PermissionError):
                break
        else:
            signalled.append(p["pid"])
    deadline = time.monotonic() + timeout
    for pid in signalled:
        while time.monotonic() < deadline and is_running(pid):
            time.sleep(0.05)
        if is_running(pid):
            try:
                if os.getpgid(pid) == pid:
                    os.killpg(pid, signal.SIGKILL)
                else:
                    os.kill(pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
    try:
        os.unlink(path)
    except FileNotFoundError:
        pass
    return signalled

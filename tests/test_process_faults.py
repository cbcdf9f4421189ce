"""Process faults: a process of the stack dies and the rest copes (docs/failsafes.md).

* an onboard process or the sitl killed in a lockstep run: the run ends within 2 s with
  an error naming the process (not after the 10-30 s lockstep timeouts);
* the sitl killed under live vehicles: each onboard reports the DAQ link lost
  (STATUSTEXT CRITICAL, heartbeat MAV_STATE_CRITICAL), keeps waiting at low CPU (the
  loop never spins on a silent link, nor on a hung-up serial DAQ line) and exits
  cleanly when told;
* an onboard process killed in a live swarm: ``gcs swarm status`` shows it dead within
  2 s, the other vehicles keep running;
* ``gcs swarm stop`` after crashes (a child killed, another hung) leaves no process
  behind, and never signals a PID that now belongs to another program. (A SIGKILLed
  launcher takes its children along by PDEATHSIG: tests/test_swarm_processes.py.)

Port offsets 900..939 are this file's.
"""

import json
import os
import signal
import subprocess
import sys
import time
import warnings

import pytest
from pymavlink.dialects.v20 import common as M

from gcs import lockstep
from gcs.launcher import Swarm, SwarmSpec, is_running, state_path
from gcs.session import VehicleSession
from protocol import flightlog
from protocol.ports import PortPlan

pytestmark = pytest.mark.timeout(120)


def cpu_s(pid):
    with open(f"/proc/{pid}/stat") as fh:
        f = fh.read().rsplit(")", 1)[1].split()
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


def wait_gone(pids, timeout=10.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and any(is_running(p) for p in pids):
        time.sleep(0.05)
    return [p for p in pids if is_running(p)]


class Killer:
    """A lockstep script that heartbeats, arms, takes off, and at ``at_s`` kills ``which``."""

    def __init__(self, offset, which, at_s=3.0):
        self.offset, self.which, self.at_s = offset, which, at_s
        self.done = False
        self.killed_at = None
        self.phase = "arm"

    def on_tick(self, tick, sessions):
        s = sessions[0]
        s.conn.heartbeat()
        if self.phase == "arm" and s.view.sensors_healthy & M.MAV_SYS_STATUS_PREARM_CHECK:
            if s.conn.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED:
                s.conn.command_long(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, float("nan"), float("nan"),
                                    float("nan"), float("nan"))
                self.phase = "fly"
        if tick.t >= self.at_s and self.killed_at is None:
            st = json.load(open(state_path(self.offset)))
            os.kill(st["onboard"][0] if self.which == "onboard" else st["sitl"], signal.SIGKILL)
            self.killed_at = time.monotonic()


@pytest.mark.parametrize("which,offset,named", [("onboard", 900, "vehicle 1's onboard process"),
                                                ("sitl", 905, "the sitl")])
def test_a_killed_process_ends_a_lockstep_run_within_2s_naming_it(tmp_path, which, offset, named):
    script = Killer(offset, which)
    spec = SwarmSpec(port_offset=offset, log_dir=str(tmp_path))
    spec.tick_hz = 10.0
    with pytest.raises(lockstep.LockstepError) as e:
        lockstep.run(spec, script, tick_timeout_s=30.0)
    took = time.monotonic() - script.killed_at
    assert took < 2.0, f"reported {took:.2f} s after the kill"
    msg = str(e.value)
    assert named in msg and "SIGKILL" in msg, msg
    assert script.phase == "fly"           # it was flying when it happened


def test_sitl_killed_onboards_report_it_and_wait_without_spinning(tmp_path):
    sw = Swarm(SwarmSpec(vehicles=2, lockstep=False, port_offset=910, log_dir=str(tmp_path)))
    sw.start()
    sessions = [VehicleSession(i, sw.ports) for i in range(2)]
    try:
        for s in sessions:
            assert s.connect(timeout=15)
        s = sessions[0]
        deadline = time.monotonic() + 10
        while not s.view.sensors_healthy & M.MAV_SYS_STATUS_PREARM_CHECK and time.monotonic() < deadline:
            s.drain()
            time.sleep(0.05)
        assert s.conn.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
        assert s.conn.command_long(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, *[float("nan")] * 4) == M.MAV_RESULT_ACCEPTED
        time.sleep(1.5)                       # vehicle 1 climbing, vehicle 2 on the ground
        sw.sitl.kill()
        sw.sitl.wait()
        time.sleep(1.5)                       # DAQ_STALE_S (1 s of silence) has passed
        c0 = [cpu_s(p.pid) for p in sw.onboard]
        time.sleep(2.0)
        used = [cpu_s(p.pid) - c for p, c in zip(sw.onboard, c0)]
        assert all(u < 0.15 for u in used), f"onboard CPU over 2 s of silence: {used}"
        for s in sessions:
            s.conn.heartbeat()
            time.sleep(0.3)
            s.drain()
            assert any("DAQ link lost" in t for t in s.view.texts), s.view.texts
            assert s.view.system_status == M.MAV_STATE_CRITICAL
        assert all(p.poll() is None for p in sw.onboard)   # waiting, not exited
        t0 = time.monotonic()
        for p in sw.onboard:
            p.send_signal(signal.SIGTERM)
        assert [p.wait(timeout=3) for p in sw.onboard] == [0, 0]
        assert time.monotonic() - t0 < 2.0
    finally:
        for s in sessions:
            s.close()
        sw.stop()


def test_hung_up_serial_daq_line_is_not_spun_on(tmp_path):
    """The DAQ over a serial line whose other end goes away: the fd reports readable with
    nothing to read, forever; the onboard loop backs off instead of spinning."""
    sw = Swarm(SwarmSpec(lockstep=False, port_offset=915, serial_daq=True, log_dir=str(tmp_path)))
    sw.start()
    s = VehicleSession(0, sw.ports)
    try:
        assert s.connect(timeout=15)
        sw.bridges[0].kill()                  # the pty's master side closes: EIO / POLLHUP
        sw.bridges[0].wait()
        time.sleep(1.0)
        pid = sw.onboard[0].pid
        c0 = cpu_s(pid)
        time.sleep(2.0)
        assert cpu_s(pid) - c0 < 0.15
        assert sw.onboard[0].poll() is None
    finally:
        s.close()
        sw.stop()


def gcs(*args, timeout=30):
    return subprocess.run([sys.executable, "-m", "gcs.cli", *args], capture_output=True, text=True,
                          timeout=timeout)


def test_dead_vehicle_is_reported_and_stop_after_crashes_leaves_nothing():
    off = 920
    launcher = subprocess.Popen([sys.executable, "-m", "gcs.cli", "swarm", "launch", "--vehicles", "2",
                                 "--realtime", "--port-offset", str(off)],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 20
        while not os.path.exists(state_path(off)):
            assert time.monotonic() < deadline and launcher.poll() is None, "launcher did not start"
            time.sleep(0.05)
        st = json.load(open(state_path(off)))
        for i in range(2):
            s = VehicleSession(i, PortPlan(offset=off))
            assert s.connect(timeout=15), f"vehicle {i} not reachable"
            s.close()
        pids = [st["sitl"]] + st["onboard"]
        # -- kill vehicle 2's onboard process: status reports it dead within 2 s ------------
        os.kill(st["onboard"][1], signal.SIGKILL)
        t_kill = time.monotonic()
        r = gcs("swarm", "status", "--port-offset", str(off))
        took = time.monotonic() - t_kill
        rows = {line.split()[0]: line for line in r.stdout.splitlines()[1:] if line.strip()}
        assert "DEAD" in rows["2"] and "DEAD" not in rows["1"] and "no answer" not in rows["1"], r.stdout
        assert r.returncode == 3
        assert took < 2.0, f"status took {took:.2f} s after the kill"
        time.sleep(0.5)
        assert launcher.poll() is None                      # the rest keeps running
        assert is_running(st["sitl"]) and is_running(st["onboard"][0])
        # -- a hung child (SIGSTOP: it cannot act on SIGTERM) beside the crashed one -----------
        os.kill(st["onboard"][0], signal.SIGSTOP)
        t0 = time.monotonic()
        r = gcs("swarm", "stop", "--port-offset", str(off))
        assert r.returncode == 0, r.stdout + r.stderr
        assert wait_gone(pids, 5.0) == []
        assert time.monotonic() - t0 < 4.0        # SIGCONT after SIGTERM: no wait for a SIGKILL timeout
        assert launcher.wait(timeout=5) == 0
        assert not os.path.exists(state_path(off))
        assert "process exited: onboard 2" in launcher.stderr.read()
    finally:
        if launcher.poll() is None:
            launcher.kill()
        gcs("swarm", "stop", "--port-offset", str(off))


def test_stop_never_signals_a_reused_pid():
    off = 930
    other = subprocess.Popen(["sleep", "30"])
    try:
        with open(state_path(off), "w") as fh:   # a stale record whose PIDs now belong to others
            json.dump({"launcher": os.getpid(), "sitl": other.pid, "onboard": [other.pid], "vehicles": 1,
                       "port_offset": off}, fh)
        r = gcs("swarm", "stop", "--port-offset", str(off))
        assert r.returncode == 1 and "no swarm" in r.stdout   # nothing of ours was running
        time.sleep(0.2)
        assert other.poll() is None and not os.path.exists(state_path(off))
    finally:
        other.kill()
        other.wait()


def test_kill_9_loses_at_most_the_last_second_of_the_logs(tmp_path):
    """The onboard's flight log and the sitl's truth log are flushed every second of wall
    time: after SIGKILL each still reads, up to at most ~1 s before the kill."""
    sw = Swarm(SwarmSpec(lockstep=False, port_offset=935, log_dir=str(tmp_path)))
    sw.start()
    s = VehicleSession(0, sw.ports)
    try:
        assert s.connect(timeout=15)
        time.sleep(3.5)
        s.drain()
        t_kill = s.view.t_boot_s            # the vehicle's sensor time, just before the kill
        assert t_kill > 2.0
        sw.onboard[0].kill()
        sw.sitl.kill()
        sw.onboard[0].wait()
        sw.sitl.wait()
    finally:
        s.close()
        sw.stop()
    for name in ("vehicle1.qlog", "truth.qlog"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")   # a record cut by the kill: warned, not fatal
            _, data = flightlog.read(str(tmp_path / name))
        assert len(data) > 0, name
        t_last = float(data["t"][-1])
        assert t_last >= t_kill - 1.25, f"{name}: last record t={t_last:.2f} s, killed at {t_kill:.2f} s"

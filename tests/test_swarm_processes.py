"""`gcs swarm launch` / `gcs swarm stop`: vehicles reachable while up, no orphans after."""

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from gcs.launcher import state_path
from gcs.session import VehicleSession
from protocol import mission as mp
from protocol.ports import PortPlan

pytestmark = pytest.mark.timeout(120)


def alive(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie is dead for our purposes
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] != "Z"
    except FileNotFoundError:
        return False


def launch(offset, n=2, *extra):
    p = subprocess.Popen([sys.executable, "-m", "gcs.cli", "swarm", "launch", "--vehicles", str(n),
                          "--realtime", "--port-offset", str(offset), *extra],
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    path = state_path(offset)
    deadline = time.monotonic() + 20
    while not os.path.exists(path):
        assert time.monotonic() < deadline and p.poll() is None, "launcher did not start"
        time.sleep(0.05)
    st = json.load(open(path))
    for i in range(n):
        s = VehicleSession(i, PortPlan(offset=offset))
        assert s.connect(timeout=15), f"vehicle {i} not reachable"
        assert s.view.sysid == i + 1
        s.close()
    return p, [st["sitl"]] + st["onboard"]


def wait_gone(pids, timeout=10):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and any(alive(p) for p in pids):
        time.sleep(0.05)
    return [p for p in pids if alive(p)]


def test_swarm_stop_leaves_no_orphans():
    p, pids = launch(230)
    r = subprocess.run([sys.executable, "-m", "gcs.cli", "swarm", "stop", "--port-offset", "230"],
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 0, r.stdout + r.stderr
    p.wait(timeout=10)
    assert wait_gone(pids) == []
    assert not os.path.exists(state_path(230))


def test_ctrl_c_stops_everything():
    p, pids = launch(240)
    p.send_signal(signal.SIGINT)
    out, _ = p.communicate(timeout=15)
    assert "swarm stopped" in out
    assert wait_gone(pids) == []


def test_killed_launcher_takes_its_children_along():
    p, pids = launch(250, n=1)
    p.kill()  # SIGKILL: no cleanup code runs in the launcher
    p.wait()
    assert wait_gone(pids) == []
    subprocess.run([sys.executable, "-m", "gcs.cli", "swarm", "stop", "--port-offset", "250"],
                   capture_output=True, timeout=30)


def test_mission_upload_to_the_formation_leader():
    offset = 175
    p, _ = launch(offset, 5, "--formation", "formations/ch5_five.toml")
    try:
        r = subprocess.run([sys.executable, "-m", "gcs.cli", "mission", "upload", "gcs/missions/square.plan",
                            "--leader", "--port-offset", str(offset)], capture_output=True, text=True, timeout=60)
        assert r.returncode == 0 and r.stdout.startswith("vehicle 0: uploaded"), r.stdout + r.stderr
        sessions = [VehicleSession(i, PortPlan(offset=offset)) for i in range(2)]
        for s in sessions:
            assert s.connect(timeout=15)
        leader, follower = (len(mp.download(s.conn)) for s in sessions)
        assert leader > 0 and follower == 0
        for s in sessions:
            s.close()
    finally:
        subprocess.run([sys.executable, "-m", "gcs.cli", "swarm", "stop", "--port-offset", str(offset)],
                       capture_output=True, timeout=30)
        p.wait(timeout=30)

"""Real-time scheduling of the loops (protocol/rtsched.py): granted where permitted,
refused with a warning (and normal scheduling) where not, never in lockstep.

Port offset 1140 is this file's.
"""

import argparse
import os
import shutil
import subprocess
import sys

import pytest

from gcs.launcher import Swarm, SwarmSpec
from gcs.session import VehicleSession
from protocol import rtsched

PROBE = ("import logging, os, sys; logging.basicConfig(); from protocol import rtsched; "
         "ok = rtsched.request_fifo(7); "
         "print(ok, os.sched_getscheduler(0) == os.SCHED_FIFO, os.sched_getparam(0).sched_priority)")


def _can_raise_priority() -> bool:
    r = subprocess.run([sys.executable, "-c", "import os; os.sched_setscheduler(0, os.SCHED_FIFO, "
                        "os.sched_param(1))"], capture_output=True, timeout=30)
    return r.returncode == 0


CAN_RT = _can_raise_priority()   # root in a container may lack CAP_SYS_NICE
needs_rt = pytest.mark.skipif(not CAN_RT, reason="this machine grants no real-time priority")


def test_priority_argument_is_validated():
    assert rtsched.priority_arg("0") == 0 and rtsched.priority_arg("99") == 99
    for bad in ("-1", "100", "ten"):
        with pytest.raises(argparse.ArgumentTypeError):
            rtsched.priority_arg(bad)
    with pytest.raises(ValueError):
        rtsched.request_fifo(0)


@needs_rt
def test_granted_to_a_privileged_process():
    r = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, timeout=30)
    assert r.stdout.split() == ["True", "True", "7"], r.stderr


def test_refused_without_privilege_with_a_warning_and_normal_scheduling():
    """Without CAP_SYS_NICE and with no rtprio limit: where this machine grants real-time
    priority, the probe runs with the capability dropped (setpriv)."""
    def no_rtprio():
        import resource
        resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))
    cmd = [sys.executable, "-c", PROBE]
    if CAN_RT:
        if os.geteuid() != 0 or not shutil.which("setpriv"):
            pytest.skip("cannot drop the privilege here (needs root and setpriv)")
        cmd = ["setpriv", "--bounding-set=-sys_nice", "--inh-caps=-sys_nice", *cmd]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=30, preexec_fn=no_rtprio)
    if CAN_RT and r.returncode != 0 and not r.stdout:
        pytest.skip(f"setpriv could not drop the privilege here: {r.stderr.strip()[:200]}")
    assert r.stdout.split() == ["False", "False", "0"], r.stderr
    assert "not granted" in r.stderr


def test_launcher_asks_for_it_in_real_time_only():
    rt = Swarm(SwarmSpec(lockstep=False, port_offset=1140))
    ls = Swarm(SwarmSpec(lockstep=True, port_offset=1140))
    off = Swarm(SwarmSpec(lockstep=False, port_offset=1140, rt_priority=0))
    assert "--rt-priority" in rt.sitl_cmd() and "--rt-priority" in rt.onboard_cmd(0)
    for sw in (ls, off):
        assert "--rt-priority" not in sw.sitl_cmd() + sw.onboard_cmd(0)


@needs_rt
def test_a_real_time_swarm_runs_its_loops_under_sched_fifo(tmp_path):
    sw = Swarm(SwarmSpec(lockstep=False, port_offset=1140, log_dir=str(tmp_path)))
    sw.start()
    s = VehicleSession(0, sw.ports)
    try:
        assert s.connect(timeout=15)
        assert os.sched_getscheduler(sw.sitl.pid) == os.SCHED_FIFO
        assert os.sched_getscheduler(sw.onboard[0].pid) == os.SCHED_FIFO
        assert os.sched_getparam(sw.onboard[0].pid).sched_priority == rtsched.DEFAULT_PRIORITY
    finally:
        s.close()
        sw.stop()

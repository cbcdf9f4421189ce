"""Real-time scheduling for the 200 Hz loops (sitl host, onboard controller).

In real-time mode a vehicle's actuator answer must be back within the 5 ms frame. With
many processes on few cores, the ordinary time-sharing scheduler sometimes runs a ready
control loop late (N = 10 on 2 cores: ~0.4 % of answers missed). ``SCHED_FIFO`` -- what
PX4 uses for its work queues on Linux -- runs a woken loop before any time-shared task,
which brings that under 0.1 % (bench/swarm_rtf.py). The loops never busy-wait (each
blocks in select with a timeout, tests/test_process_faults.py), and the kernel's
real-time throttling keeps 5 % of each core for everything else.

It needs the privilege to raise priorities (root, CAP_SYS_NICE, or an ``rtprio`` limit
in /etc/security/limits.conf); without it the process keeps normal scheduling and says so.
Lockstep runs do not need it: there nothing waits on the wall clock.
"""

from __future__ import annotations

import argparse
import logging
import os

log = logging.getLogger(__name__)

#: the launcher's default for real-time swarms; 1..99, well below the kernel's own (99)
DEFAULT_PRIORITY = 10


def request_fifo(priority: int) -> bool:
    """Put every thread of this process under SCHED_FIFO at ``priority`` (threads made later
    inherit it). True if granted; False, with one warning naming why, if not."""
    if not 1 <= priority <= 99:
        raise ValueError(f"real-time priority must be 1..99, got {priority}")
    if not hasattr(os, "sched_setscheduler"):
        log.warning("real-time priority %d: not supported on this OS; normal scheduling", priority)
        return False
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        tids = [0]
    try:
        for tid in tids:
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
    except PermissionError:
        log.warning("real-time priority %d not granted (needs root, CAP_SYS_NICE or an rtprio "
                    "limit): normal scheduling, 5 ms deadlines may be missed under load", priority)
        return False
    except OSError as exc:
        log.warning("real-time priority %d not set (%s): normal scheduling", priority, exc)
        return False
    log.info("SCHED_FIFO priority %d", priority)
    return True


def priority_arg(text: str) -> int:
    """argparse type for ``--rt-priority``: 0 (off) or 1..99."""
    try:
        p = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if not 0 <= p <= 99:
        raise argparse.ArgumentTypeError(f"must be 0 (off) or 1..99, got {p}")
    return p


def add_argument(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--rt-priority", type=priority_arg, default=0, metavar="P",
                    help="run the loop under SCHED_FIFO at priority P (1..99; 0, the default: "
                         "normal scheduling); for real-time mode, see protocol/rtsched.py")

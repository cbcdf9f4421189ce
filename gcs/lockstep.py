"""Running a ground-station script inside the sitl's lockstep barrier (docs/architecture.md).

``run(spec, script)`` launches the swarm, attaches to the sitl's clock, and at every tick:
flushes every vehicle (a TIMESYNC round trip per vehicle, all in parallel: afterwards
every message sent either way before it has been processed), calls
``script.on_tick(tick, sessions)``, and acknowledges the tick -- until ``script.done``.
``gcs fly``, ``gcs run`` and the formation flights are such scripts.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from typing import Optional, Protocol

from gcs.clock import ClockClient, Tick
from gcs.launcher import Swarm, SwarmSpec
from gcs.session import FlushTimeout, VehicleSession
from gcs.tlog import SimClock, TlogWriter


class Script(Protocol):
    done: bool

    def on_tick(self, tick: Tick, sessions: list[VehicleSession]) -> None: ...


class LockstepError(RuntimeError):
    """The lockstep run broke down (a process died, a tick never came)."""


@dataclass
class LockstepResult:
    swarm: Swarm
    tick: Optional[Tick]
    wall_s: float
    startup_wall_s: float
    loop_wall_s: float
    tlog: Optional[str] = None

    @property
    def sim_s(self) -> float:
        return self.tick.t if self.tick is not None else 0.0

    def timing(self) -> dict:
        sim = self.sim_s
        return {"sim_time_s": sim, "wall_time_s": self.wall_s,
                "real_time_factor": sim / self.wall_s if self.wall_s > 0 else 0.0,
                "startup_wall_s": self.startup_wall_s,
                "loop_real_time_factor": sim / self.loop_wall_s if self.loop_wall_s > 0 else 0.0}


def flush_all(sessions: list[VehicleSession], timeout: float = 10.0) -> None:
    tokens = [s.send_flush() for s in sessions]
    for s, tok in zip(sessions, tokens):
        s.wait_flush(tok, timeout)


def run(spec: SwarmSpec, script: Script, tick_timeout_s: float = 30.0,
        tlog_path: Optional[str] = None) -> LockstepResult:
    """``tlog_path``: record every vehicle's traffic with the ground station there
    (default: ``<log_dir>/session.tlog`` when the spec has a log directory)."""
    spec.lockstep = True
    spec.wait_clock = True
    swarm = Swarm(spec)
    t0 = time.monotonic()
    swarm.start()
    clock = ClockClient(swarm.ports)
    sessions = [VehicleSession(i, swarm.ports) for i in range(spec.vehicles)]
    if tlog_path is None and spec.log_dir:
        tlog_path = os.path.join(spec.log_dir, "session.tlog")
    simclock = SimClock()
    tlog = TlogWriter(tlog_path, clock=simclock) if tlog_path else None
    if tlog is not None:
        for s in sessions:
            s.conn.link.tap = tlog.tap
    tick = None
    t_first = None
    try:
        clock.attach()
        while not script.done:
            try:
                tick = clock.wait_tick(timeout=tick_timeout_s)
            except TimeoutError as exc:
                raise LockstepError(f"{exc}; exited: {', '.join(swarm.dead()) or 'none'}") from None
            if t_first is None:
                t_first = time.monotonic()
            simclock.t_sim = tick.t
            try:
                flush_all(sessions)
            except FlushTimeout as exc:
                raise LockstepError(f"{exc}; exited: {', '.join(swarm.dead()) or 'none'}") from None
            script.on_tick(tick, sessions)
            clock.ack(tick)
    finally:
        t_end = time.monotonic()
        clock.detach()
        swarm.stop()
        clock.close()
        for s in sessions:
            s.close()
        if tlog is not None:
            tlog.close()
    return LockstepResult(swarm, tick, t_end - t0, (t_first or t_end) - t0,
                          t_end - t_first if t_first is not None else 0.0, tlog_path)

"""Running a ground-station script inside the sitl's lockstep barrier (docs/architecture.md).

``run(spec, script)`` launches the swarm, attaches to the sitl's clock, and at every tick:
flushes every vehicle (a TIMESYNC round trip per vehicle, all in parallel: afterwards
every message sent either way before it has been processed), calls
``script.on_tick(tick, sessions)``, and acknowledges the tick -- until ``script.done``.
``gcs fly``, ``gcs run`` and the formation flights are such scripts.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Optional, Protocol

from gcs.clock import ClockClient, Tick
from gcs.launcher import Swarm, SwarmSpec
from gcs.session import FlushTimeout, VehicleSession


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


def run(spec: SwarmSpec, script: Script, tick_timeout_s: float = 30.0) -> LockstepResult:
    spec.lockstep = True
    spec.wait_clock = True
    swarm = Swarm(spec)
    t0 = time.monotonic()
    swarm.start()
    clock = ClockClient(swarm.ports)
    sessions = [VehicleSession(i, swarm.ports) for i in range(spec.vehicles)]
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
    return LockstepResult(swarm, tick, t_end - t0, (t_first or t_end) - t0,
                          t_end - t_first if t_first is not None else 0.0)

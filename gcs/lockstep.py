"""Running a ground-station script inside the sitl's lockstep barrier (docs/architecture.md).

``run(spec, script)`` launches the swarm, attaches to the sitl's clock, and at every tick:
flushes every vehicle (a TIMESYNC round trip per vehicle, all in parallel: afterwards
every message sent either way before it has been processed), calls
``script.on_tick(tick, sessions)``, and acknowledges the tick -- until ``script.done``.
``gcs fly``, ``gcs run`` and the formation flights are such scripts.
"""

from __future__ import annotations

import os
import signal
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
    cpu_s: Optional[dict] = None     # CPU seconds: sitl, onboard (all), gcs (this process)

    @property
    def sim_s(self) -> float:
        return self.tick.t if self.tick is not None else 0.0

    def timing(self) -> dict:
        sim = self.sim_s
        return {"sim_time_s": sim, "wall_time_s": self.wall_s,
                "real_time_factor": sim / self.wall_s if self.wall_s > 0 else 0.0,
                "startup_wall_s": self.startup_wall_s,
                "loop_real_time_factor": sim / self.loop_wall_s if self.loop_wall_s > 0 else 0.0,
                "cpu_s": self.cpu_s}


#: how often a waiting ground station checks whether a process of the swarm has exited:
#: a crashed vehicle or sitl ends the run with an error naming it within about this long
DEATH_POLL_S = 0.6


def exited(swarm: Swarm) -> Optional[str]:
    """The processes of ``swarm`` that have exited, named by vehicle, or None."""
    if not swarm.dead():
        return None
    names = []
    if swarm.sitl is not None and swarm.sitl.poll() is not None:
        names.append(f"the sitl (pid {swarm.sitl.pid}, {_exit_text(swarm.sitl.returncode)})")
    names += [f"vehicle {i + 1}'s onboard process (pid {p.pid}, {_exit_text(p.returncode)})"
              for i, p in enumerate(swarm.onboard) if p.poll() is not None]
    return f"{', '.join(names) or 'a process'} exited; details: {', '.join(swarm.dead())}"


def _exit_text(code: int) -> str:
    if code is not None and code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit code {code}"


def flush_all(sessions: list[VehicleSession], timeout: float = 10.0, swarm: Optional[Swarm] = None) -> None:
    """Every vehicle's TIMESYNC round trip (see gcs/session.py); with ``swarm``, a process
    that exits meanwhile ends the wait at once (LockstepError naming it)."""
    tokens = [s.send_flush() for s in sessions]
    for s, tok in zip(sessions, tokens):
        if swarm is None:
            s.wait_flush(tok, timeout)
            continue
        deadline = time.monotonic() + timeout
        while True:
            try:
                s.wait_flush(tok, min(DEATH_POLL_S, max(0.0, deadline - time.monotonic())))
                break
            except FlushTimeout:
                why = exited(swarm)
                if why is not None:
                    raise LockstepError(f"lockstep: {why}") from None
                if time.monotonic() >= deadline:
                    raise


def wait_tick(clock: ClockClient, swarm: Swarm, timeout: float) -> Tick:
    """The next tick, or LockstepError as soon as a process of the swarm has exited."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            return clock.wait_tick(timeout=min(DEATH_POLL_S, max(0.0, deadline - time.monotonic())))
        except TimeoutError:
            why = exited(swarm)
            if why is not None:
                t = f" after t={clock.last.t:.2f} s" if clock.last is not None else " before the first tick"
                raise LockstepError(f"lockstep: {why}{t}") from None
            if time.monotonic() >= deadline:
                raise LockstepError(f"no lockstep tick from the sitl within {timeout:g} s; exited: none") from None


def session_key(spec: SwarmSpec, i: int) -> Optional[bytes]:
    """Vehicle i's signing key when the swarm signs (``spec.signing_keys_dir``)."""
    if not spec.signing_keys_dir:
        return None
    from protocol.signing import key_path, load_key_file
    return load_key_file(key_path(spec.signing_keys_dir, i + 1))


def run(spec: SwarmSpec, script: Script, tick_timeout_s: float = 30.0,
        tlog_path: Optional[str] = None) -> LockstepResult:
    """``tlog_path``: record every vehicle's traffic with the ground station there
    (default: ``<log_dir>/session.tlog`` when the spec has a log directory)."""
    spec.lockstep = True
    spec.wait_clock = True
    keys = [session_key(spec, i) for i in range(spec.vehicles)]   # before anything starts
    swarm = Swarm(spec)
    t0 = time.monotonic()
    swarm.start()
    clock = ClockClient(swarm.ports)
    sessions = [VehicleSession(i, swarm.ports, signing_key=k) for i, k in enumerate(keys)]
    if tlog_path is None and spec.log_dir:
        tlog_path = os.path.join(spec.log_dir, "session.tlog")
    simclock = SimClock()
    tlog = TlogWriter(tlog_path, clock=simclock) if tlog_path else None
    if tlog is not None:
        for s in sessions:
            s.conn.link.tap = tlog.tap
    tick = None
    t_first = None
    cpu_gcs0 = time.process_time()
    cpu = None
    try:
        clock.attach()
        while not script.done:
            # the first tick waits for every process to start (imports, gain tables)
            tick = wait_tick(clock, swarm, tick_timeout_s if t_first is not None
                             else max(tick_timeout_s, 30.0 + 3.0 * spec.vehicles))
            if t_first is None:
                t_first = time.monotonic()
            simclock.t_sim = tick.t
            try:
                flush_all(sessions, swarm=swarm)
            except FlushTimeout as exc:
                raise LockstepError(f"{exc}; exited: {', '.join(swarm.dead()) or 'none'}") from None
            script.on_tick(tick, sessions)
            clock.ack(tick)
    finally:
        t_end = time.monotonic()
        cpu = swarm.cpu_seconds()
        if cpu is not None:
            cpu["gcs"] = time.process_time() - cpu_gcs0
        clock.detach()
        swarm.stop()
        clock.close()
        for s in sessions:
            s.close()
        if tlog is not None:
            tlog.close()
    return LockstepResult(swarm, tick, t_end - t0, (t_first or t_end) - t0,
                          t_end - t_first if t_first is not None else 0.0, tlog_path, cpu)

"""The SITL host: N Qball-X4 plants behind N emulated DAQ links, lockstep or real time.

Timing model (docs/architecture.md):

* Frame k is stamped t_k = k * 5 ms. The host samples every vehicle's sensors at
  t_k, sends the frame on its DAQ link, and integrates [t_k, t_k+1) with the PWM
  that vehicle answered to frame k (zero-order hold).
* **Lockstep**: before integrating, the host waits for every vehicle's answer to
  frame k, and -- every ``tick_every`` frames -- for every attached clock client
  (the ground station's formation supervisor or mission script) to acknowledge
  the tick. Runs are as fast as the CPU allows and repeat exactly for a seed.
  Until every vehicle has answered once, frame 0 is re-sent (identically, time
  does not advance) every 0.2 s: the freewheeling start of PX4's simulator
  interface, made deterministic. Every wait has a timeout that ends the run with
  a clear error (exit code 3), never a hang.
* **Real time**: frames are paced by the wall clock at 200 Hz times ``speed``; the
  host never waits, a late answer just holds the last PWM (as hardware would).
* **DAQ watchdog** (both modes): a vehicle that has answered once and then sends no
  answer for ``watchdog_s`` of sim time gets its motors set to zero until its next
  answer, as the real Qball DAQ does when its host stops talking (docs/failsafes.md).
  In lockstep this only happens during an injected ``daq_gap`` fault, when the host
  stops sending that vehicle frames and does not wait for it.
* **Faults** from the world file (sitl/config.py ``[[fault]]``): ``mocap_loss`` drops
  ATT_POS_MOCAP from the frames, ``daq_gap`` sends no frames at all; the battery model
  (sitl/battery.py) is drained by the applied PWM and reported in the frames at 10 Hz.

The clock link (udp 4555 by default) carries, per tick, ground truth for every
vehicle (LOCAL_POSITION_NED and ATTITUDE, sent under that vehicle's system id;
for evaluation only, it never reaches a vehicle) followed by
TIMESYNC(tc1=0, ts1=t_k in ns). A client acknowledges by echoing the TIMESYNC
with ts1 unchanged; it attaches by sending any message and detaches with a
HEARTBEAT whose system_status is MAV_STATE_POWEROFF.
"""

from __future__ import annotations

import gc
import logging
import math
import selectors
import signal
import time
from dataclasses import dataclass, field
from typing import Optional

from pymavlink.dialects.v20 import common as mavlink

from protocol import frames
from protocol.daq import decode_actuator, decode_actuator_datagram, encode_sensor_frame
from protocol.flightlog import FlightLogWriter
from protocol.links import Link
from sitl.battery import Battery
from sitl.config import Fault
from sitl.qball import N_STATES, QballPlant
from sitl.sensors import SensorSuite

log = logging.getLogger("sitl")

DT_USEC = 5000
RESEND_S = 0.2
REBIND_S = 1.0      # the bound onboard process silent this long: another address may take over


class LockstepTimeout(RuntimeError):
    """A vehicle or clock client did not answer within the lockstep timeout."""


@dataclass
class SimVehicle:
    index: int
    link: Link
    sensors: SensorSuite
    pwm: tuple = (0.0, 0.0, 0.0, 0.0)
    armed: bool = False
    answered_usec: int = -1
    rejected: int = 0
    battery: Optional[Battery] = None
    faults: list[Fault] = field(default_factory=list)
    silent: bool = False          # this frame was not sent (an injected DAQ gap)
    cut: bool = False             # the DAQ watchdog has the motors off

    @property
    def sysid(self) -> int:
        return self.index + 1


@dataclass
class HostStats:
    frames: int = 0
    late_frames: int = 0          # real time: frames emitted after their deadline
    answers_due: int = 0          # real time: (vehicle, frame) pairs owed an actuator answer
    answers_missed: int = 0       # ... whose answer had not arrived by the next frame's deadline
    max_lateness_s: float = 0.0
    resends: int = 0
    wall_s: float = 0.0
    loop_wall_s: float = 0.0      # from the first answered frame on (excludes start-up)


@dataclass
class SitlHost:
    plant: QballPlant
    vehicles: list[SimVehicle]
    lockstep: bool = True
    speed: float = 1.0
    clock: Optional[Link] = None
    wait_clock: bool = False
    tick_every: int = 4
    timeout_s: float = 10.0
    startup_timeout_s: float = 60.0
    duration_s: Optional[float] = None
    truth_log: Optional[FlightLogWriter] = None
    watchdog_s: float = 0.25
    stats: HostStats = field(default_factory=HostStats)

    def __post_init__(self) -> None:
        self.k = 0
        self._stop = False
        self._sel = selectors.DefaultSelector()
        for v in self.vehicles:
            self._sel.register(v.link.fileno(), selectors.EVENT_READ, ("daq", v))
        self.clock_clients: set = set()
        self._acks: set = set()
        self._heard: dict[int, float] = {}     # vehicle index -> wall time its bound peer was last heard
        self._warned: dict[tuple, float] = {}  # rate limit of the rejection log lines
        # HIL_ACTUATOR_CONTROLS.controls[0..3]: motor PWM for the Qball (0..0.1, the spec's
        # range is -1..1); the fixed wing's autopilot commands are physical values (m/s, m)
        self.actuator_limit = 1.0 if isinstance(self.plant, QballPlant) else 1.0e5
        if self.clock is not None:
            self._sel.register(self.clock.fileno(), selectors.EVENT_READ, ("clock", None))

    # -- public -------------------------------------------------------------
    def stop(self, *_args) -> None:
        self._stop = True

    def install_signal_handlers(self) -> None:
        signal.signal(signal.SIGTERM, self.stop)
        signal.signal(signal.SIGINT, self.stop)

    @property
    def t_usec(self) -> int:
        return self.k * DT_USEC

    def run(self) -> HostStats:
        t0 = time.monotonic()
        self._t_loop = None
        gc.collect()
        gc.freeze()   # long-lived set-up objects out of the collector's full passes (5 ms frames)
        try:
            self._startup()
            if self.lockstep:
                self._run_lockstep()
            else:
                self._run_realtime()
        finally:
            for v in self.vehicles:
                st = v.link.stats
                log.info("vehicle %d DAQ link stats: frames in %d, malformed %d, unknown ids %d, rejected %d",
                         v.sysid, st.frames_in, st.bad_frames, st.unknown_messages, v.rejected)
            now = time.monotonic()
            self.stats.wall_s = now - t0
            self.stats.loop_wall_s = now - self._t_loop if self._t_loop is not None else 0.0
            if self.truth_log is not None:
                self.truth_log.close()
        return self.stats

    # -- I/O ------------------------------------------------------------------
    def _poll(self, timeout: float) -> None:
        for key, _ in self._sel.select(timeout):
            kind, v = key.data
            if kind == "daq":
                self._on_daq(v)
            else:
                self._on_clock()

    def _on_daq(self, v: SimVehicle) -> None:
        link = v.link
        for data, peer in link.recv_raw():
            fast = decode_actuator_datagram(data) if link.parser_idle(peer) else None
            if fast is not None and fast[0] == v.sysid and peer in link.peers:
                self._heard[v.index] = time.monotonic()
                self._answer(v, fast[1])
                continue
            for msg in link.parse(data, peer):
                if msg.get_srcSystem() != v.sysid:
                    v.rejected += 1  # not this DAQ's vehicle: never let it steer the plant
                    continue
                now = time.monotonic()
                if peer not in link.peers:
                    # the vehicle's (latest) address: a restarted onboard process takes over,
                    # but only once the bound one has been silent for REBIND_S -- a live
                    # vehicle's DAQ link cannot be taken from it by somebody else
                    if link.peers and now - self._heard.get(v.index, -math.inf) < REBIND_S:
                        v.rejected += 1
                        self._warn(v, "foreign", f"ignored {msg.get_type()} from {peer}: the DAQ link "
                                                 f"is bound to {link.peers[0]}")
                        continue
                    log.info("vehicle %d on the DAQ link from %s", v.sysid, peer)
                    link.peers[:] = [peer]
                self._heard[v.index] = now
                if msg.get_msgId() == mavlink.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS:
                    a = decode_actuator(msg)
                    if a is None:
                        v.rejected += 1
                        self._warn(v, "nan", "rejected HIL_ACTUATOR_CONTROLS with non-finite PWM")
                        continue
                    self._answer(v, a)

    def _warn(self, v: SimVehicle, what: str, text: str) -> None:
        now = time.monotonic()
        if now - self._warned.get((v.index, what), -math.inf) >= 1.0:
            log.warning("vehicle %d: %s (%d DAQ frames rejected so far)", v.sysid, text, v.rejected)
            self._warned[(v.index, what)] = now

    def _answer(self, v: SimVehicle, a) -> None:
        if not all(-self.actuator_limit <= x <= self.actuator_limit for x in a.pwm):
            v.rejected += 1
            self._warn(v, "range", f"rejected HIL_ACTUATOR_CONTROLS with controls outside "
                                   f"+-{self.actuator_limit:g}: {a.pwm}")
            return
        if self.lockstep and a.time_usec != self.t_usec:
            return  # an answer to an earlier frame (a resend): already applied
        v.pwm, v.armed, v.answered_usec = a.pwm, a.armed, a.time_usec

    def _on_clock(self) -> None:
        for msg, peer in self.clock.recv():
            if msg.get_msgId() == mavlink.MAVLINK_MSG_ID_TIMESYNC:
                if msg.tc1 != 0 and msg.ts1 == self.t_usec * 1000:
                    self._acks.add(peer)
                self.clock_clients.add(peer)
            elif (msg.get_msgId() == mavlink.MAVLINK_MSG_ID_HEARTBEAT
                  and msg.system_status == mavlink.MAV_STATE_POWEROFF):
                self.clock_clients.discard(peer)
                if peer in self.clock.peers:
                    self.clock.peers.remove(peer)
                log.info("clock client %s detached", peer)
            else:
                if peer not in self.clock_clients:
                    log.info("clock client %s attached at t=%.3f s", peer, self.t_usec * 1e-6)
                self.clock_clients.add(peer)

    def _emit(self) -> None:
        """Sample and send frame k to every vehicle; keep the bytes for resends."""
        t = self.t_usec
        self._last_bytes = {}
        for v in self.vehicles:
            st = self.plant.state(v.index)
            frame = v.sensors.sample(t, st, self.plant.acceleration(v.index),
                                     self.plant.params[v.index].gravity_mps2)
            if v.faults or v.battery is not None:
                self._inject(v, frame)
                if v.silent:
                    continue
            buf = encode_sensor_frame(v.link.codec, frame)
            self._last_bytes[v.index] = buf
            v.link.send_bytes(buf)
        self.stats.frames += 1

    def _inject(self, v: SimVehicle, frame) -> None:
        """Faults and the battery reading of this frame (world file ``[[fault]]``, ``[battery]``)."""
        t_s = self.t_usec * 1e-6
        silent = False
        for f in v.faults:
            if f.active(t_s, v.index):
                if f.kind == "mocap_loss":
                    frame.mocap_valid = False
                elif f.kind == "daq_gap":
                    silent = True
        if silent != v.silent:
            log.info("vehicle %d: DAQ frames %s at t=%.3f s (injected fault)", v.sysid,
                     "stopped" if silent else "resumed", t_s)
        v.silent = silent
        b = v.battery
        if b is not None and self.k % max(1, int(round(200.0 / b.spec.report_hz))) == 0:
            frame.battery_v, frame.battery_a = b.voltage, b.current

    def _watchdog(self) -> None:
        """Motors to zero for a vehicle silent for longer than ``watchdog_s`` (sim time)."""
        if self.watchdog_s <= 0:
            return
        limit = int(round(self.watchdog_s * 1e6))
        for v in self.vehicles:
            late = v.answered_usec >= 0 and self.t_usec - v.answered_usec > limit
            if late and not v.cut:
                log.warning("vehicle %d: no actuator answer for %.3f s at t=%.3f s: motors off (DAQ watchdog)",
                            v.sysid, (self.t_usec - v.answered_usec) * 1e-6, self.t_usec * 1e-6)
            elif v.cut and not late:
                log.info("vehicle %d: actuator answers again at t=%.3f s: motors on", v.sysid, self.t_usec * 1e-6)
            v.cut = late
            if late:
                v.pwm = (0.0, 0.0, 0.0, 0.0)

    def _step(self) -> None:
        """Integrate [t_k, t_k+1) with every vehicle's PWM; drain the batteries with it."""
        dt = DT_USEC * 1e-6
        for v in self.vehicles:
            if v.battery is not None:
                v.battery.step(v.pwm, dt)
        self.plant.step([v.pwm for v in self.vehicles], dt)

    def _log_truth(self) -> None:
        if self.truth_log is None:
            return
        t = self.t_usec * 1e-6
        for v in self.vehicles:
            self.truth_log.write([t, v.index, *self.plant.get_x(v.index), *v.pwm,
                                  int(v.armed), int(self.plant.on_ground[v.index])])

    def _send_truth_and_tick(self) -> None:
        c = self.clock
        t_ms = self.t_usec // 1000
        saved = c.codec.srcSystem
        for v in self.vehicles:
            st = self.plant.state(v.index)
            c.codec.srcSystem = v.sysid
            n, e, d = frames.enu_to_ned(st["p"])
            vn, ve, vd = frames.enu_to_ned(st["v"])
            c.send(mavlink.MAVLink_local_position_ned_message(t_ms, n, e, d, vn, ve, vd))
            r, p, y = frames.euler_to_ned(*st["euler"])
            rr, pr, yr = frames.euler_rates_to_ned(*st["w"])
            c.send(mavlink.MAVLink_attitude_message(t_ms, r, p, y, rr, pr, yr))
        c.codec.srcSystem = saved
        c.send(mavlink.MAVLink_timesync_message(0, self.t_usec * 1000))

    # -- startup ----------------------------------------------------------------
    def _startup(self) -> None:
        """Wait for every vehicle (and, if asked, a clock client) to make contact."""
        deadline = time.monotonic() + self.startup_timeout_s
        while not self._stop:
            missing = [v.sysid for v in self.vehicles if not v.link.peers]
            need_clock = self.wait_clock and not self.clock_clients
            if not missing and not need_clock:
                return
            if time.monotonic() > deadline:
                what = (f"vehicles {missing} never contacted their DAQ link" if missing
                        else "no clock client attached")
                raise LockstepTimeout(f"startup: {what} within {self.startup_timeout_s:.0f} s")
            self._poll(0.05)

    # -- lockstep -----------------------------------------------------------------
    def _wait_answers(self) -> None:
        t = self.t_usec
        start = last_send = time.monotonic()
        limit = self.startup_timeout_s if self.k == 0 else self.timeout_s
        while not self._stop:
            pending = [v for v in self.vehicles if v.answered_usec != t and not v.silent]
            if not pending:
                return
            now = time.monotonic()
            if now - start > limit:
                ids = ", ".join(str(v.sysid) for v in pending)
                raise LockstepTimeout(f"lockstep: vehicle(s) {ids} did not answer frame {self.k} "
                                      f"(t={t * 1e-6:.3f} s) within {limit:.0f} s")
            if now - last_send > RESEND_S:
                self._resend(pending)
                last_send = now
            self._poll(RESEND_S)

    def _resend(self, pending: list[SimVehicle]) -> None:
        """Re-send the same bytes: a resent frame is identical, so runs stay deterministic."""
        for v in pending:
            v.link.send_bytes(self._last_bytes[v.index])
            self.stats.resends += 1

    def _wait_clock(self) -> None:
        t_ns = self.t_usec * 1000
        self._acks = set()
        self._send_truth_and_tick()
        start = last = time.monotonic()
        while not self._stop:
            if self.clock_clients <= self._acks:
                return
            now = time.monotonic()
            if now - start > self.timeout_s:
                raise LockstepTimeout(f"lockstep: clock client(s) {sorted(self.clock_clients - self._acks)} "
                                      f"did not acknowledge tick t={t_ns * 1e-9:.3f} s within "
                                      f"{self.timeout_s:.0f} s")
            if now - last > RESEND_S:
                self.clock.send(mavlink.MAVLink_timesync_message(0, t_ns))
                last = now
            self._poll(RESEND_S)

    def _run_lockstep(self) -> None:
        end_k = None if self.duration_s is None else int(round(self.duration_s * 1e6 / DT_USEC))
        while not self._stop:
            self._emit()
            self._wait_answers()
            if self._t_loop is None:
                self._t_loop = time.monotonic()
            if self._stop:
                break
            if self.clock is not None and self.clock_clients and self.k % self.tick_every == 0:
                self._wait_clock()
            self._watchdog()
            self._log_truth()
            if end_k is not None and self.k >= end_k:
                break
            self._step()
            self.k += 1

    # -- real time ------------------------------------------------------------------
    def _run_realtime(self) -> None:
        period = DT_USEC * 1e-6 / self.speed
        end_k = None if self.duration_s is None else int(round(self.duration_s * 1e6 / DT_USEC))
        t0 = self._t_loop = time.monotonic()
        while not self._stop:
            deadline = t0 + self.k * period
            lateness = time.monotonic() - deadline
            if lateness > period:
                self.stats.late_frames += 1
            self.stats.max_lateness_s = max(self.stats.max_lateness_s, lateness)
            self._emit()
            if self.clock is not None and self.clock_clients and self.k % self.tick_every == 0:
                self._send_truth_and_tick()
            # take whatever answers arrive until the next deadline
            nxt = deadline + period
            while not self._stop:
                rem = nxt - time.monotonic()
                if rem <= 0:
                    break
                self._poll(rem)
            self._count_answers()
            self._watchdog()
            self._log_truth()
            if end_k is not None and self.k >= end_k:
                break
            self._step()
            self.k += 1

    def _count_answers(self) -> None:
        """The 5 ms deadline of each vehicle that is running (has answered once): its answer
        to this frame must be in before the plant steps; otherwise the last PWM holds."""
        t = self.t_usec
        for v in self.vehicles:
            if v.answered_usec >= 0:
                self.stats.answers_due += 1
                if v.answered_usec != t:
                    self.stats.answers_missed += 1


TRUTH_COLUMNS = ([("t", "<f8"), ("vehicle", "<u2")]
                 + [(f"x{i}", "<f8") for i in range(N_STATES)]
                 + [(f"pwm{i + 1}", "<f4") for i in range(4)]
                 + [("armed", "u1"), ("on_ground", "u1")])

"""Link faults injected between the real processes by protocol/faultrelay.py.

* the relay itself: loss, duplication, reordering and 50-200 ms delay bursts as asked;
* lockstep over a lossy DAQ link: the sitl re-sends, the run is the same as without
  loss, frame for frame; a DAQ link that goes dead ends the run with an error naming
  the vehicle, never a hang;
* real time: a 5-vehicle formation supervised through lossy, reordering, duplicating,
  bursty ground-station links still holds its shape with a bounded error.
"""

import json
import socket
import threading
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as M

from gcs import formation as F, lockstep
from gcs.launcher import Swarm, SwarmSpec
from gcs.session import VehicleSession
from gcs.swarmops import LiveSupervisor
from protocol import flightlog
from protocol.bus import SwarmBus
from protocol.faultrelay import FaultModel, FaultRelay
from protocol.ports import PortPlan

LOOP = "127.0.0.1"


def test_the_relay_drops_duplicates_reorders_and_delays_as_configured():
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind((LOOP, 0))
    sink.settimeout(1.0)
    model = FaultModel(loss=0.2, duplicate=0.05, reorder=0.1, burst_every_s=0.8, burst_len_s=0.15)
    sent_at, got = {}, []
    with FaultRelay((LOOP, 0), sink.getsockname(), model, seed=3) as relay:
        cli = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

        def receive():
            try:
                while True:
                    data, _ = sink.recvfrom(64)
                    got.append((int.from_bytes(data, "big"), time.monotonic()))
            except socket.timeout:
                pass
        th = threading.Thread(target=receive)
        th.start()
        for i in range(2000):
            sent_at[i] = time.monotonic()
            cli.sendto(i.to_bytes(4, "big"), relay.address)
            time.sleep(0.001)
        th.join()
        st = relay.stats
    ids = [i for i, _ in got]
    assert 0.15 < 1 - len(set(ids)) / 2000 < 0.25                 # ~20 % lost
    assert len(ids) - len(set(ids)) == st.duplicated > 0           # duplicates arrive twice
    assert sum(1 for a, b in zip(ids, ids[1:]) if b < a) > 50      # overtaken datagrams
    assert st.bursts >= 1 and st.delayed > 0
    lat = np.array([t - sent_at[i] for i, t in got])
    slow = lat[lat > 0.045]                                       # delayed by a burst
    assert len(slow) >= 0.8 * st.delayed
    assert slow.min() > 0.045 and slow.max() < 0.26               # 50-200 ms (+ 30 ms if reordered too)
    assert np.median(lat) < 0.01


def test_bad_fault_settings_are_refused_by_name():
    with pytest.raises(ValueError, match="loss"):
        FaultModel(loss=1.5)
    with pytest.raises(ValueError, match="burst_delay_s"):
        FaultModel(burst_delay_s=(0.2, 0.05))


class Hover:
    """Lockstep script: heartbeat, arm, take off, fly until ``until_s``."""

    def __init__(self, until_s):
        self.until_s, self.done, self.phase = until_s, False, "arm"

    def on_tick(self, tick, sessions):
        s = sessions[0]
        s.conn.heartbeat()
        if self.phase == "arm" and s.view.sensors_healthy & M.MAV_SYS_STATUS_PREARM_CHECK:
            if s.conn.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED:
                nan = float("nan")
                s.conn.command_long(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, nan, nan, nan, nan)
                self.phase = "fly"
        self.done = tick.t >= self.until_s


def _hover(tmp_path, name, offset, relay_model=None, until_s=3.0):
    spec = SwarmSpec(port_offset=offset, log_dir=str(tmp_path / name), seed=2)
    spec.tick_hz = 10.0
    relay = None
    if relay_model is not None:
        relay = FaultRelay((LOOP, 0), (LOOP, PortPlan(offset=offset).daq(0)), relay_model, seed=5)
        spec.onboard_daq_urls = [f"udpout:{LOOP}:{relay.address[1]}"]
    try:
        res = lockstep.run(spec, Hover(until_s), tick_timeout_s=30.0)
    finally:
        if relay is not None:
            relay.close()
    _, log = flightlog.read(res.swarm.flight_logs[0])
    return log, relay


def test_lockstep_over_a_lossy_daq_link_repeats_the_clean_run_exactly(tmp_path):
    clean, _ = _hover(tmp_path, "clean", 930)
    lossy, relay = _hover(tmp_path, "lossy", 935, FaultModel(loss=0.03, duplicate=0.03, reorder=0.03))
    assert relay.stats.dropped > 5 and relay.stats.duplicated > 5
    # up to the last tick (frames after it depend on when the processes were stopped)
    clean, lossy = clean[clean["t"] <= 3.0], lossy[lossy["t"] <= 3.0]
    assert len(clean) == len(lossy) == 601
    assert clean["armed"].any()
    for k in ("pwm1", "pwm2", "pwm3", "pwm4"):
        assert np.array_equal(clean[k], lossy[k])


def test_a_dead_daq_link_ends_a_lockstep_run_with_an_error_naming_the_vehicle(tmp_path):
    model = FaultModel()
    spec = SwarmSpec(port_offset=940, log_dir=str(tmp_path), seed=2)
    spec.tick_hz = 10.0

    class CutAt(Hover):
        def on_tick(self, tick, sessions):
            super().on_tick(tick, sessions)
            if tick.t >= 1.0:
                model.loss = 1.0          # the link dies
            self.done = False
    with FaultRelay((LOOP, 0), (LOOP, PortPlan(offset=940).daq(0)), model) as relay:
        spec.onboard_daq_urls = [f"udpout:{LOOP}:{relay.address[1]}"]
        t0 = time.monotonic()
        with pytest.raises(lockstep.LockstepError) as e:
            lockstep.run(spec, CutAt(0), tick_timeout_s=30.0)
    assert time.monotonic() - t0 < 60
    assert "vehicle(s) 1 did not answer" in str(e.value), str(e.value)


@pytest.mark.timeout(240)
def test_a_formation_holds_through_lossy_bursty_ground_links_in_real_time(tmp_path):
    """20 % loss, 5 % duplicates, 10 % reordered, 50-200 ms delay bursts on every
    vehicle's ground-station link, both ways; the supervisor works from telemetry."""
    f = F.default(5, spacing_m=2.0)
    real, faulty = PortPlan(offset=960), PortPlan(offset=965)
    world = tmp_path / "world.json"
    world.write_text(json.dumps({"vehicle": [{"spawn": list(f.spawns()[m.id])} for m in f.members]}))
    spec = SwarmSpec(vehicles=5, seed=3, port_offset=960, lockstep=False, log_dir=str(tmp_path),
                     world=str(world), bus_swarm="linkfaults", roles=[m.role for m in f.members])
    model = FaultModel(loss=0.2, duplicate=0.05, reorder=0.1, burst_every_s=3.0, burst_len_s=0.5)
    swarm = Swarm(spec)
    viewer = SwarmBus("linkfaults", listen=[real.bus_endpoint])     # a second viewer: truth-ish states
    cache = viewer.state_cache(sysids=f.ids)
    relays = [FaultRelay((LOOP, faulty.gcs_local(i)), (LOOP, real.gcs_local(i)), model, seed=i) for i in range(5)]
    stop, lines, out = [], [], {}
    sup = LiveSupervisor(f, faulty, altitude_m=1.5, rate_hz=20.0)

    def supervise():
        try:
            out.update(sup.run(stop, log=lines.append))
        except Exception as exc:  # noqa: BLE001 - reported by the assertions below
            out["crashed"] = repr(exc)

    th = threading.Thread(target=supervise, daemon=True)
    errors = []
    try:
        swarm.start()
        for i in range(5):
            probe = VehicleSession(i, real)
            assert probe.connect(timeout=30), f"vehicle {i + 1} not up"
            probe.close()
        th.start()
        deadline = time.monotonic() + 60
        while not any("engaged" in x for x in lines):
            assert "crashed" not in out, out["crashed"]
            assert time.monotonic() < deadline, f"not engaged: {lines}"
            time.sleep(0.2)
        time.sleep(8.0)                                   # settle into the shape
        t_end = time.monotonic() + 15.0
        while time.monotonic() < t_end:
            pos = {}
            for i in f.ids:
                c = cache.latest(i)
                if c is not None:
                    pos[i] = np.asarray(c.state.p)
            if len(pos) == 5:
                errors.append(max(abs(e) for e in F.edge_errors(f, pos).values()))
            time.sleep(0.1)
    finally:
        stop.append(1)
        th.join(timeout=15)
        for r in relays:
            r.close()
        viewer.close()
        swarm.stop()
    dropped = sum(r.stats.dropped for r in relays)
    print(f"link faults: {dropped} dropped, {sum(r.stats.duplicated for r in relays)} duplicated, "
          f"{sum(r.stats.reordered for r in relays)} reordered, {sum(r.stats.bursts for r in relays)} bursts; "
          f"edge error max {max(errors):.3f} m, median {np.median(errors):.3f} m over {len(errors)} samples")
    assert dropped > 100 and sum(r.stats.bursts for r in relays) > 5
    assert len(errors) > 100
    assert "crashed" not in out, out["crashed"]
    assert out.get("events") == [], out.get("events")    # nobody declared lost
    assert max(errors) < 0.5, f"edge error up to {max(errors):.3f} m"

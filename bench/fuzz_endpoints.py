"""Hostile-input fuzzer for every endpoint of the stack (docs/security.md).

    python bench/fuzz_endpoints.py                          # >= 100k frames per endpoint
    python bench/fuzz_endpoints.py --frames 5000 --seed 3 --endpoints onboard-gcs,sitl --json

Endpoints (each against fresh processes on loopback, at its own port offset):

* ``onboard-gcs``     the vehicle's ground-station ports (18570+i, 14580+i), no signing, with a
                      real sitl behind it (real time);
* ``onboard-signed``  the same with a signing vehicle: every frame is unsigned or signed with
                      the wrong key, *including perfectly valid commands* (arm, mode, mission
                      clear, parameter sets, SETUP_SIGNING...), and none may be acted on;
* ``onboard-daq``     the vehicle's DAQ link: the fuzzer is the sitl (it binds 4560+i), sends a
                      valid, realistic sensor frame every 5 ms and junk in between;
* ``gcs``             ground-station sessions (``gcs.session.VehicleSession`` in this process,
                      one unsigned and one signing, plus a ``gcs status`` subprocess): the
                      fuzzer is the vehicle;
* ``sitl``            the sitl's DAQ port: the fuzzer is the onboard process (bound with a
                      HEARTBEAT, answering every frame with motors off) and a second socket
                      spoofs it.

Frames (``FrameGen``, seeded: the same ``--seed`` sends the same frames): random bytes, valid
frames truncated, bit-flipped, with a bad CRC, a bad length, unknown message ids, invalid
incompat flags, junk signatures, MAVLink 1, several frames and junk in one datagram, and
*well-formed* frames of every message of the common dialect with absurd field values (NaN,
+-inf, +-1e30, float32 extremes, integer extremes, out-of-range enums, random strings and
sequence numbers), drawn from pymavlink's field metadata. For the endpoints whose state is
checked against unsigned input, the messages a vehicle acts on are kept invalid
(``constrain_for_vehicle``: an ARM whose param1 is not 0 or 1, a mode that does not exist, a
mission count above the limit, a parameter set to NaN or 1e30...) -- a valid command would
change the state legitimately.

Checked: no process exits or prints a traceback; the vehicle stays disarmed in its mode with
its mission, parameters and position unchanged and its estimate finite; heartbeats never
stop (largest gap between heartbeats seen by a monitoring ground station, or between sensor
frames for the sitl); the plant does not move; the vehicle still answers valid frames and
commands afterwards. Printed per endpoint: frames fuzzed, crashes, what the endpoint itself
counted as rejected, heartbeat gaps, problems, and the command that reproduces the run.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Callable, Optional

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from pymavlink.dialects.v20 import common as M  # noqa: E402

from protocol.links import new_codec  # noqa: E402

NAN, INF = math.nan, math.inf
F32_MAX = 3.4028234663852886e38
F32_SPECIAL = (NAN, INF, -INF, 0.0, -0.0, 1.0, -1.0, 0.5, 2.0, 1e-45, 1e-38, 1e30, -1e30,
               F32_MAX, -F32_MAX, 1e6, -1e6, 65535.0, 4294967296.0)
F64_SPECIAL = F32_SPECIAL + (1e300, -1e300, 5e-324)
ABSURD = (NAN, INF, -INF, 1e30, -1e30, F32_MAX, -F32_MAX, 1e9, -1e9)     # never a valid value
INT_RANGE = {"uint8_t": (0, 2**8 - 1), "int8_t": (-(2**7), 2**7 - 1), "uint16_t": (0, 2**16 - 1),
             "int16_t": (-(2**15), 2**15 - 1), "uint32_t": (0, 2**32 - 1), "int32_t": (-(2**31), 2**31 - 1),
             "uint64_t": (0, 2**64 - 1), "int64_t": (-(2**63), 2**63 - 1)}
CLASSES = sorted(M.mavlink_map.values(), key=lambda c: c.id)


# --- message metadata ------------------------------------------------------------------------

@dataclass(frozen=True)
class Field:
    name: str
    ftype: str
    length: int          # 0: scalar; for char: string length (0 = one char)
    enum: Optional[str]


def fields_of(cls) -> list[Field]:
    """The fields of a pymavlink message class in constructor order, from its metadata
    (``array_lengths`` is in wire order, ``fieldtypes`` in declaration order)."""
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths))
    enums = getattr(cls, "fieldenums_by_name", {}) or {}
    return [Field(n, t, lengths.get(n, 0), enums.get(n)) for n, t in zip(cls.fieldnames, cls.fieldtypes)]


FIELDS = {c.id: fields_of(c) for c in CLASSES}


def enum_values(name: Optional[str]) -> list[int]:
    if not name or name not in M.enums:
        return []
    return sorted(k for k in M.enums[name] if not str(M.enums[name][k].name).endswith("_ENUM_END"))


# --- random values (seeded) -------------------------------------------------------------------

class Values:
    """Field values from a ``random.Random``: extremes and absurdities, often."""

    def __init__(self, rng: random.Random):
        self.rng = rng

    def float(self, double: bool = False) -> float:
        r = self.rng
        if r.random() < 0.6:
            return r.choice(F64_SPECIAL if double else F32_SPECIAL)
        return r.choice((r.uniform(-10, 10), r.uniform(-1e6, 1e6), r.uniform(-1e30, 1e30)))

    def int(self, ftype: str, enum: Optional[str] = None) -> int:
        r = self.rng
        lo, hi = INT_RANGE[ftype]
        vals = enum_values(enum)
        x = r.random()
        if vals and x < 0.3:
            return r.choice(vals)                                   # a real enum value
        if vals and x < 0.5:
            return min(hi, max(vals) + r.randint(1, 1000))          # just out of range
        if x < 0.8:
            return r.choice((lo, hi, 0, 1, hi - 1, lo + 1, (lo + hi) // 2))
        return r.randint(lo, hi)

    def chars(self, length: int) -> bytes:
        r = self.rng
        n = max(1, length)
        k = r.choice((0, 1, n // 2, n, r.randint(0, n)))
        style = r.random()
        if style < 0.3:
            return bytes(r.randint(32, 126) for _ in range(k))
        if style < 0.5:
            return bytes(r.choice(b"MIS_TAKEOFF_ALTMPC_XY_CRUISE\x00\xff") for _ in range(k))
        return bytes(r.getrandbits(8) for _ in range(k))

    def field(self, f: Field):
        if f.ftype == "char":
            return self.chars(f.length)
        if f.ftype in ("float", "double"):
            one = lambda: self.float(f.ftype == "double")
        else:
            one = lambda: self.int(f.ftype, f.enum)
        return [one() for _ in range(f.length)] if f.length else one()

    def message_values(self, cls) -> dict:
        return {f.name: self.field(f) for f in FIELDS[cls.id]}


def build(cls, values: dict):
    return cls(*[values[f.name] for f in FIELDS[cls.id]])


def pack(msg, src: tuple[int, int], seq: int, signed_junk: bool = False) -> Optional[bytes]:
    codec = new_codec(*src)
    codec.seq = seq & 0xFF
    try:
        buf = msg.pack(codec)
    except (struct.error, OverflowError, ValueError, TypeError):
        return None
    if signed_junk:      # a signature block that no key made
        b = bytearray(buf)
        b[2] |= 1
        return bytes(b) + bytes(random.getrandbits(8) for _ in range(13))
    return buf


# --- what a vehicle may not act on (unsigned endpoints whose state is checked) ------------------

#: commands a disarmed vehicle refuses whatever their parameters (or that change nothing)
HARMLESS_WHEN_DISARMED = {M.MAV_CMD_NAV_TAKEOFF, M.MAV_CMD_NAV_LAND, M.MAV_CMD_NAV_RETURN_TO_LAUNCH,
                          M.MAV_CMD_MISSION_START, M.MAV_CMD_DO_REPOSITION, M.MAV_CMD_REQUEST_MESSAGE,
                          M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, M.MAV_CMD_REQUEST_PROTOCOL_VERSION}
#: commands that would change the state when valid: always given invalid parameters
ACTING_COMMANDS = {M.MAV_CMD_COMPONENT_ARM_DISARM, M.MAV_CMD_DO_SET_MODE, M.MAV_CMD_DO_CHANGE_SPEED,
                   M.MAV_CMD_SET_MESSAGE_INTERVAL}


def constrain_for_vehicle(cls, v: dict, rng: random.Random, mission_len: int = 3,
                          params: Optional[dict] = None) -> dict:
    """Make sure a well-formed message with absurd fields is still *invalid* for a disarmed
    vehicle on the ground (see the module docstring); other messages are left alone.

    ``params``: name -> MAV_PARAM_TYPE of the vehicle's parameters (real names get only
    values no range admits, or the wrong type)."""
    name = cls.msgname
    if name in ("COMMAND_LONG", "COMMAND_INT"):
        if v["command"] in ACTING_COMMANDS or rng.random() < 0.5:
            v["command"] = rng.choice(sorted(ACTING_COMMANDS | HARMLESS_WHEN_DISARMED))
        cmd = v["command"]
        if cmd == M.MAV_CMD_COMPONENT_ARM_DISARM:
            v["param1"] = rng.choice((NAN, INF, -INF, 2.0, -1.0, 0.5, 1e30, 1.0000001))
        elif cmd == M.MAV_CMD_DO_SET_MODE:
            v["param2"] = rng.choice((NAN, INF, -INF, 99.0, 1e30, -1.0))
        elif cmd == M.MAV_CMD_DO_CHANGE_SPEED:
            v["param2"] = rng.choice((NAN, INF, -INF, 0.0, -1.0, 1e30, 20.5))
        elif cmd == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            # only the HEARTBEAT (whose interval no ground station may change) or no message at all
            v["param1"] = rng.choice((0.0, NAN, INF, -1.0, 2.0**24, 1e30))
            v["param2"] = rng.choice(ABSURD + (-1.0, 0.5))
        # any other command: unsupported (refused), or harmless on a disarmed vehicle
    elif name == "SET_POSITION_TARGET_LOCAL_NED":
        if rng.random() < 0.5:
            v[rng.choice(("x", "y", "z"))] = rng.choice(ABSURD)
        else:
            v["type_mask"] |= 0b111                 # position ignored: refused
    elif name == "SET_ATTITUDE_TARGET":
        if rng.random() < 0.5:
            v["type_mask"] |= 1 << 7
        else:
            v["q"] = [rng.choice(ABSURD)] + list(v["q"][1:])
    elif name == "MISSION_COUNT":
        if rng.random() < 0.5:
            v["count"] = rng.randint(501, 65535)
        else:
            v["mission_type"] = rng.randint(3, 254)
    elif name == "MISSION_CLEAR_ALL":
        v["mission_type"] = rng.randint(3, 254)
    elif name == "MISSION_SET_CURRENT":
        v["seq"] = rng.randint(mission_len, 65535)
    elif name == "PARAM_SET" and params and rng.random() < 0.5:
        pid = rng.choice(sorted(params))
        v["param_id"] = pid.encode()
        if params[pid] == M.MAV_PARAM_TYPE_REAL32 and rng.random() < 0.6:
            v["param_type"] = M.MAV_PARAM_TYPE_REAL32
            v["param_value"] = rng.choice((NAN, INF, -INF, 1e30, -1e30, F32_MAX, -F32_MAX))
        else:
            v["param_type"] = rng.choice([t for t in range(1, 11) if t != params[pid]])
    elif name == "PARAM_SET":
        v["param_id"] = b"ZZ_" + v["param_id"][:10]   # no such parameter
    return v


# --- frame generator --------------------------------------------------------------------------------

KINDS = ("random", "truncated", "bitflip", "badcrc", "badlen", "unknown_id", "bad_incompat",
         "signed_junk", "mavlink1", "concat", "wellformed")


@dataclass
class FrameGen:
    """Seeded hostile datagrams. ``src``: the (sysid, compid) pairs frames claim;
    ``classes``: which messages well-formed frames are; ``constrain``: keeps them invalid."""

    rng: random.Random
    src: list
    classes: list = field(default_factory=lambda: list(CLASSES))
    constrain: Optional[Callable] = None
    valid: list = field(default_factory=list)       # the frames that get truncated, flipped, ...
    counts: Counter = field(default_factory=Counter)

    def __post_init__(self) -> None:
        self.values = Values(self.rng)
        self._kinds = list(KINDS)
        self._w = [4.0 if k == "wellformed" else 1.0 for k in KINDS]
        if not self.valid:      # (constrained too: a cut frame may still decode)
            self.valid = [self.wellformed_frame() or b"\xfd\x01\x00\x00\x00\xff\xbe\x00\x00\x00\x00\x00\x00"
                          for _ in range(16)]

    def wellformed_msg(self, constrain: bool = True):
        r = self.rng
        for _ in range(20):
            cls = r.choice(self.classes)
            v = self.values.message_values(cls)
            if constrain and self.constrain is not None:
                v = self.constrain(cls, v, r)
            try:
                return build(cls, v)
            except Exception:       # a value pymavlink refuses at construction: draw again
                continue
        return M.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)

    def wellformed_frame(self) -> Optional[bytes]:
        return pack(self.wellformed_msg(), self.rng.choice(self.src), self.rng.getrandbits(8))

    def next(self) -> tuple[str, bytes]:
        r = self.rng
        kind = r.choices(self._kinds, self._w)[0]
        data = self._make(kind)
        if not data:
            kind, data = "random", bytes(r.getrandbits(8) for _ in range(r.randint(1, 64)))
        self.counts[kind] += 1
        return kind, data

    def _make(self, kind: str) -> Optional[bytes]:
        r = self.rng
        base = r.choice(self.valid)
        if kind == "random":
            n = r.choice((1, 2, 11, 12, r.randint(1, 300), r.randint(1, 2000)))
            b = bytearray(r.getrandbits(8) for _ in range(n))
            if r.random() < 0.5:
                b[0] = r.choice((0xFD, 0xFE))
            return bytes(b)
        if kind == "truncated":
            return base[:r.randint(1, max(1, len(base) - 1))]
        if kind == "bitflip":
            b = bytearray(base)
            for _ in range(r.randint(1, 3)):
                b[r.randrange(len(b))] ^= 1 << r.randrange(8)
            return bytes(b)
        if kind == "badcrc":
            b = bytearray(base)
            b[-1] ^= r.randint(1, 255)
            return bytes(b)
        if kind == "badlen":
            b = bytearray(base)
            b[1] = r.randint(0, 255)
            return bytes(b)
        if kind == "unknown_id":
            mid = r.choice((0x123456, 0xFFFFFF, 40000, 299))
            payload = bytes(r.getrandbits(8) for _ in range(r.randint(0, 255)))
            head = bytes((0xFD, len(payload), 0, 0, r.getrandbits(8), 255, 190, mid & 0xFF, (mid >> 8) & 0xFF, mid >> 16))
            return head + payload + bytes((r.getrandbits(8), r.getrandbits(8)))
        if kind == "bad_incompat":
            b = bytearray(base)
            if b and b[0] == 0xFD and len(b) > 2:
                b[2] = r.choice((0x02, 0x80, 0xFF, 0xFE))
            return bytes(b)
        if kind == "signed_junk":   # (a vehicle without signing does not check signatures)
            return pack(self.wellformed_msg(), r.choice(self.src), r.getrandbits(8), signed_junk=True)
        if kind == "mavlink1":
            codec = new_codec(*r.choice(self.src))
            try:
                b = bytearray(self.wellformed_msg().pack(codec, force_mavlink1=True))
            except Exception:
                return None
            if r.random() < 0.5 and len(b) > 3:
                b[r.randrange(1, len(b))] ^= 0xFF
            return bytes(b)
        if kind == "concat":
            parts = []
            for _ in range(r.randint(2, 6)):
                k = r.choice(("junk", "frame", "cut"))
                if k == "junk":
                    parts.append(bytes(r.getrandbits(8) for _ in range(r.randint(1, 20))))
                elif k == "frame":
                    parts.append(self.wellformed_frame() or b"")
                else:
                    f = self.wellformed_frame() or b"\xfd"
                    parts.append(f[:r.randint(1, len(f))])
            return b"".join(parts)
        if kind == "wellformed":
            return self.wellformed_frame()
        raise ValueError(kind)


# --- hypothesis strategies (for the in-process property tests) ------------------------------------

def strategies():
    """(message_strategy(cls), any_message) built from the dialect's field types, for
    hypothesis (imported lazily: it is a test dependency). Both give (class, field values)."""
    from hypothesis import strategies as st

    def scalar(f: Field):
        if f.ftype == "float":
            return st.one_of(st.sampled_from(F32_SPECIAL), st.floats(width=32))
        if f.ftype == "double":
            return st.one_of(st.sampled_from(F64_SPECIAL), st.floats())
        lo, hi = INT_RANGE[f.ftype]
        vals = [x for x in enum_values(f.enum) if lo <= x <= hi]
        ints = st.integers(lo, hi)
        return st.one_of(st.sampled_from(vals), ints) if vals else ints

    def field_st(f: Field):
        if f.ftype == "char":
            return st.binary(max_size=max(1, f.length))
        s = scalar(f)
        return st.lists(s, min_size=f.length, max_size=f.length) if f.length else s

    def message_strategy(cls):
        fs = FIELDS[cls.id]
        names = [f.name for f in fs]
        return st.tuples(*[field_st(f) for f in fs]).map(lambda t: (cls, dict(zip(names, t))))

    return message_strategy, st.sampled_from(CLASSES).flatmap(message_strategy)


# --- processes and sockets -----------------------------------------------------------------------------

PY = sys.executable


def _env() -> dict:
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(os.environ)
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


class Proc:
    """A child process with its stderr in a file."""

    def __init__(self, name: str, cmd: list[str], workdir: str):
        self.name = name
        self.path = os.path.join(workdir, f"{name}.stderr")
        self._fh = open(self.path, "wb")
        self.p = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=self._fh, stderr=self._fh,
                                  env=_env(), start_new_session=True)

    def alive(self) -> bool:
        return self.p.poll() is None

    def stop(self) -> Optional[int]:
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGTERM)
            try:
                self.p.wait(5)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait()
        if not self._fh.closed:
            self._fh.close()
        return self.p.returncode

    def text(self) -> str:
        try:
            with open(self.path, encoding="utf-8", errors="replace") as fh:
                return fh.read()
        except OSError:
            return ""


def udp(bind_port: int = 0) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    if bind_port:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    s.bind(("127.0.0.1", bind_port))
    s.setblocking(False)
    return s


def drain_socket(s: socket.socket) -> list[tuple[bytes, tuple]]:
    out = []
    while True:
        try:
            out.append(s.recvfrom(65535))
        except (BlockingIOError, InterruptedError):
            return out
        except ConnectionRefusedError:
            continue


class Pacer:
    """Sends ``n`` frames at about ``rate`` per second in batches, calling ``pump`` between."""

    def __init__(self, rate: float, batch: int = 10):
        self.rate, self.batch = rate, batch

    def run(self, n: int, send_one: Callable[[], None], pump: Callable[[], None]) -> float:
        t0 = time.monotonic()
        sent = 0
        while sent < n:
            for _ in range(min(self.batch, n - sent)):
                send_one()
                sent += 1
            pump()
            ahead = t0 + sent / self.rate - time.monotonic()
            while ahead > 0:
                pump()
                time.sleep(min(ahead, 0.002))
                ahead = t0 + sent / self.rate - time.monotonic()
        return time.monotonic() - t0


class HeartbeatWatch:
    """Largest wall-clock gap between events (heartbeats, frames) while watching."""

    def __init__(self) -> None:
        self.last: Optional[float] = None
        self.max_gap = 0.0
        self.n = 0

    def beat(self) -> None:
        t = time.monotonic()
        if self.last is not None:
            self.max_gap = max(self.max_gap, t - self.last)
        self.last = t
        self.n += 1

    def close(self) -> None:
        """Count the silence up to now as a gap too."""
        if self.last is not None:
            self.max_gap = max(self.max_gap, time.monotonic() - self.last)


def _fuzz_and_settle(rep: "Report", frames: int, rate: float, send_one, pump, settle_s: float,
                     poll_s: float) -> None:
    """Send ``frames`` at ``rate``, then keep reading the endpoint's answers ``settle_s``."""
    rep.wall_s = Pacer(rate).run(frames, send_one, pump)
    end = time.monotonic() + settle_s
    while time.monotonic() < end:
        pump()
        time.sleep(poll_s)


def _liveness(rep: "Report", frames: int, gen: "FrameGen", watch: "HeartbeatWatch", limit_s: float,
              what: str) -> None:
    """Close ``watch`` and record what was sent and the longest silence of ``what``."""
    watch.close()
    rep.frames, rep.kinds = frames, dict(gen.counts)
    rep.heartbeat_max_gap_s, rep.heartbeats = round(watch.max_gap, 3), watch.n
    if watch.max_gap > limit_s:
        rep.problems.append(f"{what} stopped for {watch.max_gap:.2f} s")


@dataclass
class Report:
    endpoint: str
    frames: int = 0
    kinds: dict = field(default_factory=dict)
    wall_s: float = 0.0
    crashes: list = field(default_factory=list)
    rejections: dict = field(default_factory=dict)
    heartbeat_max_gap_s: Optional[float] = None
    heartbeats: int = 0
    problems: list = field(default_factory=list)
    command: str = ""

    @property
    def ok(self) -> bool:
        return not self.crashes and not self.problems


def _tracebacks(name: str, text: str) -> list[str]:
    return [f"{name} printed a traceback: {text[text.index('Traceback'):][:600]}"] if "Traceback" in text else []


def _stop_all(procs: list[Proc], report: Report) -> None:
    for p in procs:
        was_alive = p.alive()
        code = p.stop()
        if not was_alive:
            report.crashes.append(f"{p.name} exited during fuzzing with code {code}")
        elif code not in (0, -signal.SIGTERM):
            report.crashes.append(f"{p.name} exited with code {code} when stopped")
        report.crashes += _tracebacks(p.name, p.text())


def _stats_line(text: str, marker: str) -> dict:
    """The numbers of the last ``<marker> a 1, b 2; c 3`` log line."""
    for line in reversed(text.splitlines()):
        if marker in line:
            out = {}
            for part in line.split(marker, 1)[1].replace(";", ",").split(","):
                words = part.strip().rsplit(" ", 1)
                if len(words) == 2 and words[1].isdigit():
                    out[words[0]] = int(words[1])
            return out
    return {}


HB_GAP_LIMIT_S = 2.5      # 1 Hz heartbeats: a gap this long means at least one never came


def _wait(session, pred, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        session.drain()
        if pred(session.view):
            return True
        time.sleep(0.02)
    return False


# --- the vehicle (onboard-gcs, onboard-signed) ------------------------------------------------------

def _vehicle_state(session) -> dict:
    from protocol import mission as mp
    from protocol import params as pp
    v = session.view
    return {"armed": v.armed, "custom_mode": v.custom_mode, "landed_state": v.landed_state,
            "mission": mp.download(session.conn), "params": pp.list_all(session.conn), "p": v.p}


def fuzz_vehicle(frames: int, seed: int, offset: int, workdir: str, rate: float, signed: bool) -> Report:
    from gcs.launcher import Swarm, SwarmSpec
    from gcs.session import VehicleSession
    from protocol import mission as mp
    from protocol.mission import MissionItem
    rep = Report("onboard-signed" if signed else "onboard-gcs")
    rng = random.Random(seed)
    key = None
    spec = SwarmSpec(lockstep=False, port_offset=offset, log_dir=workdir, seed=seed)
    if signed:
        from gcs.keys import KeyStore
        from protocol.signing import Signer
        kdir = os.path.join(workdir, "keys")
        key, _ = KeyStore(kdir).generate(1)
        bad_signer = Signer(os.urandom(32))
        spec.signing_keys_dir = kdir
    sw = Swarm(spec)
    sw.start()
    s = VehicleSession(0, sw.ports, signing_key=key)
    socks = [udp() for _ in range(3)]
    dead: list = []
    try:
        if not s.connect(timeout=20):
            rep.crashes.append("the vehicle never answered the monitoring ground station")
            return rep
        if not _wait(s, lambda v: v.sensors_healthy & M.MAV_SYS_STATUS_PREARM_CHECK, 15):
            rep.problems.append("sensors never healthy")
            return rep
        items = [MissionItem(k, M.MAV_FRAME_LOCAL_ENU, M.MAV_CMD_NAV_WAYPOINT, 0, 1, 0, 0.2, 0, 0,
                             int(x * 1e4), 0, 1.0) for k, x in enumerate((0.0, 1.0, 2.0))]
        mp.upload(s.conn, items)
        before = _vehicle_state(s)
        ptypes = {n: (M.MAV_PARAM_TYPE_REAL32 if isinstance(x, float) else M.MAV_PARAM_TYPE_INT32)
                  for n, x in before["params"].items()}
        constrain = None if signed else (lambda cls, v, r: constrain_for_vehicle(cls, v, r, len(items), ptypes))
        gen = FrameGen(rng, src=[(255, 190), (255, 0), (1, 1), (2, 1), (0, 0), (254, 200)], constrain=constrain)
        # signed vehicle: a valid command stream, unsigned or signed with the wrong key
        valid_cmds = [
            M.MAVLink_command_long_message(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0),
            M.MAVLink_command_long_message(1, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, 4, 4, 0, 0, 0, 0),
            M.MAVLink_mission_clear_all_message(1, 1, 0),
            M.MAVLink_mission_count_message(1, 1, 0, 0),
            M.MAVLink_param_set_message(1, 1, b"MIS_TAKEOFF_ALT", 2.5, M.MAV_PARAM_TYPE_REAL32),
            M.MAVLink_command_long_message(1, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 0, -1, 0, 0, 0, 0, 0),
            M.MAVLink_setup_signing_message(1, 1, bytes(32), 0),
        ]
        targets = [(sw.ports.host, sw.ports.gcs_local(0)), (sw.ports.host, sw.ports.api_local(0))]
        hb = HeartbeatWatch()
        seen = [s.view.heartbeats]
        last_hb = [0.0]

        def pump():
            s.drain()
            if s.view.heartbeats != seen[0]:
                seen[0] = s.view.heartbeats
                hb.beat()
            if time.monotonic() - last_hb[0] > 1.0:
                s.conn.heartbeat()
                last_hb[0] = time.monotonic()
            for k in socks:
                drain_socket(k)

        def send_one():
            if signed and rng.random() < 0.15:
                buf = pack(rng.choice(valid_cmds), (255, 190), rng.getrandbits(8))
                kind = "valid_unsigned"
                if rng.random() < 0.5:
                    buf, kind = bad_signer.sign(buf, rng.getrandbits(8)), "valid_wrong_key"
                gen.counts[kind] += 1
            else:
                _, buf = gen.next()
            rng.choice(socks).sendto(buf, rng.choice(targets))

        pump()
        hb.beat()
        _fuzz_and_settle(rep, frames, rate, send_one, pump, 1.5, 0.01)
        _liveness(rep, frames, gen, hb, HB_GAP_LIMIT_S, "heartbeats")
        dead = sw.dead()
        if dead:
            rep.crashes += dead
            return rep
        after = _vehicle_state(s)
        for k in ("armed", "custom_mode", "landed_state", "mission", "params"):
            if after[k] != before[k]:
                diff = after[k]
                if k == "params":
                    diff = {n: (before[k].get(n), after[k].get(n)) for n in set(before[k]) | set(after[k])
                            if before[k].get(n) != after[k].get(n)}
                rep.problems.append(f"{k} changed: {diff}")
        if not all(math.isfinite(x) for x in after["p"]) or math.dist(after["p"], before["p"]) > 0.1:
            rep.problems.append(f"position moved or not finite: {before['p']} -> {after['p']}")
        try:        # ...and it still obeys a valid command
            r = s.conn.command_long(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
            if r != M.MAV_RESULT_ACCEPTED:
                rep.problems.append(f"a valid REQUEST_MESSAGE afterwards got {r}")
        except Exception as exc:
            rep.problems.append(f"no answer to a valid command afterwards: {exc}")
    finally:
        s.close()
        for k in socks:
            k.close()
        dead = dead or sw.dead()
        sw.stop()
        if dead and not rep.crashes:
            rep.crashes.append(f"process(es) exited during fuzzing: {dead}")
        for name in ("onboard1", "sitl"):
            try:
                text = open(os.path.join(workdir, f"{name}.stderr"), errors="replace").read()
            except OSError:
                continue
            rep.crashes += _tracebacks(name, text)
            if name == "onboard1":
                rep.rejections = _stats_line(text, "link stats:")
    return rep


# --- the vehicle's DAQ link (onboard-daq) -------------------------------------------------------------

DAQ_CLASSES = [M.MAVLink_hil_sensor_message, M.MAVLink_att_pos_mocap_message,
               M.MAVLink_distance_sensor_message, M.MAVLink_battery_status_message,
               M.MAVLink_hil_actuator_controls_message, M.MAVLink_heartbeat_message]


def constrain_for_daq(cls, v: dict, rng: random.Random, now_us: Callable[[], int]) -> dict:
    """A sensor message a DAQ could not have sent: absurd values, or a time stamp far from
    the frame sequence (in the past, or more than 10 s ahead)."""
    t = now_us()
    far = rng.choice((t - rng.randint(1, 10**6), 0, t + rng.randint(10**7, 10**13), 2**64 - 1, 2**63))
    far = min(max(far, 0), 2**64 - 1)
    name = cls.msgname
    if name == "HIL_SENSOR":
        if rng.random() < 0.5:
            v["time_usec"] = far
        else:
            v["time_usec"] = t + rng.randint(1, 4999) if rng.random() < 0.5 else far
            v[rng.choice(("xacc", "yacc", "zacc", "xgyro", "ygyro", "zgyro", "xmag", "ymag", "zmag"))] = \
                rng.choice(ABSURD)
    elif name == "ATT_POS_MOCAP" and rng.random() < 0.5:
        v["time_usec"] = far
    elif name == "DISTANCE_SENSOR":
        v["time_boot_ms"] = (far // 1000) & 0xFFFFFFFF
    return v


def _daq_frames(seed: int):
    """Realistic sensor frames of a Qball sitting on the floor (the sitl's own models)."""
    from sitl.qball import QballParams, QballPlant
    from sitl.sensors import SensorSpec, SensorSuite
    plant = QballPlant([QballParams()])
    sensors = SensorSuite(SensorSpec(), seed, 0)

    def frame(t_us: int):
        return sensors.sample(t_us, plant.state(0), plant.acceleration(0), plant.params[0].gravity_mps2)
    return frame


def fuzz_daq(frames: int, seed: int, offset: int, workdir: str, rate: float) -> Report:
    from gcs.session import VehicleSession
    from protocol.daq import encode_sensor_frame
    from protocol.ports import PortPlan
    rep = Report("onboard-daq")
    rng = random.Random(seed)
    ports = PortPlan(offset=offset)
    daq = udp(ports.daq(0))          # we are the sitl
    codec = new_codec(1, 200)
    sample = _daq_frames(seed)
    onb = Proc("onboard1", [PY, "-m", "onboard.main", "--sysid", "1", "--port-offset", str(offset)], workdir)
    s = VehicleSession(0, ports)
    t_us = [0]
    peer: list = [None]
    answers = {"n": 0, "bad": 0, "answered": set()}
    sent_valid: list[int] = []
    try:
        gen = FrameGen(rng, src=[(1, 200), (1, 1), (2, 200), (250, 200)], classes=DAQ_CLASSES + CLASSES[:40],
                       constrain=lambda cls, v, r: constrain_for_daq(cls, v, r, lambda: t_us[0]),
                       valid=[encode_sensor_frame(new_codec(1, 200), sample(k * 5000)) for k in range(8)])

        def read_daq():
            for data, addr in drain_socket(daq):
                peer[0] = addr
                for m in (new_codec(200, 1).parse_buffer(data) or []):
                    if m.get_msgId() == M.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS:
                        answers["n"] += 1
                        pwm = list(m.controls[:4])
                        if (not all(math.isfinite(x) for x in pwm) or any(pwm)
                                or m.mode & M.MAV_MODE_FLAG_SAFETY_ARMED):
                            answers["bad"] += 1
                        answers["answered"].add(m.time_usec)

        deadline = time.monotonic() + 20
        while peer[0] is None and time.monotonic() < deadline:
            read_daq()
            time.sleep(0.02)
        if peer[0] is None:
            rep.crashes.append("the onboard process never contacted its DAQ link")
            return rep
        next_frame = [time.monotonic()]

        def send_valid():
            now = time.monotonic()
            while now >= next_frame[0]:
                t_us[0] += 5000
                daq.sendto(encode_sensor_frame(codec, sample(t_us[0])), peer[0])
                sent_valid.append(t_us[0])
                next_frame[0] += 0.005

        hb = HeartbeatWatch()
        seen = [0]
        last_hb = [0.0]

        def pump():
            send_valid()
            read_daq()
            s.drain()
            if s.view.heartbeats != seen[0]:
                seen[0] = s.view.heartbeats
                hb.beat()
            if time.monotonic() - last_hb[0] > 1.0:
                s.conn.heartbeat()
                last_hb[0] = time.monotonic()

        end = time.monotonic() + 15        # valid frames only, until the vehicle is healthy
        while time.monotonic() < end:
            pump()
            if s.view.heartbeat and s.view.sensors_healthy & M.MAV_SYS_STATUS_PREARM_CHECK:
                break
            time.sleep(0.002)
        else:
            rep.problems.append("the vehicle never reported healthy sensors from our frames")
        mode0, p0 = s.view.custom_mode, s.view.p
        hb.beat()

        def send_one():
            daq.sendto(gen.next()[1], peer[0])

        n_valid0 = len(sent_valid)
        _fuzz_and_settle(rep, frames, rate, send_one, pump, 1.5, 0.002)
        _liveness(rep, frames, gen, hb, HB_GAP_LIMIT_S, "heartbeats")
        during = sent_valid[n_valid0:-20]
        missed = [t for t in during if t not in answers["answered"]]
        rep.rejections = {"valid frames sent": len(during), "valid frames unanswered": len(missed),
                          "actuator answers": answers["n"], "answers not motors-off": answers["bad"]}
        if answers["bad"]:
            rep.problems.append(f"{answers['bad']} actuator answers were not 'disarmed, motors off'")
        if during and len(missed) > 0.02 * len(during):
            rep.problems.append(f"{len(missed)} of {len(during)} valid sensor frames got no answer "
                                f"(first {missed[:3]})")
        tail = sent_valid[-20:-5]
        if tail and not any(t in answers["answered"] for t in tail):
            rep.problems.append("the vehicle stopped answering valid frames")
        v = s.view
        if v.armed or v.custom_mode != mode0:
            rep.problems.append(f"armed {v.armed} / mode {v.custom_mode:#x} (was {mode0:#x})")
        if not all(math.isfinite(x) for x in v.p + v.euler) or math.dist(v.p, p0) > 0.25:
            rep.problems.append(f"estimate moved or not finite: p {p0} -> {v.p}, euler {v.euler}")
    finally:
        s.close()
        daq.close()
        _stop_all([onb], rep)
        st = _stats_line(onb.text(), "link stats:")
        rep.rejections.update({f"onboard {k}": v for k, v in st.items() if k.startswith(("DAQ", "sensor"))})
    return rep


# --- the ground station (gcs) ----------------------------------------------------------------------------

def fuzz_gcs(frames: int, seed: int, offset: int, workdir: str, rate: float) -> Report:
    from gcs.session import VehicleSession
    from protocol.client import CommandTransaction
    from protocol.ports import PortPlan
    from protocol.signing import Signer
    rep = Report("gcs")
    rng = random.Random(seed)
    ports = PortPlan(offset=offset)
    veh = udp(ports.gcs_local(0))        # we are vehicle 0
    key = os.urandom(32)
    sessions = {"plain": VehicleSession(0, ports), "signed": VehicleSession(0, ports, signing_key=key)}
    vsign = Signer(key, own_sysid=1)
    vcodec = new_codec(1, 1)
    P0, MODE0 = (1.0, 2.0, 3.0), 0x03040000
    addr: dict = {}
    extra: set = set()          # other ground stations that turn up (the gcs status process)
    phase = ["invariant"]
    errors: list[str] = []
    status = None
    try:
        for ss in sessions.values():
            ss.conn.heartbeat()
        time.sleep(0.05)
        for _, a in drain_socket(veh):
            for name, ss in sessions.items():
                if a == ss.conn.link.local_address:
                    addr[name] = a
        if len(addr) != 2:
            rep.crashes.append(f"sessions not heard: {addr}")
            return rep

        def send_valid(hb_too: bool):
            msgs = [M.MAVLink_local_position_ned_message(1000, P0[1], P0[0], -P0[2], 0, 0, 0)]
            if hb_too:
                msgs.insert(0, M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4,
                                                           M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MODE0,
                                                           M.MAV_STATE_STANDBY, 3))
            for m in msgs:
                b = m.pack(vcodec)
                veh.sendto(b, addr["plain"])
                veh.sendto(vsign.sign(b), addr["signed"])
                for a in extra:
                    veh.sendto(b, a)

        hbw = {k: HeartbeatWatch() for k in sessions}
        seen = {k: 0 for k in sessions}
        tx: dict = {k: None for k in sessions}
        last = {"hb": 0.0, "pos": 0.0}

        def pump():
            now = time.monotonic()
            if now - last["pos"] > 0.02:
                hb_due = now - last["hb"] > 1.0
                send_valid(hb_due)
                if hb_due:
                    last["hb"] = now
                last["pos"] = now
            for k, ss in sessions.items():
                try:
                    ss.drain()
                    if tx[k] is None or tx[k].done:   # a command always pending: acks get fuzzed too
                        tx[k] = ss.conn.start(CommandTransaction(rng.choice((400, 176, 22, 31337)),
                                                                  [rng.choice(F32_SPECIAL)] * 7,
                                                                  timeout=0.05, retries=2))
                except Exception as exc:      # a crash of the ground station
                    errors.append(f"{k}: {type(exc).__name__}: {exc}")
                if ss.view.heartbeats != seen[k]:
                    seen[k] = ss.view.heartbeats
                    hbw[k].beat()
            for _, a in drain_socket(veh):
                if a not in addr.values() and phase[0] != "invariant":
                    extra.add(a)

        gen_other = FrameGen(rng, src=[(2, 1), (3, 1), (250, 200), (255, 190), (0, 0)])
        gen_ours = FrameGen(rng, src=[(1, 1), (1, 0), (1, 200)])

        def send_one():
            _, buf = (gen_other if phase[0] == "invariant" else gen_ours).next()
            veh.sendto(buf, addr["plain"])
            veh.sendto(buf, addr["signed"])
            for a in extra:
                veh.sendto(buf, a)

        for k in sessions:
            hbw[k].beat()
        n1 = frames // 2
        # phase 1: junk and frames from other systems: neither view may change
        rep.wall_s = Pacer(rate).run(n1, send_one, pump)
        end = time.monotonic() + 0.3
        while time.monotonic() < end:
            pump()
            time.sleep(0.005)
        for k, ss in sessions.items():
            v = ss.view
            if v.custom_mode != MODE0 or v.armed or math.dist(v.p, P0) > 1e-5 or v.texts:
                rep.problems.append(f"{k} session's view changed by junk/other systems: mode {v.custom_mode:#x}, "
                                    f"armed {v.armed}, p {v.p}, texts {v.texts[:3]}")
        # phase 2: well-formed absurd frames from the vehicle's own system id, also to a `gcs
        # status` process; the unsigned session must not crash, the signing one accept none
        phase[0] = "ours"
        status = Proc("gcs-status", [PY, "-m", "gcs.cli", "status", "--port-offset", str(offset),
                                     "--timeout", "5", "--no-signing"], workdir)
        accepted0 = sessions["signed"].conn.link.signing.stats.accepted
        rep.wall_s += Pacer(rate).run(frames - n1, send_one, pump)
        t_end = time.monotonic() + 8
        while status.alive() and time.monotonic() < t_end:
            pump()
            time.sleep(0.01)
        for h in hbw.values():
            h.close()
        rep.frames = frames
        rep.kinds = dict(gen_other.counts + gen_ours.counts)
        rep.heartbeat_max_gap_s = round(max(h.max_gap for h in hbw.values()), 3)
        rep.heartbeats = min(h.n for h in hbw.values())
        rep.crashes += errors[:5]
        if status.alive():
            rep.problems.append("gcs status did not finish")
        elif status.p.returncode != 0:
            rep.problems.append(f"gcs status exited {status.p.returncode}: {status.text()[-300:]}")
        sv = sessions["signed"].view
        st = sessions["signed"].conn.link.signing.stats
        if math.dist(sv.p, P0) > 1e-5 or sv.custom_mode != MODE0 or sv.texts:
            rep.problems.append(f"the signed session accepted unsigned frames: p {sv.p}, texts {sv.texts[:3]}")
        if rep.heartbeat_max_gap_s > HB_GAP_LIMIT_S:
            rep.problems.append(f"a session saw no heartbeat for {rep.heartbeat_max_gap_s} s")
        pl = sessions["plain"]
        rep.rejections = {"plain malformed": pl.conn.link.stats.bad_frames,
                          "plain unknown ids": pl.conn.link.stats.unknown_messages,
                          "plain other systems": pl.conn.dropped_other_systems,
                          "signed refused (signing)": st.rejected, "signed accepted": st.accepted - accepted0}
    finally:
        for ss in sessions.values():
            ss.close()
        veh.close()
        if status is not None:
            status.stop()
            rep.crashes += _tracebacks(status.name, status.text())
    return rep


# --- the sitl (sitl) ---------------------------------------------------------------------------------------

def constrain_for_sitl(cls, v: dict, rng: random.Random) -> dict:
    """An actuator frame that must not move the plant: non-finite or absurd PWM."""
    if cls.msgname == "HIL_ACTUATOR_CONTROLS":
        c = list(v["controls"])
        for i in rng.sample(range(4), rng.randint(1, 4)):
            c[i] = rng.choice(ABSURD + (-0.5, 5.0, 100.0))
        v["controls"] = c
    return v


def fuzz_sitl(frames: int, seed: int, offset: int, workdir: str, rate: float) -> Report:
    from protocol.daq import decode_sensor_datagram
    from protocol.ports import PortPlan
    rep = Report("sitl")
    rng = random.Random(seed)
    ports = PortPlan(offset=offset)
    sitl = Proc("sitl", [PY, "-m", "sitl.main", "--vehicles", "1", "--realtime", "--clock",
                         "--port-offset", str(offset), "--seed", str(seed)], workdir)
    me = udp()              # the onboard process of vehicle 1
    spoof = udp()           # somebody else claiming to be it
    clock = udp()           # a clock client: ground truth of the plant
    dst = (ports.host, ports.daq(0))
    mine = new_codec(1, 1)
    try:
        frames_in = HeartbeatWatch()
        truth: list = []
        last_t = [0]
        last_clock = [0.0]

        def pump():
            for data, _ in drain_socket(me):
                f = decode_sensor_datagram(data)
                if f is not None:
                    frames_in.beat()
                    last_t[0] = f.time_usec
                    me.sendto(M.MAVLink_hil_actuator_controls_message(f.time_usec, [0.0] * 16, 0, 0).pack(mine), dst)
            drain_socket(spoof)
            for data, _ in drain_socket(clock):
                for m in (new_codec(254, 190).parse_buffer(data) or []):
                    if m.get_msgId() == M.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
                        truth.append((m.x, m.y, m.z, m.vx, m.vy, m.vz))
            if time.monotonic() - last_clock[0] > 0.5:
                clock.sendto(M.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(new_codec(254, 190)),
                             (ports.host, ports.clock))
                last_clock[0] = time.monotonic()

        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and frames_in.n == 0:
            me.sendto(M.MAVLink_heartbeat_message(2, 12, 0, 0, 0, 3).pack(mine), dst)
            time.sleep(0.05)
            pump()
        if frames_in.n == 0:
            rep.crashes.append("the sitl never sent us sensor frames")
            return rep
        end = time.monotonic() + 0.5
        while time.monotonic() < end:
            pump()
            time.sleep(0.001)
        if not truth:
            rep.problems.append("no ground truth on the clock link")
        p0 = truth[-1] if truth else None
        frames_in.max_gap = 0.0
        gen = FrameGen(rng, src=[(1, 1), (1, 0), (2, 1), (0, 0), (255, 190)],
                       classes=[M.MAVLink_hil_actuator_controls_message] * 30 + CLASSES[:60],
                       constrain=constrain_for_sitl,
                       valid=[M.MAVLink_hil_actuator_controls_message(k * 5000, [NAN] * 4 + [0.0] * 12, 128, 0)
                              .pack(new_codec(1, 1)) for k in range(8)])

        def send_one():
            x = rng.random()
            if x < 0.08:        # a valid full-thrust frame from another address: must be ignored
                spoof.sendto(M.MAVLink_hil_actuator_controls_message(
                    last_t[0], [0.1] * 4 + [0.0] * 12, 128, 0).pack(new_codec(1, 1)), dst)
                gen.counts["spoofed_valid"] += 1
            elif x < 0.12:      # its heartbeat (what a restarted onboard sends): must not take over
                spoof.sendto(M.MAVLink_heartbeat_message(2, 12, 0, 0, 0, 3).pack(new_codec(1, 1)), dst)
                gen.counts["spoofed_heartbeat"] += 1
            else:
                (me if rng.random() < 0.7 else spoof).sendto(gen.next()[1], dst)

        _fuzz_and_settle(rep, frames, rate, send_one, pump, 1.0, 0.001)
        _liveness(rep, frames, gen, frames_in, 0.25, "sensor frames")
        if truth and p0 is not None:
            moved = max(math.dist(t[:3], p0[:3]) for t in truth)
            speed = max(math.dist(t[3:], (0, 0, 0)) for t in truth)
            if moved > 1e-3 or speed > 1e-3 or not all(math.isfinite(x) for t in truth for x in t):
                rep.problems.append(f"the plant moved: {moved:.4f} m, up to {speed:.4f} m/s")
    finally:
        for k in (me, spoof, clock):
            k.close()
        _stop_all([sitl], rep)
        rep.rejections = _stats_line(sitl.text(), "DAQ link stats:")
    return rep


# --- driver --------------------------------------------------------------------------------------------------

ENDPOINTS = {
    "onboard-gcs": (lambda n, s, o, w, r: fuzz_vehicle(n, s, o, w, r, signed=False), 0),
    "onboard-signed": (lambda n, s, o, w, r: fuzz_vehicle(n, s, o, w, r, signed=True), 1),
    "onboard-daq": (fuzz_daq, 2),
    "gcs": (fuzz_gcs, 3),
    "sitl": (fuzz_sitl, 4),
}


def run(endpoints: list[str], frames: int, seed: int, base_offset: int, rate: float,
        workdir: Optional[str] = None) -> list[Report]:
    workdir = workdir or tempfile.mkdtemp(prefix="qball-fuzz-")
    out = []
    for name in endpoints:
        fn, k = ENDPOINTS[name]
        d = os.path.join(workdir, name)
        os.makedirs(d, exist_ok=True)
        rep = fn(frames, seed, base_offset + 10 * k, d, rate)
        rep.command = (f"python bench/fuzz_endpoints.py --endpoints {name} --frames {frames} --seed {seed} "
                       f"--rate {rate:g} --port-offset {base_offset}")
        out.append(rep)
    return out


def main(argv: Optional[list[str]] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--endpoints", default=",".join(ENDPOINTS), help=f"comma-separated: {', '.join(ENDPOINTS)}")
    ap.add_argument("--frames", type=int, default=100_000, help="frames per endpoint (default 100000)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--rate", type=float, default=4000.0, help="frames per second (default 4000)")
    ap.add_argument("--port-offset", type=int, default=600, help="base port offset (endpoint k adds 10 k)")
    ap.add_argument("--workdir", help="process logs (default: a new temp dir)")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    names = [x.strip() for x in a.endpoints.split(",") if x.strip()]
    bad = [x for x in names if x not in ENDPOINTS]
    if bad:
        ap.error(f"unknown endpoint(s) {bad}")
    reports = run(names, a.frames, a.seed, a.port_offset, a.rate, a.workdir)
    if a.json:
        print(json.dumps([dict(r.__dict__, ok=r.ok) for r in reports], indent=1, default=str))
    else:
        for r in reports:
            print(f"{r.endpoint}: {r.frames} frames in {r.wall_s:.1f} s, crashes {len(r.crashes)}, "
                  f"problems {len(r.problems)}, heartbeat max gap {r.heartbeat_max_gap_s} s "
                  f"({r.heartbeats} heartbeats)")
            print(f"  kinds: {', '.join(f'{k} {v}' for k, v in sorted(r.kinds.items()))}")
            print(f"  rejected/counted by the endpoint: {r.rejections}")
            for c in r.crashes + r.problems:
                print(f"  !! {c}")
            print(f"  reproduce: {r.command}")
    return 0 if all(r.ok for r in reports) else 1


if __name__ == "__main__":
    sys.exit(main())

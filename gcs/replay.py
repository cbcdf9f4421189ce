"""``gcs log replay``: a recorded ``.tlog`` played back as live MAVLink.

Every vehicle -> ground-station frame of the log is sent again, bytes unchanged, from
the vehicle's own ports as the live vehicle did (protocol/ports.py; PX4's conventions):
vehicle i (system id i+1) sends from local port 14580+i to 127.0.0.1:14540+i (MAVSDK and
other API clients) and from 18570+i to 127.0.0.1:14550 (QGroundControl), and answers
whoever writes to those ports -- so ``gcs status --vehicle i`` / ``gcs swarm status``,
which write to 18570+i, see the replayed vehicle as a live one. ``--port-offset K``
shifts the ports; ``--to URL`` (protocol/links.py syntax) sends everything to one
destination instead: ``udpout:HOST:PORT`` opens one socket per vehicle (own source
port each), ``udpin:``, ``udp:`` and ``serial:`` one link shared by all vehicles.

Which frames are the vehicles': a system that sends HEARTBEATs of a type other than
MAV_TYPE_GCS is a vehicle, one that sends MAV_TYPE_GCS heartbeats is a ground station
(its frames -- the recorded commands -- are not sent); a system not yet seen
heartbeating counts as a vehicle when its id is below 245 (MAVSDK uses 245, QGC and
pymavlink 255). The first 4 MB of the log are scanned for heartbeats first.

Pacing follows the records' time stamps, scaled by ``--speed`` (0.1x and up, or ``max``
/ 0: as fast as the sockets go). Records that share one time stamp (a lockstep ``gcs
fly`` log stamps everything at its 10 Hz clock tick) are spread evenly over the
interval to the next stamp, when that is under 1 s, rather than sent as bursts.
``--start T`` skips the first T seconds. On a terminal, space pauses and resumes (the
vehicles' last heartbeats are repeated once a second while paused, so clients keep
them) and ``q`` ends the replay; the terminal mode is restored on exit. A progress bar
goes to stderr when it is a terminal, or with ``--progress``. A damaged or cut log plays
up to the damage, with a warning naming its byte offset.
"""

from __future__ import annotations

import os
import select
import signal
import socket
import sys
import time
import warnings
from dataclasses import dataclass, field
from typing import Iterator, Optional, TextIO

from gcs.tlog import TlogFrame, iter_tlog
from protocol.links import Link, LinkURLError, open_link
from protocol.ports import PortPlan

MAV_TYPE_GCS = 6
GCS_SYSID_MIN = 245
SPREAD_MAX_US = 1_000_000
GROUP_MAX = 65536
CLASSIFY_BYTES = 4 << 20
MIN_SPEED = 0.1


class ReplayError(RuntimeError):
    """The replay cannot start (a port in use, a bad URL, an unreadable log)."""


# --- who is a vehicle ---------------------------------------------------------------------------

class Roles:
    """System id -> "vehicle" / "gcs", from the HEARTBEATs seen so far."""

    def __init__(self) -> None:
        self.role: dict[int, str] = {}

    def observe(self, fr: TlogFrame) -> None:
        if fr.msgid == 0:
            p = fr.payload
            if len(p) >= 5:
                self.role[fr.sysid] = "gcs" if p[4] == MAV_TYPE_GCS else "vehicle"

    def is_vehicle(self, sysid: int) -> bool:
        r = self.role.get(sysid)
        if r is None:
            return sysid < GCS_SYSID_MIN
        return r == "vehicle"


def classify(path: str, limit_bytes: int = CLASSIFY_BYTES) -> Roles:
    roles = Roles()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")     # damage is reported by the replay itself
        for fr in iter_tlog(path, chunk_bytes=1 << 18):
            roles.observe(fr)
            if fr.offset > limit_bytes:
                break
    return roles


def spread(frames: Iterator[TlogFrame]) -> Iterator[tuple[float, TlogFrame]]:
    """(send time in us, frame): runs of equal time stamps spread evenly over the gap to
    the next stamp when it is under SPREAD_MAX_US (bounded look-ahead: one run)."""
    group: list[TlogFrame] = []
    t = None
    for fr in frames:
        if t is not None and (fr.t_us != t or len(group) >= GROUP_MAX):
            gap = fr.t_us - t
            n = len(group)
            if n > 1 and 0 < gap <= SPREAD_MAX_US:
                step = gap / n
                for j, g in enumerate(group):
                    yield t + j * step, g
            else:
                for g in group:
                    yield float(t), g
            group = []
        t = fr.t_us
        group.append(fr)
    for g in group:
        yield float(t), g


# --- where frames go ----------------------------------------------------------------------------

class Outputs:
    def __init__(self, ports: PortPlan, to: Optional[str] = None):
        self.ports = ports
        self.to = to
        self.links: dict[int, list[Link]] = {}
        self.all: list[Link] = []
        self.shared: Optional[Link] = None
        if to is not None and not to.startswith("udpout:"):
            self.shared = self._open(to, 1)

    def _open(self, url: str, sysid: int) -> Link:
        bind = _bound_address(url)
        if bind is not None and not _port_free(*bind):
            # links bind with SO_REUSEADDR, so a second bind would succeed and share the port
            # with whoever holds it: refuse instead
            raise ReplayError(f"udp {bind[0]}:{bind[1]} is in use (is a live vehicle or another replay "
                              "using these ports? use --port-offset or --to)")
        try:
            link = open_link(url, source_system=sysid)
        except LinkURLError as exc:
            hint = (" (is a live vehicle or another replay using these ports? use --port-offset or --to)"
                    if "bind" in str(exc) else "")
            raise ReplayError(f"{exc}{hint}") from None
        self.all.append(link)
        return link

    def for_vehicle(self, sysid: int) -> list[Link]:
        links = self.links.get(sysid)
        if links is None:
            if self.shared is not None:
                links = [self.shared]
            elif self.to is not None:
                links = [self._open(self.to, sysid)]
            else:
                i = sysid - 1
                links = [self._open(self.ports.api_url(i), sysid), self._open(self.ports.gcs_url(i), sysid)]
            self.links[sysid] = links
        return links

    def send(self, sysid: int, frame: bytes) -> None:
        for link in self.for_vehicle(sysid):
            link.send_bytes(frame)

    def poll(self) -> None:
        """Read (and drop) what clients sent: the links learn who to answer."""
        for link in self.all:
            try:
                link.recv()
            except OSError:
                pass

    def fds(self) -> list[int]:
        return [link.fileno() for link in self.all]

    def close(self) -> None:
        for link in self.all:
            try:
                link.close()
            except OSError:
                pass


def _bound_address(url: str) -> Optional[tuple[str, int]]:
    """The local address a ``udpin:`` / ``udp:`` URL binds, else None."""
    kind, _, rest = url.partition(":")
    rest = rest.lstrip("/")
    if kind == "udp":
        rest = rest.partition(">")[0]
    elif kind != "udpin":
        return None
    host, _, port = rest.rpartition(":")
    try:
        return host, int(port)
    except ValueError:
        return None


def _port_free(host: str, port: int) -> bool:
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        probe.bind((host, port))
        return True
    except OSError:
        return False
    finally:
        probe.close()


# --- terminal -----------------------------------------------------------------------------------

class Keys:
    """Single keypresses from a terminal stdin (cbreak mode, restored by ``close``)."""

    def __init__(self, enabled: bool):
        self.fd = None
        self._saved = None
        if not enabled:
            return
        try:
            import termios
            import tty
            fd = sys.stdin.fileno()
            if not os.isatty(fd) or os.tcgetpgrp(fd) != os.getpgrp():
                return      # not a terminal, or we run in the background (no SIGTTOU stop)
            self._saved = termios.tcgetattr(fd)
            tty.setcbreak(fd)
            self.fd = fd
        except (OSError, ValueError, ImportError):
            self.fd = None

    def read(self) -> str:
        if self.fd is None:
            return ""
        try:
            return os.read(self.fd, 64).decode(errors="ignore")
        except OSError:
            return ""

    def close(self) -> None:
        if self.fd is not None and self._saved is not None:
            import termios
            termios.tcsetattr(self.fd, termios.TCSADRAIN, self._saved)
            self.fd = None


class Progress:
    """A one-line progress bar on a stream (``\\r``-redrawn, at most 10 times a second)."""

    WIDTH = 30

    def __init__(self, stream: Optional[TextIO], total_bytes: int):
        self.stream = stream
        self.total = max(1, total_bytes)
        self._last = 0.0
        self._drawn = False

    def update(self, offset: int, t_log_s: float, frames: int, speed_text: str, state: str = "",
               force: bool = False) -> None:
        if self.stream is None:
            return
        now = time.monotonic()
        if not force and now - self._last < 0.1:
            return
        self._last = now
        frac = min(1.0, max(0.0, offset / self.total))
        n = int(round(frac * self.WIDTH))
        line = (f"\r[{'#' * n}{'.' * (self.WIDTH - n)}] {100 * frac:5.1f}%  t={t_log_s:8.1f} s  "
                f"{frames} frames  {speed_text}{('  ' + state) if state else ''}")
        self.stream.write(line + "\x1b[K")
        self.stream.flush()
        self._drawn = True

    def close(self) -> None:
        if self.stream is not None and self._drawn:
            self.stream.write("\n")
            self.stream.flush()


# --- the replay ---------------------------------------------------------------------------------

@dataclass
class ReplayStats:
    tlog: str
    speed: float
    frames_sent: int = 0
    frames_skipped: int = 0          # before --start
    frames_not_sent: int = 0         # ground-station frames (commands) and other systems'
    vehicles: dict = field(default_factory=dict)   # sysid -> frames sent
    t_log_start_s: float = 0.0       # first record's stamp, epoch s
    log_s: float = 0.0               # log time covered by the frames sent
    wall_s: float = 0.0
    paused_s: float = 0.0
    quit: bool = False
    warnings: list = field(default_factory=list)

    def as_dict(self) -> dict:
        play = self.wall_s - self.paused_s
        return {"tlog": self.tlog, "speed": self.speed if self.speed > 0 else "max",
                "frames_sent": self.frames_sent, "frames_skipped": self.frames_skipped,
                "frames_not_sent": self.frames_not_sent,
                "vehicles": {str(k): v for k, v in sorted(self.vehicles.items())},
                "log_time_s": self.log_s, "wall_time_s": self.wall_s, "paused_s": self.paused_s,
                "frames_per_s": self.frames_sent / play if play > 0 else None,
                "real_time_factor": self.log_s / play if play > 0 else None,
                "quit": self.quit, "warnings": list(self.warnings)}


def _interrupt(*_a) -> None:
    raise KeyboardInterrupt


def replay(path: str, speed: float = 1.0, start_s: float = 0.0, to: Optional[str] = None,
           port_offset: int = 0, progress: Optional[bool] = None, interactive: Optional[bool] = None,
           err: TextIO = sys.stderr) -> ReplayStats:
    """Play ``path`` (see the module docstring). ``speed`` <= 0: as fast as possible.
    ``progress``/``interactive`` None: when stderr/stdin is a terminal."""
    if speed > 0 and speed < MIN_SPEED:
        raise ReplayError(f"--speed {speed:g}: the slowest is {MIN_SPEED:g}x (or max / 0: as fast as possible)")
    if not os.path.isfile(path):
        raise ReplayError(f"{path}: no such file")
    size = os.path.getsize(path)
    roles = classify(path)
    if progress is None:
        progress = err.isatty()
    if interactive is None:
        interactive = sys.stdin is not None and sys.stdin.isatty()
    st = ReplayStats(tlog=path, speed=speed if speed > 0 else 0.0)
    out = Outputs(PortPlan(offset=port_offset), to)
    try:
        for sysid, role in sorted(roles.role.items()):    # a port in use is reported before anything is sent
            if role == "vehicle":
                out.for_vehicle(sysid)
    except ReplayError:
        out.close()
        raise
    keys = Keys(interactive)
    bar = Progress(err if progress else None, size)
    old_term = None
    if keys.fd is not None:
        # SIGTERM must unwind through the finally below (the terminal mode is restored)
        old_term = signal.signal(signal.SIGTERM, _interrupt)
    caught: list = []
    t_wall0 = time.monotonic()
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            _play(path, speed, start_s, roles, out, keys, bar, st)
    except KeyboardInterrupt:
        st.quit = True
    finally:
        st.wall_s = time.monotonic() - t_wall0
        bar.close()
        keys.close()
        if old_term is not None:
            signal.signal(signal.SIGTERM, old_term)
        out.close()
    for w in caught:
        st.warnings.append(str(w.message))
        warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    return st


def _play(path, speed, start_s, roles: Roles, out: Outputs, keys: Keys, bar: Progress, st: ReplayStats) -> None:
    speed_text = f"x{speed:g}" if speed > 0 else "max"
    clock = _Clock(speed, keys, out, bar, st, speed_text)
    t_begin = None
    first = True
    for ts, fr in spread(iter_tlog(path)):
        if first:
            st.t_log_start_s = fr.t_us * 1e-6
            t_begin = fr.t_us + start_s * 1e6
            first = False
        roles.observe(fr)
        clock.offset = fr.offset
        if ts < t_begin:
            st.frames_skipped += 1
            continue
        sysid = fr.sysid
        if not roles.is_vehicle(sysid):
            st.frames_not_sent += 1
            continue
        clock.wait_for(ts, start_s)
        out.send(sysid, fr.frame)
        if fr.msgid == 0:
            clock.last_hb[sysid] = fr.frame
        st.frames_sent += 1
        st.vehicles[sysid] = st.vehicles.get(sysid, 0) + 1
        st.log_s = (ts - clock.t_ref) * 1e-6
        bar.update(fr.offset, clock.t_now_s, st.frames_sent, speed_text)
    if first:
        warnings.warn(f"{path}: no records", stacklevel=2)
    elif clock.t_ref is None and start_s > 0:
        warnings.warn(f"{path}: the log is shorter than --start {start_s:g} s; nothing sent", stacklevel=2)
    bar.update(os.path.getsize(path), clock.t_now_s, st.frames_sent, speed_text, "done", force=True)


class _Clock:
    """Wall-clock pacing with pause/resume; serves keys and clients while it waits."""

    POLL_EVERY = 256      # frames between polls when no wait is needed

    def __init__(self, speed, keys: Keys, out: Outputs, bar: Progress, st: ReplayStats, speed_text: str):
        self.speed = speed
        self.keys, self.out, self.bar, self.st = keys, out, bar, st
        self.speed_text = speed_text
        self.t_ref: Optional[float] = None   # log time (us) of the first frame sent
        self.wall_ref = 0.0                  # its wall time, shifted by every pause
        self.paused = False
        self._pause_t0 = 0.0
        self._since_poll = 0
        self.last_hb: dict[int, bytes] = {}
        self.offset = 0
        self.t_now_s = 0.0

    def _keys(self) -> None:
        for ch in self.keys.read():
            if ch == " ":
                if not self.paused:
                    self.paused, self._pause_t0 = True, time.monotonic()
                else:
                    d = time.monotonic() - self._pause_t0
                    self.paused = False
                    self.st.paused_s += d
                    self.wall_ref += d
            elif ch in ("q", "Q"):
                raise KeyboardInterrupt

    def _serve(self, timeout: float) -> None:
        if _select(self.out.fds(), self.keys, timeout):
            self.out.poll()
            self._keys()

    def _target(self, ts: float) -> Optional[float]:
        return None if self.speed <= 0 else self.wall_ref + (ts - self.t_ref) * 1e-6 / self.speed

    def wait_for(self, ts: float, start_s: float) -> None:
        if self.t_ref is None:
            self.t_ref = ts
            self.wall_ref = time.monotonic()
        self.t_now_s = (ts - self.t_ref) * 1e-6 + start_s
        target = self._target(ts)
        if target is None or target <= time.monotonic() + 0.0005:
            self._since_poll += 1
            if self._since_poll < self.POLL_EVERY and not self.paused:
                return
            self._since_poll = 0
            self._serve(0.0)
        last_rep = time.monotonic()
        while True:
            target = self._target(ts)          # again: a pause moves it
            now = time.monotonic()
            if not self.paused:
                if target is None or now >= target:
                    return
                self._serve(min(target - now, 0.1))
                continue
            self.bar.update(self.offset, self.t_now_s, self.st.frames_sent, self.speed_text,
                            "paused (space resumes, q quits)", force=True)
            self._serve(0.25)
            if time.monotonic() - last_rep >= 1.0:     # keep the clients' links alive
                for sysid, hb in self.last_hb.items():
                    self.out.send(sysid, hb)
                last_rep = time.monotonic()


def _select(fds: list[int], keys: Keys, timeout: float) -> bool:
    watch = list(fds) + ([keys.fd] if keys.fd is not None else [])
    if not watch:
        if timeout > 0:
            time.sleep(timeout)
        return False
    try:
        r, _, _ = select.select(watch, [], [], max(0.0, timeout))
    except (OSError, ValueError):
        return False
    return bool(r)


def report(st: ReplayStats) -> str:
    d = st.as_dict()
    rtf = d["real_time_factor"]
    vs = ", ".join(f"{k} ({v} frames)" for k, v in d["vehicles"].items()) or "none"
    line = (f"replayed {st.frames_sent} frames of vehicle(s) {vs}: {st.log_s:.1f} s of log in "
            f"{st.wall_s:.1f} s wall" + (f" (x{rtf:.1f} real time" if rtf else "")
            + (f", {d['frames_per_s']:.0f} frames/s)" if d["frames_per_s"] else (")" if rtf else "")))
    if st.frames_skipped:
        line += f"; {st.frames_skipped} frames before --start skipped"
    if st.paused_s:
        line += f"; paused {st.paused_s:.1f} s"
    if st.quit:
        line += "; stopped early"
    return line

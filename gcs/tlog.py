"""Telemetry logs in the ``.tlog`` format that pymavlink (mavlogdump.py, MAVExplorer) and
QGroundControl read: each MAVLink frame preceded by its time as a big-endian uint64 of
microseconds since the Unix epoch.

``TlogWriter`` records every frame a ground-station link sends or receives (the link's
``tap`` sees whole datagrams; they are split into frames here). pymavlink's own
``setup_logfile`` records nothing on UDP links, hence this. In lockstep runs the time
stamp is the simulation time (added to the wall-clock time of the start), so a replay at
1x shows the flight at its real pace; in real time it is the wall clock. Flushed at least
once per second (``kill -9`` loses at most the last second).
"""

from __future__ import annotations

import os
import struct
import time
from typing import Callable, Iterator, Optional

_TS = struct.Struct(">Q")


def split_frames(data: bytes) -> Iterator[bytes]:
    """Whole MAVLink 1/2 frames in a datagram (junk between frames is skipped)."""
    i, n = 0, len(data)
    while i < n:
        b = data[i]
        if b == 0xFD and i + 2 < n:
            size = 12 + data[i + 1] + (13 if data[i + 2] & 1 else 0)
        elif b == 0xFE and i + 1 < n:
            size = 8 + data[i + 1]
        else:
            i += 1
            continue
        if i + size > n:
            return
        yield data[i:i + size]
        i += size


class TlogWriter:
    def __init__(self, path: str, clock: Optional[Callable[[], float]] = None, flush_interval_s: float = 1.0):
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        self.path = path
        self._f = open(path, "wb")
        self.clock = clock or time.time
        self._interval = flush_interval_s
        self._last = time.monotonic()
        self.frames = 0

    def write(self, frame: bytes, t: Optional[float] = None) -> None:
        us = int((self.clock() if t is None else t) * 1e6)
        self._f.write(_TS.pack(us) + frame)
        self.frames += 1
        now = time.monotonic()
        if now - self._last >= self._interval:
            self._f.flush()
            self._last = now

    def tap(self, direction: str, data: bytes, peer) -> None:
        """A ``protocol.links.Link.tap``: record both directions."""
        for frame in split_frames(data):
            self.write(frame)

    def close(self) -> None:
        if not self._f.closed:
            self._f.flush()
            self._f.close()


class SimClock:
    """Wall-clock epoch at the start plus the simulation time of the latest tick."""

    def __init__(self):
        self.epoch = time.time()
        self.t_sim = 0.0

    def __call__(self) -> float:
        return self.epoch + self.t_sim

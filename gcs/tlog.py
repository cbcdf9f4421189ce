"""Telemetry logs in the ``.tlog`` format that pymavlink (mavlogdump.py, MAVExplorer) and
QGroundControl read: each MAVLink frame preceded by its time as a big-endian uint64 of
microseconds since the Unix epoch.

``TlogWriter`` records every frame a ground-station link sends or receives (the link's
``tap`` sees whole datagrams; they are split into frames here). pymavlink's own
``setup_logfile`` records nothing on UDP links, hence this. In lockstep runs the time
stamp is the simulation time (added to the wall-clock time of the start), so a replay at
1x shows the flight at its real pace; in real time it is the wall clock. Flushed at least
once per second (``kill -9`` loses at most the last second).

``iter_tlog`` reads one back, streamed: every frame with its time stamp and byte offset,
its CRC checked against the dialect's CRC extra; it stops at the first damaged or cut
frame with a warning naming the byte offset (``gcs log replay`` / ``gcs log summary``).
"""

from __future__ import annotations

import os
import struct
import time
import warnings
from typing import Callable, Iterator, NamedTuple, Optional

from pymavlink.dialects.v20 import common as mavlink

from protocol.fastcodec import _crc

_TS = struct.Struct(">Q")
MAX_FRAME = 8 + 280   # time stamp + the longest MAVLink 2 frame (signed)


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


class TlogFrame(NamedTuple):
    t_us: int          # the record's time stamp, microseconds since the Unix epoch
    frame: bytes       # the MAVLink frame, as recorded
    offset: int        # byte offset of the record (its time stamp) in the file

    @property
    def sysid(self) -> int:
        return self.frame[5] if self.frame[0] == 0xFD else self.frame[3]

    @property
    def compid(self) -> int:
        return self.frame[6] if self.frame[0] == 0xFD else self.frame[4]

    @property
    def seq(self) -> int:
        return self.frame[4] if self.frame[0] == 0xFD else self.frame[2]

    @property
    def msgid(self) -> int:
        f = self.frame
        return (f[7] | (f[8] << 8) | (f[9] << 16)) if f[0] == 0xFD else f[5]

    @property
    def payload(self) -> bytes:
        """The payload, zero-extended to the message's full length (MAVLink 2 trims
        trailing zeros)."""
        f = self.frame
        if f[0] == 0xFD:
            p = f[10:10 + f[1]]
        else:
            p = f[6:6 + f[1]]
        cls = mavlink.mavlink_map.get(self.msgid)
        size = cls.unpacker.size if cls is not None else len(p)
        return p + bytes(size - len(p)) if len(p) < size else p


_CRC_EXTRA = {mid: bytes((cls.crc_extra,)) for mid, cls in mavlink.mavlink_map.items()}


def frame_crc_ok(frame: bytes) -> Optional[bool]:
    """True/False for a frame of a known message id; None when the dialect does not know
    the id (its CRC extra, hence its CRC, cannot be checked)."""
    if frame[0] == 0xFD:
        n = frame[1]
        mid = frame[7] | (frame[8] << 8) | (frame[9] << 16)
        end = 10 + n
    else:
        n = frame[1]
        mid = frame[5]
        end = 6 + n
    extra = _CRC_EXTRA.get(mid)
    if extra is None:
        return None
    return _crc(extra, _crc(frame[1:end], 0xFFFF)) == frame[end] | (frame[end + 1] << 8)


def iter_tlog(path: str, check_crc: bool = True, start: int = 0,
              chunk_bytes: int = 1 << 20) -> Iterator[TlogFrame]:
    """The records of a ``.tlog``, streamed in ``chunk_bytes`` reads (bounded memory).

    Stops at the first damaged record (a byte that cannot start a frame, a bad CRC) or a
    cut one at the end, with a warning naming its byte offset; everything before it is
    yielded. ``start``: byte offset to begin at (a record boundary)."""
    unpack_ts = _TS.unpack_from
    extras = _CRC_EXTRA
    crc = _crc
    make = TlogFrame
    with open(path, "rb") as f:
        f.seek(start)
        buf = f.read(chunk_bytes)
        base, pos, eof = start, 0, len(buf) < chunk_bytes
        n = len(buf)
        while True:
            if n - pos < MAX_FRAME and not eof:
                more = f.read(chunk_bytes)
                eof = len(more) < chunk_bytes
                buf = buf[pos:] + more
                base += pos
                pos = 0
                n = len(buf)
            if pos >= n:
                return
            if n - pos < 11:
                warnings.warn(f"{path}: truncated record at byte offset {base + pos} ({n - pos} bytes); "
                              f"read up to it", stacklevel=2)
                return
            b = buf[pos + 8]
            if b == 0xFD:
                plen = buf[pos + 9]
                size = 12 + plen + (13 if buf[pos + 10] & 1 else 0)
                mid = buf[pos + 15] | (buf[pos + 16] << 8) | (buf[pos + 17] << 16)
                body = pos + 18 + plen          # end of header + payload (the CRC follows)
            elif b == 0xFE:
                plen = buf[pos + 9]
                size = 8 + plen
                mid = buf[pos + 13] if n - pos > 13 else -1
                body = pos + 14 + plen
            else:
                warnings.warn(f"{path}: damaged record at byte offset {base + pos} (0x{b:02x} cannot start a "
                              f"MAVLink frame); read up to it", stacklevel=2)
                return
            end = pos + 8 + size
            if end > n:
                warnings.warn(f"{path}: truncated record at byte offset {base + pos} ({n - pos} of {8 + size} "
                              f"bytes); read up to it", stacklevel=2)
                return
            if check_crc:
                extra = extras.get(mid)
                if extra is not None and crc(extra, crc(buf[pos + 9:body], 0xFFFF)) != buf[body] | (buf[body + 1] << 8):
                    warnings.warn(f"{path}: damaged record at byte offset {base + pos} (bad CRC); read up to it",
                                  stacklevel=2)
                    return
            yield make(unpack_ts(buf, pos)[0], buf[pos + 8:end], base + pos)
            pos = end


def msg_name(msgid: int) -> str:
    cls = mavlink.mavlink_map.get(msgid)
    return cls.msgname if cls is not None else f"MSG_{msgid}"

"""The high-rate flight log: a documented columnar binary format (docs/logs.md).

Layout of a ``.qlog`` file::

    b"QBFLOG1\\n"                      8 bytes magic
    uint32 little-endian              length H of the JSON header
    H bytes UTF-8 JSON                {"format": "qball-flightlog", "version": 1,
                                       "columns": [[name, numpy-dtype], ...],
                                       "record_size": R, "meta": {...}}
    records                           R bytes each: the columns packed little-endian
                                      in order, then a uint32 CRC-32 (zlib) of them

Read it without this project::

    import json, numpy as np
    raw = open(path, "rb").read()
    h = int.from_bytes(raw[8:12], "little"); head = json.loads(raw[12:12 + h])
    dt = np.dtype([(n, t) for n, t in head["columns"]] + [("crc", "<u4")])
    data = np.frombuffer(raw, dt, offset=12 + h, count=(len(raw) - 12 - h) // dt.itemsize)

Writers flush at least once per second of wall time (``flush_interval_s``), so a
``kill -9`` loses at most the last second. ``read`` verifies every record's CRC and
stops at the first damaged or truncated record with a warning naming its offset;
``iter_chunks`` streams a large log in bounded memory.
"""

from __future__ import annotations

import json
import logging
import os
import struct
import time
import warnings
import zlib
from dataclasses import dataclass
from typing import Iterator, Optional, Sequence

import numpy as np

MAGIC = b"QBFLOG1\n"
FORMAT = "qball-flightlog"
VERSION = 1

log = logging.getLogger(__name__)

_STRUCT_CODES = {"<f8": "d", "<f4": "f", "<i8": "q", "<i4": "i", "<u4": "I", "<u2": "H",
                 "<i2": "h", "u1": "B", "i1": "b", "<u8": "Q"}


class FlightLogError(ValueError):
    """Not a flight log, or an unreadable header."""


class FlightLogWriter:
    """Append fixed-layout records; flushes by size and by wall time."""

    def __init__(self, path: str, columns: Sequence[tuple[str, str]], meta: Optional[dict] = None,
                 flush_interval_s: float = 1.0, buffer_bytes: int = 1 << 16):
        for name, dt in columns:
            if dt not in _STRUCT_CODES:
                raise ValueError(f"column {name!r}: unsupported dtype {dt!r}")
        self.columns = list(columns)
        self.names = [c[0] for c in self.columns]
        self._struct = struct.Struct("<" + "".join(_STRUCT_CODES[dt] for _, dt in self.columns))
        self.record_size = self._struct.size + 4
        header = json.dumps({"format": FORMAT, "version": VERSION,
                             "columns": [list(c) for c in self.columns],
                             "record_size": self.record_size, "meta": meta or {}}).encode()
        d = os.path.dirname(os.path.abspath(path))
        os.makedirs(d, exist_ok=True)
        self.path = path
        self._f = open(path, "wb")
        self._f.write(MAGIC + struct.pack("<I", len(header)) + header)
        self._f.flush()
        self._buf = bytearray()
        self._limit = buffer_bytes
        self._interval = flush_interval_s
        self._last_flush = time.monotonic()
        self.records = 0

    def write(self, values: Sequence[float]) -> None:
        rec = self._struct.pack(*values)
        self._buf += rec
        self._buf += struct.pack("<I", zlib.crc32(rec))
        self.records += 1
        if len(self._buf) >= self._limit:
            self.flush()
        elif time.monotonic() - self._last_flush >= self._interval:   # ~50 ns: every record
            self.flush()

    def flush(self) -> None:
        if self._buf:
            self._f.write(self._buf)
            self._buf.clear()
        self._f.flush()
        self._last_flush = time.monotonic()

    def close(self) -> None:
        if not self._f.closed:
            self.flush()
            self._f.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


@dataclass
class FlightLogHeader:
    columns: list[tuple[str, str]]
    record_size: int
    meta: dict
    data_offset: int

    @property
    def dtype(self) -> np.dtype:
        return np.dtype([(n, t) for n, t in self.columns] + [("crc", "<u4")])


def read_header(path: str) -> FlightLogHeader:
    with open(path, "rb") as f:
        head = f.read(12)
        if len(head) < 12 or head[:8] != MAGIC:
            raise FlightLogError(f"{path}: not a flight log (bad magic)")
        n = struct.unpack("<I", head[8:12])[0]
        raw = f.read(n)
    if len(raw) < n:
        raise FlightLogError(f"{path}: truncated header")
    try:
        h = json.loads(raw)
        cols = [(str(a), str(b)) for a, b in h["columns"]]
        rs = int(h["record_size"])
    except (ValueError, KeyError, TypeError) as exc:
        raise FlightLogError(f"{path}: unreadable header: {exc}") from None
    if h.get("format") != FORMAT:
        raise FlightLogError(f"{path}: format {h.get('format')!r} is not {FORMAT!r}")
    hdr = FlightLogHeader(cols, rs, h.get("meta", {}), 12 + n)
    if hdr.dtype.itemsize != rs:
        raise FlightLogError(f"{path}: record size {rs} does not match its columns")
    return hdr


def _valid_prefix(block: np.ndarray, raw: memoryview, rs: int) -> int:
    """Number of leading records of ``block`` whose CRC checks."""
    for k in range(len(block)):
        rec = raw[k * rs:(k + 1) * rs - 4]
        if zlib.crc32(rec) != int(block["crc"][k]):
            return k
    return len(block)


def iter_chunks(path: str, chunk_records: int = 65536) -> Iterator[np.ndarray]:
    """Stream a log as structured-array chunks, stopping at the first damage."""
    hdr = read_header(path)
    rs = hdr.record_size
    size = os.path.getsize(path)
    total = (size - hdr.data_offset) // rs
    tail = (size - hdr.data_offset) % rs
    with open(path, "rb") as f:
        f.seek(hdr.data_offset)
        done = 0
        while done < total:
            n = min(chunk_records, total - done)
            raw = f.read(n * rs)
            block = np.frombuffer(raw, hdr.dtype, count=n)
            ok = _valid_prefix(block, memoryview(raw), rs)
            if ok:
                yield block[:ok]
            if ok < n:
                off = hdr.data_offset + (done + ok) * rs
                warnings.warn(f"{path}: damaged record at byte offset {off}; "
                              f"read {done + ok} records up to it", stacklevel=2)
                return
            done += n
    if tail:
        off = hdr.data_offset + total * rs
        warnings.warn(f"{path}: truncated record at byte offset {off} ({tail} bytes); "
                      f"read {total} complete records", stacklevel=2)


def read(path: str) -> tuple[FlightLogHeader, np.ndarray]:
    """Whole log as one structured array (for short logs; use iter_chunks for long)."""
    hdr = read_header(path)
    chunks = list(iter_chunks(path))
    data = np.concatenate(chunks) if chunks else np.zeros(0, hdr.dtype)
    return hdr, data

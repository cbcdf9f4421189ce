"""A fast path for the few MAVLink 2 messages that cross a link 200 times a second.

pymavlink's generic packer and byte-wise parser cost 5-12 us per message in CPython;
on the DAQ link (four messages per 5 ms frame) and the vehicle's telemetry that is
most of the lockstep budget. This module packs and decodes a fixed set of message
types with precompiled ``struct`` layouts taken from pymavlink's own metadata (field
order, arrays, CRC extra) and the same CRC-16/MCRF4XX, producing byte-identical
frames (tests/test_fastcodec.py).

* ``pack(codec, msg)`` encodes a pymavlink message object;
* ``pack_fields(codec, cls, *values)`` encodes straight from field values given in
  the pymavlink constructor's order, without building a message object;
* ``decode_one(buf, pos)`` decodes to a light, read-only record (a named tuple with
  the message's fields plus ``get_msgId()``, ``get_type()``, ``get_srcSystem()``,
  ``get_srcComponent()``, ``get_seq()``), not a pymavlink object.

Only plain, unsigned MAVLink 2 frames take the fast path; everything else
(MAVLink 1, signed frames, other ids, resynchronisation after junk) goes through
pymavlink's parser unchanged. ``pack``/``pack_fields`` advance the codec's sequence.
"""

from __future__ import annotations

import struct
from collections import namedtuple
from typing import Iterable, Optional

from pymavlink.dialects.v20 import common as mavlink

try:
    from fastcrc.crc16 import mcrf4xx as _crc
except ImportError:  # pragma: no cover - fastcrc comes with pymavlink
    def _crc(data: bytes, crc: int = 0xFFFF) -> int:
        c = mavlink.x25crc()
        c.crc = crc
        c.accumulate(data)
        return c.crc

_HEADER = struct.Struct("<BBBBBBBHB")
_CRC = struct.Struct("<H")
V2 = 0xFD
HEADER_FIELDS = ("mav_srcsys", "mav_srccomp", "mav_seq")


def _record_class(cls):
    base = namedtuple(cls.msgname, list(cls.fieldnames) + list(HEADER_FIELDS))
    msgid, name = cls.id, cls.msgname

    class Record(base):
        __slots__ = ()

        def get_msgId(self) -> int:
            return msgid

        def get_type(self) -> str:
            return name

        def get_srcSystem(self) -> int:
            return self.mav_srcsys

        def get_srcComponent(self) -> int:
            return self.mav_srccomp

        def get_seq(self) -> int:
            return self.mav_seq

    Record.__name__ = f"Fast{name.title().replace('_', '')}"
    return Record


class _Layout:
    """Precomputed wire layout of one message class."""

    def __init__(self, cls):
        self.cls = cls
        self.msgid = cls.id
        self.crc_extra = bytes((cls.crc_extra,))
        self.unpacker = cls.unpacker
        self.size = cls.unpacker.size
        names = list(cls.fieldnames)
        wire = [None] * len(names)
        for decl, w in enumerate(cls.orders):
            wire[w] = names[decl]
        self.wire_names = wire
        self.decl_index = [names.index(n) for n in wire]   # wire position -> declaration index
        lengths = dict(zip(wire, cls.array_lengths))        # pymavlink lists them in wire order
        strings = {n for n, t in zip(names, cls.fieldtypes) if t == "char"}
        self.arrays = {n: lengths[n] for n in names if lengths[n] and n not in strings}
        self.strings = strings
        self.wire_is_array = [n in self.arrays for n in wire]
        self.record = _record_class(cls)
        # where each declared field sits in the flat unpacked tuple
        flat = []
        k = 0
        for n in wire:
            L = self.arrays.get(n, 0)
            flat.append((n, k, L))
            k += L if L else 1
        pos = {n: (k, L) for n, k, L in flat}
        self.decl_slices = [pos[n] for n in names]

        self._compile()

    def _compile(self) -> None:
        """Generate straight-line pack/unpack functions (no per-field loop at run time)."""
        args = []
        for i, is_array in zip(self.decl_index, self.wire_is_array):
            args.append(f"*v[{i}]" if is_array else f"v[{i}]")
        items = [f"t[{k}:{k + L}]" if L else f"t[{k}]" for k, L in self.decl_slices]
        ns = {"pack": self.unpacker.pack, "unpack": self.unpacker.unpack, "make": self.record._make}
        exec(f"def payload(v):\n    return pack({', '.join(args)})\n"
             f"def decode(payload, h):\n    t = unpack(payload)\n"
             f"    return make(({', '.join(items)},) + h)\n", ns)
        self.payload = ns["payload"]
        self.decode = ns["decode"]


class FastCodec:
    """Pack/decode a fixed set of message classes; bit-exact with pymavlink."""

    def __init__(self, classes: Iterable):
        self.layouts = {c.id: _Layout(c) for c in classes}
        for lay in self.layouts.values():
            if lay.strings:
                raise ValueError(f"{lay.cls.msgname}: string fields are not supported on the fast path")

    def _frame(self, codec, lay: _Layout, payload: bytes) -> bytes:
        body = payload.rstrip(b"\x00") or payload[:1]   # MAVLink 2 payload truncation
        head = _HEADER.pack(V2, len(body), 0, 0, codec.seq, codec.srcSystem, codec.srcComponent,
                            lay.msgid & 0xFFFF, lay.msgid >> 16)
        codec.seq = (codec.seq + 1) & 0xFF
        crc = _crc(lay.crc_extra, _crc(head[1:] + body, 0xFFFF))
        return head + body + _CRC.pack(crc)

    def pack(self, codec: mavlink.MAVLink, msg) -> bytes:
        """Encode a pymavlink message object with ``codec``'s ids; advances its seq."""
        lay = self.layouts.get(msg.get_msgId())
        if lay is None or codec.signing.sign_outgoing:
            buf = msg.pack(codec)
            codec.seq = (codec.seq + 1) & 0xFF
            return buf
        return self._frame(codec, lay, lay.payload([getattr(msg, n) for n in lay.cls.fieldnames]))

    def pack_fields(self, codec: mavlink.MAVLink, cls, *values) -> bytes:
        """Encode message ``cls`` from its field values (constructor order); advances seq."""
        lay = self.layouts[cls.id]
        if codec.signing.sign_outgoing:
            return self.pack(codec, cls(*values))
        return self._frame(codec, lay, lay.payload(values))

    def decode_one(self, buf, pos: int):
        """Decode one frame at ``buf[pos]``: (record, next_pos), or None when the bytes
        there are not a complete, valid fast-path frame (the caller falls back)."""
        if len(buf) - pos < 12 or buf[pos] != V2 or buf[pos + 2] != 0:  # incompat flags: signing
            return None
        mlen = buf[pos + 1]
        msgid = buf[pos + 7] | (buf[pos + 8] << 8) | (buf[pos + 9] << 16)
        lay = self.layouts.get(msgid)
        if lay is None or mlen > lay.size:
            return None
        end = pos + 12 + mlen
        if end > len(buf):
            return None
        crc = _crc(lay.crc_extra, _crc(buf[pos + 1:pos + 10 + mlen], 0xFFFF))
        if crc != buf[end - 2] | (buf[end - 1] << 8):
            return None
        payload = buf[pos + 10:pos + 10 + mlen]
        if mlen < lay.size:
            payload = payload + bytes(lay.size - mlen)
        return lay.decode(payload, (buf[pos + 5], buf[pos + 6], buf[pos + 4])), end


def split_fast(codec: Optional[FastCodec], data: bytes) -> tuple[list, bytes]:
    """Decode leading fast-path frames of ``data``; return (records, unparsed rest)."""
    if codec is None:
        return [], data
    out = []
    pos = 0
    n = len(data)
    while pos < n:
        r = codec.decode_one(data, pos)
        if r is None:
            break
        out.append(r[0])
        pos = r[1]
    return out, data[pos:]

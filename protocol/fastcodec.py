"""A fast path for the few MAVLink 2 messages that cross a link 200 times a second.

pymavlink's generic packer and byte-wise parser cost 5-12 us per message in CPython;
on the DAQ link (four messages per 5 ms frame, both directions) and the vehicle's
telemetry that is most of the lockstep budget. This module packs and decodes a
fixed set of message types with precompiled ``struct`` layouts, pymavlink's own
metadata (field order, arrays, CRC extra) and the same CRC-16/MCRF4XX, producing
byte-identical frames and real pymavlink message objects (tests/test_fastcodec.py).

Only plain, unsigned MAVLink 2 frames take the fast path; everything else
(MAVLink 1, signed frames, other ids, resynchronisation after junk) goes through
pymavlink's parser unchanged.
"""

from __future__ import annotations

import struct
from typing import Iterable, Optional

from pymavlink.dialects.v20 import common as mavlink

try:
    from fastcrc.crc16 import mcrf4xx as _crc
except ImportError:  # pragma: no cover - fastcrc comes with pymavlink
    def _crc(data: bytes, crc: int = 0xFFFF) -> int:
        return mavlink.x25crc(data).crc

_HEADER = struct.Struct("<BBBBBBBHB")
_CRC = struct.Struct("<H")
V2 = 0xFD


class _Layout:
    """Precomputed wire layout of one message class."""

    def __init__(self, cls):
        self.cls = cls
        self.msgid = cls.id
        self.crc_extra = cls.crc_extra
        self.unpacker = cls.unpacker
        self.size = cls.unpacker.size
        names = cls.fieldnames
        # wire order: fieldnames sorted by pymavlink's ``orders`` inverse
        wire = [None] * len(names)
        for decl, w in enumerate(cls.orders):
            wire[w] = names[decl]
        self.wire_names = wire
        self.lengths = dict(zip(wire, cls.array_lengths))  # wire order
        self.has_arrays = any(cls.array_lengths)
        self.strings = {n for n, t in zip(names, cls.fieldtypes) if t == "char"}

    def payload(self, msg) -> bytes:
        vals = []
        for n in self.wire_names:
            v = getattr(msg, n)
            if self.lengths[n] and n not in self.strings:
                vals.extend(v)
            else:
                vals.append(v)
        return self.unpacker.pack(*vals)

    def decode(self, payload: bytes):
        t = self.unpacker.unpack(payload)
        if not self.has_arrays:
            by_name = dict(zip(self.wire_names, t))
        else:
            by_name = {}
            k = 0
            for n in self.wire_names:
                L = self.lengths[n]
                if L and n not in self.strings:
                    by_name[n] = list(t[k:k + L])
                    k += L
                else:
                    by_name[n] = t[k]
                    k += 1
        for n in self.strings:
            by_name[n] = by_name[n].rstrip(b"\x00")
        return self.cls(*[by_name[n] for n in self.cls.fieldnames])


class FastCodec:
    """Pack/decode a fixed set of message classes; bit-exact with pymavlink."""

    def __init__(self, classes: Iterable):
        self.layouts = {c.id: _Layout(c) for c in classes}

    def pack(self, codec: mavlink.MAVLink, msg) -> bytes:
        """Encode ``msg`` with ``codec``'s sequence and ids (does not advance seq)."""
        lay = self.layouts.get(msg.get_msgId())
        if lay is None or codec.signing.sign_outgoing:
            return msg.pack(codec)
        payload = lay.payload(msg)
        n = len(payload)
        while n > 1 and payload[n - 1] == 0:
            n -= 1
        head = _HEADER.pack(V2, n, 0, 0, codec.seq, codec.srcSystem, codec.srcComponent,
                            lay.msgid & 0xFFFF, lay.msgid >> 16)
        body = head + payload[:n]
        crc = _crc(body[1:] + bytes((lay.crc_extra,)), 0xFFFF)
        return body + _CRC.pack(crc)

    def decode_one(self, buf, pos: int):
        """Try to decode one frame at ``buf[pos]``.

        Returns (message, next_pos) for a complete, valid, fast-path frame;
        None when the bytes there are not one (the caller falls back to pymavlink).
        """
        if len(buf) - pos < 12 or buf[pos] != V2:
            return None
        mlen = buf[pos + 1]
        if buf[pos + 2] != 0:  # incompat flags (signing) -> slow path
            return None
        msgid = buf[pos + 7] | (buf[pos + 8] << 8) | (buf[pos + 9] << 16)
        lay = self.layouts.get(msgid)
        if lay is None or mlen > lay.size:
            return None
        end = pos + 10 + mlen + 2
        if end > len(buf):
            return None
        frame = bytes(buf[pos:end])
        crc = _CRC.unpack_from(frame, 10 + mlen)[0]
        if _crc(frame[1:10 + mlen] + bytes((lay.crc_extra,)), 0xFFFF) != crc:
            return None
        payload = frame[10:10 + mlen]
        if mlen < lay.size:
            payload += bytes(lay.size - mlen)
        m = lay.decode(payload)
        m._header = mavlink.MAVLink_header(msgid, 0, buf[pos + 3], mlen, buf[pos + 4],
                                           buf[pos + 5], buf[pos + 6])
        m._msgbuf = bytearray(frame)
        m._payload = frame[10:10 + mlen]
        m._crc = crc
        m._signed = False
        return m, end


def split_fast(codec: Optional[FastCodec], data: bytes) -> tuple[list, bytes]:
    """Decode leading fast-path frames of ``data``; return (messages, unparsed rest)."""
    if codec is None:
        return [], data
    out = []
    pos = 0
    while pos < len(data):
        r = codec.decode_one(data, pos)
        if r is None:
            break
        out.append(r[0])
        pos = r[1]
    return out, data[pos:]

"""MAVLink 2 message signing on the ground-station links (docs/security.md).

Implements https://mavlink.io/en/guide/message_signing.html ourselves instead of
using pymavlink's ``MAVLink.signing``, for three reasons found in pymavlink 2.4.x:

* its ``allow_unsigned_callback`` is consulted for *badly* signed frames too, so a
  callback that admits anything (or any unsigned message type) admits forgeries;
* ``check_signature`` stores a stream's timestamp *before* comparing the signature,
  so one forged frame with a timestamp far in the future poisons the stream and
  every later genuine frame is rejected as a replay;
* its timestamp only counts up from where it was set (``+1`` per frame); the spec
  wants it tied to the wall clock.

The wire format is the spec's: a signed frame has incompat flag 0x01 set and 13
extra bytes after the CRC, ``link_id`` (1), ``timestamp`` (6, little endian, units of
10 us since 2015-01-01 00:00 UTC) and ``signature`` (6) =
``sha256(secret_key + header + payload + crc + link_id + timestamp)[:6]``; frames are
interchangeable with pymavlink's and the C library's (tests/test_signing.py).

Acceptance (``Signer.check``), in this order, so that nothing about an unverified
frame can change any state:

1. the frame must be MAVLink 2 and signed ("unsigned" otherwise);
2. the signature must match our key ("bad signature");
3. the timestamp must be newer than the last one accepted on the same stream
   ``(link_id, system id, component id)`` ("replayed"); a stream seen for the first
   time is accepted if its timestamp is at most one minute behind our own clock
   ("stale"), the spec's rule for new streams;
4. optionally, frames claiming our own system id are refused ("own system id": a
   vehicle never needs to hear itself, and with one key shared by a vehicle and its
   ground station a reflected vehicle frame would otherwise verify).

Only then is the stream's timestamp advanced and our clock moved up to it (spec).

Timestamps are wall-clock based in both real time and lockstep: sim time starts at
0 on every run (a new stream would look years old) and repeats between runs (every
replay would look new), so it cannot protect anything. The clock is shared by the
whole process and strictly increasing (``max(wall now, last + 1)``), so several
links and sessions in one process never reuse a timestamp. It is not persisted: a
restarted process starts from the wall clock again, which is newer than anything it
sent before unless it sent more than 100 000 frames a second.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import stat
import struct
import threading
import time
from dataclasses import dataclass
from typing import Optional

from pymavlink.dialects.v20 import common as mavlink

from protocol.fastcodec import _crc

KEY_LEN = 32
SIGNATURE_LEN = 13
IFLAG_SIGNED = 0x01
MAVLINK_EPOCH_UNIX_S = 1420070400          # 2015-01-01 00:00:00 UTC
TICKS_PER_S = 100_000                       # 10 us units
NEW_STREAM_WINDOW = 60 * TICKS_PER_S        # a new stream may be up to one minute old
TIMESTAMP_MAX = (1 << 48) - 1

_CRC_EXTRA = {mid: bytes((cls.crc_extra,)) for mid, cls in mavlink.mavlink_map.items()}
_TS = struct.Struct("<Q")


def wall_timestamp(now_unix_s: Optional[float] = None) -> int:
    """The spec's timestamp for a wall-clock time (default: now)."""
    t = time.time() if now_unix_s is None else now_unix_s
    return max(0, int((t - MAVLINK_EPOCH_UNIX_S) * TICKS_PER_S))


class SigningClock:
    """Strictly increasing signing timestamps from the wall clock (thread-safe)."""

    def __init__(self) -> None:
        self.last = 0
        self._lock = threading.Lock()

    def next(self) -> int:
        with self._lock:
            self.last = min(TIMESTAMP_MAX, max(wall_timestamp(), self.last + 1))
            return self.last

    def now(self) -> int:
        """Our current timestamp without using one up (the base of the new-stream rule)."""
        return max(wall_timestamp(), self.last)

    def observe(self, ts: int) -> None:
        """An accepted incoming timestamp: ours never falls behind it (spec)."""
        with self._lock:
            if ts > self.last:
                self.last = ts


#: one clock per process, shared by every link that signs
PROCESS_CLOCK = SigningClock()


@dataclass
class SigningStats:
    signed_out: int = 0
    accepted: int = 0
    unsigned: int = 0
    bad_signature: int = 0
    replayed: int = 0
    stale: int = 0
    own_sysid: int = 0
    last_rejection: str = ""        # "<MSG> from <peer>: <reason>", for log lines

    @property
    def rejected(self) -> int:
        return self.unsigned + self.bad_signature + self.replayed + self.stale + self.own_sysid

    def breakdown(self) -> str:
        return (f"unsigned {self.unsigned}, bad signature {self.bad_signature}, "
                f"replayed {self.replayed}, stale {self.stale}, own system id {self.own_sysid}")


REASONS = ("unsigned", "bad_signature", "replayed", "stale", "own_sysid")


class Signer:
    """One secret key: signs outgoing frames, checks incoming ones, keeps the streams.

    Share one Signer between all the links of a vehicle (or of a session) that use the
    key: the stream table is then common to them, so a frame captured on one port and
    replayed on another is still recognised.
    """

    def __init__(self, key: bytes, clock: SigningClock = PROCESS_CLOCK, own_sysid: Optional[int] = None):
        key = bytes(key)
        if len(key) != KEY_LEN:
            raise ValueError(f"a MAVLink signing key is {KEY_LEN} bytes, got {len(key)}")
        if not any(key):
            raise ValueError("the all-zero key is not a key (SETUP_SIGNING uses it to disable signing)")
        self.key = key
        self.clock = clock
        self.own_sysid = own_sysid
        self.streams: dict[tuple[int, int, int], int] = {}
        self.stats = SigningStats()

    # -- outgoing --------------------------------------------------------------------
    def sign(self, frame: bytes, link_id: int = 0) -> bytes:
        """Sign one complete unsigned MAVLink 2 frame (anything else is returned as is)."""
        if len(frame) < 12 or frame[0] != 0xFD or frame[2] & IFLAG_SIGNED:
            return frame
        mlen = frame[1]
        end = 10 + mlen
        extra = _CRC_EXTRA.get(frame[7] | (frame[8] << 8) | (frame[9] << 16))
        if extra is None or len(frame) != end + 2:
            return frame
        head = bytearray(frame[:end])
        head[2] |= IFLAG_SIGNED                       # the CRC covers the flags: recompute it
        crc = _crc(extra, _crc(bytes(head[1:]), 0xFFFF))
        head += struct.pack("<HB", crc, link_id & 0xFF)
        head += _TS.pack(self.clock.next())[:6]
        head += hashlib.sha256(self.key + head).digest()[:6]
        self.stats.signed_out += 1
        return bytes(head)

    # -- incoming --------------------------------------------------------------------
    def check(self, msg) -> Optional[str]:
        """None if ``msg`` (a pymavlink message, or a fast-path record) is accepted, else
        the reason it is not (one of ``REASONS``); counts either way."""
        reason = self._check(msg)
        if reason is None:
            self.stats.accepted += 1
        else:
            setattr(self.stats, reason, getattr(self.stats, reason) + 1)
        return reason

    def _check(self, msg) -> Optional[str]:
        buf = getattr(msg, "_msgbuf", None)     # fast-path records are unsigned frames
        if buf is None or len(buf) < 12 + SIGNATURE_LEN or buf[0] != 0xFD or not buf[2] & IFLAG_SIGNED:
            return "unsigned"
        buf = bytes(buf)
        expected = hashlib.sha256(self.key + buf[:-6]).digest()[:6]
        if not hmac.compare_digest(expected, buf[-6:]):
            return "bad_signature"
        link_id = buf[-13]
        ts = int.from_bytes(buf[-12:-6], "little")
        src, comp = buf[5], buf[6]
        if self.own_sysid is not None and src == self.own_sysid:
            return "own_sysid"
        stream = (link_id, src, comp)
        last = self.streams.get(stream)
        if last is not None:
            if ts <= last:
                return "replayed"
        elif ts + NEW_STREAM_WINDOW < self.clock.now():
            return "stale"
        if last is None and len(self.streams) >= 4096:
            self.streams.clear()   # bounded: only correctly signed frames get here
        self.streams[stream] = ts
        self.clock.observe(ts)
        return None


class LinkSigning:
    """What a link needs: the shared Signer and this link's id (the spec's channel)."""

    def __init__(self, signer: Signer, link_id: int = 0):
        self.signer = signer
        self.link_id = link_id & 0xFF

    @property
    def stats(self) -> SigningStats:
        return self.signer.stats

    def sign(self, frame: bytes) -> bytes:
        return self.signer.sign(frame, self.link_id)

    def check(self, msg, peer=None) -> bool:
        reason = self.signer.check(msg)
        if reason is None:
            return True
        try:
            what = msg.get_type()
        except Exception:  # pragma: no cover - every parsed message has a type
            what = "?"
        self.signer.stats.last_rejection = f"{what} from {peer}: {reason.replace('_', ' ')}"
        return False


# --- key files ------------------------------------------------------------------------------

class KeyFileError(ValueError):
    """A key file that is missing, malformed or readable by others."""


def key_filename(sysid: int) -> str:
    """The key store's file for a system id: ``sysid-<N>.key``."""
    return f"sysid-{int(sysid)}.key"


def key_path(directory: str, sysid: int) -> str:
    return os.path.join(directory, key_filename(sysid))


def encode_key(key: bytes) -> str:
    """The file format: the 32-byte key as 64 lowercase hex digits and a newline."""
    return bytes(key).hex() + "\n"


def fingerprint(key: bytes) -> str:
    """A short public name for a key (first 12 hex digits of sha256(key)); not the key."""
    return hashlib.sha256(b"qball-key-fingerprint:" + bytes(key)).hexdigest()[:12]


def load_key_file(path: str) -> bytes:
    """Read a key file: 64 hex digits (whitespace ignored) or exactly 32 raw bytes.

    Refused, as ssh refuses private keys, when group or others may read or write it.
    """
    try:
        st = os.stat(path)
        with open(path, "rb") as fh:
            data = fh.read(4096)
    except FileNotFoundError:
        raise KeyFileError(f"no signing key at {path}") from None
    except OSError as exc:
        raise KeyFileError(f"cannot read signing key {path}: {exc.strerror}") from None
    if not stat.S_ISREG(st.st_mode):
        raise KeyFileError(f"signing key {path} is not a regular file")
    if st.st_mode & 0o077:
        raise KeyFileError(f"permissions {stat.S_IMODE(st.st_mode):04o} on signing key {path} are too open "
                           f"(group/others may access it); chmod 600 {path}")
    text = data.strip()
    if len(text) == 2 * KEY_LEN:
        try:
            key = bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            raise KeyFileError(f"signing key {path}: not 64 hex digits") from None
    elif len(data) == KEY_LEN:
        key = data
    else:
        raise KeyFileError(f"signing key {path}: expected 64 hex digits (or 32 raw bytes), "
                           f"got {len(data)} bytes")
    if not any(key):
        raise KeyFileError(f"signing key {path} is all zeros")
    return key

"""MAVLink links chosen by URL: a transport (UDP socket or serial line) plus a codec.

URLs (the pymavlink spellings users already know):

* ``udpin:HOST:PORT``   bind HOST:PORT, answer whoever writes to it;
* ``udpout:HOST:PORT``  send to HOST:PORT from an ephemeral local port, and accept
  datagrams from that address only;
* ``udp:LHOST:LPORT>RHOST:RPORT``  bind LHOST:LPORT and send to RHOST:RPORT by
  default, answering other senders too (how a vehicle serves 14540+i / 14550);
* ``serial:/dev/ttyX[:BAUD]``  a serial line (or one end of a pseudo-terminal).

Every link is non-blocking and exposes ``fileno()`` so one process can wait on
several with ``selectors``. Received bytes are parsed per peer (datagrams from two
peers never share a parser); malformed bytes, bad CRCs and unknown message ids are
counted in ``stats`` and dropped, never raised. An optional ``tap`` callback sees
every frame in both directions (the telemetry recorder hooks in there).

With ``signing`` (a ``protocol.signing.LinkSigning``) every frame sent is signed and
only correctly signed, fresh frames are returned by ``recv``/``parse``; the others are
counted in ``signing.stats`` (docs/security.md). A UDP link then learns a peer only
from a datagram that carried at least one accepted frame (without signing: at least
one well-formed frame), so junk from many source ports cannot push the real ground
station out of the peer list.
"""

from __future__ import annotations

import errno
import logging
import os
import socket
import termios
import tty
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Callable, Optional

from pymavlink.dialects.v20 import common as mavlink

from protocol.fastcodec import FastCodec, split_fast

if TYPE_CHECKING:  # pragma: no cover
    from protocol.signing import LinkSigning

log = logging.getLogger(__name__)

Peer = tuple  # (host, port) for UDP, ("serial", path) for serial

MAX_PEERS = 8
MAX_DATAGRAM = 65535


class LinkURLError(ValueError):
    """A link URL that cannot be parsed or opened."""


@dataclass
class LinkStats:
    frames_in: int = 0
    frames_out: int = 0
    bad_frames: int = 0        # CRC errors, truncated or unparseable bytes
    unknown_messages: int = 0  # well-formed frames with ids outside the dialect
    send_errors: int = 0
    foreign_datagrams: int = 0  # from senders a connected link does not talk to


def new_codec(source_system: int, source_component: int) -> mavlink.MAVLink:
    """A pymavlink codec that never raises on hostile bytes."""
    codec = mavlink.MAVLink(None, srcSystem=source_system, srcComponent=source_component)
    codec.robust_parsing = True
    return codec


@dataclass
class Link:
    """Base class: codec, per-peer parsers, statistics and the recorder tap."""

    source_system: int = 1
    source_component: int = 1
    tap: Optional[Callable[[str, bytes, Peer], None]] = None
    fast: Optional[FastCodec] = None
    stats: LinkStats = field(default_factory=LinkStats)
    signing: Optional["LinkSigning"] = None   # protocol.signing: sign out, verify in

    #: datagram transport (UDP): every datagram holds whole frames, parsed on its own;
    #: a byte stream (serial) may split a frame anywhere
    datagrams = False

    def __post_init__(self) -> None:
        self.codec = new_codec(self.source_system, self.source_component)
        self._parsers: dict[Peer, mavlink.MAVLink] = {}

    # -- encoding ---------------------------------------------------------
    def encode(self, msg: mavlink.MAVLink_message) -> bytes:
        """Encode with this link's ids and sequence (advancing it)."""
        if self.fast is not None:
            buf = self.fast.pack(self.codec, msg)
        else:
            buf = msg.pack(self.codec)
            self.codec.seq = (self.codec.seq + 1) % 256
        if self.signing is not None:
            buf = self.signing.sign(buf)
        return buf

    def send(self, msg: mavlink.MAVLink_message, peer: Optional[Peer] = None) -> None:
        """Encode once and send to ``peer`` or, by default, to every known peer."""
        self.send_bytes(self.encode(msg), peer)

    def send_bytes(self, buf: bytes, peer: Optional[Peer] = None) -> None:  # pragma: no cover
        raise NotImplementedError

    # -- decoding ---------------------------------------------------------
    def _parse(self, data: bytes, peer: Peer) -> list:
        parser = self._parsers.get(peer)
        if parser is None:
            if len(self._parsers) >= 4 * MAX_PEERS:
                self._parsers.clear()
            parser = self._parsers[peer] = new_codec(self.source_system, self.source_component)
        fast: list = []
        # (signed frames never take the fast path, and a signing link wants pymavlink's
        # messages: they keep the raw frame the signature is checked on)
        if self.signing is None and self.fast is not None and len(parser.buf) == parser.buf_index:
            fast, data = split_fast(self.fast, data)
            if not data:
                self.stats.frames_in += len(fast)
                return fast
        out = self._parse_generic(parser, data, fast, peer)
        if self.datagrams and len(parser.buf) != parser.buf_index:
            # a frame never continues in the next datagram: drop the cut one now, or it would
            # swallow the start of the next (valid) datagram from this peer
            self.stats.bad_frames += 1
            self._parsers[peer] = new_codec(self.source_system, self.source_component)
        return self._verified(out, peer) if self.signing is not None else out

    def _parse_generic(self, parser, data: bytes, fast: list, peer: Peer) -> list:
        try:
            msgs = parser.parse_buffer(data) or []
        except Exception as exc:  # pymavlink raises on some malformed input
            self.stats.bad_frames += 1
            log.debug("unparseable bytes from %s: %s", peer, exc)
            parser.buf = bytearray()
            parser.buf_index = 0
            self.stats.frames_in += len(fast)
            return fast
        good = fast
        for m in msgs:
            if isinstance(m, mavlink.MAVLink_unknown):   # (its get_msgId() is -2)
                self.stats.unknown_messages += 1
            elif m.get_msgId() < 0:  # MAVLink_bad_data: bad CRC, bad length, junk
                self.stats.bad_frames += 1
            else:
                good.append(m)
        self.stats.frames_in += len(good)
        return good

    def _verified(self, msgs: list, peer: Peer) -> list:
        """Signed links: keep the correctly signed, fresh frames (the others are counted)."""
        check = self.signing.check
        return [m for m in msgs if check(m, peer)]

    def recv_raw(self) -> list[tuple[bytes, Peer]]:  # pragma: no cover
        """Drain the transport: [(bytes, peer), ...], tap fed; no parsing (``recv`` learns peers)."""
        raise NotImplementedError

    def recv(self) -> list[tuple[object, Peer]]:
        """Drain the transport; return [(message, peer), ...] of well-formed messages."""
        out = []
        for data, peer in self.recv_raw():
            msgs = self._parse(data, peer)
            if msgs:
                self._learn(peer)
                out.extend((m, peer) for m in msgs)
        return out

    def _learn(self, peer: Peer) -> None:
        """A peer that sent something acceptable (UDP links remember it)."""

    def parse(self, data: bytes, peer: Peer) -> list:
        """Parse bytes received from ``peer`` (for callers that use ``recv_raw``)."""
        return self._parse(data, peer)

    def parser_idle(self, peer: Peer) -> bool:
        """True if no partial frame from ``peer`` is buffered (a datagram may be decoded
        on its own by a special-purpose fast path)."""
        p = self._parsers.get(peer)
        return p is None or len(p.buf) == p.buf_index

    def close(self) -> None:  # pragma: no cover
        raise NotImplementedError


class UdpLink(Link):
    """UDP transport, bound or not, with a default peer and learned peers."""

    datagrams = True

    def __init__(self, bind: Optional[tuple[str, int]] = None,
                 default_peer: Optional[tuple[str, int]] = None,
                 learn_peers: bool = True, only_default_peer: bool = False, **kw) -> None:
        super().__init__(**kw)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        if bind is not None:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                self.sock.bind(bind)
            except OSError as exc:
                self.sock.close()
                raise LinkURLError(f"cannot bind udp {bind[0]}:{bind[1]}: {exc.strerror}") from exc
        else:
            self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.default_peer = default_peer
        self.learn_peers = learn_peers
        self.only_default_peer = only_default_peer and default_peer is not None
        self.peers: list[Peer] = []  # most recent last
        if default_peer is not None:
            self.peers.append(default_peer)

    @property
    def local_address(self) -> tuple[str, int]:
        return self.sock.getsockname()

    def fileno(self) -> int:
        return self.sock.fileno()

    def send_bytes(self, buf: bytes, peer: Optional[Peer] = None) -> None:
        targets = (peer,) if peer is not None else self.peers
        for p in targets:
            try:
                self.sock.sendto(buf, p)
                self.stats.frames_out += 1
            except OSError as exc:
                # ECONNREFUSED from an earlier ICMP, a full buffer: count and go on;
                # a link must never take its process down.
                self.stats.send_errors += 1
                log.debug("udp send to %s failed: %s", p, exc)
            if self.tap is not None:
                self.tap("out", buf, p)

    def recv_raw(self) -> list[tuple[bytes, Peer]]:
        out = []
        while True:
            try:
                data, peer = self.sock.recvfrom(MAX_DATAGRAM)
            except BlockingIOError:
                break
            except OSError as exc:
                if exc.errno in (errno.ECONNREFUSED, errno.EAGAIN):
                    continue
                raise
            if self.only_default_peer and peer != self.default_peer:
                self.stats.foreign_datagrams += 1
                continue
            if self.tap is not None:
                self.tap("in", data, peer)
            out.append((data, peer))
        return out

    def _learn(self, peer: Peer) -> None:
        if self.learn_peers and peer not in self.peers:
            self.peers.append(peer)
            if len(self.peers) > MAX_PEERS:
                # keep the default peer, drop the oldest learned one
                for old in self.peers:
                    if old != self.default_peer:
                        self.peers.remove(old)
                        break

    def close(self) -> None:
        self.sock.close()


BAUD_RATES = {
    9600: termios.B9600, 19200: termios.B19200, 38400: termios.B38400,
    57600: termios.B57600, 115200: termios.B115200, 230400: termios.B230400,
    460800: termios.B460800, 921600: termios.B921600,
}


class SerialLink(Link):
    """A raw serial line (termios, no extra dependency); works on pseudo-terminals."""

    def __init__(self, path: str, baud: int = 921600, **kw) -> None:
        super().__init__(**kw)
        if baud not in BAUD_RATES:
            raise LinkURLError(f"unsupported baud rate {baud}; use one of {sorted(BAUD_RATES)}")
        try:
            self.fd = os.open(path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        except OSError as exc:
            raise LinkURLError(f"cannot open serial port {path}: {exc.strerror}") from exc
        try:
            tty.setraw(self.fd)
            attrs = termios.tcgetattr(self.fd)
            attrs[4] = attrs[5] = BAUD_RATES[baud]
            termios.tcsetattr(self.fd, termios.TCSANOW, attrs)
        except termios.error as exc:
            os.close(self.fd)
            raise LinkURLError(f"{path} is not a serial port: {exc}") from exc
        self.path = path
        self.peer: Peer = ("serial", path)
        self.peers = [self.peer]

    def fileno(self) -> int:
        return self.fd

    def send_bytes(self, buf: bytes, peer: Optional[Peer] = None) -> None:
        try:
            view = memoryview(buf)
            while view:
                n = os.write(self.fd, view)
                view = view[n:]
            self.stats.frames_out += 1
        except BlockingIOError:
            self.stats.send_errors += 1  # line saturated: drop, as a UART would
        except OSError as exc:
            self.stats.send_errors += 1
            log.debug("serial write failed: %s", exc)
        if self.tap is not None:
            self.tap("out", buf, self.peer)

    def recv_raw(self) -> list[tuple[bytes, Peer]]:
        out = []
        while True:
            try:
                data = os.read(self.fd, 4096)
            except BlockingIOError:
                break
            except OSError as exc:
                if exc.errno == errno.EIO:  # the other end of a pty went away
                    break
                raise
            if not data:
                break
            if self.tap is not None:
                self.tap("in", data, self.peer)
            out.append((data, self.peer))
        return out

    def close(self) -> None:
        os.close(self.fd)


def _host_port(text: str, url: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host:
        raise LinkURLError(f"bad link URL {url!r}: expected HOST:PORT")
    try:
        p = int(port)
    except ValueError:
        raise LinkURLError(f"bad link URL {url!r}: port {port!r} is not a number") from None
    if not 0 < p < 65536:
        raise LinkURLError(f"bad link URL {url!r}: port {p} out of range")
    return host, p


def open_link(url: str, source_system: int = 1, source_component: int = 1,
              fast: Optional[FastCodec] = None) -> Link:
    """Open a link from its URL (see the module docstring)."""
    kind, sep, rest = url.partition(":")
    if not sep:
        raise LinkURLError(f"bad link URL {url!r}: expected udpin:, udpout:, udp: or serial:")
    rest = rest.lstrip("/")
    kw = dict(source_system=source_system, source_component=source_component, fast=fast)
    if kind == "udpin":
        return UdpLink(bind=_host_port(rest, url), **kw)
    if kind == "udpout":
        # a connected link: talks to that one address and ignores everyone else
        return UdpLink(default_peer=_host_port(rest, url), learn_peers=False, only_default_peer=True, **kw)
    if kind == "udp":
        local, sep, remote = rest.partition(">")
        if not sep:
            raise LinkURLError(f"bad link URL {url!r}: expected udp:LHOST:LPORT>RHOST:RPORT")
        return UdpLink(bind=_host_port(local, url), default_peer=_host_port(remote, url), **kw)
    if kind == "serial":
        path, _, baud = rest.partition(":")
        path = "/" + path if not path.startswith("/") else path
        try:
            b = int(baud) if baud else 921600
        except ValueError:
            raise LinkURLError(f"bad link URL {url!r}: baud {baud!r} is not a number") from None
        return SerialLink(path, b, **kw)
    raise LinkURLError(f"bad link URL {url!r}: unknown scheme {kind!r}")

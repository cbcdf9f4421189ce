"""A fault-injecting UDP relay: put it between two processes to test a link's faults.

``FaultRelay(listen, target, FaultModel(...))`` binds ``listen``; whatever arrives there
goes on to ``target`` from the relay's own socket, and whatever ``target`` answers goes
back to the last sender -- so a client pointed at ``listen`` instead of ``target`` talks
through it unchanged, apart from the faults, applied per datagram and independently in
each direction:

* loss (probability), duplication (probability: the copy is sent once more, later);
* reordering (probability: the datagram is held back by ``reorder_delay_s``, so those
  after it overtake it);
* delay bursts: every ``burst_every_s`` on average (exponential) a burst of
  ``burst_len_s`` during which every datagram is delayed by a uniform 50-200 ms
  (``burst_delay_s``).

Seeded (``seed``): the fault pattern for a given arrival sequence repeats. Counters in
``stats``. A thread does the work; ``close()`` stops it. ``python -m protocol.faultrelay``
runs one from the command line.
"""

from __future__ import annotations

import argparse
import heapq
import random
import selectors
import socket
import threading
import time
from dataclasses import dataclass, field
from typing import Optional

Addr = tuple[str, int]


@dataclass
class FaultModel:
    loss: float = 0.0                 # probability a datagram is dropped
    duplicate: float = 0.0            # probability it is also sent a second time
    reorder: float = 0.0              # probability it is held back (later ones overtake it)
    reorder_delay_s: float = 0.03
    burst_every_s: float = 0.0        # mean time between delay bursts (0: none)
    burst_len_s: float = 0.5
    burst_delay_s: tuple[float, float] = (0.05, 0.2)

    def __post_init__(self) -> None:
        for name in ("loss", "duplicate", "reorder"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"{name} must be a probability in [0, 1], got {v!r}")
        lo, hi = self.burst_delay_s
        if not 0.0 <= lo <= hi:
            raise ValueError(f"burst_delay_s must be (low, high) with 0 <= low <= high, got {self.burst_delay_s!r}")
        if self.burst_every_s < 0 or self.burst_len_s < 0 or self.reorder_delay_s < 0:
            raise ValueError("burst_every_s, burst_len_s and reorder_delay_s must not be negative")


@dataclass
class RelayStats:
    received: int = 0
    sent: int = 0
    dropped: int = 0
    duplicated: int = 0
    reordered: int = 0
    delayed: int = 0                  # delayed by a burst
    bursts: int = 0


class FaultRelay:
    def __init__(self, listen: Addr, target: Addr, model: FaultModel = FaultModel(), seed: int = 0):
        self.model = model
        self.target = target
        self.stats = RelayStats()
        self._rng = random.Random(seed)
        self.front = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)   # clients talk to this
        self.front.bind(listen)
        self.back = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)    # the target sees this
        self.back.bind((listen[0], 0))
        self.front.setblocking(False)
        self.back.setblocking(False)
        self.client: Optional[Addr] = None
        self._queue: list = []          # (due time, seq, socket, data, addr)
        self._seq = 0
        self._burst_until = 0.0
        self._next_burst = self._draw_next_burst(time.monotonic())
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"faultrelay:{listen[1]}", daemon=True)
        self._thread.start()

    @property
    def address(self) -> Addr:
        return self.front.getsockname()

    def _draw_next_burst(self, now: float) -> float:
        m = self.model
        return now + self._rng.expovariate(1.0 / m.burst_every_s) if m.burst_every_s > 0 else float("inf")

    def _delay(self, now: float) -> Optional[float]:
        """The delay this datagram gets, or None: dropped."""
        m, r = self.model, self._rng
        if now >= self._next_burst:
            self._burst_until = now + m.burst_len_s
            self._next_burst = self._draw_next_burst(self._burst_until)
            self.stats.bursts += 1
        if r.random() < m.loss:
            self.stats.dropped += 1
            return None
        d = 0.0
        if now < self._burst_until:
            d += r.uniform(*m.burst_delay_s)
            self.stats.delayed += 1
        if r.random() < m.reorder:
            d += m.reorder_delay_s
            self.stats.reordered += 1
        return d

    def _schedule(self, now: float, sock: socket.socket, data: bytes, addr: Addr) -> None:
        d = self._delay(now)
        if d is None:
            return
        copies = [d]
        if self._rng.random() < self.model.duplicate:
            copies.append(d + self._rng.uniform(0.0, 0.02))
            self.stats.duplicated += 1
        for dd in copies:
            self._seq += 1
            heapq.heappush(self._queue, (now + dd, self._seq, sock, data, addr))

    def _run(self) -> None:
        sel = selectors.DefaultSelector()
        sel.register(self.front, selectors.EVENT_READ, "front")
        sel.register(self.back, selectors.EVENT_READ, "back")
        while not self._stop.is_set():
            now = time.monotonic()
            while self._queue and self._queue[0][0] <= now:
                _, _, sock, data, addr = heapq.heappop(self._queue)
                try:
                    sock.sendto(data, addr)
                    self.stats.sent += 1
                except OSError:
                    pass   # far end gone (ICMP refused) or buffer full: lost, as on a link
            timeout = min(0.05, max(0.0, self._queue[0][0] - now)) if self._queue else 0.05
            for key, _ in sel.select(timeout):
                sock = key.fileobj
                while True:
                    try:
                        data, addr = sock.recvfrom(65536)
                    except OSError:      # drained (BlockingIOError), or an ICMP error
                        break
                    self.stats.received += 1
                    now = time.monotonic()
                    if key.data == "front":
                        self.client = addr
                        self._schedule(now, self.back, data, self.target)
                    elif self.client is not None:
                        self._schedule(now, self.front, data, self.client)
        sel.close()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.front.close()
        self.back.close()

    def __enter__(self) -> "FaultRelay":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def main(argv: Optional[list[str]] = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m protocol.faultrelay", description=__doc__.split("\n\n")[0])
    ap.add_argument("listen", help="HOST:PORT to listen on")
    ap.add_argument("target", help="HOST:PORT to relay to")
    ap.add_argument("--loss", type=float, default=0.0)
    ap.add_argument("--duplicate", type=float, default=0.0)
    ap.add_argument("--reorder", type=float, default=0.0)
    ap.add_argument("--burst-every", type=float, default=0.0, help="mean s between 50-200 ms delay bursts")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)

    def addr(s: str) -> Addr:
        host, _, port = s.rpartition(":")
        return host or "127.0.0.1", int(port)
    try:
        model = FaultModel(a.loss, a.duplicate, a.reorder, burst_every_s=a.burst_every)
        relay = FaultRelay(addr(a.listen), addr(a.target), model, a.seed)
    except (ValueError, OSError) as exc:
        ap.error(str(exc))
    try:
        while True:
            time.sleep(5.0)
            print(relay.stats, flush=True)
    except KeyboardInterrupt:
        relay.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

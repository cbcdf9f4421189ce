"""Swarm bus micro-benchmark: VehicleState publish -> receive on loopback.

* codec: encode/decode cost of the 98-byte payload;
* latency: one sample in flight at a time, put() -> subscriber callback, p50/p99,
  in one process (two sessions, same clock) and as a round trip to an echo process;
* throughput: a burst of puts as fast as one publisher can, until all are received.

Each over two peers (tcp/127.0.0.1) and over a router (client -> router -> client).
Ports 7430-7439 (tests use 7460-7499).

    python bench/bench_bus.py [--n 2000] [--burst 20000] [--no-echo]
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import threading
import time
import timeit

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from protocol.bus import (SwarmBus, SwarmRouter, VehicleState, decode_state,  # noqa: E402
                          encode_state)

BASE = 7430


def ep(p: int) -> str:
    return f"tcp/127.0.0.1:{p}"


def sample(k: int, sysid: int = 1) -> VehicleState:
    return VehicleState(sysid, k * 5000, (1.0 + k * 1e-3, -2.0, 1.5), (0.1, 0.2, 0.0),
                        (0.01, -0.02, 1.57), mode=6 << 16, armed=True, role="leader", seq=k)


def pct(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(q * len(xs)))]


def fmt(us: list[float]) -> str:
    return (f"p50 {pct(us, 0.5):7.1f} us  p99 {pct(us, 0.99):7.1f} us  "
            f"min {min(us):6.1f}  mean {statistics.fmean(us):7.1f}  (n={len(us)})")


def codec() -> None:
    s = sample(1)
    b = s.encode()
    enc = min(timeit.repeat(lambda: encode_state(s), number=20000, repeat=5)) / 20000 * 1e6
    dec = min(timeit.repeat(lambda: decode_state(b), number=20000, repeat=5)) / 20000 * 1e6
    print(f"codec: {len(b)} bytes, encode {enc:.2f} us, decode {dec:.2f} us")


def topology(kind: str, express: bool):
    """(publisher bus, subscriber bus, closers) for 'peer' or 'router'."""
    if kind == "peer":
        sub = SwarmBus("bench", listen=[ep(BASE)], express=express)
        pub = SwarmBus("bench", connect=[ep(BASE)], listen=[], express=express)
        return pub, sub, [pub, sub]
    router = SwarmRouter(listen=[ep(BASE + 1)])
    pub = SwarmBus("bench", mode="client", connect=[ep(BASE + 1)], express=express)
    sub = SwarmBus("bench", mode="client", connect=[ep(BASE + 1)], express=express)
    return pub, sub, [pub, sub, router]


def warm(pub_bus, publisher, got: threading.Event) -> None:
    publisher.wait_for_subscribers(5)
    deadline = time.monotonic() + 5
    while not got.wait(0.02):
        publisher.put(sample(0))
        if time.monotonic() > deadline:
            raise SystemExit("bench: subscriber never received the warm-up sample")


def one_way(kind: str, n: int, express: bool) -> list[float]:
    pub_bus, sub_bus, closers = topology(kind, express)
    try:
        got = threading.Event()
        stamp = {}

        def on_state(s):
            stamp[s.seq] = time.perf_counter()
            got.set()
        sub_bus.subscribe_states(on_state)
        p = pub_bus.publisher(1)
        warm(pub_bus, p, got)
        time.sleep(0.05)
        lat = []
        states = [sample(k) for k in range(1, n + 1)]
        for s in states:
            got.clear()
            t0 = time.perf_counter()
            p.put(s)
            if not got.wait(2.0):
                raise SystemExit(f"bench: sample {s.seq} lost")
            lat.append((stamp[s.seq] - t0) * 1e6)
        return lat
    finally:
        for c in closers:
            c.close()


def throughput(kind: str, burst: int, express: bool) -> tuple[float, float]:
    pub_bus, sub_bus, closers = topology(kind, express)
    try:
        got = threading.Event()
        done = threading.Event()
        count = [0]

        def on_state(s):
            got.set()
            if s.seq > 0:
                count[0] += 1
                if count[0] == burst:
                    done.set()
        sub_bus.subscribe_states(on_state)
        p = pub_bus.publisher(1)
        warm(pub_bus, p, got)
        time.sleep(0.05)
        states = [sample(k) for k in range(1, burst + 1)]
        t0 = time.perf_counter()
        for s in states:
            p.put(s)
        t_put = time.perf_counter() - t0
        if not done.wait(30):
            raise SystemExit(f"bench: only {count[0]}/{burst} received")
        t_all = time.perf_counter() - t0
        return burst / t_put, burst / t_all
    finally:
        for c in closers:
            c.close()


# --- round trip through an echo process ------------------------------------------------

def echo_main(kind: str) -> None:
    """Child: republish every sysid-1 state as sysid 2."""
    if kind == "peer":
        bus = SwarmBus("bench", connect=[ep(BASE + 2)], listen=[])
    else:
        bus = SwarmBus("bench", mode="client", connect=[ep(BASE + 3)])
    out = bus.publisher(2)
    stop = threading.Event()

    def on_state(s):
        if s.sysid == 1:
            if s.seq == 0xFFFFFFFF:
                stop.set()
            out.put(s.replace(sysid=2))
    bus.subscribe_states(on_state, sysids=[1])
    print("ready", flush=True)
    stop.wait(120)
    time.sleep(0.1)
    bus.close()


def round_trip(kind: str, n: int) -> list[float]:
    router = None
    if kind == "peer":
        bus = SwarmBus("bench", listen=[ep(BASE + 2)])
    else:
        router = SwarmRouter(listen=[ep(BASE + 3)])
        bus = SwarmBus("bench", mode="client", connect=[ep(BASE + 3)])
    child = subprocess.Popen([sys.executable, os.path.abspath(__file__), "--echo", kind],
                             stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "ready"
        got = threading.Event()
        last = {}

        def on_state(s):
            last["seq"] = s.seq
            last["t"] = time.perf_counter()
            got.set()
        bus.subscribe_states(on_state, sysids=[2])
        p = bus.publisher(1)
        warm(bus, p, got)
        time.sleep(0.05)
        rtt = []
        for k in range(1, n + 1):
            s = sample(k)
            got.clear()
            t0 = time.perf_counter()
            p.put(s)
            while True:
                if not got.wait(2.0):
                    raise SystemExit(f"bench: echo of {k} lost")
                if last["seq"] == k:
                    break
                got.clear()
            rtt.append((last["t"] - t0) * 1e6)
        p.put(sample(0).replace(seq=0xFFFFFFFF))
        return rtt
    finally:
        child.wait(10)
        bus.close()
        if router:
            router.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=2000, help="latency samples")
    ap.add_argument("--burst", type=int, default=20000, help="throughput burst size")
    ap.add_argument("--no-echo", action="store_true", help="skip the two-process round trip")
    ap.add_argument("--echo", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.echo:
        echo_main(a.echo)
        return
    print(f"python {sys.version.split()[0]}, {os.cpu_count()} cpus, "
          f"load {os.getloadavg()[0]:.2f}")
    codec()
    for kind in ("peer", "router"):
        for express in (True, False):
            lat = one_way(kind, a.n, express)
            print(f"{kind:6s} express={express!s:5s} one-way   {fmt(lat)}")
        for express in (True, False):
            put_rate, rate = throughput(kind, a.burst, express)
            print(f"{kind:6s} express={express!s:5s} throughput {rate:9.0f} states/s received "
                  f"(put {put_rate:9.0f}/s)")
        if not a.no_echo:
            rtt = round_trip(kind, a.n)
            print(f"{kind:6s} two processes round trip {fmt(rtt)}")


if __name__ == "__main__":
    main()

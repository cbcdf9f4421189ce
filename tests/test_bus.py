"""The zenoh swarm bus (protocol/bus.py): schema, peers, routers, lockstep barrier.

Every session binds to 127.0.0.1, on ports 7460-7499 (one block per test), with
multicast scouting disabled. Sessions are closed by fixtures/context managers; the
last tests check that ports are released and that no threads pile up.
"""

from __future__ import annotations

import itertools
import math
import os
import shutil
import socket
import struct
import subprocess
import threading
import time
import zlib
from pathlib import Path

import pytest
import zenoh

from protocol.bus import (STATE_SIZE, BusClosedError, BusConfigError, BusTimeoutError,
                          MissedSampleError, SchemaError, StateCache, SwarmBus, SwarmRouter,
                          VehicleState, decode_state, encode_state, formation_key,
                          make_config, parse_state_key, state_key, state_key_expr)
from protocol.modes import FlightMode

pytestmark = pytest.mark.timeout(60)

DOCS = Path(__file__).resolve().parents[1] / "docs"
_ports = itertools.count(7460)


def port() -> int:
    p = next(_ports)
    assert p <= 7499, "test_bus.py ran out of its port block 7460-7499"
    return p


def ep(p: int, proto: str = "tcp") -> str:
    return f"{proto}/127.0.0.1:{p}"


def state(sysid=1, t=0, seq=0, **kw) -> VehicleState:
    kw.setdefault("p", (0.1 * sysid, -2.5, 1.0 + t * 1e-6))
    return VehicleState(sysid=sysid, time_usec=t, seq=seq, **kw)


@pytest.fixture
def closing():
    """Collects buses/routers and closes them (in reverse) whatever happens."""
    objs = []
    yield objs.append
    for o in reversed(objs):
        o.close()


def sync(pub, caches, sysid, timeout=5.0):
    """Publish probe states (time_usec=0) until every cache has seen one: the bus
    keeps no history, so this is how a stream starts without losing its head."""
    deadline = time.monotonic() + timeout
    while True:
        pub.put(state(sysid, 0))
        try:
            for c in caches:
                c.wait_for_vehicles([sysid], timeout=0.05)
            return
        except BusTimeoutError:
            if time.monotonic() > deadline:
                raise


# --- schema ----------------------------------------------------------------------

def test_round_trip_every_field():
    s = VehicleState(sysid=255, time_usec=2**64 - 1, p=[1.5, -2.25, 3e3], v=(0.1, 0.2, -0.3),
                     euler=(0.01, -0.02, math.pi), mode=FlightMode.OFFBOARD.custom_mode,
                     armed=True, role="second", seq=2**32 - 1)
    b = s.encode()
    assert isinstance(b, bytes) and len(b) == STATE_SIZE == 98
    assert b[:3] == b"QS\x01"
    assert VehicleState.decode(b) == s == decode_state(bytearray(b)) == decode_state(memoryview(b))
    assert s.p == (1.5, -2.25, 3000.0) and type(s.p) is tuple
    for role in ("leader", "first", "second", "ordinary", "none"):
        assert decode_state(encode_state(s.replace(role=role, armed=False))).role == role
    d = decode_state(encode_state(s.replace(armed=False)))
    assert d.armed is False and FlightMode.from_custom_mode(d.mode) is FlightMode.OFFBOARD
    # floats go through exactly (f64)
    x = state(p=(0.1, 1 / 3, -1e-300))
    assert decode_state(x.encode()).p == x.p


def test_layout_is_explicit():
    s = state(sysid=7, t=123456, seq=9, role="leader", armed=True, mode=6 << 16)
    b = s.encode()
    magic, ver, flags, sysid, role, seq, t, mode = struct.unpack_from("<2sBBBBIQI", b)
    assert (magic, ver, flags, sysid, role, seq, t, mode) == (b"QS", 1, 1, 7, 1, 9, 123456, 6 << 16)
    assert struct.unpack_from("<9d", b, 22)[:3] == s.p
    assert struct.unpack_from("<I", b, 94)[0] == zlib.crc32(b[:94])


def _recrc(b: bytes) -> bytes:
    return b[:94] + struct.pack("<I", zlib.crc32(b[:94]))


@pytest.mark.parametrize("mangle, match", [
    (lambda b: b[:-1], "97 bytes, expected 98"),
    (lambda b: b[:10], "10 bytes"),
    (lambda b: b"", "0 bytes"),
    (lambda b: b + b"\x00", "99 bytes"),
    (lambda b: b"XX" + b[2:], "bad magic"),
    (lambda b: _recrc(b"QS\x02" + b[3:]), "schema version 2"),
    (lambda b: b"QS\x02" + b[3:40], "schema version 2"),          # a v2 of another size
    (lambda b: b[:30] + bytes([b[30] ^ 0x01]) + b[31:], "CRC mismatch"),
    (lambda b: b[:94] + b"\x00\x00\x00\x00", "CRC mismatch"),
    (lambda b: _recrc(b[:3] + b"\x02" + b[4:]), "unknown flag bits"),
    (lambda b: _recrc(b[:4] + b"\x00" + b[5:]), "sysid 0"),
    (lambda b: _recrc(b[:5] + b"\x09" + b[6:]), "unknown role code 9"),
    (lambda b: _recrc(b[:22] + struct.pack("<d", math.nan) + b[30:]), "non-finite"),
    (lambda b: _recrc(b[:86] + struct.pack("<d", -math.inf) + b[94:]), "non-finite"),
])
def test_decode_rejects(mangle, match):
    b = state(sysid=3, t=5000, role="first").encode()
    with pytest.raises(SchemaError, match=match):
        decode_state(mangle(b))


def test_decode_rejects_non_bytes_and_random_junk():
    with pytest.raises(SchemaError, match="must be bytes"):
        decode_state(12345)
    rng = __import__("random").Random(1)
    good = state().encode()
    for _ in range(2000):   # random bit flips anywhere are all caught (CRC), never crash
        b = bytearray(good)
        for _ in range(rng.randint(1, 4)):
            b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
        if bytes(b) != good:
            with pytest.raises(SchemaError):
                decode_state(bytes(b))


@pytest.mark.parametrize("kw, match", [
    (dict(sysid=0), "sysid=0 out of range 1..255"),
    (dict(sysid=256), "sysid"),
    (dict(sysid=True), "sysid must be an int"),
    (dict(sysid=1.0), "sysid must be an int"),
    (dict(t=-1), "time_usec=-1"),
    (dict(p=(0, 0)), "p must have 3 components"),
    (dict(p="abc"), "p must be 3 numbers"),
    (dict(v=(0, math.nan, 0)), "v has a non-finite"),
    (dict(euler=(math.inf, 0, 0)), "euler has a non-finite"),
    (dict(role="wingman"), "role must be one of"),
    (dict(mode=-1), "mode=-1"),
    (dict(seq=2**32), "seq"),
])
def test_constructor_validates(kw, match):
    with pytest.raises(ValueError, match=match):
        state(**kw)


def test_numpy_inputs_accepted():
    np = pytest.importorskip("numpy")
    s = VehicleState(np.int64(4), np.uint64(10), np.array([1.0, 2.0, 3.0]), mode=np.uint32(5))
    assert s.sysid == 4 and type(s.sysid) is int and s.p == (1.0, 2.0, 3.0)
    assert decode_state(s.encode()) == s


def test_key_space():
    assert state_key("alpha", 3) == "qball/alpha/v1/vehicle/3/state"
    assert state_key_expr("alpha") == "qball/alpha/v1/vehicle/*/state"
    assert formation_key("alpha", "triangle") == "qball/alpha/v1/formation/triangle"
    assert parse_state_key("qball/alpha/v1/vehicle/42/state", "alpha") == 42
    assert zenoh.KeyExpr(state_key_expr("alpha")).includes(state_key("alpha", 255))
    for bad in ("qball/alpha/v2/vehicle/4/state", "qball/alpha/v1/vehicle/04/state",
                "qball/alpha/v1/vehicle/x/state", "qball/alpha/v1/vehicle/256/state",
                "qball/alpha/v1/vehicle/4/cmd", "qball/alpha/v1/vehicle/4"):
        with pytest.raises(SchemaError):
            parse_state_key(bad)
    with pytest.raises(SchemaError, match="swarm 'beta'"):
        parse_state_key("qball/beta/v1/vehicle/4/state", "alpha")
    for swarm in ("", "a/b", "a*", "$x", "x" * 65):
        with pytest.raises(BusConfigError, match="invalid swarm name"):
            state_key(swarm, 1)
    with pytest.raises(BusConfigError, match="invalid sysid"):
        state_key("alpha", 0)


def test_config_validation():
    with pytest.raises(BusConfigError, match="client mode needs at least one connect"):
        make_config("client")
    with pytest.raises(BusConfigError, match="does not listen"):
        make_config("client", listen=[ep(7447)], connect=[ep(7447)])
    with pytest.raises(BusConfigError, match="router mode needs at least one listen"):
        make_config("router")
    with pytest.raises(BusConfigError, match="invalid zenoh mode"):
        make_config("broker")
    with pytest.raises(BusConfigError, match="invalid connect endpoint '127.0.0.1:7447'"):
        make_config("peer", connect=["127.0.0.1:7447"])
    with pytest.raises(BusConfigError, match="not found"):
        make_config(config="/nonexistent/zenoh.json5")
    cfg = make_config("peer", connect=[ep(7447)])
    get = lambda k: __import__("json").loads(cfg.get_json(k))  # noqa: E731
    assert get("mode") == "peer" and get("scouting/multicast/enabled") is False
    assert get("listen/endpoints") == ["tcp/127.0.0.1:0"]      # loopback default for peers
    assert get("connect/endpoints") == [ep(7447)]


def test_doc_configs_load():
    for name, mode in (("zenoh-router.json5", "router"), ("zenoh-client.json5", "client")):
        c = zenoh.Config.from_file(str(DOCS / name))     # unknown keys would raise here
        assert c.get_json("mode") == f'"{mode}"'
        assert c.get_json("scouting/multicast/enabled") == "false"
        assert c.get_json("transport/link/tls/enable_mtls") == "true"


# --- peers on loopback ---------------------------------------------------------------

def test_two_peers_and_a_second_viewer(closing):
    p = port()
    gcs = SwarmBus("alpha", listen=[ep(p)]); closing(gcs)
    veh = SwarmBus("alpha", connect=[ep(p)]); closing(veh)          # listens on 127.0.0.1:0
    viewer = SwarmBus("alpha", connect=[ep(p)], listen=[ep(port())]); closing(viewer)
    seen1, seen2 = [], []
    gcs.subscribe_states(seen1.append)
    viewer.subscribe_states(seen2.append)
    c1, c2 = gcs.state_cache(), viewer.state_cache()
    pub = veh.publisher(2)
    sync(pub, [c1, c2], 2)
    # the vehicle found the viewer through gossip (no multicast) and talks to it directly
    veh.wait_connected(peers=2, timeout=5)
    sent = [state(2, t=5000 * k, seq=k, role="first", v=(k, 0, 0)) for k in range(1, 301)]
    for s in sent:
        pub.put(s)
    c1.wait_for_time([2], sent[-1].time_usec, timeout=5)
    c2.wait_for_time([2], sent[-1].time_usec, timeout=5)
    # the callbacks are other subscriptions, on their own zenoh threads: let them finish
    deadline = time.monotonic() + 5
    while not (seen1 and seen2 and seen1[-1] == seen2[-1] == sent[-1]):
        assert time.monotonic() < deadline, (len(seen1), len(seen2))
        time.sleep(0.005)
    got1 = [s for s in seen1 if s.time_usec > 0]
    got2 = [s for s in seen2 if s.time_usec > 0]
    assert got1 == sent                 # everything, in order (reliable, congestion block)
    assert got2 == got1                 # the second viewer sees what the first sees
    assert c1.get(2) == c2.get(2) == sent[-1]
    assert c1.drops == c2.drops == {}
    assert gcs.mode == "peer" and veh.peers() and not veh.routers()


def test_swarms_are_isolated_and_sysid_filter(closing):
    p = port()
    a = SwarmBus("alpha", listen=[ep(p)]); closing(a)
    a_beta = SwarmBus("beta", connect=[ep(p)]); closing(a_beta)
    b_alpha = SwarmBus("alpha", connect=[ep(p)]); closing(b_alpha)
    b_beta = SwarmBus("beta", connect=[ep(p)]); closing(b_beta)
    alpha_cache, only3, beta_cache = a.state_cache(), a.state_cache(sysids=[3]), a_beta.state_cache()
    sync(b_beta.publisher(1), [beta_cache], 1)         # beta's sysid 1 flows ...
    pub3, pub4 = b_alpha.publisher(3), b_alpha.publisher(4)
    sync(pub4, [alpha_cache], 4)
    sync(pub3, [alpha_cache, only3], 3)
    pub4.put(state(4, 20))
    alpha_cache.wait_for_time([4], 20, timeout=5)
    assert alpha_cache.sysids() == [3, 4]               # ... but never into alpha
    assert only3.sysids() == [3] and beta_cache.sysids() == [1]
    assert alpha_cache.drops == {}                      # filtered by key, not dropped
    with pytest.raises(ValueError, match="sysid 4 put on the publisher of sysid 3"):
        pub3.put(state(4, 30))


def test_hostile_samples_are_counted_and_dropped(closing):
    p = port()
    gcs = SwarmBus("alpha", listen=[ep(p)]); closing(gcs)
    cache = gcs.state_cache()
    boom = []

    def bad_callback(s):
        boom.append(s)
        raise RuntimeError("viewer bug")
    sub = gcs.subscribe_states(bad_callback)
    cfg = make_config("peer", connect=[ep(p)], listen=[])
    raw = zenoh.open(cfg)                      # a hostile publisher, raw zenoh
    closing(raw)
    good = state(5, 1000).encode()
    k5 = state_key("alpha", 5)
    deadline = time.monotonic() + 5
    while 5 not in cache.sysids():             # wait until the subscription is known
        raw.put(k5, good)
        time.sleep(0.01)
        assert time.monotonic() < deadline
    n_good = cache.counts()[5]
    hostile = [
        (k5, b""), (k5, b"\x00" * 98), (k5, good[:50]), (k5, b"QS\x07" + good[3:]),
        (k5, good[:-1] + bytes([good[-1] ^ 0xFF])), (k5, os.urandom(5000)),
        (k5, _recrc(good[:22] + struct.pack("<d", math.nan) + good[30:])),
        (state_key("alpha", 6), good),                              # sysid 5 on key 6
        ("qball/alpha/v1/vehicle/abc/state", good), ("qball/alpha/v1/vehicle/007/state", good),
    ]
    for k, payload in hostile:
        raw.put(k, payload)
    raw.delete(k5)
    raw.put(k5, state(5, 2000).encode())                          # still alive after all that
    cache.wait_for_time([5], 2000, timeout=5)
    d = cache.drops
    assert d == {"malformed": 7, "sysid_mismatch": 1, "bad_key": 2, "not_put": 1}, d
    assert cache.drops_by_sysid == {5: 8, 6: 1}
    assert cache.counts()[5] == n_good + 1
    assert "DELETE" in cache.stats.last_error
    n_valid = cache.counts()[5]
    deadline = time.monotonic() + 5
    while sub.stats.dropped.get("callback_error", 0) < n_valid:   # its own zenoh callback
        time.sleep(0.01)
        assert time.monotonic() < deadline
    st = sub.stats
    assert st.accepted == 0 and len(boom) == n_valid and st.dropped["malformed"] == 7


# --- through routers -----------------------------------------------------------------

def test_two_sessions_bridged_by_a_router(closing):
    rp = port()
    router = SwarmRouter(listen=[ep(rp)]); closing(router)
    # A: a peer that does not listen (nobody can reach it but through the router)
    a = SwarmBus("alpha", mode="peer", listen=[], connect=[ep(rp)]); closing(a)
    # B: a client of the router
    b = SwarmBus("alpha", mode="client", connect=[ep(rp)]); closing(b)
    cache = b.state_cache()
    a.wait_connected(routers=1)
    b.wait_connected(routers=1)
    assert a.peers() == [] and b.peers() == [] and a.routers() == b.routers() == [router.zid]
    pub = a.publisher(1, auto_seq=True)
    pub.wait_for_subscribers(timeout=5)
    sync(pub, [cache], 1)
    for k in range(1, 51):
        pub.put(state(1, k * 5000))
    cache.wait_for_time([1], 50 * 5000, timeout=5)
    assert cache.counts()[1] >= 51 and cache.seq_gaps() == {} and cache.drops == {}
    assert b.mode == "client"


def _openssl(tmp: Path, *args: str) -> None:
    subprocess.run(["openssl", *args], cwd=tmp, check=True, capture_output=True, timeout=30)


def _make_pki(tmp: Path) -> dict[str, Path]:
    """A swarm CA and certificates for two routers and one client (EC P-256)."""
    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    _openssl(tmp, "req", "-x509", *ec, "-keyout", "ca.key", "-out", "ca.pem", "-days", "2",
             "-subj", "/CN=qball-test-ca")
    (tmp / "ext.cnf").write_text(
        "subjectAltName=IP:127.0.0.1,DNS:localhost\nbasicConstraints=CA:FALSE\n"
        "keyUsage=digitalSignature\nextendedKeyUsage=serverAuth,clientAuth\n")
    for name in ("hub", "spoke", "client"):
        _openssl(tmp, "req", *ec, "-keyout", f"{name}.key", "-out", f"{name}.csr",
                 "-subj", f"/CN={name}")
        _openssl(tmp, "x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key",
                 "-CAcreateserial", "-out", f"{name}.pem", "-days", "2", "-extfile", "ext.cnf")
    _openssl(tmp, "req", "-x509", *ec, "-keyout", "rogue.key", "-out", "rogue.pem", "-days",
             "2", "-subj", "/CN=rogue")
    return {n: tmp / n for n in ("ca.pem", "hub.pem", "hub.key", "spoke.pem", "spoke.key",
                                 "client.pem", "client.key", "rogue.pem", "rogue.key")}


def _doc_config(name: str, cert: Path, key: Path, ca: Path) -> zenoh.Config:
    c = zenoh.Config.from_file(str(DOCS / name))
    tls = {"root_ca_certificate": str(ca), "connect_certificate": str(cert),
           "connect_private_key": str(key)}
    if name == "zenoh-router.json5":
        tls |= {"listen_certificate": str(cert), "listen_private_key": str(key)}
    for k, v in tls.items():
        c.insert_json5(f"transport/link/tls/{k}", f'"{v}"')
    return c


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl not installed")
def test_two_routers_over_mutual_tls(closing, tmp_path):
    """The multi-machine topology in miniature, from the docs' configuration files:
    client A --TLS--> hub router <--mTLS-- spoke router <--tcp-- client B."""
    pki = _make_pki(tmp_path)
    hub_local, hub_tls, spoke_local = port(), port(), port()
    hub = SwarmRouter(listen=[ep(hub_local), ep(hub_tls, "tls")],
                      config=_doc_config("zenoh-router.json5", pki["hub.pem"], pki["hub.key"],
                                         pki["ca.pem"]))
    closing(hub)
    spoke = SwarmRouter(listen=[ep(spoke_local)], connect=[ep(hub_tls, "tls")],
                        config=_doc_config("zenoh-router.json5", pki["spoke.pem"],
                                           pki["spoke.key"], pki["ca.pem"]))
    closing(spoke)
    spoke.wait_connected(routers=1, timeout=10)
    a = SwarmBus("alpha", connect=[ep(hub_tls, "tls")],
                 config=_doc_config("zenoh-client.json5", pki["client.pem"], pki["client.key"],
                                    pki["ca.pem"]))
    closing(a)
    assert a.mode == "client"
    b = SwarmBus("alpha", mode="client", connect=[ep(spoke_local)]); closing(b)
    cache = b.state_cache()
    pub = a.publisher(9)
    sync(pub, [cache], 9, timeout=10)
    for k in range(1, 21):
        pub.put(state(9, k, role="leader"))
    assert cache.wait_for_time([9], 20, timeout=5)[9].role == "leader"
    assert a.routers() == [hub.zid] and b.routers() == [spoke.zid]
    # refused: a client whose certificate the swarm CA did not sign (mutual TLS), and
    # one that cannot verify the hub; both with an error naming the endpoint
    for cert, key, ca in (("rogue.pem", "rogue.key", "ca.pem"),
                          ("client.pem", "client.key", "rogue.pem")):
        cfg = _doc_config("zenoh-client.json5", pki[cert], pki[key], pki[ca])
        cfg.insert_json5("connect/timeout_ms", "400")
        with pytest.raises(BusConfigError, match=rf"tls/127.0.0.1:{hub_tls}.*certificate"):
            SwarmBus("alpha", connect=[ep(hub_tls, "tls")], config=cfg)


def test_client_without_router_fails_clearly():
    p = port()
    with pytest.raises(BusConfigError, match=rf"cannot open.*tcp/127.0.0.1:{p}.*Unable to connect"):
        SwarmBus("alpha", mode="client", connect=[ep(p)])


# --- the lockstep barrier ---------------------------------------------------------------

def _local_cache(history=256) -> StateCache:
    """A detached StateCache fed by hand: the barrier's logic without a session."""
    return StateCache(None, history=history)


def test_wait_for_time_is_an_exact_barrier():
    c = _local_cache(history=4)
    for sysid in (1, 2, 3):
        c.feed(state(sysid, 1000))
    c.feed(state(1, 2000)), c.feed(state(2, 2000))
    # 1000: all three there, even though 1 and 2 have moved on (history)
    r = c.wait_for_time([3, 1, 2], 1000, timeout=0.1)
    assert list(r) == [1, 2, 3] and all(s.time_usec == 1000 for s in r.values())
    # 2000: 3 is missing -> timeout naming it and where it is
    t0 = time.monotonic()
    with pytest.raises(BusTimeoutError, match=r"time_usec=2000 from sysid\(s\) \[3\].*"
                                              r"3: latest time_usec=1000"):
        c.wait_for_time([1, 2, 3], 2000, timeout=0.15)
    assert 0.14 < time.monotonic() - t0 < 2.0
    with pytest.raises(BusTimeoutError, match="7: never heard"):
        c.wait_for_time([1, 7], 1000, timeout=0.05)
    # a vehicle that skipped the time fails at once, not after the timeout
    c.feed(state(3, 3000))
    t0 = time.monotonic()
    with pytest.raises(MissedSampleError, match="sysid 3 has no state at time_usec=2000"):
        c.wait_for_time([1, 2, 3], 2000, timeout=5)
    assert time.monotonic() - t0 < 1.0
    # evicted from the history: also a MissedSampleError
    for t in range(4000, 9000, 1000):
        c.feed(state(1, t))
    with pytest.raises(MissedSampleError, match="last 4 states"):
        c.wait_for_time([1], 1000, timeout=5)
    assert c.at(1, 8000).time_usec == 8000 and c.at(1, 1000) is None
    with pytest.raises(ValueError, match="timeout"):
        c.wait_for_time([1], 8000, timeout=0)
    with pytest.raises(ValueError, match="at least one sysid"):
        c.wait_for_time([], 8000, timeout=1)


def test_wait_for_time_wakes_on_arrival_from_another_thread():
    c = _local_cache()
    out = {}

    def supervisor():
        for k in range(1, 51):
            out[k] = c.wait_for_time([1, 2], k * 5000, timeout=5)

    th = threading.Thread(target=supervisor)
    th.start()
    for k in range(1, 51):          # vehicles answer in either order, with jitter
        for sysid in ((1, 2) if k % 2 else (2, 1)):
            c.feed(state(sysid, k * 5000, seq=k))
        if k % 10 == 0:
            time.sleep(0.005)
    th.join(5)
    assert not th.is_alive()
    assert [sorted(v) for v in out.values()] == [[1, 2]] * 50
    assert all(v[1].time_usec == k * 5000 for k, v in out.items())


def test_lockstep_over_the_bus(closing):
    """A supervisor loop over two vehicle sessions: each tick waits for both states
    of that tick, then 'commands' the next; deterministic, no sleeps."""
    p = port()
    gcs = SwarmBus("ls", listen=[ep(p)]); closing(gcs)
    vehicles = [SwarmBus("ls", connect=[ep(p)]) for _ in range(2)]
    for v in vehicles:
        closing(v)
    cache = gcs.state_cache()
    pubs = [v.publisher(i + 1) for i, v in enumerate(vehicles)]
    for i, pub in enumerate(pubs):
        sync(pub, [cache], i + 1)
    log = []
    for k in range(1, 101):
        t = k * 5000
        for i, pub in enumerate(pubs):
            pub.put(state(i + 1, t, seq=k, p=(k * 0.01 * (i + 1), 0, 1)))
        states = cache.wait_for_time([1, 2], t, timeout=5)
        log.append(round(states[1].p[0] + states[2].p[0], 9))
    assert log == [round(k * 0.03, 9) for k in range(1, 101)]
    with pytest.raises(BusTimeoutError):
        cache.wait_for_time([1, 2], 101 * 5000, timeout=0.1)


# --- lifecycle ---------------------------------------------------------------------------

def test_close_is_idempotent_and_final(closing):
    p = port()
    bus = SwarmBus("alpha", listen=[ep(p)])
    pub = bus.publisher(1)
    cache = bus.state_cache()
    waiter_error = []

    def waiter():
        try:
            cache.wait_for_time([1], 99, timeout=10)
        except Exception as e:
            waiter_error.append(e)
    th = threading.Thread(target=waiter)
    th.start()
    time.sleep(0.05)
    bus.close()
    bus.close()
    th.join(5)
    assert isinstance(waiter_error[0], BusClosedError)   # a waiter is released at once
    with pytest.raises(BusClosedError):
        pub.put(state(1))
    with pytest.raises(BusClosedError):
        bus.publisher(2)
    assert bus.closed
    # the port is free again at once
    again = SwarmBus("alpha", listen=[ep(p)])
    again.close()
    with pytest.raises(BusConfigError, match=rf"tcp/127.0.0.1:{p}.*Address already in use"):
        with SwarmBus("alpha", listen=[ep(p)]):
            SwarmBus("alpha", listen=[ep(p)])


def _threads() -> int:
    return len(os.listdir("/proc/self/task"))


def test_no_leaked_threads_or_ports():
    p = port()
    with SwarmBus("alpha", listen=[ep(p)]):      # warm zenoh's shared runtime up
        pass
    before = _threads()
    for _ in range(5):
        with SwarmBus("alpha", listen=[ep(p)]) as a, SwarmBus("alpha", connect=[ep(p)]) as b:
            c = a.state_cache()
            sync(b.publisher(1), [c], 1)
    time.sleep(0.1)
    assert _threads() <= before + 2, (before, _threads())
    s = socket.socket()
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)     # as zenoh does
    s.bind(("127.0.0.1", p))
    s.close()
    out = subprocess.run(["ss", "-Htanp"], capture_output=True, text=True).stdout \
        if shutil.which("ss") else ""
    assert f"127.0.0.1:{p} " not in "\n".join(
        l for l in out.splitlines() if f"pid={os.getpid()}," in l)

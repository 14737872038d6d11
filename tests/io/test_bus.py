"""The bus seam: one contract run on MemoryBus and on real Zenoh sessions on 127.0.0.1.

Zenoh topology as the station uses it: a router (the station) and two clients (workers).
Multicast and gossip scouting are off in every session. Every wait has a timeout.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import zenoh

from station import messages as m
from station.config import ZenohSettings
from station.errors import MessageError
from station.io.bus import (
    MAX_COUNTED_KEYS,
    Bus,
    BusError,
    MemoryBus,
    ZenohBus,
    zenoh_config,
    zenoh_config_dict,
)
from station.io.security import MAX_MESSAGE_BYTES
from station.messages import MAX_PAYLOAD_BYTES

ROOT = Path(__file__).resolve().parents[2]
FLEET = "t"
TIMEOUT_S = 5.0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_for(predicate: Callable[[], bool], timeout_s: float = TIMEOUT_S) -> bool:
    """Poll ``predicate`` until true or the deadline; returns its last value."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            return predicate()
        time.sleep(0.002)
    return True


def state_payload(drone: str, seq: int) -> bytes:
    return m.encode(
        m.State(
            seq=seq,
            stamp_ns=seq,
            drone=drone,
            pos_m=(0.0, 0.0, float(seq)),
            vel_mps=(0.0, 0.0, 0.0),
            yaw_rad=0.0,
        )
    )


def publish_until(bus: Bus, key: str, payload: bytes, arrived: threading.Event) -> None:
    """Publish until the first copy arrives: subscriptions take a moment to propagate."""
    deadline = time.monotonic() + TIMEOUT_S
    while True:
        bus.publish(key, payload)
        if arrived.wait(0.02):
            return
        if time.monotonic() > deadline:
            raise AssertionError(f"nothing arrived on {key} within {TIMEOUT_S} s")


@pytest.fixture
def router_settings() -> ZenohSettings:
    return ZenohSettings(mode="router", listen=[f"tcp/127.0.0.1:{free_port()}"])


@pytest.fixture(params=["memory", "zenoh"])
def trio(request: pytest.FixtureRequest) -> Iterator[tuple[Bus, Bus, Bus]]:
    """(station, worker a, worker b)."""
    if request.param == "memory":
        with MemoryBus() as bus:
            yield bus, bus, bus
        return
    settings = ZenohSettings(mode="router", listen=[f"tcp/127.0.0.1:{free_port()}"])
    with ZenohBus(settings) as station:
        with ZenohBus(settings.client_of()) as a, ZenohBus(settings.client_of()) as b:
            yield station, a, b


# --- configuration ----------------------------------------------------------------------------


def test_zenoh_config_has_scouting_off_and_fast_lease() -> None:
    s = ZenohSettings(mode="router", listen=["tcp/127.0.0.1:7447"], lease_ms=800)
    d = zenoh_config_dict(s)
    assert d["scouting"] == {"multicast": {"enabled": False}, "gossip": {"enabled": False}}
    assert d["connect"]["retry"]["period_init_ms"] == 200
    conf = zenoh_config(s)

    def get(key: str) -> object:  # get_json returns JSON text
        return json.loads(conf.get_json(key))

    assert get("scouting/multicast/enabled") is False
    assert get("scouting/gossip/enabled") is False
    assert get("transport/link/tx/lease") == 800
    assert get("listen/endpoints") == ["tcp/127.0.0.1:7447"]
    assert get("mode") == "router"


def test_client_of_router() -> None:
    s = ZenohSettings()
    assert s.mode == "router" and s.listen == ["tcp/127.0.0.1:7447"]
    c = s.client_of()
    assert (c.mode, c.listen, c.connect) == ("client", [], ["tcp/127.0.0.1:7447"])


@pytest.mark.parametrize(
    "kw",
    [
        {"mode": "client", "listen": [], "connect": []},
        {"mode": "client", "listen": ["tcp/127.0.0.1:1"], "connect": ["tcp/127.0.0.1:2"]},
        {"listen": ["127.0.0.1:7447"]},
        {"connect": ["carrier-pigeon/127.0.0.1:1"]},
        {"lease_ms": 10},
        {"mode": "broker"},
        {"multicast": True},
    ],
)
def test_bad_settings_rejected(kw: dict[str, object]) -> None:
    with pytest.raises(ValueError):
        ZenohSettings(**kw)  # type: ignore[arg-type]


def test_client_without_router_fails_with_bus_error() -> None:
    s = ZenohSettings(
        mode="client", listen=[], connect=[f"tcp/127.0.0.1:{free_port()}"], connect_timeout_ms=300
    )
    t0 = time.monotonic()
    with pytest.raises(BusError, match="cannot open"):
        ZenohBus(s)
    assert time.monotonic() - t0 < 3.0


# --- the contract, on both adapters -----------------------------------------------------------


def test_pubsub_both_ways(trio: tuple[Bus, Bus, Bus]) -> None:
    station, a, b = trio
    at_station: list[tuple[str, bytes]] = []
    at_b: list[tuple[str, bytes]] = []
    at_a: list[tuple[str, bytes]] = []
    ev_station, ev_b, ev_a = threading.Event(), threading.Event(), threading.Event()

    def rec(store: list[tuple[str, bytes]], ev: threading.Event) -> Callable[[str, bytes], None]:
        def cb(key: str, payload: bytes) -> None:
            store.append((key, payload))
            ev.set()

        return cb

    station.subscribe(m.state_key(FLEET, "*"), rec(at_station, ev_station))
    b.subscribe(m.state_key(FLEET, "cf1"), rec(at_b, ev_b))
    a.subscribe(m.setpoint_key(FLEET, "cf1"), rec(at_a, ev_a))

    payload = state_payload("cf1", 1)
    a.prepare([m.state_key(FLEET, "cf1")])  # declared ahead: the publish takes that publisher
    publish_until(a, m.state_key(FLEET, "cf1"), payload, ev_b)  # worker -> worker, via router
    assert ev_station.wait(TIMEOUT_S)  # worker -> station
    assert at_b[0] == ("swarm/t/cf1/state", payload)
    assert at_station[0] == ("swarm/t/cf1/state", payload)

    sp = b"setpoint-bytes"
    publish_until(station, m.setpoint_key(FLEET, "cf1"), sp, ev_a)  # station -> worker
    assert at_a[0] == ("swarm/t/cf1/setpoint", sp)


def test_has_subscribers_follows_the_subscriptions(trio: tuple[Bus, Bus, Bus]) -> None:
    station, a, _ = trio
    key = "swarm/f/@station/echo"
    assert not station.has_subscribers(key)
    handle = a.subscribe("swarm/f/@station/**", lambda k, p: None)
    assert wait_for(lambda: station.has_subscribers(key), 5.0)  # the subscription is known
    handle.undeclare()
    assert wait_for(lambda: not station.has_subscribers(key), 5.0)  # and gone


def test_latest_keeps_newest_per_key(trio: tuple[Bus, Bus, Bus]) -> None:
    station, a, b = trio
    seen: list[bytes] = []
    arrived = threading.Event()

    def on_state(key: str, payload: bytes) -> None:
        seen.append(payload)
        arrived.set()

    station.subscribe(m.state_key(FLEET, "*"), on_state)
    for worker, fence in ((a, b"fence-a"), (b, b"fence-b")):
        arrived.clear()
        publish_until(worker, m.state_key(FLEET, "cf0"), b"ready?", arrived)
        # Copies of "ready?" may still be in flight: one publisher's messages arrive in order,
        # so once the fence is in, none is left to land in the subscription declared below.
        worker.publish(m.state_key(FLEET, "cf0"), fence)
        assert wait_for(lambda f=fence: f in seen)  # type: ignore[misc]

    latest = station.subscribe_latest(m.state_key(FLEET, "*"))  # routes are up: nothing lost
    for seq in range(50):
        a.publish(m.state_key(FLEET, "cf1"), state_payload("cf1", seq))
        b.publish(m.state_key(FLEET, "cf2"), state_payload("cf2", 1000 + seq))
    assert wait_for(lambda: latest.received >= 100)

    got = latest.take()
    assert set(got) == {"swarm/t/cf1/state", "swarm/t/cf2/state"}
    assert m.decode(m.State, got["swarm/t/cf1/state"]).seq == 49
    assert m.decode(m.State, got["swarm/t/cf2/state"]).seq == 1049
    assert latest.take() == {}  # since the last take: nothing new
    assert latest.received == 100
    latest.undeclare()


def test_wildcards_do_not_match_verbatim_chunks(trio: tuple[Bus, Bus, Bus]) -> None:
    station, a, _ = trio
    wide = station.subscribe_latest(f"swarm/{FLEET}/**")
    command = threading.Event()
    station.subscribe(m.command_key(FLEET), lambda k, p: command.set())
    publish_until(a, m.command_key(FLEET), b"cmd", command)
    a.publish(m.state_key(FLEET, "cf1"), b"s")
    assert wait_for(lambda: wide.received >= 1)
    assert "swarm/t/@command" not in wide.take()


def test_liveliness_history_and_undeclare(trio: tuple[Bus, Bus, Bus]) -> None:
    station, a, b = trio
    token_a = a.declare_token(m.worker_alive_key(FLEET, "wa"))
    events: list[tuple[str, bool]] = []
    alive_a = threading.Event()
    dead_a = threading.Event()
    alive_b = threading.Event()

    def on_change(key: str, alive: bool) -> None:
        events.append((key, alive))
        if key.endswith("/wa"):
            (alive_a if alive else dead_a).set()
        elif key.endswith("/wb") and alive:
            alive_b.set()

    # Declared after token_a exists: history must report it.
    station.watch_liveliness(m.worker_alive_key(FLEET, "*"), on_change)
    assert alive_a.wait(TIMEOUT_S)
    token_b = b.declare_token(m.worker_alive_key(FLEET, "wb"))
    assert alive_b.wait(TIMEOUT_S)
    token_a.undeclare()
    assert dead_a.wait(TIMEOUT_S)
    assert ("swarm/t/@alive/wb", False) not in events
    token_b.undeclare()


def test_malformed_payload_does_not_break_subscription(
    trio: tuple[Bus, Bus, Bus], caplog: pytest.LogCaptureFixture
) -> None:
    station, a, _ = trio
    good: list[m.State] = []
    arrived = threading.Event()

    def on_state(key: str, payload: bytes) -> None:
        good.append(m.decode(m.State, payload))  # raises MessageError on garbage
        arrived.set()

    station.subscribe(m.state_key(FLEET, "*"), on_state)
    key = m.state_key(FLEET, "cf1")
    publish_until(a, key, state_payload("cf1", 0), arrived)
    arrived.clear()
    errors0 = station.callback_errors  # type: ignore[attr-defined]
    for junk in (b"", b"{", b"\x00\xff", b'{"v":9}', b"[]"):
        a.publish(key, junk)
    a.publish(key, state_payload("cf1", 7))
    assert wait_for(lambda: any(s.seq == 7 for s in good))
    assert station.callback_errors - errors0 == 5  # type: ignore[attr-defined]
    assert any("bus callback" in r.message for r in caplog.records)
    assert any(isinstance(r.exc_info[1], MessageError) for r in caplog.records if r.exc_info)


def test_oversized_payloads_are_dropped_and_counted(trio: tuple[Bus, Bus, Bus]) -> None:
    station, a, _ = trio
    got: list[bytes] = []
    arrived = threading.Event()

    def on_state(key: str, payload: bytes) -> None:
        got.append(payload)
        arrived.set()

    station.subscribe(m.state_key(FLEET, "*"), on_state)
    latest = station.subscribe_latest(m.state_key(FLEET, "*"))
    key = m.state_key(FLEET, "cf1")
    publish_until(a, key, b"first", arrived)
    for size in (MAX_PAYLOAD_BYTES + 1, 4 * MAX_MESSAGE_BYTES):  # the bus's cap, Zenoh's
        a.publish(key, b"x" * size)
    a.publish(key, b"sentinel")  # after the big ones, on the same session and key
    assert wait_for(lambda: b"sentinel" in got)
    assert all(len(p) <= MAX_PAYLOAD_BYTES for p in got)
    # the Latest's own subscription gets the sentinel on its own callback, maybe a moment
    # after the first one's (CI once read it in between): wait for it there too
    newest: dict[str, bytes] = {}
    assert wait_for(lambda: newest.update(latest.take()) or newest.get(key) == b"sentinel")
    dropped = station.oversized  # type: ignore[attr-defined]
    # one per subscription (callback and Latest) for the payload the transport let through;
    # Zenoh drops the one over MAX_MESSAGE_BYTES itself, the memory bus counts it too
    assert dropped[key] in (2, 4), dropped
    a.publish(key, b"x" * MAX_PAYLOAD_BYTES)  # at the limit: delivered
    assert wait_for(lambda: len(got[-1]) == MAX_PAYLOAD_BYTES)


def test_oversized_counts_are_bounded_in_keys() -> None:
    with MemoryBus() as bus:
        bus.subscribe("swarm/t/*/state", lambda k, p: None)
        for i in range(MAX_COUNTED_KEYS + 50):
            bus.publish(m.state_key(FLEET, f"d{i}"), b"x" * (MAX_PAYLOAD_BYTES + 1))
        counts = bus.oversized
        assert len(counts) == MAX_COUNTED_KEYS + 1 and counts["*"] == 50


def test_zenoh_config_caps_the_message_size() -> None:
    d = zenoh_config_dict(ZenohSettings())
    assert d["transport"]["link"]["rx"]["max_message_size"] == MAX_MESSAGE_BYTES
    assert json.loads(zenoh_config(ZenohSettings()).get_json("transport/link/rx/max_message_size"))


def test_bad_keys_raise_bus_error(trio: tuple[Bus, Bus, Bus]) -> None:
    station, _, _ = trio
    for bad in ("a//b", "/a", "a/", "swarm/t/*/state", "swarm/**"):
        with pytest.raises(BusError):
            station.publish(bad, b"x")
        with pytest.raises(BusError):
            station.declare_token(bad)
        with pytest.raises(BusError):
            station.prepare([m.state_key(FLEET, "cf1"), bad])
    with pytest.raises(BusError):
        station.subscribe("a//b", lambda k, p: None)
    with pytest.raises(BusError):
        station.watch_liveliness("", lambda k, alive: None)


def test_closed_bus_refuses_work(router_settings: ZenohSettings) -> None:
    for bus in (MemoryBus(), ZenohBus(router_settings)):
        bus.publish("a/b", b"x")
        bus.close()
        bus.close()  # idempotent
        with pytest.raises(BusError, match="closed"):
            bus.publish("a/b", b"x")
        with pytest.raises(BusError, match="closed"):
            bus.prepare(["a/c"])


# --- MemoryBus specifics ----------------------------------------------------------------------


def test_memory_bus_close_reports_tokens_dead_and_tokens_aggregate() -> None:
    bus = MemoryBus()
    events: list[tuple[str, bool]] = []
    bus.watch_liveliness("swarm/t/@alive/*", lambda k, alive: events.append((k, alive)))
    t1 = bus.declare_token("swarm/t/@alive/w")
    bus.declare_token("swarm/t/@alive/w")  # same key twice: one alive event, as in Zenoh
    t1.undeclare()  # the other token keeps the key alive
    assert events == [("swarm/t/@alive/w", True)]
    bus.close()
    assert events == [("swarm/t/@alive/w", True), ("swarm/t/@alive/w", False)]


# --- Zenoh specifics: a closed, killed or frozen worker ---------------------------------------


def test_closed_client_token_reported_dead_within_1s(router_settings: ZenohSettings) -> None:
    with ZenohBus(router_settings) as station:
        dead = threading.Event()
        alive = threading.Event()
        station.watch_liveliness(
            m.worker_alive_key(FLEET, "*"), lambda k, up: (alive if up else dead).set()
        )
        worker = ZenohBus(router_settings.client_of())
        worker.declare_token(m.worker_alive_key(FLEET, "w1"))
        assert alive.wait(TIMEOUT_S)
        t0 = time.monotonic()
        worker.close()
        assert dead.wait(1.0), "a closed worker's token must be reported dead within 1 s"
        print(f"\n[bench] closed client: token dead after {(time.monotonic() - t0) * 1e3:.1f} ms")


WORKER = """
import sys
from station.config import ZenohSettings
from station.io.bus import ZenohBus
settings = ZenohSettings.model_validate_json(sys.argv[1])
with ZenohBus(settings) as bus:
    bus.declare_token(sys.argv[2])
    print("ready", flush=True)
    sys.stdin.read()  # until the test closes our stdin (or kills us)
"""


def _start_worker(settings: ZenohSettings, token: str) -> subprocess.Popen[str]:
    proc = subprocess.Popen(
        [sys.executable, "-c", WORKER, settings.model_dump_json(), token],
        cwd=ROOT,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    line: list[str] = []
    reader = threading.Thread(target=lambda: line.append(proc.stdout.readline()), daemon=True)  # type: ignore[union-attr]
    reader.start()
    reader.join(TIMEOUT_S * 2)
    if not line or line[0].strip() != "ready":
        proc.kill()
        _, err = proc.communicate(timeout=TIMEOUT_S)
        raise AssertionError(f"worker did not start: {line!r} {err}")
    return proc


def _stop(proc: subprocess.Popen[str]) -> None:
    if proc.poll() is None:
        os.kill(proc.pid, signal.SIGCONT)
        proc.kill()
    proc.communicate(timeout=TIMEOUT_S)


@pytest.mark.integration
@pytest.mark.parametrize("how", ["SIGKILL", "SIGSTOP"])
def test_killed_or_frozen_worker_token_reported_dead(
    router_settings: ZenohSettings, how: str
) -> None:
    """SIGKILL: the OS closes the socket, the token is gone at once (< 1 s).
    SIGSTOP: nothing is closed; the router notices when the 1 s lease expires (< 2.5 s)."""
    token = m.worker_alive_key(FLEET, "w9")
    with ZenohBus(router_settings) as station:
        alive, dead = threading.Event(), threading.Event()
        station.watch_liveliness(token, lambda k, up: (alive if up else dead).set())
        proc = _start_worker(router_settings.client_of(), token)
        try:
            assert alive.wait(TIMEOUT_S)
            t0 = time.monotonic()
            os.kill(proc.pid, getattr(signal, how))
            limit_s = 1.0 if how == "SIGKILL" else router_settings.lease_ms / 1e3 + 1.5
            assert dead.wait(limit_s), f"{how}: token not reported dead within {limit_s} s"
            dt_ms = (time.monotonic() - t0) * 1e3
            print(f"\n[bench] {how} worker: token dead after {dt_ms:.0f} ms")
        finally:
            _stop(proc)


def test_latency_through_router_benchmark(
    router_settings: ZenohSettings, capsys: pytest.CaptureFixture[str]
) -> None:
    """Client -> router -> client, one message in flight (no queueing): prints the figures."""
    with (
        ZenohBus(router_settings) as _station,
        ZenohBus(router_settings.client_of()) as a,
        ZenohBus(router_settings.client_of()) as b,
    ):
        lat_ns: list[int] = []
        got = threading.Event()
        primed = threading.Event()

        def on_state(key: str, payload: bytes) -> None:
            msg = m.decode(m.State, payload)
            if msg.drone == "prime":  # late copies of the priming message are not timed
                primed.set()
                return
            lat_ns.append(time.perf_counter_ns() - msg.stamp_ns)
            got.set()

        b.subscribe(m.state_key(FLEET, "cf1"), on_state)
        key = m.state_key(FLEET, "cf1")
        publish_until(a, key, state_payload("prime", 0), primed)
        for seq in range(300):
            got.clear()
            payload = m.encode(
                m.State(
                    seq=seq,
                    stamp_ns=time.perf_counter_ns(),
                    drone="cf1",
                    pos_m=(0.0, 0.0, 1.0),
                    vel_mps=(0.0, 0.0, 0.0),
                    yaw_rad=0.0,
                )
            )
            a.publish(key, payload)
            assert got.wait(TIMEOUT_S)
        lat_ms = sorted(x / 1e6 for x in lat_ns)
        med = statistics.median(lat_ms)
        p99 = lat_ms[int(0.99 * (len(lat_ms) - 1))]
        with capsys.disabled():
            print(
                f"\n[bench] client->router->client latency, {len(lat_ms)} States: "
                f"median {med:.3f} ms, p99 {p99:.3f} ms, max {lat_ms[-1]:.3f} ms"
            )


def test_zenoh_version_is_1x() -> None:
    from importlib.metadata import version

    assert version("eclipse-zenoh").startswith("1.")
    assert hasattr(zenoh, "CongestionControl")


def test_latest_with_accept_keeps_the_last_good_payload() -> None:
    """Junk published after a good message on the same key must not hide it (the drone behind
    the key would look stale); the junk is kept apart so that it can be counted."""
    from station.io.bus import MemoryBus

    bus = MemoryBus()
    latest = bus.subscribe_latest("swarm/t/*/state", lambda key, p: p.startswith(b"{"))
    bus.publish("swarm/t/cf1/state", b'{"good": 1}')
    bus.publish("swarm/t/cf1/state", b"\x00junk")
    assert latest.take() == {"swarm/t/cf1/state": b'{"good": 1}'}
    assert latest.take_rejected() == {"swarm/t/cf1/state": b"\x00junk"}
    assert latest.take() == {} and latest.take_rejected() == {}
    bus.close()

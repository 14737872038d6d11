"""The live view's sink in-process: a tick never waits for it, the scene follows the records."""

from __future__ import annotations

import json
import math
import struct
import sys
import threading
import time
from pathlib import Path

import pytest
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "runtime"))
from foxglove_client import FoxgloveClient  # noqa: E402  (the protocol client of the tests)

from station.errors import ConfigError
from station.io import recorder as rec
from station.io.live import LiveSettings, LiveView, SceneSpec, parse_host_port, topics_for
from station.runtime.recording import FanOut, fan_out


def test_host_port_forms() -> None:
    assert parse_host_port("127.0.0.1:9000") == ("127.0.0.1", 9000)
    assert parse_host_port(":0") == ("127.0.0.1", 0)
    assert parse_host_port("9001") == ("127.0.0.1", 9001)
    with pytest.raises(ConfigError, match="port"):
        parse_host_port("host:http")


def test_services_off_loopback_need_tls() -> None:
    LiveSettings(host="0.0.0.0", services=False).check()  # watching only: allowed
    LiveSettings(host="127.0.0.1", services=True).check()
    with pytest.raises(ConfigError, match="TLS"):
        LiveSettings(host="0.0.0.0", services=True).check()
    LiveSettings(host="0.0.0.0", services=True, tls_cert=b"c", tls_key=b"k").check()


def records(k: int, now: int) -> list:
    out = []
    for d in ("cf1", "cf2"):
        out.append((f"/{d}/reference", rec.reference_record(now, [0, 0, 1], [0] * 3, [0] * 3),
                    now, "Reference", None))  # fmt: skip
        out.append((f"/{d}/input", rec.input_record(now, [0.01 * k, 0, 1], [0] * 3, 0.0, False),
                    now, "Input", None))  # fmt: skip
    return out


def test_a_stuck_sender_drops_the_oldest_batches_and_never_blocks_the_tick() -> None:
    live = LiveView(LiveSettings(port=0), topics_for(["cf1", "cf2"]), max_pending=5)
    release, taken = threading.Event(), threading.Event()
    seen: list[int] = []

    def stuck(batch: list) -> None:
        taken.set()
        release.wait(10.0)
        seen.append(batch[0][2])

    live._publish = stuck  # type: ignore[method-assign]
    try:
        live.write_batch(records(0, 0))  # taken by the sender, which then hangs
        assert taken.wait(5.0)
        worst = 0.0
        for k in range(1, 101):
            t0 = time.perf_counter()
            live.write_batch(records(k, k))
            worst = max(worst, time.perf_counter() - t0)
        assert worst < 0.01  # a deque append under a lock, not a wait
        assert live.dropped_batches == 100 - 5
        assert "95 ticks not shown" in live.problems()[0]
        release.set()
        assert live.wait_idle(5.0)
        assert seen == [0, 96, 97, 98, 99, 100]  # the newest five survived, in order
    finally:
        release.set()
        live.close()


def _varint(buf: bytes, i: int) -> tuple[int, int]:
    shift = value = 0
    while True:
        byte = buf[i]
        i += 1
        value |= (byte & 0x7F) << shift
        shift += 7
        if not byte & 0x80:
            return value, i


def pb(buf: bytes) -> dict[int, list]:
    """The protobuf wire format as ``{field number: [values]}`` (64-bit fields as doubles,
    length-delimited ones as bytes, to decode again): enough to read a ``SceneUpdate``."""
    out: dict[int, list] = {}
    i = 0
    while i < len(buf):
        key, i = _varint(buf, i)
        wire = key & 7
        value: object
        if wire == 0:
            value, i = _varint(buf, i)
        elif wire == 1:
            value, i = struct.unpack_from("<d", buf, i)[0], i + 8
        elif wire == 2:
            n, i = _varint(buf, i)
            value, i = buf[i : i + n], i + n
        elif wire == 5:
            value, i = struct.unpack_from("<f", buf, i)[0], i + 4
        else:
            raise ValueError(f"wire type {wire}")
        out.setdefault(key >> 3, []).append(value)
    return out


def vec(buf: bytes, fields: tuple[int, ...] = (1, 2, 3)) -> tuple[float, ...]:
    """A foxglove Vector3 (x, y, z: fields 1-3) or Color (r, g, b, a: 1-4); proto3 leaves
    out zeros."""
    d = pb(buf)
    return tuple(d.get(k, [0.0])[0] for k in fields)


def entities(scene: object) -> dict[str, dict[int, list]]:
    """``{entity id: entity fields}`` of an SDK ``SceneUpdate`` (its protobuf encoding, as
    sent: SceneUpdate.entities = 2; SceneEntity.id = 3, spheres = 9, lines = 11,
    texts = 13; SpherePrimitive.pose = 1, size = 2, color = 3; Pose.position = 1)."""
    out = {}
    data = scene if isinstance(scene, bytes) else scene.encode()  # type: ignore[attr-defined]
    for raw in pb(data).get(2, []):
        e = pb(raw)
        out[e[3][0].decode()] = e
    return out


def spheres(entity: dict[int, list]) -> list[tuple[tuple, tuple, tuple]]:
    """(position, size, colour) of each sphere of an entity."""
    out = []
    for raw in entity.get(9, []):
        sp = pb(raw)
        out.append((vec(pb(sp[1][0])[1][0]), vec(sp[2][0]), vec(sp[3][0], (1, 2, 3, 4))))
    return out


def wait_for(predicate, timeout_s: float = 10.0) -> None:
    """Poll a condition the server's threads change (the SDK offers no event for it)."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.01)


def watch(live: LiveView, topics: set[str]) -> FoxgloveClient:
    """A viewer over the protocol subscribed to ``topics``, once the server counts them."""
    before = live._watchers.subscriptions
    client = FoxgloveClient(live.path, topics=lambda t: t in topics)
    wait_for(lambda: live._watchers.subscriptions >= before + len(topics))
    return client


def test_the_scene_follows_the_records() -> None:
    spec = SceneSpec((-1.0, -1.0, 0.0), (1.0, 1.0, 2.0), (0.1, 0.1, 0.2), 14.2, 0.17)
    with LiveView(LiveSettings(port=0), topics_for(["cf1", "cf2"]), scene=spec) as live:
        viewer = watch(live, {"/scene"})
        try:
            for k in range(3):  # a tick apart: a frame each
                live.write_batch(records(k, 10**9 + k * 10**8))
            live.write_batch([("/cf2/mode", rec.mode_record(0, "hold", "stale"), 2 * 10**9,
                               "Mode", None)])  # fmt: skip
            assert live.wait_idle(5.0)
            viewer.wait(lambda: len(viewer.received(["/scene"])) >= 4, 10.0, "4 scenes")
            f = live._fleet
            assert f.ids == ["cf1", "cf2"] and f.mode == ["waiting", "hold"]
            assert f.pos[0] == [0.02, 0.0, 1.0] and [len(t) for t in f.trail] == [3, 3]
            # scenes at 1.0, 1.1, 1.2 and 2.0 s; trails and the box only at 1.0 and 2.0 s
            # (SLOW_PERIOD_NS: a viewer keeps an entity until it is replaced), a trail once
            # it has two points
            scenes = [entities(p) for *_, p in viewer.received(["/scene"])]
            drones = {"drone/cf1", "drone/cf2"}
            assert [set(e) for e in scenes] == [
                drones | {"workspace"},
                drones,
                drones,
                drones | {"workspace", "trail/cf1", "trail/cf2"},
            ]
            last = scenes[-1]
            body, ellipsoid, reference = spheres(last["drone/cf1"])
            assert body[0] == pytest.approx((0.02, 0.0, 1.0)) and body[2][3] == 1.0
            assert reference[0] == pytest.approx((0.0, 0.0, 1.0))
            assert live.problems() == []
        finally:
            viewer.close()


def test_nothing_is_parsed_or_sent_while_nobody_watches() -> None:
    with LiveView(LiveSettings(port=0), topics_for(["cf1", "cf2"])) as live:
        for k in range(3):
            live.write_batch(records(k, 10**9 + k * 10**8))
        assert live.wait_idle(5.0)
        f = live._fleet
        assert all(math.isnan(c) for c in f.pos[0]) and [len(t) for t in f.trail] == [0, 0]
        assert f.new["input"] == [None, None] and live.batches == 3
        # a drone first seen while nobody watches is still advertised (to be subscribed to)
        live.write_batch([("/cf3/input", rec.input_record(1, [0, 0, 1], [0] * 3, 0.0, False),
                           10**9, "Input", None)])  # fmt: skip
        assert live.wait_idle(5.0)
        viewer = watch(live, {"/cf1/tracking"})  # one drone's plot: only its tracking is sent
        try:
            viewer.wait(lambda: {"/cf3/input", "/cf3/tracking"} <= set(viewer.topics()), 10.0,
                        "the new drone's channels")  # fmt: skip
            live.write_batch(records(3, 10**9 + 3 * 10**8))
            assert live.wait_idle(5.0)
            viewer.wait(lambda: bool(viewer.received()), 10.0, "tracking")
            assert f.pos[0] == [0.03, 0.0, 1.0]
            got = viewer.received()
            assert [m[1] for m in got] == ["/cf1/tracking"]
            assert json.loads(got[0][3])["err_x_m"] == pytest.approx(0.03)
        finally:
            viewer.close()


def test_the_scene_carries_each_drones_separation_ellipsoid_red_in_a_conflict(
    tmp_path,
) -> None:
    from station.config import load_fleet
    from station.io.live import CONFLICT_ALPHA, ELLIPSOID_ALPHA, scene_spec

    repo = Path(__file__).resolve().parents[2]
    doc = yaml.safe_load((repo / "configs" / "fleet.yaml").read_text())
    doc["separation"] = {"radii_m": [0.15, 0.15, 0.35]}
    doc["drones"][1]["separation_radii_m"] = [0.2, 0.2, 0.4]
    path = tmp_path / "fleet.yaml"
    path.write_text(yaml.safe_dump(doc))
    fleet = load_fleet(path)
    a, b, c = fleet.drone_ids[:3]
    spec = scene_spec(fleet)
    assert spec.radii_of(a) == (0.15, 0.15, 0.35) and spec.radii_of(b) == (0.2, 0.2, 0.4)
    with LiveView(LiveSettings(port=0), topics_for(fleet.drone_ids), scene=spec) as live:
        viewer = watch(live, {"/scene"})
        try:
            now = 10**9
            batch = [(f"/{d}/input", rec.input_record(now, [0.1 * k, 0, 1], [0] * 3, 0.0, False),
                      now, "Input", None) for k, d in enumerate(fleet.drone_ids)]  # fmt: skip
            batch.append((rec.SEPARATION_TOPIC, rec.separation_record(now, 0.8, [a, c],
                          [(a, c, 1.2, 0.8, 0.5)]), now, "Separation", None))  # fmt: skip
            live.write_batch(batch)
            viewer.wait(lambda: bool(viewer.received(["/scene"])), 10.0, "a scene")
            scene = entities(viewer.received(["/scene"])[-1][3])  # as the viewer got it
        finally:
            viewer.close()
    for k, d in enumerate(fleet.drone_ids):
        body, ellipsoid = spheres(scene[f"drone/{d}"])  # no reference yet: no third sphere
        radii = spec.radii_of(d)
        assert radii is not None
        # centred on the drone, the sphere's size is the ellipsoid's diameter on each axis
        assert ellipsoid[0] == pytest.approx((0.1 * k, 0.0, 1.0))
        assert ellipsoid[1] == pytest.approx(tuple(2 * r for r in radii))
        alpha = ellipsoid[2][3]
        if d in (a, c):  # the pair of the predicted conflict: red
            assert ellipsoid[2][0] == 1.0 and alpha == pytest.approx(CONFLICT_ALPHA)
        else:
            assert ellipsoid[2][:3] == body[2][:3] and alpha == pytest.approx(ELLIPSOID_ALPHA)
        assert 0.0 < alpha < 1.0  # translucent: the drone inside stays visible


def test_fan_out_gives_every_sink_every_batch() -> None:
    class Sink:
        def __init__(self, path: str) -> None:
            self.path, self.got = path, []

        def write_batch(self, records: list) -> None:
            self.got.append(records)

        def problems(self) -> list[str]:
            return [f"{self.path} fine"]

    a, b = Sink("a.mcap"), Sink("ws://x")
    both = fan_out(a, None, b)
    assert isinstance(both, FanOut) and both.path == "a.mcap"
    both.write_batch([("t", b"{}", 1, "Tick", None)])
    assert a.got == b.got == [[("t", b"{}", 1, "Tick", None)]]
    assert both.problems() == ["a.mcap fine", "ws://x fine"]
    assert fan_out(None, a) is a and fan_out(None) is None


def test_the_shipped_layout_is_the_generated_one() -> None:
    import json
    from pathlib import Path

    from station.config import load_fleet
    from station.io.live_layout import foxglove_layout

    repo = Path(__file__).resolve().parents[2]
    shipped = json.loads((repo / "configs" / "foxglove-layout.json").read_text())
    assert shipped == json.loads(foxglove_layout(load_fleet(repo / "configs/fleet.yaml").drone_ids))
    text = json.dumps(shipped)
    for needle in ('"ThreeDee"', '"/scene"', '"Plot"', "/cf1/tracking.err_m", "thrust_use",
                   '"Table"', "/live/fleet.drones", "/cf4/setpoint.mode"):  # fmt: skip
        assert needle in text, needle


def test_services_land_the_fleet_only_when_enabled() -> None:
    import asyncio
    import json
    import struct

    import websockets

    got: list[tuple[str, str | None]] = []
    topics = topics_for(["cf1", "cf2"])

    async def call(url: str, service: str, body: dict) -> tuple[list[str], dict | None]:
        async with websockets.connect(url, subprotocols=["foxglove.sdk.v1"]) as ws:
            services: dict[str, int] = {}
            while True:  # serverInfo, advertise, then advertiseServices (if any)
                try:
                    frame = await asyncio.wait_for(ws.recv(), 2.0)
                except TimeoutError:
                    return sorted(services), None
                if isinstance(frame, str):
                    msg = json.loads(frame)
                    if msg["op"] == "advertiseServices":
                        services.update({s["name"]: s["id"] for s in msg["services"]})
                        break
            enc, payload = b"json", json.dumps(body).encode()
            await ws.send(struct.pack("<BIII", 2, services[service], 7, len(enc)) + enc + payload)
            while True:
                frame = await asyncio.wait_for(ws.recv(), 5.0)
                if isinstance(frame, bytes) and frame[0] == 3:
                    _, sid, call_id, n = struct.unpack_from("<BIII", frame)
                    assert call_id == 7
                    return sorted(services), json.loads(frame[13 + n :])

    with LiveView(LiveSettings(port=0, services=True), topics,
                  on_command=lambda c, d: got.append((c, d))) as live:  # fmt: skip
        names, answer = asyncio.run(call(live.path, "/station/land", {"drone": "cf2"}))
        assert names == ["/station/land", "/station/start", "/station/stop"]
        assert answer == {"ok": True, "message": "land cf2"} and got == [("land", "cf2")]
        _, answer = asyncio.run(call(live.path, "/station/stop", {"drone": "cf9"}))
        assert answer["ok"] is False and got == [("land", "cf2")]  # unknown drone: refused
        _, answer = asyncio.run(call(live.path, "/station/start", {}))
        assert got[-1] == ("start", None)
    with LiveView(LiveSettings(port=0), topics, on_command=got.append) as live:  # type: ignore[arg-type]
        assert not live.services_enabled
        names, _ = asyncio.run(call(live.path, "/station/land", {}))
        assert names == []  # read-only unless asked for


def test_tls_serves_wss(tmp_path) -> None:
    import asyncio
    import json
    import shutil
    import ssl
    import subprocess

    import websockets

    if shutil.which("openssl") is None:
        pytest.skip("needs the openssl command to make a certificate")
    cert, key = tmp_path / "cert.pem", tmp_path / "key.pem"
    subprocess.run(
        ["openssl", "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1",
         "-nodes", "-keyout", str(key), "-out", str(cert), "-days", "1", "-subj", "/CN=localhost",
         "-addext", "subjectAltName=IP:127.0.0.1"],
        check=True, capture_output=True, timeout=60,
    )  # fmt: skip
    settings = LiveSettings(port=0, tls_cert=cert.read_bytes(), tls_key=key.read_bytes())
    with LiveView(settings, topics_for(["cf1"])) as live:
        assert live.path.startswith("wss://127.0.0.1:")
        ctx = ssl.create_default_context(cafile=str(cert))

        async def first() -> dict:
            async with websockets.connect(live.path, subprotocols=["foxglove.sdk.v1"],
                                          ssl=ctx) as ws:  # fmt: skip
                return json.loads(await asyncio.wait_for(ws.recv(), 5.0))

        assert asyncio.run(first())["op"] == "serverInfo"

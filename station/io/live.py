"""The live view: a run's records served over the Foxglove SDK's WebSocket server.

    live = LiveView(LiveSettings(port=8765), topics, scene=SceneSpec(...))
    live.write_batch(records)      # the tick's records, as given to the recorder: never blocks
    live.close()

``LiveView`` is a record sink like the MCAP recorder (``path``, ``write_batch``,
``problems``): ``station up --live`` hands it the same per-tick batches as the recording, and
``station replay --live`` the log's records with their timing, so a live run and a log look
the same in Foxglove. What a viewer gets:

- every topic of the log, with the same JSON schemas and schema names
  (``station.io.recorder.SCHEMAS``), payloads as recorded (``/<drone>/state``, ``/pose``,
  ``/reference``, ``/setpoint``, ``/input``, ``/mode``, ``/status``, ``/station/tick``,
  ``/station/command``);
- ``/scene`` (``foxglove.SceneUpdate``): per drone a sphere coloured by mode with its name,
  its reference point, its trail; the workspace box; the separation ellipsoids if given;
- ``/<drone>/tracking`` (``Tracking``, live only): the tracking error (m, per axis and its
  norm) and the setpoint's use of each input limit (thrust / Tmax, |roll| / eps_max,
  |pitch| / eps_max: 1.0 is the limit), derived from the records, for the plots of
  ``configs/foxglove-layout.json``;
- ``/live/fleet`` (``FleetTable``, with each scene): one row per drone (mode, tracking error,
  height) for the layout's mode table;
- ``/live/stats`` (``LiveStats``, about once a second): batches dropped here so far.

Costs. The tick only appends its batch to a bounded deque under a lock (``write_batch``,
a few microseconds); a sender thread encodes, logs and builds the scene. When the sender falls
behind, the *oldest* batches are dropped (counted in ``dropped_batches``), never the tick's
time. Each WebSocket client has its own bounded queue in the SDK (``message_backlog_size``,
oldest data message dropped when full; Rust threads, no GIL), so a slow or stuck viewer costs
nothing here.

Services (``start``, ``land``, ``stop``; request ``{"drone": "cf1"}`` or ``{}`` for the
fleet) exist only with ``LiveSettings.services`` and a command callback. Anyone who reaches
the port can then command the fleet: the server refuses a non-loopback host with services
unless TLS (``tls_cert``/``tls_key``) is configured, and even then TLS only encrypts: there is
no client authentication (a firewall or an SSH tunnel decides who connects).
"""

from __future__ import annotations

import ipaddress
import json
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from station.config import Fleet
from station.errors import ConfigError
from station.io import recorder as rec
from station.io.handoff import DropOldest

logger = logging.getLogger(__name__)

Record = tuple[str, Any, int, str, "int | None"]
"""``(topic, payload, log_time_ns, schema name, publish_time_ns)``: payload bytes or a dict."""

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
MAX_PENDING_BATCHES = 20
"""Batches (ticks) the sender may fall behind before the oldest is dropped."""
SCENE_TOPIC = "/scene"
FLEET_TOPIC = "/live/fleet"
STATS_TOPIC = "/live/stats"
TRACKING_LEAF = "tracking"
TRAIL_POINTS = 30
"""Positions kept per drone for its trail (at 10 Hz: the last 3 s)."""
SCENE_PERIOD_NS = 100_000_000
"""At most one scene per this log time (the tick period)."""
SERVICES = ("start", "land", "stop")
YIELD_EVERY = 64
"""The sender gives the GIL away every this many records: a waiting tick gets it at once
instead of after Python's 5 ms switch interval."""

TRACKING_SCHEMA: dict[str, Any] = {
    "title": "Tracking",
    "type": "object",
    "properties": {
        "stamp_ns": {"type": "integer"},
        "err_m": {"type": "number"},
        "err_x_m": {"type": "number"},
        "err_y_m": {"type": "number"},
        "err_z_m": {"type": "number"},
        "thrust_use": {"type": "number", "description": "thrust / Tmax (1: the limit)"},
        "roll_use": {"type": "number", "description": "|roll| / eps_max (1: the limit)"},
        "pitch_use": {"type": "number", "description": "|pitch| / eps_max (1: the limit)"},
        "mode": {"type": "string"},
    },
    "required": ["stamp_ns", "err_m"],
}
STATS_SCHEMA: dict[str, Any] = {
    "title": "LiveStats",
    "type": "object",
    "properties": {
        "stamp_ns": {"type": "integer"},
        "batches": {"type": "integer"},
        "dropped_batches": {"type": "integer"},
        "clients": {"type": "integer"},
    },
    "required": ["stamp_ns", "batches", "dropped_batches"],
}
FLEET_SCHEMA: dict[str, Any] = {
    "title": "FleetTable",
    "type": "object",
    "properties": {
        "stamp_ns": {"type": "integer"},
        "drones": {
            "type": "array",
            "items": {
                "type": "object",
                "properties": {
                    "drone": {"type": "string"},
                    "mode": {"type": "string"},
                    "err_cm": {"type": ["number", "null"]},
                    "z_m": {"type": ["number", "null"]},
                },
            },
        },
    },
    "required": ["stamp_ns", "drones"],
}
LIVE_SCHEMAS: dict[str, dict[str, Any]] = {
    **rec.SCHEMAS,
    "Tracking": TRACKING_SCHEMA,
    "LiveStats": STATS_SCHEMA,
    "FleetTable": FLEET_SCHEMA,
}

MODE_COLOURS: dict[str, tuple[float, float, float]] = {
    "waiting": (0.6, 0.6, 0.6),
    "takeoff": (0.2, 0.6, 1.0),
    "tracking": (0.1, 0.8, 0.2),
    "hold": (1.0, 0.7, 0.0),
    "landing": (0.6, 0.3, 1.0),
    "landed": (0.4, 0.4, 0.4),
    "stopped": (1.0, 0.1, 0.1),
}


# ``Tracking`` JSON by format string (``%r`` of a finite float is valid JSON): one per drone
# per tick, json.dumps would cost ~5 us each
_TRACKING = '{"stamp_ns":%d,"err_m":%r,"err_x_m":%r,"err_y_m":%r,"err_z_m":%r,"mode":"%s"'
_USE = ',"thrust_use":%r,"roll_use":%r,"pitch_use":%r'


def parse_host_port(text: str) -> tuple[str, int]:
    """``HOST:PORT``, ``:PORT``, ``PORT`` or ``HOST`` -> (host, port); raises ConfigError."""
    host, sep, port = text.rpartition(":")
    if not sep:
        host, port = (text, str(DEFAULT_PORT)) if not text.isdigit() else (DEFAULT_HOST, text)
    host = host.strip("[]") or DEFAULT_HOST
    try:
        value = int(port)
    except ValueError:
        raise ConfigError(f"--live {text!r}: the port must be a number (HOST:PORT)") from None
    if not 0 <= value <= 65535:
        raise ConfigError(f"--live {text!r}: port {value} is not in 0..65535")
    return host, value


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


@dataclass(frozen=True)
class LiveSettings:
    """Where and how the live view is served (``station up --live``)."""

    host: str = DEFAULT_HOST
    port: int = DEFAULT_PORT
    services: bool = False
    tls_cert: bytes | None = None
    tls_key: bytes | None = None
    name: str = "swarm-station"
    backlog: int = 1024
    """Messages the SDK buffers per client (the oldest data message goes first)."""

    def check(self) -> None:
        """Refuse commands over the network without TLS (ConfigError)."""
        if (self.tls_cert is None) != (self.tls_key is None):
            raise ConfigError("--live-tls-cert and --live-tls-key go together")
        if self.services and not is_loopback(self.host) and self.tls_cert is None:
            raise ConfigError(
                f"--live-services on {self.host}: anyone who reaches the port could land or "
                "stop the fleet; bind the live view to 127.0.0.1 or configure TLS "
                "(--live-tls-cert/--live-tls-key)"
            )

    @property
    def url(self) -> str:
        return f"{'wss' if self.tls_cert else 'ws'}://{self.host}:{self.port}"


@dataclass(frozen=True)
class SceneSpec:
    """What the 3-D scene shows besides the drones.

    workspace_lo_m, workspace_hi_m : (3,) the workspace box (m), or None.
    ellipsoid_radii_m : (3,) semi-axes of the separation ellipsoid around each drone, or None.
    tmax_mps2, eps_max_rad : the input limits (``Tracking``'s use of each limit).
    """

    workspace_lo_m: tuple[float, float, float] | None = None
    workspace_hi_m: tuple[float, float, float] | None = None
    ellipsoid_radii_m: tuple[float, float, float] | None = None
    tmax_mps2: float | None = None
    eps_max_rad: float | None = None


def scene_spec(fleet: Fleet | None, tmax_mps2: float | None = None,
               eps_max_rad: float | None = None) -> SceneSpec:  # fmt: skip
    """A fleet's scene: its workspace box, the input limits given, its separation ellipsoids.

    Ellipsoids are drawn only for a fleet with a ``separation`` section giving ``radii_m``
    (no fleet file has one yet: this is the seam for collision avoidance).
    """
    if fleet is None:
        return SceneSpec(tmax_mps2=tmax_mps2, eps_max_rad=eps_max_rad)
    separation: Any = getattr(fleet, "separation", None)
    radii = getattr(separation, "radii_m", None)
    lo, hi = fleet.workspace.lo_m, fleet.workspace.hi_m
    return SceneSpec(
        workspace_lo_m=(float(lo[0]), float(lo[1]), float(lo[2])),
        workspace_hi_m=(float(hi[0]), float(hi[1]), float(hi[2])),
        ellipsoid_radii_m=(float(radii[0]), float(radii[1]), float(radii[2])) if radii else None,
        tmax_mps2=tmax_mps2,
        eps_max_rad=eps_max_rad,
    )


def topics_for(drone_ids: Sequence[str]) -> dict[str, str]:
    """Every topic of a station log for this fleet, with its schema name."""
    out = {
        rec.drone_topic(d, leaf): schema
        for d in drone_ids
        for leaf, schema in rec.DRONE_TOPIC_SCHEMAS.items()
    }
    out[rec.TICK_TOPIC] = "Tick"
    out["/station/command"] = "Command"
    return out


_UNKNOWN = object()


def _as_dict(payload: Any) -> dict[str, Any] | None:
    if isinstance(payload, dict):
        return payload
    try:
        out = json.loads(payload)
    except (ValueError, TypeError):
        return None
    return out if isinstance(out, dict) else None


def _encode(payload: Any) -> bytes:
    if isinstance(payload, (bytes, bytearray, memoryview)):
        return bytes(payload)
    try:
        return json.dumps(payload, separators=(",", ":"), allow_nan=False).encode()
    except ValueError:  # NaN: null, as in the log
        return json.dumps(rec._finite(payload), separators=(",", ":")).encode()


@dataclass
class _Fleet3D:
    """The scene's state, per drone in first-seen order, updated from records."""

    ids: list[str] = field(default_factory=list)
    index: dict[str, int] = field(default_factory=dict)
    pos: np.ndarray = field(default_factory=lambda: np.full((0, 3), np.nan))
    ref: np.ndarray = field(default_factory=lambda: np.full((0, 3), np.nan))
    trail: list[deque[Any]] = field(default_factory=list)  # foxglove Point3, newest last
    has_input: list[bool] = field(default_factory=list)
    mode: list[str] = field(default_factory=list)
    use: np.ndarray = field(default_factory=lambda: np.full((0, 3), np.nan))

    def add(self, drone: str) -> int:
        i = self.index.get(drone)
        if i is not None:
            return i
        i = self.index[drone] = len(self.ids)
        self.ids.append(drone)
        self.pos = np.vstack([self.pos, np.full((1, 3), np.nan)])
        self.ref = np.vstack([self.ref, np.full((1, 3), np.nan)])
        self.use = np.vstack([self.use, np.full((1, 3), np.nan)])
        self.trail.append(deque(maxlen=TRAIL_POINTS))
        self.has_input.append(False)
        self.mode.append("waiting")
        return i


class LiveView:
    """A ``RecordSink`` that serves the records on a Foxglove WebSocket server.

    Parameters
    ----------
    settings : host, port, services, TLS (``LiveSettings.check`` is applied).
    topics : ``{topic: schema name}`` advertised at once (e.g. ``topics_for(drone_ids)``);
        topics met later are advertised when first seen.
    scene : the workspace box, ellipsoids, input limits; None: drones, references, trails only.
    on_command : ``(command, drone or None)`` for the services; None: no services.
    start_server : the server factory (``foxglove.start_server``; tests may pass another).

    Raises ConfigError for refused settings and StationError when the port cannot be bound.
    """

    def __init__(
        self,
        settings: LiveSettings,
        topics: Mapping[str, str],
        *,
        scene: SceneSpec | None = None,
        on_command: Callable[[str, str | None], None] | None = None,
        max_pending: int = MAX_PENDING_BATCHES,
    ) -> None:
        import foxglove
        from foxglove.channels import SceneUpdateChannel

        from station.errors import StationError

        settings.check()
        self.settings = settings
        self.scene_spec = scene or SceneSpec()
        self.on_command = on_command
        self._foxglove = foxglove
        self._ctx = foxglove.Context()
        self._channels: dict[str, Any] = {}
        self._schemas: dict[str, Any] = {}
        self._scene_channel = SceneUpdateChannel(SCENE_TOPIC, context=self._ctx)
        self._stats_channel = self._channel(STATS_TOPIC, "LiveStats")
        self._fleet_channel = self._channel(FLEET_TOPIC, "FleetTable")
        for topic, schema in topics.items():
            self._channel(topic, schema)
        self._fleet = _Fleet3D()
        for topic in topics:
            parts = topic.split("/")
            if len(parts) == 3 and parts[1] != "station":
                self._fleet.add(parts[1])
        self._tracking: dict[str, Any] = {}
        self._routes: dict[str, Any] = {}
        self._bases: dict[str, Any] = {}
        for d in self._fleet.ids:
            self._tracking[d] = self._channel(f"/{d}/{TRACKING_LEAF}", "Tracking")
        services = self._services() if settings.services and on_command is not None else None
        capabilities = [foxglove.Capability.Services] if services else None
        try:
            self._server = foxglove.start_server(
                name=settings.name, host=settings.host, port=settings.port,
                capabilities=capabilities, services=services,
                supported_encodings=["json"] if services else None, context=self._ctx,
                message_backlog_size=settings.backlog, tls_cert=settings.tls_cert,
                tls_key=settings.tls_key,
            )  # fmt: skip
        except Exception as exc:  # the SDK raises its own error types (port in use...)
            raise StationError(f"live view: cannot serve on {settings.url}: {exc}") from None
        self.port = self._server.port
        self.path = f"{'wss' if settings.tls_cert else 'ws'}://{settings.host}:{self.port}"
        self.services_enabled = bool(services)
        self.batches = 0
        self.failures = 0
        self.commands = 0
        self._queue: DropOldest[list[Record]] = DropOldest(max_pending)
        self._last_scene_ns = -(1 << 62)
        self._last_stats_s = 0.0
        self._sender = threading.Thread(target=self._send, name="live-send", daemon=True)
        self._sender.start()

    # -- the sink ------------------------------------------------------------------------------

    def write_batch(self, records: list[Record]) -> None:
        """Queue one tick's records; drops the oldest queued batch when full. Never blocks."""
        self._queue.put(records)

    @property
    def dropped_batches(self) -> int:
        """Batches dropped because the sender fell behind (the oldest go first)."""
        return self._queue.dropped

    def problems(self) -> list[str]:
        out = []
        if self.dropped_batches:
            out.append(f"live view fell behind: {self.dropped_batches} ticks not shown")
        if self.failures:
            out.append(f"live view: {self.failures} records could not be sent")
        return out

    def wait_idle(self, timeout_s: float = 5.0) -> bool:
        """Wait until every queued batch has been sent (tests, the end of a replay)."""
        return self._queue.wait_idle(timeout_s)

    def close(self) -> None:
        """Send what is queued (up to 2 s), stop the sender and the server. Idempotent."""
        if not self._queue.close():
            return
        self._sender.join(2.0)
        self._server.stop()

    def __enter__(self) -> LiveView:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- channels ------------------------------------------------------------------------------

    def _channel(self, topic: str, schema_name: str) -> Any:
        ch = self._channels.get(topic)
        if ch is not None:
            return ch
        fg = self._foxglove
        if schema_name not in LIVE_SCHEMAS:  # a topic this station does not write: schemaless
            ch = self._channels[topic] = fg.Channel(topic, context=self._ctx)
            return ch
        schema = self._schemas.get(schema_name)
        if schema is None:
            body = LIVE_SCHEMAS.get(schema_name, {})
            schema = fg.Schema(name=schema_name, encoding="jsonschema",
                               data=json.dumps(body).encode())  # fmt: skip
            self._schemas[schema_name] = schema
        ch = self._channels[topic] = fg.Channel(topic, schema=schema, message_encoding="json",
                                                context=self._ctx)  # fmt: skip
        return ch

    # -- the sender thread ---------------------------------------------------------------------

    def _send(self) -> None:
        while (batch := self._queue.take()) is not None:
            try:
                self._publish(batch)
            except Exception:  # one bad batch costs itself, never the sender
                self.failures += 1
                if self.failures & (self.failures - 1) == 0:
                    logger.exception("live view: a batch failed (%d so far)", self.failures)

    def _publish(self, batch: list[Record]) -> None:
        self.batches += 1
        changed = False
        last_ns = 0
        for k, (topic, payload, log_ns, schema, _pub) in enumerate(batch):
            if k % YIELD_EVERY == YIELD_EVERY - 1:
                time.sleep(0)  # hand the GIL to a tick that is waiting for it, now
            ch = self._bases.get(topic)
            if ch is None:
                ch = self._bases[topic] = self._channel(topic, schema).base
            try:
                ch.log(_encode(payload), int(log_ns), None)  # the SDK's channel, no wrapper
            except Exception:
                self.failures += 1
                continue
            last_ns = max(last_ns, int(log_ns))
            changed |= self._update(topic, payload, schema)
        if changed and last_ns - self._last_scene_ns >= SCENE_PERIOD_NS * 0.9:
            self._last_scene_ns = last_ns
            self._scene_channel.log(self.scene(last_ns), log_time=last_ns)
            self._fleet_channel.log(json.dumps(self.fleet_table(last_ns)).encode(),
                                    log_time=last_ns)  # fmt: skip
        now = time.monotonic()
        if now - self._last_stats_s >= 1.0:
            self._last_stats_s = now
            stats = {"stamp_ns": time.time_ns(), "batches": self.batches,
                     "dropped_batches": self.dropped_batches}  # fmt: skip
            self._stats_channel.log(json.dumps(stats).encode())

    def _update(self, topic: str, payload: Any, schema: str) -> bool:
        """Fold one record into the scene state; True when the scene changed."""
        route = self._routes.get(topic, _UNKNOWN)
        if route is _UNKNOWN:
            route = self._routes[topic] = self._route(topic)
        if route is None:
            return False
        drone, leaf = route
        f = self._fleet
        i = f.index[drone]
        if leaf == "pose" and f.has_input[i]:
            return False  # the controller's input places the drone (and costs no parse)
        msg = _as_dict(payload)
        if msg is None:
            return False
        try:
            if leaf == "input":
                f.has_input[i] = True
                f.pos[i] = msg["pos_m"]
                self._push_trail(i)
                self._log_tracking(drone, i, int(msg["stamp_ns"]))
            elif leaf == "pose" and schema == "foxglove.PoseInFrame":
                p = msg["pose"]["position"]
                f.pos[i] = (p["x"], p["y"], p["z"])
            elif leaf == "reference":
                f.ref[i] = msg["pos_m"]
            elif leaf == "mode":
                f.mode[i] = str(msg["mode"])
            elif leaf == "setpoint":
                f.mode[i] = str(msg["mode"])
                s = self.scene_spec
                if s.tmax_mps2 and s.eps_max_rad:
                    f.use[i] = (msg["thrust_mps2"] / s.tmax_mps2,
                                abs(msg["roll_rad"]) / s.eps_max_rad,
                                abs(msg["pitch_rad"]) / s.eps_max_rad)  # fmt: skip
        except (KeyError, TypeError, ValueError):
            return False
        return True

    def _route(self, topic: str) -> tuple[str, str] | None:
        """``(drone, leaf)`` of a topic the scene follows, else None (a new drone is added)."""
        parts = topic.split("/")
        if len(parts) != 3 or parts[1] == "station":
            return None
        if parts[2] not in ("input", "pose", "reference", "mode", "setpoint"):
            return None
        drone = parts[1]
        if drone not in self._fleet.index:
            self._fleet.add(drone)
            self._tracking[drone] = self._channel(f"/{drone}/{TRACKING_LEAF}", "Tracking")
        return drone, parts[2]

    def _push_trail(self, i: int) -> None:
        # one Point3 per drone per tick, kept: a scene builds no trail point again
        from foxglove.messages import Point3

        x, y, z = self._fleet.pos[i].tolist()
        self._fleet.trail[i].append(Point3(x=x, y=y, z=z))

    def _log_tracking(self, drone: str, i: int, stamp_ns: int) -> None:
        f = self._fleet
        e = (f.pos[i] - f.ref[i]).tolist()
        u = f.use[i].tolist()
        vals = (math.sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2]), *e)
        if not all(math.isfinite(v) for v in vals):
            return
        text = _TRACKING % (stamp_ns, *vals, f.mode[i])
        if all(math.isfinite(v) for v in u):
            text += _USE % tuple(u)
        self._tracking[drone].log((text + "}").encode(), log_time=stamp_ns)

    # -- the scene -----------------------------------------------------------------------------

    def fleet_table(self, stamp_ns: int) -> dict[str, Any]:
        """``FleetTable``: per drone its mode, tracking error (cm) and height (m)."""
        f = self._fleet
        err = np.linalg.norm(f.pos - f.ref, axis=1)
        rows = []
        for i, d in enumerate(f.ids):
            e, z = float(err[i]), float(f.pos[i, 2])
            rows.append({"drone": d, "mode": f.mode[i],
                         "err_cm": round(100 * e, 2) if math.isfinite(e) else None,
                         "z_m": round(z, 3) if math.isfinite(z) else None})  # fmt: skip
        return {"stamp_ns": int(stamp_ns), "drones": rows}

    def scene(self, stamp_ns: int) -> Any:
        """The ``foxglove.SceneUpdate`` of the fleet now (frame "world")."""
        from foxglove.messages import (
            Color,
            CubePrimitive,
            LinePrimitive,
            LinePrimitiveLineType,
            Point3,
            Pose,
            Quaternion,
            SceneEntity,
            SceneUpdate,
            SpherePrimitive,
            TextPrimitive,
            Timestamp,
            Vector3,
        )

        f = self._fleet
        s = self.scene_spec
        sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
        ts = Timestamp(sec, nsec)
        identity = Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)

        def pose(p: Sequence[float]) -> Any:
            return Pose(position=Vector3(x=p[0], y=p[1], z=p[2]), orientation=identity)

        origin = pose((0.0, 0.0, 0.0))
        body = Vector3(x=0.1, y=0.1, z=0.04)
        ref_size = Vector3(x=0.04, y=0.04, z=0.04)
        ref_colour = Color(r=1.0, g=1.0, b=1.0, a=0.8)
        ell = s.ellipsoid_radii_m
        ell_size = Vector3(x=2 * ell[0], y=2 * ell[1], z=2 * ell[2]) if ell else None
        entities = []
        pos, ref = f.pos.tolist(), f.ref.tolist()
        for i, d in enumerate(f.ids):
            r, g, b = MODE_COLOURS.get(f.mode[i], (1.0, 1.0, 1.0))
            spheres, texts, lines = [], [], []
            if all(math.isfinite(c) for c in pos[i]):
                spheres.append(SpherePrimitive(pose=pose(pos[i]), size=body,
                                               color=Color(r=r, g=g, b=b, a=1.0)))  # fmt: skip
                label = pose((pos[i][0], pos[i][1], pos[i][2] + 0.08))
                texts.append(TextPrimitive(pose=label, billboard=True, font_size=12.0,
                                           scale_invariant=True, text=f"{d} {f.mode[i]}",
                                           color=Color(r=1.0, g=1.0, b=1.0, a=1.0)))  # fmt: skip
                if ell_size is not None:
                    spheres.append(SpherePrimitive(pose=pose(pos[i]), size=ell_size,
                                                   color=Color(r=r, g=g, b=b, a=0.15)))  # fmt: skip
            if all(math.isfinite(c) for c in ref[i]):
                spheres.append(SpherePrimitive(pose=pose(ref[i]), size=ref_size, color=ref_colour))
            if len(f.trail[i]) >= 2:
                pts = list(f.trail[i])
                lines.append(LinePrimitive(type=LinePrimitiveLineType.LineStrip, pose=origin,
                                           thickness=0.01, points=pts,
                                           color=Color(r=r, g=g, b=b, a=0.6)))  # fmt: skip
            entities.append(SceneEntity(timestamp=ts, frame_id="world", id=f"drone/{d}",
                                        spheres=spheres, texts=texts, lines=lines))  # fmt: skip
        if s.workspace_lo_m is not None and s.workspace_hi_m is not None:
            lo, hi = s.workspace_lo_m, s.workspace_hi_m
            centre = [(a + b) / 2 for a, b in zip(lo, hi, strict=True)]
            size = Vector3(x=hi[0] - lo[0], y=hi[1] - lo[1], z=hi[2] - lo[2])
            corners = [(x, y, z) for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                       for z in (lo[2], hi[2])]  # fmt: skip
            # the 12 edges: corner pairs that differ in one coordinate
            edges = [(a, b) for a in range(8) for b in range(a + 1, 8)
                     if sum(p != q for p, q in zip(corners[a], corners[b], strict=True))
                     == 1]  # fmt: skip
            pts = [Point3(x=c[0], y=c[1], z=c[2])
                   for a, b in edges for c in (corners[a], corners[b])]  # fmt: skip
            entities.append(SceneEntity(
                timestamp=ts, frame_id="world", id="workspace",
                cubes=[CubePrimitive(pose=pose(centre), size=size,
                                     color=Color(r=0.3, g=0.5, b=1.0, a=0.04))],
                lines=[LinePrimitive(type=LinePrimitiveLineType.LineList, pose=origin,
                                     thickness=0.01, points=pts,
                                     color=Color(r=0.3, g=0.5, b=1.0, a=0.8))],
            ))  # fmt: skip
        return SceneUpdate(entities=entities)

    # -- services ------------------------------------------------------------------------------

    def _services(self) -> list[Any]:
        fg = self._foxglove
        request = fg.MessageSchema(
            encoding="json",
            schema=fg.Schema(name="CommandRequest", encoding="jsonschema", data=json.dumps({
                "type": "object",
                "properties": {"drone": {"type": "string", "description": "omit: the fleet"}},
            }).encode()),
        )  # fmt: skip
        response = fg.MessageSchema(
            encoding="json",
            schema=fg.Schema(name="CommandResponse", encoding="jsonschema", data=json.dumps({
                "type": "object",
                "properties": {"ok": {"type": "boolean"}, "message": {"type": "string"}},
            }).encode()),
        )  # fmt: skip
        out = []
        for name in SERVICES:
            schema = fg.ServiceSchema(name=f"station.{name}", request=request, response=response)
            out.append(fg.Service(name=f"/station/{name}", schema=schema,
                                  handler=self._handler(name)))  # fmt: skip
        return out

    def _handler(self, command: str) -> Callable[[Any], bytes]:
        def handle(request: Any) -> bytes:
            body = _as_dict(request.payload) if request.payload else {}
            drone = (body or {}).get("drone")
            known = self._fleet.index
            if drone is not None and drone not in known:
                return json.dumps({"ok": False, "message": f"unknown drone {drone!r}"}).encode()
            assert self.on_command is not None  # services exist only with a callback
            self.on_command(command, drone)
            self.commands += 1
            return json.dumps({"ok": True, "message": f"{command} {drone or 'all'}"}).encode()

        return handle

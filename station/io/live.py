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
  its reference point and its separation ellipsoid (translucent, red while the drone is in a
  conflict of ``/station/separation``), at the tick rate; its trail and the workspace box at
  2 Hz (a viewer keeps an entity until it is replaced);
- ``/<drone>/tracking`` (``Tracking``, live only): the tracking error (m, per axis and its
  norm) and the setpoint's use of each input limit (thrust / Tmax, |roll| / eps_max,
  |pitch| / eps_max: 1.0 is the limit), derived from the records, for the plots of
  ``configs/foxglove-layout.json``;
- ``/live/fleet`` (``FleetTable``, with each scene): one row per drone (mode, tracking error,
  height) for the layout's mode table;
- ``/live/stats`` (``LiveStats``, about once a second): batches dropped here so far.

Costs. The tick only appends its batch to a bounded deque under a lock (``write_batch``,
a few microseconds); a sender thread does the rest, and only for what some viewer subscribed
to: a record goes to the SDK (encoded if it is a dict) only if its channel has a subscriber;
the records the scene needs are kept unparsed (the newest per drone) and parsed, once per
frame, only when ``/scene``, ``/live/fleet`` or a ``/<drone>/tracking`` is watched. With no
viewer the sender costs about 1 ms of CPU per tick at 100 drones, with a viewer about 3-4 ms
(``bench/bench_live.py``). When the sender falls behind, the *oldest* batches are dropped
(counted in ``dropped_batches``), never the tick's time. Each WebSocket client has its own
bounded queue in the SDK (``message_backlog_size``, oldest data message dropped when full;
Rust threads, no GIL), so a slow or stuck viewer costs nothing here.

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
from typing import TYPE_CHECKING, Any, cast

from station.config import Fleet
from station.errors import ConfigError
from station.io import recorder as rec
from station.io.handoff import DropOldest

if TYPE_CHECKING:
    from foxglove.websocket import ServerListener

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
"""At most one frame (scene, tracking, table) per this log time (the tick period)."""
SLOW_PERIOD_NS = 500_000_000
"""The trails and the workspace box go into a scene at most once per this log time: the
viewer keeps an entity until it is replaced, and they cost most of a scene's primitives."""
ELLIPSOID_ALPHA = 0.12
CONFLICT_ALPHA = 0.35
"""Opacity of a separation ellipsoid, and of one whose drone is in a conflict (red)."""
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
    ellipsoid_radii_m : (3,) semi-axes (m) of the separation ellipsoid drawn around each drone,
        or None (no ellipsoids).
    tmax_mps2, eps_max_rad : the input limits (``Tracking``'s use of each limit).
    drone_radii_m : ``{drone: (3,) semi-axes}`` for drones whose ellipsoid differs.
    """

    workspace_lo_m: tuple[float, float, float] | None = None
    workspace_hi_m: tuple[float, float, float] | None = None
    ellipsoid_radii_m: tuple[float, float, float] | None = None
    tmax_mps2: float | None = None
    eps_max_rad: float | None = None
    drone_radii_m: Mapping[str, tuple[float, float, float]] = field(default_factory=dict)

    def radii_of(self, drone: str) -> tuple[float, float, float] | None:
        """The separation ellipsoid's semi-axes (m) drawn around ``drone``, or None."""
        return self.drone_radii_m.get(drone, self.ellipsoid_radii_m)


def _vec3(v: Sequence[float]) -> tuple[float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]))


def scene_spec(fleet: Fleet | None, tmax_mps2: float | None = None,
               eps_max_rad: float | None = None) -> SceneSpec:  # fmt: skip
    """A fleet's scene: its workspace box, the input limits given, its separation ellipsoids
    (``separation.radii_m``, or a drone's own ``separation_radii_m``)."""
    if fleet is None:
        return SceneSpec(tmax_mps2=tmax_mps2, eps_max_rad=eps_max_rad)
    lo, hi = fleet.workspace.lo_m, fleet.workspace.hi_m
    own = _vec3(fleet.separation.radii_m)
    radii = {d.id: _vec3(r) for d, r in zip(fleet.drones, fleet.separation_radii_m, strict=True)
             if _vec3(r) != own}  # fmt: skip
    return SceneSpec(
        workspace_lo_m=_vec3(lo),
        workspace_hi_m=_vec3(hi),
        ellipsoid_radii_m=own,
        tmax_mps2=tmax_mps2,
        eps_max_rad=eps_max_rad,
        drone_radii_m=radii,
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


_JSON = json.JSONEncoder(separators=(",", ":"), allow_nan=False).encode
"""One encoder for every dict record (``json.dumps`` with options builds one per call)."""


def _encode(payload: Any) -> bytes:
    if isinstance(payload, (bytes, bytearray, memoryview)):
        return bytes(payload)
    try:
        return _JSON(payload).encode()
    except ValueError:  # NaN: null, as in the log
        return _JSON(rec._finite(payload)).encode()


_FOLDED = ("input", "pose", "reference", "setpoint")
"""Per-drone leaves the scene follows: only the newest payload of each is kept (not parsed)
until a frame is drawn for someone watching."""


@dataclass
class _Fleet3D:
    """The scene's state, per drone in first-seen order.

    ``new[leaf][i]`` is drone i's newest unparsed payload of that leaf since the last frame
    (None: nothing new); ``pos``/``ref``/``use`` are what the last frame parsed (NaN: unknown).
    """

    ids: list[str] = field(default_factory=list)
    index: dict[str, int] = field(default_factory=dict)
    pos: list[list[float]] = field(default_factory=list)
    ref: list[list[float]] = field(default_factory=list)
    use: list[list[float]] = field(default_factory=list)
    trail: list[deque[Any]] = field(default_factory=list)  # foxglove Point3, newest last
    has_input: list[bool] = field(default_factory=list)
    mode: list[str] = field(default_factory=list)
    new: dict[str, list[Any]] = field(default_factory=lambda: {k: [] for k in _FOLDED})
    separation: Any = None
    """The newest ``/station/separation`` payload (its conflicts colour the ellipsoids)."""

    def add(self, drone: str) -> int:
        i = self.index.get(drone)
        if i is not None:
            return i
        i = self.index[drone] = len(self.ids)
        self.ids.append(drone)
        for arr in (self.pos, self.ref, self.use):
            arr.append([math.nan] * 3)
        self.trail.append(deque(maxlen=TRAIL_POINTS))
        self.has_input.append(False)
        self.mode.append("waiting")
        for latest in self.new.values():
            latest.append(None)
        return i

    def in_conflict(self) -> set[str]:
        """Drones in a conflicting pair of the newest separation record (now or predicted)."""
        msg = _as_dict(self.separation) if self.separation is not None else None
        out: set[str] = set()
        for c in (msg or {}).get("conflicts") or ():
            if isinstance(c, dict):
                out.update(str(c.get(k)) for k in ("a", "b"))
        return out


def _parse_all(payloads: Sequence[Any]) -> dict[int, Any]:
    """``{i: dict}`` of the payloads that are not None; JSON bytes parsed in one call."""
    idx = [i for i, p in enumerate(payloads) if p is not None]
    raw = [payloads[i] for i in idx]
    if raw and all(type(p) is bytes for p in raw):
        try:
            return dict(zip(idx, json.loads(b"[" + b",".join(raw) + b"]"), strict=True))
        except ValueError:  # a bad record: each alone, the bad one skipped
            pass
    out = {}
    for i, p in zip(idx, raw, strict=True):
        m = _as_dict(p)
        if m is not None:
            out[i] = m
    return out


def _finite3(v: Sequence[float]) -> bool:
    return math.isfinite(v[0]) and math.isfinite(v[1]) and math.isfinite(v[2])


class _Watchers:
    """The SDK's ``ServerListener``: how many (client, channel) subscriptions are open. The
    SDK calls ``on_unsubscribe`` for an unsubscribe, a disconnect or a removed channel."""

    def __init__(self) -> None:
        self.subscriptions = 0
        self._lock = threading.Lock()

    def on_subscribe(self, client: Any, channel: Any) -> None:
        with self._lock:
            self.subscriptions += 1

    def on_unsubscribe(self, client: Any, channel: Any) -> None:
        with self._lock:
            self.subscriptions = max(0, self.subscriptions - 1)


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
        self._routes: dict[str, tuple[str, int] | None] = {}
        self._bases: dict[str, Any] = {}
        for d in self._fleet.ids:
            self._tracking[d] = self._channel(f"/{d}/{TRACKING_LEAF}", "Tracking")
        services = self._services() if settings.services and on_command is not None else None
        capabilities = [foxglove.Capability.Services] if services else None
        self._watchers = _Watchers()
        listener = cast("ServerListener", self._watchers)  # the SDK's protocol, two methods
        try:
            self._server = foxglove.start_server(
                name=settings.name, host=settings.host, port=settings.port,
                capabilities=capabilities, services=services, server_listener=listener,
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
        self._last_slow_ns = -(1 << 62)
        self._scene_consts: dict[str, Any] | None = None
        self._ellipsoid_sizes: dict[str, Any] = {}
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
        """One batch: each record to its channel if someone subscribed to it (no encoding
        otherwise), the scene's inputs kept unparsed; then a frame (scene, tracking, table)
        at most once per ``SCENE_PERIOD_NS`` of log time, only for what is watched."""
        self.batches += 1
        bases, routes, new = self._bases, self._routes, self._fleet.new
        if self._watchers.subscriptions == 0:
            # nobody watches anything: only a new topic is advertised (a viewer must see it to
            # subscribe); the first frame for a viewer parses the newest records again
            for topic, _payload, _log_ns, schema, _pub in batch:
                if topic not in bases:
                    bases[topic] = self._channel(topic, schema).base
                    routes[topic] = self._route(topic, schema)
            return
        changed = False
        last_ns = 0
        for k, (topic, payload, log_ns, schema, _pub) in enumerate(batch):
            if k % YIELD_EVERY == YIELD_EVERY - 1:
                time.sleep(0)  # hand the GIL to a tick that is waiting for it, now
            ch = bases.get(topic)
            if ch is None:
                ch = bases[topic] = self._channel(topic, schema).base
            log_ns = int(log_ns)
            if ch.has_sinks():  # the SDK's channel, no wrapper
                try:
                    ch.log(payload if type(payload) is bytes else _encode(payload), log_ns, None)
                except Exception:
                    self.failures += 1
            if log_ns > last_ns:
                last_ns = log_ns
            if topic in routes:
                route = routes[topic]
            else:
                route = routes[topic] = self._route(topic, schema)
            if route is not None:
                leaf, i = route
                if leaf == "mode":
                    msg = _as_dict(payload)
                    if msg is not None and "mode" in msg:
                        self._fleet.mode[i] = str(msg["mode"])
                elif leaf == "separation":
                    self._fleet.separation = payload
                else:
                    new[leaf][i] = payload
                changed = True
        if changed and last_ns - self._last_scene_ns >= SCENE_PERIOD_NS * 0.9:
            self._frame(last_ns)
        now = time.monotonic()
        if now - self._last_stats_s >= 1.0 and self._stats_channel.has_sinks():
            self._last_stats_s = now
            stats = {"stamp_ns": time.time_ns(), "batches": self.batches,
                     "dropped_batches": self.dropped_batches}  # fmt: skip
            self._stats_channel.log(json.dumps(stats).encode())

    def _frame(self, stamp_ns: int) -> None:
        """Parse the newest records and send the scene, tracking and table that are watched."""
        scene = self._scene_channel.has_sinks()
        table = self._fleet_channel.has_sinks()
        tracking = [self._tracking[d].has_sinks() for d in self._fleet.ids]
        if not (scene or table or any(tracking)):
            return  # nobody watches: nothing parsed, nothing built
        self._last_scene_ns = stamp_ns
        self._refresh(tracking)
        time.sleep(0)  # a waiting tick gets the GIL between the parts of a frame
        if scene:
            slow = stamp_ns - self._last_slow_ns >= SLOW_PERIOD_NS * 0.9
            if slow:
                self._last_slow_ns = stamp_ns
            self._scene_channel.log(self.scene(stamp_ns, slow=slow), log_time=stamp_ns)
        if table:
            self._fleet_channel.log(json.dumps(self.fleet_table(stamp_ns)).encode(),
                                    log_time=stamp_ns)  # fmt: skip

    def _route(self, topic: str, schema: str) -> tuple[str, int] | None:
        """``(leaf, drone index)`` of a topic the scene follows, else None (a new drone is
        added)."""
        if topic == rec.SEPARATION_TOPIC:
            return "separation", -1
        parts = topic.split("/")
        if len(parts) != 3 or parts[1] == "station":
            return None
        leaf = parts[2]
        if leaf not in _FOLDED and leaf != "mode":
            return None
        if leaf == "pose" and schema != "foxglove.PoseInFrame":
            return None
        drone = parts[1]
        if drone not in self._fleet.index:
            self._fleet.add(drone)
            self._tracking[drone] = self._channel(f"/{drone}/{TRACKING_LEAF}", "Tracking")
        return leaf, self._fleet.index[drone]

    def _refresh(self, tracking: Sequence[bool] | None = None) -> None:
        """Parse each drone's newest records into the scene state (a trail point per drone
        that moved); log ``Tracking`` for the drones whose ``tracking[i]`` is true."""
        from foxglove.messages import Point3

        f = self._fleet
        n = len(f.ids)
        new = f.new
        refs = _parse_all(new["reference"])
        sps = _parse_all(new["setpoint"])
        ins = _parse_all(new["input"])
        poses = new["pose"]
        for leaf in _FOLDED:
            new[leaf] = [None] * n
        s = self.scene_spec
        tmax, eps = s.tmax_mps2, s.eps_max_rad
        for i, m in refs.items():
            try:
                p = m["pos_m"]
                f.ref[i] = [float(p[0]), float(p[1]), float(p[2])]
            except (KeyError, TypeError, ValueError, IndexError):
                pass
        for i, m in sps.items():
            try:
                f.mode[i] = str(m["mode"])
                if tmax and eps:
                    f.use[i] = [m["thrust_mps2"] / tmax, abs(m["roll_rad"]) / eps,
                                abs(m["pitch_rad"]) / eps]  # fmt: skip
            except (KeyError, TypeError, ValueError):
                pass
        moved: list[tuple[int, int | None]] = []
        for i, m in ins.items():
            try:
                p = m["pos_m"]
                f.pos[i] = [float(p[0]), float(p[1]), float(p[2])]
                f.has_input[i] = True  # the controller's input places the drone from now on
                moved.append((i, int(m["stamp_ns"])))
            except (KeyError, TypeError, ValueError, IndexError):
                pass
        for i, payload in enumerate(poses):
            if payload is None or f.has_input[i] or (m := _as_dict(payload)) is None:
                continue
            try:
                p = m["pose"]["position"]
                f.pos[i] = [float(p["x"]), float(p["y"]), float(p["z"])]
                moved.append((i, None))
            except (KeyError, TypeError, ValueError):
                pass
        pos, ref, use, mode, ids = f.pos, f.ref, f.use, f.mode, f.ids
        channels = self._tracking
        for i, stamp in moved:
            x, y, z = pos[i]
            f.trail[i].append(Point3(x=x, y=y, z=z))
            if stamp is None or tracking is None or not tracking[i]:
                continue
            r = ref[i]
            ex, ey, ez = x - r[0], y - r[1], z - r[2]
            err = math.sqrt(ex * ex + ey * ey + ez * ez)
            if not math.isfinite(err):
                continue
            text = _TRACKING % (stamp, err, ex, ey, ez, mode[i])
            u = use[i]
            if _finite3(u):
                text += _USE % (u[0], u[1], u[2])
            channels[ids[i]].log((text + "}").encode(), log_time=stamp)

    # -- the scene -----------------------------------------------------------------------------

    def fleet_table(self, stamp_ns: int) -> dict[str, Any]:
        """``FleetTable``: per drone its mode, tracking error (cm) and height (m)."""
        f = self._fleet
        rows = []
        for i, d in enumerate(f.ids):
            p, r = f.pos[i], f.ref[i]
            e = math.dist(p, r)
            rows.append({"drone": d, "mode": f.mode[i],
                         "err_cm": round(100 * e, 2) if math.isfinite(e) else None,
                         "z_m": round(p[2], 3) if math.isfinite(p[2]) else None})  # fmt: skip
        return {"stamp_ns": int(stamp_ns), "drones": rows}

    def scene(self, stamp_ns: int, *, slow: bool = True) -> Any:
        """The ``foxglove.SceneUpdate`` of the fleet now (frame "world"), from the state the
        last frame parsed.

        Every frame: per drone the entity ``drone/<id>``: its body coloured by mode, its label,
        its reference point and its separation ellipsoid (translucent, red while the drone is
        in a conflict of the newest separation record). With ``slow``: also ``trail/<id>`` and
        ``workspace`` (the viewer keeps an entity until it is replaced, so these are sent at a
        lower rate: ``SLOW_PERIOD_NS``).
        """
        from foxglove.messages import (
            LinePrimitive,
            LinePrimitiveLineType,
            Point3,
            Pose,
            SceneEntity,
            SceneUpdate,
            SpherePrimitive,
            TextPrimitive,
            Timestamp,
            Vector3,
        )

        f = self._fleet
        s = self.scene_spec
        c = self._consts()
        identity, colours = c["identity"], c["colours"]
        sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
        ts = Timestamp(sec, nsec)
        body, ref_size, ref_colour = c["body"], c["ref_size"], c["ref_colour"]
        conflict = f.in_conflict() if f.separation is not None else set()
        entities = []
        for i, d in enumerate(f.ids):
            mode = f.mode[i]
            solid, line, ellipse = colours.get(mode) or colours[None]
            spheres, texts = [], []
            x, y, z = f.pos[i]
            if math.isfinite(x) and math.isfinite(y) and math.isfinite(z):
                here = Pose(position=Vector3(x=x, y=y, z=z), orientation=identity)
                spheres.append(SpherePrimitive(pose=here, size=body, color=solid))
                size = self._ellipsoid_size(d)
                if size is not None:
                    spheres.append(SpherePrimitive(pose=here, size=size, color=c["conflict"]
                                                   if d in conflict else ellipse))  # fmt: skip
                label = Pose(position=Vector3(x=x, y=y, z=z + 0.08), orientation=identity)
                texts.append(TextPrimitive(pose=label, billboard=True, font_size=12.0,
                                           scale_invariant=True, text=f"{d} {mode}",
                                           color=c["white"]))  # fmt: skip
            rx, ry, rz = f.ref[i]
            if math.isfinite(rx) and math.isfinite(ry) and math.isfinite(rz):
                at = Pose(position=Vector3(x=rx, y=ry, z=rz), orientation=identity)
                spheres.append(SpherePrimitive(pose=at, size=ref_size, color=ref_colour))
            entities.append(SceneEntity(timestamp=ts, frame_id="world", id=f"drone/{d}",
                                        spheres=spheres, texts=texts))  # fmt: skip
            if slow and len(f.trail[i]) >= 2:
                trail = LinePrimitive(
                    type=LinePrimitiveLineType.LineStrip,
                    pose=c["origin"],
                    thickness=0.01,
                    points=list(f.trail[i]),
                    color=line,
                )
                entities.append(SceneEntity(timestamp=ts, frame_id="world", id=f"trail/{d}",
                                            lines=[trail]))  # fmt: skip
        if slow and s.workspace_lo_m is not None and s.workspace_hi_m is not None:
            lo, hi = s.workspace_lo_m, s.workspace_hi_m
            corners = [(x, y, z) for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                       for z in (lo[2], hi[2])]  # fmt: skip
            # the 12 edges: corner pairs that differ in one coordinate
            edges = [(a, b) for a in range(8) for b in range(a + 1, 8)
                     if sum(p != q for p, q in zip(corners[a], corners[b], strict=True))
                     == 1]  # fmt: skip
            pts = [Point3(x=k[0], y=k[1], z=k[2])
                   for a, b in edges for k in (corners[a], corners[b])]  # fmt: skip
            entities.append(self._workspace(ts, lo, hi, pts))
        return SceneUpdate(entities=entities)

    def _ellipsoid_size(self, drone: str) -> Any:
        size = self._ellipsoid_sizes.get(drone, _UNKNOWN)
        if size is _UNKNOWN:
            from foxglove.messages import Vector3

            r = self.scene_spec.radii_of(drone)  # the sphere's size is its diameter per axis
            size = None if r is None else Vector3(x=2 * r[0], y=2 * r[1], z=2 * r[2])
            self._ellipsoid_sizes[drone] = size
        return size

    def _workspace(self, ts: Any, lo: Sequence[float], hi: Sequence[float], pts: list[Any]) -> Any:
        from foxglove.messages import (
            Color,
            CubePrimitive,
            LinePrimitive,
            LinePrimitiveLineType,
            Pose,
            SceneEntity,
            Vector3,
        )

        identity = self._consts()["identity"]
        centre = Vector3(x=(lo[0] + hi[0]) / 2, y=(lo[1] + hi[1]) / 2, z=(lo[2] + hi[2]) / 2)
        size = Vector3(x=hi[0] - lo[0], y=hi[1] - lo[1], z=hi[2] - lo[2])
        return SceneEntity(
            timestamp=ts, frame_id="world", id="workspace",
            cubes=[CubePrimitive(pose=Pose(position=centre, orientation=identity), size=size,
                                 color=Color(r=0.3, g=0.5, b=1.0, a=0.04))],
            lines=[LinePrimitive(type=LinePrimitiveLineType.LineList, pose=self._consts()["origin"],
                                 thickness=0.01, points=pts,
                                 color=Color(r=0.3, g=0.5, b=1.0, a=0.8))],
        )  # fmt: skip

    def _consts(self) -> dict[str, Any]:
        """The scene's unchanging SDK objects, built once (colours per mode, sizes, poses)."""
        if self._scene_consts is None:
            from foxglove.messages import Color, Pose, Quaternion, Vector3

            identity = Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)
            colours: dict[str | None, tuple[Any, ...]] = {}
            for mode, (r, g, b) in [*MODE_COLOURS.items(), (None, (1.0, 1.0, 1.0))]:
                colours[mode] = tuple(
                    Color(r=r, g=g, b=b, a=a) for a in (1.0, 0.6, ELLIPSOID_ALPHA)
                )
            self._scene_consts = {
                "identity": identity,
                "origin": Pose(position=Vector3(x=0.0, y=0.0, z=0.0), orientation=identity),
                "body": Vector3(x=0.1, y=0.1, z=0.04),
                "ref_size": Vector3(x=0.04, y=0.04, z=0.04),
                "ref_colour": Color(r=1.0, g=1.0, b=1.0, a=0.8),
                "white": Color(r=1.0, g=1.0, b=1.0, a=1.0),
                "conflict": Color(r=1.0, g=0.1, b=0.1, a=CONFLICT_ALPHA),
                "colours": colours,
            }
        return self._scene_consts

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

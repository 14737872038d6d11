"""The fleet file: one YAML document describing a fleet, its controller and its mission.

Loaded once with ``load_fleet(path)`` and passed down. Every model rejects unknown keys (a typo
must fail, never be ignored), every number has bounds, NaN and infinity are rejected, and YAML
duplicate keys are an error. A ``ConfigError`` names the file, the field path and the reason::

    configs/bad.yaml: drones[2].radio_uri: 'radio://0/80/2M' is not radio://<n>/<channel>/...

Structure (see ``configs/fleet.yaml`` for a commented example)::

    name        fleet name, one key segment (letters, digits, _ and -)
    zenoh       the station's Zenoh session (default: router on tcp/127.0.0.1:7447)
    controller  explicit MPC parameters (paper values by default)
    workspace   the box every reference and every drone must stay in
    mission     take-off height, a trajectory (circle | square | setpoint | waypoints), land
    separation  the separation ellipsoid between drones and the margin kept for tracking errors
    sim         settings of the simulator process (only used by sim drones)
    drones      list of sim or crazyflie drones, discriminated by ``kind``
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Annotated, Any, Literal, Self

import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    PrivateAttr,
    ValidationError,
    field_validator,
    model_validator,
)

from station.errors import ConfigError
from station.messages import Name

Vec2 = tuple[float, float]
Vec3 = tuple[float, float, float]
PositiveFloat = Annotated[float, Field(gt=0)]

RADIO_URI_PATTERN = r"^radio://\d+/(\d{1,3})/(250K|1M|2M)/([0-9A-Fa-f]{10})$"

MIN_SEPARATION_M = 0.2
"""Least distance between two drones' initial positions (a Crazyflie is ~0.1 m across)."""


PWM_MIN = 10001
"""Lowest PWM sent while flying ("next to no power" in cflib's docstring)."""
PWM_MAX = 60000
"""Highest PWM sent (the firmware's rpyt decoder caps the thrust at 60000)."""

ENDPOINT_PROTOCOLS = ("tcp", "udp", "tls", "quic", "unixsock-stream", "ws")


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)


# --- zenoh --------------------------------------------------------------------------------------


class ZenohSettings(BaseModel):
    """How one process joins the Zenoh network.

    ``lease_ms`` is the transport lease this session announces: a peer that hears nothing from
    it for that long (a frozen or unplugged process) closes the link and its liveliness tokens
    disappear. ``connect_timeout_ms`` bounds how long opening a session waits for its
    ``connect`` endpoints (-1: wait forever); a client that cannot reach its router by then
    fails with ``BusError``. Once connected, a lost link is retried every 200 ms.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    mode: Literal["peer", "client", "router"] = "router"
    listen: list[str] = Field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    connect: list[str] = Field(default_factory=list)
    lease_ms: int = Field(default=1000, ge=100, le=600_000)
    connect_timeout_ms: int = Field(default=5000, ge=-1)

    @field_validator("listen", "connect")
    @classmethod
    def _endpoints(cls, value: list[str]) -> list[str]:
        for endpoint in value:
            proto, sep, addr = endpoint.partition("/")
            if not sep or proto not in ENDPOINT_PROTOCOLS or not addr:
                raise ValueError(
                    f"endpoint {endpoint!r} is not '<protocol>/<address>' with protocol one of "
                    f"{', '.join(ENDPOINT_PROTOCOLS)} (e.g. 'tcp/127.0.0.1:7447')"
                )
        return value

    @model_validator(mode="after")
    def _client_connects(self) -> Self:
        if self.mode == "client" and not self.connect:
            raise ValueError("a client must have at least one 'connect' endpoint")
        if self.mode == "client" and self.listen:
            raise ValueError("a client cannot 'listen': set listen: [] or use mode peer/router")
        return self

    def client_of(self) -> ZenohSettings:
        """Settings for a worker process that connects as a client to this (router) session."""
        if not self.listen:
            raise ValueError("this session listens nowhere: there is nothing to connect to")
        return ZenohSettings(
            mode="client",
            listen=[],
            connect=list(self.listen),
            lease_ms=self.lease_ms,
            connect_timeout_ms=self.connect_timeout_ms,
        )


# --- controller, workspace --------------------------------------------------------------------


class ControllerSettings(_Strict):
    """Parameters of the per-axis explicit MPC (spec ``method.md`` sections 3-8).

    ``p_err_max_m`` and ``v_err_max_mps`` bound the tracking error (state constraint X of the
    per-axis problem, applied to position/velocity error from the reference). The defaults are
    the paper's pbar = 1.5 m and vbar = (1, 1, 1.5) m/s: they keep a set-point 0.6-0.9 m away
    (paper Test 1) inside the law's feasible set. Tighter bounds give smaller laws but a drone
    knocked further than that from its reference has no admissible input and is held/landed.
    """

    horizon: int = Field(default=30, ge=1, le=200, description="prediction horizon Np (steps)")
    ts_s: float = Field(default=0.1, gt=0.0, le=1.0, description="sampling period (s)")
    q: tuple[PositiveFloat, PositiveFloat] = Field(default=(50.0, 5.0), description="Q = diag(q)")
    r: float = Field(default=10.0, gt=0.0, description="R (input weight)")
    tmax_g: float = Field(default=1.45, gt=1.0, le=4.0, description="Tmax as a multiple of g")
    eps_max_rad: float = Field(
        default=0.1745, gt=0.0, lt=math.pi / 4, description="roll/pitch bound"
    )
    l1: int = Field(
        default=9, ge=4, le=64,
        description="Vc~ approximation: angles per ring (9 = 8 distinct headings, x-y symmetric)",
    )  # fmt: skip
    l2: int = Field(default=3, ge=2, le=32, description="Vc~ approximation: rings")
    p_err_max_m: tuple[PositiveFloat, PositiveFloat, PositiveFloat] = (1.5, 1.5, 1.5)
    v_err_max_mps: tuple[PositiveFloat, PositiveFloat, PositiveFloat] = (1.0, 1.0, 1.5)
    stale_state_s: float = Field(
        default=0.3, gt=0.0, le=5.0, description="a drone whose newest state is older is held"
    )

    @model_validator(mode="after")
    def _stale_after_a_period(self) -> Self:
        if self.stale_state_s <= self.ts_s:
            raise ValueError(
                f"stale_state_s ({self.stale_state_s}) must exceed ts_s ({self.ts_s}): "
                "otherwise every state is stale by the next tick"
            )
        return self


class Workspace(_Strict):
    """The axis-aligned box (m, motion-capture frame, z up) the fleet must stay in."""

    lo_m: Vec3 = (-2.0, -2.0, 0.0)
    hi_m: Vec3 = (2.0, 2.0, 2.5)

    @model_validator(mode="after")
    def _ordered(self) -> Self:
        for axis, lo, hi in zip("xyz", self.lo_m, self.hi_m, strict=True):
            if not lo < hi:
                raise ValueError(f"lo_m must be below hi_m on every axis; {axis}: {lo} >= {hi}")
        return self

    def contains(self, p: Sequence[float], margin_m: float = 0.0) -> bool:
        return all(
            lo + margin_m <= c <= hi - margin_m
            for c, lo, hi in zip(p, self.lo_m, self.hi_m, strict=True)
        )

    def violation(self, p: Sequence[float]) -> str:
        """Which axis of ``p`` is outside, as text ('' if inside)."""
        for axis, c, lo, hi in zip("xyz", p, self.lo_m, self.hi_m, strict=True):
            if not lo <= c <= hi:
                return f"{axis} = {c:g} is outside [{lo:g}, {hi:g}]"
        return ""


# --- separation -------------------------------------------------------------------------------

SEPARATION_RADII_M: Vec3 = (0.12, 0.12, 0.3)
"""Default separation ellipsoid (m): Crazyswarm's values for Crazyflies, tall in z because a
drone's downwash disturbs one below it."""


class SeparationSettings(_Strict):
    """How far apart two drones must stay (``station.mission.separation``).

    Two drones i, j are apart when ``||(p_i - p_j) / r|| >= 1`` (per-axis division): the
    centre of one is outside the other's axis-aligned ellipsoid of radii ``r``. A drone may
    override ``radii_m`` (``drones[k].separation_radii_m``); a pair uses the larger radius of
    the two on each axis. ``margin_m`` is the position tracking error (Euclidean, per drone)
    the plan leaves room for: the references must stay ``1 + 2 margin_m / min(r)`` apart in
    the normalized distance. ``horizon_s`` is how far ahead the in-flight monitor predicts
    (constant velocity).
    """

    radii_m: tuple[PositiveFloat, PositiveFloat, PositiveFloat] = SEPARATION_RADII_M
    margin_m: float = Field(default=0.05, ge=0.0, le=1.0)
    horizon_s: float = Field(default=1.0, gt=0.0, le=10.0)


# --- mission ----------------------------------------------------------------------------------


class CircleTrajectory(_Strict):
    """The fleet on one circle at constant altitude, spread evenly by phase."""

    shape: Literal["circle"]
    center_m: Vec2 = (0.0, 0.0)
    radius_m: float = Field(gt=0.0)
    altitude_m: float = Field(gt=0.0)
    period_s: float = Field(gt=0.0, description="one lap at cruise speed")
    direction: Literal["cw", "ccw"] = "ccw"
    laps: float = Field(default=2.0, gt=0.0)
    spin_s: float = Field(default=2.0, ge=0.0, description="smooth spin-up/down from rest")


class SquareTrajectory(_Strict):
    """Four (or n) drones in a square formation whose centre follows a circle."""

    shape: Literal["square"]
    center_m: Vec2 = (0.0, 0.0)
    side_m: float = Field(gt=0.0, description="side of the formation square")
    path_radius_m: float = Field(gt=0.0, description="radius of the formation centre's circle")
    altitude_m: float = Field(gt=0.0)
    period_s: float = Field(gt=0.0)
    direction: Literal["cw", "ccw"] = "ccw"
    laps: float = Field(default=1.0, gt=0.0)
    spin_s: float = Field(default=2.0, ge=0.0)


class SetpointTrajectory(_Strict):
    """Go to a target and hold it: ``target_m`` (one drone) or ``targets_m`` per drone id."""

    shape: Literal["setpoint"]
    target_m: Vec3 | None = None
    targets_m: dict[Name, Vec3] | None = None
    hold_s: float = Field(default=10.0, gt=0.0)

    @model_validator(mode="after")
    def _one_target_form(self) -> Self:
        if (self.target_m is None) == (self.targets_m is None):
            raise ValueError("give exactly one of target_m (one drone) or targets_m (per drone)")
        return self


class WaypointsTrajectory(_Strict):
    """Rest-to-rest path through waypoints: ``points_m`` (one drone) or ``points_by_drone_m``."""

    shape: Literal["waypoints"]
    points_m: list[Vec3] | None = Field(default=None, min_length=2)
    points_by_drone_m: dict[Name, Annotated[list[Vec3], Field(min_length=2)]] | None = None
    speed_mps: float = Field(default=0.5, gt=0.0, le=3.0)

    @model_validator(mode="after")
    def _one_points_form(self) -> Self:
        if (self.points_m is None) == (self.points_by_drone_m is None):
            raise ValueError(
                "give exactly one of points_m (one drone) or points_by_drone_m (per drone)"
            )
        return self


Trajectory = Annotated[
    CircleTrajectory | SquareTrajectory | SetpointTrajectory | WaypointsTrajectory,
    Field(discriminator="shape"),
]


class Mission(_Strict):
    takeoff_height_m: float = Field(default=1.0, gt=0.0)
    trajectory: Trajectory
    land: bool = True


# --- drones -----------------------------------------------------------------------------------


class _DroneBase(_Strict):
    id: Name
    initial_pos_m: Vec3
    mass_kg: float = Field(default=0.033, gt=0.0, le=2.0)
    hover_pwm: int = Field(default=42000, gt=PWM_MIN, lt=PWM_MAX)
    pose_source: Literal["mocap", "onboard"] = "mocap"
    separation_radii_m: tuple[PositiveFloat, PositiveFloat, PositiveFloat] | None = Field(
        default=None, description="this drone's separation ellipsoid (default: the fleet's)"
    )


class SimDrone(_DroneBase):
    """A simulated Crazyflie (run by the simulator process)."""

    kind: Literal["sim"]
    attitude_tau_s: float = Field(default=0.05, ge=0.0, le=1.0, description="attitude loop lag")
    noise_pos_m: float = Field(default=0.0, ge=0.0, le=0.5, description="position noise std")
    wind_mps2: Vec3 = (0.0, 0.0, 0.0)
    latency_s: float = Field(default=0.0, ge=0.0, le=1.0, description="state and setpoint delay")


class CrazyflieDrone(_DroneBase):
    """A real Crazyflie reached through a Crazyradio."""

    kind: Literal["crazyflie"]
    radio_uri: str

    @field_validator("radio_uri")
    @classmethod
    def _uri(cls, uri: str) -> str:
        m = re.fullmatch(RADIO_URI_PATTERN, uri)
        if m is None:
            raise ValueError(
                f"{uri!r} is not radio://<n>/<channel>/<rate>/<address> with rate 250K|1M|2M "
                "and a 10-hex-digit address, e.g. radio://0/80/2M/E7E7E7E701"
            )
        if int(m.group(1)) > 125:
            raise ValueError(f"{uri!r}: radio channel {m.group(1)} is above 125")
        return uri


Drone = Annotated[SimDrone | CrazyflieDrone, Field(discriminator="kind")]


class SimSettings(_Strict):
    """The simulator process."""

    state_rate_hz: float = Field(default=100.0, gt=0.0, le=1000.0)
    physics_substeps: int = Field(default=10, ge=1, le=1000, description="physics steps per state")
    seed: int = Field(default=0, ge=0)


# --- fleet ------------------------------------------------------------------------------------


class Fleet(_Strict):
    """A whole fleet file. Cross-field rules are checked here, at load time."""

    name: Name
    zenoh: ZenohSettings = Field(default_factory=lambda: ZenohSettings())
    controller: ControllerSettings = Field(default_factory=lambda: ControllerSettings())
    workspace: Workspace = Field(default_factory=lambda: Workspace())
    mission: Mission
    sim: SimSettings = Field(default_factory=lambda: SimSettings())
    separation: SeparationSettings = Field(default_factory=lambda: SeparationSettings())
    drones: list[Drone] = Field(min_length=1)

    _source_path: str | None = PrivateAttr(None)
    _source_text: str | None = PrivateAttr(None)

    @property
    def drone_ids(self) -> list[str]:
        return [d.id for d in self.drones]

    @property
    def source_path(self) -> str | None:
        """The file this fleet was loaded from (None if built in code)."""
        return self._source_path

    @property
    def source_text(self) -> str | None:
        """The text of that file, as read (for the recording's metadata)."""
        return self._source_text

    @property
    def separation_radii_m(self) -> list[Vec3]:
        """Each drone's separation ellipsoid radii (m), in fleet order."""
        own = self.separation.radii_m
        return [d.separation_radii_m or own for d in self.drones]

    def drone(self, drone_id: str) -> SimDrone | CrazyflieDrone:
        for d in self.drones:
            if d.id == drone_id:
                return d
        raise KeyError(drone_id)

    @model_validator(mode="after")
    def _fleet_rules(self) -> Self:
        self._check_drones()
        self._check_mission()
        return self

    def _check_drones(self) -> None:
        seen_id: dict[str, int] = {}
        seen_uri: dict[str, int] = {}
        for i, d in enumerate(self.drones):
            if d.id in seen_id:
                raise ValueError(
                    f"drones[{i}].id: duplicate drone id {d.id!r} (also drones[{seen_id[d.id]}])"
                )
            seen_id[d.id] = i
            if isinstance(d, CrazyflieDrone):
                # Crazyradio addresses are case-insensitive: compare normalized.
                uri = d.radio_uri.upper()
                if uri in seen_uri:
                    raise ValueError(
                        f"drones[{i}].radio_uri: {d.radio_uri!r} is also the uri of "
                        f"drones[{seen_uri[uri]}]"
                    )
                seen_uri[uri] = i
            where = self.workspace.violation(d.initial_pos_m)
            if where:
                raise ValueError(f"drones[{i}].initial_pos_m: outside the workspace ({where})")
        for i, a in enumerate(self.drones):
            for j in range(i):
                dist = math.dist(a.initial_pos_m, self.drones[j].initial_pos_m)
                if dist < MIN_SEPARATION_M:
                    raise ValueError(
                        f"drones[{i}].initial_pos_m: {dist:.3f} m from drones[{j}] "
                        f"(at least {MIN_SEPARATION_M} m apart)"
                    )

    def _check_mission(self) -> None:
        ws, ids = self.workspace, set(self.drone_ids)
        if not self.mission.takeoff_height_m < ws.hi_m[2]:
            raise ValueError(
                f"mission.takeoff_height_m: {self.mission.takeoff_height_m} is not below "
                f"the workspace ceiling {ws.hi_m[2]}"
            )
        t = self.mission.trajectory
        path = "mission.trajectory"

        def inside(field: str, p: Sequence[float]) -> None:
            where = ws.violation(p)
            if where:
                raise ValueError(f"{path}.{field}: outside the workspace ({where})")

        def per_drone(field: str, keys: set[str]) -> None:
            if keys != ids:
                missing, extra = sorted(ids - keys), sorted(keys - ids)
                raise ValueError(
                    f"{path}.{field}: needs exactly one entry per drone id"
                    + (f"; missing {missing}" if missing else "")
                    + (f"; unknown {extra}" if extra else "")
                )

        def single_drone(field: str) -> None:
            if len(ids) > 1:
                raise ValueError(
                    f"{path}.{field}: one shared target for {len(ids)} drones would make them "
                    "collide; give one per drone"
                )

        if isinstance(t, (CircleTrajectory, SquareTrajectory)):
            reach = (
                t.radius_m
                if isinstance(t, CircleTrajectory)
                else t.path_radius_m + t.side_m / math.sqrt(2.0)
            )
            cx, cy = t.center_m
            for corner in ((cx - reach, cy - reach), (cx + reach, cy + reach)):
                inside("center_m", (*corner, t.altitude_m))
        elif isinstance(t, SetpointTrajectory):
            if t.target_m is not None:
                single_drone("target_m")
                inside("target_m", t.target_m)
            if t.targets_m is not None:
                per_drone("targets_m", set(t.targets_m))
                for drone_id, p in t.targets_m.items():
                    inside(f"targets_m.{drone_id}", p)
        elif isinstance(t, WaypointsTrajectory):
            if t.points_m is not None:
                single_drone("points_m")
                for k, p in enumerate(t.points_m):
                    inside(f"points_m[{k}]", p)
            if t.points_by_drone_m is not None:
                per_drone("points_by_drone_m", set(t.points_by_drone_m))
                for drone_id, pts in t.points_by_drone_m.items():
                    for k, p in enumerate(pts):
                        inside(f"points_by_drone_m.{drone_id}[{k}]", p)


# --- loading ----------------------------------------------------------------------------------


class _UniqueKeyLoader(yaml.SafeLoader):
    """``yaml.SafeLoader`` that rejects a key repeated in one mapping (safe_load keeps the
    last one silently, which hides typos as surely as an unknown key would)."""


def _construct_mapping(loader: _UniqueKeyLoader, node: yaml.MappingNode) -> dict[Any, Any]:
    loader.flatten_mapping(node)
    out: dict[Any, Any] = {}
    for key_node, value_node in node.value:
        key = loader.construct_object(key_node, deep=True)
        if key in out:
            raise yaml.constructor.ConstructorError(
                "while constructing a mapping",
                node.start_mark,
                f"found duplicate key {key!r}",
                key_node.start_mark,
            )
        out[key] = loader.construct_object(value_node, deep=True)
    return out


_UniqueKeyLoader.add_constructor(
    yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG,
    _construct_mapping,  # type: ignore[arg-type]
)

# Tags of the discriminated unions: pydantic puts the tag in the error location
# (drones.2.crazyflie.radio_uri); users wrote drones[2].radio_uri.
_UNION_TAGS = {
    "drones": {"sim", "crazyflie"},
    "trajectory": {"circle", "square", "setpoint", "waypoints"},
}


def _path_of(loc: tuple[int | str, ...]) -> str:
    """``('drones', 2, 'crazyflie', 'radio_uri')`` -> ``drones[2].radio_uri``."""
    parts: list[str] = []
    skip_tag_of: str | None = None
    for i, part in enumerate(loc):
        if skip_tag_of is not None:
            tags = _UNION_TAGS[skip_tag_of]
            skip_tag_of = None
            if isinstance(part, str) and part in tags:
                continue
        if isinstance(part, int):
            parts.append(f"[{part}]")
            if i >= 1 and loc[i - 1] == "drones":
                skip_tag_of = "drones"
        else:
            parts.append(f".{part}" if parts else part)
            if part == "trajectory":
                skip_tag_of = "trajectory"
    return "".join(parts)


def _reason(err: Any) -> str:
    msg = str(err["msg"])
    for prefix in ("Value error, ", "Assertion failed, "):
        if msg.startswith(prefix):
            msg = msg[len(prefix) :]
    return msg


def format_validation_error(source: str, exc: ValidationError) -> str:
    """One line per error: ``<source>: <field path>: <reason>``."""
    lines = []
    for err in exc.errors(include_url=False):
        path = _path_of(tuple(err["loc"]))
        reason = _reason(err)
        if err["type"] == "missing" and err["loc"] and isinstance(err["loc"][-1], int):
            reason = "too few values"  # a short vector: pydantic reports its first absent item
        elif err["type"] == "missing":
            reason = "required field is missing"
        elif err["type"] == "extra_forbidden":
            reason = "unknown key (check the spelling; unknown keys are never ignored)"
        if not path:
            # Fleet-level rules put the path at the start of their own message.
            lines.append(f"{source}: {reason}")
        else:
            lines.append(f"{source}: {path}: {reason}")
    return "\n".join(lines)


def parse_fleet(data: Any, source: str = "<fleet>") -> Fleet:
    """Validate an already-parsed fleet document (a dict); ``source`` names it in errors."""
    if not isinstance(data, dict):
        kind = "empty" if data is None else f"a {type(data).__name__}, not a mapping"
        raise ConfigError(f"{source}: the fleet file is {kind}")
    try:
        return Fleet.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(format_validation_error(source, exc)) from None


def load_fleet(path: str | os.PathLike[str]) -> Fleet:
    """Read, parse and validate a fleet file.

    Raises
    ------
    ConfigError
        The file cannot be read, is not YAML, or does not describe a valid fleet. The message
        names the file, the field path (e.g. ``drones[2].radio_uri``) and the reason; with
        several errors, one per line.
    """
    source = os.fspath(path)
    try:
        text = Path(source).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{source}: cannot read the fleet file: {exc}") from None
    try:
        data = yaml.load(text, Loader=_UniqueKeyLoader)  # noqa: S506 (a SafeLoader subclass)
    except yaml.YAMLError as exc:
        raise ConfigError(f"{source}: not valid YAML: {exc}") from None
    fleet = parse_fleet(data, source)
    fleet._source_path = source
    fleet._source_text = text
    return fleet

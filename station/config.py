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
    mocap       optional: the motion-capture bridge (system, host, rate; see ``MocapSettings``)
    security    optional: credentials file, TLS, remote access (see ``SecuritySettings``)
    drones      list of sim or crazyflie drones, discriminated by ``kind``
    shards      optional: several station processes, each owning part of the fleet
                (``ShardSettings``; every drone in exactly one shard)
    routers     optional: Zenoh routers of the machines without a shard (simulator or radio
                hosts), by name (``station router --name NAME``)

Network exposure: ``zenoh.listen`` endpoints must be on the loopback interface unless the file
has a ``security`` section with ``allow_remote: true`` and TLS; ``0.0.0.0`` or a LAN address
without them is a ``ConfigError`` naming ``zenoh.listen``.

Limits: whatever a fleet file says must be something a laptop can plan and fly, so sizes are
bounded (``MAX_DRONES``, ``MAX_LAPS``, ``MAX_PERIOD_S``, ``MAX_MISSION_S``, ``MAX_WORKSPACE_M``,
...), and the file itself must be a regular file of at most ``MAX_FLEET_FILE_BYTES`` nested at
most ``MAX_YAML_DEPTH`` levels deep (checked before it is opened or while it is parsed, so a
FIFO, ``/dev/zero`` or a 100k-deep document is a ``ConfigError``, never a hang or a
traceback). YAML merge keys (``<<: *anchor``) work; a key written twice in one mapping is an
error.
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Sequence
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

from station.errors import ConfigError, names
from station.messages import Name
from station.netconfig import (  # re-exported: part of the fleet file's model
    ENDPOINT_PROTOCOLS as ENDPOINT_PROTOCOLS,
)
from station.netconfig import RESERVED_USERS as RESERVED_USERS
from station.netconfig import SecuritySettings as SecuritySettings
from station.netconfig import TlsSettings as TlsSettings
from station.netconfig import ZenohSettings as ZenohSettings
from station.netconfig import check_exposure as check_exposure
from station.netconfig import is_loopback_endpoint as is_loopback_endpoint
from station.textfiles import (
    UniqueKeyLoader,
    read_credentials_file,
    read_small_text_file,
)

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


# Sizes: each limit is far beyond any real flight (a Crazyflie battery lasts ~7 minutes) and
# low enough that planning the mission stays a matter of seconds and megabytes.
MAX_DRONES = 10_000
"""Most drones in one fleet (one station is benchmarked up to 1000, the separation machinery
and the planning up to 10,000: ``bench/bench_separation.py``; more drones: shards)."""
MAX_LAPS = 100.0
"""Most laps of a circle or square trajectory."""
MAX_PERIOD_S = 600.0
"""Longest lap period, spin-up, hold or other single duration in a trajectory (s)."""
MAX_MISSION_S = 3600.0
"""Longest trajectory (laps x period + spin-up and down, hold, or waypoint path / speed) (s)."""
MAX_WAYPOINTS = 1000
"""Most waypoints per drone."""
MAX_WORKSPACE_M = 100.0
"""Largest absolute workspace coordinate (m)."""
MIN_WAYPOINT_SPEED_MPS = 0.01
"""Slowest waypoint cruise speed (m/s)."""


Coordinate = Annotated[float, Field(ge=-MAX_WORKSPACE_M, le=MAX_WORKSPACE_M)]
Duration = Annotated[float, Field(gt=0.0, le=MAX_PERIOD_S)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)


# --- controller, workspace --------------------------------------------------------------------


class HoverEstimate(_Strict):
    """Offset-free altitude: an online estimate of each drone's hover-thrust error.

    The station estimates each drone's thrust scale theta (its thrust is 1 + theta times what
    ``hover_pwm`` / ``mass_kg`` say; a heavier drone has theta < 0) from the measured
    acceleration against the flat input sent: the first sample above ``above_ground_m``
    calibrates it, the next ones average, then a first-order filter of
    ``time_constant_s`` follows it (station/control/disturbance.py). The vertical
    disturbance d = theta (v3 + g) is subtracted from the reference input. The tracking box is
    built with room for -``heavier_g`` g <= d <= ``lighter_g`` g, so the inputs stay certified
    in U; an estimate that reaches a bound is held there and reported.
    The room is one-sided on purpose: room for a lighter drone (less thrust) narrows the
    x-y box (Vc~ is a cone pointing down), room for a heavier one hardly costs anything.
    """

    enabled: bool = Field(default=True, description="estimate and compensate (false: off)")
    heavier_g: float = Field(
        default=0.15,
        ge=0.0,
        le=0.5,
        description="the estimate covers a hover thrust up to this much (in g) above what "
        "hover_pwm gives: 0.15, a drone up to 15 % heavier than believed",
    )
    lighter_g: float = Field(
        default=0.05,
        ge=0.0,
        le=0.5,
        description="... and up to this much below it (a drone up to 5 % lighter)",
    )
    time_constant_s: float = Field(
        default=1.0, ge=0.1, le=60.0, description="time constant of the estimate's filter"
    )
    above_ground_m: float = Field(
        default=0.1,
        ge=0.0,
        le=2.0,
        description="the estimate learns only above this height over the floor (the floor "
        "carries a drone that is still on it)",
    )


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
    tmax_g: float = Field(
        default=1.42,
        gt=1.0,
        le=4.0,
        description="Tmax as a multiple of g; at most PWM_MAX / hover_pwm of every drone "
        "(1.428 at the default hover_pwm 42000; the paper's 1.45 asks for more than that)",
    )
    eps_max_rad: float = Field(
        default=0.1745, gt=0.0, lt=math.pi / 4, description="roll/pitch bound"
    )
    tmin_g: float = Field(
        default=0.6,
        ge=0.0,
        lt=1.0,
        description="minimum thrust in flight, in g, part of U: the firmware calls a flying "
        "drone that measures under 0.5 g for over 1 s a crash; 0.6 g keeps a drone up to "
        "20 % heavier than its hover_pwm says above 0.5 g (0: the paper's U)",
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
    hover_estimate: HoverEstimate = Field(default_factory=lambda: HoverEstimate())

    @model_validator(mode="after")
    def _tmin_below_the_ring(self) -> Self:
        ring_g = self.tmax_g * math.cos(self.eps_max_rad)
        if self.tmin_g >= ring_g:
            raise ValueError(
                f"tmin_g ({self.tmin_g}) must be below tmax_g cos(eps_max_rad) = {ring_g:.4f}: "
                "the thrust a drone at full tilt can use"
            )
        return self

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

    lo_m: tuple[Coordinate, Coordinate, Coordinate] = (-2.0, -2.0, 0.0)
    hi_m: tuple[Coordinate, Coordinate, Coordinate] = (2.0, 2.0, 2.5)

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
    period_s: Duration = Field(description="one lap at cruise speed")
    direction: Literal["cw", "ccw"] = "ccw"
    laps: float = Field(default=2.0, gt=0.0, le=MAX_LAPS)
    spin_s: float = Field(
        default=2.0, ge=0.0, le=MAX_PERIOD_S, description="smooth spin-up/down from rest"
    )


class SquareTrajectory(_Strict):
    """Four (or n) drones in a square formation whose centre follows a circle."""

    shape: Literal["square"]
    center_m: Vec2 = (0.0, 0.0)
    side_m: float = Field(gt=0.0, description="side of the formation square")
    path_radius_m: float = Field(gt=0.0, description="radius of the formation centre's circle")
    altitude_m: float = Field(gt=0.0)
    period_s: Duration
    direction: Literal["cw", "ccw"] = "ccw"
    laps: float = Field(default=1.0, gt=0.0, le=MAX_LAPS)
    spin_s: float = Field(default=2.0, ge=0.0, le=MAX_PERIOD_S)


class SetpointTrajectory(_Strict):
    """Go to a target and hold it: ``target_m`` (one drone) or ``targets_m`` per drone id."""

    shape: Literal["setpoint"]
    target_m: Vec3 | None = None
    targets_m: dict[Name, Vec3] | None = None
    hold_s: float = Field(default=10.0, gt=0.0, le=MAX_MISSION_S)

    @model_validator(mode="after")
    def _one_target_form(self) -> Self:
        if (self.target_m is None) == (self.targets_m is None):
            raise ValueError("give exactly one of target_m (one drone) or targets_m (per drone)")
        return self


class WaypointsTrajectory(_Strict):
    """Rest-to-rest path through waypoints: ``points_m`` (one drone) or ``points_by_drone_m``."""

    shape: Literal["waypoints"]
    points_m: list[Vec3] | None = Field(default=None, min_length=2, max_length=MAX_WAYPOINTS)
    points_by_drone_m: (
        dict[Name, Annotated[list[Vec3], Field(min_length=2, max_length=MAX_WAYPOINTS)]] | None
    ) = None
    speed_mps: float = Field(default=0.5, ge=MIN_WAYPOINT_SPEED_MPS, le=3.0)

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
    """A simulated Crazyflie (run by the simulator process).

    ``model`` picks the plant: ``first_order`` (drones/sim.py: the exact translational model
    with a first-order attitude and thrust response) or ``firmware`` (drones/firmware.py: the
    cflib packet, the firmware's decoder, PID controller, power distribution and supervisor
    on a rigid-body Crazyflie 2.1; needs ``station firmware build``). ``plant_mass_kg`` is the
    firmware plant's true mass, apart from ``mass_kg`` / ``hover_pwm``, the thrust model the
    station believes.
    """

    kind: Literal["sim"]
    model: Literal["first_order", "firmware"] = "first_order"
    attitude_tau_s: float = Field(default=0.05, ge=0.0, le=1.0, description="attitude loop lag")
    noise_pos_m: float = Field(default=0.0, ge=0.0, le=0.5, description="position noise std")
    wind_mps2: Vec3 = (0.0, 0.0, 0.0)
    latency_s: float = Field(default=0.0, ge=0.0, le=1.0, description="state and setpoint delay")
    plant_mass_kg: float | None = Field(
        default=None, gt=0.0, le=0.1, description="firmware model: true mass (default mass_kg)"
    )

    @model_validator(mode="after")
    def _model_fields(self) -> Self:
        if self.model == "firmware" and "attitude_tau_s" in self.model_fields_set:
            raise ValueError(
                "attitude_tau_s belongs to model first_order; the firmware model runs the "
                "firmware's own attitude controller"
            )
        if self.model == "first_order" and self.plant_mass_kg is not None:
            raise ValueError(
                "plant_mass_kg belongs to model firmware; the first_order model's thrust is "
                "the thrust model itself (mass_kg, hover_pwm)"
            )
        return self


class CrazyflieDrone(_DroneBase):
    """A real Crazyflie reached through a Crazyradio.

    ``requires_arming``: the platform is built with ``CONFIG_MOTORS_REQUIRE_ARMING``
    (Crazyflie 2.1 Brushless, Bolt): the radio worker arms it before take-off and disarms it
    once its motors are off; a Crazyflie 2.1 (brushed) arms itself (default False).
    ``mocap_body``: its rigid body's name in the motion-capture system (default: the drone
    id), used when the fleet has a ``mocap`` section and ``pose_source`` is ``mocap``.
    """

    kind: Literal["crazyflie"]
    radio_uri: str
    requires_arming: bool = False
    mocap_body: str | None = Field(default=None, min_length=1, max_length=64)

    @field_validator("mocap_body")
    @classmethod
    def _body(cls, body: str | None) -> str | None:
        if body is not None and re.fullmatch(MOCAP_BODY_PATTERN, body) is None:
            raise ValueError(
                f"{body!r}: a rigid body name is letters, digits, '_', '-' and '.' only"
            )
        return body

    @property
    def body_name(self) -> str:
        """The rigid body the motion-capture bridge reads for this drone."""
        return self.mocap_body or self.id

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


MOCAP_BODY_PATTERN = r"^[A-Za-z0-9_.-]+$"


class MocapSettings(_Strict):
    """The motion-capture bridge (``python -m drones.mocap``, started by ``station up``).

    It reads the rigid bodies of the Crazyflies whose ``pose_source`` is ``mocap`` (body name
    ``drones[k].mocap_body``, default the drone id) at the system's frame rate, publishes each
    drone's State (velocity from a low-pass filtered difference, yaw from the quaternion) and
    reports bodies lost for over ``lost_after_s``; the radio workers forward each pose to its
    Crazyflie as an external position (cflib ``extpos``) so the on-board estimate follows it.
    ``system`` is a libmotioncapture type; ``mock`` needs no hardware: it serves each drone's
    body at its ``initial_pos_m``, level, every frame (for tests and a dry run).
    """

    system: Literal[
        "vicon", "optitrack", "optitrack_closed_source", "qualisys", "vrpn", "nokov",
        "motionanalysis", "fzmotion", "mock",
    ]  # fmt: skip
    host: str = Field(
        default="localhost", min_length=1, max_length=253, pattern=r"^[A-Za-z0-9_.:-]+$",
        description="the motion-capture server (libmotioncapture's hostname)",
    )  # fmt: skip
    rate_hz: int = Field(
        default=100, ge=1, le=1000, description="the system's frame rate (the mock's frequency)"
    )
    lost_after_s: float = Field(
        default=0.1, gt=0.0, le=1.0, description="a body unseen for longer is reported lost"
    )
    velocity_tau_s: float = Field(
        default=0.02, ge=0.0, le=1.0, description="low-pass time constant of the velocity"
    )
    options: dict[Annotated[str, Field(pattern=r"^[A-Za-z_][A-Za-z0-9_]*$")],
                  Annotated[str, Field(max_length=253)]] = Field(
        default_factory=dict,
        description="further libmotioncapture settings (strings), e.g. port, interface_ip",
    )  # fmt: skip

    @model_validator(mode="after")
    def _no_reserved_options(self) -> Self:
        for key in ("hostname", "frequency", "rigid_bodies"):
            if key in self.options:
                raise ValueError(
                    f"options.{key}: set by the bridge itself (host, rate_hz, the drones' "
                    "bodies); remove it"
                )
        return self


class SimSettings(_Strict):
    """The simulator process."""

    state_rate_hz: float = Field(default=100.0, gt=0.0, le=1000.0)
    physics_substeps: int = Field(default=10, ge=1, le=1000, description="physics steps per state")
    seed: int = Field(default=0, ge=0, le=2**63 - 1)


# --- shards -----------------------------------------------------------------------------------


class ShardSettings(_Strict):
    """One station process of a sharded fleet (``station up --shard NAME``).

    It owns ``drones`` (a list of ids) or the drones whose id matches ``match`` (a glob with
    ``*`` for any characters, like a Zenoh chunk with ``$*``: ``"a*"``). ``zenoh``: its router
    session; default: the fleet's ``zenoh`` with each listen port moved up by the shard's
    index in the file, every shard after the first connecting to the first one's endpoints.
    """

    drones: list[Name] | None = Field(default=None, min_length=1, max_length=MAX_DRONES)
    match: str | None = Field(default=None, pattern=r"^[A-Za-z0-9_*-]{1,64}$")
    zenoh: ZenohSettings | None = None

    @model_validator(mode="after")
    def _one_form(self) -> Self:
        if (self.drones is None) == (self.match is None):
            raise ValueError("give exactly one of drones (a list of ids) or match (a glob)")
        if self.zenoh is not None and self.zenoh.mode != "router":
            raise ValueError("zenoh.mode: a shard's session is its machine's router: mode router")
        return self

    def owns(self, drone_id: str) -> bool:
        if self.drones is not None:
            return drone_id in self.drones
        pattern = "".join(".*" if c == "*" else re.escape(c) for c in self.match or "")
        return re.fullmatch(pattern, drone_id) is not None


def _moved_port(endpoint: str, offset: int) -> str:
    """``tcp/127.0.0.1:7447`` moved by ``offset`` -> ``tcp/127.0.0.1:7448``."""
    m = re.fullmatch(r"(.*:)(\d+)([#?].*)?", endpoint)
    if m is None:
        return endpoint  # a unix socket: no port
    port = int(m.group(2)) + offset
    return f"{m.group(1)}{port}{m.group(3) or ''}"


class RecordingSettings(_Strict):
    """What the log keeps (``station.io.recorder``)."""

    state_decimation: int = Field(
        default=1, ge=1, le=1000,
        description="record one state in N received, per drone (frames: per worker)",
    )  # fmt: skip


# --- fleet ------------------------------------------------------------------------------------


class Fleet(_Strict):
    """A whole fleet file. Cross-field rules are checked here, at load time."""

    name: Name
    zenoh: ZenohSettings = Field(default_factory=lambda: ZenohSettings())
    controller: ControllerSettings = Field(default_factory=lambda: ControllerSettings())
    workspace: Workspace = Field(default_factory=lambda: Workspace())
    mission: Mission
    sim: SimSettings = Field(default_factory=lambda: SimSettings())
    security: SecuritySettings | None = None
    mocap: MocapSettings | None = None
    separation: SeparationSettings = Field(default_factory=lambda: SeparationSettings())
    recording: RecordingSettings = Field(default_factory=lambda: RecordingSettings())
    drones: list[Drone] = Field(min_length=1, max_length=MAX_DRONES)
    shards: dict[Name, ShardSettings] | None = Field(default=None, min_length=1, max_length=64)
    routers: dict[Name, ZenohSettings] = Field(default_factory=dict, max_length=64)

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

    @property
    def mocap_drones(self) -> list[CrazyflieDrone]:
        """The Crazyflies the motion-capture bridge serves (none without a ``mocap`` section)."""
        if self.mocap is None:
            return []
        return [
            d for d in self.drones if isinstance(d, CrazyflieDrone) and d.pose_source == "mocap"
        ]

    def drone(self, drone_id: str) -> SimDrone | CrazyflieDrone:
        for d in self.drones:
            if d.id == drone_id:
                return d
        raise KeyError(drone_id)

    def shard_of(self, drone_id: str) -> str | None:
        """The shard owning ``drone_id`` (None for a fleet without shards)."""
        for name, shard in (self.shards or {}).items():
            if shard.owns(drone_id):
                return name
        return None

    def shard_drones(self, shard: str) -> list[str]:
        """The ids of the drones ``shard`` owns, in fleet order (KeyError: no such shard)."""
        s = (self.shards or {})[shard]
        return [d.id for d in self.drones if s.owns(d.id)]

    def shard_zenoh(self, shard: str) -> ZenohSettings:
        """The router session of ``shard`` (its own, or derived: see ``ShardSettings``)."""
        names = list(self.shards or {})
        own = (self.shards or {})[shard].zenoh
        if own is not None:
            return own
        k = names.index(shard)
        first = [_moved_port(e, 0) for e in self.zenoh.listen]
        return self.zenoh.model_copy(
            update={
                "mode": "router",
                "listen": [_moved_port(e, k) for e in self.zenoh.listen],
                "connect": [*self.zenoh.connect, *(first if k > 0 else [])],
            }
        )

    @model_validator(mode="after")
    def _fleet_rules(self) -> Self:
        self._check_network()
        self._check_drones()
        self._check_mocap()
        self._check_mission()
        self._check_shards()
        return self

    def _check_mocap(self) -> None:
        bodies: dict[str, int] = {}
        for i, d in enumerate(self.drones):
            if not isinstance(d, CrazyflieDrone):
                continue
            if d.mocap_body is not None and d.pose_source != "mocap":
                raise ValueError(
                    f"drones[{i}].mocap_body: drone {d.id!r} has pose_source {d.pose_source}; "
                    "a rigid body is read only for pose_source mocap"
                )
            if d.pose_source == "mocap":
                if d.body_name in bodies:
                    raise ValueError(
                        f"drones[{i}].mocap_body: rigid body {d.body_name!r} is also the body "
                        f"of drones[{bodies[d.body_name]}]"
                    )
                bodies[d.body_name] = i
        if self.mocap is not None and not self.mocap_drones:
            raise ValueError(
                "mocap: no crazyflie drone has pose_source mocap: the bridge would serve none "
                "(remove the section, or set pose_source: mocap)"
            )

    def _check_network(self) -> None:
        check_exposure(self.zenoh, self.security)
        for name, router in self.routers.items():
            check_exposure(router, self.security, prefix=f"routers.{name}.")

    def _check_shards(self) -> None:
        if self.shards is None:
            return
        if self.mocap_drones:
            raise ValueError(
                "shards: a fleet with a motion-capture bridge (mocap section) cannot be sharded "
                "yet: one bridge serves the whole fleet"
            )
        ids = set(self.drone_ids)
        for name, shard in self.shards.items():
            if name in self.routers:
                raise ValueError(f"shards.{name}: {name!r} is also the name of routers.{name}")
            for i, listed in enumerate(shard.drones or []):
                if listed not in ids:
                    raise ValueError(f"shards.{name}.drones[{i}]: no drone with id {listed!r}")
            if not self.shard_drones(name):
                what = f"match {shard.match!r}" if shard.match is not None else "its list"
                raise ValueError(f"shards.{name}: owns no drone ({what} names none)")
            if shard.zenoh is not None:
                check_exposure(shard.zenoh, self.security, prefix=f"shards.{name}.zenoh.")
        radios: dict[int, str] = {}
        for d in self.drones:
            owners = [n for n, s in self.shards.items() if s.owns(d.id)]
            if len(owners) > 1:
                raise ValueError(
                    f"shards: drone {d.id!r} is in shards {' and '.join(owners)} (every drone "
                    "belongs to exactly one shard)"
                )
            if not owners:
                raise ValueError(
                    f"shards: drone {d.id!r} is in no shard (every drone belongs to exactly "
                    "one shard: add it to a shard's drones or match)"
                )
            if isinstance(d, CrazyflieDrone):
                m = re.match(r"radio://(\d+)/", d.radio_uri)
                k = int(m.group(1)) if m else -1
                if radios.setdefault(k, owners[0]) != owners[0]:
                    raise ValueError(
                        f"shards: drone {d.id!r} (shard {owners[0]}) is on Crazyradio {k} of "
                        f"shard {radios[k]}: one radio is opened by one process"
                    )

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
            reach_g = PWM_MAX / d.hover_pwm  # the thrust model's T at the PWM ceiling, in g
            if self.controller.tmax_g > reach_g + 1e-12:
                raise ValueError(
                    f"controller.tmax_g: {self.controller.tmax_g} g is more than drone "
                    f"{d.id!r} can give: PWM {PWM_MAX} is {reach_g:.4f} g through its thrust "
                    f"model (hover_pwm {d.hover_pwm}); set tmax_g <= "
                    f"{math.floor(reach_g * 1000) / 1000}"
                )
        # Two drones closer than MIN_SEPARATION_M lie in neighbouring cells of that size: each
        # drone is compared with the earlier ones in the 27 cells around it (O(n), not every
        # pair: 10,000 drones), the first pair reported as a loop over every pair would.
        cells: dict[tuple[int, ...], list[int]] = {}
        for i, a in enumerate(self.drones):
            cell = tuple(math.floor(x / MIN_SEPARATION_M) for x in a.initial_pos_m)
            near = [
                j
                for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1)
                for j in cells.get((cell[0] + dx, cell[1] + dy, cell[2] + dz), ())
                if math.dist(a.initial_pos_m, self.drones[j].initial_pos_m) < MIN_SEPARATION_M
            ]  # fmt: skip
            if near:
                j = min(near)
                dist = math.dist(a.initial_pos_m, self.drones[j].initial_pos_m)
                raise ValueError(
                    f"drones[{i}].initial_pos_m: {dist:.3f} m from drones[{j}] "
                    f"(at least {MIN_SEPARATION_M} m apart)"
                )
            cells.setdefault(cell, []).append(i)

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
                    + (f"; missing {names(missing)}" if missing else "")
                    + (f"; unknown {names(extra)}" if extra else "")
                )

        def single_drone(field: str) -> None:
            if len(ids) > 1:
                raise ValueError(
                    f"{path}.{field}: one shared target for {len(ids)} drones would make them "
                    "collide; give one per drone"
                )

        duration_s = _trajectory_duration_s(t)
        if duration_s > MAX_MISSION_S:
            raise ValueError(
                f"{path}: the trajectory would last about {duration_s:.3g} s, over the limit "
                f"of {MAX_MISSION_S:g} s (MAX_MISSION_S)"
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


def _trajectory_duration_s(t: CircleTrajectory | SquareTrajectory | SetpointTrajectory |
                           WaypointsTrajectory) -> float:  # fmt: skip
    """A lower estimate of how long ``t`` lasts (s): enough to refuse an absurd mission."""
    if isinstance(t, (CircleTrajectory, SquareTrajectory)):
        return t.laps * t.period_s + 2.0 * t.spin_s
    if isinstance(t, SetpointTrajectory):
        return t.hold_s
    paths = [t.points_m] if t.points_m is not None else list((t.points_by_drone_m or {}).values())
    longest_m = max(
        (sum(math.dist(a, b) for a, b in zip(pts, pts[1:], strict=False)) for pts in paths),
        default=0.0,
    )
    return longest_m / t.speed_mps


# --- loading ----------------------------------------------------------------------------------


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


def parse_fleet(data: Any, source: str = "<fleet>", base_dir: str | None = None) -> Fleet:
    """Validate an already-parsed fleet document (a dict); ``source`` names it in errors.

    ``base_dir``: the directory relative paths in the document (``security.credentials_file``,
    TLS files) are relative to; None leaves them as written.
    """
    if not isinstance(data, dict):
        kind = "empty" if data is None else f"a {type(data).__name__}, not a mapping"
        raise ConfigError(f"{source}: the fleet file is {kind}")
    try:
        return Fleet.model_validate(data, context={"base_dir": base_dir})
    except ValidationError as exc:
        raise ConfigError(format_validation_error(source, exc)) from None


# --- security files ---------------------------------------------------------------------------


def check_security_files(fleet: Fleet, source: str) -> None:
    """Check the files a fleet's ``security`` section names (exist, private where secret).

    Raises ``ConfigError`` naming ``source``, the field and the file.
    """
    sec = fleet.security
    if sec is None:
        return

    def check(field: str, path: str, what: str, private: bool) -> None:
        try:
            if what == "credentials file":
                read_credentials_file(path)
            else:
                read_small_text_file(path, what, private=private)
        except ConfigError as exc:
            raise ConfigError(f"{source}: security.{field}: {exc}") from None

    check("credentials_file", sec.credentials_file, "credentials file", True)
    if sec.tls is not None:
        check("tls.ca_file", sec.tls.ca_file, "CA certificate", False)
        check("tls.cert_file", sec.tls.cert_file, "certificate", False)
        check("tls.key_file", sec.tls.key_file, "private key", True)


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
    text = read_small_text_file(source, "fleet file")
    try:
        data = yaml.load(text, Loader=UniqueKeyLoader)  # noqa: S506 (a SafeLoader subclass)
    except yaml.YAMLError as exc:
        raise ConfigError(f"{source}: not valid YAML: {exc}") from None
    except RecursionError:  # a backstop: MAX_YAML_DEPTH is checked long before
        raise ConfigError(f"{source}: not valid YAML: nested too deeply") from None
    fleet = parse_fleet(data, source, base_dir=os.path.dirname(os.path.abspath(source)))
    check_security_files(fleet, source)
    fleet._source_path = source
    fleet._source_text = text
    return fleet

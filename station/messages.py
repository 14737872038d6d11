"""Versioned wire messages: JSON bytes on the bus, validated on receipt.

Every message carries ``v`` (the schema version, currently 1), ``seq`` (a per-sender counter),
``stamp_ns`` (integer nanoseconds of the sender's clock when the content was valid) and the
``drone`` it concerns. Models are strict: a wrong type, a missing or extra field, a NaN or an
infinity is rejected, never coerced.

    State     worker  -> station   position, velocity, yaw of one drone
    Setpoint  station -> worker    attitude/thrust input (and the flat input v) + the mode
    Status    worker  -> station   link state, battery, free text
    Command   anyone  -> station   start / land / stop, for one drone or the whole fleet

Wire format::

    payload = encode(State(seq=1, stamp_ns=t, drone="cf1", pos_m=(0, 0, 1), ...))
    state = decode(State, payload)    # raises station.errors.MessageError, never anything else

Keys (one namespace per fleet; ``@`` chunks are verbatim in Zenoh, so ``swarm/f/*/state``
never matches ``swarm/f/@alive/...``)::

    swarm/<fleet>/<drone>/state | setpoint | status
    swarm/<fleet>/@alive/<worker>          liveliness token of a worker process
    swarm/<fleet>/@alive/station           liveliness token of the station
    swarm/<fleet>/@command                 Command messages

What the station echoes for watchers (``station monitor``), the same JSON as its log records
(``station.io.recorder``), on the keys ``station replay --publish`` uses::

    swarm/<fleet>/<drone>/reference | input    the reference and the controller's input per tick
    swarm/<fleet>/@station/tick                one Tick record per control period
"""

from __future__ import annotations

import json
import re
from typing import Annotated, Any, Literal, TypeVar, get_args

import pydantic
from pydantic import BaseModel, ConfigDict, Field

from station.errors import MessageError

SCHEMA_VERSION: Literal[1] = 1

NAME_PATTERN = r"^[A-Za-z0-9_-]+$"
_NAME_RE = re.compile(NAME_PATTERN)

Name = Annotated[str, Field(pattern=NAME_PATTERN, min_length=1, max_length=64)]
"""A fleet, drone or worker name: one key segment of letters, digits, ``_`` and ``-``."""

Vec3 = tuple[float, float, float]

Mode = Literal["waiting", "takeoff", "tracking", "hold", "landing", "landed", "stopped"]
"""The per-drone mode the station commands (carried by every Setpoint)."""

MODES: tuple[Mode, ...] = get_args(Mode)
"""Every mode, in the order of their int codes (``station.mission.modes``)."""
MOTORS_OFF_MODES: frozenset[Mode] = frozenset({"waiting", "landed", "stopped"})
"""Modes whose setpoints mean motors off (thrust 0)."""
AIRBORNE_MODES: frozenset[Mode] = frozenset(MODES) - MOTORS_OFF_MODES
"""Modes in which the station flies the drone on its laws (takeoff, tracking, hold, landing)."""
TERMINAL_MODES: frozenset[Mode] = frozenset({"landed", "stopped"})
"""Modes a drone never leaves by itself: the run is over for it."""
FAULT_MODES: frozenset[Mode] = frozenset({"hold", "stopped"})
"""Modes entered only on a fault or an emergency stop."""

Link = Literal["connecting", "up", "lost", "closed"]


class _Message(BaseModel):
    # strict: no "1" -> 1, no True -> 1.0; allow_inf_nan=False: reject NaN/inf on every float.
    # frozen: a received message is a value, not shared mutable state.
    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False, frozen=True)

    v: Literal[1] = SCHEMA_VERSION
    seq: int = Field(ge=0)
    stamp_ns: int = Field(ge=0)


class State(_Message):
    """Estimated state of one drone (world frame, ENU, metres, seconds, radians)."""

    drone: Name
    pos_m: Vec3
    vel_mps: Vec3
    yaw_rad: float


class Setpoint(_Message):
    """Input for one drone: normalized thrust (m/s^2), roll, pitch (rad), yaw rate (rad/s).

    ``v_mps2`` is the flat input (the commanded acceleration) the input was computed from; it is
    carried for logging and for simulators that integrate the flat model.
    """

    drone: Name
    thrust_mps2: float
    roll_rad: float
    pitch_rad: float
    yawrate_rad_s: float
    v_mps2: Vec3
    mode: Mode


class Status(_Message):
    """Health of one drone link, sent by its worker (on change and about once a second)."""

    drone: Name
    link: Link
    battery_v: float | None = None
    detail: str = ""


class Command(_Message):
    """An operator command; ``drone=None`` addresses the whole fleet."""

    command: Literal["start", "land", "stop"]
    drone: Name | None = None


MESSAGE_TYPES: tuple[type[_Message], ...] = (State, Setpoint, Status, Command)

M = TypeVar("M", bound=_Message)


def encode(msg: _Message) -> bytes:
    """Serialize a message to compact JSON bytes (the wire and MCAP payload)."""
    return msg.__pydantic_serializer__.to_json(msg)


def decode(cls: type[M], payload: bytes) -> M:
    """Parse and validate ``payload`` as a ``cls`` message.

    Raises
    ------
    MessageError
        On any malformed input: not bytes, bad JSON, wrong version, missing or extra field,
        wrong type, out-of-range or non-finite number. The message names the type and fields.
    """
    try:
        return cls.model_validate_json(payload)
    except pydantic.ValidationError as exc:
        raise MessageError(_describe(cls, exc)) from None
    except Exception as exc:  # e.g. a non-bytes payload: still a malformed message
        raise MessageError(f"{cls.__name__}: cannot decode payload: {exc}") from None


def _describe(cls: type[_Message], exc: pydantic.ValidationError) -> str:
    errors = exc.errors(include_url=False, include_input=False)
    for err in errors:
        if err["loc"] == ("v",):
            return f"{cls.__name__}: unsupported schema version (this station reads v=1)"
    parts = []
    for err in errors[:5]:
        where = ".".join(str(p) for p in err["loc"]) or "<payload>"
        parts.append(f"{where}: {err['msg']}")
    more = f" (+{len(errors) - 5} more)" if len(errors) > 5 else ""
    return f"invalid {cls.__name__}: " + "; ".join(parts) + more


def json_schemas() -> dict[str, dict[str, Any]]:
    """JSON schemas of the wire messages, by message name (for MCAP channels)."""
    return {cls.__name__: cls.model_json_schema(mode="serialization") for cls in MESSAGE_TYPES}


def json_schema_bytes(cls: type[_Message]) -> bytes:
    """The JSON schema of one message type, as UTF-8 bytes."""
    return json.dumps(cls.model_json_schema(mode="serialization")).encode()


# --- keys -------------------------------------------------------------------------------------


def check_name(name: str, what: str = "name") -> str:
    """Return ``name`` if it is a valid key segment, else raise ``ValueError`` naming it."""
    if not isinstance(name, str) or not _NAME_RE.fullmatch(name) or len(name) > 64:
        raise ValueError(
            f"invalid {what} {name!r}: use 1-64 letters, digits, '_' or '-' (it is a key segment)"
        )
    return name


def fleet_prefix(fleet: str) -> str:
    """``swarm/<fleet>``."""
    return f"swarm/{check_name(fleet, 'fleet name')}"


def _drone_key(fleet: str, drone: str, leaf: str) -> str:
    # "*" is accepted as the drone to build a subscription expression for the whole fleet.
    if drone != "*":
        check_name(drone, "drone id")
    return f"{fleet_prefix(fleet)}/{drone}/{leaf}"


def state_key(fleet: str, drone: str) -> str:
    """``swarm/<fleet>/<drone>/state`` (``drone="*"``: every drone)."""
    return _drone_key(fleet, drone, "state")


def setpoint_key(fleet: str, drone: str) -> str:
    """``swarm/<fleet>/<drone>/setpoint`` (``drone="*"``: every drone)."""
    return _drone_key(fleet, drone, "setpoint")


def status_key(fleet: str, drone: str) -> str:
    """``swarm/<fleet>/<drone>/status`` (``drone="*"``: every drone)."""
    return _drone_key(fleet, drone, "status")


def worker_alive_key(fleet: str, worker: str) -> str:
    """``swarm/<fleet>/@alive/<worker>`` (``worker="*"``: every token, station included)."""
    if worker != "*":
        check_name(worker, "worker name")
        if worker == "station":
            raise ValueError("the worker name 'station' is reserved for the station's own token")
    return f"{fleet_prefix(fleet)}/@alive/{worker}"


def station_alive_key(fleet: str) -> str:
    """``swarm/<fleet>/@alive/station``."""
    return f"{fleet_prefix(fleet)}/@alive/station"


def command_key(fleet: str) -> str:
    """``swarm/<fleet>/@command``."""
    return f"{fleet_prefix(fleet)}/@command"


def drone_record_key(fleet: str, drone: str, leaf: str) -> str:
    """``swarm/<fleet>/<drone>/<leaf>`` for an echoed record (``reference``, ``input``)."""
    return _drone_key(fleet, drone, check_name(leaf, "topic leaf"))


def station_record_key(fleet: str, leaf: str) -> str:
    """``swarm/<fleet>/@station/<leaf>`` (``tick``: the station's tick records)."""
    return f"{fleet_prefix(fleet)}/@station/{check_name(leaf, 'topic leaf')}"


def drone_of_key(key: str) -> str:
    """The drone segment of a ``swarm/<fleet>/<drone>/<leaf>`` key.

    Raises ``MessageError`` when the key does not have that shape.
    """
    parts = key.split("/")
    if len(parts) != 4 or parts[0] != "swarm" or not _NAME_RE.fullmatch(parts[2]):
        raise MessageError(f"not a per-drone key: {key!r}")
    return parts[2]

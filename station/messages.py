"""Versioned wire messages: JSON bytes on the bus, validated on receipt.

Every message carries ``v`` (the schema version, currently 1), ``seq`` (a per-sender counter),
``stamp_ns`` (integer nanoseconds of the sender's clock when the content was valid) and the
``drone`` it concerns. Models are strict: a wrong type, a missing or extra field, a NaN or an
infinity is rejected, never coerced.

Everything a sender controls is bounded, so that no payload can make a receiver overflow or
grow without limit: ``seq`` and ``stamp_ns`` lie in ``[0, 2**63 - 1]`` (``MAX_INT``: they fit
an int64 and ``time.monotonic_ns()`` arithmetic), text fields have a maximal length, and
``decode`` refuses payloads over ``MAX_PAYLOAD_BYTES`` (64 KiB) before parsing them; JSON
nested deeper than the parser's limit is refused too. ``decode`` raises ``MessageError`` and
nothing else for any input.

    State     worker  -> station   position, velocity, yaw of one drone
    Setpoint  station -> worker    attitude/thrust input (and the flat input v) + the mode
    Status    worker  -> station   link state, battery, free text
    Command   anyone  -> station   start / land / stop, for one drone or the whole fleet
    StateFrame     worker -> station   the States of many drones of one worker, one instant
    SetpointBatch  station -> worker   the Setpoints of many drones of one worker, one tick

Wire format::

    payload = encode(State(seq=1, stamp_ns=t, drone="cf1", pos_m=(0, 0, 1), ...))
    state = decode(State, payload)    # raises station.errors.MessageError, never anything else

Keys (one namespace per fleet; ``@`` chunks are verbatim in Zenoh, so ``swarm/f/*/state``
never matches ``swarm/f/@alive/...``)::

    swarm/<fleet>/<drone>/state | setpoint | status
    swarm/<fleet>/@alive/<worker>          liveliness token of a worker process
    swarm/<fleet>/@alive/station/<id>      liveliness token of the station (its sender id)
    swarm/<fleet>/@command                 Command messages
    swarm/<fleet>/@worker/<worker>/states     StateFrame messages of a multi-drone worker
    swarm/<fleet>/@worker/<worker>/setpoints  SetpointBatch messages to it

A process that serves many drones (the simulator process) publishes their states as frames
and receives their setpoints as batches: one message per period instead of one per drone
(at most ``MAX_FRAME_DRONES`` drones per message; more drones: several messages per period on
the same key). Single-drone workers keep the per-drone keys. A frame's numbers are packed
(``pack_rows``: base64 of little-endian float64 rows), which costs a fraction of a JSON
number list to encode and decode (``bench/bench_messages.py``).

What the station echoes for watchers (``station monitor``), the same JSON as its log records
(``station.io.recorder``), on the keys ``station replay --publish`` uses::

    swarm/<fleet>/<drone>/reference | input    the reference and the controller's input per tick
    swarm/<fleet>/@station/tick                one Tick record per control period
    swarm/<fleet>/@station/echo                the references and inputs of all drones of
                                               one tick as one message (``encode_echo_frame``)

``station up``'s echo sends the references and inputs as echo frames (one put per tick
instead of two per drone); ``station replay --publish`` uses the per-drone keys; a monitor
reads both.
"""

from __future__ import annotations

import base64
import binascii
import json
import re
import secrets
from collections.abc import Sequence
from typing import Annotated, Any, ClassVar, Literal, Self, TypeVar, get_args

import numpy as np
import numpy.typing as npt
import pydantic
from pydantic import BaseModel, ConfigDict, Field, PrivateAttr, ValidationInfo, model_validator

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

MAX_INT = 2**63 - 1
"""Largest ``seq`` or ``stamp_ns`` (int64): 2**63 ns is 292 years, any real clock stays below."""

MAX_PAYLOAD_BYTES = 64 * 1024
"""Largest payload ``decode`` parses; real messages are 150-400 bytes."""

MAX_DETAIL_CHARS = 1000
"""Longest ``Status.detail`` text."""

WireInt = Annotated[int, Field(ge=0, le=MAX_INT)]

SenderId = Annotated[str, Field(pattern=r"^[0-9a-f]{0,32}$")]
"""A process's session id on the wire: lowercase hex, at most 32 characters."""


def new_sender_id() -> str:
    """A fresh random session id for one process run (64 bits, 16 hex characters)."""
    return secrets.token_hex(8)


class _Message(BaseModel):
    # strict: no "1" -> 1, no True -> 1.0; allow_inf_nan=False: reject NaN/inf on every float.
    # frozen: a received message is a value, not shared mutable state.
    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False, frozen=True)

    v: Literal[1] = SCHEMA_VERSION
    seq: WireInt
    stamp_ns: WireInt
    sender: SenderId = ""
    """The sending process's session id (``new_sender_id``): ``seq`` counts per sender, and a
    worker follows the one station whose setpoints it serves. Empty in logs of older versions."""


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
    detail: str = Field(default="", max_length=MAX_DETAIL_CHARS)


class Command(_Message):
    """An operator command; ``drone=None`` addresses the whole fleet."""

    command: Literal["start", "land", "stop"]
    drone: Name | None = None


MAX_FRAME_DRONES = 400
"""Most drones in one StateFrame or SetpointBatch: with 64-character names ~57 KB, under
``MAX_PAYLOAD_BYTES`` (short names: ~33 KB)."""

FRAME_COLUMNS = ("x_m", "y_m", "z_m", "vx_mps", "vy_mps", "vz_mps", "yaw_rad")
"""The columns of a StateFrame's rows (one row per drone)."""
BATCH_COLUMNS = ("thrust_mps2", "roll_rad", "pitch_rad", "yawrate_rad_s", "vx_mps2", "vy_mps2",
                 "vz_mps2")  # fmt: skip
"""The columns of a SetpointBatch's rows (one row per drone); the modes are apart."""

FloatRows = npt.NDArray[np.float64]


def pack_rows(rows: npt.ArrayLike) -> str:
    """(n, k) floats as the text a frame carries: base64 of little-endian float64, row-major."""
    a = np.ascontiguousarray(rows, dtype="<f8")
    return base64.b64encode(a.tobytes()).decode("ascii")


def unpack_rows(data: str, n: int, k: int) -> FloatRows:
    """The (n, k) float64 rows of ``pack_rows`` text; ValueError if it is not that (finite)."""
    size = 8 * n * k
    if len(data) != 4 * ((size + 2) // 3):
        raise ValueError(f"data has {len(data)} characters, {n} rows of {k} float64 need "
                         f"{4 * ((size + 2) // 3)}")  # fmt: skip
    try:
        # not validate=True (5x slower): at the exact length, any character out of the
        # alphabet (which b64decode skips) leaves too few bytes and is refused below
        raw = base64.b64decode(data)
    except (binascii.Error, ValueError, UnicodeEncodeError):
        raise ValueError("data is not base64") from None
    if len(raw) != size:
        raise ValueError(f"data is not base64 of {n} rows of {k} float64")
    a = np.frombuffer(raw, dtype="<f8").reshape(n, k).astype(np.float64)
    if not np.all(np.isfinite(a)):
        raise ValueError("data holds a NaN or an infinity")
    return a


class _Decoded:
    """The rows of a frame's ``data``, kept from its validation, with the text they came from
    (a copy with another ``data``, ``model_copy(update=...)``, decodes its own). They follow
    from the fields, so two frames with equal fields hold equal rows: this never decides
    equality. Not pickled (nor deep-copied): a copy decodes its text when asked."""

    __slots__ = ("rows", "src")

    def __init__(self, rows: FloatRows | None = None, src: str | None = None) -> None:
        self.rows, self.src = rows, src

    def __eq__(self, other: object) -> bool:
        return isinstance(other, _Decoded)

    __hash__ = None  # type: ignore[assignment]

    def __reduce__(self) -> tuple[type[_Decoded], tuple[()]]:
        return (_Decoded, ())


_ROWS_CONTEXT = object()
"""Validation context key of ``_Frame.of_rows`` (private: no caller's context has it): the
array ``data`` was packed from."""


def _check_rows_shape(rows: FloatRows, shape: tuple[int, int]) -> None:
    """ValueError unless ``rows`` has ``shape`` (drones, columns) and only finite numbers: the
    check of a frame's rows where its sender made them (``of_rows``, ``FrameEncoder``)."""
    if rows.shape != shape:
        raise ValueError(f"rows of shape {rows.shape} for {shape[0]} drones of "
                         f"{shape[1]} columns")  # fmt: skip
    if not np.all(np.isfinite(rows)):
        raise ValueError("data holds a NaN or an infinity")


class _Frame(_Message):
    worker: Name
    drones: tuple[Name, ...] = Field(min_length=1, max_length=MAX_FRAME_DRONES)
    data: str = Field(max_length=MAX_PAYLOAD_BYTES)

    COLUMNS: ClassVar[tuple[str, ...]] = ()
    _decoded: _Decoded = PrivateAttr(default_factory=_Decoded)

    @model_validator(mode="after")
    def _check_rows(self, info: ValidationInfo) -> _Frame:
        if len(set(self.drones)) != len(self.drones):
            raise ValueError("a drone appears twice in drones")
        shape = (len(self.drones), len(self.COLUMNS))
        given = info.context.get(_ROWS_CONTEXT) if isinstance(info.context, dict) else None
        if given is None:  # received: decode (and check) the text once, keep the rows
            rows = unpack_rows(self.data, *shape)
        else:  # built by of_rows from these very rows: check them, not their text
            rows = given
            _check_rows_shape(rows, shape)
        rows.setflags(write=False)
        self._decoded = _Decoded(rows, self.data)
        return self

    @classmethod
    def of_rows(cls, rows: npt.ArrayLike, **fields: Any) -> Self:
        """The message of ``fields`` with ``data = pack_rows(rows)``, validated like a received
        one (ValidationError likewise) but without decoding the text it just packed (at 400
        drones that decode is most of the validation)."""
        a = np.array(rows, dtype=np.float64)  # a copy: the message keeps it
        return cls.model_validate({**fields, "data": pack_rows(a)}, context={_ROWS_CONTEXT: a})

    def rows(self) -> FloatRows:
        """(n, k) the numbers, one row per drone of ``drones`` (columns: ``*_COLUMNS``);
        read-only (decoded once, at validation)."""
        kept = self._decoded
        if kept.rows is not None and kept.src is self.data:
            return kept.rows
        # made without validation (model_construct), a copy (pickle), or copied with other
        # data (model_copy): decode this text
        rows = unpack_rows(self.data, len(self.drones), len(self.COLUMNS))
        rows.setflags(write=False)
        return rows


class StateFrame(_Frame):
    """The states of several drones of one worker at one instant (``stamp_ns``).

    ``data``: ``pack_rows`` of (n, 7) rows ``FRAME_COLUMNS`` (world frame ENU: m, m/s, rad),
    row ``k`` the drone ``drones[k]``. ``seq`` counts the worker's frames.
    """

    COLUMNS = FRAME_COLUMNS

    def states(self) -> list[State]:
        """The frame as one ``State`` per drone (same seq, stamp and sender)."""
        return [
            State(seq=self.seq, stamp_ns=self.stamp_ns, sender=self.sender, drone=d,
                  pos_m=(r[0], r[1], r[2]), vel_mps=(r[3], r[4], r[5]), yaw_rad=r[6])
            for d, r in zip(self.drones, self.rows().tolist(), strict=True)
        ]  # fmt: skip


class SetpointBatch(_Frame):
    """The setpoints of one tick for several drones of one worker.

    ``data``: ``pack_rows`` of (n, 7) rows ``BATCH_COLUMNS`` (as the fields of ``Setpoint``),
    ``modes``: one digit per drone, its mode's index in ``MODES``. ``seq`` is the tick.
    """

    modes: str = Field(pattern=r"^[0-6]*$", max_length=MAX_FRAME_DRONES)

    COLUMNS = BATCH_COLUMNS

    @model_validator(mode="after")
    def _check_modes(self) -> SetpointBatch:
        if len(self.modes) != len(self.drones):
            raise ValueError(f"{len(self.modes)} modes for {len(self.drones)} drones")
        return self

    def mode_names(self) -> list[Mode]:
        return [MODES[int(c)] for c in self.modes]

    def setpoints(self) -> list[Setpoint]:
        """The batch as one ``Setpoint`` per drone (same seq, stamp and sender)."""
        return [
            Setpoint(seq=self.seq, stamp_ns=self.stamp_ns, sender=self.sender, drone=d,
                     thrust_mps2=r[0], roll_rad=r[1], pitch_rad=r[2], yawrate_rad_s=r[3],
                     v_mps2=(r[4], r[5], r[6]), mode=m)
            for d, r, m in zip(self.drones, self.rows().tolist(), self.mode_names(), strict=True)
        ]  # fmt: skip


class FrameEncoder:
    """The wire bytes of one worker's frames of fixed drones (``StateFrame`` or
    ``SetpointBatch``), period after period: the same bytes as ``encode(kind.of_rows(rows,
    seq=..., stamp_ns=..., **fixed))`` (and ``modes=...`` for a batch), with the fixed fields
    (up to ``MAX_FRAME_DRONES`` names) validated and serialized once, here, and what varies
    checked as the message checks it on every ``encode``: the rows (shape, finite), seq and
    stamp, a batch's modes.

    A simulator of 1,000 drones sends 300 frames a second, and the station 30 batches: validating
    and serializing 334 names each time was a fifth of the simulator's work, and 0.13 ms of
    each batch's 0.17 ms.
    """

    def __init__(
        self, kind: type[StateFrame | SetpointBatch], *, sender: str, worker: str,
        drones: Sequence[str],
    ) -> None:  # fmt: skip
        n = len(drones)
        self.kind = kind
        self.shape = (n, len(kind.COLUMNS))
        zeros = np.zeros(self.shape)
        modes = {"modes": "0" * n} if kind is SetpointBatch else {}
        probe = encode(kind.of_rows(zeros, seq=0, stamp_ns=0, sender=sender, worker=worker,
                                    drones=tuple(drones), **modes))  # fmt: skip
        head = b'{"v":%d,"seq":0,"stamp_ns":0,' % SCHEMA_VERSION
        tail = b'"data":"%s"' % pack_rows(zeros).encode("ascii")
        tail += b',"modes":"%s"}' % (b"0" * n) if modes else b"}"
        if not (probe.startswith(head) and probe.endswith(tail)):  # the serializer changed
            raise MessageError(f"{kind.__name__} no longer serializes as "
                               f"{head!r}...{tail[:9]!r}")  # fmt: skip
        self._fixed = probe[len(head) : len(probe) - len(tail)]

    def encode(self, rows: FloatRows, *, seq: int, stamp_ns: int, modes: bytes = b"") -> bytes:
        """The frame of ``rows`` (n, 7) (and, for a batch, ``modes``: one ASCII digit 0-6 per
        drone); ValueError for rows of another shape or not finite, a ``seq`` / ``stamp_ns``
        out of the wire's range, or modes a batch would refuse, as the message would."""
        a = np.asarray(rows, dtype=np.float64)
        _check_rows_shape(a, self.shape)
        if type(seq) is not int or type(stamp_ns) is not int:  # strict, as the message
            raise ValueError(f"seq and stamp_ns must be int, got {seq!r}, {stamp_ns!r}")
        if not (0 <= seq <= MAX_INT and 0 <= stamp_ns <= MAX_INT):
            raise ValueError(f"seq {seq} or stamp_ns {stamp_ns} out of 0..{MAX_INT}")
        if self.kind is not SetpointBatch:
            if modes:
                raise ValueError(f"a {self.kind.__name__} has no modes")
            after = b""
        elif (
            type(modes) is not bytes
            or len(modes) != self.shape[0]
            or modes.translate(None, b"0123456")
        ):
            raise ValueError(f"modes must be {self.shape[0]} ASCII digits 0-6, got {modes!r:.40}")
        else:
            after = b',"modes":"%s"' % modes
        return b'{"v":%d,"seq":%d,"stamp_ns":%d,%s"data":"%s"%s}' % (
            SCHEMA_VERSION, seq, stamp_ns, self._fixed, pack_rows(a).encode("ascii"), after,
        )  # fmt: skip


MESSAGE_TYPES: tuple[type[_Message], ...] = (
    State, Setpoint, Status, Command, StateFrame, SetpointBatch,
)  # fmt: skip

M = TypeVar("M", bound=_Message)


def encode(msg: _Message) -> bytes:
    """Serialize a message to compact JSON bytes (the wire and MCAP payload)."""
    return msg.__pydantic_serializer__.to_json(msg)


def decode(cls: type[M], payload: bytes) -> M:
    """Parse and validate ``payload`` as a ``cls`` message.

    Raises
    ------
    MessageError
        On any malformed input: not bytes, over ``MAX_PAYLOAD_BYTES``, bad JSON (nesting too
        deep included), wrong version, missing or extra field, wrong type, out-of-range or
        non-finite number. The message names the type and fields.
    """
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise MessageError(f"{cls.__name__}: payload must be bytes, not {type(payload).__name__}")
    size = memoryview(payload).nbytes
    if size > MAX_PAYLOAD_BYTES:
        raise MessageError(
            f"{cls.__name__}: payload of {size} bytes is over the limit of {MAX_PAYLOAD_BYTES}"
        )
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


def station_alive_key(fleet: str, station: str = "*") -> str:
    """``swarm/<fleet>/@alive/station/<station id>`` (``"*"``: every station of the fleet).

    Not matched by ``worker_alive_key(fleet, "*")`` (one chunk): workers' and stations' tokens
    are watched apart.
    """
    if station != "*" and not re.fullmatch(r"[0-9a-f]{1,32}", station):
        raise ValueError(f"a station id is 1-32 lowercase hex characters, got {station!r}")
    return f"{fleet_prefix(fleet)}/@alive/station/{station}"


def command_key(fleet: str) -> str:
    """``swarm/<fleet>/@command``."""
    return f"{fleet_prefix(fleet)}/@command"


def worker_states_key(fleet: str, worker: str) -> str:
    """``swarm/<fleet>/@worker/<worker>/states`` (``worker="*"``: every worker's frames)."""
    if worker != "*":
        check_name(worker, "worker name")
    return f"{fleet_prefix(fleet)}/@worker/{worker}/states"


def worker_setpoints_key(fleet: str, worker: str) -> str:
    """``swarm/<fleet>/@worker/<worker>/setpoints``: the SetpointBatch messages to a worker."""
    if worker != "*":
        check_name(worker, "worker name")
    return f"{fleet_prefix(fleet)}/@worker/{worker}/setpoints"


def worker_of_key(key: str) -> str:
    """The worker segment of a ``swarm/<fleet>/@worker/<worker>/<leaf>`` key (MessageError
    for any other key)."""
    parts = key.split("/") if isinstance(key, str) else []
    if (
        len(parts) != 5
        or parts[0] != "swarm"
        or parts[2] != "@worker"
        or not _NAME_RE.fullmatch(parts[3])
    ):
        raise MessageError(f"not a worker key: {key!r}")
    return parts[3]


_LEAF_TYPES: dict[str, type[_Message]] = {"state": State, "setpoint": Setpoint, "status": Status}
_WORKER_LEAF_TYPES: dict[str, type[_Message]] = {"states": StateFrame, "setpoints": SetpointBatch}


def message_type_of_key(key: str) -> type[_Message]:
    """The message type a fleet key carries: ``.../<drone>/state`` -> ``State``,
    ``setpoint`` -> ``Setpoint``, ``status`` -> ``Status``, ``swarm/<fleet>/@command`` ->
    ``Command``.

    Raises ``MessageError`` for any other key (e.g. a liveliness key).
    """
    parts = key.split("/") if isinstance(key, str) else []
    if len(parts) >= 3 and parts[0] == "swarm" and _NAME_RE.fullmatch(parts[1]):
        if len(parts) == 3 and parts[2] == "@command":
            return Command
        if len(parts) == 4 and _NAME_RE.fullmatch(parts[2]) and parts[3] in _LEAF_TYPES:
            return _LEAF_TYPES[parts[3]]
        if (len(parts) == 5 and parts[2] == "@worker" and _NAME_RE.fullmatch(parts[3])
                and parts[4] in _WORKER_LEAF_TYPES):  # fmt: skip
            return _WORKER_LEAF_TYPES[parts[4]]
    raise MessageError(f"no message type is carried on {key!r}")


def drone_record_key(fleet: str, drone: str, leaf: str) -> str:
    """``swarm/<fleet>/<drone>/<leaf>`` for an echoed record (``reference``, ``input``)."""
    return _drone_key(fleet, drone, check_name(leaf, "topic leaf"))


def station_record_key(fleet: str, leaf: str) -> str:
    """``swarm/<fleet>/@station/<leaf>`` (``tick``: the station's tick records)."""
    return f"{fleet_prefix(fleet)}/@station/{check_name(leaf, 'topic leaf')}"


ECHO_FRAME_MAGIC = b"swarm-echo 1\n"
"""First line of an echo frame (``encode_echo_frame``): the format and its version."""


def echo_frame_key(fleet: str) -> str:
    """``swarm/<fleet>/@station/echo``: one echo frame per tick (``encode_echo_frame``)."""
    return station_record_key(fleet, "echo")


def encode_echo_frame(records: list[tuple[str, bytes]]) -> bytes:
    """One tick's echoed records ``(topic, JSON payload)`` as one message.

    ``ECHO_FRAME_MAGIC``, then one line per record: the log topic (``/<drone>/reference``),
    a tab, the record's JSON as logged (compact JSON holds no raw newline or tab). Raises
    ``MessageError`` for a topic or payload that would break the lines.
    """
    parts = [ECHO_FRAME_MAGIC]
    for topic, payload in records:
        if "\t" in topic or "\n" in topic or b"\n" in payload:
            raise MessageError(f"echo record {topic!r}: a tab or newline breaks the frame")
        parts.append(b"%s\t%s\n" % (topic.encode(), payload))
    return b"".join(parts)


def decode_echo_frame(payload: bytes) -> list[tuple[str, bytes]]:
    """The records of an echo frame, in order; ``MessageError`` if it is not one."""
    if not payload.startswith(ECHO_FRAME_MAGIC):
        raise MessageError("not an echo frame (version line missing)")
    body = payload[len(ECHO_FRAME_MAGIC) :]
    if body and not body.endswith(b"\n"):
        raise MessageError("echo frame truncated (last line unterminated)")
    out = []
    for line in body.split(b"\n")[:-1]:
        topic, sep, rec = line.partition(b"\t")
        if not sep:
            raise MessageError(f"echo frame line without a tab: {line[:60]!r}")
        try:
            out.append((topic.decode(), rec))
        except UnicodeDecodeError as exc:
            raise MessageError(f"echo frame topic not UTF-8: {topic[:60]!r}") from exc
    return out


def drone_of_key(key: str) -> str:
    """The drone segment of a ``swarm/<fleet>/<drone>/<leaf>`` key.

    Raises ``MessageError`` when the key does not have that shape.
    """
    parts = key.split("/")
    if len(parts) != 4 or parts[0] != "swarm" or not _NAME_RE.fullmatch(parts[2]):
        raise MessageError(f"not a per-drone key: {key!r}")
    return parts[2]


# --- scripting the fleet (``station up --interactive``, ``station.client``) ---------------------
#
#     swarm/<fleet>/@request                 Zenoh queryable of the station: a get with a
#                                            Request payload, the reply is an Answer
#     swarm/<fleet>/@operator/<sender>       liveliness token of the connected operator script
#     swarm/<fleet>/@station/event           Event messages: every mode change, with the reason

MAX_SPLINE_COEFS = 2000
"""Most B-spline coefficients per drone in one follow request (64 KiB bounds the payload)."""

RequestKind = Literal["connect", "takeoff", "go_to", "follow", "land", "stop", "hold"]
"""``hold``: brake to rest and stay (also what the station does when its operator is lost)."""


class SplineWire(BaseModel):
    """One drone's trajectory on the wire: one quintic-or-higher B-spline segment.

    ``knots_s`` from 0 to its duration, ``coefs_m`` one (x, y, z) per coefficient, ``degree``.
    """

    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False, frozen=True)

    degree: int = Field(ge=3, le=7)
    knots_s: tuple[float, ...] = Field(max_length=MAX_SPLINE_COEFS + 8)
    coefs_m: tuple[Vec3, ...] = Field(min_length=1, max_length=MAX_SPLINE_COEFS)


class Request(_Message):
    """An operator's request to an interactive station (the payload of a Zenoh get).

    ``drones``: which drones (empty: every drone). ``targets_m``: one per drone of ``drones``
    for ``go_to``. ``trajectory``: one spline per drone of ``drones`` for ``follow``.
    ``height_m`` for ``takeoff``; ``duration_s`` for ``takeoff``, ``go_to`` and ``land``.
    ``sender`` is the operator script's session id (its liveliness token's last chunk).
    """

    request: RequestKind
    drones: tuple[Name, ...] = Field(default=(), max_length=1000)
    height_m: float | None = None
    duration_s: float | None = Field(default=None, gt=0.0, le=3600.0)
    targets_m: tuple[Vec3, ...] = Field(default=(), max_length=1000)
    trajectory: tuple[SplineWire, ...] = Field(default=(), max_length=1000)


class Answer(_Message):
    """The station's answer to a Request (the reply of the get, and ``/station/request`` in
    the log): accepted or refused with the reason; for an accepted motion its planned
    ``duration_s``, the ``time_scale`` applied (1: as asked) and the wall time it ends."""

    request: Request
    accepted: bool
    reason: str = Field(default="", max_length=MAX_DETAIL_CHARS)
    operator: SenderId = ""
    drones: tuple[Name, ...] = ()
    duration_s: float = 0.0
    time_scale: float = 1.0
    done_ns: WireInt = 0


class Event(_Message):
    """A mode change of one drone, with the reason (``swarm/<fleet>/@station/event``)."""

    drone: Name
    old: Mode
    new: Mode
    reason: str = Field(default="", max_length=MAX_DETAIL_CHARS)


def request_key(fleet: str) -> str:
    """``swarm/<fleet>/@request``: the interactive station's queryable."""
    return f"{fleet_prefix(fleet)}/@request"


def operator_alive_key(fleet: str, sender: str = "*") -> str:
    """``swarm/<fleet>/@operator/<sender>``: liveliness token of a connected operator script."""
    if sender != "*":
        check_name(sender, "operator session id")
    return f"{fleet_prefix(fleet)}/@operator/{sender}"


def event_key(fleet: str) -> str:
    """``swarm/<fleet>/@station/event``: the station's mode-change events."""
    return station_record_key(fleet, "event")

"""MCAP recording of a run: JSON messages with jsonschema schemas, readable by Foxglove.

Topics the station writes (schema in brackets)::

    /<drone>/state      [State]       every State received from the drone's worker (wire JSON,
                                      verbatim, log time = arrival), one in N with the fleet
                                      file's ``recording: {state_decimation: N}``
    /@frames/<worker>   [StateFrame]  every frame received from a multi-drone worker
                                      (verbatim; decimated likewise, per worker)
    /<drone>/reference  [Reference]   the reference the controller tracked
    /<drone>/setpoint   [Setpoint]    as sent to the drone worker (wire JSON, verbatim)
    /<drone>/mode       [Mode]        on every mode change, with the reason
    /<drone>/pose       [foxglove.PoseInFrame]  for Foxglove's 3D panel (frame "world")
    /station/tick       [Tick]        one per control period: compute time, overruns
    /station/separation [Separation]  one per control period: closest pair, conflicts
    /station/request    [Answer]      interactive runs: each operator request and its answer

Metadata records: ``fleet`` (the fleet file text) and ``laws`` (hashes of the explicit laws),
written first, so they survive a crash.

Crash safety. Messages are buffered in a chunk (64 KiB before compression) that is written out
when full *and* at least once per ``flush_interval_s`` (1 s): on every ``write`` whose chunk is
older than that, and from a background timer when writes stop. A run killed with SIGKILL (or
a power cut after the OS wrote its cache) therefore loses at most the last ~1 s of messages and
the summary at the end of the file. (Flushing hands the bytes to the OS; it does not fsync.)

Recovering a file cut short. ``read_messages`` and ``read_metadata`` read such a file as it is
(a linear scan that stops at the first incomplete record). To turn it into a complete, indexed
file that every tool opens (Foxglove, ``mcap info``)::

    python -c "from station.io.mcap_read import recover; recover('run.mcap', 'fixed.mcap')"

``recover`` copies every complete schema, channel, message, metadata and attachment record into
a new file and finishes it with a summary. The original is never modified.
"""

from __future__ import annotations

import errno
import json
import logging
import math
import os
import threading
import time
from collections.abc import Iterable, Mapping
from typing import Any, Self

import numpy as np
from pydantic import BaseModel, ConfigDict

from station import messages
from station.errors import StationError

logger = logging.getLogger(__name__)

MCAP_MAGIC = b"\x89MCAP0\r\n"
PROFILE = ""  # JSON channels need no MCAP profile
CHUNK_SIZE = 64 * 1024
FLUSH_INTERVAL_S = 1.0


# --- schemas ----------------------------------------------------------------------------------


class _Record(BaseModel):
    model_config = ConfigDict(extra="forbid")


class ModeRecord(_Record):
    """A mode change of one drone (``/<drone>/mode``)."""

    stamp_ns: int
    mode: messages.Mode
    reason: str


class InputRecord(_Record):
    """What the controller was fed for one drone at one tick (``/<drone>/input``).

    Written per drone per tick from the loop's step result, with ``stamp_ns`` equal to that
    tick's setpoints' stamp, so that ``station replay --check`` re-runs exactly that step
    (including a dead-reckoned state, which no ``/<drone>/state`` message holds).
    """

    stamp_ns: int
    pos_m: messages.Vec3
    vel_mps: messages.Vec3
    yaw_rad: float
    dead_reckoned: bool = False
    state_stamp_ns: int = 0
    dist_mps2: messages.Vec3 = (0.0, 0.0, 0.0)
    """The disturbance (hover-thrust) estimate d_hat compensated: the controller was given
    the reference input ``acc_mps2 - dist_mps2`` (station/control/disturbance.py)."""


def input_record(
    stamp_ns: int,
    pos_m: Any,
    vel_mps: Any,
    yaw_rad: float,
    dead_reckoned: bool,
    state_stamp_ns: int = 0,
    dist_mps2: Any = (0.0, 0.0, 0.0),
) -> dict[str, Any]:
    """An ``InputRecord`` dict; vectors (3,) in m, m/s and m/s^2."""
    return {
        "stamp_ns": int(stamp_ns),
        "pos_m": [float(c) for c in pos_m],
        "vel_mps": [float(c) for c in vel_mps],
        "yaw_rad": float(yaw_rad),
        "dead_reckoned": bool(dead_reckoned),
        "state_stamp_ns": int(state_stamp_ns),
        "dist_mps2": [float(c) for c in dist_mps2],
    }


class ReferenceRecord(_Record):
    """The reference tracked by one drone at ``stamp_ns`` (``/<drone>/reference``)."""

    stamp_ns: int
    pos_m: messages.Vec3
    vel_mps: messages.Vec3
    acc_mps2: messages.Vec3


class TickRecord(_Record):
    """One control period of the station (``/station/tick``)."""

    stamp_ns: int
    seq: int
    compute_ms: float
    overrun: bool
    overruns_total: int
    n_drones: int
    sections_ms: dict[str, float] | None = None
    """Where the tick's work went (ms): intake, step, publish (the setpoints sent), record;
    and ``wait``: how long the tick waited for a late burst of states before it began (not
    work). Absent in logs written before it was added."""


class SeparationConflict(_Record):
    """A pair the separation monitor predicts too close (normalized distances)."""

    a: str
    b: str
    now: float
    predicted: float
    in_s: float


class SeparationRecord(_Record):
    """The separation monitor at one tick (``/station/separation``).

    ``min_normalized`` is the smallest normalized distance of a watched pair now (1 = on the
    ellipsoid; None when no pair is watched: everyone on the ground), ``pair`` that pair.
    """

    stamp_ns: int
    min_normalized: float | None
    pair: list[str]
    conflicts: list[SeparationConflict]


def separation_record(
    stamp_ns: int,
    min_normalized: float | None,
    pair: list[str],
    conflicts: list[tuple[str, str, float, float, float]],
) -> dict[str, Any]:
    """A ``Separation`` dict; conflicts as ``(a, b, now, predicted, in_s)``."""
    return {
        "stamp_ns": int(stamp_ns),
        "min_normalized": None if min_normalized is None else float(min_normalized),
        "pair": list(pair),
        "conflicts": [
            {"a": a, "b": b, "now": float(n), "predicted": float(p), "in_s": float(t)}
            for a, b, n, p, t in conflicts
        ],
    }


def _vector(*names: str) -> dict[str, Any]:
    return {
        "type": "object",
        "properties": {n: {"type": "number"} for n in names},
        "required": list(names),
    }


POSE_IN_FRAME_SCHEMA: dict[str, Any] = {
    "title": "foxglove.PoseInFrame",
    "description": "A timestamped pose for an object or reference frame in 3D space",
    "type": "object",
    "properties": {
        "timestamp": {
            "type": "object",
            "title": "time",
            "properties": {
                "sec": {"type": "integer", "minimum": 0},
                "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999},
            },
            "required": ["sec", "nsec"],
        },
        "frame_id": {"type": "string"},
        "pose": {
            "type": "object",
            "properties": {
                "position": _vector("x", "y", "z"),
                "orientation": _vector("x", "y", "z", "w"),
            },
            "required": ["position", "orientation"],
        },
    },
    "required": ["timestamp", "frame_id", "pose"],
}


def _schemas() -> dict[str, dict[str, Any]]:
    out = messages.json_schemas()
    out["Mode"] = ModeRecord.model_json_schema()
    out["Reference"] = ReferenceRecord.model_json_schema()
    out["Tick"] = TickRecord.model_json_schema()
    out["Input"] = InputRecord.model_json_schema()
    out["Separation"] = SeparationRecord.model_json_schema()
    out["foxglove.PoseInFrame"] = POSE_IN_FRAME_SCHEMA
    out["Answer"] = messages.Answer.model_json_schema(mode="serialization")  # /station/request
    return out


SCHEMAS: dict[str, dict[str, Any]] = _schemas()
"""JSON schema by schema name: State, Setpoint, Status, Command, Mode, Reference, Tick, Input,
Separation, foxglove.PoseInFrame."""


TICK_TOPIC = "/station/tick"
SEPARATION_TOPIC = "/station/separation"
REQUEST_TOPIC = "/station/request"

DRONE_TOPIC_SCHEMAS: dict[str, str] = {
    "state": "State",
    "reference": "Reference",
    "setpoint": "Setpoint",
    "mode": "Mode",
    "pose": "foxglove.PoseInFrame",
    "input": "Input",
    "status": "Status",
}
"""Schema name of each per-drone topic leaf (``/<drone>/<leaf>``)."""


FRAME_TOPIC_PREFIX = "/@frames/"


def frame_topic(worker: str) -> str:
    """``/@frames/<worker>``: the StateFrame messages of one worker (``@``: never a drone)."""
    return FRAME_TOPIC_PREFIX + messages.check_name(worker, "worker name")


def drone_topic(drone: str, leaf: str) -> str:
    """``/<drone>/<leaf>``, for a leaf of ``DRONE_TOPIC_SCHEMAS``."""
    if leaf not in DRONE_TOPIC_SCHEMAS:
        raise ValueError(f"unknown per-drone topic {leaf!r}; known: {sorted(DRONE_TOPIC_SCHEMAS)}")
    return f"/{messages.check_name(drone, 'drone id')}/{leaf}"


def run_metadata(
    fleet_text: str, laws: Mapping[str, str], fleet_path: str | None = None
) -> dict[str, dict[str, str]]:
    """The station's metadata records: ``fleet`` (file text and path) and ``laws`` (hashes)."""
    fleet = {"text": fleet_text}
    if fleet_path is not None:
        fleet["path"] = fleet_path
    return {"fleet": fleet, "laws": {str(k): str(v) for k, v in laws.items()}}


# --- record builders (plain dicts: cheap enough for every tick) -------------------------------


def foxglove_time(stamp_ns: int) -> dict[str, int]:
    """``{"sec", "nsec"}`` of an integer-nanosecond time (Foxglove's ``Time``)."""
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def yaw_quaternion(yaw_rad: float) -> dict[str, float]:
    """Unit quaternion ``{x, y, z, w}`` of a rotation by ``yaw_rad`` about +z."""
    half = 0.5 * float(yaw_rad)
    return {"x": 0.0, "y": 0.0, "z": math.sin(half), "w": math.cos(half)}


def pose_record(
    stamp_ns: int, pos_m: Any, yaw_rad: float, frame_id: str = "world"
) -> dict[str, Any]:
    """A ``foxglove.PoseInFrame`` dict; ``pos_m``: (3,) metres, ``yaw_rad``: heading."""
    x, y, z = (float(c) for c in pos_m)
    return {
        "timestamp": foxglove_time(stamp_ns),
        "frame_id": frame_id,
        "pose": {"position": {"x": x, "y": y, "z": z}, "orientation": yaw_quaternion(yaw_rad)},
    }


def reference_record(stamp_ns: int, pos_m: Any, vel_mps: Any, acc_mps2: Any) -> dict[str, Any]:
    """A ``Reference`` dict; each vector (3,) in m, m/s, m/s^2."""
    return {
        "stamp_ns": int(stamp_ns),
        "pos_m": [float(c) for c in pos_m],
        "vel_mps": [float(c) for c in vel_mps],
        "acc_mps2": [float(c) for c in acc_mps2],
    }


def mode_record(stamp_ns: int, mode: str, reason: str) -> dict[str, Any]:
    """A ``Mode`` dict."""
    return {"stamp_ns": int(stamp_ns), "mode": mode, "reason": reason}


def tick_record(
    stamp_ns: int,
    seq: int,
    compute_ms: float,
    overrun: bool,
    overruns_total: int,
    n_drones: int,
    sections_ms: Mapping[str, float] | None = None,
) -> dict[str, Any]:
    """A ``Tick`` dict (``sections_ms``: where the work went, see ``TickRecord``)."""
    out: dict[str, Any] = {
        "stamp_ns": int(stamp_ns),
        "seq": int(seq),
        "compute_ms": float(compute_ms),
        "overrun": bool(overrun),
        "overruns_total": int(overruns_total),
        "n_drones": int(n_drones),
    }
    if sections_ms is not None:
        out["sections_ms"] = {k: round(float(v), 3) for k, v in sections_ms.items()}
    return out


# --- writing ----------------------------------------------------------------------------------


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"{type(obj).__name__} is not JSON serializable")


def _finite(obj: Any) -> Any:
    """``obj`` with every non-finite float replaced by None (JSON has no NaN)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    return obj


class _SinkErrors(logging.Filter):
    """The Foxglove SDK reports a failed MCAP write only by logging it (``Channel.log`` never
    raises), once per message: this filter, on its logger, keeps the latest text and a count
    and drops the records (at 1,000 drones a full disk would log ~40,000 lines a second).
    The logger is the process's: a ``Recorder`` counts every Foxglove sink's failure as its
    own, so a process records with one (the recording child does; the live view runs in the
    station's process)."""

    LOGGER = "foxglove.log_sink_set"

    def __init__(self) -> None:
        super().__init__()
        self.count = 0
        self.last = ""
        self.installed = False

    def filter(self, record: logging.LogRecord) -> bool:
        text = record.getMessage()
        if "error logging message" not in text:
            return True
        self.last = text
        self.count += 1
        return False

    def install(self) -> None:
        """On the SDK's logger, once, by the first ``Recorder`` of the process (the station's
        process imports this module, the live view's sink errors there stay logged)."""
        if not self.installed:
            logging.getLogger(self.LOGGER).addFilter(self)
            self.installed = True


_SINK_ERRORS = _SinkErrors()


def _no_free_block(path: str) -> bool:
    """The file system of ``path`` has no block left for it (``statvfs``; False if unknown)."""
    try:
        return os.statvfs(os.path.dirname(os.path.abspath(path)) or ".").f_bavail == 0
    except OSError:
        return False


class Recorder:
    """Writes one MCAP file; a context manager whose exit always finishes the file.

    The writer is the Foxglove SDK's (compiled: ~2 us a message, where mcap's pure-Python
    writer took ~7-14 us on this project's machines), in a ``foxglove.Context`` of its own, so
    nothing else in the process (the live view) sees its channels. A message's publish time
    is its log time (the SDK's); the states' and setpoints' own stamps are in their payloads.

    Parameters
    ----------
    path
        Output file (overwritten).
    metadata
        ``{name: {key: value}}`` metadata records, written at the start of the file
        (e.g. ``{"fleet": {"text": ...}, "laws": {"cf1": "sha256:..."}}``).
    chunk_size
        Uncompressed bytes per chunk before it is written out.
    flush_interval_s
        The oldest buffered message is written out after at most about this long.
    compression
        ``"zstd"``, ``"lz4"`` or ``"none"``.

    ``write`` may be called from several threads. A write the file system refuses raises
    ``OSError`` from the ``write`` that made it (or from the next flush), and every later
    ``write`` raises too.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        metadata: Mapping[str, Mapping[str, str]] | None = None,
        *,
        chunk_size: int = CHUNK_SIZE,
        flush_interval_s: float = FLUSH_INTERVAL_S,
        compression: str = "zstd",
    ) -> None:
        import foxglove
        from foxglove.mcap import MCAPCompression, MCAPWriteOptions

        if flush_interval_s <= 0:
            raise ValueError(f"flush_interval_s must be > 0, got {flush_interval_s}")
        kinds = {"zstd": MCAPCompression.Zstd, "lz4": MCAPCompression.Lz4, "none": None}
        if compression not in kinds:
            raise ValueError(f"compression must be one of {sorted(kinds)}, got {compression!r}")
        self.path = os.fspath(path)
        self._flush_interval_ns = int(flush_interval_s * 1e9)
        self._lock = threading.Lock()
        self._schemas: dict[str, Any] = {}
        # topic -> (its channel's compiled ``log``, schema name): ``Channel.log`` is a Python
        # wrapper (an encoding check, isinstance tests) that costs ~1-2 us of the ~4 us a
        # message costs, 4-8 ms a tick at 1,000 drones; every payload here is already bytes
        self._channels: dict[str, tuple[Any, str]] = {}
        self._pending_since_ns: int | None = None  # monotonic time of oldest unflushed message
        self._closed = False
        self._failed: str | None = None
        self.messages_written = 0
        self._foxglove = foxglove
        self._context = foxglove.Context()
        options = MCAPWriteOptions(
            compression=kinds[compression],
            chunk_size=chunk_size,
            compression_threads=0,  # the station's cores are the loop's and the simulator's
            profile=PROFILE,
        )
        # the file system's own refusal (ENOSPC, EACCES, ...) first: the SDK's errors say only
        # "I/O error" (its writer overwrites this probe)
        with open(self.path, "wb") as probe:
            probe.write(MCAP_MAGIC)
        _SINK_ERRORS.install()
        errors_before = _SINK_ERRORS.count
        try:
            self._writer = foxglove.open_mcap(
                self.path, allow_overwrite=True, context=self._context, writer_options=options
            )
        except Exception as exc:
            raise OSError(f"cannot open {self.path}: {exc}") from exc
        try:
            for name, data in (metadata or {}).items():
                self._writer.write_metadata(name, {str(k): str(v) for k, v in data.items()})
            self._writer.flush()  # header and metadata on disk before the first message
        except Exception as exc:
            self._abandon()
            raise OSError(f"cannot write {self.path}: {exc}") from exc
        if _SINK_ERRORS.count != errors_before:
            self._abandon()
            raise OSError(f"cannot write {self.path}: {_SINK_ERRORS.last}")
        self._errors_seen = _SINK_ERRORS.count  # sink errors logged before this recorder's
        self._stop = threading.Event()
        self._flusher = threading.Thread(
            target=self._flush_periodically, name=f"recorder-flush:{self.path}", daemon=True
        )
        self._flusher.start()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def write(
        self,
        topic: str,
        msg_json: Mapping[str, Any] | bytes,
        log_time_ns: int,
        schema_name: str,
        publish_time_ns: int | None = None,
    ) -> None:
        """Append one message.

        ``msg_json`` is a JSON-able dict or already-encoded JSON bytes (e.g. a wire payload,
        stored verbatim). ``schema_name`` is a key of ``SCHEMAS``; a topic keeps the schema it
        was first written with. Non-finite floats in a dict are stored as ``null`` (logged).
        ``publish_time_ns`` is accepted for the record sinks' common signature; the file's
        publish time is the log time.
        """
        skipped = self.write_many([(topic, msg_json, log_time_ns, schema_name, publish_time_ns)])
        if skipped:
            raise skipped[0][1]

    def write_many(
        self, records: Iterable[tuple[str, Any, int, str, int | None]]
    ) -> list[tuple[str, Exception]]:
        """Append records (``write``'s arguments, in order) in one pass under the lock: the
        recording process's 4,000 messages a tick at 1,000 drones, ~2 us a message less than
        as many ``write`` calls (most of what is left is the SDK's own ``log``).

        A record that cannot be written (a topic with another schema, an unknown schema, a
        payload that is not JSON) is skipped, and returned with its error as
        ``(topic, exception)``; the others are written. ``OSError`` (the file system refused
        a write) and ``StationError`` (closed) raise, as from ``write``; the SDK's sink errors
        are checked once per call, so a failure raises after the rest of the batch went to
        the failed writer (the file ends where it failed, as before).
        """
        now = time.monotonic_ns()
        skipped: list[tuple[str, Exception]] = []
        written = 0
        with self._lock:
            if self._closed:
                raise StationError(f"recorder {self.path} is closed")
            if self._failed is not None:
                raise OSError(self._failed)
            channels = self._channels
            errors_before = _SINK_ERRORS.count
            for topic, msg_json, log_time_ns, schema_name, _ in records:
                try:
                    if type(msg_json) is bytes:
                        data = msg_json
                    elif isinstance(msg_json, (bytes, bytearray, memoryview)):
                        data = bytes(msg_json)
                    else:
                        data = self._encode(topic, msg_json)
                    known = channels.get(topic)
                    if known is not None and known[1] == schema_name:
                        log = known[0]
                    else:
                        log = self._channel(topic, schema_name)  # raises on a mismatch
                    log(data, int(log_time_ns), None)
                except OSError:  # the file system: never one record's fault
                    raise
                except Exception as exc:  # this record only
                    skipped.append((topic, exc))
                    continue
                written += 1
            if _SINK_ERRORS.count != errors_before:
                self._fail(_SINK_ERRORS.last)
            self.messages_written += written
            if written:
                if self._pending_since_ns is None:
                    self._pending_since_ns = now
                elif now - self._pending_since_ns >= self._flush_interval_ns:
                    self._flush_locked()
        return skipped

    def write_batch(self, records: Iterable[tuple[str, Any, int, str, int | None]]) -> None:
        """``write`` each record ``(topic, payload, log_time_ns, schema, publish_time_ns)``."""
        for record in records:
            self.write(*record)

    def problems(self) -> list[str]:
        """Nothing goes wrong silently in-process: a failed write raises."""
        return []

    @staticmethod
    def _encode(topic: str, obj: Mapping[str, Any]) -> bytes:
        try:
            text = json.dumps(obj, separators=(",", ":"), allow_nan=False, default=_json_default)
            return text.encode()
        except ValueError:
            logger.warning("non-finite number in a %s message: stored as null", topic)
            return json.dumps(_finite(obj), separators=(",", ":"), default=_json_default).encode()

    def _channel(self, topic: str, schema_name: str) -> Any:
        """The compiled ``log(data, log_time, sink_id)`` of ``topic``'s channel (made on its
        first message); ValueError for an unknown schema or another than the topic's."""
        known = self._channels.get(topic)
        if known is not None:
            if known[1] != schema_name:
                raise ValueError(f"topic {topic!r} has schema {known[1]!r}, not {schema_name!r}")
            return known[0]
        schema = self._schemas.get(schema_name)
        if schema is None:
            if schema_name not in SCHEMAS:
                raise ValueError(f"unknown schema {schema_name!r}; known: {sorted(SCHEMAS)}")
            schema = self._foxglove.Schema(
                name=schema_name,
                encoding="jsonschema",
                data=json.dumps(SCHEMAS[schema_name]).encode(),
            )
            self._schemas[schema_name] = schema
        channel = self._foxglove.Channel(
            topic, message_encoding="json", schema=schema, context=self._context
        )
        self._channels[topic] = (channel.base.log, schema_name)
        return channel.base.log

    def _fail(self, why: str) -> None:
        self._failed = f"cannot write {self.path}: {why}"
        raise OSError(self._failed)

    def flush(self) -> None:
        """Write out the chunk in progress now (it costs compression ratio, not data)."""
        with self._lock:
            if not self._closed and self._failed is None:
                self._flush_locked()

    def _flush_locked(self) -> None:
        try:
            self._writer.flush()
        except RuntimeError as exc:  # the SDK's error for a failed write
            why = str(exc)
            if _SINK_ERRORS.count > self._errors_seen:  # a logged one says why
                why += f" ({_SINK_ERRORS.last})"
            elif _no_free_block(self.path):  # the SDK's own error says only "I/O error"
                why += f" ({os.strerror(errno.ENOSPC)})"
            self._fail(why)
        self._pending_since_ns = None

    def _flush_periodically(self) -> None:
        period_s = self._flush_interval_ns / 4e9
        while not self._stop.wait(period_s):
            with self._lock:
                since = self._pending_since_ns
                if self._closed or self._failed is not None:
                    return
                if since is not None and time.monotonic_ns() - since >= self._flush_interval_ns:
                    try:
                        self._flush_locked()
                    except Exception:
                        logger.exception("periodic flush of %s failed", self.path)
                        return

    def _abandon(self) -> None:
        try:
            self._writer.close()
        except Exception:  # already failed: the file is what it is
            logger.debug("closing a failed %s", self.path, exc_info=True)

    def close(self) -> None:
        """Finish the file (last chunk, indexes, summary, footer) and close it. Idempotent.
        Raises ``OSError`` when the file system refused the end of the file, or refused an
        earlier write that no ``write`` reported (one the background flush found)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        self._stop.set()
        self._flusher.join()
        if self._failed is not None:  # the file ends where the disk refused it
            self._abandon()
            raise OSError(self._failed)
        try:
            self._writer.close()
        except RuntimeError as exc:
            raise OSError(f"cannot finish {self.path}: {exc}") from exc


def library_version() -> str:
    from station import __version__

    return __version__

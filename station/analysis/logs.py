"""A station log (MCAP) read into per-drone arrays: what every analysis works on.

    log = load_log("logs/sim4-20250101T120000Z.mcap")   # complete or cut short by a crash

The analyses: ``station.analysis.summary`` (``summarize``), ``station.analysis.check`` (re-run
the controller, compare), ``station.analysis.publish`` (republish with the original timing).
Messages that do not validate against their schema (a NaN stored as ``null``, a missing field)
are counted per topic as malformed and left out of the analysis.
"""

from __future__ import annotations

import json
import math
import os
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
import pydantic
import yaml

from station import messages
from station.errors import ConfigError, MessageError, StationError
from station.io import mcap_read
from station.io import recorder as rec

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

#: setpoints in these modes are computed by the tracking controller; the others are motor
#: commands (thrust 0 in waiting / landed / stopped) that involve no law
CONTROLLED_MODES = messages.AIRBORNE_MODES

#: modes a drone is put in when something went wrong (one drone degrades: hold, then land)
FAULT_MODES = messages.FAULT_MODES

INPUT_LEAF = "input"
"""``/<drone>/input``: the explicit per-tick record of what the controller was fed (see
``inputs_of``); one per drone per tick, ``stamp_ns`` equal to that tick's setpoint's."""
STATUS_LEAF = "status"
_LEAVES = (*rec.DRONE_TOPIC_SCHEMAS, STATUS_LEAF, INPUT_LEAF)
NAME_RE = re.compile(messages.NAME_PATTERN)


# --- the log as arrays ------------------------------------------------------------------------


@dataclass(frozen=True)
class ModeChange:
    """A mode record of one drone; ``t_ns`` is its ``stamp_ns``."""

    drone: str
    t_ns: int
    mode: str
    reason: str


@dataclass(eq=False)
class DroneLog:
    """Everything recorded about one drone, as arrays sorted by ``stamp_ns``.

    Shapes: n states, m references, k setpoints.

    state_t_ns, state_log_ns, state_seq : (n,) int.  state_pos_m, state_vel_mps : (n, 3).
    state_yaw_rad : (n,).
    ref_t_ns, ref_log_ns : (m,) int.  ref_pos_m, ref_vel_mps, ref_acc_mps2 : (m, 3).
    sp_t_ns, sp_log_ns, sp_seq : (k,) int.  sp_u : (k, 3) thrust (m/s^2), roll, pitch (rad).
    sp_yawrate_rad_s : (k,).  sp_v_mps2 : (k, 3).  sp_mode : k mode names.
    modes : the mode records, in time order.
    links : ``(stamp_ns, link, detail)`` of the drone's Status records whose link changed.
    inputs : explicit controller inputs by setpoint stamp (``/<drone>/input``), if recorded:
    ``{stamp_ns: (pos_m (3,), vel_mps (3,), yaw_rad, dead_reckoned)}``.
    input_dist : the hover-thrust (disturbance) estimate of those records by stamp,
    ``{stamp_ns: dist_mps2 (3,)}`` (zeros in logs from before it existed).
    last_status : the newest Status record ``(stamp_ns, link, detail, battery_v)``.
    """

    drone: str
    state_t_ns: IntArray
    state_log_ns: IntArray
    state_seq: IntArray
    state_pos_m: Array
    state_vel_mps: Array
    state_yaw_rad: Array
    ref_t_ns: IntArray
    ref_log_ns: IntArray
    ref_pos_m: Array
    ref_vel_mps: Array
    ref_acc_mps2: Array
    sp_t_ns: IntArray
    sp_log_ns: IntArray
    sp_seq: IntArray
    sp_u: Array
    sp_yawrate_rad_s: Array
    sp_v_mps2: Array
    sp_mode: list[str]
    modes: list[ModeChange]
    links: list[tuple[int, str, str]] = field(default_factory=list)
    inputs: dict[int, tuple[Any, Any, float, bool]] = field(default_factory=dict)
    input_dist: dict[int, Any] = field(default_factory=dict)
    last_status: tuple[int, str, str, float | None] | None = None


@dataclass(eq=False)
class TickLog:
    """The ``/station/tick`` records, sorted by ``stamp_ns``; ``extra`` keeps fields this
    module does not know (diagnostic counters added later), by name, one value per tick."""

    t_ns: IntArray
    seq: IntArray
    compute_ms: Array
    overrun: npt.NDArray[np.bool_]
    overruns_total: IntArray
    extra: dict[str, list[Any]] = field(default_factory=dict)


@dataclass(eq=False)
class RunLog:
    """A station log read into memory.

    Attributes
    ----------
    path : the file.  metadata : its metadata records.  fleet_text : the recorded fleet file.
    laws : the recorded law hashes.  truncated : the file has no summary (the writer died).
    end_reason : why reading stopped ("complete", or the reader's description of the cut).
    first_log_ns, last_log_ns : the earliest and latest message log times (0 without messages).
    topic_counts : messages per topic (malformed ones included).
    malformed : per topic, how many messages did not validate (and ``malformed_examples``,
    the first few reasons).  drones : per drone id, in order of first appearance.
    ticks : the station ticks.  raw : every message as ``(log_ns, topic, payload)``, sorted by
    log time (stable), for republishing.
    """

    path: str
    metadata: dict[str, dict[str, str]]
    fleet_text: str | None
    laws: dict[str, str]
    truncated: bool
    end_reason: str
    first_log_ns: int
    last_log_ns: int
    topic_counts: dict[str, int]
    malformed: dict[str, int]
    malformed_examples: list[str]
    drones: dict[str, DroneLog]
    ticks: TickLog
    raw: list[tuple[int, str, bytes]]
    _fleet: Any = field(default=None, repr=False)

    @property
    def n_messages(self) -> int:
        return sum(self.topic_counts.values())

    def fleet(self) -> Any:
        """The recorded fleet (``station.config.Fleet``); ConfigError if absent or invalid."""
        if self._fleet is None:
            from station.config import parse_fleet

            if self.fleet_text is None:
                raise ConfigError(f"{self.path}: no 'fleet' metadata record (text) in the log")
            source = f"{self.path} (recorded fleet)"
            try:
                # safe_load: the station validated this text (duplicate keys included) at start
                data = yaml.safe_load(self.fleet_text)
            except yaml.YAMLError as exc:
                raise ConfigError(f"{source}: not valid YAML: {exc}") from None
            self._fleet = parse_fleet(data, source)
        return self._fleet


class _Collect:
    """Per-drone lists filled while reading, turned into arrays at the end."""

    def __init__(self) -> None:
        self.states: list[tuple[int, int, int, Any, Any, float]] = []
        self.refs: list[tuple[int, int, Any, Any, Any]] = []
        self.sps: list[tuple[int, int, int, tuple[float, float, float], float, Any, str]] = []
        self.modes: list[tuple[int, str, str]] = []
        self.status: list[tuple[int, str, str, float | None]] = []
        self.inputs: list[tuple[int, Any, Any, float, bool]] = []
        self.input_dist: dict[int, Any] = {}


def split_topic(topic: str) -> tuple[str, str] | None:
    parts = topic.split("/")
    if len(parts) == 3 and parts[0] == "" and parts[2] in _LEAVES and parts[1] != "station":
        return parts[1], parts[2]
    return None


def load_log(path: str | os.PathLike[str]) -> RunLog:
    """Read a station log (complete, or cut short by a crash) into a ``RunLog``.

    Raises
    ------
    StationError
        The file does not exist or is not an MCAP file.
    """
    path = os.fspath(path)
    try:
        with open(path, "rb") as f:
            head = f.read(len(rec.MCAP_MAGIC))
    except OSError as exc:
        raise StationError(f"{path}: cannot read the log: {exc}") from None
    if head != rec.MCAP_MAGIC:
        raise StationError(f"{path}: not an MCAP file (no MCAP magic at its start)")
    complete = mcap_read.is_complete(path)
    metadata = mcap_read.read_metadata(path)
    collect: dict[str, _Collect] = {}
    ticks: list[dict[str, Any]] = []
    counts: dict[str, int] = {}
    malformed: dict[str, int] = {}
    examples: list[str] = []
    raw: list[tuple[int, str, bytes]] = []
    first = last = None

    def bad(topic: str, why: str) -> None:
        malformed[topic] = malformed.get(topic, 0) + 1
        if len(examples) < 5:
            examples.append(f"{topic}: {why}")

    damage = ""
    state: dict[str, Any] = {}
    try:
        messages = list(mcap_read.iter_raw(path, state))
    except mcap_read.DamagedLog as exc:  # a finished file with a bad chunk: read what is sound
        damage = str(exc).split(": damaged: ", 1)[-1]
        state = {}
        messages = list(mcap_read.iter_raw(path, state, linear=True))
    for topic, log_ns, data in messages:
        counts[topic] = counts.get(topic, 0) + 1
        first = log_ns if first is None else min(first, log_ns)
        last = log_ns if last is None else max(last, log_ns)
        try:
            obj = json.loads(data)
            payload = json.dumps(obj, separators=(",", ":")).encode()
            raw.append((log_ns, topic, payload))
            _dispatch(topic, log_ns, obj, payload, collect, ticks)
        except (ValueError, MessageError, pydantic.ValidationError, KeyError, TypeError) as exc:
            bad(topic, _short(exc))  # ValueError: undecodable bytes or JSON of one message
    raw.sort(key=lambda r: r[0])
    fleet = metadata.get("fleet", {})
    log = RunLog(
        path=path,
        metadata=metadata,
        fleet_text=fleet.get("text"),
        laws=dict(metadata.get("laws", {})),
        truncated=bool(damage) or not complete,
        end_reason=(
            f"damaged ({damage}): read up to the first broken record"
            f"{' (' + state['reason'] + ')' if state.get('reason') else ''}"
            if damage
            else "complete"
            if complete
            else mcap_read.end_reason(path)
        ),
        first_log_ns=int(first or 0),
        last_log_ns=int(last or 0),
        topic_counts=counts,
        malformed=malformed,
        malformed_examples=examples,
        drones={d: _drone_arrays(d, c) for d, c in collect.items()},
        ticks=_tick_arrays(ticks),
        raw=raw,
    )
    try:  # the fleet file's order (the station's batch order), then any others
        order = [d for d in log.fleet().drone_ids if d in log.drones]
    except ConfigError:
        order = []
    log.drones = {d: log.drones[d] for d in [*order, *(d for d in log.drones if d not in order)]}
    return log


def _short(exc: BaseException) -> str:
    text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    return text[:200]


def _dispatch(
    topic: str,
    log_ns: int,
    obj: Any,
    payload: bytes,
    collect: dict[str, _Collect],
    ticks: list[dict[str, Any]],
) -> None:
    if topic == rec.TICK_TOPIC:
        rec.TickRecord.model_validate(obj)  # known fields valid; extra ones kept
        ticks.append(obj)
        return
    if topic.startswith(rec.FRAME_TOPIC_PREFIX):
        _frame(topic, log_ns, payload, collect)
        return
    split = split_topic(topic)
    if split is None:
        return
    drone, leaf = split
    if leaf == "state":
        s = messages.decode(messages.State, payload)
        _check_drone(s.drone, drone)
        c = collect.setdefault(drone, _Collect())
        c.states.append((s.stamp_ns, log_ns, s.seq, s.pos_m, s.vel_mps, s.yaw_rad))
    elif leaf == "setpoint":
        p = messages.decode(messages.Setpoint, payload)
        _check_drone(p.drone, drone)
        c = collect.setdefault(drone, _Collect())
        u = (p.thrust_mps2, p.roll_rad, p.pitch_rad)
        c.sps.append((p.stamp_ns, log_ns, p.seq, u, p.yawrate_rad_s, p.v_mps2, p.mode))
    elif leaf == "reference":
        r = rec.ReferenceRecord.model_validate(obj)
        _finite(r.pos_m, r.vel_mps, r.acc_mps2)
        c = collect.setdefault(drone, _Collect())
        c.refs.append((r.stamp_ns, log_ns, r.pos_m, r.vel_mps, r.acc_mps2))
    elif leaf == "mode":
        m = rec.ModeRecord.model_validate(obj)
        collect.setdefault(drone, _Collect()).modes.append((m.stamp_ns, m.mode, m.reason))
    elif leaf == STATUS_LEAF:
        st = messages.decode(messages.Status, payload)
        _check_drone(st.drone, drone)
        collect.setdefault(drone, _Collect()).status.append(
            (st.stamp_ns, st.link, st.detail, st.battery_v)
        )
    elif leaf == INPUT_LEAF:
        i = rec.InputRecord.model_validate(obj)
        _finite(i.pos_m, i.vel_mps, (i.yaw_rad,))
        c = collect.setdefault(drone, _Collect())
        c.inputs.append((i.stamp_ns, i.pos_m, i.vel_mps, i.yaw_rad, i.dead_reckoned))
        c.input_dist[i.stamp_ns] = i.dist_mps2


def _frame(topic: str, log_ns: int, payload: bytes, collect: dict[str, _Collect]) -> None:
    """A ``/@frames/<worker>`` record: one state per drone of the frame (its stamp, its seq)."""
    f = messages.decode(messages.StateFrame, payload)
    worker = topic[len(rec.FRAME_TOPIC_PREFIX) :]
    if f.worker != worker:
        raise MessageError(f"frame of worker {f.worker!r} on the topic of {worker!r}")
    rows = f.rows().tolist()
    for drone, row in zip(f.drones, rows, strict=True):
        c = collect.setdefault(drone, _Collect())
        c.states.append((f.stamp_ns, log_ns, f.seq, tuple(row[:3]), tuple(row[3:6]), row[6]))


def _check_drone(inside: str, topic_drone: str) -> None:
    if inside != topic_drone:
        raise MessageError(f"message for drone {inside!r} on the topic of {topic_drone!r}")


def _finite(*vectors: Iterable[float]) -> None:
    for vec in vectors:
        if not all(math.isfinite(c) for c in vec):
            raise MessageError("non-finite number")


def _sorted(rows: list[Any]) -> list[Any]:
    return sorted(rows, key=lambda r: (r[0], r[1]))  # stamp, then receive time


def ints(values: Iterable[int]) -> IntArray:
    return np.fromiter(values, dtype=np.int64)


def vecs(values: Sequence[Any]) -> Array:
    return np.array(values, dtype=float).reshape(-1, 3)


def _drone_arrays(drone: str, c: _Collect) -> DroneLog:
    st, rf, sp = _sorted(c.states), _sorted(c.refs), _sorted(c.sps)
    return DroneLog(
        drone=drone,
        state_t_ns=ints(r[0] for r in st),
        state_log_ns=ints(r[1] for r in st),
        state_seq=ints(r[2] for r in st),
        state_pos_m=vecs([r[3] for r in st]),
        state_vel_mps=vecs([r[4] for r in st]),
        state_yaw_rad=np.array([r[5] for r in st], dtype=float),
        ref_t_ns=ints(r[0] for r in rf),
        ref_log_ns=ints(r[1] for r in rf),
        ref_pos_m=vecs([r[2] for r in rf]),
        ref_vel_mps=vecs([r[3] for r in rf]),
        ref_acc_mps2=vecs([r[4] for r in rf]),
        sp_t_ns=ints(r[0] for r in sp),
        sp_log_ns=ints(r[1] for r in sp),
        sp_seq=ints(r[2] for r in sp),
        sp_u=vecs([r[3] for r in sp]),
        sp_yawrate_rad_s=np.array([r[4] for r in sp], dtype=float),
        sp_v_mps2=vecs([r[5] for r in sp]),
        sp_mode=[r[6] for r in sp],
        modes=[ModeChange(drone, t, m, why) for t, m, why in sorted(c.modes, key=lambda r: r[0])],
        links=_link_changes(c.status),
        last_status=max(c.status, key=lambda r: r[0]) if c.status else None,
        inputs={t: (p, v, yaw, dead) for t, p, v, yaw, dead in c.inputs},
        input_dist=c.input_dist,
    )


def _link_changes(status: list[tuple[int, str, str, float | None]]) -> list[tuple[int, str, str]]:
    out: list[tuple[int, str, str]] = []
    for t, link, detail, _ in sorted(status, key=lambda r: r[0]):
        if not out or out[-1][1] != link:
            out.append((t, link, detail))
    return out


_TICK_FIELDS = ("stamp_ns", "seq", "compute_ms", "overrun", "overruns_total", "n_drones")


def _tick_arrays(ticks: list[dict[str, Any]]) -> TickLog:
    ticks = sorted(ticks, key=lambda t: t["stamp_ns"])
    extra: dict[str, list[Any]] = {}
    for t in ticks:
        for k, v in t.items():
            if k not in _TICK_FIELDS:
                extra.setdefault(k, []).append(v)
    return TickLog(
        t_ns=ints(t["stamp_ns"] for t in ticks),
        seq=ints(t["seq"] for t in ticks),
        compute_ms=np.array([t["compute_ms"] for t in ticks], dtype=float),
        overrun=np.array([bool(t["overrun"]) for t in ticks], dtype=bool),
        overruns_total=ints(t["overruns_total"] for t in ticks),
        extra=extra,
    )


def seconds(ns: int | np.integer, t0: int) -> float:
    return round((int(ns) - t0) * 1e-9, 6)

"""Replay and analysis of a station log (MCAP): summary, controller re-run, republishing.

    log = load_log("logs/sim4-20250101T120000Z.mcap")   # complete or cut short by a crash
    summary = summarize(log)                             # JSON-ready dict
    result = check(log)                                  # re-run the controller, compare
    publish(log, bus, rate=2.0)                          # original timing, twice as fast

A log is read once into per-drone arrays (``DroneLog``); every analysis works on those arrays.
Messages that do not validate against their schema (a NaN stored as ``null``, a missing field)
are counted per topic as malformed and left out of the analysis.

Matching by time. The tracking error of a drone is measured at each of its reference samples:
the state position is interpolated linearly (per axis) at the reference's ``stamp_ns`` between
the two state samples around it (by the states' ``stamp_ns``); references outside the span of
the states are not counted. When the two clocks do not overlap at all (a state source stamping
with another clock), the receive times (MCAP log times, the recorder's clock) are used instead;
``time_base`` in the summary says which.

What ``check`` needs. The controller is re-run on exactly the inputs the station fed it: for each
recorded setpoint of a controlled mode, the state sample the station used and the reference of
the same tick. See ``inputs_of`` for how they are found (an explicit record, else inference).
"""

from __future__ import annotations

import json
import math
import os
import re
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
import pydantic
import yaml
from mcap.exceptions import McapError

from station import messages
from station.control.flat import G_MPS2
from station.errors import ConfigError, MessageError, StationError
from station.io import mcap_read
from station.io import recorder as rec
from station.mission.planning import build_controller, build_mission

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

#: setpoints in these modes are computed by the tracking controller; the others are motor
#: commands (thrust 0 in waiting / landed / stopped) that involve no law
CONTROLLED_MODES = messages.AIRBORNE_MODES

#: modes a drone is put in when something went wrong (one drone degrades: hold, then land)
FAULT_MODES = messages.FAULT_MODES

CHECK_ATOL = 1e-9
"""Largest |recorded - recomputed| accepted by ``check`` (m/s^2 for thrust and v, rad for
angles). The station and the replay run the same float64 code on the same inputs (JSON keeps
every float exactly: it is written as the shortest repr that reads back to the same double), so
with the same law file the difference is exactly 0. The margin covers what may legitimately
differ: a law re-synthesized on another machine (gains agree to ~1e-13, see ``station
verify``), a libm whose sin/cos/arctan differ in the last bit, summation order in numpy. Any
change of the law, the inputs or the inverse map moves a setpoint by far more (a 1 mm change of
position moves v by ~1e-3 m/s^2)."""

INPUT_LEAF = "input"
"""``/<drone>/input``: the explicit per-tick record of what the controller was fed (see
``inputs_of``); one per drone per tick, ``stamp_ns`` equal to that tick's setpoint's."""
STATUS_LEAF = "status"
_LEAVES = (*rec.DRONE_TOPIC_SCHEMAS, STATUS_LEAF, INPUT_LEAF)
_NAME_RE = re.compile(messages.NAME_PATTERN)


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


def _split_topic(topic: str) -> tuple[str, str] | None:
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

    try:
        for topic, log_ns, obj in mcap_read.read_messages(path):
            counts[topic] = counts.get(topic, 0) + 1
            first = log_ns if first is None else min(first, log_ns)
            last = log_ns if last is None else max(last, log_ns)
            payload = json.dumps(obj, separators=(",", ":")).encode()
            raw.append((log_ns, topic, payload))
            try:
                _dispatch(topic, log_ns, obj, payload, collect, ticks)
            except (MessageError, pydantic.ValidationError, KeyError, TypeError) as exc:
                bad(topic, _short(exc))
    except McapError as exc:  # a damaged complete file: the indexed reader gave up
        raise StationError(f"{path}: cannot read the log: {exc}") from None
    raw.sort(key=lambda r: r[0])
    fleet = metadata.get("fleet", {})
    log = RunLog(
        path=path,
        metadata=metadata,
        fleet_text=fleet.get("text"),
        laws=dict(metadata.get("laws", {})),
        truncated=not complete,
        end_reason="complete" if complete else mcap_read.end_reason(path),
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
    split = _split_topic(topic)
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


def _check_drone(inside: str, topic_drone: str) -> None:
    if inside != topic_drone:
        raise MessageError(f"message for drone {inside!r} on the topic of {topic_drone!r}")


def _finite(*vectors: Iterable[float]) -> None:
    for vec in vectors:
        if not all(math.isfinite(c) for c in vec):
            raise MessageError("non-finite number")


def _sorted(rows: list[Any]) -> list[Any]:
    return sorted(rows, key=lambda r: (r[0], r[1]))  # stamp, then receive time


def _ints(values: Iterable[int]) -> IntArray:
    return np.fromiter(values, dtype=np.int64)


def _vecs(values: Sequence[Any]) -> Array:
    return np.array(values, dtype=float).reshape(-1, 3)


def _drone_arrays(drone: str, c: _Collect) -> DroneLog:
    st, rf, sp = _sorted(c.states), _sorted(c.refs), _sorted(c.sps)
    return DroneLog(
        drone=drone,
        state_t_ns=_ints(r[0] for r in st),
        state_log_ns=_ints(r[1] for r in st),
        state_seq=_ints(r[2] for r in st),
        state_pos_m=_vecs([r[3] for r in st]),
        state_vel_mps=_vecs([r[4] for r in st]),
        state_yaw_rad=np.array([r[5] for r in st], dtype=float),
        ref_t_ns=_ints(r[0] for r in rf),
        ref_log_ns=_ints(r[1] for r in rf),
        ref_pos_m=_vecs([r[2] for r in rf]),
        ref_vel_mps=_vecs([r[3] for r in rf]),
        ref_acc_mps2=_vecs([r[4] for r in rf]),
        sp_t_ns=_ints(r[0] for r in sp),
        sp_log_ns=_ints(r[1] for r in sp),
        sp_seq=_ints(r[2] for r in sp),
        sp_u=_vecs([r[3] for r in sp]),
        sp_yawrate_rad_s=np.array([r[4] for r in sp], dtype=float),
        sp_v_mps2=_vecs([r[5] for r in sp]),
        sp_mode=[r[6] for r in sp],
        modes=[ModeChange(drone, t, m, why) for t, m, why in sorted(c.modes, key=lambda r: r[0])],
        links=_link_changes(c.status),
        last_status=max(c.status, key=lambda r: r[0]) if c.status else None,
        inputs={t: (p, v, yaw, dead) for t, p, v, yaw, dead in c.inputs},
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
        t_ns=_ints(t["stamp_ns"] for t in ticks),
        seq=_ints(t["seq"] for t in ticks),
        compute_ms=np.array([t["compute_ms"] for t in ticks], dtype=float),
        overrun=np.array([bool(t["overrun"]) for t in ticks], dtype=bool),
        overruns_total=_ints(t["overruns_total"] for t in ticks),
        extra=extra,
    )


# --- analysis ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class Limits:
    """Input limits the run's setpoints are measured against (from the recorded fleet)."""

    tmax_mps2: float
    eps_max_rad: float
    source: str  # "fleet" or "paper defaults (no valid fleet record)"


def limits_of(log: RunLog) -> Limits:
    """Tmax = tmax_g * g and eps_max of the recorded fleet, else the paper's values."""
    try:
        ctrl = log.fleet().controller
        return Limits(ctrl.tmax_g * G_MPS2, ctrl.eps_max_rad, "fleet")
    except ConfigError:
        return Limits(1.45 * G_MPS2, 0.1745, "paper defaults (no valid fleet record)")


def tracking_error(
    d: DroneLog, time_base: str = "stamp", airborne_only: bool = True
) -> tuple[IntArray, Array]:
    """Position minus reference at each reference sample inside the states' time span.

    Parameters
    ----------
    d : one drone's log.
    time_base : "stamp" (the messages' ``stamp_ns``) or "log" (MCAP log times).
    airborne_only : leave out the references of ticks whose setpoint (same ``stamp_ns``) has
        a motors-off mode: the station records the drone's own position as its reference
        then, which would count zeros.

    Returns
    -------
    t_ns : (m,) the reference times used.  err_m : (m, 3) state position (interpolated
    linearly per axis at t_ns) minus reference position.
    """
    if time_base == "stamp":
        ts, tr = d.state_t_ns, d.ref_t_ns
    elif time_base == "log":
        ts, tr = d.state_log_ns, d.ref_log_ns
    else:
        raise ValueError(f"time_base must be 'stamp' or 'log', got {time_base!r}")
    if len(ts) == 0 or len(tr) == 0:
        return np.zeros(0, dtype=np.int64), np.zeros((0, 3))
    s_order, r_order = np.argsort(ts, kind="stable"), np.argsort(tr, kind="stable")
    ts, pos = ts[s_order], d.state_pos_m[s_order]
    tr, ref = tr[r_order], d.ref_pos_m[r_order]
    inside = (tr >= ts[0]) & (tr <= ts[-1])
    if airborne_only:
        off = [
            int(t) for t, m in zip(d.sp_t_ns, d.sp_mode, strict=True) if m not in CONTROLLED_MODES
        ]
        if off:
            inside &= ~np.isin(d.ref_t_ns[r_order], off)
    t = tr[inside]
    # offsets from the first state: ns since the epoch (~1.7e18) lose bits as float64
    x, xq = (ts - ts[0]).astype(float), (t - ts[0]).astype(float)
    p = np.column_stack([np.interp(xq, x, pos[:, k]) for k in range(3)])
    return t, p - ref[inside]


def _time_base(log: RunLog) -> str:
    """'stamp' when every drone's state and reference stamps overlap, else 'log'."""
    for d in log.drones.values():
        if len(d.state_t_ns) and len(d.ref_t_ns):
            lo = max(d.state_t_ns[0], d.ref_t_ns[0])
            hi = min(d.state_t_ns[-1], d.ref_t_ns[-1])
            if lo > hi:
                return "log"
    return "stamp"


def _seconds(ns: int | np.integer, t0: int) -> float:
    return round((int(ns) - t0) * 1e-9, 6)


def mode_changes(d: DroneLog) -> list[ModeChange]:
    """The drone's mode records; without any, the changes of the setpoints' ``mode`` field."""
    if d.modes:
        return list(d.modes)
    out: list[ModeChange] = []
    prev = None
    for t, mode in zip(d.sp_t_ns, d.sp_mode, strict=True):
        if mode != prev:
            out.append(ModeChange(d.drone, int(t), mode, "(from setpoints)"))
            prev = mode
    return out


def summarize(log: RunLog) -> dict[str, Any]:
    """The run in one JSON-ready dict (times in s from the first message, errors in m).

    Keys: path, fleet, drones, start_ns, duration_s, last_message_s, truncated, end_reason,
    messages, topics, malformed, time_base, limits, per_drone (rms_m per axis, samples,
    max_abs_m, input use as fractions of the limits with their times, modes), faults, ticks.
    """
    t0 = log.first_log_ns
    lim = limits_of(log)
    base = _time_base(log)
    per_drone: dict[str, Any] = {}
    faults: list[dict[str, Any]] = []
    for name, d in log.drones.items():
        t_err, err = tracking_error(d, base)
        rms = np.sqrt(np.mean(err**2, axis=0)) if len(err) else np.full(3, np.nan)
        use = _input_use(d, lim, t0)
        changes = mode_changes(d)
        modes = [{"t_s": _seconds(c.t_ns, t0), "mode": c.mode, "reason": c.reason} for c in changes]
        for c in changes:
            if c.mode in FAULT_MODES:
                faults.append(
                    {"drone": name, "t_s": _seconds(c.t_ns, t0), "mode": c.mode, "reason": c.reason}
                )
        for t_ns, link, detail in d.links:
            if link == "lost":
                faults.append(
                    {
                        "drone": name,
                        "t_s": _seconds(t_ns, t0),
                        "mode": "link lost",
                        "reason": detail,
                    }
                )
        per_drone[name] = {
            "rms_m": {a: _num(rms[i]) for i, a in enumerate("xyz")},
            "max_abs_m": {
                a: _num(np.abs(err[:, i]).max() if len(err) else np.nan)
                for i, a in enumerate("xyz")
            },
            "samples": int(len(err)),
            "states": int(len(d.state_t_ns)),
            "references": int(len(d.ref_t_ns)),
            "setpoints": int(len(d.sp_t_ns)),
            "input_use": use,
            "modes": modes,
            "worker": _worker(d),
            "links": [
                {"t_s": _seconds(t, t0), "link": link, "detail": detail}
                for t, link, detail in d.links
            ],
        }
    faults.sort(key=lambda f: f["t_s"])
    fleet_name = None
    try:
        fleet_name = log.fleet().name
    except ConfigError:
        pass
    return {
        "path": log.path,
        "fleet": fleet_name,
        "drones": list(log.drones),
        "start_ns": t0,
        "duration_s": _seconds(log.last_log_ns, t0),
        "last_message_s": _seconds(log.last_log_ns, t0),
        "last_message_ns": log.last_log_ns,
        "truncated": log.truncated,
        "end_reason": log.end_reason,
        "messages": log.n_messages,
        "topics": dict(sorted(log.topic_counts.items())),
        "malformed": {
            "total": sum(log.malformed.values()),
            "by_topic": dict(log.malformed),
            "examples": list(log.malformed_examples),
        },
        "laws": dict(log.laws),
        "time_base": base,
        "limits": {
            "tmax_mps2": lim.tmax_mps2,
            "eps_max_rad": lim.eps_max_rad,
            "source": lim.source,
        },
        "per_drone": per_drone,
        "faults": faults,
        "ticks": _tick_summary(log.ticks, t0),
    }


_COUNTER_RE = re.compile(r"\b([a-z_]+)=(\d+)\b")


def _worker(d: DroneLog) -> dict[str, Any] | None:
    """The drone worker's own counters (``dropped=3 overruns=0`` in its last Status detail:
    setpoints it dropped as malformed, its overruns), its last link state and battery."""
    if d.last_status is None:
        return None
    _, link, detail, battery = d.last_status
    counters = {k: int(v) for k, v in _COUNTER_RE.findall(detail)}
    return {"link": link, "battery_v": battery, "counters": counters, "detail": detail}


def _num(x: float | np.floating) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def _input_use(d: DroneLog, lim: Limits, t0: int) -> dict[str, Any]:
    """Largest thrust / Tmax, |roll| / eps_max, |pitch| / eps_max over the setpoints."""
    out: dict[str, Any] = {}
    if len(d.sp_u) == 0:
        return {k: None for k in ("thrust", "roll", "pitch")}
    frac = np.column_stack([d.sp_u[:, 0] / lim.tmax_mps2, np.abs(d.sp_u[:, 1:]) / lim.eps_max_rad])
    for i, k in enumerate(("thrust", "roll", "pitch")):
        j = int(np.argmax(frac[:, i]))
        out[k] = {
            "max": float(frac[j, i]),
            "t_s": _seconds(d.sp_t_ns[j], t0),
            "value": float(d.sp_u[j, i]),
        }
    return out


def _tick_summary(ticks: TickLog, t0: int) -> dict[str, Any]:
    n = len(ticks.t_ns)
    if n == 0:
        return {"count": 0}
    gaps = np.diff(ticks.seq)
    out: dict[str, Any] = {
        "count": n,
        "overruns": int(max(ticks.overruns_total.max(), ticks.overrun.sum())),
        "overrun_ticks": int(ticks.overrun.sum()),
        "missed_seq": int(np.maximum(gaps - 1, 0).sum()) if n > 1 else 0,
        "compute_ms": {
            "mean": float(ticks.compute_ms.mean()),
            "p99": float(np.percentile(ticks.compute_ms, 99)),
            "max": float(ticks.compute_ms.max()),
        },
        "max_period_s": float(np.diff(ticks.t_ns).max() * 1e-9) if n > 1 else None,
        "first_s": _seconds(ticks.t_ns[0], t0),
        "last_s": _seconds(ticks.t_ns[-1], t0),
    }
    # Diagnostic counters the station may add to its ticks (dropped, malformed, stale...):
    # numbers are reported by their last value (totals) and their largest.
    diag = {}
    for k, values in ticks.extra.items():
        nums = [v for v in values if isinstance(v, (int, float)) and not isinstance(v, bool)]
        if nums:
            diag[k] = {"last": nums[-1], "max": max(nums)}
        elif values and all(isinstance(v, Mapping) for v in values):
            diag[k] = {"last": values[-1]}
    if diag:
        out["diagnostics"] = diag
    return out


# --- re-running the controller ----------------------------------------------------------------


@dataclass(frozen=True)
class TickInputs:
    """What the controller was fed for a batch of k setpoints.

    index : (k, 2) rows of (drone number in ``drones``, setpoint index in that drone's log).
    pos_m, vel_mps : (k, 3).  yaw_rad : (k,).  ref_pos_m, ref_vel_mps, ref_acc_mps2 : (k, 3).
    tick_ns : (k,) the setpoint stamp (one tick shares one stamp).
    explicit : (k,) bool, the state came from an ``/<drone>/input`` record.
    maybe_dead_reckoned : (k,) bool, an inferred state old enough that the station may have
    flown the drone on its dead-reckoned prediction instead (see ``inputs_of``).
    unmatched : controlled setpoints without a state or reference before them (left out).
    """

    drones: list[str]
    index: IntArray
    pos_m: Array
    vel_mps: Array
    yaw_rad: Array
    ref_pos_m: Array
    ref_vel_mps: Array
    ref_acc_mps2: Array
    tick_ns: IntArray
    explicit: npt.NDArray[np.bool_]
    maybe_dead_reckoned: npt.NDArray[np.bool_]
    unmatched: int


def inputs_of(log: RunLog, stale_s: float = math.inf, ts_s: float = 0.1) -> TickInputs:
    """The controller's inputs for every setpoint of a controlled (airborne) mode.

    Reference: the drone's reference record with the setpoint's ``stamp_ns`` (the station
    stamps both with the tick's time); else the latest one logged at or before the setpoint.

    State, explicit: the ``/<drone>/input`` record with the setpoint's ``stamp_ns``, if the
    station wrote one (exactly the arrays it passed to the controller).

    State, inferred otherwise: the drone's latest state *logged* (MCAP log time) at or before
    the setpoint, ties broken by file order. The station's runner logs a state only when a tick
    takes it (the newest per drone) and logs it, the tick's references and its setpoints with
    one log time, so this is the state that tick used, with one exception: a drone whose state
    is older than ``stale_s`` is flown on a dead-reckoned prediction (``mission.step``), which
    the log does not hold. Such setpoints (state logged more than ``stale_s - ts_s / 2`` before
    the setpoint: the age is measured on another clock, so the boundary tick is included) are
    flagged ``maybe_dead_reckoned``.
    """
    names = list(log.drones)
    rows: list[tuple[int, int]] = []
    pos, vel, yaw, rp, rv, ra, tick, explicit, dead = [], [], [], [], [], [], [], [], []
    unmatched = 0
    stale_ns = (stale_s - 0.5 * ts_s) * 1e9
    for di, name in enumerate(names):
        d = log.drones[name]
        controlled = [j for j, m in enumerate(d.sp_mode) if m in CONTROLLED_MODES]
        if not controlled:
            continue
        s_order = np.argsort(d.state_log_ns, kind="stable")
        s_log = d.state_log_ns[s_order]
        r_by_stamp = {int(t): j for j, t in enumerate(d.ref_t_ns)}
        r_order = np.argsort(d.ref_log_ns, kind="stable")
        r_log = d.ref_log_ns[r_order]
        for j in controlled:
            stamp = int(d.sp_t_ns[j])
            ri = r_by_stamp.get(stamp)
            if ri is None:
                k = int(np.searchsorted(r_log, d.sp_log_ns[j], side="right")) - 1
                ri = int(r_order[k]) if k >= 0 else None
            given = d.inputs.get(stamp)
            si = int(np.searchsorted(s_log, d.sp_log_ns[j], side="right")) - 1
            if ri is None or (given is None and si < 0):
                unmatched += 1
                continue
            if given is not None:
                p, v, y, _ = given
                pos.append(p)
                vel.append(v)
                yaw.append(y)
                dead.append(False)
            else:
                s = int(s_order[si])
                pos.append(d.state_pos_m[s])
                vel.append(d.state_vel_mps[s])
                yaw.append(d.state_yaw_rad[s])
                dead.append(bool(d.sp_log_ns[j] - s_log[si] > stale_ns))
            explicit.append(given is not None)
            rows.append((di, j))
            rp.append(d.ref_pos_m[ri])
            rv.append(d.ref_vel_mps[ri])
            ra.append(d.ref_acc_mps2[ri])
            tick.append(stamp)
    return TickInputs(
        drones=names,
        index=np.array(rows, dtype=np.int64).reshape(-1, 2),
        pos_m=_vecs(pos),
        vel_mps=_vecs(vel),
        yaw_rad=np.array(yaw, dtype=float),
        ref_pos_m=_vecs(rp),
        ref_vel_mps=_vecs(rv),
        ref_acc_mps2=_vecs(ra),
        tick_ns=_ints(tick),
        explicit=np.array(explicit, dtype=bool),
        maybe_dead_reckoned=np.array(dead, dtype=bool),
        unmatched=unmatched,
    )


ControllerFactory = Callable[[Any, Sequence[str]], Any]
"""``factory(fleet, drone_ids) -> controller`` with ``.step(...)`` and ``.law_keys``."""


def default_controller(
    fleet: Any, drone_ids: Sequence[str], on_synthesize: Callable[[Any], None] | None = None
) -> Any:
    """The controller ``station up`` flies the recorded fleet with: the mission reference of
    the fleet file and the tracking controller built for it (``station.mission.planning``),
    its laws from the law cache (``on_synthesize(problem)`` is called before a missing law is
    synthesized)."""
    return build_controller(fleet, build_mission(fleet), on_synthesize)


_QUANTITIES = ("thrust", "roll", "pitch", "v")


@dataclass(frozen=True)
class CheckResult:
    """The controller re-run against the recorded setpoints.

    compared : setpoints re-run and compared.  explicit : of those, with a recorded input.
    skipped : setpoints that differ but whose state may have been dead-reckoned (not in the
    log: not counted as a difference).  unmatched : controlled setpoints without inputs.
    max_abs : largest |recorded - recomputed| per quantity over the compared setpoints.
    worst : where the largest difference is (drone, t_s, quantity, recorded, recomputed).
    exceed : compared setpoints beyond the tolerance.  laws_recorded, laws_rebuilt : hash per
    axis; laws_ok : they agree.  tolerance : CHECK_ATOL.
    ok : laws agree, something was compared, nothing beyond the tolerance.
    """

    compared: int
    explicit: int
    skipped: int
    unmatched: int
    max_abs: dict[str, float]
    worst: dict[str, Any] | None
    exceed: int
    laws_recorded: dict[str, str]
    laws_rebuilt: dict[str, str]
    laws_ok: bool
    tolerance: float
    ok: bool
    problems: list[str]
    notes: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return {
            "ok": self.ok,
            "compared": self.compared,
            "explicit_inputs": self.explicit,
            "skipped_dead_reckoned": self.skipped,
            "unmatched": self.unmatched,
            "tolerance": self.tolerance,
            "max_abs": self.max_abs,
            "exceed": self.exceed,
            "worst": self.worst,
            "laws_ok": self.laws_ok,
            "laws_recorded": self.laws_recorded,
            "laws_rebuilt": self.laws_rebuilt,
            "problems": self.problems,
            "notes": self.notes,
        }


def _law_keys(controller: Any) -> dict[str, str]:
    keys = controller.law_keys
    if isinstance(keys, Mapping):
        return {str(k): str(v) for k, v in keys.items()}
    return {a: str(k) for a, k in zip("xyz", keys, strict=True)}


def _law_digests(controller: Any) -> dict[str, str]:
    laws = getattr(controller, "laws", None)
    if laws is None:
        return {}
    return {f"{a}_digest": law.digest() for a, law in zip("xyz", laws, strict=True)}


def _laws_agree(recorded: Mapping[str, str], rebuilt: Mapping[str, str]) -> bool:
    """Every rebuilt key is recorded with the same value; recorded keys that the replay does
    not compute are ignored (a digest is compared when both sides have it)."""
    return bool(recorded) and all(str(recorded.get(k)) == v for k, v in rebuilt.items())


def check(
    log: RunLog,
    factory: ControllerFactory | None = None,
    tolerance: float = CHECK_ATOL,
) -> CheckResult:
    """Re-run the tracking controller on the recorded inputs; compare with the setpoints.

    The controller is rebuilt from the recorded fleet file (its law hashes must equal the
    recorded ones) and stepped once per tick with that tick's drones as one batch, in time
    order. Thrust, roll, pitch and the flat input v of each setpoint are compared.

    Raises
    ------
    ConfigError
        The log holds no valid fleet file.
    """
    problems: list[str] = []
    fleet = log.fleet()
    ctrl = (factory or default_controller)(fleet, list(log.drones))
    rebuilt = _law_keys(ctrl)
    digests = _law_digests(ctrl)
    laws_ok = _laws_agree(log.laws, rebuilt) and all(
        log.laws[k] == v for k, v in digests.items() if k in log.laws
    )
    rebuilt = {**rebuilt, **digests}
    if not log.laws:
        problems.append("the log has no 'laws' metadata record: cannot confirm the law")
    elif not laws_ok:
        problems.append(f"law hashes differ: recorded {log.laws}, rebuilt {rebuilt}")
    notes: list[str] = []
    if laws_ok and not any(k in log.laws for k in digests):
        notes.append(
            "the log records problem hashes only: a law synthesized differently for the same "
            "problem would pass the hash check (the setpoint comparison still catches it)"
        )
    c = fleet.controller
    inp = inputs_of(log, stale_s=c.stale_state_s, ts_s=c.ts_s)
    k = len(inp.index)
    rec_u, rec_v = np.zeros((k, 3)), np.zeros((k, 3))
    for row, (di, j) in enumerate(inp.index):
        d = log.drones[inp.drones[di]]
        rec_u[row], rec_v[row] = d.sp_u[j], d.sp_v_mps2[j]
    new_u, new_v = np.zeros((k, 3)), np.zeros((k, 3))
    order = np.argsort(inp.tick_ns, kind="stable")
    _, starts = np.unique(inp.tick_ns[order], return_index=True)
    bounds = [*starts.tolist(), k]
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        sel = order[a:b]
        out = ctrl.step(
            inp.pos_m[sel],
            inp.vel_mps[sel],
            inp.yaw_rad[sel],
            inp.ref_pos_m[sel],
            inp.ref_vel_mps[sel],
            inp.ref_acc_mps2[sel],
        )
        new_u[sel] = np.asarray(out.u, dtype=float).reshape(-1, 3)
        new_v[sel] = np.asarray(out.v_mps2, dtype=float).reshape(-1, 3)
    diff = np.column_stack([np.abs(rec_u - new_u), np.abs(rec_v - new_v).max(axis=1)])
    diff = np.where(np.isnan(diff), np.inf, diff)  # NaN is a difference, never agreement
    beyond = diff.max(axis=1) > tolerance if k else np.zeros(0, dtype=bool)
    skip = beyond & inp.maybe_dead_reckoned
    keep = ~skip
    exceed = int((beyond & keep).sum())
    compared = int(keep.sum())
    max_abs = {
        q: float(diff[keep, i].max()) if compared else 0.0 for i, q in enumerate(_QUANTITIES)
    }
    worst = None
    if compared:
        masked = np.where(keep[:, None], diff, -1.0)
        row, col = (int(i) for i in np.unravel_index(int(np.argmax(masked)), masked.shape))
        q = _QUANTITIES[col]
        di, _ = inp.index[row]
        worst = {
            "drone": inp.drones[di],
            "t_s": _seconds(inp.tick_ns[row], log.first_log_ns),
            "quantity": q,
            "recorded": rec_v[row].tolist() if q == "v" else float(rec_u[row, col]),
            "recomputed": new_v[row].tolist() if q == "v" else float(new_u[row, col]),
            "abs_diff": float(diff[row, col]),
        }
    if compared == 0:
        problems.append("no setpoint of an airborne mode with a state and reference to re-run")
    if exceed:
        problems.append(f"{exceed} of {compared} setpoints differ by more than {tolerance:g}")
    if skip.any():
        notes.append(
            f"{int(skip.sum())} setpoints of drones whose state was stale were not compared: "
            "the station flew them on a dead-reckoned state the log does not hold"
        )
    ok = laws_ok and compared > 0 and exceed == 0
    return CheckResult(
        compared,
        int(inp.explicit[keep].sum()),
        int(skip.sum()),
        inp.unmatched,
        max_abs,
        worst,
        exceed,
        dict(log.laws),
        rebuilt,
        laws_ok,
        tolerance,
        ok,
        problems,
        notes,
    )


# --- republishing -----------------------------------------------------------------------------


def wire_key(fleet: str, topic: str) -> str:
    """The Zenoh key a recorded topic is republished on.

    ``/<drone>/state`` and ``/<drone>/setpoint`` go to their wire keys
    (``swarm/<fleet>/<drone>/state``...); the other per-drone topics to
    ``swarm/<fleet>/<drone>/<leaf>``; station topics (``/station/tick``) to
    ``swarm/<fleet>/@station/<leaf>``; anything else under ``swarm/<fleet>/@replay/...``.
    """
    split = _split_topic(topic)
    prefix = messages.fleet_prefix(fleet)
    if split is not None:
        return f"{prefix}/{split[0]}/{split[1]}"
    parts = [p for p in topic.split("/") if p]
    if len(parts) == 2 and parts[0] == "station":
        return f"{prefix}/@station/{parts[1]}"
    safe = "/".join(p if _NAME_RE.fullmatch(p) else "_" for p in parts) or "_"
    return f"{prefix}/@replay/{safe}"


@dataclass(frozen=True)
class PublishReport:
    published: int
    keys: int
    duration_s: float
    stopped: bool


def publish(
    log: RunLog,
    bus: Any,
    fleet: str,
    rate: float = 1.0,
    *,
    topics: Callable[[str], bool] | None = None,
    stop: threading.Event | None = None,
    on_message: Callable[[int, str], None] | None = None,
) -> PublishReport:
    """Put every recorded message on ``bus`` with its original timing scaled by ``1 / rate``.

    Parameters
    ----------
    log : the log.  bus : a ``station.io.bus.Bus`` (e.g. ``ZenohBus``).
    fleet : the key namespace (``swarm/<fleet>/...``).
    rate : speed-up (2.0: twice as fast); ``math.inf`` publishes as fast as possible.
    topics : a filter on the recorded topic names.  stop : set it to stop early.
    on_message : called with (index, key) after each put.

    Message ``i`` is put at ``t_start + (log_ns[i] - log_ns[0]) / rate`` on absolute deadlines
    (``time.monotonic_ns``), so a slow put never accumulates as drift.
    """
    if not rate > 0:
        raise ValueError(f"rate must be > 0, got {rate}")
    stop = stop or threading.Event()
    rows = [r for r in log.raw if topics is None or topics(r[1])]
    keys: dict[str, str] = {}
    t_start = time.monotonic_ns()
    n = 0
    base = rows[0][0] if rows else 0
    for log_ns, topic, payload in rows:
        if math.isfinite(rate):
            due = t_start + int((log_ns - base) / rate)
            delay = due - time.monotonic_ns()
            if delay > 0 and stop.wait(delay * 1e-9):
                break
        if stop.is_set():
            break
        key = keys.get(topic)
        if key is None:
            key = keys[topic] = wire_key(fleet, topic)
        bus.publish(key, payload)
        if on_message is not None:
            on_message(n, key)
        n += 1
    return PublishReport(n, len(keys), (time.monotonic_ns() - t_start) * 1e-9, stop.is_set())

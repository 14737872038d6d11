"""Summary statistics of a run log: tracking error, input use, modes, faults, ticks.

    summary = summarize(load_log(path))     # JSON-ready dict (``station replay``)

Matching by time. The tracking error of a drone is measured at each of its reference samples:
the state position is interpolated linearly (per axis) at the reference's ``stamp_ns`` between
the two state samples around it (by the states' ``stamp_ns``); references outside the span of
the states are not counted. When the two clocks do not overlap at all (a state source stamping
with another clock), the receive times (MCAP log times, the recorder's clock) are used instead;
``time_base`` in the summary says which.

Separation (``separation`` in the summary). On the union of every drone's state stamps, each
drone's position is interpolated linearly (per axis) inside the span of its states; a pair is
counted at the instants when at least one of its drones is airborne (the mode of its newest
setpoint at or before that instant; a drone without setpoints counts as airborne). Per pair:
the smallest normalized distance ``||(p_i - p_j) / r_ij||`` (``r_ij`` the larger radius of the
two per axis, from the recorded fleet, else the defaults) and when it happened. A fleet with
more than ``SEPARATION_MAX_SAMPLES`` pair-samples is evaluated on every k-th stamp (said in
``stride``). Above ``separation.PRUNE_ABOVE_PAIRS`` pairs (~200 drones) not every pair is
computed: per window of stamps a k-d tree on each drone's box finds the pairs that come within
``reach`` (``SEPARATION_REACH``, or the closest pair's distance if larger), and only those are
listed (``reach`` in the summary; None: every pair); the stride then bounds the drone-samples
(``SEPARATION_MAX_POSITIONS``).
"""

from __future__ import annotations

import math
import re
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from station.analysis.logs import (
    CONTROLLED_MODES,
    FAULT_MODES,
    Array,
    DroneLog,
    IntArray,
    ModeChange,
    RunLog,
    TickLog,
    seconds,
)
from station.config import SEPARATION_RADII_M
from station.control.flat import G_MPS2
from station.errors import ConfigError
from station.mission.separation import PRUNE_ABOVE_PAIRS, Pairs, PairSet, box_pairs

SEPARATION_MAX_SAMPLES = 20_000_000
"""Pair-samples the separation summary evaluates at most (then on every k-th stamp)."""
SEPARATION_MAX_POSITIONS = 4_000_000
"""Above ``PRUNE_ABOVE_PAIRS`` pairs: interpolated positions (drone-samples) the separation
summary keeps at most (then on every k-th stamp; 10,000 drones: 400 stamps, ~100 MB)."""
SEPARATION_REACH = 3.0
"""Above ``PRUNE_ABOVE_PAIRS`` pairs the summary lists the pairs that came within this
normalized distance of each other (and the closest pair, wherever it is)."""
SEPARATION_WINDOW = 20
"""Stamps per window of the search for those pairs (one box per drone and window)."""

# --- analysis ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class Limits:
    """Input limits the run's setpoints are measured against (from the recorded fleet)."""

    tmax_mps2: float
    eps_max_rad: float
    source: str  # "fleet" or "paper defaults (no valid fleet record)"
    tmin_mps2: float = 0.0


def limits_of(log: RunLog) -> Limits:
    """Tmax = tmax_g * g and eps_max of the recorded fleet, else the paper's values."""
    try:
        ctrl = log.fleet().controller
        return Limits(ctrl.tmax_g * G_MPS2, ctrl.eps_max_rad, "fleet", ctrl.tmin_g * G_MPS2)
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
        modes = [{"t_s": seconds(c.t_ns, t0), "mode": c.mode, "reason": c.reason} for c in changes]
        for c in changes:
            if c.mode in FAULT_MODES:
                faults.append(
                    {"drone": name, "t_s": seconds(c.t_ns, t0), "mode": c.mode, "reason": c.reason}
                )
        for t_ns, link, detail in d.links:
            if link == "lost":
                faults.append(
                    {
                        "drone": name,
                        "t_s": seconds(t_ns, t0),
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
            "hover_estimate_g": _hover_estimate_g(d),
            "modes": modes,
            "worker": _worker(d),
            "links": [
                {"t_s": seconds(t, t0), "link": link, "detail": detail}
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
        "duration_s": seconds(log.last_log_ns, t0),
        "last_message_s": seconds(log.last_log_ns, t0),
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
            "tmin_mps2": lim.tmin_mps2,
            "eps_max_rad": lim.eps_max_rad,
            "source": lim.source,
        },
        "per_drone": per_drone,
        "separation": separation_summary(log, t0),
        "faults": faults,
        "ticks": _tick_summary(log.ticks, t0),
        "requests": requests_of(log, t0),
    }


def requests_of(log: RunLog, t0: int) -> list[dict[str, Any]]:
    """The operator requests of an interactive run with their answers (``/station/request``):
    time, request, drones, accepted, reason, planned duration and time scaling."""
    import json

    out = []
    for log_ns, topic, payload in log.raw:
        if topic != "/station/request":
            continue
        try:
            a = json.loads(payload)
            out.append(
                {
                    "t_s": seconds(log_ns, t0),
                    "request": str(a["request"]["request"]),
                    "drones": list(a.get("drones") or a["request"].get("drones") or []),
                    "accepted": bool(a["accepted"]),
                    "reason": str(a.get("reason", "")),
                    "duration_s": float(a.get("duration_s", 0.0)),
                    "time_scale": float(a.get("time_scale", 1.0)),
                }
            )
        except (ValueError, KeyError, TypeError):
            continue  # counted with the topic; a malformed record is not a request
    return out


@dataclass(frozen=True, eq=False)
class SeparationSeries:
    """The pairs' normalized distances over a run (see the module docstring).

    names : the drones with states.  pairs : the pairs computed (margin 0), pair order: every
    pair, or above ``PRUNE_ABOVE_PAIRS`` pairs those that came within ``reach``.  t_ns : (K,)
    the grid (state stamps).  d : (P, K) normalized distances, NaN where a drone has no state
    or neither drone of the pair flies.  pos_m : (n, K, 3) the interpolated positions.
    radii_source : "fleet" or the defaults.  stride : every stride-th stamp was used.
    reach : None (every pair), or the normalized distance within which every pair was found
    (at least ``SEPARATION_REACH``, and at least the closest pair's).
    """

    names: list[str]
    pairs: PairSet
    t_ns: IntArray
    d: Array
    pos_m: Array
    radii_source: str
    stride: int
    reach: float | None = None


def _near_pairs(pos: Array, air: npt.NDArray[np.bool_], every: Pairs) -> tuple[PairSet, float]:
    """The pairs that come within the reach at some stamp where one of them flies, and the
    reach: ``max(SEPARATION_REACH, U)``, U an upper bound of the smallest counted distance (the
    drones' nearest neighbours at one stamp per window), so the closest pair is among them.

    Per window of ``SEPARATION_WINDOW`` stamps, a pair within the reach at one of its stamps
    has its two boxes (each drone's positions over the window) within the reach:
    ``separation.box_pairs``.
    """
    from scipy.spatial import cKDTree

    n, k = pos.shape[:2]
    finite = np.all(np.isfinite(pos), axis=2)  # (n, K)
    upper = np.inf
    for w0 in range(0, k, SEPARATION_WINDOW):
        q = min(w0 + SEPARATION_WINDOW // 2, k - 1)
        idx = np.flatnonzero(finite[:, q])
        if idx.size < 2:
            continue
        x = pos[idx, q] / every.r_max_m
        _, nn = cKDTree(x).query(x, k=2)
        own = np.arange(idx.size)
        a, b = idx, idx[np.where(nn[:, 1] == own, nn[:, 0], nn[:, 1])]
        valid = air[a, q] | air[b, q]
        if np.any(valid):
            rij = np.maximum(every.drone_radii_m[a], every.drone_radii_m[b])
            d = np.linalg.norm((pos[a, q] - pos[b, q]) / rij, axis=1)
            upper = min(upper, float(d[valid].min()))
    reach = max(SEPARATION_REACH, upper) if np.isfinite(upper) else SEPARATION_REACH
    keys = []
    for w0 in range(0, k, SEPARATION_WINDOW):
        win, seen = pos[:, w0 : w0 + SEPARATION_WINDOW], finite[:, w0 : w0 + SEPARATION_WINDOW]
        ok = np.any(seen, axis=1)
        if np.count_nonzero(ok) < 2:
            continue
        flies = np.any(air[:, w0 : w0 + SEPARATION_WINDOW] & seen, axis=1)
        with np.errstate(invalid="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN rows: not ``ok``
            lo, hi = np.nanmin(win, axis=1), np.nanmax(win, axis=1)
        a, b = box_pairs(lo, hi, ok, every, reach)
        keep = flies[a] | flies[b]
        keys.append(a[keep].astype(np.int64) * n + b[keep])
    key = np.unique(np.concatenate(keys)) if keys else np.zeros(0, dtype=np.int64)
    return every.among((key // n).astype(np.intp), (key % n).astype(np.intp)), reach


def separation_series(log: RunLog) -> SeparationSeries | None:
    """The normalized distance of every pair (above ``PRUNE_ABOVE_PAIRS`` pairs: of the pairs
    that came near, ``_near_pairs``) on the union of the state stamps (None with fewer than two
    drones with states)."""
    names = [n for n, d in log.drones.items() if len(d.state_t_ns) >= 1]
    if len(names) < 2:
        return None
    radii, source = {n: SEPARATION_RADII_M for n in names}, "defaults (no valid fleet record)"
    try:
        fleet = log.fleet()
        by_id = dict(zip(fleet.drone_ids, fleet.separation_radii_m, strict=True))
        radii = {n: by_id.get(n, fleet.separation.radii_m) for n in names}
        source = "fleet"
    except ConfigError:
        pass
    every = Pairs.of(np.array([radii[n] for n in names], dtype=float), 0.0)
    large = every.n_pairs > PRUNE_ABOVE_PAIRS
    grid = np.unique(np.concatenate([log.drones[n].state_t_ns for n in names]))
    budget = (
        (every.n, SEPARATION_MAX_POSITIONS) if large else (every.n_pairs, SEPARATION_MAX_SAMPLES)
    )
    stride = max(1, int(np.ceil(budget[0] * grid.size / budget[1])))
    grid = grid[::stride]
    base = int(grid[0])
    x = (grid - base).astype(float)
    pos = np.full((len(names), grid.size, 3), np.nan)
    air = np.ones((len(names), grid.size), dtype=bool)
    for k, n in enumerate(names):
        d = log.drones[n]
        order = np.argsort(d.state_t_ns, kind="stable")
        ts, ps = d.state_t_ns[order], d.state_pos_m[order]
        inside = (grid >= ts[0]) & (grid <= ts[-1])
        xs = (ts - base).astype(float)
        for a in range(3):
            pos[k, inside, a] = np.interp(x[inside], xs, ps[:, a])
        if len(d.sp_t_ns):
            so = np.argsort(d.sp_t_ns, kind="stable")
            flying = np.array([d.sp_mode[i] in CONTROLLED_MODES for i in so])
            at = np.searchsorted(d.sp_t_ns[so], grid, side="right") - 1
            air[k] = np.where(at >= 0, flying[np.maximum(at, 0)], False)
    pairs, reach = _near_pairs(pos, air, every) if large else (every.every, None)
    dist = np.full((pairs.n_pairs, grid.size), np.nan)
    rows = max(1, SEPARATION_MAX_SAMPLES // (20 * grid.size))  # ~25 MB of differences
    for s in range(0, pairs.n_pairs, rows):
        i, j, r = pairs.i[s : s + rows], pairs.j[s : s + rows], pairs.radii_m[s : s + rows]
        dn = np.linalg.norm((pos[i] - pos[j]) / r[:, None, :], axis=-1)
        dist[s : s + rows] = np.where(air[i] | air[j], dn, np.nan)
    return SeparationSeries(names, pairs, grid, dist, pos, source, stride, reach)


def separation_summary(log: RunLog, t0: int) -> dict[str, Any]:
    """The closest approach of every pair of drones (see the module docstring).

    Returns ``{"radii_source", "stride", "reach", "min_normalized", "inside", "pairs": [{"a",
    "b", "min_normalized", "min_m", "t_s", "t_ns"}, ...]}``, pairs closest first; ``inside``
    counts the pairs that came inside their ellipsoid (min_normalized < 1). ``reach``: None
    when every pair is listed; above ``PRUNE_ABOVE_PAIRS`` pairs, only those whose closest
    approach is within it (the closest pair always is).
    """
    out: dict[str, Any] = {"radii_source": None, "stride": 1, "reach": None,
                           "min_normalized": None, "inside": 0, "pairs": []}  # fmt: skip
    series = separation_series(log)
    if series is None:
        return out
    rows: list[dict[str, Any]] = []
    names, pairs = series.names, series.pairs
    for p in range(pairs.n_pairs):
        ok = np.isfinite(series.d[p])
        if not np.any(ok):
            continue
        q = int(np.flatnonzero(ok)[np.argmin(series.d[p][ok])])
        if series.reach is not None and series.d[p, q] > series.reach:
            continue  # found with its box, but never within the reach: not listed
        i, j = int(pairs.i[p]), int(pairs.j[p])
        dist_m = float(np.linalg.norm(series.pos_m[i, q] - series.pos_m[j, q]))
        rows.append({"a": names[i], "b": names[j], "min_normalized": float(series.d[p, q]),
                     "min_m": dist_m, "t_s": seconds(series.t_ns[q], t0),
                     "t_ns": int(series.t_ns[q])})  # fmt: skip
    rows.sort(key=lambda r: r["min_normalized"])
    out.update(
        radii_source=series.radii_source,
        stride=series.stride,
        reach=series.reach,
        min_normalized=rows[0]["min_normalized"] if rows else None,
        inside=sum(r["min_normalized"] < 1.0 for r in rows),
        pairs=rows,
    )
    return out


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


def _hover_estimate_g(d: DroneLog) -> float | None:
    """The drone's last hover-thrust estimate in flight, as the vertical disturbance in g
    (``/<drone>/input`` dist_mps2[2]: -0.1 for a drone needing 10 % more thrust than its
    hover_pwm gives); None when the log has no estimate (off, or an older station)."""
    flying = [t for t in sorted(d.input_dist) if d.input_dist[t][2] != 0.0]
    return float(d.input_dist[flying[-1]][2]) / G_MPS2 if flying else None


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
            "t_s": seconds(d.sp_t_ns[j], t0),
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
        "first_s": seconds(ticks.t_ns[0], t0),
        "last_s": seconds(ticks.t_ns[-1], t0),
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

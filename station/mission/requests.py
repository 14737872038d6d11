"""Planning an operator's requests in flight: pure, one request at a time, against the fleet.

Pure numpy/scipy (no clock, no I/O). ``station up --interactive`` (``station.runtime.
interactive``) calls :func:`plan_request` between two control steps with what the loop has:
the plan, the modes, the reference every drone follows now and the measured positions. The
result is a new :class:`~station.mission.planning.MissionPlan` (and the mode commands to send
with it), or a :class:`RequestRefused` whose message names the drone, the bound and by how
much.

The reference of an interactive run (:class:`DroneReferences`). Each drone follows its own
part, a :class:`~trajectories.Reference` of one drone placed on that drone's mission clock at
``offsets_s[i]``; before its part the drone's previous part is no longer asked for (time only
moves forward), after it the part holds its last point at rest. An accepted request replaces
the parts of its drones only, starting at the request's instant from the reference the drone
was following then (position, velocity and acceleration: the new part is a quintic B-spline
with those boundary values), so the reference stays continuous in p, v and a.

Checks, the same as a mission's (``station.mission.planning``):

- workspace: the new parts stay inside the fleet's workspace (``check_workspace``);
- input box: the tracking controller was built for the fleet file's mission, i.e. for its
  Vref box (``TrackingController.vref_lo``, ``vref_hi``); its error box lies inside
  dV = Vc~ (-) Vref only for references whose v_ref stays in that box. A request whose v_ref
  leaves it is slowed down (time scaling) just enough, by at most ``max_time_scale``;
  beyond that it is refused, naming the drone, the axis, the bound and the excess;
- separation: every pair with a drone airborne is sampled over the future of the new plan
  (every ``SEPARATION_DT_S``) against its planning threshold (``Pairs.plan_threshold``); a
  go-to of several drones that starts from rest and conflicts is split into waves by
  ``separation.stagger_transfer``; what still conflicts is refused, naming the pair, when and
  how close.

Requests: ``takeoff`` (waiting drones; climb straight up to ``height_m``), ``go_to`` (a rest
point per drone in ``duration_s``), ``follow`` (a trajectory per drone, after a transfer to
its first point), ``land`` (descend to the floor in ``duration_s``, then the mode machine's
landing: the drone is landed once down), ``stop`` (motors off at once), ``hold`` (brake to rest
where the drone is; what the station does when its operator is lost).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np
import numpy.typing as npt
from scipy.interpolate import BSpline

from station.errors import ConfigError, InfeasibleError, StationError
from station.mission.modes import (
    HOLD,
    LANDING,
    TAKEOFF,
    TRACKING,
    WAITING,
    MissionPhases,
    ModeCommand,
    ModeState,
    airborne,
    axis_durations,
    own_reference,
)
from station.mission.planning import MissionPlan
from station.mission.separation import MissionCheck, Pairs, box_pairs, stagger_transfer
from trajectories import Reference, RefSample, Segment, concatenate, takeoff, vref_box
from trajectories.feasibility import check_workspace

Array = npt.NDArray[np.float64]

AXES = ("x", "y", "z")
MODE_NAMES = ("waiting", "takeoff", "tracking", "hold", "landing", "landed", "stopped")
SEPARATION_DT_S = 0.02
"""Sampling step of the separation check of a request (s): at 1 m/s relative speed and the
smallest default radius (0.12 m), d_ij moves by at most 0.17 between samples, well inside the
planning threshold's margin (1 + 2 * 0.05 / 0.12 = 1.83 by default)."""
MAX_FUTURE_S = 120.0
"""Longest future the separation check samples (s); a part that lasts longer holds its end
point, which is checked at the last sample."""
REST_TOL = 1e-6
"""Velocity and acceleration below this count as at rest (m/s, m/s^2)."""
SCALE_STEP = 1.02
"""Factor by which a request's duration grows while searching the least time scaling that
fits its v_ref in the certified box (a start in motion makes it non-analytic)."""


class RequestRefused(StationError):
    """An operator request the station cannot make safe; the message says why."""


@dataclass(frozen=True)
class RequestLimits:
    """What a request is checked against (SI units).

    vref_lo_mps2, vref_hi_mps2 : (3,) the box of v_ref the tracking controller was built for.
    ws_lo_m, ws_hi_m : (3,) the workspace.
    pairs : the fleet's pairs with their radii (None: one drone, nothing to check).
    max_time_scale : the most a request is slowed down to fit the box (else refused).
    speed_mps, accel_mps2 : the timing of transfers the station adds (to a trajectory's start).
    """

    vref_lo_mps2: tuple[float, float, float]
    vref_hi_mps2: tuple[float, float, float]
    ws_lo_m: tuple[float, float, float]
    ws_hi_m: tuple[float, float, float]
    pairs: Pairs | None = None
    max_time_scale: float = 4.0
    speed_mps: float = 0.3
    accel_mps2: float = 0.5


@dataclass(frozen=True, eq=False)
class DroneReferences(Reference):
    """A fleet reference made of one part per drone, each on its own clock (module docstring).

    ``segments`` is the first drone's part (``Reference`` needs some); ``parts[i]`` is drone
    i's :class:`Reference` of one drone, flown from ``offsets_s[i]`` on its mission clock.
    """

    parts: tuple[Reference, ...] = ()
    offsets_s: tuple[float, ...] = ()

    @classmethod
    def of(
        cls, parts: Sequence[Reference], offsets_s: Sequence[float], drone_ids: Sequence[str]
    ) -> DroneReferences:
        if len(parts) != len(offsets_s) or len(parts) != len(drone_ids):
            raise ConfigError(
                f"{len(parts)} parts, {len(offsets_s)} offsets for {len(drone_ids)} drones"
            )
        for p in parts:
            if p.n_drones != 1:
                raise ConfigError(f"each part is one drone's, got {p.n_drones}")
        # Reference's own fields describe the fleet's first parts side by side (its shape)
        return cls(
            parts[0].segments,
            (drone_ids[0],),
            parts=tuple(parts),
            offsets_s=tuple(float(t) for t in offsets_s),
        )

    @property
    def fleet_ids(self) -> tuple[str, ...]:
        return tuple(p.drone_ids[0] for p in self.parts)

    @property
    def n_drones(self) -> int:
        return len(self.parts)

    def end_s(self) -> Array:
        """(n,) mission-clock time at which each drone's part ends (s)."""
        return np.array([o + p.duration_s for p, o in zip(self.parts, self.offsets_s, strict=True)])

    def evaluate(self, t_s: npt.ArrayLike) -> RefSample:
        """Every drone's part at mission times ``t_s`` ((k,), s): arrays (n, k, 3)."""
        t = np.atleast_1d(np.asarray(t_s, dtype=float))
        n = len(self.parts)
        out = np.zeros((4, n, t.size, 3))
        for i, (p, o) in enumerate(zip(self.parts, self.offsets_s, strict=True)):
            s = p.evaluate(t - o)
            out[0, i], out[1, i], out[2, i], out[3, i] = (
                s.pos_m[0], s.vel_mps[0], s.acc_mps2[0], s.jerk_mps3[0],
            )  # fmt: skip
        return RefSample(t, out[0], out[1], out[2], out[3])

    def with_part(self, i: int, part: Reference, offset_s: float) -> DroneReferences:
        parts = list(self.parts)
        offs = list(self.offsets_s)
        parts[i] = part.with_drone_ids((self.parts[i].drone_ids[0],))
        offs[i] = float(offset_s)
        return DroneReferences.of(parts, offs, self.fleet_ids)


@dataclass(frozen=True)
class Planned:
    """An accepted request: the new plan, commands to send with it, what the answer says.

    lands : drone indices whose part ends on the floor: the mode machine's ``land`` is sent
        for each once its part has ended (``land_at_s``, station time).
    """

    plan: MissionPlan
    commands: tuple[ModeCommand, ...] = ()
    duration_s: float = 0.0
    time_scale: float = 1.0
    note: str = ""
    lands: tuple[int, ...] = ()
    land_at_s: tuple[float, ...] = ()
    drones: tuple[int, ...] = field(default_factory=tuple)


# --- building blocks --------------------------------------------------------------------------


def quintic(
    p0: npt.ArrayLike, v0: npt.ArrayLike, a0: npt.ArrayLike, p1: npt.ArrayLike,
    duration_s: float, v1: npt.ArrayLike | None = None, a1: npt.ArrayLike | None = None,
    name: str = "go_to",
) -> Reference:  # fmt: skip
    """The quintic B-spline (one knot interval) from (p0, v0, a0) to (p1, v1, a1) in T s.

    Parameters
    ----------
    p0, v0, a0, p1, v1, a1 : (n, 3) boundary values (m, m/s, m/s^2); v1, a1 default to rest.
    duration_s : T (s), > 0.

    Returns
    -------
    Reference of n drones with one segment; in the Bernstein basis the control points are
    p0, p0 + v0 T/5, p0 + 2 v0 T/5 + a0 T^2/20, and symmetrically from p1.
    """
    T = float(duration_s)
    if not np.isfinite(T) or T <= 0.0:
        raise RequestRefused(f"duration_s must be > 0, got {duration_s}")
    p0, v0, a0, p1 = (np.atleast_2d(np.asarray(x, dtype=float)) for x in (p0, v0, a0, p1))
    v1 = np.zeros_like(p1) if v1 is None else np.atleast_2d(np.asarray(v1, dtype=float))
    a1 = np.zeros_like(p1) if a1 is None else np.atleast_2d(np.asarray(a1, dtype=float))
    c = np.stack(
        [
            p0,
            p0 + v0 * T / 5.0,
            p0 + 2.0 * v0 * T / 5.0 + a0 * T * T / 20.0,
            p1 - 2.0 * v1 * T / 5.0 + a1 * T * T / 20.0,
            p1 - v1 * T / 5.0,
            p1,
        ]
    )  # (6, n, 3)
    knots = np.concatenate([np.zeros(6), np.full(6, T)])
    return Reference((Segment(name, BSpline(knots, c, 5, extrapolate=False)),))


def _excess(ref: Reference, limits: RequestLimits) -> tuple[float, str]:
    """The largest ratio of the reference's v_ref to the certified box, and a sentence."""
    lo, hi = vref_box(ref, per_drone=True)
    blo, bhi = np.asarray(limits.vref_lo_mps2), np.asarray(limits.vref_hi_mps2)
    with np.errstate(divide="ignore", invalid="ignore"):
        r_hi = np.where(hi > 0.0, hi / np.where(bhi > 0, bhi, np.nan), 0.0)
        r_lo = np.where(lo < 0.0, lo / np.where(blo < 0, blo, np.nan), 0.0)
    r_hi = np.nan_to_num(r_hi, nan=np.inf)
    r_lo = np.nan_to_num(r_lo, nan=np.inf)
    ratio = np.maximum(r_hi, r_lo)  # (n, 3)
    d, ax = np.unravel_index(int(np.argmax(ratio)), ratio.shape)
    upper = r_hi[d, ax] >= r_lo[d, ax]
    value = hi[d, ax] if upper else lo[d, ax]
    bound = bhi[ax] if upper else blo[ax]
    text = (
        f"drone {ref.drone_ids[d]}: v_ref {AXES[ax]} {'upper' if upper else 'lower'} "
        f"{value:+.3f} m/s^2 beyond the certified Vref bound {bound:+.3f} m/s^2 by "
        f"{abs(value - bound):.3f} m/s^2"
    )
    return float(ratio[d, ax]), text


def fit_box(
    build: object, duration_s: float, limits: RequestLimits, rest_start: bool
) -> tuple[Reference, float, float]:
    """The reference ``build(T)`` for the least T >= ``duration_s`` whose v_ref fits the box.

    Returns (reference, T, factor = T / duration_s). From rest the factor is exact (v_ref
    scales as 1 / factor^2); from motion the duration grows by ``SCALE_STEP`` until it fits.
    Raises RequestRefused naming drone, axis, bound and excess when ``max_time_scale`` is not
    enough.
    """
    make = build  # Callable[[float], Reference]
    ref = make(duration_s)  # type: ignore[operator]
    ratio, text = _excess(ref, limits)
    if ratio <= 1.0:
        return ref, duration_s, 1.0
    first = text
    if rest_start:
        factor = float(np.sqrt(ratio)) * (1.0 + 1e-6)
    else:
        factor = SCALE_STEP
    while factor <= limits.max_time_scale * (1.0 + 1e-9):
        ref = make(duration_s * factor)  # type: ignore[operator]
        ratio, _ = _excess(ref, limits)
        if ratio <= 1.0:
            return ref, duration_s * factor, factor
        factor *= SCALE_STEP
    raise RequestRefused(
        f"too fast: {first}; slowing it down by up to {limits.max_time_scale:g} "
        f"(duration {duration_s * limits.max_time_scale:.2f} s) is not enough"
    )


def _workspace(ref: Reference, limits: RequestLimits) -> None:
    try:
        check_workspace(ref, limits.ws_lo_m, limits.ws_hi_m)
    except InfeasibleError as exc:
        raise RequestRefused(str(exc).replace("reference leaves", "would leave")) from None


# --- the fleet's future, for the separation check -----------------------------------------------


def future_positions(
    plan: MissionPlan, modes: ModeState, t_s: float, times_s: Array, pos_m: Array
) -> Array:
    """(n, k, 3) where every drone's reference is at station times ``times_s`` ((k,)) under
    ``modes``; drones on the ground stay at ``pos_m`` (n, 3)."""
    k = times_s.size
    out = np.repeat(np.asarray(pos_m, dtype=float)[:, None, :], k, axis=1)
    fly = airborne(modes.mode)
    ref = plan.reference
    follow = np.flatnonzero(fly & ~modes.own)
    if follow.size and isinstance(ref, DroneReferences):
        for i in follow:
            tm = times_s - modes.mission_t0_s[i]
            p = ref.parts[i]
            out[i] = p.evaluate(tm - ref.offsets_s[i]).pos_m[0]
    own = np.flatnonzero(fly & modes.own)
    if own.size:
        for j, t in enumerate(times_s):
            out[own, j] = own_reference(modes, float(t))[0][own]
    return out


def check_separation(
    plan: MissionPlan, modes: ModeState, t_s: float, pos_m: Array, limits: RequestLimits,
    horizon_s: float,
) -> None:  # fmt: skip
    """Raise RequestRefused when two drones (one airborne at least) would come closer than
    their planning threshold over ``horizon_s`` seconds from ``t_s`` under the new plan."""
    pairs = limits.pairs
    if pairs is None or pairs.n_pairs == 0:
        return
    fly = airborne(modes.mode)
    if not np.any(fly):
        return
    h = float(np.clip(horizon_s, SEPARATION_DT_S, MAX_FUTURE_S))
    times = t_s + np.arange(0.0, h + SEPARATION_DT_S, SEPARATION_DT_S)
    p = future_positions(plan, modes, t_s, times, pos_m)
    finite = np.all(np.isfinite(p), axis=(1, 2))
    # pairs whose sampled paths' bounding boxes are already far enough apart cannot conflict
    # at the samples (the normalized gap of the boxes bounds d_ij from below): skip them
    lo, hi = np.min(p, axis=1), np.max(p, axis=1)  # (n, 3)
    a, b = box_pairs(lo, hi, finite, pairs, pairs.plan_threshold_max)
    watched = (fly[a] | fly[b]) & finite[a] & finite[b]
    ps = pairs.among(a[watched], b[watched])
    gap = np.maximum(0.0, np.maximum(lo[ps.j] - hi[ps.i], lo[ps.i] - hi[ps.j]))
    near = np.linalg.norm(gap / ps.radii_m, axis=1) < ps.plan_threshold
    if not np.any(near):
        return
    ps = pairs.among(ps.i[near], ps.j[near])
    d = np.linalg.norm((p[ps.i] - p[ps.j]) / ps.radii_m[:, None, :], axis=-1)  # (P', k)
    short = d < ps.plan_threshold[:, None]
    if not np.any(short):
        return
    # the earliest conflict, and the pair's closest approach
    first = np.flatnonzero(short.any(axis=1))
    q = int(first[np.argmin([np.argmax(short[r]) for r in first])])
    j = int(np.argmin(d[q]))
    ids = plan.drone_ids
    raise RequestRefused(
        f"separation: {ids[ps.i[q]]} and {ids[ps.j[q]]} would come to "
        f"{d[q, j]:.2f} of their ellipsoid {times[j] - t_s:.1f} s from now, below the "
        f"planning threshold {ps.plan_threshold[q]:.2f} by "
        f"{ps.plan_threshold[q] - d[q, j]:.2f}"
    )


# --- requests -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Now:
    """The loop at the request's instant: station time, modes, the reference each drone
    follows (position, velocity, acceleration, (n, 3) each) and the measured positions."""

    t_s: float
    modes: ModeState
    ref_pos_m: Array
    ref_vel_mps: Array
    ref_acc_mps2: Array
    pos_m: Array


def _ids(plan: MissionPlan, drones: Sequence[int]) -> str:
    return ", ".join(plan.drone_ids[i] for i in drones)


def _need_flying(plan: MissionPlan, now: Now, drones: Sequence[int], what: str) -> None:
    for i in drones:
        m = int(now.modes.mode[i])
        if m not in (TAKEOFF, TRACKING) or bool(now.modes.own[i]):
            why = f" ({now.modes.fault[i]})" if now.modes.fault[i] else ""
            raise RequestRefused(
                f"{what} refused: drone {plan.drone_ids[i]} is {MODE_NAMES[m]}{why}; "
                "it must be taking off or tracking"
            )


def _future_horizon(plan: MissionPlan, modes: ModeState, t_s: float) -> float:
    """How long from ``t_s`` until every airborne drone's part has ended (s)."""
    ref = plan.reference
    fly = airborne(modes.mode) & ~modes.own
    if not np.any(fly) or not isinstance(ref, DroneReferences):
        return SEPARATION_DT_S
    end = ref.end_s()[fly] + modes.mission_t0_s[fly]
    own = airborne(modes.mode) & modes.own
    if np.any(own):
        end = np.concatenate([end, (modes.seg_t0_s + modes.seg_T_s.max(axis=1))[own]])
    return float(np.max(end) - t_s) + SEPARATION_DT_S


def _with_parts(
    plan: MissionPlan, parts: dict[int, Reference], offsets: dict[int, float]
) -> MissionPlan:
    ref = plan.reference
    if not isinstance(ref, DroneReferences):
        raise ConfigError("an interactive plan needs DroneReferences")
    for i, part in parts.items():
        ref = ref.with_part(i, part, offsets[i])
    return replace(plan, reference=ref)


def _split(ref: Reference, k: int) -> list[Reference]:
    return [ref.select([j]) for j in range(k)]


def plan_takeoff(
    plan: MissionPlan, now: Now, drones: Sequence[int], height_m: float, duration_s: float,
    limits: RequestLimits,
) -> Planned:  # fmt: skip
    """Waiting drones climb straight up from where they are to ``height_m`` (m, absolute z)."""
    for i in drones:
        m = int(now.modes.mode[i])
        if m != WAITING:
            raise RequestRefused(
                f"takeoff refused: drone {plan.drone_ids[i]} is {MODE_NAMES[m]} "
                "(a drone takes off once per run, from waiting)"
            )
        if now.modes.fault[i]:
            raise RequestRefused(
                f"takeoff refused: drone {plan.drone_ids[i]}: {now.modes.fault[i]}"
            )
    idx = list(drones)
    start = np.asarray(now.pos_m[idx], dtype=float).copy()
    bad = [
        plan.drone_ids[i] for i, row in zip(idx, start, strict=True) if not np.all(np.isfinite(row))
    ]
    if bad:
        raise RequestRefused(f"takeoff refused: no state yet from {', '.join(bad)}")
    start[:, 2] = limits.ws_lo_m[2]  # from the floor (a resting drone measures z ~ 0 +- noise)
    if not limits.ws_lo_m[2] < height_m <= limits.ws_hi_m[2]:
        raise RequestRefused(
            f"takeoff refused: height_m {height_m:g} m outside the workspace's z range "
            f"({limits.ws_lo_m[2]:g}, {limits.ws_hi_m[2]:g}]"
        )
    ids = tuple(plan.drone_ids[i] for i in idx)

    def build(T: float) -> Reference:
        return takeoff(start, height_m, duration_s=T).with_drone_ids(ids)

    ref, T, factor = fit_box(build, duration_s, limits, rest_start=True)
    _workspace(ref, limits)
    parts = dict(zip(idx, _split(ref, len(idx)), strict=True))
    new = _with_parts(plan, parts, {i: 0.0 for i in idx})
    init = plan.initial_pos_m.copy()
    init[idx] = start
    already = np.any(airborne(now.modes.mode))
    phases = plan.phases if already else MissionPhases(T, np.inf, T)
    new = replace(new, initial_pos_m=init, phases=phases)
    modes = _started(now.modes, idx, now.t_s)
    check_separation(new, modes, now.t_s, now.pos_m, limits, _future_horizon(new, modes, now.t_s))
    cmds = tuple(ModeCommand("start", i, "operator takeoff") for i in idx)
    return Planned(new, cmds, T, factor, _scaled_note(factor, duration_s, T), drones=tuple(idx))


def _started(modes: ModeState, idx: Sequence[int], t_s: float) -> ModeState:
    """The modes as they will be once ``idx`` took off at ``t_s`` (for the separation check)."""
    mode = modes.mode.copy()
    t0 = modes.mission_t0_s.copy()
    own = modes.own.copy()
    mode[list(idx)] = TAKEOFF
    t0[list(idx)] = t_s
    own[list(idx)] = False
    return replace(modes, mode=mode, mission_t0_s=t0, own=own)


def _scaled_note(factor: float, asked_s: float, got_s: float) -> str:
    if factor <= 1.0:
        return ""
    return (
        f"time-scaled by {factor:.2f}: {got_s:.2f} s instead of {asked_s:.2f} s (v_ref must stay "
        "in the box the controller is certified for)"
    )


def _rest(now: Now, idx: Sequence[int]) -> bool:
    return bool(
        np.all(np.abs(now.ref_vel_mps[list(idx)]) < REST_TOL)
        and np.all(np.abs(now.ref_acc_mps2[list(idx)]) < REST_TOL)
    )


def _placed(plan: MissionPlan, now: Now, idx: Sequence[int], ref: Reference) -> MissionPlan:
    """``plan`` with ``ref`` split into the parts of drones ``idx``, each starting now."""
    offsets = {i: now.t_s - now.modes.mission_t0_s[i] for i in idx}
    return _with_parts(plan, dict(zip(idx, _split(ref, len(idx)), strict=True)), offsets)


def _check_apart(new: MissionPlan, now: Now, limits: RequestLimits) -> None:
    """Separation of ``new`` over its future from now (RequestRefused naming the pair)."""
    check_separation(new, now.modes, now.t_s, now.pos_m, limits,
                     _future_horizon(new, now.modes, now.t_s))  # fmt: skip


def plan_go_to(
    plan: MissionPlan, now: Now, drones: Sequence[int], targets_m: Array, duration_s: float,
    limits: RequestLimits, name: str = "go_to",
) -> Planned:  # fmt: skip
    """Each drone moves from its current reference to its target ((k, 3), m), at rest there,
    in ``duration_s`` (time-scaled when too fast). All arrive together."""
    idx = list(drones)
    _need_flying(plan, now, idx, name)
    tgt = np.asarray(targets_m, dtype=float).reshape(len(idx), 3)
    if not np.all(np.isfinite(tgt)):
        raise RequestRefused(f"{name} refused: non-finite target")
    ids = tuple(plan.drone_ids[i] for i in idx)
    p0, v0, a0 = now.ref_pos_m[idx], now.ref_vel_mps[idx], now.ref_acc_mps2[idx]
    rest = _rest(now, idx)
    for i, p in zip(idx, tgt, strict=True):
        for ax in range(3):
            lo, hi = limits.ws_lo_m[ax], limits.ws_hi_m[ax]
            if not lo <= p[ax] <= hi:
                over = p[ax] - hi if p[ax] > hi else lo - p[ax]
                raise RequestRefused(
                    f"{name} refused: drone {plan.drone_ids[i]} target {AXES[ax]} = {p[ax]:.3f} m "
                    f"is {over:.3f} m {'above the upper' if p[ax] > hi else 'below the lower'} "
                    f"workspace bound {hi if p[ax] > hi else lo:.3f} m"
                )

    def build(T: float) -> Reference:
        return quintic(p0, v0, a0, tgt, T, name=name).with_drone_ids(ids)

    ref, T, factor = fit_box(build, duration_s, limits, rest_start=rest)
    _workspace(ref, limits)
    new = _placed(plan, now, idx, ref)
    try:
        _check_apart(new, now, limits)
    except RequestRefused as exc:
        if not (rest and len(idx) > 1 and limits.pairs is not None):
            raise RequestRefused(f"{name} refused: {exc}") from None
        new, T, waves = _waves(plan, now, idx, tgt, T, limits, name, exc)
        note = _scaled_note(factor, duration_s, T / waves)
        note = (note + "; " if note else "") + f"in {waves} waves (separation), {T:.2f} s"
        return Planned(new, (), T, factor, note, drones=tuple(idx))
    return Planned(new, (), T, factor, _scaled_note(factor, duration_s, T), drones=tuple(idx))


def _waves(
    plan: MissionPlan, now: Now, idx: list[int], tgt: Array, wave_s: float,
    limits: RequestLimits, name: str, first: RequestRefused,
) -> tuple[MissionPlan, float, int]:  # fmt: skip
    """A go-to from rest that conflicts, staggered into waves (``stagger_transfer``) over the
    whole fleet: the other drones keep their positions (they must be at rest for this)."""
    assert limits.pairs is not None
    others = [i for i in range(plan.n) if i not in idx]
    fly = airborne(now.modes.mode)
    moving = [i for i in others if fly[i] and not _rest(now, [i])]
    if moving:
        raise RequestRefused(f"{name} refused: {first} (and {_ids(plan, moving)} are moving)")
    here = np.where(fly[:, None], now.ref_pos_m, now.pos_m)
    end = here.copy()
    end[idx] = tgt
    try:
        stages = stagger_transfer(here, end, limits.pairs, ceiling_m=limits.ws_hi_m[2] - 0.3)
    except (ConfigError, InfeasibleError) as exc:
        raise RequestRefused(f"{name} refused: {first}; no waves either: {exc}") from None
    ids = tuple(plan.drone_ids[i] for i in idx)

    def build(T: float) -> Reference:
        pieces: list[Reference] = []
        at = here[idx]
        for k, there in enumerate(stages):
            to = there[idx]
            rest = np.zeros_like(at)
            label = f"{name} wave {k + 1}/{len(stages)}"
            pieces.append(quintic(at, rest, rest, to, T, name=label))
            at = to
        return concatenate([p.with_drone_ids(ids) for p in pieces])

    # a detour in altitude may need more input than the direct move: every wave rest to rest
    try:
        ref, _, _ = fit_box(build, wave_s, limits, rest_start=True)
    except RequestRefused as exc:
        raise RequestRefused(f"{name} refused: {first}; in {len(stages)} waves: {exc}") from None
    _workspace(ref, limits)
    new = _placed(plan, now, idx, ref)
    try:
        _check_apart(new, now, limits)
    except RequestRefused as exc:
        raise RequestRefused(f"{name} refused: {exc} (even in {len(stages)} waves)") from None
    return new, ref.duration_s, len(stages)


def plan_follow(
    plan: MissionPlan, now: Now, drones: Sequence[int], trajectory: Reference,
    limits: RequestLimits,
) -> Planned:  # fmt: skip
    """Each drone flies its row of ``trajectory`` (k drones) after a transfer from its current
    reference to the trajectory's first state; the trajectory is time-scaled when too fast,
    the transfers (one duration for all, so the drones start it together) too."""
    idx = list(drones)
    _need_flying(plan, now, idx, "follow")
    if trajectory.n_drones != len(idx):
        raise RequestRefused(
            f"follow refused: the trajectory has {trajectory.n_drones} drones for {len(idx)}"
        )
    ids = tuple(plan.drone_ids[i] for i in idx)
    traj = trajectory.with_drone_ids(ids)
    traj, _, factor = fit_box(traj.time_scaled, 1.0, limits, rest_start=True)
    _workspace(traj, limits)
    s = traj.start_state()  # (4, k, 3)
    p0, v0, a0 = now.ref_pos_m[idx], now.ref_vel_mps[idx], now.ref_acc_mps2[idx]
    dist = np.abs(s[0] - p0)
    parts_ref = traj
    transfer_s = 0.0
    if np.max(dist) > 1e-4 or not _rest(now, idx) or np.max(np.abs(s[1:3])) > REST_TOL:
        t_min = float(np.max(axis_durations(dist, v0, limits.speed_mps, limits.accel_mps2, 1.0)))

        def build(T: float) -> Reference:
            return quintic(p0, v0, a0, s[0], T, v1=s[1], a1=s[2], name="transfer").with_drone_ids(
                ids
            )

        tr, transfer_s, _ = fit_box(build, t_min, limits, rest_start=False)
        _workspace(tr, limits)
        try:
            parts_ref = concatenate([tr, traj], tol_pos_m=1e-6, tol_vel_mps=1e-6, tol_acc_mps2=1e-5)
        except InfeasibleError as exc:  # not expected: the transfer ends on the start state
            raise RequestRefused(f"follow refused: {exc}") from None
    new = _placed(plan, now, idx, parts_ref)
    try:
        _check_apart(new, now, limits)
    except RequestRefused as exc:
        raise RequestRefused(f"follow refused: {exc}") from None
    note = _scaled_note(factor, trajectory.duration_s, traj.duration_s)
    if transfer_s:
        note = (note + "; " if note else "") + f"transfer to its start {transfer_s:.2f} s first"
    return Planned(new, (), parts_ref.duration_s, factor, note, drones=tuple(idx))


def plan_land(
    plan: MissionPlan, now: Now, drones: Sequence[int], duration_s: float, limits: RequestLimits
) -> Planned:
    """Descend to the floor in ``duration_s`` (braking horizontally on the way), then the
    mode machine's landing (the drone is landed once its state is down). A waiting drone is
    landed at once (it will not fly in this run: the run ends when every drone is down)."""
    waiting = [i for i in drones if int(now.modes.mode[i]) == WAITING]
    down = [i for i in drones if MODE_NAMES[int(now.modes.mode[i])] in ("landed", "stopped")]
    idx = [i for i in drones if i not in waiting and i not in down]  # down ones: nothing to do
    done = tuple(ModeCommand("land", i, "operator land") for i in waiting)
    if not idx:
        return Planned(plan, done, drones=tuple(waiting))
    _need_flying(plan, now, idx, "land")
    p0, v0 = now.ref_pos_m[idx], now.ref_vel_mps[idx]
    to = p0 + 0.5 * v0 * duration_s
    to = np.clip(to, np.asarray(limits.ws_lo_m), np.asarray(limits.ws_hi_m))
    to[:, 2] = limits.ws_lo_m[2]
    planned = plan_go_to(plan, now, idx, to, duration_s, limits, name="land")
    end = now.t_s + planned.duration_s
    return replace(planned, commands=done, lands=tuple(idx), land_at_s=tuple(end for _ in idx),
                   drones=tuple(drones))  # fmt: skip


def plan_hold(
    plan: MissionPlan, now: Now, drones: Sequence[int] | None = None, params_hold_s: float = 1.0
) -> Planned:
    """Every drone (of ``drones``, default all) taking off or tracking brakes to rest where it
    is, then stays there (no checks: braking is what a fault does too, at the mode machine's
    rates, 0.5 m/s^2; the others are left as they are)."""
    pick = range(plan.n) if drones is None else drones
    idx = [
        i for i in pick
        if int(now.modes.mode[i]) in (TAKEOFF, TRACKING) and not now.modes.own[i]
    ]  # fmt: skip
    if not idx:
        return Planned(plan)
    p0, v0, a0 = now.ref_pos_m[idx], now.ref_vel_mps[idx], now.ref_acc_mps2[idx]
    T = float(np.max(axis_durations(np.zeros_like(p0), v0, 0.3, 0.5, params_hold_s)))
    to = p0 + 0.5 * v0 * T
    ref = quintic(p0, v0, a0, to, T, name="hold").with_drone_ids(
        tuple(plan.drone_ids[i] for i in idx)
    )
    new = _placed(plan, now, idx, ref)
    return Planned(new, (), T, 1.0, "", drones=tuple(idx))


def plan_stop(plan: MissionPlan, drones: Sequence[int]) -> Planned:
    """Motors off at once (an emergency stop: a flying drone falls)."""
    return Planned(
        plan, tuple(ModeCommand("stop", i, "operator stop") for i in drones), drones=tuple(drones)
    )


def interactive_plan(plan: MissionPlan, takeoff_height_m: float) -> MissionPlan:
    """The plan an interactive run starts with: every drone's part climbs from its planned
    initial position to ``takeoff_height_m`` and holds (what a ``start`` command, from stdin
    or a Command message, then flies); phases without a landing."""
    up = takeoff(plan.initial_pos_m, takeoff_height_m)
    parts = [
        p.with_drone_ids((d,)) for p, d in zip(_split(up, plan.n), plan.drone_ids, strict=True)
    ]
    ref = DroneReferences.of(parts, [0.0] * plan.n, plan.drone_ids)
    return replace(
        plan,
        reference=ref,
        phases=MissionPhases(up.duration_s, np.inf, up.duration_s),
        check=MissionCheck(),
        transfer_waves=0,
    )


def limits_of(
    fleet: object, vref_lo: Array | None, vref_hi: Array | None, pairs: Pairs | None
) -> RequestLimits:
    """The request limits of a fleet (``station.config.Fleet``) flown with a controller built
    for the box [vref_lo, vref_hi] (m/s^2)."""
    if vref_lo is None or vref_hi is None:
        raise ConfigError("interactive flight needs a controller built for a reference")
    ws = fleet.workspace  # type: ignore[attr-defined]
    interactive = getattr(fleet, "interactive", None)
    scale = getattr(interactive, "max_time_scale", 4.0) if interactive is not None else 4.0
    return RequestLimits(
        vref_lo_mps2=tuple(float(x) for x in vref_lo),  # type: ignore[arg-type]
        vref_hi_mps2=tuple(float(x) for x in vref_hi),  # type: ignore[arg-type]
        ws_lo_m=tuple(float(x) for x in ws.lo_m),  # type: ignore[arg-type]
        ws_hi_m=tuple(float(x) for x in ws.hi_m),  # type: ignore[arg-type]
        pairs=pairs if pairs is not None and pairs.n_pairs else None,
        max_time_scale=float(scale),
    )


__all__ = [
    "HOLD",
    "LANDING",
    "DroneReferences",
    "Now",
    "Planned",
    "RequestLimits",
    "RequestRefused",
    "check_separation",
    "fit_box",
    "future_positions",
    "interactive_plan",
    "limits_of",
    "plan_follow",
    "plan_go_to",
    "plan_hold",
    "plan_land",
    "plan_stop",
    "plan_takeoff",
    "quintic",
]

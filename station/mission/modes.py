"""The per-drone mode machine of the station: pure (no clock, no I/O), one batch for the fleet.

Time is an argument (``t_s``, seconds on the station's clock); every function returns new
values and never mutates its inputs. Modes (``station.messages.Mode``), as int codes::

    waiting --start--> takeoff --takeoff done--> tracking --mission landing--> landing --> landed
       takeoff | tracking --fault--> hold --hold_s--> landing (its own, from the hold point)
       land:  waiting -> landed;  takeoff | tracking | hold -> landing (its own, from where it is)
       stop:  any -> stopped (motors off at once: an emergency stop drops a flying drone)

Faults (stale state, workspace exit, lost worker, a separation conflict) are latched: a drone
that faulted holds, then lands, even if its state comes back. A fault touches only its own
drone (a separation conflict touches both drones of the pair). A drone that is
already landing keeps landing; waiting, landed and stopped drones are on the ground with the
motors off (a waiting drone with a fault refuses ``start``).

References. A drone in takeoff / tracking / landing follows the fleet's mission reference on
its own mission clock ``t_s - mission_t0_s`` (set by its start). A drone in hold or in a
landing of its own follows its *own segment*, which starts from the reference the drone was
following at that instant (position p0, velocity v0, acceleration a0: the reference stays
continuous, so a land command in full flight brakes smoothly instead of jumping to rest) and
ends at rest at p1 after T seconds: the quintic with those boundary values,

    p(tau) = H0 p0 + H1 v0 T + H2 a0 T^2 + H5 p1,    tau = (t - t0) / T in [0, 1]

(H the quintic Hermite basis). The end point is p0 + v0 T / 2 (with v0 alone, the curve then
brakes monotonically, peak deceleration 1.5 |v0| / T), clipped into the hold box; a landing
ends on the floor. From rest (v0 = a0 = 0) it is the minimum-jerk rest-to-rest transfer of
``trajectories.setpoint``. :func:`own_reference` evaluates it for the whole fleet without a
Python loop over drones.

Landed: a landing is over when its reference has ended and the drone is within
``landed_z_m`` of the ground, or ``landed_timeout_s`` after the reference ended wherever it
is (then the motors go off: a Crazyflie survives a drop of a few centimetres).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
import numpy.typing as npt

from station.messages import MODES, MOTORS_OFF_MODES, TERMINAL_MODES, Mode

Array = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
ModeArray = npt.NDArray[np.int8]

WAITING, TAKEOFF, TRACKING, HOLD, LANDING, LANDED, STOPPED = range(len(MODES))
MODE_CODE: dict[str, int] = {m: i for i, m in enumerate(MODES)}

_MOTORS_OFF = np.array([m in MOTORS_OFF_MODES for m in MODES])
_AIRBORNE = ~_MOTORS_OFF
_TERMINAL = np.array([m in TERMINAL_MODES for m in MODES])

# Peaks of the quintic smoothstep s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5 (as trajectories.shapes)
_PEAK_VEL = 15.0 / 8.0
_PEAK_ACC = 10.0 / np.sqrt(3.0)

CommandName = Literal["start", "land", "stop"]


def motors_off(mode: npt.ArrayLike) -> BoolArray:
    """(n,) True where the mode means motors off (waiting, landed, stopped)."""
    return _MOTORS_OFF[np.asarray(mode, dtype=np.intp)]


def airborne(mode: npt.ArrayLike) -> BoolArray:
    """(n,) True where the mode flies (takeoff, tracking, hold, landing)."""
    return _AIRBORNE[np.asarray(mode, dtype=np.intp)]


def terminal(mode: npt.ArrayLike) -> BoolArray:
    """(n,) True where the drone is done (landed or stopped)."""
    return _TERMINAL[np.asarray(mode, dtype=np.intp)]


def mode_counts(mode: npt.ArrayLike) -> dict[str, int]:
    """Number of drones per mode name, every mode listed."""
    counts = np.bincount(np.asarray(mode, dtype=np.intp), minlength=len(MODES))
    return {m: int(c) for m, c in zip(MODES, counts, strict=True)}


@dataclass(frozen=True)
class MissionPhases:
    """Phase boundaries of the mission reference, on the mission clock (s).

    ``landing_start_s`` is infinite when the mission does not land (it then holds its last
    point until a land command); ``end_s`` is where the reference ends.
    """

    takeoff_end_s: float
    landing_start_s: float
    end_s: float


@dataclass(frozen=True)
class ModeParams:
    """Settings of the machine (SI units).

    hold_s : least time a faulted drone holds before it lands.
    speed_mps, accel_mps2 : limits of the own segments (hold transfer and landing).
    ground_z_m : the floor (the workspace's lower z).
    landed_z_m : a finished landing within this height above the floor is landed.
    landed_timeout_s : a landing counts as landed this long after its reference ended.
    hold_lo_m, hold_hi_m : (3,) box a hold point is clipped into (the workspace less a margin),
        so that a drone that left the workspace is brought back before landing.
    start_tol_m : a drone starts only within this horizontal distance of its planned
        initial position (the mission's take-off begins there).
    """

    hold_s: float = 1.0
    speed_mps: float = 0.3
    accel_mps2: float = 0.5
    ground_z_m: float = 0.0
    landed_z_m: float = 0.05
    landed_timeout_s: float = 2.0
    hold_lo_m: tuple[float, float, float] = (-np.inf, -np.inf, 0.0)
    hold_hi_m: tuple[float, float, float] = (np.inf, np.inf, np.inf)
    start_tol_m: float = 0.3


@dataclass(frozen=True)
class Faults:
    """Faults seen this step, (n,) bool each; ``why`` describes a faulted drone by index.

    ``separation`` (None: no conflict) marks both drones of every pair the separation
    monitor predicts too close (``station.mission.separation.monitor``): they hold, then land,
    as for any fault.
    """

    stale: BoolArray
    outside: BoolArray
    worker_lost: BoolArray
    why: Mapping[int, str] = field(default_factory=dict)
    separation: BoolArray | None = None

    @classmethod
    def none(cls, n: int) -> Faults:
        z = np.zeros(n, dtype=bool)
        return cls(z, z.copy(), z.copy())

    @property
    def any(self) -> BoolArray:
        out = self.stale | self.outside | self.worker_lost
        return out if self.separation is None else out | self.separation

    def describe(self, i: int) -> str:
        if i in self.why:
            return self.why[i]
        if self.worker_lost[i]:
            return "worker lost"
        if self.stale[i]:
            return "stale state"
        if self.separation is not None and self.separation[i]:
            return "separation conflict"
        return "outside the workspace"


@dataclass(frozen=True)
class ModeCommand:
    """An operator command; ``drone`` is an index into the fleet or None for every drone."""

    command: CommandName
    drone: int | None = None
    source: str = "operator"


@dataclass(frozen=True)
class ModeEvent:
    """A mode change of drone ``drone`` (index) at ``t_s``, with the reason."""

    t_s: float
    drone: int
    old: int
    new: int
    reason: str

    @property
    def old_name(self) -> Mode:
        return MODES[self.old]

    @property
    def new_name(self) -> Mode:
        return MODES[self.new]


@dataclass(frozen=True, eq=False)
class ModeState:
    """Modes of n drones and what they follow.

    Attributes
    ----------
    mode : (n,) int8 mode codes (index into ``MODES``).
    mission_t0_s : (n,) station time at which each drone's mission clock started (NaN before).
    own : (n,) bool, the drone follows its own segment, not the mission.
    seg_p0_m, seg_v0_mps, seg_a0_mps2 : (n, 3) own segment start: position, velocity,
        acceleration (m, m/s, m/s^2).
    seg_p1_m : (n, 3) own segment end, at rest (m).
    seg_t0_s : (n,) own segment start time (s).
    seg_T_s : (n, 3) own segment duration per axis (s): each axis brakes or moves in its own
        time; the segment is over after the longest.
    fault : per drone, the first fault that made it hold ('' if none).
    """

    mode: ModeArray
    mission_t0_s: Array
    own: BoolArray
    seg_p0_m: Array
    seg_v0_mps: Array
    seg_a0_mps2: Array
    seg_p1_m: Array
    seg_t0_s: Array
    seg_T_s: Array
    fault: tuple[str, ...]

    @classmethod
    def initial(cls, n: int) -> ModeState:
        """Every drone waiting on the ground."""
        z = np.zeros((n, 3))
        return cls(
            mode=np.full(n, WAITING, dtype=np.int8),
            mission_t0_s=np.full(n, np.nan),
            own=np.zeros(n, dtype=bool),
            seg_p0_m=z,
            seg_v0_mps=z.copy(),
            seg_a0_mps2=z.copy(),
            seg_p1_m=z.copy(),
            seg_t0_s=np.zeros(n),
            seg_T_s=np.ones((n, 3)),
            fault=("",) * n,
        )

    @property
    def n(self) -> int:
        return int(self.mode.shape[0])


def axis_durations(
    dist_m: npt.ArrayLike,
    v0_mps: npt.ArrayLike,
    speed_mps: float,
    accel_mps2: float,
    min_duration_s: float,
) -> Array:
    """Per-axis durations (s) of own segments, shape of ``dist_m`` ((k, 3)).

    For a distance d (m) still to go after braking: the timing of ``trajectories.setpoint``
    (peak speed 15/8 d / T, peak acceleration 10 / sqrt(3) d / T^2); for a start velocity v0
    (m/s): T >= 1.5 |v0| / accel, the peak deceleration of the braking curve; at least
    ``min_duration_s``.
    """
    d = np.abs(np.asarray(dist_m, dtype=float))
    v = np.abs(np.asarray(v0_mps, dtype=float))
    durations: Array = np.maximum.reduce(
        [
            _PEAK_VEL * d / speed_mps,
            np.sqrt(_PEAK_ACC * d / accel_mps2),
            1.5 * v / accel_mps2,
            np.full(d.shape, float(min_duration_s)),
        ]
    )
    return durations


def own_reference(state: ModeState, t_s: float) -> tuple[Array, Array, Array]:
    """Position, velocity, acceleration (n, 3 each) of every drone's own segment at ``t_s``.

    Per axis, the quintic from (p0, v0, a0) at t0 to (p1, 0, 0) at t0 + T, in the Hermite basis
    H0 = 1 - 10 tau^3 + 15 tau^4 - 6 tau^5, H1 = tau - 6 tau^3 + 8 tau^4 - 3 tau^5,
    H2 = (tau^2 - 3 tau^3 + 3 tau^4 - tau^5) / 2, H5 = 1 - H0; before t0 and after t0 + T
    it holds its end values. Rows of drones without an own segment are meaningless (finite).
    """
    Tc = state.seg_T_s
    tau = np.clip((t_s - state.seg_t0_s[:, None]) / Tc, 0.0, 1.0)
    t2 = tau * tau
    t3 = t2 * tau
    # H5 and derivatives (H0 = 1 - H5)
    h5 = t3 * (10.0 + tau * (-15.0 + 6.0 * tau))
    dh5 = 30.0 * t2 * (1.0 - tau) ** 2
    ddh5 = 60.0 * tau * (1.0 + tau * (-3.0 + 2.0 * tau))
    h1 = tau + t3 * (-6.0 + tau * (8.0 - 3.0 * tau))
    dh1 = 1.0 + t2 * (-18.0 + tau * (32.0 - 15.0 * tau))
    ddh1 = tau * (-36.0 + tau * (96.0 - 60.0 * tau))
    h2 = 0.5 * t2 * (1.0 + tau * (-3.0 + tau * (3.0 - tau)))
    dh2 = 0.5 * tau * (2.0 + tau * (-9.0 + tau * (12.0 - 5.0 * tau)))
    ddh2 = 0.5 * (2.0 + tau * (-18.0 + tau * (36.0 - 20.0 * tau)))
    p0, v0, a0, p1 = state.seg_p0_m, state.seg_v0_mps, state.seg_a0_mps2, state.seg_p1_m
    d = p1 - p0
    vT, aT2 = v0 * Tc, a0 * Tc * Tc
    pos = p0 + h5 * d + h1 * vT + h2 * aT2
    vel = (dh5 * d + dh1 * vT + dh2 * aT2) / Tc
    acc = (ddh5 * d + ddh1 * vT + ddh2 * aT2) / (Tc * Tc)
    return pos, vel, acc


def reference_end_s(state: ModeState, phases: MissionPhases) -> Array:
    """(n,) station time at which each drone's current reference ends (NaN if none)."""
    mission_end = state.mission_t0_s + phases.end_s
    return np.where(state.own, state.seg_t0_s + state.seg_T_s.max(axis=1), mission_end)


def mission_mode(tm_s: Array, phases: MissionPhases) -> ModeArray:
    """(n,) the mode the mission schedules at mission times ``tm_s`` (takeoff/tracking/landing)."""
    return np.where(
        tm_s < phases.takeoff_end_s,
        TAKEOFF,
        np.where(tm_s < phases.landing_start_s, TRACKING, LANDING),
    ).astype(np.int8)


class _Builder:
    """Copies of a ModeState's arrays, edited row by row for the few drones that change."""

    def __init__(self, s: ModeState, t_s: float) -> None:
        self.t_s = t_s
        self.mode = s.mode.copy()
        self.mission_t0_s = s.mission_t0_s.copy()
        self.own = s.own.copy()
        self.p0 = s.seg_p0_m.copy()
        self.v0 = s.seg_v0_mps.copy()
        self.a0 = s.seg_a0_mps2.copy()
        self.p1 = s.seg_p1_m.copy()
        self.t0 = s.seg_t0_s.copy()
        self.T = s.seg_T_s.copy()
        self.fault = list(s.fault)
        self.events: list[ModeEvent] = []

    def set(self, i: int, new: int, reason: str) -> None:
        old = int(self.mode[i])
        if old != new:
            self.mode[i] = new
            self.events.append(ModeEvent(self.t_s, i, old, new, reason))

    def set_many(
        self, idx: npt.NDArray[np.intp], new: int | npt.ArrayLike, reason: str | Sequence[str]
    ) -> None:
        """``set`` for each drone of ``idx`` in turn (its events in that order): to ``new`` and
        for ``reason``, each one for all or one per drone."""
        idx = np.asarray(idx, dtype=np.intp)
        if idx.size == 0:
            return
        if idx.size == 1:  # one drone's command (an operator's, one per drone): the plain way
            mode = new if isinstance(new, int) else int(np.asarray(new).reshape(-1)[0])
            self.set(int(idx[0]), mode, reason if isinstance(reason, str) else reason[0])
            return
        to = np.broadcast_to(np.asarray(new, dtype=self.mode.dtype), idx.shape)
        why = [reason] * idx.size if isinstance(reason, str) else list(reason)
        changed = self.mode[idx] != to
        olds = self.mode[idx].tolist()
        self.mode[idx] = to
        t = self.t_s
        self.events.extend(
            ModeEvent(t, i, o, n, w)
            for i, o, n, w, c in zip(
                idx.tolist(), olds, to.tolist(), why, changed.tolist(), strict=True
            )  # fmt: skip
            if c
        )

    def own_segment(
        self, idx: npt.NDArray[np.intp], start: tuple[Array, Array, Array], p1: Array, T: Array
    ) -> None:
        self.own[idx] = True
        self.p0[idx], self.v0[idx], self.a0[idx] = start
        self.p1[idx] = p1
        self.t0[idx] = self.t_s
        self.T[idx] = T

    def build(self) -> ModeState:
        return ModeState(
            self.mode, self.mission_t0_s, self.own, self.p0, self.v0, self.a0, self.p1,
            self.t0, self.T, tuple(self.fault),
        )  # fmt: skip


def _land_own(
    b: _Builder, idx: npt.NDArray[np.intp], start: tuple[Array, Array, Array], p: ModeParams
) -> None:
    """Own landings from ``start`` (position, velocity, acceleration, (k, 3) each): the
    horizontal motion brakes to rest (at p0 + v0 T / 2, inside the hold box) while the drone
    descends to the floor."""
    if idx.size == 0:
        return
    p0, v0, _ = start
    T = axis_durations(np.zeros_like(p0), v0, p.speed_mps, p.accel_mps2, 1.0)
    to = np.clip(p0 + 0.5 * v0 * T, np.asarray(p.hold_lo_m), np.asarray(p.hold_hi_m))
    to[:, 2] = p.ground_z_m
    T = np.maximum(T, axis_durations(to - p0 - 0.5 * v0 * T, v0, p.speed_mps, p.accel_mps2, 1.0))
    b.own_segment(idx, start, to, T)


def _hold_own(
    b: _Builder, idx: npt.NDArray[np.intp], start: tuple[Array, Array, Array], p: ModeParams
) -> None:
    """Own holds from ``start``: brake to rest (at p0 + v0 T / 2, inside the hold box) and
    stay there for at least ``hold_s``."""
    p0, v0, _ = start
    T = axis_durations(np.zeros_like(p0), v0, p.speed_mps, p.accel_mps2, p.hold_s)
    to = np.clip(p0 + 0.5 * v0 * T, np.asarray(p.hold_lo_m), np.asarray(p.hold_hi_m))
    T = np.maximum(
        T, axis_durations(to - p0 - 0.5 * v0 * T, v0, p.speed_mps, p.accel_mps2, p.hold_s)
    )
    b.own_segment(idx, start, to, T)


def _start_refused(i: int, faults: Faults, pos: Array, init: Array, params: ModeParams) -> str:
    """Why drone ``i`` may not take off now ("" when it may)."""
    if faults.any[i]:
        return faults.describe(i)
    if not np.all(np.isfinite(pos[i])):
        return "no state yet"
    off = float(np.hypot(*(pos[i, :2] - init[i, :2])))
    if off > params.start_tol_m:
        return f"{off:.2f} m from its initial position (at most {params.start_tol_m:g} m)"
    return ""


def _start_refusals(
    idx: npt.NDArray[np.intp], faults: Faults, pos: Array, init: Array, params: ModeParams
) -> dict[int, str]:
    """``_start_refused`` of each drone of ``idx`` that may not take off (the others: absent),
    the fleet at once: the drones that may are found with arrays."""
    finite = np.asarray(np.isfinite(pos[idx]).all(axis=1))
    with np.errstate(invalid="ignore"):  # not finite: refused as such, whatever its offset
        off = np.hypot(pos[idx, 0] - init[idx, 0], pos[idx, 1] - init[idx, 1])
    maybe = faults.any[idx] | ~finite | ~(off <= params.start_tol_m)
    out: dict[int, str] = {}
    for i in idx[maybe].tolist():
        why = _start_refused(i, faults, pos, init, params)
        if why:
            out[i] = why
    return out


def _apply(
    cmd: ModeCommand,
    b: _Builder,
    t_s: float,
    pos: Array,
    init: Array,
    faults: Faults,
    params: ModeParams,
    start_of: Callable[[npt.NDArray[np.intp]], tuple[Array, Array, Array]],
) -> list[str]:
    """Apply one operator command to the builder; returns the notices (refused, ignored)."""
    targets = np.arange(b.mode.size) if cmd.drone is None else np.array([cmd.drone])
    label = f"{cmd.command} command ({cmd.source})"
    notices: list[str] = []
    if cmd.command == "stop":
        b.set_many(targets, STOPPED, label)
    elif cmd.command == "land":
        m = b.mode[targets]
        b.set_many(targets[m == WAITING], LANDED, label + " before take-off")
        fly = targets[(m == TAKEOFF) | (m == TRACKING) | (m == HOLD)]
        _land_own(b, fly, start_of(fly), params)
        b.set_many(fly, LANDING, label)
    elif cmd.drone is not None:  # start one drone (an operator's take-off: one per drone)
        i = int(cmd.drone)
        if b.mode[i] != WAITING:
            notices.append(f"drone {i}: start ignored, it is {MODES[b.mode[i]]}")
        elif why := _start_refused(i, faults, pos, init, params):
            notices.append(f"drone {i}: start refused: {why}")
        else:
            b.mission_t0_s[i] = t_s
            b.own[i] = False
            b.set(i, TAKEOFF, label)
    else:  # start the fleet: the drones that may are found with arrays
        idx = targets[b.mode[targets] == WAITING]
        refused = _start_refusals(idx, faults, pos, init, params)
        notices.extend(f"drone {i}: start refused: {why}" for i, why in refused.items())
        go = idx[~np.isin(idx, list(refused))] if refused else idx
        b.mission_t0_s[go] = t_s
        b.own[go] = False
        b.set_many(go, TAKEOFF, label)
    return notices


def advance(
    state: ModeState,
    t_s: float,
    pos_m: npt.ArrayLike,
    faults: Faults,
    phases: MissionPhases,
    params: ModeParams,
    initial_pos_m: npt.ArrayLike,
    reference: tuple[npt.ArrayLike, npt.ArrayLike, npt.ArrayLike] | None = None,
    commands: Sequence[ModeCommand] = (),
) -> tuple[ModeState, list[ModeEvent], list[str]]:
    """One step of the machine at station time ``t_s``.

    Parameters
    ----------
    state : the modes before this step.
    pos_m : (n, 3) the position the station uses for each drone (measured, or dead-reckoned
        for a drone whose state is stale): for the landed and start checks.
    faults : this step's faults.
    phases : phase boundaries of the mission reference.
    initial_pos_m : (n, 3) the planned initial positions (where the mission's take-off starts).
    reference : (position, velocity, acceleration), (n, 3) each, of the reference each drone
        follows at ``t_s`` under ``state``: own segments start there. None: from ``pos_m``
        at rest.
    commands : applied in order, before faults and before the schedule.

    Returns
    -------
    (new state, mode events in order, notices: commands refused or ignored, as text).
    """
    pos = np.asarray(pos_m, dtype=float)
    init = np.asarray(initial_pos_m, dtype=float)
    if reference is None:
        ref = (pos, np.zeros_like(pos), np.zeros_like(pos))
    else:
        ref = tuple(np.asarray(x, dtype=float) for x in reference)  # type: ignore[assignment]
    b = _Builder(state, t_s)
    notices: list[str] = []

    def start_of(idx: npt.NDArray[np.intp]) -> tuple[Array, Array, Array]:
        return ref[0][idx], ref[1][idx], ref[2][idx]

    for cmd in commands:
        notices.extend(_apply(cmd, b, t_s, pos, init, faults, params, start_of))

    # faults: a drone taking off or tracking holds (latched); others keep their course
    hit = faults.any & ((b.mode == TAKEOFF) | (b.mode == TRACKING))
    idx = np.flatnonzero(hit)
    if idx.size:
        start = start_of(idx)
        _hold_own(b, idx, start, params)
        for i in idx:
            reason = faults.describe(int(i))
            b.fault[i] = reason
            b.set(int(i), HOLD, reason)
    for i in np.flatnonzero(faults.any & ((b.mode == HOLD) | (b.mode == LANDING))):
        if not b.fault[i]:
            b.fault[i] = faults.describe(int(i))

    # the mission's schedule, for drones that follow it
    follow = ~b.own & ((b.mode == TAKEOFF) | (b.mode == TRACKING))
    if np.any(follow):
        sched = mission_mode(t_s - b.mission_t0_s, phases)
        idx = np.flatnonzero(follow & (sched != b.mode))
        b.set_many(idx, sched[idx], "mission schedule")

    # holds that are over: land from the hold point (at rest there)
    idx = np.flatnonzero((b.mode == HOLD) & (t_s >= b.t0 + b.T.max(axis=1)))
    if idx.size:
        rest = np.zeros((idx.size, 3))
        _land_own(b, idx, (b.p1[idx].copy(), rest, rest.copy()), params)
        for i in idx:
            b.set(int(i), LANDING, f"hold over ({b.fault[i] or 'hold'})")

    # landings that are over
    landing = b.mode == LANDING
    if np.any(landing):
        end = np.where(b.own, b.t0 + b.T.max(axis=1), b.mission_t0_s + phases.end_s)
        low = pos[:, 2] - params.ground_z_m <= params.landed_z_m
        over = landing & (t_s >= end) & (low | (t_s >= end + params.landed_timeout_s))
        idx = np.flatnonzero(over)
        why = ["on the ground" if g else "landing timed out" for g in low[idx].tolist()]
        b.set_many(idx, LANDED, why)
    return b.build(), b.events, notices


def with_mode(state: ModeState, mode: npt.ArrayLike) -> ModeState:
    """A copy of ``state`` with other mode codes (for tests and tools)."""
    return replace(state, mode=np.asarray(mode, dtype=np.int8).copy())

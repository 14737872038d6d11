"""One control step of the station: a pure function of (time, latest states, mission, modes).

No clock, no I/O, no threads: the runner (``station.runtime.runner``) owns time and the bus and
calls
:func:`control_step` once per period with what arrived. Everything is a batch over the fleet::

    plan = build_mission(fleet)                      # station.mission.planning, checked once
    config = StepConfig.from_fleet(fleet)
    loop = LoopState.initial(plan)
    r = control_step(t_s, states, plan, loop, controller, config, commands=[...])
    r.thrust_mps2, r.roll_rad, r.pitch_rad, r.v_mps2, r.mode   # one setpoint per drone
    loop = r.state                                   # carried to the next step

Stale states. A drone whose newest state is older than ``controller.stale_state_s`` cannot be
controlled on its measurement. Decision: the station keeps flying it on a *dead-reckoned*
state (as it does for a flying drone whose state simply did not arrive since the previous
step), the exact-linearized model (a double integrator per axis) advanced from its last used
state with the flat input actually sent, ``p += v dt + a dt^2 / 2``, ``v += a dt``, stopped
by the floor; the mode
machine holds it (which brakes it on the prediction), then lands it. The commanded attitude
is therefore the law's on the prediction: level and near hover thrust once the prediction is
at rest, and a gentle descent during the landing. The prediction includes the hover-thrust
estimate (below); other errors of the model (wind, an estimate still wrong) are not corrected,
so the drift grows with time: the hold is short (``hold_s``, 1 s)
and a landing from 1 m lasts ~6 s. A drone whose worker is lost gets the same treatment
(nothing reaches it anyway: its firmware levels after 0.5 s and cuts after 2 s).

Separation. Every step, ``station.mission.separation.monitor`` predicts every pair (at
least one drone airborne) at constant velocity over ``separation.horizon_s`` from the states
used; a pair predicted closer than its monitor threshold is a ``separation`` fault of both
drones: a drone taking off or tracking holds (its reference brakes to rest; the certified
law keeps flying it), then lands, as for any fault. Policy: no resume. Rejoining a mission
whose clock moved on while the others flew would need a new transfer planned against the
drones in flight; holding then landing is what every other fault does and is safe. A drone
that keeps tracking keeps being watched: one that comes close to a held drone holds in turn.
The result is in ``StepResult.separation``. Above ``separation.PRUNE_ABOVE_PAIRS`` pairs
the monitor looks only at the pairs a k-d tree finds near enough to conflict (the same
conflicts; no array of every pair is made).

Hover thrust. Per drone, the step estimates the thrust scale theta (its thrust is 1 + theta
times what its thrust model says) from fresh measurements in free flight
(``station.control.disturbance.HoverObserver``) and gives the controller the reference input
minus d_hat = theta (v3 + g) along z: offset-free altitude with a wrong ``hover_pwm``. The
controller's box has room for d_hat (``TrackingController.from_reference(dist_lo_mps2,
dist_hi_mps2)``, set from the same fleet file), so the inputs stay in U.

Motors-off modes (waiting, landed, stopped) get thrust 0, level attitude and
v = (0, 0, -g), the flat input of zero thrust. A non-finite controller output (not expected:
the tracking controller's fallback always returns u in U) is replaced by level hover thrust
and counted in ``StepResult.replaced``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from station.control.disturbance import HoverObserver
from station.control.flat import G_MPS2, InputLimits, in_U
from station.mission.modes import (
    HOLD,
    LANDING,
    TAKEOFF,
    TRACKING,
    Faults,
    ModeCommand,
    ModeEvent,
    ModeParams,
    ModeState,
    advance,
    airborne,
    own_reference,
)
from station.mission.planning import MissionPlan, hover_bounds_mps2, pairs_of
from station.mission.separation import MonitorResult, Pairs, monitor

Array = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

WORKSPACE_TOL_M = 0.05
"""A drone counts as outside the workspace when beyond its box by more than this (m): the
floor is z = 0 and a drone resting on it measures z = 0 plus motion-capture noise."""
HOLD_MARGIN_M = 0.1
"""A hold point is clipped into the workspace shrunk by this much horizontally and from the
ceiling (m), so a drone that left the workspace is brought back inside before it lands."""
MAX_DEAD_RECKON_STEP_S = 1.0


class Controller(Protocol):
    """What the step needs from the tracking controller (``station.control.tracking``)."""

    def step(
        self,
        pos_m: Array,
        vel_mps: Array,
        yaw_rad: Array,
        ref_pos_m: Array,
        ref_vel_mps: Array,
        ref_acc_mps2: Array,
    ) -> Any: ...


# --- configuration of the step ----------------------------------------------------------------


@dataclass(frozen=True)
class StepConfig:
    """What the step needs from the fleet file, in SI units."""

    ts_s: float
    stale_s: float
    limits: InputLimits
    ws_lo_m: tuple[float, float, float]
    ws_hi_m: tuple[float, float, float]
    params: ModeParams
    ws_tol_m: float = WORKSPACE_TOL_M
    pairs: Pairs | None = None
    """The drone pairs the separation monitor watches (None: no monitor)."""
    sep_horizon_s: float = 1.0
    observer: HoverObserver | None = None
    """The hover-thrust (thrust scale) estimate (None: none, the law alone)."""
    observe_above_m: float = 0.1
    """The estimate learns only from states this high above the floor (m)."""

    @classmethod
    def from_fleet(cls, fleet: Any) -> StepConfig:
        c, ws = fleet.controller, fleet.workspace
        lo, hi = np.asarray(ws.lo_m, dtype=float), np.asarray(ws.hi_m, dtype=float)
        margin = np.minimum(HOLD_MARGIN_M, 0.25 * (hi - lo))
        he, (d_lo, d_hi) = c.hover_estimate, hover_bounds_mps2(c)
        observer = (
            HoverObserver(
                d_lo,
                d_hi,
                he.time_constant_s,
                max_dt_s=5.0 * c.ts_s,
                settle_samples=math.ceil(he.time_constant_s / c.ts_s),
            )
            if d_lo < d_hi
            else None
        )
        hold_lo = (lo[0] + margin[0], lo[1] + margin[1], lo[2])
        hold_hi = tuple(float(x) for x in hi - margin)
        return cls(
            ts_s=c.ts_s,
            stale_s=c.stale_state_s,
            limits=InputLimits(
                tmax_mps2=c.tmax_g * G_MPS2, eps_max_rad=c.eps_max_rad, tmin_mps2=c.tmin_g * G_MPS2
            ),
            ws_lo_m=tuple(float(x) for x in lo),  # type: ignore[arg-type]
            ws_hi_m=tuple(float(x) for x in hi),  # type: ignore[arg-type]
            params=ModeParams(
                ground_z_m=float(lo[2]),
                hold_lo_m=tuple(float(x) for x in hold_lo),  # type: ignore[arg-type]
                hold_hi_m=hold_hi,  # type: ignore[arg-type]
            ),
            pairs=pairs_of(fleet),
            sep_horizon_s=fleet.separation.horizon_s,
            observer=observer,
            observe_above_m=he.above_ground_m,
        )


# --- the step ---------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class StateBatch:
    """The newest state of every drone, as the runner has it at this step.

    pos_m, vel_mps : (n, 3), NaN for a drone never heard from.  yaw_rad : (n,).
    age_s : (n,) time since the newest state arrived (station clock), inf if never.
    new : (n,) bool, the state arrived since the previous step. A flying drone without a new
        state is dead-reckoned (and held once its state is older than the stale limit).
    """

    pos_m: Array
    vel_mps: Array
    yaw_rad: Array
    age_s: Array
    new: BoolArray

    @classmethod
    def empty(cls, n: int) -> StateBatch:
        return cls(np.full((n, 3), np.nan), np.full((n, 3), np.nan), np.full(n, np.nan),
                   np.full(n, np.inf), np.zeros(n, dtype=bool))  # fmt: skip


@dataclass(frozen=True, eq=False)
class LoopState:
    """What a step carries to the next: modes and the state and input used (dead reckoning).

    t_s : time of the previous step (NaN before the first).
    pos_m, vel_mps : (n, 3) the state used at that step.  v_mps2 : (n, 3) the flat input sent.
    dist_mps2 : (n, 3) the disturbance (hover-thrust) estimate d_hat (None: zeros).
    observed : (n,) bool, that step's state was a fresh measurement of a drone in free
        flight, usable as the first of a pair for the estimate (None: none).
    dist_flagged : (n,) bool, the estimate has reached its bound once (reported once).
    dist_samples : (n,) int, samples the estimate has taken (None: none).
    hover_scale : (n,) the thrust scale estimate theta (None: zeros): the drone's thrust is
        1 + theta times what its thrust model says (``station.control.disturbance``).
    """

    modes: ModeState
    t_s: float
    pos_m: Array
    vel_mps: Array
    v_mps2: Array
    dist_mps2: Array | None = None
    observed: BoolArray | None = None
    dist_flagged: BoolArray | None = None
    dist_samples: npt.NDArray[np.int64] | None = None
    hover_scale: Array | None = None

    @classmethod
    def initial(cls, plan: MissionPlan) -> LoopState:
        n = plan.n
        return cls(ModeState.initial(n), float("nan"), plan.initial_pos_m.copy(),
                   np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3)),
                   np.zeros(n, dtype=bool), np.zeros(n, dtype=bool),
                   np.zeros(n, dtype=np.int64), np.zeros(n))  # fmt: skip

    def dist(self) -> tuple[Array, BoolArray, BoolArray, npt.NDArray[np.int64], Array]:
        """(dist_mps2, observed, dist_flagged, dist_samples, hover_scale), zeros where not
        set."""
        n = len(self.pos_m)
        return (
            np.zeros((n, 3)) if self.dist_mps2 is None else self.dist_mps2,
            np.zeros(n, dtype=bool) if self.observed is None else self.observed,
            np.zeros(n, dtype=bool) if self.dist_flagged is None else self.dist_flagged,
            np.zeros(n, dtype=np.int64) if self.dist_samples is None else self.dist_samples,
            np.zeros(n) if self.hover_scale is None else self.hover_scale,
        )


@dataclass(frozen=True, eq=False)
class StepResult:
    """The setpoints of one step and what they were computed from (all arrays per drone).

    mode : (n,) int8 mode codes.  thrust_mps2, roll_rad, pitch_rad, yawrate_rad_s : (n,).
    v_mps2 : (n, 3) flat input.  ref_pos_m, ref_vel_mps, ref_acc_mps2 : (n, 3) reference.
    pos_m, vel_mps : (n, 3) the state used (measured, or dead-reckoned where ``dead_reckoned``:
        flying without a new state).  yaw_rad : (n,) the yaw used (a missing one is 0).
    stale, outside, dead_reckoned : (n,) bool.
    err_m : (n,) |measured position - reference| for flying drones with a fresh state, else NaN.
    inside_U : (n,) bool, u in U (a motors-off setpoint counts as inside: its T = 0 is the
        motors-off command, not a flight input under Tmin).
    in_law : (n, 3) bool.  fallback : (n,) bool.
    replaced : (n,) bool, a non-finite output was replaced by level hover thrust.
    dist_mps2 : (n, 3) the disturbance estimate d_hat compensated at this step (the
        controller got the reference input ref_acc_mps2 - dist_mps2; zeros on the ground).
    dist_saturated : (n,) bool, the estimate is at its bound (the offset is not removed).
    events : mode changes.  notices : refused or ignored commands.  state : for the next step.
    separation : the separation monitor's view of the pairs it computed (None without a
        monitor): ``MonitorResult.pairs`` says which.
    """

    state: LoopState
    mode: npt.NDArray[np.int8]
    thrust_mps2: Array
    roll_rad: Array
    pitch_rad: Array
    yawrate_rad_s: Array
    v_mps2: Array
    ref_pos_m: Array
    ref_vel_mps: Array
    ref_acc_mps2: Array
    pos_m: Array
    vel_mps: Array
    yaw_rad: Array
    stale: BoolArray
    outside: BoolArray
    dead_reckoned: BoolArray
    err_m: Array
    inside_U: BoolArray
    in_law: BoolArray
    fallback: BoolArray
    replaced: BoolArray
    events: tuple[ModeEvent, ...]
    notices: tuple[str, ...]
    separation: MonitorResult | None = None
    dist_mps2: Array | None = None
    dist_saturated: BoolArray | None = None


def _separation_faults(
    sep: MonitorResult, ids: Sequence[str], fly: BoolArray
) -> tuple[BoolArray, dict[int, str]]:
    """(n,) bool, the drones of a conflicting pair, and why (the closest conflict each)."""
    n = len(ids)
    pairs = sep.pairs
    hit = np.zeros(n, dtype=bool)
    why: dict[int, str] = {}
    rows = np.flatnonzero(sep.conflict)
    for p in rows[np.argsort(sep.predicted[rows], kind="stable")]:
        a, b = int(pairs.i[p]), int(pairs.j[p])
        for me, other in ((a, b), (b, a)):
            if not fly[me]:
                continue
            hit[me] = True
            why.setdefault(
                me,
                f"separation: {ids[other]} predicted at {sep.predicted[p]:.2f} of the ellipsoid "
                f"in {sep.in_s[p]:.1f} s (now {sep.now[p]:.2f}, limit "
                f"{pairs.monitor_threshold[p]:.2f})",
            )
    return hit, why


def _outside(pos: Array, config: StepConfig) -> BoolArray:
    lo = np.asarray(config.ws_lo_m) - config.ws_tol_m
    hi = np.asarray(config.ws_hi_m) + config.ws_tol_m
    return np.asarray(np.any((pos < lo) | (pos > hi), axis=1), dtype=bool)


def _why(
    i: int, stale: BoolArray, outside: BoolArray, lost: BoolArray, states: StateBatch,
    config: StepConfig, lost_why: Mapping[int, str],
) -> str:  # fmt: skip
    if lost[i]:
        return lost_why.get(i, "worker lost")
    if stale[i]:
        age = states.age_s[i]
        return f"stale state: none for {age:.2f} s (limit {config.stale_s:g} s)"
    p = states.pos_m[i]
    for a, c, lo, hi in zip("xyz", p, config.ws_lo_m, config.ws_hi_m, strict=True):
        if not lo - config.ws_tol_m <= c <= hi + config.ws_tol_m:
            return f"outside the workspace: {a} = {c:.2f} m, not in [{lo:g}, {hi:g}]"
    return "fault"


def references(
    modes: ModeState, t_s: float, plan: MissionPlan, pos_m: Array
) -> tuple[Array, Array, Array]:
    """The reference of every drone at ``t_s`` under ``modes``: (n, 3) position, velocity and
    acceleration. Mission followers are evaluated on their own mission clocks (one evaluation
    per distinct clock), own segments by ``own_reference``; a drone on the ground (motors off)
    gets its own position ``pos_m`` at rest."""
    n = plan.n
    fly = airborne(modes.mode)
    ref_pos = np.array(pos_m, dtype=float)
    ref_vel = np.zeros((n, 3))
    ref_acc = np.zeros((n, 3))
    rows = np.flatnonzero(fly & ~modes.own)
    if rows.size:
        clock = t_s - modes.mission_t0_s[rows]
        if np.all(clock == clock[0]):  # one mission clock (the usual case): no sort
            tm, inv = clock[:1], np.zeros(rows.size, dtype=np.intp)
        else:
            tm, inv = np.unique(clock, return_inverse=True)
        rs = plan.reference.evaluate(tm)  # (n_drones, k, 3)
        ref_pos[rows], ref_vel[rows], ref_acc[rows] = (
            rs.pos_m[rows, inv],
            rs.vel_mps[rows, inv],
            rs.acc_mps2[rows, inv],
        )
    rows = np.flatnonzero(fly & modes.own)
    if rows.size:
        p, v, a = own_reference(modes, t_s)
        ref_pos[rows], ref_vel[rows], ref_acc[rows] = p[rows], v[rows], a[rows]
    return ref_pos, ref_vel, ref_acc


def _dead_reckoned(
    prev: LoopState, flying: BoolArray, t_s: float, floor_z_m: float
) -> tuple[Array, Array]:
    """Where each drone is by the model since the previous step: (pos (n, 3), vel (n, 3)).

    The exact-linearized model (a double integrator per axis) advanced from the last used
    state with the flat input actually sent plus the disturbance estimate (the acceleration
    the model expects: p'' = v + d_hat); the floor is a hard stop (touchdown stops it).
    """
    dt = t_s - prev.t_s if np.isfinite(prev.t_s) else 0.0
    dt = min(max(dt, 0.0), MAX_DEAD_RECKON_STEP_S)
    fly_col = flying[:, None]
    acc = prev.v_mps2 + prev.dist()[0]
    pos = prev.pos_m + np.where(fly_col, prev.vel_mps * dt + 0.5 * dt * dt * acc, 0.0)
    vel = np.where(fly_col, prev.vel_mps + acc * dt, 0.0)
    below = pos[:, 2] < floor_z_m
    pos[below, 2] = floor_z_m
    vel[below] = 0.0
    return pos, vel


def _commanded(out: Any, flying: BoolArray, g_mps2: float) -> tuple[Array, Array, BoolArray]:
    """(u (n, 3), v (n, 3), replaced (n,)): the controller's output where flying, motors off
    (thrust 0, level, v = (0, 0, -g)) elsewhere; a non-finite output becomes level hover."""
    u = np.array(out.u, dtype=float)
    v_cmd = np.array(out.v_mps2, dtype=float)
    replaced = flying & ~(np.all(np.isfinite(u), axis=1) & np.all(np.isfinite(v_cmd), axis=1))
    u[replaced] = (g_mps2, 0.0, 0.0)
    v_cmd[replaced] = 0.0
    u[~flying] = 0.0
    v_cmd[~flying] = (0.0, 0.0, -g_mps2)
    return u, v_cmd, replaced


def _estimate(
    prev: LoopState,
    t_s: float,
    pos: Array,
    vel: Array,
    fly0: BoolArray,
    measured: BoolArray,
    config: StepConfig,
) -> tuple[Array, BoolArray, BoolArray, BoolArray, npt.NDArray[np.int64], Array, list[str]]:
    """The disturbance (hover-thrust) estimate of this step (``station.control.disturbance``).

    A drone contributes a sample when this step's and the previous step's states are fresh
    measurements (not dead-reckoned) of it airborne (its mode at the previous step, under
    which the input was sent) at least ``observe_above_m`` above the floor (on the floor the
    ground carries it: the acceleration is not the input's). The estimate is held otherwise,
    also on the ground between flights.

    Returns (dist (n, 3), observed (n,), flagged (n,), saturated (n,), samples (n,),
    theta (n,), notices).
    """
    _, obs_prev, flagged, count, theta = prev.dist()
    obs = config.observer
    n = len(pos)
    if obs is None:
        z = np.zeros(n, dtype=bool)
        return np.zeros((n, 3)), z, z.copy(), z.copy(), count, theta, []
    high = pos[:, 2] - config.params.ground_z_m >= config.observe_above_m
    observed = fly0 & measured & high
    dt = float(t_s - prev.t_s) if np.isfinite(prev.t_s) else 0.0
    v3_prev = prev.v_mps2[:, 2]
    theta, saturated, count = obs.update(
        theta, prev.vel_mps[:, 2], vel[:, 2], v3_prev, dt, observed & obs_prev, count
    )
    dist = obs.compensation(theta, v3_prev)
    new = saturated & ~flagged
    lo, hi = obs.theta_range
    notes = [
        f"drone {i}: hover-thrust estimate at its bound (hover thrust x{1 / (1 + theta[i]):.3f} "
        f"of its hover_pwm's, range x{1 / (1 + hi):.3f} to x{1 / (1 + lo):.3f}): the thrust "
        "model (hover_pwm, mass_kg) is off by more than that; the altitude offset is no longer "
        "removed"
        for i in np.flatnonzero(new)
    ]
    return dist, observed, flagged | saturated, saturated, count, theta, notes


def control_step(
    t_s: float,
    states: StateBatch,
    plan: MissionPlan,
    prev: LoopState,
    controller: Controller,
    config: StepConfig,
    *,
    commands: Sequence[ModeCommand] = (),
    worker_lost: BoolArray | None = None,
    lost_why: Mapping[int, str] | None = None,
) -> StepResult:
    """Compute every drone's setpoint at station time ``t_s`` (s). Pure: no clock, no I/O.

    Parameters
    ----------
    t_s : station time of this step (s, any origin, increasing from step to step).
    states : newest state per drone and its age.
    plan : the mission.
    prev : what the previous step returned (``LoopState.initial(plan)`` at first).
    controller : the tracking controller (``station.control.tracking.TrackingController``).
    config : fleet settings (``StepConfig.from_fleet``).
    commands : operator commands that arrived since the previous step, in order.
    worker_lost : (n,) bool, the drone's worker process is gone (latched by the caller).
    lost_why : text per lost drone index, e.g. ``worker sim-cf2 lost``.
    """
    n = plan.n
    fly0 = airborne(prev.modes.mode)
    pred_pos, pred_vel = _dead_reckoned(prev, fly0, t_s, config.params.ground_z_m)
    stale = ~(states.age_s <= config.stale_s)
    seen = np.all(np.isfinite(states.pos_m), axis=1) & np.all(np.isfinite(states.vel_mps), axis=1)
    dead = (~states.new | stale | ~seen) & fly0
    use_meas = ~dead & seen
    pos = np.where(dead[:, None], pred_pos, np.where(use_meas[:, None], states.pos_m, pred_pos))
    vel = np.where(use_meas[:, None], states.vel_mps, pred_vel)
    yaw = np.where(np.isfinite(states.yaw_rad), states.yaw_rad, 0.0)

    outside = fly0 & ~stale & seen & _outside(np.where(seen[:, None], states.pos_m, 0.0), config)
    lost = np.zeros(n, dtype=bool) if worker_lost is None else np.asarray(worker_lost, dtype=bool)
    faulty = np.flatnonzero(fly0 & (stale | outside | lost))
    why = {int(i): _why(int(i), stale, outside, lost, states, config, lost_why or {})
           for i in faulty}  # fmt: skip
    sep = None
    sep_hit = None
    if config.pairs is not None and config.pairs.n_pairs:
        sep = monitor(pos, vel, fly0, config.pairs, config.sep_horizon_s)
        if np.any(sep.conflict):
            sep_hit, sep_why = _separation_faults(sep, plan.drone_ids, fly0)
            for i, text in sep_why.items():
                why.setdefault(i, text)
    faults = Faults(stale | ~seen, outside, lost, why, sep_hit)
    ref_before = references(prev.modes, t_s, plan, pos)
    modes, events, notices = advance(
        prev.modes, t_s, pos, faults, plan.phases, config.params, plan.initial_pos_m,
        reference=ref_before, commands=commands,
    )  # fmt: skip
    mode = modes.mode
    fly = airborne(mode)
    ref_pos, ref_vel, ref_acc = references(modes, t_s, plan, pos) if events else ref_before

    dist, observed, flagged, saturated, samples, theta, dist_notes = _estimate(
        prev, t_s, pos, vel, fly0, use_meas & ~dead, config
    )
    notices = [*notices, *dist_notes]
    comp = np.where(fly[:, None], dist, 0.0)
    out = controller.step(pos, vel, yaw, ref_pos, ref_vel, ref_acc - comp)
    u, v_cmd, replaced = _commanded(out, fly, config.limits.g_mps2)

    tracked = (mode == TAKEOFF) | (mode == TRACKING) | (mode == LANDING) | (mode == HOLD)
    fresh = tracked & ~stale & seen
    err = np.full(n, np.nan)
    err[fresh] = np.linalg.norm(states.pos_m[fresh] - ref_pos[fresh], axis=1)
    return StepResult(
        state=LoopState(
            modes, float(t_s), pos, vel, v_cmd, dist, observed, flagged, samples, theta
        ),
        mode=mode,
        thrust_mps2=u[:, 0],
        roll_rad=u[:, 1],
        pitch_rad=u[:, 2],
        yawrate_rad_s=np.zeros(n),
        v_mps2=v_cmd,
        ref_pos_m=ref_pos,
        ref_vel_mps=ref_vel,
        ref_acc_mps2=ref_acc,
        pos_m=pos,
        vel_mps=vel,
        yaw_rad=yaw,
        stale=stale,
        outside=outside,
        dead_reckoned=dead,
        err_m=err,
        inside_U=in_U(u, config.limits) | ~fly,
        in_law=np.asarray(out.in_law, dtype=bool),
        fallback=np.asarray(out.fallback, dtype=bool) & fly,
        replaced=replaced,
        events=tuple(events),
        notices=tuple(notices),
        separation=sep,
        dist_mps2=comp,
        dist_saturated=saturated & fly,
    )


# --- statistics of a run ----------------------------------------------------------------------


class RunStats:
    """Per-drone figures accumulated over the steps of a run (no clock, no I/O).

    RMS tracking error over the steps in take-off, tracking or landing with a fresh state;
    the share of setpoints inside U over every flying step; fallback and replaced counts.
    """

    def __init__(self, n: int) -> None:
        self.steps = 0
        self.sq_err = np.zeros(n)
        self.err_steps = np.zeros(n, dtype=np.int64)
        self.max_err_m = np.zeros(n)
        self.fly_steps = np.zeros(n, dtype=np.int64)
        self.inside_steps = np.zeros(n, dtype=np.int64)
        self.fallback_steps = np.zeros(n, dtype=np.int64)
        self.replaced_steps = np.zeros(n, dtype=np.int64)
        self.dead_reckoned_steps = np.zeros(n, dtype=np.int64)

    def add(self, r: StepResult) -> None:
        self.steps += 1
        m = r.mode
        counted = ((m == TAKEOFF) | (m == TRACKING) | (m == LANDING)) & np.isfinite(r.err_m)
        e = np.where(counted, r.err_m, 0.0)
        self.sq_err += e * e
        self.err_steps += counted
        np.maximum(self.max_err_m, e, out=self.max_err_m)
        fly = airborne(m)
        self.fly_steps += fly
        self.inside_steps += fly & r.inside_U
        self.fallback_steps += r.fallback
        self.replaced_steps += r.replaced
        self.dead_reckoned_steps += r.dead_reckoned

    @property
    def rms_err_m(self) -> Array:
        """(n,) RMS tracking error (m); NaN for a drone that never flew with a fresh state."""
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(self.err_steps > 0, np.sqrt(self.sq_err / self.err_steps), np.nan)

    @property
    def inside_share(self) -> Array:
        """(n,) share of flying setpoints with u in U (NaN for a drone that never flew)."""
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(self.fly_steps > 0, self.inside_steps / self.fly_steps, np.nan)

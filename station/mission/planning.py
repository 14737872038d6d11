"""Mission planning: the fleet file's mission as one checked reference, and its controller.

    plan = build_mission(fleet)              # take-off, transfer, trajectory, landing
    controller = build_controller(fleet, plan)

The mission: take-off straight up from each drone's initial position to
``mission.takeoff_height_m``; a straight transfer to the trajectory's first point when they
differ; the trajectory of the fleet file (circle, square formation, set-point + hold,
waypoints), built with ``trajectories``; then, with ``mission.land``, a landing straight down to
the floor. The whole reference is checked against the workspace before anything flies, and
the tracking controller is built for its Vref (``TrackingController.from_reference``).

Separation (``station.mission.separation``). For a formation (circle, square) each drone gets
the slot that minimises the total squared transfer length (no two straight transfers cross);
the transfer (for a set-point mission: the move to the targets) is then split into waves
where simultaneous moves would still come too close; finally every pair is checked over the
whole mission (take-off, transfer, trajectory, landing) against its separation ellipsoid
plus the tracking-error margin. A mission that cannot be made safe is refused with a
``ConfigError`` naming the pair, the time and the distance. ``MissionPlan.slots`` says which
formation slot each drone flies; the reference's rows stay in fleet order.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from station.config import Fleet
from station.control.flat import G_MPS2, InputLimits
from station.control.mpc import AxisProblem
from station.control.tracking import TrackingController
from station.errors import ConfigError, InfeasibleError
from station.mission.modes import MissionPhases
from station.mission.separation import (
    MissionCheck,
    Pairs,
    assign_slots,
    check_reference,
    describe,
    stagger_transfer,
)
from trajectories import (
    Reference,
    circle,
    concatenate,
    hold,
    landing,
    setpoint,
    square_formation,
    takeoff,
    waypoints,
)
from trajectories.feasibility import check_workspace

Array = npt.NDArray[np.float64]

TRANSFER_CEILING_MARGIN_M = 0.3
"""A transfer's detour in altitude stays this far below the workspace ceiling (m)."""


@dataclass(frozen=True, eq=False)
class MissionPlan:
    """The fleet's mission reference and its phases.

    Attributes
    ----------
    drone_ids : the drones, in fleet-file order (the batch order everywhere).
    reference : the whole mission for the fleet, on the mission clock (s).
    phases : take-off end, landing start (inf without landing), end (s).
    initial_pos_m : (n, 3) planned initial positions (m).
    pairs : the drone pairs with their separation radii and margin.
    check : the whole-mission separation check: its closest pair (``check.closest``) and
        the pairs too close (none in a plan that was built).
    slots : (n,) the formation slot of each drone (identity unless reassigned).
    transfer_waves : number of waves the transfer was split into (0: no transfer).
    """

    drone_ids: tuple[str, ...]
    reference: Reference
    phases: MissionPhases
    initial_pos_m: Array
    pairs: Pairs | None = None
    check: MissionCheck = MissionCheck()
    slots: npt.NDArray[np.intp] | None = None
    transfer_waves: int = 0

    @property
    def n(self) -> int:
        return len(self.drone_ids)


def _trajectory(fleet: Fleet, start_m: Array) -> Reference:
    """The fleet file's trajectory as a Reference; ``start_m`` (n, 3) is where take-off ends."""
    t = fleet.mission.trajectory
    ids = fleet.drone_ids
    n = len(ids)
    if t.shape == "circle":
        return circle(
            t.center_m, t.radius_m, t.altitude_m, t.period_s,
            n_drones=n, laps=t.laps, ccw=t.direction == "ccw", spin_s=t.spin_s,
        )  # fmt: skip
    if t.shape == "square":
        return square_formation(
            t.side_m, t.center_m, t.altitude_m, t.period_s,
            path="circle", path_size_m=t.path_radius_m, n_drones=n, laps=t.laps,
            ccw=t.direction == "ccw", spin_s=t.spin_s,
        )  # fmt: skip
    if t.shape == "setpoint":
        by_drone = t.targets_m or {}  # the fleet file has one of target_m, targets_m
        target = np.array(
            [t.target_m] if t.target_m is not None else [by_drone[i] for i in ids], dtype=float
        )
        # the move to the targets is the mission's transfer (build_mission staggers it)
        return hold(target, t.hold_s)
    if t.shape == "waypoints":
        if t.points_m is not None:
            pts = np.array([t.points_m], dtype=float)
        else:
            points = t.points_by_drone_m or {}  # the fleet file has one of the two
            counts = {i: len(points[i]) for i in ids}
            if len(set(counts.values())) > 1:
                raise ConfigError(
                    f"points_by_drone_m: every drone needs the same number of waypoints "
                    f"(they share the knots), got {counts}"
                )
            pts = np.array([points[i] for i in ids], dtype=float)
        return waypoints(pts, max_speed_mps=t.speed_mps)
    raise ConfigError(f"shape: unknown trajectory shape {t.shape!r}")


def pairs_of(fleet: Fleet) -> Pairs:
    """The fleet's drone pairs, with each pair's radii and the fleet's margin."""
    return Pairs.of(np.array(fleet.separation_radii_m, dtype=float), fleet.separation.margin_m)


def _transfer(
    start_m: Array, end_m: Array, pairs: Pairs, ceiling_m: float
) -> tuple[list[Reference], int]:
    """The transfer from ``start_m`` to ``end_m`` ((n, 3), m) as safe waves of setpoints."""
    stages = stagger_transfer(start_m, end_m, pairs, ceiling_m=ceiling_m)
    parts: list[Reference] = []
    here = start_m
    for k, there in enumerate(stages):
        name = "transfer" if len(stages) == 1 else f"transfer {k + 1}/{len(stages)}"
        parts.append(setpoint(here, there, name=name))
        here = there
    return parts, len(stages)


def _check_formation(traj: Reference, pairs: Pairs, source: str) -> None:
    """Refuse a trajectory whose drones come too close by themselves (no transfer or
    staggering can help then), before the transfer is planned."""
    bad = check_reference(traj, pairs).failing
    if bad:
        worst = min(bad, key=lambda c: (c.t_s, c.normalized))
        more = f" ({len(bad) - 1} more pair(s) too close)" if len(bad) > 1 else ""
        text = describe(worst, traj.drone_ids, traj, pairs, "into the trajectory itself")
        raise ConfigError(f"{source}: separation: {text}{more}")


def build_mission(fleet: Fleet) -> MissionPlan:
    """The mission reference of a fleet file (see the module docstring).

    Raises
    ------
    ConfigError
        Naming the file and ``mission.trajectory`` when the reference cannot be built, is
        discontinuous (e.g. a circle with ``spin_s: 0`` starts at full speed) or leaves the
        workspace; naming ``separation`` and the pair, the time and the distance when two
        drones would come too close.
    """
    source = fleet.source_path or "<fleet>"
    ids = tuple(fleet.drone_ids)
    p0 = np.array([d.initial_pos_m for d in fleet.drones], dtype=float)
    ws = fleet.workspace
    mission = fleet.mission
    pairs = pairs_of(fleet)
    slots = np.arange(len(ids), dtype=np.intp)
    try:
        up = takeoff(p0, mission.takeoff_height_m)
        traj = _trajectory(fleet, up.end_pos_m)
        if mission.trajectory.shape in ("circle", "square") and len(ids) > 1:
            scale = np.array(fleet.separation_radii_m, dtype=float).max(axis=0)
            slots = assign_slots(up.end_pos_m, traj.start_pos_m, scale)
            traj = traj.select(slots.tolist())
    except (ConfigError, InfeasibleError) as exc:
        raise ConfigError(f"{source}: mission.trajectory: {exc}") from None
    _check_formation(traj.with_drone_ids(ids), pairs, source)
    try:
        parts = [up]
        waves = 0
        if np.max(np.abs(traj.start_pos_m - up.end_pos_m)) > 1e-6:
            ceiling = ws.hi_m[2] - TRANSFER_CEILING_MARGIN_M
            moves, waves = _transfer(up.end_pos_m, traj.start_pos_m, pairs, ceiling)
            parts.extend(moves)
        parts.append(traj)
        down = landing(traj.end_pos_m, ground_z_m=ws.lo_m[2]) if mission.land else None
        if down is not None:
            parts.append(down)
        ref = concatenate([r.with_drone_ids(ids) for r in parts])
        check_workspace(ref, ws.lo_m, ws.hi_m)
    except (ConfigError, InfeasibleError) as exc:
        raise ConfigError(f"{source}: mission.trajectory: {exc}") from None
    check = check_reference(ref, pairs)
    bad = check.failing
    if bad:
        worst = min(bad, key=lambda c: (c.t_s, c.normalized))
        more = f" ({len(bad) - 1} more pair(s) too close)" if len(bad) > 1 else ""
        raise ConfigError(f"{source}: separation: {describe(worst, ids, ref, pairs)}{more}")
    end = ref.duration_s
    phases = MissionPhases(
        takeoff_end_s=up.duration_s,
        landing_start_s=end - down.duration_s if down is not None else np.inf,
        end_s=end,
    )
    return MissionPlan(ids, ref, phases, p0, pairs, check, slots, waves)


def separation_note(plan: MissionPlan) -> str:
    """One line on the plan's separation: closest pair, slots reassigned, transfer waves."""
    c = plan.check.closest
    if c is None:
        return "separation: one drone, nothing to check"
    ids = plan.drone_ids
    text = (
        f"separation: closest planned pair {ids[c.i]}-{ids[c.j]} {c.normalized:.2f} of the "
        f"ellipsoid at {c.t_s:.1f} s (needs {c.threshold:.2f})"
    )
    if plan.slots is not None and np.any(plan.slots != np.arange(plan.n)):
        moved = sum(int(s != k) for k, s in enumerate(plan.slots))
        text += f"; {moved} drone(s) take another formation slot"
    if plan.transfer_waves > 1:
        text += f"; transfer in {plan.transfer_waves} waves"
    return text


def hover_bounds_mps2(c: Any) -> tuple[float, float]:
    """The range [lo, hi] of the vertical disturbance estimate of ``controller.hover_estimate``
    (m/s^2; (0, 0) when off): lo = -heavier_g g (a drone needing more thrust than its
    hover_pwm gives), hi = +lighter_g g."""
    h = c.hover_estimate
    if not h.enabled:
        return 0.0, 0.0
    return -float(h.heavier_g * G_MPS2), float(h.lighter_g * G_MPS2)


def build_controller(
    fleet: Fleet, plan: MissionPlan, on_synthesize: Callable[[AxisProblem], None] | None = None
) -> TrackingController:
    """The tracking controller of a fleet's mission (explicit laws from the cache)."""
    from station.control.tracking import TrackingController
    from station.errors import InfeasibleError

    c = fleet.controller
    limits = InputLimits(
        tmax_mps2=c.tmax_g * G_MPS2, eps_max_rad=c.eps_max_rad, tmin_mps2=c.tmin_g * G_MPS2
    )

    try:
        return TrackingController.from_reference(
            plan.reference, limits=limits, l1=c.l1, l2=c.l2, horizon=c.horizon,
            p_err_max_m=c.p_err_max_m, v_err_max_mps=c.v_err_max_mps, q=c.q, r=c.r,
            ts_s=c.ts_s, on_synthesize=on_synthesize,
            dist_lo_mps2=(0.0, 0.0, hover_bounds_mps2(c)[0]),
            dist_hi_mps2=(0.0, 0.0, hover_bounds_mps2(c)[1]),
        )  # fmt: skip
    except InfeasibleError as exc:
        raise ConfigError(f"{fleet.source_path or '<fleet>'}: mission.trajectory: {exc}") from None

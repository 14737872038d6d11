"""Mission planning: the fleet file's mission as one checked reference, and its controller.

    plan = build_mission(fleet)              # take-off, transfer, trajectory, landing
    controller = build_controller(fleet, plan)

The mission: take-off straight up from each drone's initial position to
``mission.takeoff_height_m``; a straight transfer to the trajectory's first point when they
differ; the trajectory of the fleet file (circle, square formation, set-point + hold,
waypoints), built with ``trajectories``; then, with ``mission.land``, a landing straight down to
the floor. The whole reference is checked against the workspace before anything flies, and
the tracking controller is built for its Vref (``TrackingController.from_reference``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from station.config import Fleet
from station.control.flat import G_MPS2, InputLimits
from station.control.mpc import AxisProblem
from station.control.tracking import TrackingController
from station.errors import ConfigError, InfeasibleError
from station.mission.modes import MissionPhases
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


@dataclass(frozen=True, eq=False)
class MissionPlan:
    """The fleet's mission reference and its phases.

    Attributes
    ----------
    drone_ids : the drones, in fleet-file order (the batch order everywhere).
    reference : the whole mission for the fleet, on the mission clock (s).
    phases : take-off end, landing start (inf without landing), end (s).
    initial_pos_m : (n, 3) planned initial positions (m).
    """

    drone_ids: tuple[str, ...]
    reference: Reference
    phases: MissionPhases
    initial_pos_m: Array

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
        go = setpoint(start_m, target)
        return concatenate([go, hold(target, t.hold_s)])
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


def build_mission(fleet: Fleet) -> MissionPlan:
    """The mission reference of a fleet file (see the module docstring).

    Raises
    ------
    ConfigError
        Naming the file and ``mission.trajectory`` when the reference cannot be built, is
        discontinuous (e.g. a circle with ``spin_s: 0`` starts at full speed) or leaves the
        workspace.
    """
    source = fleet.source_path or "<fleet>"
    ids = tuple(fleet.drone_ids)
    p0 = np.array([d.initial_pos_m for d in fleet.drones], dtype=float)
    ws = fleet.workspace
    mission = fleet.mission
    try:
        up = takeoff(p0, mission.takeoff_height_m)
        traj = _trajectory(fleet, up.end_pos_m)
        parts = [up]
        if np.max(np.abs(traj.start_pos_m - up.end_pos_m)) > 1e-6:
            parts.append(setpoint(up.end_pos_m, traj.start_pos_m, name="transfer"))
        parts.append(traj)
        down = landing(traj.end_pos_m, ground_z_m=ws.lo_m[2]) if mission.land else None
        if down is not None:
            parts.append(down)
        ref = concatenate([r.with_drone_ids(ids) for r in parts])
        check_workspace(ref, ws.lo_m, ws.hi_m)
    except (ConfigError, InfeasibleError) as exc:
        raise ConfigError(f"{source}: mission.trajectory: {exc}") from None
    end = ref.duration_s
    phases = MissionPhases(
        takeoff_end_s=up.duration_s,
        landing_start_s=end - down.duration_s if down is not None else np.inf,
        end_s=end,
    )
    return MissionPlan(ids, ref, phases, p0)


def build_controller(
    fleet: Fleet, plan: MissionPlan, on_synthesize: Callable[[AxisProblem], None] | None = None
) -> TrackingController:
    """The tracking controller of a fleet's mission (explicit laws from the cache)."""
    from station.control.tracking import TrackingController
    from station.errors import InfeasibleError

    c = fleet.controller
    limits = InputLimits(tmax_mps2=c.tmax_g * G_MPS2, eps_max_rad=c.eps_max_rad)

    try:
        return TrackingController.from_reference(
            plan.reference, limits=limits, l1=c.l1, l2=c.l2, horizon=c.horizon,
            p_err_max_m=c.p_err_max_m, v_err_max_mps=c.v_err_max_mps, q=c.q, r=c.r,
            ts_s=c.ts_s, on_synthesize=on_synthesize,
        )  # fmt: skip
    except InfeasibleError as exc:
        raise ConfigError(f"{fleet.source_path or '<fleet>'}: mission.trajectory: {exc}") from None

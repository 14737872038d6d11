"""B-spline reference trajectories and their feasibility checks (pure numpy/scipy).

A :class:`Reference` is a fleet of smooth 3-D curves (quintic B-splines sharing their knots),
evaluated on whole time vectors as arrays (n_drones, n, 3). Shapes live in
:mod:`trajectories.shapes`, the pre-flight checks (Vref box, dV = Vc~ (-) Vref, tracking box,
workspace, time scaling) in :mod:`trajectories.feasibility`.
"""

from trajectories.feasibility import (
    TrackingBox,
    check_feasible,
    check_workspace,
    max_volume_box,
    pontryagin_difference,
    time_scale_until_feasible,
    tracking_box,
    vref_box,
)
from trajectories.reference import Reference, RefSample, Segment, concatenate
from trajectories.shapes import (
    circle,
    hold,
    landing,
    setpoint,
    square_formation,
    square_offsets,
    takeoff,
    waypoints,
)

__all__ = [
    "RefSample",
    "Reference",
    "Segment",
    "TrackingBox",
    "check_feasible",
    "check_workspace",
    "circle",
    "concatenate",
    "hold",
    "landing",
    "max_volume_box",
    "pontryagin_difference",
    "setpoint",
    "square_formation",
    "square_offsets",
    "takeoff",
    "time_scale_until_feasible",
    "tracking_box",
    "vref_box",
    "waypoints",
]

"""B-spline reference trajectories and their feasibility checks (pure numpy/scipy).

A :class:`Reference` is a fleet of smooth 3-D curves (quintic B-splines sharing their knots),
evaluated on whole time vectors as arrays (n_drones, n, 3). Shapes live in
:mod:`trajectories.shapes`.
"""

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
    "circle",
    "concatenate",
    "hold",
    "landing",
    "setpoint",
    "square_formation",
    "square_offsets",
    "takeoff",
    "waypoints",
]

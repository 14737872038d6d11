"""Public controller interface: per-axis problems, their explicit laws, and the law cache.

    from station.control import AxisProblem, synthesize, ExplicitLaw
    problem = AxisProblem.paper("x", horizon=30)
    law = synthesize(problem)
    u, region = law.evaluate(states)     # states (N, 2) -> u (N,), region (N,), -1 outside

``synthesize`` always computes. ``cached_law`` keeps laws in the user cache directory
(``$STATION_CACHE_DIR``, else ``$XDG_CACHE_HOME/station``, else ``~/.cache/station``), one
file per problem hash, so that a law is synthesized once.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

import numpy as np

from station.control.law import ExplicitLaw, LawSet
from station.control.mpc import AxisProblem
from station.control.mpqp import solve_mpqp
from station.errors import SynthesisError

__all__ = ["AxisProblem", "ExplicitLaw", "LawSet", "synthesize", "cached_law", "cache_dir"]


def synthesize(problem: AxisProblem, merge: bool = True) -> ExplicitLaw:
    """Compute the explicit law of a per-axis problem (no cache).

    ``merge`` joins adjacent regions of the same first-input law whose union is convex
    (fewer stored regions, the same input everywhere); ``merge=False`` keeps the mpQP's
    critical regions one by one.
    """
    sol = solve_mpqp(problem)
    regions = sol.regions
    if not regions:
        raise SynthesisError(f"axis {problem.axis}: no critical region")
    gains = np.array([[r.zF[0, 0], r.zF[0, 1], r.zf[0]] for r in regions])
    return ExplicitLaw.from_regions(
        key=problem.key(),
        problem=problem.params(),
        polygons=[r.verts for r in regions],
        halfspaces=[(r.A, r.b) for r in regions],
        gains=gains,
        neighbours=[r.neighbours for r in regions],
        box_lo=problem.box_lo,
        box_hi=problem.box_hi,
        merge=merge,
    )


def cache_dir() -> Path:
    """Where laws are cached: $STATION_CACHE_DIR, $XDG_CACHE_HOME/station or ~/.cache/station."""
    env = os.environ.get("STATION_CACHE_DIR")
    if env:
        return Path(env)
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "station"


def cached_law(
    problem: AxisProblem, on_synthesize: Callable[[AxisProblem], None] | None = None
) -> tuple[ExplicitLaw, bool]:
    """The law of a problem from the cache, synthesized and stored on a miss.

    Returns
    -------
    (law, hit): hit is True when the law came from the cache.
    """
    path = cache_dir() / f"law-{problem.key()}.npz"
    if path.exists():
        try:
            law = ExplicitLaw.load(path)
            if law.key == problem.key():
                return law, True
        except (OSError, ValueError, KeyError, SynthesisError):
            pass  # a damaged or foreign file is replaced below
    if on_synthesize is not None:
        on_synthesize(problem)
    law = synthesize(problem)
    law.save(path)
    return law, False

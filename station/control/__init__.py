"""The numeric core: flatness maps, per-axis MPC problems, their explicit laws, tracking.

Pure numerics (numpy, scipy, daqp): no zenoh, cflib, mcap, threads or wall clock.

    from station.control import AxisProblem, synthesize, ExplicitLaw
    problem = AxisProblem.paper("x", horizon=30)
    law = synthesize(problem)
    u, region = law.evaluate(states)     # states (N, 2) -> u (N,), region (N,), -1 outside
"""

from station.control.law import ExplicitLaw, LawSet
from station.control.mpc import AxisProblem
from station.control.synthesis import cache_dir, cached_law, synthesize

__all__ = ["AxisProblem", "ExplicitLaw", "LawSet", "synthesize", "cached_law", "cache_dir"]

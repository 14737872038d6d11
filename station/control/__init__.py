"""The numeric core: flatness maps, per-axis MPC problems, their explicit laws, tracking.

Pure numerics (numpy, scipy, daqp): no zenoh, cflib, mcap, threads or wall clock.

    from station.control import AxisProblem, synthesize, ExplicitLaw
    problem = AxisProblem.paper("x", horizon=30)
    law = synthesize(problem)
    u, region = law.evaluate(states)     # states (N, 2) -> u (N,), region (N,), -1 outside

The names below are imported on first use (PEP 562): a drone worker that needs only
``station.control.flat`` (the flatness map, g) does not load the synthesis stack (scipy's
optimizers, daqp), which took ~0.6 s of each worker process's start.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from station.control.law import ExplicitLaw, LawSet
    from station.control.mpc import AxisProblem
    from station.control.synthesis import cache_dir, cached_law, synthesize

__all__ = ["AxisProblem", "ExplicitLaw", "LawSet", "synthesize", "cached_law", "cache_dir"]


def __getattr__(name: str) -> Any:
    if name in ("ExplicitLaw", "LawSet"):
        from station.control import law as home
    elif name == "AxisProblem":
        from station.control import mpc as home  # type: ignore[no-redef]
    elif name in ("synthesize", "cached_law", "cache_dir"):
        from station.control import synthesis as home  # type: ignore[no-redef]
    else:
        raise AttributeError(f"module 'station.control' has no attribute {name!r}")
    value = getattr(home, name)
    globals()[name] = value  # once: later lookups are plain
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})

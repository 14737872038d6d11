"""B-spline reference trajectories (pure numpy/scipy)."""

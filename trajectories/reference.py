"""The `Reference` value: a fleet of smooth 3-D curves as a sequence of B-spline segments.

Pure numpy/scipy. A reference holds one or more segments (take-off, a shape, landing, ...).
Every segment is one :class:`scipy.interpolate.BSpline` whose coefficients have shape
``(n_coef, n_drones, 3)``: the whole fleet shares the knots, so one evaluation serves every
drone. Time is the reference's own clock, ``0 <= t_s <= duration_s``; before 0 the reference
holds its first point and after ``duration_s`` its last point, at rest (zero velocity,
acceleration and jerk).

The acceleration of the curve is the flat input ``v_ref`` of spec section 6. A curve with
bounded jerk satisfies the sampled double integrator of spec eq. (1) up to the Taylor remainder:
``|p(t+ts) - p - ts dp - ts^2/2 ddp| <= ts^3/6 max|jerk|`` and
``|dp(t+ts) - dp - ts ddp| <= ts^2/2 max|jerk|``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
from scipy.interpolate import BSpline

from station.errors import ConfigError, InfeasibleError

Array = npt.NDArray[np.float64]

AXES = ("x", "y", "z")


@dataclass(frozen=True, eq=False)
class RefSample:
    """A reference evaluated on a time vector.

    Attributes
    ----------
    t_s : (n,) times (s).
    pos_m : (n_drones, n, 3) positions (m).
    vel_mps : (n_drones, n, 3) velocities (m/s).
    acc_mps2 : (n_drones, n, 3) accelerations (m/s^2): the flat input v_ref.
    jerk_mps3 : (n_drones, n, 3) jerks (m/s^3).
    """

    t_s: Array
    pos_m: Array
    vel_mps: Array
    acc_mps2: Array
    jerk_mps3: Array


@dataclass(frozen=True, eq=False)
class Segment:
    """One B-spline piece of a reference, on its local time ``0 <= tau <= duration_s``.

    Attributes
    ----------
    name : label used in error messages ("takeoff", "circle", ...).
    spline : BSpline with knots from 0 to ``duration_s`` and coefficients
        ``(n_coef, n_drones, 3)`` in metres.
    """

    name: str
    spline: BSpline
    _derivs: tuple[BSpline, ...] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        spl = self.spline
        if spl.c.ndim != 3 or spl.c.shape[2] != 3:
            raise ConfigError(
                f"segment {self.name!r}: spline coefficients must be (n_coef, n_drones, 3), "
                f"got {spl.c.shape}"
            )
        if spl.k < 3:
            raise ConfigError(f"segment {self.name!r}: degree {spl.k} < 3 has no continuous acc")
        if abs(spl.t[spl.k]) > 1e-12 or self.duration_s <= 0.0:
            raise ConfigError(f"segment {self.name!r}: the spline must span [0, T] with T > 0")
        object.__setattr__(self, "_derivs", tuple(spl.derivative(nu) for nu in (1, 2, 3)))

    @property
    def duration_s(self) -> float:
        """Length of the segment (s)."""
        return float(self.spline.t[-self.spline.k - 1])

    @property
    def n_drones(self) -> int:
        return int(self.spline.c.shape[1])

    def derivative(self, nu: int) -> BSpline:
        """The nu-th time derivative (0..3) as a BSpline (units m/s^nu)."""
        return self.spline if nu == 0 else self._derivs[nu - 1]

    def state(self, tau_s: float) -> Array:
        """(4, n_drones, 3): position, velocity, acceleration, jerk at local time tau_s."""
        return np.stack([self.derivative(nu)(tau_s) for nu in range(4)])

    def time_scaled(self, factor: float) -> Segment:
        """The same path flown ``factor`` times slower: p_k(t) = p(t / factor)."""
        spl = self.spline
        return Segment(self.name, BSpline(spl.t * factor, spl.c, spl.k, extrapolate=False))


@dataclass(frozen=True, eq=False)
class Reference:
    """A fleet reference: segments flown one after the other, then holding the last point.

    Build one with the shape functions of :mod:`trajectories.shapes` and join them with
    :func:`concatenate`.

    Attributes
    ----------
    segments : the pieces in flight order; all have the same number of drones.
    drone_ids : one label per drone, used in error messages (default "0", "1", ...).
    """

    segments: tuple[Segment, ...]
    drone_ids: tuple[str, ...] = ()
    _starts: Array = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if not self.segments:
            raise ConfigError("a reference needs at least one segment")
        n = self.segments[0].n_drones
        for seg in self.segments:
            if seg.n_drones != n:
                raise ConfigError(
                    f"segment {seg.name!r} has {seg.n_drones} drones, the first has {n}"
                )
        if not self.drone_ids:
            object.__setattr__(self, "drone_ids", tuple(str(i) for i in range(n)))
        elif len(self.drone_ids) != n:
            raise ConfigError(f"{len(self.drone_ids)} drone ids for {n} drones")
        starts = np.concatenate([[0.0], np.cumsum([s.duration_s for s in self.segments])])
        object.__setattr__(self, "_starts", starts)

    @property
    def n_drones(self) -> int:
        return self.segments[0].n_drones

    @property
    def duration_s(self) -> float:
        """Total duration (s); the reference holds its last point afterwards."""
        return float(self._starts[-1])

    @property
    def segment_starts_s(self) -> Array:
        """(n_segments + 1,) start time of each segment, then the end time (s)."""
        return np.array(self._starts)

    @property
    def start_pos_m(self) -> Array:
        """(n_drones, 3) first position (m)."""
        return np.asarray(self.segments[0].spline(0.0))

    @property
    def end_pos_m(self) -> Array:
        """(n_drones, 3) last position (m), held after ``duration_s``."""
        last = self.segments[-1]
        return np.asarray(last.spline(last.duration_s))

    def start_state(self) -> Array:
        """(4, n_drones, 3): position, velocity, acceleration, jerk at t = 0."""
        return self.segments[0].state(0.0)

    def end_state(self) -> Array:
        """(4, n_drones, 3): position, velocity, acceleration, jerk at t = duration_s."""
        last = self.segments[-1]
        return last.state(last.duration_s)

    @property
    def ends_at_rest(self) -> bool:
        """Whether velocity and acceleration vanish at the end (holding is then smooth)."""
        return bool(np.allclose(self.end_state()[1:3], 0.0, atol=1e-9))

    def with_drone_ids(self, drone_ids: Sequence[str]) -> Reference:
        """The same reference with drone labels for error messages."""
        return Reference(self.segments, tuple(drone_ids))

    def select(self, drones: Sequence[int]) -> Reference:
        """The sub-fleet of the given drone indices (labels kept)."""
        idx = list(drones)
        segs = tuple(
            Segment(
                s.name, BSpline(s.spline.t, s.spline.c[:, idx, :], s.spline.k, extrapolate=False)
            )
            for s in self.segments
        )
        return Reference(segs, tuple(self.drone_ids[i] for i in idx))

    def time_scaled(self, factor: float) -> Reference:
        """The same paths flown ``factor`` times slower.

        Velocity scales by 1/factor, acceleration (v_ref) by 1/factor^2, jerk by 1/factor^3.
        """
        if not np.isfinite(factor) or factor <= 0.0:
            raise ConfigError(f"time-scaling factor must be > 0, got {factor}")
        return Reference(tuple(s.time_scaled(factor) for s in self.segments), self.drone_ids)

    def segment_index(self, t_s: npt.ArrayLike) -> npt.NDArray[np.intp]:
        """(n,) index of the segment flown at each time; -1 before 0, n_segments after the end."""
        t = np.atleast_1d(np.asarray(t_s, dtype=float))
        starts = self._starts
        idx = np.searchsorted(starts, t, side="right") - 1
        # The end instant belongs to the last segment, not to the hold.
        idx[t == starts[-1]] = len(self.segments) - 1
        return idx

    def evaluate(self, t_s: npt.ArrayLike) -> RefSample:
        """Evaluate the whole fleet on a time vector.

        Parameters
        ----------
        t_s : (n,) times (s), any order; a scalar is taken as (1,).

        Returns
        -------
        RefSample with arrays (n_drones, n, 3); outside [0, duration_s] the first or last
        position is held with zero derivatives.
        """
        t = np.atleast_1d(np.asarray(t_s, dtype=float))
        if t.ndim != 1:
            raise ConfigError(f"t_s must be 1-D, got shape {t.shape}")
        n_seg = len(self.segments)
        out = np.zeros((4, t.size, self.n_drones, 3))
        idx = self.segment_index(t)
        starts = self._starts
        before, after = idx < 0, idx >= n_seg
        if np.any(before):  # (the end points are spline evaluations: only when needed)
            out[0, before] = self.start_pos_m
        if np.any(after):
            out[0, after] = self.end_pos_m
        for j, seg in enumerate(self.segments):
            mask = idx == j
            if not np.any(mask):
                continue
            tau = np.clip(t[mask] - starts[j], 0.0, seg.duration_s)
            for nu in range(4):
                out[nu, mask] = seg.derivative(nu)(tau)
        pos, vel, acc, jerk = np.swapaxes(out, 1, 2)
        return RefSample(t, pos, vel, acc, jerk)


def concatenate(
    refs: Sequence[Reference],
    *,
    tol_pos_m: float = 1e-6,
    tol_vel_mps: float = 1e-6,
    tol_acc_mps2: float = 1e-6,
) -> Reference:
    """Fly references one after the other, checking continuity at every joint.

    Position, velocity and acceleration (v_ref) must agree at each joint within the given
    tolerances; jerk may jump (v_ref stays continuous, which is what the tracking layer needs).

    Parameters
    ----------
    refs : references with the same drones (same count and ``drone_ids``).
    tol_pos_m, tol_vel_mps, tol_acc_mps2 : largest allowed jump per component at a joint.

    Returns
    -------
    Reference whose segments are those of ``refs`` in order.

    Raises
    ------
    InfeasibleError
        If a joint is discontinuous; the message names the joint, drone, quantity and axis.
    ConfigError
        If the references have different drones.

    Examples
    --------
    >>> up = takeoff(p0, 1.0)                                     # doctest: +SKIP
    >>> c = circle((0, 0), 0.5, 1.0, 8.0, n_drones=1, spin_s=2.0)   # doctest: +SKIP
    >>> go = setpoint(up.end_pos_m, c.start_pos_m)                 # doctest: +SKIP
    >>> ref = concatenate([up, go, c, landing(c.end_pos_m)])       # doctest: +SKIP
    """
    if not refs:
        raise ConfigError("concatenate needs at least one reference")
    first = refs[0]
    for r in refs[1:]:
        if r.drone_ids != first.drone_ids:
            raise ConfigError(
                f"cannot concatenate references of drones {first.drone_ids} and {r.drone_ids}"
            )
    tols = (tol_pos_m, tol_vel_mps, tol_acc_mps2)
    names = ("position (m)", "velocity (m/s)", "acceleration (m/s^2)")
    for j in range(len(refs) - 1):
        a, b = refs[j], refs[j + 1]
        gap = np.abs(b.start_state()[:3] - a.end_state()[:3])  # (3, n_drones, 3)
        for q in range(3):
            if np.any(gap[q] > tols[q]):
                d, ax = np.unravel_index(int(np.argmax(gap[q])), gap[q].shape)
                raise InfeasibleError(
                    f"discontinuous reference at joint {j} (segment "
                    f"{a.segments[-1].name!r} -> {b.segments[0].name!r}): drone "
                    f"{first.drone_ids[d]} {names[q]} jumps by {gap[q][d, ax]:.3g} on axis "
                    f"{AXES[ax]} (tolerance {tols[q]:g})"
                )
    segs = tuple(s for r in refs for s in r.segments)
    return Reference(segs, first.drone_ids)

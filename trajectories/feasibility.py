"""Feasibility of a reference before flight: Vref, dV = Vc~ (-) Vref, the tracking-error box.

Pure numpy/scipy. Spec section 6: a reference with v_ref(t) in a set Vref can be tracked by a
box-constrained explicit MPC on the tracking error if dV = Vc~ (-) Vref contains the origin in
its interior; the box of tracking-error inputs d_v must lie inside dV, so that
v = v_ref + d_v stays in Vc~ (hence in Vc, hence u in U for every yaw).

Here Vref is an axis-aligned box [lo, hi] bounding the reference's acceleration, the
Pontryagin difference of a polytope and a box is exact and cheap, and the tracking box is the
maximum-volume box inside dV that contains the origin.

Typical use, with ``A, b = station.control.flat.vc_tilde_halfspaces(limits, l1, l2)``::

    check_workspace(ref, lo_m=(-1.5, -1.5, 0.0), hi_m=(1.5, 1.5, 2.0))
    ref, factor = time_scale_until_feasible(ref, A, b, min_half_width_mps2=0.2)
    box = tracking_box(ref, A, b, min_half_width_mps2=0.2)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.interpolate import BSpline

from station.errors import ConfigError, InfeasibleError
from trajectories.reference import AXES, Reference, Segment

Array = npt.NDArray[np.float64]

SAMPLES_PER_INTERVAL = 16
MIN_SAMPLES_PER_SEGMENT = 512
# Least tracking authority |d_v_i| the high-level functions demand in every direction. The
# maximum-volume box alone may put the origin on its boundary: Vc~ is a cone with its apex at
# v3 = -g, and once Vref eats into its sides the biggest box slides up until dlo_z = 0, which
# leaves no downward correction at all.
MIN_HALF_WIDTH_MPS2 = 0.1


@dataclass(frozen=True, eq=False)
class TrackingBox:
    """The box of tracking-error inputs d_v: lo_mps2 <= d_v <= hi_mps2 (m/s^2, each (3,)).

    lo_mps2 < 0 < hi_mps2 componentwise; the box need not be symmetric.
    """

    lo_mps2: Array
    hi_mps2: Array

    @property
    def volume(self) -> float:
        """Volume ((m/s^2)^3)."""
        return float(np.prod(self.hi_mps2 - self.lo_mps2))

    @property
    def symmetric_half_widths_mps2(self) -> Array:
        """(3,) half-widths of the largest symmetric box {|d_v_i| <= w_i} inside this one."""
        return np.minimum(-self.lo_mps2, self.hi_mps2)

    def vertices(self) -> Array:
        """(8, 3) corners of the box (m/s^2)."""
        pick = (np.arange(8)[:, None] >> np.arange(3)[None, :]) & 1
        return np.where(pick == 1, self.hi_mps2, self.lo_mps2)

    def contains(self, d_v: npt.ArrayLike, tol: float = 0.0) -> npt.NDArray[np.bool_]:
        """Membership; d_v (n, 3) m/s^2, returns (n,) bool."""
        d = np.atleast_2d(np.asarray(d_v, dtype=float))
        return np.asarray(
            np.all((d >= self.lo_mps2 - tol) & (d <= self.hi_mps2 + tol), axis=1), dtype=bool
        )


# --- sampling the reference -------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class _Extremes:
    """Per drone and segment extremes of one derivative, margin included.

    lo, hi, t_lo, t_hi : (n_drones, n_segments, 3); the times are absolute (s).
    """

    lo: Array
    hi: Array
    t_lo: Array
    t_hi: Array


def _sample_grid(seg: Segment, samples_per_interval: int) -> tuple[Array, npt.NDArray[np.intp]]:
    """Sample times on every knot interval of a segment, in local time.

    Each knot interval gets the same number of evenly spaced samples, its ends included: at
    least ``samples_per_interval`` and at least MIN_SAMPLES_PER_SEGMENT in the whole segment.
    The grid depends only on the knots' relative positions, so a time-scaled reference is
    sampled at the same relative times.

    Returns
    -------
    tau : (n_intervals, n_per) sample times (s).  left : (n_intervals,) index j of each
        interval's left knot in ``seg.spline.t``.
    """
    if samples_per_interval < 2:
        raise ConfigError(f"samples_per_interval must be >= 2, got {samples_per_interval}")
    knots = seg.spline.t
    dur = seg.duration_s
    left = np.nonzero((np.diff(knots) > 0.0) & (knots[:-1] >= 0.0) & (knots[1:] <= dur))[0]
    n_per = max(samples_per_interval, int(np.ceil(MIN_SAMPLES_PER_SEGMENT / left.size)) + 1)
    frac = np.linspace(0.0, 1.0, n_per)
    t0, t1 = knots[left], knots[left + 1]
    return t0[:, None] + (t1 - t0)[:, None] * frac[None, :], left


def _extremes(ref: Reference, nu: int, samples_per_interval: int) -> _Extremes:
    """Bounds of the nu-th derivative over every segment, valid between the samples too.

    On a knot interval with samples h apart, |f(t) - f(nearest sample)| <= h/2 sup|f'|, and
    sup|f'| there is at most the largest |coefficient| of the derivative spline among the
    k' + 1 active on that interval (B-splines are non-negative and sum to one). The sampled
    extremes widened by this margin bound f over the whole segment. The margin scales like
    f under time scaling (h ~ k, f' ~ k^-(nu+1)), so the bounds scale exactly like k^-nu.
    """
    starts = ref.segment_starts_s
    shape = (ref.n_drones, len(ref.segments), 3)
    lo, hi, t_lo, t_hi = (np.empty(shape) for _ in range(4))
    for j, seg in enumerate(ref.segments):
        tau, left = _sample_grid(seg, samples_per_interval)
        n_int, n_per = tau.shape
        f = seg.derivative(nu)(tau.ravel()).reshape(n_int, n_per, ref.n_drones, 3)
        nxt = seg.derivative(nu + 1)
        kd = nxt.k
        # The derivative spline keeps the knots minus one at each end (clamped) or all of
        # them (periodic); locate each interval's left knot in its knot vector.
        left_d = np.searchsorted(nxt.t, seg.spline.t[left], side="right") - 1
        active = left_d[:, None] + np.arange(-kd, 1)[None, :]  # (n_int, kd + 1)
        sup_next = np.max(np.abs(nxt.c[active]), axis=1)  # (n_int, n_drones, 3)
        margin = 0.5 * (tau[:, 1] - tau[:, 0])[:, None, None] * sup_next
        low = (f - margin[:, None]).reshape(n_int * n_per, ref.n_drones, 3)
        high = (f + margin[:, None]).reshape(n_int * n_per, ref.n_drones, 3)
        flat_tau = tau.ravel()
        lo[:, j], hi[:, j] = low.min(axis=0), high.max(axis=0)
        t_lo[:, j] = starts[j] + flat_tau[np.argmin(low, axis=0)]
        t_hi[:, j] = starts[j] + flat_tau[np.argmax(high, axis=0)]
    return _Extremes(lo, hi, t_lo, t_hi)


def vref_box(
    ref: Reference,
    *,
    per_drone: bool = False,
    samples_per_interval: int = SAMPLES_PER_INTERVAL,
) -> tuple[Array, Array]:
    """A box Vref = [lo, hi] that holds v_ref (the acceleration) over the whole reference.

    The acceleration is sampled ``samples_per_interval`` times per knot interval of every
    segment (and at least 512 times per segment); each sample is widened by the margin
    h/2 * max|jerk coefficient active on its knot interval| (h the sample gap there), which
    bounds how far the acceleration can move between samples, so the box is a guaranteed
    bound, not an estimate (at the defaults the margin is a few percent of the range). It
    always contains 0: the reference holds at rest before it starts and after it ends.

    Parameters
    ----------
    ref : the reference.
    per_drone : one box per drone instead of one for the fleet.

    Returns
    -------
    lo, hi : (3,) for the fleet, or (n_drones, 3) per drone (m/s^2).
    """
    ext = _extremes(ref, 2, samples_per_interval)
    lo = np.minimum(np.min(ext.lo, axis=1), 0.0)
    hi = np.maximum(np.max(ext.hi, axis=1), 0.0)
    if per_drone:
        return lo, hi
    return np.min(lo, axis=0), np.max(hi, axis=0)


# --- polytope algebra -------------------------------------------------------------------------


def pontryagin_difference(
    a_mat: npt.ArrayLike, b: npt.ArrayLike, lo: npt.ArrayLike, hi: npt.ArrayLike
) -> tuple[Array, Array]:
    """{v : A v <= b} (-) [lo, hi] = {d : d + r in the polytope for every r in the box}.

    Exact for a box: b'_k = b_k - max_{r in [lo, hi]} a_k . r = b_k - (a_k+ . hi + a_k- . lo).

    Parameters
    ----------
    a_mat : (m, 3) facet normals.  b : (m,) offsets.
    lo, hi : (3,) box corners (same units as b).

    Returns
    -------
    A : (m, 3) the same normals (rows may have become redundant).  b' : (m,) offsets.
    """
    a = np.asarray(a_mat, dtype=float)
    lo_a, hi_a = np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)
    if np.any(lo_a > hi_a):
        raise ConfigError(f"box with lo > hi: lo={lo_a}, hi={hi_a}")
    b_new = np.asarray(b, dtype=float) - (np.maximum(a, 0.0) @ hi_a + np.minimum(a, 0.0) @ lo_a)
    return a.copy(), b_new


def _barrier_max_log_volume(
    c_mat: Array, g_mat: Array, h: Array, x0: Array, gap: float = 1e-10
) -> Array:
    """maximize sum_i log((C x)_i) s.t. G x <= h, from a strictly feasible x0.

    Barrier method (Boyd and Vandenberghe, ch. 11) with exact gradient and Hessian and a
    backtracking line search that keeps every iterate strictly feasible, so the logarithms are
    always defined and the result is a box strictly inside the polytope. On exit the
    log-volume is within ``gap`` of the optimum (duality gap bound p / t).
    """
    p = h.size
    x = x0.copy()

    def phi(x: Array, t: float) -> float:
        w, s = c_mat @ x, h - g_mat @ x
        if np.any(w <= 0.0) or np.any(s <= 0.0):
            return np.inf
        return float(-t * np.sum(np.log(w)) - np.sum(np.log(s)))

    t = 1.0
    while True:
        for _ in range(200):
            w, s = c_mat @ x, h - g_mat @ x
            grad = -t * c_mat.T @ (1.0 / w) + g_mat.T @ (1.0 / s)
            hess = t * (c_mat.T * w**-2) @ c_mat + (g_mat.T * s**-2) @ g_mat
            dx = -np.linalg.solve(hess, grad)
            decrement = -float(grad @ dx)
            if decrement < 1e-12:
                break
            f0, step = phi(x, t), 1.0
            while phi(x + step * dx, t) > f0 - 0.25 * step * decrement:
                step *= 0.5
                if step < 1e-14:
                    break
            if step < 1e-14:
                break
            x = x + step * dx
        if p / t < gap:
            return x
        t *= 10.0


def max_volume_box(
    a_mat: npt.ArrayLike,
    b: npt.ArrayLike,
    *,
    symmetric: bool = False,
    min_half_width_mps2: float = 0.0,
) -> TrackingBox:
    """The maximum-volume box [dlo, dhi] inside {d : A d <= b} with dlo <= -m < 0 < m <= dhi.

    Convex program: maximize sum_i log(dhi_i - dlo_i) subject to every vertex of the box in
    the polytope, which for row a reads a+ . dhi + a- . dlo <= b (linear), and
    dlo <= -m, dhi >= m (m = ``min_half_width_mps2``; the box contains the origin). With
    ``symmetric`` the box is {|d_i| <= w_i}: maximize sum log w_i s.t. |A| w <= b, w >= m.
    Solved by a barrier method with exact derivatives; the result is strictly feasible and
    within 1e-10 of the optimal log-volume.

    Parameters
    ----------
    a_mat : (m_rows, 3) normals.  b : (m_rows,) offsets (m/s^2 for unit normals).

    Returns
    -------
    TrackingBox.

    Raises
    ------
    InfeasibleError
        If the polytope does not contain the cube [-m, m]^3 with room to spare (for m = 0:
        the origin is not in its interior).
    """
    a = np.asarray(a_mat, dtype=float)
    bb = np.asarray(b, dtype=float)
    m = float(min_half_width_mps2)
    if not np.isfinite(m) or m < 0.0:
        raise ConfigError(f"min_half_width_mps2 must be >= 0, got {m}")
    l1 = np.sum(np.abs(a), axis=1)
    if np.any(bb <= l1 * m):
        k = int(np.argmin(bb - l1 * m))
        raise InfeasibleError(
            f"the polytope does not contain the cube [-{m:g}, {m:g}]^3 in its interior: "
            f"facet {k} (normal {np.round(a[k], 3).tolist()}) has offset {bb[k]:.4g}, needs "
            f"more than {l1[k] * m:.4g}"
        )
    eps0 = 0.5 * (m + float(np.min(bb / l1)))  # a cube strictly inside, strictly above m
    eye, zero = np.eye(3), np.zeros((3, 3))
    if symmetric:
        c_mat = 2.0 * eye
        g_mat = np.vstack([np.abs(a), -eye])
        h = np.concatenate([bb, np.full(3, -m)])
        w = _barrier_max_log_volume(c_mat, g_mat, h, np.full(3, eps0))
        return TrackingBox(-w, w.copy())
    c_mat = np.hstack([-eye, eye])  # widths dhi - dlo, x = (dlo, dhi)
    g_mat = np.vstack(
        [
            np.hstack([np.minimum(a, 0.0), np.maximum(a, 0.0)]),
            np.hstack([eye, zero]),
            np.hstack([zero, -eye]),
        ]
    )
    h = np.concatenate([bb, np.full(6, -m)])
    x = _barrier_max_log_volume(
        c_mat, g_mat, h, np.concatenate([np.full(3, -eps0), np.full(3, eps0)])
    )
    return TrackingBox(x[:3].copy(), x[3:].copy())


# --- checks with messages ---------------------------------------------------------------------


def _check_vref(
    ref: Reference,
    ext: _Extremes,
    a: Array,
    b: Array,
    m: float,
    drones: npt.NDArray[np.intp],
) -> tuple[Array, Array]:
    """Vref box of the given drones; raise a named InfeasibleError if dV is too small."""
    lo = np.minimum(np.min(ext.lo[drones], axis=(0, 1)), 0.0)
    hi = np.maximum(np.max(ext.hi[drones], axis=(0, 1)), 0.0)
    _, bp = pontryagin_difference(a, b, lo, hi)
    slack = bp - np.sum(np.abs(a), axis=1) * m
    if np.all(slack > 0.0):
        return lo, hi
    k = int(np.argmin(slack))
    excess = -float(slack[k])
    # Blame the Vref bound that contributes most to the support value of the violated facet.
    support = np.where(a[k] > 0.0, a[k] * hi, a[k] * lo)  # (3,) terms of a_k+ hi + a_k- lo
    i = int(np.argmax(support))
    upper = bool(a[k, i] > 0.0)
    target = "the origin" if m == 0.0 else f"the cube [-{m:g}, {m:g}]^3 m/s^2"
    facet = (
        f"the Vc~ facet with normal {np.round(a[k], 3).tolist()} is exceeded by {excess:.3g} m/s^2"
    )
    if support[i] <= 0.0:
        raise InfeasibleError(
            f"reference infeasible: Vc~ (-) Vref does not contain {target} in its interior even "
            f"for a reference at rest ({facet})"
        )
    q = np.maximum(a, 0.0) @ hi + np.minimum(a, 0.0) @ lo
    r = b - np.sum(np.abs(a), axis=1) * m
    pos = q > 0.0
    slow = 1.0 / np.sqrt(np.min(r[pos] / q[pos])) if np.all(r > 0.0) else np.inf
    alone = excess / abs(a[k, i])
    value = hi[i] if upper else lo[i]
    fix = (
        f"moving this bound alone by {alone:.3g} m/s^2 would clear that facet"
        if alone < abs(value)
        else "no change of this bound alone clears that facet"
    )
    sub = ext.hi[drones, :, i] if upper else ext.lo[drones, :, i]
    flat = int(np.argmax(sub) if upper else np.argmin(sub))
    d_local, seg = np.unravel_index(flat, sub.shape)
    d = int(drones[d_local])
    when = (ext.t_hi if upper else ext.t_lo)[d, seg, i]
    raise InfeasibleError(
        f"reference infeasible: v_ref {AXES[i]} {'upper' if upper else 'lower'} bound "
        f"{value:+.3f} m/s^2 (drone {ref.drone_ids[d]}, segment {seg} "
        f"{ref.segments[seg].name!r}, t = {when:.2f} s) reaches too far for Vc~ (-) Vref to "
        f"contain {target} in its interior: {facet} along its normal, this bound "
        f"contributing {support[i]:.3g} m/s^2; {fix}; flying {slow:.3g} times slower would "
        f"(time_scale_until_feasible)"
    )


def tracking_box(
    ref: Reference,
    a_mat: npt.ArrayLike,
    b: npt.ArrayLike,
    *,
    symmetric: bool = False,
    min_half_width_mps2: float = MIN_HALF_WIDTH_MPS2,
    per_drone: bool = False,
    samples_per_interval: int = SAMPLES_PER_INTERVAL,
) -> TrackingBox | tuple[TrackingBox, ...]:
    """The tracking-error box for a reference: max-volume box in dV = Vc~ (-) Vref.

    Parameters
    ----------
    ref : the reference (whole fleet).
    a_mat, b : Vc~ as {v : A v <= b}, e.g. ``vc_tilde_halfspaces(limits, l1, l2)``;
        (m, 3) and (m,).
    symmetric : a box {|d_v_i| <= w_i} (for laws that take symmetric bounds).
    min_half_width_mps2 : the box must contain [-m, m]^3: least tracking authority per axis
        and direction (m/s^2). Without it the maximum-volume box can have dlo_z = 0.
    per_drone : one box per drone (each from that drone's own Vref) instead of one for all.

    Returns
    -------
    TrackingBox, or a tuple of n_drones of them with ``per_drone``.

    Raises
    ------
    InfeasibleError
        If dV does not contain the origin (or the cube) in its interior; the message names
        the drone, the segment, the bound of Vref (axis, lower/upper) and by how much.
    """
    a = np.asarray(a_mat, dtype=float)
    bb = np.asarray(b, dtype=float)
    ext = _extremes(ref, 2, samples_per_interval)
    groups = (
        [np.array([d]) for d in range(ref.n_drones)] if per_drone else [np.arange(ref.n_drones)]
    )
    boxes = []
    for drones in groups:
        lo, hi = _check_vref(ref, ext, a, bb, min_half_width_mps2, drones)
        a2, b2 = pontryagin_difference(a, bb, lo, hi)
        boxes.append(
            max_volume_box(a2, b2, symmetric=symmetric, min_half_width_mps2=min_half_width_mps2)
        )
    return tuple(boxes) if per_drone else boxes[0]


def check_feasible(
    ref: Reference,
    a_mat: npt.ArrayLike,
    b: npt.ArrayLike,
    *,
    min_half_width_mps2: float = MIN_HALF_WIDTH_MPS2,
    samples_per_interval: int = SAMPLES_PER_INTERVAL,
) -> None:
    """Raise InfeasibleError (naming drone, segment, bound, amount) unless dV is large enough.

    See :func:`tracking_box` for the parameters; this only checks, for each drone's Vref
    then for the fleet's, so the first message points at a single drone when one is at fault.
    """
    a = np.asarray(a_mat, dtype=float)
    bb = np.asarray(b, dtype=float)
    ext = _extremes(ref, 2, samples_per_interval)
    for d in range(ref.n_drones):
        _check_vref(ref, ext, a, bb, min_half_width_mps2, np.array([d]))
    _check_vref(ref, ext, a, bb, min_half_width_mps2, np.arange(ref.n_drones))


def check_workspace(
    ref: Reference,
    lo_m: npt.ArrayLike,
    hi_m: npt.ArrayLike,
    *,
    samples_per_interval: int = SAMPLES_PER_INTERVAL,
) -> None:
    """Raise InfeasibleError if any drone's reference leaves the box [lo_m, hi_m] (m, (3,)).

    The position is checked at the samples of :func:`vref_box` (every segment end included);
    between samples h apart an extreme can exceed the samples by at most h^2/8 max|acc|,
    micrometres at the default density, so a reference that lands exactly on the floor of
    the box passes.
    """
    lo_w, hi_w = np.asarray(lo_m, dtype=float), np.asarray(hi_m, dtype=float)
    if lo_w.shape != (3,) or hi_w.shape != (3,) or np.any(lo_w >= hi_w):
        raise ConfigError(f"workspace needs lo_m < hi_m, (3,) each: got {lo_w}, {hi_w}")
    starts = ref.segment_starts_s
    for j, seg in enumerate(ref.segments):
        # convex hull property: a drone whose B-spline coefficients all lie in the box stays
        # in it, at the samples too; only the others are sampled (the same first violation:
        # the excluded drones have none), so a fleet of 10,000 costs its coefficients
        c = np.asarray(seg.spline.c)  # (n_coef, n_drones, 3)
        check = np.flatnonzero(np.any((c > hi_w) | (c < lo_w), axis=(0, 2)))
        if check.size == 0:
            continue
        spl = BSpline(seg.spline.t, c[:, check, :], seg.spline.k, extrapolate=False)
        tau = _sample_grid(seg, samples_per_interval)[0].ravel()
        p = spl(tau)  # (n, len(check), 3)
        over = np.maximum(p - hi_w, lo_w - p)
        if np.any(over > 0.0):
            n, k, i = (int(x) for x in np.unravel_index(int(np.argmax(over)), over.shape))
            x, by = float(p[n, k, i]), float(over[n, k, i])
            upper = x > hi_w[i]
            raise InfeasibleError(
                f"reference leaves the workspace: drone {ref.drone_ids[int(check[k])]}, "
                f"segment {j} {seg.name!r}, t = {starts[j] + tau[n]:.2f} s, {AXES[i]} = "
                f"{x:.3f} m is {by:.3g} m {'above the upper' if upper else 'below the lower'} "
                f"bound {(hi_w if upper else lo_w)[i]:.3f} m"
            )


def time_scale_until_feasible(
    ref: Reference,
    a_mat: npt.ArrayLike,
    b: npt.ArrayLike,
    *,
    min_half_width_mps2: float = MIN_HALF_WIDTH_MPS2,
    max_factor: float = 10.0,
    samples_per_interval: int = SAMPLES_PER_INTERVAL,
) -> tuple[Reference, float]:
    """Slow a reference down just enough that dV holds the cube [-m, m]^3.

    Flying the reference k times slower (t -> t / k) scales v_ref and the Vref box by 1/k^2
    (the sampling margin too, since samples follow the knots). With s = 1/k^2 the condition
    is, row by row, s (a+ . hi + a- . lo) < b - |a| . m 1, so the least factor is exact:
    k = 1 / sqrt(min_k (b - |a| m 1)_k / (a+ . hi + a- . lo)_k), raised by 1e-6 relative for
    strictness.

    Parameters
    ----------
    ref : the reference.
    a_mat, b : Vc~ as {v : A v <= b}; (m, 3), (m,).
    min_half_width_mps2 : tracking authority to keep in every direction (m/s^2).
    max_factor : refuse to slow down more than this.

    Returns
    -------
    (ref_scaled, factor) with factor >= 1; ``ref`` itself and 1.0 if it is already feasible.

    Raises
    ------
    InfeasibleError
        If even at rest the cube does not fit, or the factor needed exceeds ``max_factor``.
    """
    a = np.asarray(a_mat, dtype=float)
    bb = np.asarray(b, dtype=float)
    m = float(min_half_width_mps2)
    lo, hi = vref_box(ref, samples_per_interval=samples_per_interval)
    q = np.maximum(a, 0.0) @ hi + np.minimum(a, 0.0) @ lo  # >= 0: the box holds 0
    r = bb - np.sum(np.abs(a), axis=1) * m
    if np.any(r <= 0.0):
        raise InfeasibleError(
            f"no time scaling helps: Vc~ does not contain the cube [-{m:g}, {m:g}]^3 m/s^2 "
            f"(min_half_width_mps2 too large)"
        )
    pos = q > 0.0
    s_star = float(np.min(r[pos] / q[pos])) if np.any(pos) else np.inf
    if s_star > 1.0:
        return ref, 1.0
    factor = (1.0 + 1e-6) / np.sqrt(s_star)
    if factor > max_factor:
        slowest = ref.time_scaled(max_factor)
        try:
            check_feasible(
                slowest, a, bb, min_half_width_mps2=m, samples_per_interval=samples_per_interval
            )
        except InfeasibleError as exc:
            raise InfeasibleError(
                f"reference needs slowing down by {factor:.3g} > max_factor {max_factor:g}; "
                f"slowed by {max_factor:g}: {exc}"
            ) from exc
        return slowest, float(max_factor)  # only reachable through rounding at the limit
    scaled = ref.time_scaled(factor)
    check_feasible(scaled, a, bb, min_half_width_mps2=m, samples_per_interval=samples_per_interval)
    return scaled, float(factor)

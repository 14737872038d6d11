"""The tracking layer (spec section 6): explicit MPC on the tracking error of a whole fleet.

Pure numpy/scipy (no clock, no I/O). A reference (xi_ref, v_ref) with v_ref in a box Vref is
tracked by three per-axis explicit laws for the error d_xi = xi - xi_ref with the input d_v
bounded by a box inside dV = Vc~ (-) Vref; the applied flat input is v = d_v + v_ref, which then
lies in Vc~ (inside Vc), so the map (4) gives u in U for every yaw.

    ctrl = TrackingController.from_reference(ref, horizon=30)
    out = ctrl.step(pos_m, vel_mps, yaw_rad, ref_pos_m, ref_vel_mps, ref_acc_mps2)
    out.u            # (n, 3) thrust (m/s^2), roll (rad), pitch (rad), always finite and in U

Fallback (a drone whose error leaves a law's feasible set, or whose v leaves Vc~):

1. Error projection, per axis: an error state outside the law's feasible set F_i (the convex
   hull of the law's regions, F_i = {xi : H xi <= h} with h > 0 since 0 is inside) is scaled
   towards the origin along its ray, xi' = s xi with s = (1 - 1e-6) max{s : H s xi <= h}
   (closed form, per state), and that axis gets the law's input at xi'. The ratio of position
   to velocity error is kept. If xi' were still not located (not expected: F_i is tiled by
   the regions) the axis gets d_v = 0. A non-finite error state is taken as 0.
2. Input clip: v = d_v + v_ref is scaled towards v = 0 (hover), v' = s v with
   s = min(1, min_k (1 - 1e-9) b_k / (a_k . v)) over the facets a_k . v <= b_k of Vc~. Vc~
   holds 0 in its interior (b > 0), so v' lies in Vc~, a subset of Vc, hence
   u = inverse_map(v', yaw) lies in U for every yaw (spec section 3); shrinking towards 0
   lowers both the thrust and the tilt, so rounding cannot push u across the bound. With
   v_ref in Vref and d_v in the box this step never changes v (``clipped`` stays False): it
   only acts when a caller passes a v_ref outside the Vref the box was made for.

``in_law`` marks the axes whose error was inside the feasible set; ``fallback`` marks the drones
that did not get the plain law (an axis projected, v clipped, or a non-finite input replaced).

Closed-loop check: :func:`run_scenario` flies the paper's scenarios (Test 1 set-point, Test 2a
circle, Test 2b square formation) on the exact-linearized model (optionally through the
nonlinear map h(u, psi) of spec eq. 2) and reports RMS tracking errors and input-set membership.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import cast

import numpy as np
import numpy.typing as npt
from scipy.spatial import ConvexHull

from station.control.flat import InputLimits, inverse_map, vc_tilde_halfspaces
from station.control.law import ExplicitLaw, LawSet
from station.control.mpc import AxisProblem
from station.control.synthesis import cached_law
from station.errors import ConfigError, InfeasibleError
from trajectories import Reference, TrackingBox, tracking_box, vref_box
from trajectories.feasibility import MIN_HALF_WIDTH_MPS2

Array = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

AXES = ("x", "y", "z")
#: Vc~ resolution (spec eq. 6). l1 = 9 gives 8 distinct heading angles (linspace repeats its
#: first one), a polytope symmetric under x <-> y and sign flips, so the x and y tracking
#: boxes come out equal; 24 facets. Same default as the 6-D implicit MPC (station/impc.py).
DEFAULT_L1, DEFAULT_L2 = 9, 3
#: error-state bounds pbar, vbar of the per-axis problems (spec section 8), on d_xi
P_ERR_MAX_M = (1.5, 1.5, 1.5)
V_ERR_MAX_MPS = (1.0, 1.0, 1.5)
#: relative margins of the two fallback scalings (see the module docstring)
_PROJECT_MARGIN = 1e-6
_CLIP_MARGIN = 1e-9


@dataclass(frozen=True, eq=False)
class TrackingOutput:
    """One tracking step for a fleet of n drones.

    Attributes
    ----------
    u : (n, 3) thrust (m/s^2), roll (rad), pitch (rad); finite and in U.
    v_mps2 : (n, 3) applied flat input v = d_v + v_ref (after the Vc~ clip).
    d_v : (n, 3) tracking-error input actually applied, v_mps2 - v_ref.
    in_law : (n, 3) bool, the error state of that axis was inside the law's feasible set.
    fallback : (n,) bool, the drone did not get the plain law output (projection, clip, or
        a non-finite input replaced).
    clipped : (n,) bool, v was scaled into Vc~.
    region : (n, 3) int, the region of the law that gave d_v (-1: none, d_v = 0).
    """

    u: Array
    v_mps2: Array
    d_v: Array
    in_law: BoolArray
    fallback: BoolArray
    clipped: BoolArray
    region: npt.NDArray[np.int64]


def _hull_halfplanes(law: ExplicitLaw) -> tuple[Array, Array]:
    """The law's feasible set as {xi : H xi <= h}: the convex hull of its region vertices.

    The feasible set of the parametric QP is convex and its regions tile it, so the hull of
    their vertices is that set. Returns H (m, 2) unit normals and h (m,).
    """
    hull = ConvexHull(law.verts)
    return hull.equations[:, :2].copy(), -hull.equations[:, 2].copy()


class TrackingController:
    """Per-axis explicit MPC on the tracking error of a fleet, evaluated as one batch.

    Parameters
    ----------
    box : the box of tracking-error inputs d_v (m/s^2); must lie inside Vc~ and hold 0 in
        its interior. For a reference, :meth:`from_reference` builds it inside dV.
    horizon : Np of the per-axis problems.
    limits : the input set U (default: the paper's, spec section 8).
    l1, l2 : resolution of Vc~ (spec eq. 6), for the final clip (and the box, with
        :meth:`from_reference`). Defaults 9, 3 (see ``DEFAULT_L1``).
    p_err_max_m, v_err_max_mps : (3,) bounds of the error state per axis (spec section 8
        values by default).
    q, r, ts_s : weights and sampling period of the per-axis problems.
    on_synthesize : called with each problem whose law is not in the cache.

    Raises
    ------
    InfeasibleError
        If the box does not hold 0 in its interior or leaves Vc~.
    SynthesisError
        If a law cannot be synthesized.
    """

    def __init__(
        self,
        box: TrackingBox,
        *,
        horizon: int = 30,
        limits: InputLimits | None = None,
        l1: int = DEFAULT_L1,
        l2: int = DEFAULT_L2,
        p_err_max_m: Sequence[float] = P_ERR_MAX_M,
        v_err_max_mps: Sequence[float] = V_ERR_MAX_MPS,
        q: tuple[float, float] = (50.0, 5.0),
        r: float = 10.0,
        ts_s: float = 0.1,
        on_synthesize: Callable[[AxisProblem], None] | None = None,
    ) -> None:
        self.limits = limits or InputLimits.paper()
        self.l1, self.l2 = l1, l2
        lo = np.asarray(box.lo_mps2, dtype=float).reshape(-1)
        hi = np.asarray(box.hi_mps2, dtype=float).reshape(-1)
        if lo.shape != (3,) or hi.shape != (3,):
            raise ConfigError(f"tracking box needs (3,) bounds, got {lo.shape} and {hi.shape}")
        for i, a in enumerate(AXES):
            if not lo[i] < 0.0 < hi[i]:
                raise InfeasibleError(
                    f"tracking box axis {a}: [{lo[i]:.4g}, {hi[i]:.4g}] m/s^2 must hold 0 in "
                    "its interior"
                )
        self.vc_a, self.vc_b = vc_tilde_halfspaces(self.limits, l1, l2)
        if np.any(self.vc_b <= 0.0):
            raise InfeasibleError("Vc~ does not hold v = 0 in its interior (Tmax too small?)")
        corners = box.vertices()
        excess = float(np.max(corners @ self.vc_a.T - self.vc_b))
        if excess > 1e-9:
            raise InfeasibleError(
                f"tracking box [{lo.round(4).tolist()}, {hi.round(4).tolist()}] m/s^2 leaves "
                f"Vc~ (l1={l1}, l2={l2}) by {excess:.3g} m/s^2: it cannot lie inside dV"
            )
        self.box = TrackingBox(lo, hi)
        pe = tuple(float(x) for x in p_err_max_m)
        ve = tuple(float(x) for x in v_err_max_mps)
        if len(pe) != 3 or len(ve) != 3:
            raise ConfigError("p_err_max_m and v_err_max_mps need one value per axis")
        self.problems = tuple(
            AxisProblem(
                axis=a, horizon=horizon, p_max_m=pe[i], v_max_mps=ve[i],
                u_min_mps2=float(lo[i]), u_max_mps2=float(hi[i]), q=q, r=r, ts_s=ts_s,
            )
            for i, a in enumerate(AXES)
        )  # fmt: skip
        got = [cached_law(p, on_synthesize) for p in self.problems]
        self.laws: tuple[ExplicitLaw, ExplicitLaw, ExplicitLaw] = tuple(g[0] for g in got)  # type: ignore[assignment]
        self.cache_hits = tuple(bool(g[1]) for g in got)
        self.horizon, self.ts_s = horizon, ts_s
        self.vref_lo: Array | None = None
        self.vref_hi: Array | None = None
        #: the range of disturbance estimates the box has room for (``from_reference``)
        self.dist_lo_mps2: Array = np.zeros(3)
        self.dist_hi_mps2: Array = np.zeros(3)
        self._lawset = LawSet(self.laws)
        halves = [_hull_halfplanes(law) for law in self.laws]
        m = max(len(h) for _, h in halves)
        self._hull_a = np.zeros((3, m, 2))
        self._hull_b = np.ones((3, m))  # padding rows 0 . xi <= 1 never bind
        for i, (a_h, b_h) in enumerate(halves):
            self._hull_a[i, : len(b_h)] = a_h
            self._hull_b[i, : len(b_h)] = b_h

    @classmethod
    def from_reference(
        cls,
        ref: Reference,
        *,
        symmetric: bool = True,
        min_half_width_mps2: float = MIN_HALF_WIDTH_MPS2,
        limits: InputLimits | None = None,
        l1: int = DEFAULT_L1,
        l2: int = DEFAULT_L2,
        dist_lo_mps2: Sequence[float] = (0.0, 0.0, 0.0),
        dist_hi_mps2: Sequence[float] = (0.0, 0.0, 0.0),
        **kwargs: object,
    ) -> TrackingController:
        """The controller for a mission: one box for the fleet, inside Vc~ (-) Vref.

        Vref is the fleet's box of v_ref over every segment (``trajectories.vref_box``).
        ``symmetric`` (default) asks for the maximum-volume box {|d_v_i| <= w_i}: the
        unconstrained maximum-volume box of the cone Vc~ slides up until its lower z bound
        is ``min_half_width_mps2`` (0.1 m/s^2: hardly any authority to descend), while the
        tracking error needs authority both ways. ``dist_lo_mps2 <= 0 <= dist_hi_mps2``
        (3,) set aside room for a disturbance estimate d_hat in [lo, hi] that the caller
        subtracts from v_ref (``station.control.disturbance``): the box is built inside
        Vc~ (-) [-hi, -lo] (-) Vref, so v = d_v + v_ref - d_hat stays in Vc~. Other keyword
        arguments go to the constructor.

        Raises
        ------
        InfeasibleError
            If dV does not hold the cube [-m, m]^3 (the message names drone and segment).
        """
        lim = limits or InputLimits.paper()
        a, b = vc_tilde_halfspaces(lim, l1, l2)
        d_lo = np.asarray(dist_lo_mps2, dtype=float).reshape(-1)
        d_hi = np.asarray(dist_hi_mps2, dtype=float).reshape(-1)
        shaped = d_lo.shape == (3,) and d_hi.shape == (3,)
        if not (shaped and np.all(d_lo <= 0.0) and np.all(d_hi >= 0.0)):  # NaN fails too
            raise ConfigError(
                f"dist_lo_mps2 {dist_lo_mps2} <= 0 <= dist_hi_mps2 {dist_hi_mps2}: 3 values each"
            )
        # Vc~ (-) [-hi, -lo], the room for -d_hat: exact for a box (support function)
        b = b - (np.maximum(a, 0.0) @ -d_lo + np.minimum(a, 0.0) @ -d_hi)
        box = cast(
            TrackingBox,  # per_drone=False: one box for the fleet
            tracking_box(ref, a, b, symmetric=symmetric, min_half_width_mps2=min_half_width_mps2),
        )
        ctrl = cls(box, limits=lim, l1=l1, l2=l2, **kwargs)  # type: ignore[arg-type]
        ctrl.vref_lo, ctrl.vref_hi = vref_box(ref)
        ctrl.dist_lo_mps2, ctrl.dist_hi_mps2 = d_lo, d_hi
        return ctrl

    # ---- identity -------------------------------------------------------------------------
    @property
    def law_keys(self) -> tuple[str, str, str]:
        """The cache keys (problem hashes) of the x, y, z laws."""
        return tuple(law.key for law in self.laws)  # type: ignore[return-value]

    def feasible_set(self, axis: int) -> tuple[Array, Array]:
        """The feasible set of the law of ``axis`` (0, 1, 2) as H (m, 2), h (m,): H xi <= h."""
        keep = ~np.all(self._hull_a[axis] == 0.0, axis=1)
        return self._hull_a[axis][keep].copy(), self._hull_b[axis][keep].copy()

    # ---- the step -------------------------------------------------------------------------
    def step(
        self,
        pos_m: npt.ArrayLike,
        vel_mps: npt.ArrayLike,
        yaw_rad: npt.ArrayLike,
        ref_pos_m: npt.ArrayLike,
        ref_vel_mps: npt.ArrayLike,
        ref_acc_mps2: npt.ArrayLike,
    ) -> TrackingOutput:
        """One control step for the whole fleet (a pure function of its arguments).

        Parameters
        ----------
        pos_m, vel_mps : (n, 3) measured position (m) and velocity (m/s).
        yaw_rad : (n,) measured yaw (a non-finite yaw is taken as 0: u is in U for any yaw).
        ref_pos_m, ref_vel_mps, ref_acc_mps2 : (n, 3) reference position, velocity and
            acceleration v_ref (m/s^2) at this step.

        Returns
        -------
        TrackingOutput; see the module docstring for the fallback.
        """
        pos, vel, rp, rv, ra = (
            np.atleast_2d(np.asarray(x, dtype=float))
            for x in (pos_m, vel_mps, ref_pos_m, ref_vel_mps, ref_acc_mps2)
        )
        n = pos.shape[0]
        for name, x in zip(("pos_m", "vel_mps", "ref_pos_m", "ref_vel_mps", "ref_acc_mps2"),
                           (pos, vel, rp, rv, ra), strict=True):  # fmt: skip
            if x.shape != (n, 3):
                raise ValueError(f"{name} must be ({n}, 3), got {x.shape}")
        yaw = np.asarray(yaw_rad, dtype=float).reshape(-1)
        if yaw.shape == (1,) and n != 1:
            yaw = np.full(n, yaw[0])
        if yaw.shape != (n,):
            raise ValueError(f"yaw_rad must be ({n},), got {yaw.shape}")

        # (3, n, 2): axis, drone, [position error, velocity error]
        err = np.stack([(pos - rp).T, (vel - rv).T], axis=-1)
        finite = np.all(np.isfinite(err), axis=-1)
        err = np.where(finite[..., None], err, 0.0)
        d_v, region = self._lawset.evaluate(err)
        in_law = (region >= 0) & finite
        out = region < 0
        if np.any(out):
            proj = self.project(err)
            d_v2, region2 = self._lawset.evaluate(np.where(out[..., None], proj, err))
            d_v = np.where(out, d_v2, d_v)
            region = np.where(out, region2, region)
            d_v = np.where(region >= 0, d_v, 0.0)
        # the law's output lies in the box; the clip only removes rounding
        d_v = np.clip(d_v, self.box.lo_mps2[:, None], self.box.hi_mps2[:, None]).T

        ra_ok = np.all(np.isfinite(ra), axis=1)
        v_ref = np.where(ra_ok[:, None], ra, 0.0)
        v, clipped = self.clip_to_vc(d_v + v_ref)
        yaw_ok = np.isfinite(yaw)
        u = inverse_map(v, np.where(yaw_ok, yaw, 0.0), self.limits.g_mps2)
        fallback = ~np.all(in_law, axis=0) | clipped | ~ra_ok | ~yaw_ok
        d_v = np.where(clipped[:, None], v - v_ref, d_v)  # exact law output when not clipped
        return TrackingOutput(
            u=u, v_mps2=v, d_v=d_v, in_law=in_law.T, fallback=fallback,
            clipped=clipped, region=region.T.astype(np.int64),
        )  # fmt: skip

    def project(self, err: npt.ArrayLike) -> Array:
        """Scale error states towards 0 into each law's feasible set (fallback step 1).

        Parameters
        ----------
        err : (3, n, 2) error states per axis [position (m), velocity (m/s)].

        Returns
        -------
        (3, n, 2): states inside the feasible set unchanged up to the 1e-6 relative margin
        (they are scaled by 1 - 1e-6 only when on or beyond the boundary), the others on the
        ray to 0 just inside the boundary.
        """
        x = np.asarray(err, dtype=float)
        ax = np.einsum("imk,ink->inm", self._hull_a, x)  # (3, n, m)
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.where(ax > 0.0, self._hull_b[:, None, :] / ax, np.inf)
        s = np.min(ratio, axis=-1)
        s = np.where(s >= 1.0, 1.0, s * (1.0 - _PROJECT_MARGIN))
        return x * s[..., None]

    def clip_to_vc(self, v: npt.ArrayLike) -> tuple[Array, BoolArray]:
        """Scale flat inputs towards 0 into Vc~ (fallback step 2).

        Parameters
        ----------
        v : (n, 3) flat inputs (m/s^2).

        Returns
        -------
        v' : (n, 3) inside Vc~ (unchanged where v already was).  clipped : (n,) bool.
        """
        vv = np.atleast_2d(np.asarray(v, dtype=float))
        av = vv @ self.vc_a.T  # (n, m)
        clipped = np.any(av > self.vc_b, axis=1)
        out = vv.copy()
        rows = np.flatnonzero(clipped)  # few or none: the scale only for those
        if rows.size:
            a = av[rows]
            with np.errstate(divide="ignore", invalid="ignore"):
                ratio = np.where(a > 0.0, (1.0 - _CLIP_MARGIN) * self.vc_b / a, np.inf)
            out[rows] *= np.minimum(1.0, np.min(ratio, axis=1))[:, None]
        return out, clipped

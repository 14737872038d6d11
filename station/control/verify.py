"""Certificates of an explicit law, each computed independently of the mpQP solver.

* agreement with the online QP (daqp) at sampled feasible states;
* coverage: the area of the union of the regions against the area of the feasible set of
  xi_0, the latter from backward reachability (``AxisProblem.feasible_set``), and the share
  of sampled feasible states that the law locates;
* overlaps: the area shared by any two regions (pairwise polygon intersection);
* continuity: at every vertex of every region, the laws of all regions that hold it agree
  (up to the steepest law there times the vertex's distance to each region plus its
  clipping error; ``continuity_gap`` is the largest excess over that);
* input bounds: every sampled input lies within the axis bounds.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from station.control.law import ExplicitLaw
from station.control.mpc import AxisProblem
from station.control.online import OnlineAxisMPC
from station.control.polygon import CLIP_TOL, area, intersection_area

#: tolerance of the law against the online QP: daqp's own primal tolerance is 1e-6 relative
#: and the laws agree to ~1e-13 in practice, so 1e-6 flags only real disagreement
QP_TOL = 1e-6
#: relative area tolerance for coverage and overlap (areas are sums of ~100 polygons whose
#: vertices come from clipping at ~1e-11)
AREA_RTOL = 1e-7
#: continuity tolerance at shared vertices (m/s^2): vertices are exact to ~1e-11 and gains
#: are O(10), so laws that agree give gaps of ~1e-10
CONTINUITY_TOL = 1e-7


@dataclass
class Verification:
    """Results of ``verify``; ``ok`` is True when every check passes."""

    axis: str
    horizon: int
    regions: int
    samples: int
    max_abs_diff: float
    max_bound_excess: float
    coverage: float
    located_share: float
    overlap_area: float
    continuity_gap: float
    failures: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.failures

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["ok"] = self.ok
        return d


def sample_feasible(problem: AxisProblem, n: int, rng: np.random.Generator) -> np.ndarray:
    """n states drawn uniformly from the feasible set of xi_0 (rejection from the state box)."""
    fa, fb, _ = problem.feasible_set
    out: list[np.ndarray] = []
    got = 0
    while got < n:
        x = rng.uniform(problem.box_lo, problem.box_hi, size=(2 * n, 2))
        x = x[np.all(x @ fa.T <= fb, axis=1)]
        out.append(x)
        got += len(x)
    return np.vstack(out)[:n]


def verify(
    problem: AxisProblem, law: ExplicitLaw, samples: int = 10000, seed: int = 0
) -> Verification:
    """Check an explicit law against the online QP and its own geometry (see module docstring)."""
    rng = np.random.default_rng(seed)
    x = sample_feasible(problem, samples, rng)
    u, reg = law.evaluate(x)
    v_qp, ok_qp = OnlineAxisMPC(problem).solve_batch(x)
    located = reg >= 0
    both = located & ok_qp
    diff = float(np.max(np.abs(u[both] - v_qp[both]))) if both.any() else float("inf")
    excess = np.maximum(u[located] - problem.u_max_mps2, problem.u_min_mps2 - u[located])
    bound_excess = float(max(0.0, excess.max())) if located.any() else 0.0

    polys = [law.region_polygon(i) for i in range(law.n_regions)]
    union_area = sum(area(p) for p in polys)
    feas_area = area(problem.feasible_set[2])
    coverage = union_area / feas_area

    overlap = _overlap_area(polys)
    gap = _continuity_gap(law, polys)

    failures = []
    if diff > QP_TOL:
        failures.append(f"law differs from the online QP by {diff:.3g} (> {QP_TOL})")
    if not ok_qp.all():
        failures.append(f"the online QP failed at {int((~ok_qp).sum())} feasible states")
    if bound_excess > 1e-9:
        failures.append(f"an input exceeds its bound by {bound_excess:.3g} m/s^2")
    if abs(coverage - 1.0) > AREA_RTOL:
        failures.append(f"regions cover {coverage:.9f} of the feasible set")
    if not located.all():
        failures.append(f"{int((~located).sum())} sampled feasible states are in no region")
    if overlap > AREA_RTOL * feas_area:
        failures.append(f"regions overlap on an area of {overlap:.3g}")
    if gap > CONTINUITY_TOL:
        failures.append(f"the law jumps by {gap:.3g} m/s^2 across a shared facet")
    return Verification(
        axis=problem.axis,
        horizon=problem.horizon,
        regions=law.n_regions,
        samples=len(x),
        max_abs_diff=diff,
        max_bound_excess=bound_excess,
        coverage=coverage,
        located_share=float(located.mean()),
        overlap_area=overlap,
        continuity_gap=gap,
        failures=failures,
    )


def _overlap_area(polys: list[np.ndarray]) -> float:
    """Total pairwise intersection area of polygons whose bounding boxes meet."""
    lo = np.array([p.min(axis=0) for p in polys])
    hi = np.array([p.max(axis=0) for p in polys])
    total = 0.0
    for i in range(len(polys)):
        meet = np.flatnonzero(
            np.all(lo[i + 1 :] < hi[i], axis=1) & np.all(hi[i + 1 :] > lo[i], axis=1)
        )
        for j in meet + i + 1:
            total += intersection_area(polys[i], polys[j])
    return total


def _continuity_gap(law: ExplicitLaw, polys: list[np.ndarray]) -> float:
    """Largest difference between the laws of regions that share a vertex, beyond what
    rounding and the holding tolerance allow there (0 when every vertex is within it)."""
    verts = np.vstack(polys)
    gain = law.region_gain
    starts = law.hs_ptr[:-1].astype(np.int64)
    gap = 0.0
    for k in range(0, len(verts), 256):  # (chunk, rows) at a time: memory O(chunk * L)
        v = verts[k : k + 256]
        viol = v @ law.hs[:, :2].T - law.hs[:, 2]
        # (V, L): does region l hold vertex v (closed, tolerance above the clipping error)
        out = np.maximum.reduceat(viol, starts, axis=1)
        holds = out <= 1e-8
        vals = v @ gain[:, :2].T + gain[:, 2]  # (V, L)
        # A region that holds v only within the tolerance is compared at its nearest point
        # q, at a distance d from v (to the polygon: in an acute corner far more than the
        # row's 1e-8; seen 8e-7 at ts 0.02 s). The law moves between q and v by at most d
        # times the steepest law on the segment [q, v], and every region that segment
        # crosses lies within d <= 1e-8 of v, so it is among those that hold v: the slack
        # is d times the largest |F| of those. (A law's own |F| is not enough: at ts 0.01 s
        # a 5e-9 m wide region with |F| = 4000 s^-2 lies between a vertex and a region
        # 6.9e-9 m away with |F| = 33; across it the law rises by 2.7e-5 m/s^2, continuously.)
        dist = np.maximum(out, 0.0)
        for iv, il in zip(*np.nonzero(holds & (out > 1e-12)), strict=True):
            dist[iv, il] = _distance_to_polygon(v[iv], polys[il])
        lip = np.where(holds, np.hypot(gain[:, 0], gain[:, 1]), 0.0).max(axis=1)
        # plus the vertices' own rounding (clipping at CLIP_TOL = 1e-11): negligible for
        # |F| ~ 30 (3e-10), not for the thin steep regions of fast sampling (|F| = 1e4 at
        # ts 0.01 s: vertices 5e-12 apart give 5.5e-8 between laws that agree)
        slack = lip[:, None] * (dist + CLIP_TOL)
        hi = np.where(holds, vals - slack, -np.inf).max(axis=1)
        lo = np.where(holds, vals + slack, np.inf).min(axis=1)
        gap = max(gap, float(np.max(hi - lo)))
    return gap


def _distance_to_polygon(p: np.ndarray, verts: np.ndarray) -> float:
    """Distance from p (2,) to the boundary of a polygon (k, 2) (p is outside or on it)."""
    a, b = verts, np.roll(verts, -1, axis=0)
    d = b - a
    t = np.clip(np.einsum("ij,ij->i", p - a, d) / np.maximum(np.einsum("ij,ij->i", d, d), 1e-300),
                0.0, 1.0)  # fmt: skip
    near = a + t[:, None] * d
    return float(np.min(np.hypot(*(near - p).T)))

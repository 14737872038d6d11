"""Multi-parametric QP in a 2-D parameter: the explicit solution of the per-axis MPC.

Pure numpy/scipy (daqp, a compiled QP solver, only to find the optimal active set at a few
seed points). The method (spec section 9):

* For an active set W with linearly independent rows (LICQ), the KKT conditions give the
  optimizer z(xi) and the multipliers lambda(xi) as affine functions of xi. The critical
  region is { xi : the inactive rows hold (primal), lambda(xi) >= 0 (dual) } inside the state
  box. In 2-D it is a convex polygon, computed by clipping (``polygon.intersect_halfplanes``),
  which drops redundant rows and labels every facet with the row that made it.
* Exploration steps between adjacent active sets without solving a QP: across a primal facet
  of row i the neighbour is W + {i}, across a dual facet it is W - {i} (Arnstrom and Axehill's
  idea). The candidate is accepted only when its own region is full-dimensional and holds the
  facet's midpoint from the far side: that is a certificate, since KKT then holds on it.
* When that fails (degenerate facets: several rows at once, a weakly active row, LICQ lost),
  a QP is solved at a point just across the facet, and the region is built from the optimal
  active set there: first the strictly active rows; if that region does not hold the point,
  all active rows; if those are dependent, the linearly independent support of a non-negative
  least-squares multiplier (a basis in the sense of Tondel, Johansen and Bemporad 2003).
* A pass over all facets then checks that every facet inside the feasible set is covered by
  facets of neighbours (the adjacency); any uncovered piece seeds more exploration, so no
  hole is left where a facet touches several neighbours.

Several active sets can describe one region (weakly active rows): the first one found is
kept and later candidates whose region is already covered are not added, so regions do not
overlap. Slivers: a region is kept when its area exceeds ``MIN_AREA``; thinner pieces are
left to their neighbours, whose laws agree with it on the shared facet (continuity), and
point location treats regions as closed with a tolerance, so no state of the feasible set
falls in a gap. The exception is a sliver across which the law is steep: when the laws of
two located neighbours differ at their facet (``JUMP_TOL``), the region between them is
added however thin (fast sampling: wedges ~1e-9 m wide with |F| up to 1e4 s^-2).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from itertools import chain
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.linalg import cho_factor, cho_solve
from scipy.linalg.lapack import dpotrf, dpotrs
from scipy.optimize import nnls

from station.control.mpc import AxisProblem, CondensedQP
from station.control.online import ParametricQP
from station.control.polygon import (
    area,
    contains,
    edge_halfplanes,
    intersect_halfplanes,
    intersection_area,
    subtract,
)
from station.errors import SynthesisError

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

#: regions with a smaller area (state units m * m/s) are treated as slivers and not kept
MIN_AREA = 1e-12
#: distance stepped across a facet for a QP seed (m or m/s): far above the clipping tolerance
STEP = 1e-6
#: a point counts as inside a region within this distance of it
INSIDE_TOL = 1e-9
#: two regions' first inputs at a shared facet's midpoint differ by more than this (m/s^2):
#: a region was stepped over between them. Laws that agree differ there by rounding only
#: (|F| ~ 1e2 times the ~1e-11 error of clipped vertices, ~1e-9 at worst), and the certificate
#: of ``verify`` flags jumps above 1e-7
JUMP_TOL = 1e-8
#: a region whose bounding box spans more buckets of the exploration's spatial hash than
#: this is checked for every point instead of being listed in each bucket
WIDE_BUCKETS = 256
#: smallest pivot ratio of the Cholesky factor of G_W H^-1 G_W' accepted as independent rows
LICQ_TOL = 1e-7


@dataclass
class Region:
    """One critical region: a convex polygon with the affine optimizer valid on it.

    Attributes
    ----------
    active : the active set (row indices of G).
    verts : (k, 2) counter-clockwise vertices.  A : (k, 2), b : (k,) its edges as A xi <= b.
    labels : (k,) what made each edge: i < m primal row i, m <= c < 2m dual row c - m,
        2m + j parameter bound j, negative: bounding box.
    zF : (n, 2), zf : (n,) optimizer z = zF xi + zf (z[0] is the applied input).
    """

    active: tuple[int, ...]
    verts: Array
    A: Array
    b: Array
    labels: IntArray
    zF: Array
    zf: Array
    area: float = 0.0
    neighbours: set[int] = field(default_factory=set)


class _Data:
    """Precomputed products of the condensed QP (KKT in reduced form)."""

    def __init__(self, qp: CondensedQP, box_lo: Array, box_hi: Array) -> None:
        self.qp = qp
        h_chol = cho_factor(qp.H)
        self.HinvF = cho_solve(h_chol, qp.F)
        self.HinvGt = cho_solve(h_chol, qp.G.T)
        self.M = qp.G @ self.HinvGt
        self.T = qp.G @ self.HinvF
        self.ST = self.T + qp.S
        self.m = len(qp.w)
        self.online = ParametricQP(qp)
        self.lo = box_lo - 0.01 * (box_hi - box_lo)
        self.hi = box_hi + 0.01 * (box_hi - box_lo)
        # [w, S + T] and [0, H^-1 F]: the constant and linear parts side by side, so that
        # one product gives both for an active set
        self.w_st = np.column_stack([qp.w, self.ST])
        self.HinvF0 = np.column_stack([np.zeros(qp.H.shape[0]), self.HinvF])
        (x0, y0), (x1, y1) = self.lo, self.hi
        box = [[0.0, -1.0, -y0], [1.0, 0.0, x1], [0.0, 1.0, y1], [-1.0, 0.0, -x0]]
        self.param_box_rows = np.vstack([np.column_stack([qp.D, qp.d]), box])
        self.param_box_labels = np.concatenate(
            [2 * self.m + np.arange(len(qp.d)), [-1, -2, -3, -4]]
        ).astype(np.int64)
        self.ab_template = np.vstack([np.zeros((self.m, 3)), self.param_box_rows])
        self.label_template = np.concatenate([np.arange(self.m), self.param_box_labels])

    def region(self, active: tuple[int, ...], min_area: float = MIN_AREA) -> Region | None:
        """The critical region of an active set, or None (LICQ fails, empty, or an area of
        at most ``min_area``)."""
        m = self.m
        w_idx = np.array(active, dtype=np.intp)
        # every row of the region as [a0, a1, b] (a xi <= b): row i < m is the primal row of
        # i when i is inactive and its dual row when i is active (its slack is then zero);
        # then the parameter rows and the 4 box edges (a template, copied)
        ab = self.ab_template.copy()
        labels = self.label_template.copy()
        if len(w_idx):
            mw = self.M.take(w_idx, axis=1)
            # LAPACK's Cholesky directly: numpy's and scipy's wrappers cost 3-5 times more
            # than the factorisation of these small (<= ~40) systems
            chol, info = dpotrf(mw.take(w_idx, axis=0), lower=1, clean=0)
            if info != 0:
                return None
            d = np.abs(chol.diagonal())
            if d.min() < LICQ_TOL * d.max():
                return None
            lam, info = dpotrs(chol, self.w_st.take(w_idx, axis=0), lower=1)
            if info != 0:
                return None
            # lambda(xi) = -(lam[:, 1:] xi + lam[:, 0]), slack(xi) = sl[:, 1:] xi + sl[:, 0]
            sl = mw @ lam - self.w_st
            z = -self.HinvF0 + self.HinvGt.take(w_idx, axis=1) @ lam
            sl[w_idx, 0] = lam[:, 0]
            sl[w_idx, 1:] = lam[:, 1:]
            labels[w_idx] += m
        else:
            sl = -self.w_st
            z = -self.HinvF0
        ab[:m, :2] = sl[:, 1:]
        ab[:m, 2] = -sl[:, 0]
        norm = np.hypot(ab[:, 0], ab[:, 1])
        if norm.min() <= 1e-12:
            # rows with no normal: 0 <= b must hold (else the set is empty); they are dropped
            zero = norm <= 1e-12
            if not np.all(ab[zero, 2] >= -1e-9):
                return None
            keep = np.flatnonzero(~zero)
            ab, labels, norm = ab[keep], labels[keep], norm[keep]
        ab /= norm[:, None]
        verts, at = intersect_halfplanes(ab[:-4, :2], ab[:-4, 2], self.lo, self.hi)
        ar = area(verts)
        if ar <= min_area:
            return None
        # Each edge's half-plane is the row that made it, not the line through its two
        # vertices: a row that cuts next to a vertex leaves an edge of ~1e-12 whose direction
        # is rounding noise. Box edges (labels -1..-4) are the last four rows, in that order.
        at = np.where(at >= 0, at, len(ab) - 5 - at)
        e_ab = ab.take(at, axis=0)
        return Region(active, verts, e_ab[:, :2], e_ab[:, 2], labels.take(at), z[:, 1:],
                      z[:, 0].copy(), ar)  # fmt: skip

    def solve(self, theta: Array) -> tuple[Array, Array] | None:
        """Solve the QP at xi_0 = theta: (z, lambda), or None when infeasible."""
        # ParametricQP runs daqp at a tight primal tolerance: at daqp's default (1e-6) a row
        # violated by 1e-6 can pass for inactive, and the active set then misses a thin region.
        res = self.online.solve(theta)
        return (res.z, res.lam) if res.ok else None

    def regions_at(self, theta: Array) -> list[Region]:
        """Candidate regions from the optimal active set at theta (see the module docstring)."""
        sol = self.solve(theta)
        if sol is None:
            return []
        z, lam = sol
        qp = self.qp
        scale = max(1.0, float(np.abs(lam).max()))
        strong = tuple(int(i) for i in np.flatnonzero(lam > 1e-9 * scale))
        slack = qp.G @ z - qp.w - qp.S @ theta
        weak = tuple(int(i) for i in np.flatnonzero(slack > -1e-9))
        out = []
        for cand in (strong, weak):
            reg = self.region(cand)
            if reg is not None and contains(reg.A, reg.b, theta[None], INSIDE_TOL)[0]:
                return [reg]
        # Rows weakly active at theta: one of them may be inactive on the region that holds it.
        if len(weak) > len(strong):
            for drop in weak:
                reg = self.region(tuple(i for i in weak if i != drop))
                if reg is not None and contains(reg.A, reg.b, theta[None], INSIDE_TOL)[0]:
                    return [reg]
        # LICQ lost: the independent support of a non-negative multiplier.
        if weak:
            grad = qp.H @ z + qp.F @ theta
            lam_w, _ = nnls(qp.G[list(weak)].T, -grad)
            basis = tuple(w for w, lw in zip(weak, lam_w, strict=True) if lw > 1e-12)
            reg = self.region(basis)
            if reg is not None and contains(reg.A, reg.b, theta[None], INSIDE_TOL)[0]:
                out.append(reg)
        return out


@dataclass
class MPQPSolution:
    """The regions of the explicit law and what the exploration did."""

    regions: list[Region]
    qp_solves: int
    fast_steps: int
    uncovered_repairs: int
    overlaps_removed: int = 0


def solve_mpqp(problem: AxisProblem, qp: CondensedQP | None = None) -> MPQPSolution:
    """Compute every critical region of the per-axis MPC problem (8).

    The solver sees ``problem.reduced_qp`` (redundant rows removed, the feasible set's edges
    among the parameter rows). ``qp`` replaces it (same parameter box and feasible set), e.g.
    to add redundant rows that make active sets degenerate.

    Returns
    -------
    MPQPSolution with the regions (adjacency in ``Region.neighbours``).

    Raises
    ------
    SynthesisError when a seed inside the feasible set yields no region.
    """
    qp = problem.reduced_qp if qp is None else qp
    data = _Data(qp, problem.box_lo, problem.box_hi)
    fa, fb, fverts = problem.feasible_set
    m = data.m
    regions: list[Region] = []
    known: set[tuple[int, ...]] = set()
    bbox = np.empty((1 << 16, 4))
    bbox_t = np.empty((4, 1 << 16))  # the same, one row per coordinate
    # every region's vertices and edges, appended (region j: v_ptr[j], v_cnt[j] rows)
    all_v, all_a, all_b = np.empty((1 << 19, 2)), np.empty((1 << 19, 2)), np.empty(1 << 19)
    v_ptr = np.zeros(1 << 16, dtype=np.int64)
    v_cnt = np.zeros(1 << 16, dtype=np.int64)
    v_used = [0]
    stats = {"qp": 0, "fast": 0, "overlaps": 0}

    # A spatial hash over the state box: each bucket lists the regions whose bounding box
    # meets it, so locating a point checks a few regions, not every region found so far.
    n_hash = 128
    h_lo = data.lo
    h_cell = (data.hi - data.lo) / n_hash
    buckets: dict[tuple[int, int], list[int]] = {}
    # regions whose bounding box spans more than WIDE_BUCKETS buckets are listed once here
    # instead (a saturated region can span most of the box: filling thousands of buckets
    # cost more than the rest of a 100-region synthesis)
    wide: list[int] = []

    def bucket(p0: float, p1: float) -> tuple[int, int]:
        i = min(max(int((p0 - h_lo[0]) / h_cell[0]), 0), n_hash - 1)
        j = min(max(int((p1 - h_lo[1]) / h_cell[1]), 0), n_hash - 1)
        return i, j

    # per region, as Python floats (a point test is a handful of products, below the cost
    # of one numpy call): the bounding box grown by INSIDE_TOL and the rows (a0, a1, b)
    py_box: list[tuple[float, float, float, float]] = []
    py_rows: list[list[tuple[float, float, float]]] = []
    py_gain: list[tuple[float, float, float]] = []  # the first input's law (F0, F1, mu)

    def locate_xy(p0: float, p1: float) -> int:
        for j in chain(buckets.get(bucket(p0, p1), ()), wide):
            x0, y0, x1, y1 = py_box[j]
            if not (x0 <= p0 <= x1 and y0 <= p1 <= y1):
                continue
            for a0, a1, b in py_rows[j]:
                if a0 * p0 + a1 * p1 > b + INSIDE_TOL:
                    break
            else:
                return j
        return -1

    def locate(p: Array) -> int:
        return locate_xy(float(p[0]), float(p[1]))

    def add(reg: Region) -> int:
        """Add a region, minus any part already covered (several active sets, one law)."""
        known.add(reg.active)
        pieces = [reg]
        lo, hi = reg.verts.min(axis=0), reg.verts.max(axis=0)
        n = len(regions)
        # column by column: numpy reduces a (n, 2) array over its short axis 1 slowly
        near = np.flatnonzero(
            (bbox_t[0, :n] < hi[0]) & (bbox_t[1, :n] < hi[1])
            & (bbox_t[2, :n] > lo[0]) & (bbox_t[3, :n] > lo[1])
        )  # fmt: skip
        if len(near):
            near = near[~_separated_from(reg, near, bbox, all_v, all_a, all_b, v_ptr, v_cnt)]
        for k in near:
            oreg = regions[k]
            other = oreg.verts
            kept = []
            for pc in pieces:
                if intersection_area(pc.verts, other) <= MIN_AREA:
                    kept.append(pc)
                    continue
                stats["overlaps"] += 1
                for verts, lab in subtract(pc.verts, other):
                    if area(verts) <= MIN_AREA:
                        continue
                    a_e, b_e = edge_halfplanes(verts)
                    labels = _relabel(verts, lab, pc)
                    kept.append(Region(pc.active, verts, a_e, b_e, labels, pc.zF, pc.zf,
                                       area(verts)))  # fmt: skip
            pieces = kept
        first = len(regions)
        for pc in pieces:
            j = len(regions)
            if j >= len(bbox):
                raise SynthesisError(f"axis {problem.axis}: more than {len(bbox)} regions")
            regions.append(pc)
            bbox[j, :2] = pc.verts.min(axis=0)
            bbox[j, 2:] = pc.verts.max(axis=0)
            bbox_t[:, j] = bbox[j]
            k0, kk = v_used[0], len(pc.verts)
            if k0 + kk > len(all_b):
                raise SynthesisError(f"axis {problem.axis}: more than {len(all_b)} region edges")
            all_v[k0 : k0 + kk], all_a[k0 : k0 + kk], all_b[k0 : k0 + kk] = pc.verts, pc.A, pc.b
            v_ptr[j], v_cnt[j] = k0, kk
            v_used[0] += kk
            bx0, by0, bx1, by1 = bbox[j].tolist()
            py_box.append((bx0 - INSIDE_TOL, by0 - INSIDE_TOL, bx1 + INSIDE_TOL, by1 + INSIDE_TOL))
            py_rows.append([(a0, a1, b) for (a0, a1), b in zip(pc.A.tolist(), pc.b.tolist(),
                                                                 strict=True)])  # fmt: skip
            py_gain.append((float(pc.zF[0, 0]), float(pc.zF[0, 1]), float(pc.zf[0])))
            (i0, j0), (i1, j1) = bucket(*py_box[j][:2]), bucket(*py_box[j][2:])
            if (i1 - i0 + 1) * (j1 - j0 + 1) > WIDE_BUCKETS:
                wide.append(j)  # checked for every point: few regions are that large
            else:
                for bi in range(i0, i1 + 1):
                    for bj in range(j0, j1 + 1):
                        buckets.setdefault((bi, bj), []).append(j)
            # every facet to step across, with its midpoint and the point just beyond it,
            # for all edges at once; facets on the box, known regions' facets (labels out
            # of range) and facets whose far side leaves the feasible set are not queued
            mids = 0.5 * (pc.verts + np.roll(pc.verts, -1, axis=0))
            outs = mids + STEP * pc.A
            inside = (fa @ outs.T <= fb[:, None] - 1e-12).all(axis=0)
            labs = pc.labels.tolist()
            for e in np.flatnonzero(inside).tolist():
                if 0 <= labs[e] < 2 * m:
                    queue.append((j, e, labs[e], mids[e], outs[e]))
        return first

    queue: deque[tuple[int, int, int, Array, Array]] = deque()

    def explore_from(theta: Array) -> None:
        stats["qp"] += 1
        cands = data.regions_at(theta)
        if not cands:
            raise SynthesisError(
                f"axis {problem.axis}: no critical region found at xi = {theta.tolist()}"
            )
        if cands[0].active not in known:
            add(cands[0])
        drain()

    def drain() -> None:
        while queue:
            j, e, lab, mid, out = queue.popleft()
            src = regions[j]
            k = locate(out)
            cand = (
                tuple(sorted(set(src.active) | {lab}))
                if lab < m
                else tuple(i for i in src.active if i != lab - m)
            )
            if k >= 0:
                src.neighbours.add(k)
                regions[k].neighbours.add(j)
                (f0, f1, mu), (g0, g1, nu) = py_gain[j], py_gain[k]
                m0, m1 = float(mid[0]), float(mid[1])
                if abs((f0 - g0) * m0 + (f1 - g1) * m1 + mu - nu) <= JUMP_TOL or cand in known:
                    continue
                # The laws on either side of the facet differ: a region thinner than the
                # step lies between them (seen at ts 0.01 s: two near-parallel rows active
                # at once, a 5e-9 m wide wedge whose law is steep, dv/dp = -4000 s^-2, so the
                # law jumped by 2.7e-5 m/s^2 across it). The facet's neighbour active set
                # gives it when it holds the facet from the far side. It is kept even below
                # MIN_AREA: without it the law jumps (seen: 4.3e-13 m^2, 8e-10 m wide,
                # |F| = 1e4 s^-2, a 7.8e-6 m/s^2 jump), and the law must be continuous.
                reg = data.region(cand, min_area=0.0)
                if reg is not None:
                    on_facet = bool((reg.A @ mid <= reg.b + INSIDE_TOL).all())
                    if on_facet and src.A[e] @ reg.verts.mean(axis=0) > src.b[e]:
                        stats["fast"] += 1
                        add(reg)
                continue
            reg = None if cand in known else data.region(cand)
            if reg is not None:
                on_facet = bool((reg.A @ mid <= reg.b + INSIDE_TOL).all())
                far_side = src.A[e] @ reg.verts.mean(axis=0) > src.b[e]
                if on_facet and far_side and (reg.A @ out <= reg.b + 10 * STEP).all():
                    stats["fast"] += 1
                    add(reg)
                    continue
            stats["qp"] += 1
            cands = data.regions_at(out)
            if not cands:
                raise SynthesisError(
                    f"axis {problem.axis}: no critical region at xi = {out.tolist()} "
                    "inside the feasible set"
                )
            reg = cands[0]
            if reg.active in known:
                continue
            add(reg)

    start = fverts.mean(axis=0)
    explore_from(start)
    repairs = 0
    steps = [STEP, STEP / 10, STEP / 100]
    pairs: dict[str, Any] | None = None
    n_paired = -1
    for _ in range(20):
        if n_paired != len(regions):  # regions are only ever appended
            pairs = _facet_pairs(regions)
            n_paired = len(regions)
        holes = uncovered_points(regions, fa, fb, m, steps[0], pairs)
        if not holes:
            break
        before = len(regions)
        for p in holes:
            if locate(p) < 0:
                repairs += 1
                if steps[0] == STEP:
                    explore_from(p)
                    continue
                # Closer probes reach into slivers where no full-dimensional region may be
                # found (below MIN_AREA, or degenerate): such a gap is left as it was.
                try:
                    explore_from(p)
                except SynthesisError:
                    queue.clear()
        if len(regions) == before:
            # Every gap point already lies in a region: the gap is a region thinner than the
            # step (seen at ts 0.01 s along the velocity bound, ~1e-6 wide), stepped over.
            # Probe closer to the facet; when even the closest step adds nothing, another
            # pass would find the same gaps.
            steps.pop(0)
            if not steps:
                break
    link_neighbours(regions, pairs if n_paired == len(regions) else None)
    return MPQPSolution(regions, stats["qp"], stats["fast"], repairs, stats["overlaps"])


def _separated_from(  # noqa: PLR0913 (the appended arrays of solve_mpqp, passed flat)
    p: Region, near: IntArray, boxes: Array, all_v: Array, all_a: Array, all_b: Array,
    v_ptr: IntArray, v_cnt: IntArray,
) -> npt.NDArray[np.bool_]:  # fmt: skip
    """Which regions ``near`` an edge of p, or one of their own edges, separates from p up
    to a strip too thin to hold an area of MIN_AREA (separating-axis test, all at once: a
    cheap filter before ``intersection_area``). boxes: (L, 4) bounding boxes; all_v, all_a,
    all_b: every region's vertices and edges, region j at rows v_ptr[j]:v_ptr[j] + v_cnt[j]."""
    bb = boxes[near]
    pmin, pmax = p.verts.min(axis=0), p.verts.max(axis=0)
    dx = np.maximum(bb[:, 2], pmax[0]) - np.minimum(bb[:, 0], pmin[0])
    dy = np.maximum(bb[:, 3], pmax[1]) - np.minimum(bb[:, 1], pmin[1])
    tol = MIN_AREA / np.maximum(np.hypot(dx, dy), 1e-300)
    nv = v_cnt[near]
    starts = np.cumsum(nv) - nv
    idx = _ranges_i(v_ptr[near], nv)
    # an edge of p with every vertex of the other on its far side
    s = np.minimum.reduceat(all_v[idx] @ p.A.T - p.b, starts, axis=0)  # (n, k)
    sep = s.max(axis=1) >= -tol
    rest = np.flatnonzero(~sep)  # usually none: the neighbours share an edge of p
    if len(rest) == 0:
        return np.asarray(sep)
    # an edge of the other with every vertex of p on its far side (reduced over axis 0:
    # see intersect_halfplanes)
    nr = nv[rest]
    idx = _ranges_i(v_ptr[near[rest]], nr)
    t = (p.verts @ all_a[idx].T).min(axis=0) - all_b[idx]
    sep[rest] = np.maximum.reduceat(t, np.cumsum(nr) - nr) >= -tol[rest]
    return np.asarray(sep)


def _relabel(verts: Array, lab: IntArray, parent: Region) -> IntArray:
    """Labels of a piece of ``parent``: its own edges keep the parent's, cut edges get -5."""
    out = np.full(len(verts), -5, dtype=np.int64)
    for e in np.flatnonzero(lab == 0):
        mid = 0.5 * (verts[e] + verts[(e + 1) % len(verts)])
        d = np.abs(parent.A @ mid - parent.b)
        out[e] = parent.labels[int(np.argmin(d))]
    return out


def _facet_pairs(regions: list[Region]) -> dict[str, Any]:
    """All edges and every pair of edges of different regions on one line (collinear within
    1e-7), facing each other and overlapping: (edge a, edge b, the overlap as an interval
    [s0, s1] of a's arc length). Vectorized over all edges: one sort groups them by line."""
    k = np.array([len(r.verts) for r in regions])
    owner = np.repeat(np.arange(len(regions)), k)
    p0 = np.vstack([r.verts for r in regions])
    p1 = np.vstack([np.roll(r.verts, -1, axis=0) for r in regions])
    nrm = np.vstack([r.A for r in regions])
    off = np.concatenate([r.b for r in regions])
    ang = np.arctan2(nrm[:, 1], nrm[:, 0])
    canon_ang = np.mod(ang, np.pi)
    sign = np.where(np.abs(np.mod(ang, 2 * np.pi) - canon_ang) < 1e-9, 1.0, -1.0)
    canon_off = off * sign
    order = np.lexsort((canon_off, np.round(canon_ang, 7)))
    # a new line where consecutive edges (in that order) differ by 1e-7 in angle or offset
    brk = np.ones(len(order), dtype=bool)
    brk[1:] = (np.abs(np.diff(canon_ang[order])) >= 1e-7) | (
        np.abs(np.diff(canon_off[order])) >= 1e-7
    )
    gid = np.cumsum(brk) - 1
    g_start = np.flatnonzero(brk)
    g_size = np.diff(np.append(g_start, len(order)))
    size = g_size[gid]  # per sorted position
    # every ordered pair (a, b) within a line: position i with each of its line's positions
    a_pos = np.repeat(np.arange(len(order)), size)
    b_pos = _ranges_i(g_start[gid], size)
    a, b = order[a_pos], order[b_pos]
    ok = (owner[a] != owner[b]) & (np.einsum("ij,ij->i", nrm[a], nrm[b]) <= -0.999)
    a, b = a[ok], b[ok]
    d = p1 - p0
    length = np.hypot(d[:, 0], d[:, 1])
    u = d / np.maximum(length, 1e-300)[:, None]
    t0 = np.einsum("ij,ij->i", p0[b] - p0[a], u[a])
    t1 = np.einsum("ij,ij->i", p1[b] - p0[a], u[a])
    s0, s1 = np.minimum(t0, t1), np.maximum(t0, t1)
    ok = (s1 > 1e-9) & (s0 < length[a] - 1e-9)
    a, b, s0, s1 = a[ok], b[ok], np.maximum(s0[ok], 0.0), np.minimum(s1[ok], length[a[ok]])
    return {"owner": owner, "p0": p0, "mid": 0.5 * (p0 + p1), "nrm": nrm, "length": length,
            "u": u, "a": a, "b": b, "s0": s0, "s1": s1}  # fmt: skip


def _ranges_i(start: IntArray, count: IntArray) -> IntArray:
    """The concatenation of arange(start[i], start[i] + count[i]) over i."""
    begins = np.cumsum(count) - count
    return np.asarray(np.arange(int(count.sum())) - np.repeat(begins - start, count))


def link_neighbours(regions: list[Region], pairs: dict[str, Any] | None = None) -> None:
    """Set ``Region.neighbours`` from shared edges (collinear, opposite, overlapping)."""
    for r in regions:
        r.neighbours = set()
    if not regions:
        return
    fp = _facet_pairs(regions) if pairs is None else pairs
    owner = fp["owner"]
    for i, j in zip(owner[fp["a"]].tolist(), owner[fp["b"]].tolist(), strict=True):
        regions[i].neighbours.add(j)


def uncovered_points(
    regions: list[Region], fa: Array, fb: Array, m: int, step: float = STEP,
    pairs: dict[str, Any] | None = None,
) -> list[Array]:  # fmt: skip
    """Points just across interior facets that no neighbour's facet covers.

    For every edge of every region that is not on the boundary of the feasible set, the union
    of the collinear, opposite edges of its neighbours must cover it; a gap means a region was
    missed. Returns one point per gap (the first along the edge), a small step across it.
    ``pairs``: ``_facet_pairs(regions)`` when already computed.
    """
    if not regions:
        return []
    fp = _facet_pairs(regions) if pairs is None else pairs
    p0, nrm, length, u = fp["p0"], fp["nrm"], fp["length"], fp["u"]
    mid = fp["mid"]
    interior = (fa @ (mid + step * nrm).T <= fb[:, None] - 1e-12).all(axis=0)
    interior &= length >= 1e-9
    a, s0, s1 = fp["a"], fp["s0"], fp["s1"]
    # the covering intervals of each edge sorted by start; the reach before each interval is
    # the running maximum of the ends before it within the same edge (offset per edge so one
    # accumulate does every edge)
    o = np.lexsort((s0, a))
    a, s0, s1 = a[o], s0[o], s1[o]
    first = np.ones(len(a), dtype=bool)
    first[1:] = a[1:] != a[:-1]
    big = float(length.max()) + 1.0
    reach = np.maximum.accumulate(s1 + a * big) - a * big
    before = np.empty(len(a))
    before[1:] = reach[:-1]
    before[first] = 0.0
    gap = s0 > before + 1e-8
    holes_at: dict[int, tuple[float, float]] = {}
    for i in np.flatnonzero(gap & interior[a]).tolist():
        holes_at.setdefault(int(a[i]), (float(before[i]), float(s0[i])))
    last = np.append(np.flatnonzero(first)[1:], len(a)) - 1
    for e, t in zip(a[last].tolist(), reach[last].tolist(), strict=True):
        if interior[e] and t < length[e] - 1e-8:
            holes_at.setdefault(e, (t, float(length[e])))
    covered = np.zeros(len(length), dtype=bool)
    covered[a] = True
    for e in np.flatnonzero(interior & ~covered).tolist():
        holes_at[e] = (0.0, float(length[e]))
    return [p0[e] + 0.5 * (t + g) * u[e] + step * nrm[e] for e, (t, g) in sorted(holes_at.items())]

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
falls in a gap.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.linalg import cho_factor, cho_solve
from scipy.optimize import nnls

from station.control.mpc import AxisProblem, CondensedQP
from station.control.online import ParametricQP
from station.control.polygon import (
    area,
    contains,
    edge_halfplanes,
    intersect_halfplanes,
    intersection_area,
    normalize_rows,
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

    def region(self, active: tuple[int, ...]) -> Region | None:
        """The critical region of an active set, or None (LICQ fails, empty or flat)."""
        qp, m = self.qp, self.m
        w_idx = np.array(active, dtype=np.int64)
        st = self.ST
        if len(w_idx):
            mww = self.M[np.ix_(w_idx, w_idx)]
            # numpy's Cholesky and solve: scipy's wrappers cost more than these tiny systems
            try:
                chol = np.linalg.cholesky(mww)
            except np.linalg.LinAlgError:
                return None
            d = np.abs(np.diag(chol))
            if d.min() < LICQ_TOL * d.max():
                return None
            rhs = np.column_stack([qp.w[w_idx], st[w_idx]])
            lam = -np.linalg.solve(mww, rhs)  # lambda(xi) = lam[:, 1:] xi + lam[:, 0]
            mw = self.M[:, w_idx]
            sl_lin = -st - mw @ lam[:, 1:]
            sl_c = -qp.w - mw @ lam[:, 0]
            zF = -(self.HinvF + self.HinvGt[:, w_idx] @ lam[:, 1:])
            zf = -(self.HinvGt[:, w_idx] @ lam[:, 0])
        else:
            lam = np.empty((0, 3))
            sl_lin, sl_c = -st, -qp.w.copy()
            zF, zf = -self.HinvF, np.zeros(qp.H.shape[0])
        mask = np.ones(m, dtype=bool)
        mask[w_idx] = False
        inactive = np.flatnonzero(mask)
        rows = np.vstack([sl_lin[inactive], -lam[:, 1:], qp.D])
        rhs = np.concatenate([-sl_c[inactive], lam[:, 0], qp.d])
        labels = np.concatenate([inactive, m + w_idx, 2 * m + np.arange(len(qp.d))])
        a_u, b_u, keep, feasible = normalize_rows(rows, rhs)
        if not feasible:
            return None
        lab_k = labels[keep]
        verts, elab = intersect_halfplanes(a_u, b_u, self.lo, self.hi, lab_k)
        ar = area(verts)
        if ar <= MIN_AREA:
            return None
        # Each edge's half-plane is the row that made it, not the line through its two
        # vertices: a row that cuts next to a vertex leaves an edge of ~1e-12 whose direction
        # is rounding noise. (Labels are increasing, so a row is found by bisection.)
        a_e, b_e = edge_halfplanes(verts)
        row = np.flatnonzero(elab >= 0)
        at = np.searchsorted(lab_k, elab[row])
        a_e[row], b_e[row] = a_u[at], b_u[at]
        return Region(active, verts, a_e, b_e, elab, zF, zf, ar)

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
    stats = {"qp": 0, "fast": 0, "overlaps": 0}

    # A spatial hash over the state box: each bucket lists the regions whose bounding box
    # meets it, so locating a point checks a few regions, not every region found so far.
    n_hash = 64
    h_lo = data.lo
    h_cell = (data.hi - data.lo) / n_hash
    buckets: dict[tuple[int, int], list[int]] = {}

    def bucket(p0: float, p1: float) -> tuple[int, int]:
        i = min(max(int((p0 - h_lo[0]) / h_cell[0]), 0), n_hash - 1)
        j = min(max(int((p1 - h_lo[1]) / h_cell[1]), 0), n_hash - 1)
        return i, j

    def locate(p: Array) -> int:
        p0, p1 = float(p[0]), float(p[1])
        for j in buckets.get(bucket(p0, p1), ()):
            b = bbox[j]
            if not (b[0] - INSIDE_TOL <= p0 <= b[2] + INSIDE_TOL):
                continue
            if not (b[1] - INSIDE_TOL <= p1 <= b[3] + INSIDE_TOL):
                continue
            r = regions[j]
            if (r.A @ p <= r.b + INSIDE_TOL).all():
                return j
        return -1

    def add(reg: Region) -> int:
        """Add a region, minus any part already covered (several active sets, one law)."""
        known.add(reg.active)
        pieces = [reg]
        lo, hi = reg.verts.min(axis=0), reg.verts.max(axis=0)
        bb = bbox[: len(regions)]
        near = np.flatnonzero(np.all(bb[:, :2] < hi, axis=1) & np.all(bb[:, 2:] > lo, axis=1))
        if len(near) and len(pieces) == 1:
            near = near[~_separated_from(reg, [regions[k] for k in near], bb[near])]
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
            (i0, j0), (i1, j1) = (
                bucket(*(bbox[j, :2] - INSIDE_TOL)),
                bucket(*(bbox[j, 2:] + INSIDE_TOL)),
            )
            for bi in range(i0, i1 + 1):
                for bj in range(j0, j1 + 1):
                    buckets.setdefault((bi, bj), []).append(j)
            for e in range(len(pc.b)):
                queue.append((j, e))
        return first

    def inside_feasible(p: Array) -> bool:
        return bool((fa @ p <= fb - 1e-12).all())

    queue: deque[tuple[int, int]] = deque()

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
            j, e = queue.popleft()
            src = regions[j]
            lab = int(src.labels[e])
            if lab < 0 or lab >= 2 * m:
                continue  # the state box (boundary of the feasible set) or a known region
            p0, p1 = src.verts[e], src.verts[(e + 1) % len(src.verts)]
            mid = 0.5 * (p0 + p1)
            out = mid + STEP * src.A[e]
            if not inside_feasible(out):
                continue
            k = locate(out)
            if k >= 0:
                src.neighbours.add(k)
                regions[k].neighbours.add(j)
                continue
            cand = (
                tuple(sorted(set(src.active) | {lab}))
                if lab < m
                else tuple(i for i in src.active if i != lab - m)
            )
            reg = None if cand in known else data.region(cand)
            if reg is not None:
                on_facet = contains(reg.A, reg.b, mid[None], INSIDE_TOL)[0]
                far_side = src.A[e] @ reg.verts.mean(axis=0) > src.b[e]
                if on_facet and far_side and contains(reg.A, reg.b, out[None], 10 * STEP)[0]:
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
    for _ in range(20):
        holes = uncovered_points(regions, fa, fb, m, steps[0])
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
    link_neighbours(regions)
    return MPQPSolution(regions, stats["qp"], stats["fast"], repairs, stats["overlaps"])


def _separated_from(p: Region, others: list[Region], boxes: Array) -> npt.NDArray[np.bool_]:
    """Which of ``others`` an edge of p, or one of their own edges, separates from p up to a
    strip too thin to hold an area of MIN_AREA (separating-axis test, all at once: a cheap
    filter before ``intersection_area``). boxes: (n, 4) their bounding boxes."""
    lo = np.minimum(boxes[:, :2], p.verts.min(axis=0))
    hi = np.maximum(boxes[:, 2:], p.verts.max(axis=0))
    tol = MIN_AREA / np.maximum(np.hypot(*(hi - lo).T), 1e-300)
    nv = np.array([len(o.verts) for o in others])
    starts = np.concatenate([[0], np.cumsum(nv)[:-1]])
    verts = np.vstack([o.verts for o in others])
    # an edge of p with every vertex of the other on its far side
    s = np.minimum.reduceat(verts @ p.A.T - p.b, starts, axis=0)  # (n, k)
    sep = s.max(axis=1) >= -tol
    # an edge of the other with every vertex of p on its far side
    rows = np.vstack([o.A for o in others])
    rhs = np.concatenate([o.b for o in others])
    t = (rows @ p.verts.T - rhs[:, None]).min(axis=1)
    return np.asarray(sep | (np.maximum.reduceat(t, starts) >= -tol))


def _relabel(verts: Array, lab: IntArray, parent: Region) -> IntArray:
    """Labels of a piece of ``parent``: its own edges keep the parent's, cut edges get -5."""
    out = np.full(len(verts), -5, dtype=np.int64)
    for e in np.flatnonzero(lab == 0):
        mid = 0.5 * (verts[e] + verts[(e + 1) % len(verts)])
        d = np.abs(parent.A @ mid - parent.b)
        out[e] = parent.labels[int(np.argmin(d))]
    return out


def _edge_groups(regions: list[Region]) -> tuple[list[tuple[Any, ...]], list[list[int]]]:
    """All edges, grouped by the line they lie on (collinear within 1e-7)."""
    edges = []
    for j, r in enumerate(regions):
        k = len(r.verts)
        for e in range(k):
            edges.append((j, e, r.verts[e], r.verts[(e + 1) % k], r.A[e], r.b[e]))
    normals = np.array([x[4] for x in edges])
    offs = np.array([x[5] for x in edges])
    ang = np.arctan2(normals[:, 1], normals[:, 0])
    canon_ang = np.mod(ang, np.pi)
    sign = np.where(np.abs(np.mod(ang, 2 * np.pi) - canon_ang) < 1e-9, 1.0, -1.0)
    canon_off = offs * sign
    order = np.lexsort((canon_off, np.round(canon_ang, 7)))
    groups: list[list[int]] = []
    cur: list[int] = []
    for idx in order:
        if cur:
            prev = cur[-1]
            same = (
                abs(canon_ang[idx] - canon_ang[prev]) < 1e-7
                and abs(canon_off[idx] - canon_off[prev]) < 1e-7
            )
            if not same:
                groups.append(cur)
                cur = []
        cur.append(int(idx))
    if cur:
        groups.append(cur)
    return edges, groups


def _overlaps(
    edges: list[tuple[Any, ...]], a_i: int, grp: list[int]
) -> list[tuple[int, float, float]]:
    """Neighbours of edge a_i along its line: (region, start, end) in its own arc length."""
    j, _, p0, p1, n, _ = edges[a_i]
    d = p1 - p0
    length = float(np.hypot(*d))
    u = d / max(length, 1e-300)
    out = []
    for b_i in grp:
        jj, _, q0, q1, nn, _ = edges[b_i]
        if jj == j or n @ nn > -0.999:
            continue
        s0, s1 = sorted(((q0 - p0) @ u, (q1 - p0) @ u))
        if s1 > 1e-9 and s0 < length - 1e-9:
            out.append((jj, max(s0, 0.0), min(s1, length)))
    return out


def link_neighbours(regions: list[Region]) -> None:
    """Set ``Region.neighbours`` from shared edges (collinear, opposite, overlapping)."""
    for r in regions:
        r.neighbours = set()
    if not regions:
        return
    edges, groups = _edge_groups(regions)
    for grp in groups:
        for a_i in grp:
            for jj, _, _ in _overlaps(edges, a_i, grp):
                regions[edges[a_i][0]].neighbours.add(jj)


def uncovered_points(
    regions: list[Region], fa: Array, fb: Array, m: int, step: float = STEP
) -> list[Array]:
    """Points just across interior facets that no neighbour's facet covers.

    For every edge of every region that is not on the boundary of the feasible set, the union
    of the collinear, opposite edges of its neighbours must cover it; a gap means a region was
    missed. Returns one point per gap, a small step across the facet.
    """
    if not regions:
        return []
    edges, groups = _edge_groups(regions)
    holes: list[Array] = []
    for grp in groups:
        for a_i in grp:
            _, _, p0, p1, n, _ = edges[a_i]
            mid = 0.5 * (p0 + p1)
            if not np.all(fa @ (mid + step * n) <= fb - 1e-12):
                continue
            length = float(np.hypot(*(p1 - p0)))
            if length < 1e-9:
                continue
            u = (p1 - p0) / length
            cover = sorted((s0, s1) for _, s0, s1 in _overlaps(edges, a_i, grp))
            t = 0.0
            for s0, s1 in cover:
                if s0 > t + 1e-8:
                    break
                t = max(t, s1)
            if t < length - 1e-8:
                gap_end = min([s0 for s0, _ in cover if s0 > t + 1e-8] + [length])
                holes.append(p0 + 0.5 * (t + gap_end) * u + step * n)
    return holes

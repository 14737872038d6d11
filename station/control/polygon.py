"""Convex polygons in the plane: the 2-D geometry behind the explicit laws.

In a 2-D parameter space a critical region is a convex polygon, so its non-redundant facets,
vertices and area follow from clipping rather than from one LP per constraint row (spec
section 9). Pure numpy.

A polygon is a (k, 2) array of vertices in counter-clockwise order; edge i joins vertex i to
vertex i + 1 (mod k). Half-planes are rows ``a . x <= b``.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

#: a vertex farther than this outside a half-plane counts as violating it (units of the state)
CLIP_TOL = 1e-11


def normalize_rows(
    a: Array, b: Array, zero_tol: float = 1e-12
) -> tuple[Array, Array, IntArray, bool]:
    """Scale each half-plane ``a . x <= b`` to a unit normal.

    Parameters
    ----------
    a : (m, 2) normals.  b : (m,) offsets.

    Returns
    -------
    a_unit : (m', 2), b_unit : (m',), keep : (m',) indices of the kept rows, feasible : bool
        Rows with a zero normal are dropped; ``feasible`` is False when one of them reads
        ``0 <= b`` with b < 0 (the set is empty).
    """
    norm = np.hypot(a[:, 0], a[:, 1])
    zero = norm <= zero_tol
    feasible = bool(np.all(b[zero] >= -1e-9))
    keep = np.flatnonzero(~zero)
    return a[keep] / norm[keep, None], b[keep] / norm[keep], keep, feasible


def clip(verts: Array, labels: IntArray, a: Array, b: float, label: int) -> tuple[Array, IntArray]:
    """Clip a convex polygon by one half-plane ``a . x <= b`` (Sutherland-Hodgman).

    ``labels[i]`` names the constraint that generated edge i; the new edge gets ``label``.
    Returns an empty (0, 2) polygon when nothing is left. Plain Python floats: polygons here
    have a handful of vertices, where numpy's per-call cost exceeds the arithmetic.
    """
    vl, ll = _clip_lists(verts.tolist(), labels.tolist(), float(a[0]), float(a[1]), float(b), label)
    if not vl:
        return np.empty((0, 2)), np.empty(0, dtype=np.int64)
    return np.array(vl), np.array(ll, dtype=np.int64)


def intersect_halfplanes(
    a: Array, b: Array, box_lo: Array, box_hi: Array, labels: IntArray | None = None
) -> tuple[Array, IntArray]:
    """Intersection of half-planes inside a bounding box, redundant rows never touched.

    Repeatedly clips by the most violated row, so the work is proportional to the number of
    facets of the answer, not to the number of rows: one matrix product per cut.

    Parameters
    ----------
    a : (m, 2) unit normals.  b : (m,) offsets.  box_lo, box_hi : (2,) bounding box.
    labels : (m,) a label per row (default: the row index). Box edges get labels -1..-4.

    Returns
    -------
    verts : (k, 2) counter-clockwise vertices, or (0, 2) when the set is empty or flat.
    edge_labels : (k,) the label of the row that generated each edge.
    """
    (x0, y0), (x1, y1) = (
        np.asarray(box_lo, dtype=float).tolist(),
        np.asarray(box_hi, dtype=float).tolist(),
    )
    vl = [[x0, y0], [x1, y0], [x1, y1], [x0, y1]]
    ll = [-1, -2, -3, -4]
    m = len(b)
    # The polygon is kept as Python lists between cuts (a handful of vertices): numpy only
    # for the one product that finds the most violated row. A row that was cut by holds
    # within rounding afterwards (~1e-16 << CLIP_TOL), so it is not picked again; the cap
    # on cuts only guards against a loop on degenerate input.
    # (k, m) products reduced over the vertices, axis 0: numpy reduces a short trailing
    # axis (axis=1 of (m, k)) several times slower than this for m ~ 100
    a_t = np.ascontiguousarray(a.T)
    for _ in range(m + 4):
        if m == 0:
            break
        viol = (np.array(vl) @ a_t).max(axis=0) - b
        i = int(viol.argmax())
        if viol[i] <= CLIP_TOL:
            break
        a0, a1 = float(a[i, 0]), float(a[i, 1])
        vl, ll = _clip_lists(vl, ll, a0, a1, float(b[i]), i if labels is None else int(labels[i]))
        if not vl:
            return np.empty((0, 2)), np.empty(0, dtype=np.int64)
    return np.array(vl), np.array(ll, dtype=np.int64)


def _clip_lists(
    vl: list[list[float]], ll: list[int], a0: float, a1: float, bb: float, label: int
) -> tuple[list[list[float]], list[int]]:
    """``clip`` on a polygon held as lists of [x, y] and labels; ([], []) when nothing is left."""
    s = [a0 * x + a1 * y - bb for x, y in vl]
    if max(s) <= CLIP_TOL:
        return vl, ll
    if min(s) > CLIP_TOL:
        return [], []
    out_v: list[list[float]] = []
    out_l: list[int] = []
    k = len(vl)
    for i in range(k):
        j = i + 1 if i + 1 < k else 0
        si, sj = s[i], s[j]
        if si <= CLIP_TOL:
            out_v.append(vl[i])
            out_l.append(ll[i])
            if sj > CLIP_TOL:
                t = si / (si - sj)
                (xi, yi), (xj, yj) = vl[i], vl[j]
                out_v.append([xi + t * (xj - xi), yi + t * (yj - yi)])
                out_l.append(label)
        elif sj <= CLIP_TOL:
            t = si / (si - sj)
            (xi, yi), (xj, yj) = vl[i], vl[j]
            out_v.append([xi + t * (xj - xi), yi + t * (yj - yi)])
            out_l.append(ll[i])
    # Drop vertices that coincide (a cut through a vertex) so that every edge has length.
    n = len(out_v)
    keep_v: list[list[float]] = []
    keep_l: list[int] = []
    for i in range(n):
        (xa, ya), (xb, yb) = out_v[i], out_v[i + 1 if i + 1 < n else 0]
        if math.hypot(xb - xa, yb - ya) > 1e-13:
            keep_v.append(out_v[i])
            keep_l.append(out_l[i])
    if len(keep_v) < 3:
        return [], []
    return keep_v, keep_l


def convex_hull(points: Array) -> Array:
    """Counter-clockwise convex hull (k, 2) of points (n, 2), collinear points left out.

    Andrew's monotone chain in numpy-free Python over sorted points: O(n log n).
    """
    pts = sorted(map(tuple, np.asarray(points, dtype=float).tolist()))
    if len(pts) <= 2:
        return np.array(pts, dtype=float).reshape(-1, 2)

    def half(seq: list[tuple[float, float]]) -> list[tuple[float, float]]:
        out: list[tuple[float, float]] = []
        for p in seq:
            while len(out) >= 2:
                (ox, oy), (ax, ay) = out[-2], out[-1]
                if (ax - ox) * (p[1] - oy) - (ay - oy) * (p[0] - ox) > 0.0:
                    break
                out.pop()
            out.append(p)
        return out

    lower, upper = half(pts), half(pts[::-1])
    hull = np.array(lower[:-1] + upper[:-1], dtype=float)
    # vertices that coincide to rounding would give edges of no length (and no normal)
    d = np.hypot(*(np.roll(hull, -1, axis=0) - hull).T)
    return np.asarray(hull[d > 1e-13], dtype=float)


def minkowski_segment(verts: Array, d0: Array, d1: Array) -> Array:
    """The convex polygon (k, 2) ⊕ the segment [d0, d1]: the hull of both shifted copies."""
    return convex_hull(np.vstack([verts + d0, verts + d1]))


def area(verts: Array) -> float:
    """Area of a polygon with counter-clockwise vertices (k, 2)."""
    if len(verts) < 3:
        return 0.0
    x, y = verts[:, 0], verts[:, 1]
    # shoelace over consecutive pairs plus the closing one (np.roll costs more than this)
    inner = float(np.dot(x[:-1], y[1:]) - np.dot(y[:-1], x[1:]))
    return 0.5 * (inner + float(x[-1] * y[0] - y[-1] * x[0]))


def edge_halfplanes(verts: Array) -> tuple[Array, Array]:
    """The half-planes (unit normals) of a counter-clockwise polygon's edges: (k, 2), (k,)."""
    d = np.empty_like(verts)
    d[:-1] = verts[1:] - verts[:-1]
    d[-1] = verts[0] - verts[-1]
    n = np.column_stack([d[:, 1], -d[:, 0]])
    n /= np.hypot(n[:, 0], n[:, 1])[:, None]
    return n, np.einsum("ij,ij->i", n, verts)


def contains(a: Array, b: Array, points: Array, tol: float = 1e-9) -> npt.NDArray[np.bool_]:
    """Which of points (n, 2) satisfy every row of ``a x <= b + tol``."""
    return np.asarray(np.all(points @ a.T <= b + tol, axis=1), dtype=bool)


def intersection_area(p: Array, q: Array) -> float:
    """Area of the intersection of two convex polygons (counter-clockwise vertices)."""
    if len(p) < 3 or len(q) < 3:
        return 0.0
    n, c = edge_halfplanes(q)
    v, lab = p, np.zeros(len(p), dtype=np.int64)
    for i in range(len(c)):
        v, lab = clip(v, lab, n[i], c[i], 0)
        if len(v) == 0:
            return 0.0
    return area(v)


def subtract(p: Array, q: Array) -> list[tuple[Array, IntArray]]:
    """Convex pieces of p minus q (both convex, counter-clockwise).

    Piece k lies beyond edge k of q and inside edges 0..k-1 of q; the edges of p keep label
    0 and the edges cut by q get label 1. Pieces that are flat or empty are left out.
    """
    n, c = edge_halfplanes(q)
    out = []
    rest, rest_lab = p, np.zeros(len(p), dtype=np.int64)
    for k in range(len(c)):
        piece, lab = clip(rest, rest_lab, -n[k], -c[k], 1)
        if len(piece) >= 3 and area(piece) > 0.0:
            out.append((piece, lab))
        rest, rest_lab = clip(rest, rest_lab, n[k], c[k], 1)
        if len(rest) == 0:
            break
    return out

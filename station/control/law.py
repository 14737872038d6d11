"""The explicit law as a value: regions, affine first-input laws, point location, storage.

Pure numpy. Storage is sized by the number of regions:

* regions are ragged: region l has the half-planes ``hs[hs_ptr[l]:hs_ptr[l+1]]`` (only its
  own edges, no padding to the largest region);
* the distinct first-input laws are stored once (``gain``) and indexed (``gain_idx``): many
  regions share one law (the saturated ones, u = u_max or u_min, at every horizon);
* regions with the same law whose union is convex are merged into that union
  (``merge_regions``, as MPT's simplification): u is unchanged everywhere, fewer regions
  are stored and located;
* point location uses a uniform grid over the state box whose resolution follows the number
  of regions (``CELLS_PER_REGION``): a cell covered by one region answers at once, a cell
  that touches none answers -1, the others list the regions that touch them (ragged).

A whole batch of states is located with a few numpy calls; one state (``evaluate_one``) is
located in plain Python on lists made once per law, because each numpy call costs about a
microsecond and a single state needs only a handful of float operations.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

import numpy as np
import numpy.typing as npt

from station.control.polygon import area, convex_hull, edge_halfplanes
from station.errors import SynthesisError

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int32]
#: region indices of the location grid: int16 below 32k regions, else int32
Index = npt.NDArray[np.signedinteger[Any]]

FORMAT_VERSION = 3
#: a state within this distance of a region (m, m/s) belongs to it: regions are closed sets
LOCATE_TOL = 1e-9
#: grid cells per stored region: about 2 bytes per cell, so ~48 bytes per region (16 cells:
#: 0.37 us per state in a batch of 3,000, 32 cells: 0.27 us, on the paper x law at Np = 100)
CELLS_PER_REGION = 24
#: two first-input laws [F0, F1, mu] are the same law when they differ by less than this
#: (relative to 1 + |value|): laws of different active sets that are equal in exact
#: arithmetic differ by rounding, ~1e-13; a difference of 1e-10 moves u by < 1e-9 m/s^2 in
#: the state box, far below the online QP's tolerance (1e-6)
GAIN_TOL = 1e-10
#: a union of two convex regions is convex when its hull's area exceeds their areas' sum by
#: at most this (relative); the hull must also have no edge shorter than MIN_EDGE, whose
#: normal would be rounding noise
UNION_RTOL = 1e-10
MIN_EDGE = 1e-9
#: at most this many states are evaluated one by one in Python (``evaluate_one``) by
#: ``evaluate``; above it the vectorized path is faster
SCALAR_BATCH = 8


def distinct_gains(gains: Array) -> tuple[Array, npt.NDArray[np.int64]]:
    """The distinct laws among gains (L, 3) (equal within ``GAIN_TOL``) and each one's index.

    Returns
    -------
    unique : (G, 3), the first of each group.  index : (L,) into unique.
    """
    gains = np.asarray(gains, dtype=float)
    scale = GAIN_TOL * (1.0 + np.abs(gains))
    index = np.full(len(gains), -1, dtype=np.int64)
    reps: list[int] = []
    order = np.lexsort(gains.T[::-1])
    for i in order:
        # sorted, so an equal law is among the last few representatives
        for r in reversed(reps[-8:]):
            if np.all(np.abs(gains[r] - gains[i]) <= np.maximum(scale[r], scale[i])):
                index[i] = index[r]
                break
        else:
            index[i] = len(reps)
            reps.append(int(i))
    # renumber by first appearance so that the stored order follows the regions
    first: dict[int, int] = {}
    for i in range(len(gains)):
        first.setdefault(int(index[i]), len(first))
    index = np.array([first[int(k)] for k in index], dtype=np.int64)
    unique = np.empty((len(first), 3))
    seen = np.zeros(len(first), dtype=bool)
    for i in range(len(gains)):
        if not seen[index[i]]:
            unique[index[i]] = gains[i]
            seen[index[i]] = True
    return unique, index


def merge_regions(
    polygons: Sequence[Array], gain_index: Sequence[int], neighbours: Sequence[set[int]]
) -> tuple[list[Array], list[int], list[set[int]]]:
    """Greedy merging of adjacent regions with the same law whose union is convex.

    Parameters
    ----------
    polygons : L (k, 2) counter-clockwise vertices.  gain_index : (L,) law of each region.
    neighbours : L sets of adjacent regions (shared edges).

    Returns
    -------
    merged polygons, the law index of each, and their adjacency. The union of the merged
    polygons is the union of the input ones, and every point keeps its law (merges only join
    regions of one law).

    Two convex polygons on either side of a shared edge have a convex union exactly when
    each lies inside every edge of the other except the shared one (their union is then the
    intersection of those half-planes); that test is a few products, and the hull is built
    only for the pairs that pass (and checked: its area must be the sum of the two).
    """
    polys = [np.asarray(p, dtype=float) for p in polygons]
    if not polys:
        return [], [], []
    planes = _edge_halfplanes_all(polys)
    alive = [True] * len(polys)
    areas = [area(p) for p in polys]
    nb = [set(s) for s in neighbours]
    # the convexity test of every adjacent pair of one law, on the polygons as given, all at
    # once; pairs with a polygon changed by a merge are tested again one by one
    first_test = _inside_but_one_pairs(polys, planes, nb, gain_index)
    changed = [False] * len(polys)
    queue = list(range(len(polys)))
    while queue:
        i = queue.pop()
        if not alive[i]:
            continue
        for j in sorted(nb[i]):
            if j == i or not alive[j] or gain_index[j] != gain_index[i]:
                continue
            known = None if changed[i] or changed[j] else first_test.get((min(i, j), max(i, j)))
            if known is None:
                known = _inside_but_one(polys[j], *planes[i]) and _inside_but_one(
                    polys[i], *planes[j]
                )
            if not known:
                continue
            hull = convex_hull(np.vstack([polys[i], polys[j]]))
            if len(hull) < 3:
                continue
            a_sum = areas[i] + areas[j]
            a_hull = area(hull)
            if a_hull - a_sum > UNION_RTOL * a_sum + 1e-15:
                continue
            edge = np.hypot(*(np.roll(hull, -1, axis=0) - hull).T)
            if edge.min() < MIN_EDGE:
                continue
            polys[i], areas[i], planes[i] = hull, a_hull, edge_halfplanes(hull)
            changed[i] = True
            alive[j] = False
            nb[i] |= nb[j]
            nb[i].discard(i)
            nb[i].discard(j)
            for k in nb[j]:
                nb[k].discard(j)
                if k != i:
                    nb[k].add(i)
            queue.append(i)
            break
    keep = [i for i in range(len(polys)) if alive[i]]
    new_index = {old: new for new, old in enumerate(keep)}
    adj = [{new_index[k] for k in nb[i]} for i in keep]
    return [polys[i] for i in keep], [int(gain_index[i]) for i in keep], adj


def _edge_halfplanes_all(polys: Sequence[Array]) -> list[tuple[Array, Array]]:
    """``edge_halfplanes`` of every polygon, computed on the stacked vertices at once."""
    k = np.array([len(p) for p in polys])
    start = np.cumsum(k) - k
    v = np.vstack(polys)
    nxt = np.arange(len(v)) + 1
    nxt[start + k - 1] = start  # each polygon's last vertex joins its first
    d = v[nxt] - v
    n = np.column_stack([d[:, 1], -d[:, 0]])
    n /= np.hypot(n[:, 0], n[:, 1])[:, None]
    off = n[:, 0] * v[:, 0] + n[:, 1] * v[:, 1]
    return [(n[s : s + c], off[s : s + c]) for s, c in zip(start.tolist(), k.tolist(), strict=True)]


def _inside_but_one_pairs(
    polys: Sequence[Array],
    planes: Sequence[tuple[Array, Array]],
    nb: Sequence[set[int]],
    gain_index: Sequence[int],
) -> dict[tuple[int, int], bool]:
    """``_inside_but_one`` both ways for every adjacent pair (i < j) of one law, vectorized:
    every (vertex of q, edge of p) product in one array, reduced per edge and per pair."""
    gi = np.asarray(gain_index)
    pairs = np.array(
        [(i, j) for i in range(len(polys)) for j in nb[i] if i < j and gi[i] == gi[j]],
        dtype=np.int64,
    ).reshape(-1, 2)
    if len(pairs) == 0:
        return {}
    k = np.array([len(p) for p in polys], dtype=np.int64)
    start = np.cumsum(k) - k
    verts = np.vstack(polys)
    a_all = np.vstack([a for a, _ in planes])
    b_all = np.concatenate([b for _, b in planes])
    # tests t: polygon q = qs[t] against the edges of p = ps[t], both ways round
    qs = np.concatenate([pairs[:, 1], pairs[:, 0]])
    ps = np.concatenate([pairs[:, 0], pairs[:, 1]])
    n_t = len(qs)
    # groups: (test, edge of p); each holds the vertices of q
    g_test = np.repeat(np.arange(n_t), k[ps])
    g_edge = _ranges(start[ps], k[ps])
    g_cnt = k[qs][g_test]
    c_group = np.repeat(np.arange(len(g_test)), g_cnt)
    c_vert = _ranges(start[qs][g_test], g_cnt)
    e = g_edge[c_group]
    sv = verts[c_vert, 0] * a_all[e, 0] + verts[c_vert, 1] * a_all[e, 1] - b_all[e]
    g_start = np.cumsum(g_cnt) - g_cnt
    out = np.maximum.reduceat(sv, g_start) > MIN_EDGE
    beyond_ok = np.minimum.reduceat(sv, g_start) >= -MIN_EDGE
    t_start = np.cumsum(k[ps]) - k[ps]
    n_out = np.add.reduceat(out.astype(np.int64), t_start)
    ok_out = np.minimum.reduceat((~out | beyond_ok).astype(np.int64), t_start) > 0
    ok = (n_out == 0) | ((n_out == 1) & ok_out)
    both = ok[: len(pairs)] & ok[len(pairs) :]
    return {(int(i), int(j)): bool(v) for (i, j), v in zip(pairs.tolist(), both, strict=True)}


def _inside_but_one(q: Array, a: Array, b: Array) -> bool:
    """q (n, 2) lies inside every half-plane a x <= b but at most one, which it lies beyond."""
    s = q @ a.T - b  # (n, k)
    out = s.max(axis=0) > MIN_EDGE
    if not out.any():
        return True
    return bool(out.sum() == 1 and s[:, out].min() >= -MIN_EDGE)


@dataclass(frozen=True, eq=False)
class ExplicitLaw:
    """A piecewise-affine law v0(xi) = F_l xi + mu_l on regions R_l = {xi : A_l xi <= b_l}.

    Attributes
    ----------
    key : the hash of the problem it solves.  problem : its parameters (JSON-ready dict).
    edges, hs_ptr : half-planes of all regions as [angle (rad), offset] (sum k, 2): the row
        cos(angle) p + sin(angle) dp <= offset (a unit normal in one float: 16 bytes a row,
        not 24; ``hs`` gives the rows [a0, a1, b], rebuilt once per law). Region l has rows
        hs_ptr[l]:hs_ptr[l+1].
    gain : (G, 3) the distinct laws [F0, F1, mu].  gain_idx : (L,) the law of each region.
    verts, vert_ptr : polygon vertices (sum k, 2), region l has verts[vert_ptr[l]:vert_ptr[l+1]].
    adj_ptr, adj_idx : region adjacency in compressed rows.
    grid_lo (2,), grid_cell (2,), grid_shape (2,), cell_code (ncells,), amb_ptr, amb_idx:
        the point-location grid (cell_code >= 0: the one region covering the cell, -1: no
        region, <= -2: the cell lists amb_idx[amb_ptr[c]:amb_ptr[c+1]], c = -code - 2).
    n_critical : the number of critical regions of the mpQP before merging.
    """

    key: str
    problem: dict[str, Any]
    edges: Array
    hs_ptr: IntArray
    gain: Array
    gain_idx: Index
    verts: Array
    vert_ptr: IntArray
    adj_ptr: IntArray
    adj_idx: IntArray
    grid_lo: Array
    grid_cell: Array
    grid_shape: IntArray
    cell_code: Index
    amb_ptr: IntArray
    amb_idx: Index
    n_critical: int = 0
    # runtime caches, built on first use: Python lists for evaluate_one, the rows that cut
    # each grid cell for batches (``_cell_rows``)
    _py: list[Any] = field(default_factory=list, repr=False, compare=False)
    _pad: list[Any] = field(default_factory=list, repr=False, compare=False)
    _hs: list[Any] = field(default_factory=list, repr=False, compare=False)

    # ---- construction ---------------------------------------------------------------------
    @classmethod
    def from_regions(
        cls,
        key: str,
        problem: dict[str, Any],
        polygons: Sequence[Array],
        halfspaces: Sequence[tuple[Array, Array]],
        gains: Array,
        neighbours: Sequence[set[int]],
        box_lo: Array,
        box_hi: Array,
        merge: bool = True,
        cells_per_region: int = CELLS_PER_REGION,
    ) -> ExplicitLaw:
        """Pack regions into arrays, merge regions of one law, build the location grid.

        Parameters
        ----------
        polygons : L arrays (k, 2) counter-clockwise vertices.
        halfspaces : L pairs (A (k, 2), b (k,)), unit normals.  gains : (L, 3).
        neighbours : L sets of adjacent region indices.
        box_lo, box_hi : (2,) the state box (the grid covers its part that holds regions).
        merge : merge adjacent regions of the same law whose union is convex.
        cells_per_region : grid cells per stored region (the location's byte budget).
        """
        n_crit = len(polygons)
        if n_crit == 0:
            raise SynthesisError("an explicit law needs at least one region")
        unique, gidx = distinct_gains(np.asarray(gains, dtype=float))
        polys = [np.asarray(p, dtype=float) for p in polygons]
        hsp = [(np.asarray(a, dtype=float), np.asarray(b, dtype=float)) for a, b in halfspaces]
        law_of = [int(g) for g in gidx]
        polys_index = {id(p): k for k, p in enumerate(polys)}
        if merge:
            merged, law_of_m, adj = merge_regions(polys, law_of, neighbours)
            if len(merged) < len(polys):
                # merged polygons get the lines through their vertices: their edges are
                # long (no edge shorter than MIN_EDGE), so the normals are accurate
                kept = {id(p) for p in polys}
                hsp = [hsp[polys_index[id(p)]] if id(p) in kept else edge_halfplanes(p)
                       for p in merged]  # fmt: skip
                polys, law_of, neighbours = merged, law_of_m, adj
        n_reg = len(polys)
        hs_ptr = np.zeros(n_reg + 1, dtype=np.int32)
        hs_ptr[1:] = np.cumsum([len(b) for _, b in hsp])
        # unit normals stored as angles; the grid is built from the rows as they are rebuilt
        # (the normal moves by ~1e-16, the boundary by ~1e-16 m, far inside LOCATE_TOL)
        rows = np.vstack([np.column_stack([a, b]) for a, b in hsp])
        edges = np.column_stack([np.arctan2(rows[:, 1], rows[:, 0]), rows[:, 2]])
        hs = _rows_of(edges)
        hsp = [(hs[hs_ptr[k] : hs_ptr[k + 1], :2], hs[hs_ptr[k] : hs_ptr[k + 1], 2])
               for k in range(n_reg)]  # fmt: skip
        vert_ptr = np.zeros(n_reg + 1, dtype=np.int32)
        vert_ptr[1:] = np.cumsum([len(p) for p in polys])
        verts = np.vstack(polys)
        adj_ptr = np.zeros(n_reg + 1, dtype=np.int32)
        adj_ptr[1:] = np.cumsum([len(s) for s in neighbours])
        adj_idx = np.array([j for s in neighbours for j in sorted(s)], dtype=np.int32)
        # The grid spans the regions' bounding box inside the state box (the feasible set
        # can be a small part of the box): every cell is then worth its two bytes.
        lo = np.maximum(np.asarray(box_lo, float), verts.min(axis=0))
        hi = np.minimum(np.asarray(box_hi, float), verts.max(axis=0))
        span = hi - lo
        n_cells = max(16, cells_per_region * n_reg)
        nx = max(4, round(np.sqrt(n_cells * span[0] / span[1])))
        ny = max(4, round(n_cells / nx))
        shape = np.array([nx, ny], dtype=np.int32)
        cell = span / shape
        code, amb_ptr, amb_idx = _build_grid(polys, hsp, lo, cell, shape)
        itype = np.int16 if len(unique) < 2**15 else np.int32
        return cls(
            key, problem, edges, hs_ptr, unique, np.asarray(law_of, dtype=itype), verts, vert_ptr,
            adj_ptr, adj_idx, lo, cell, shape, code, amb_ptr, amb_idx, n_crit,
        )  # fmt: skip

    # ---- evaluation -----------------------------------------------------------------------
    @property
    def n_regions(self) -> int:
        """Stored regions (after merging; ``n_critical`` counts the mpQP's regions)."""
        return int(len(self.hs_ptr) - 1)

    @property
    def hs(self) -> Array:
        """(sum k, 3) the rows [a0, a1, b] of all regions (built once from ``edges``)."""
        if not self._hs:
            self._hs.append(_rows_of(self.edges))
        return cast(Array, self._hs[0])

    @property
    def region_gain(self) -> Array:
        """(L, 3) the law [F0, F1, mu] of each stored region."""
        return self.gain[self.gain_idx]

    @property
    def nbytes(self) -> int:
        """Bytes of the arrays that evaluation needs: half-planes, laws and point location.

        (The polygons' vertices and the adjacency serve plots and certificates, not
        evaluation, and are left out as before.)
        """
        arrays = (self.edges, self.hs_ptr, self.gain, self.gain_idx, self.grid_lo, self.grid_cell,
                  self.grid_shape, self.cell_code, self.amb_ptr, self.amb_idx)  # fmt: skip
        return int(sum(a.nbytes for a in arrays))

    def locate(self, states: npt.ArrayLike) -> IntArray:
        """Region index of each state, -1 outside the feasible set. states: (n, 2) -> (n,)."""
        x = np.atleast_2d(np.asarray(states, dtype=float))
        if len(self._pad) == 0:
            self._pad.append(_cell_rows(self))
        reg = _locate_multi(self.hs, self.hs_ptr, self._pad[0], self.grid_lo, self.grid_cell,
                            self.grid_shape.astype(np.int64), 0, self.cell_code, self.amb_ptr,
                            self.amb_idx, x)  # fmt: skip
        return np.asarray(reg, dtype=np.int32)

    def evaluate(self, states: npt.ArrayLike) -> tuple[Array, IntArray]:
        """The law at a batch of states.

        Parameters
        ----------
        states : (n, 2) [position (m), velocity (m/s)] per state.

        Returns
        -------
        u : (n,) the input (m/s^2); NaN where the state is outside the feasible set.
        region : (n,) int region index, -1 outside.
        """
        x = np.atleast_2d(np.asarray(states, dtype=float))
        if len(x) <= SCALAR_BATCH:
            one = self.evaluate_one
            pairs = [one(p, dp) for p, dp in x.tolist()]
            return (np.array([u for u, _ in pairs], dtype=float).reshape(len(x)),
                    np.array([r for _, r in pairs], dtype=np.int32).reshape(len(x)))  # fmt: skip
        reg = self.locate(x)
        g = self.gain[self.gain_idx[np.maximum(reg, 0)]]
        with np.errstate(invalid="ignore"):  # a non-finite state: u is set to NaN below
            u = g[:, 0] * x[:, 0] + g[:, 1] * x[:, 1] + g[:, 2]
        u[reg < 0] = np.nan
        return u, reg

    def evaluate_one(self, p: float, dp: float) -> tuple[float, int]:
        """The law at one state in plain Python floats: (u (m/s^2), region), (NaN, -1) outside.

        Same answer as ``evaluate`` (same grid, same half-planes, same tolerance).
        """
        if not self._py:
            self._py.append(self._python_tables())
        x0, y0, x1, y1, cx, cy, nx, ny, code, amb, rows, gains = self._py[0]
        # the grid's cell, as in ``_cell_of`` (False for NaN: outside)
        if not (x0 <= p <= x1 and y0 <= dp <= y1):
            return float("nan"), -1
        i = min(int((p - x0) / cx), nx - 1)
        j = min(int((dp - y0) / cy), ny - 1)
        c = code[i * ny + j]
        if c <= -2:
            for r in amb[-c - 2]:
                for a0, a1, b in rows[r]:
                    if a0 * p + a1 * dp - b > LOCATE_TOL:
                        break
                else:
                    f0, f1, mu = gains[r]
                    return f0 * p + f1 * dp + mu, r
            return float("nan"), -1
        if c < 0:
            return float("nan"), -1
        f0, f1, mu = gains[c]
        return f0 * p + f1 * dp + mu, c

    def _python_tables(self) -> tuple[Any, ...]:
        hs = self.hs.tolist()
        ptr = self.hs_ptr.tolist()
        rows = [tuple(tuple(r) for r in hs[ptr[k] : ptr[k + 1]]) for k in range(self.n_regions)]
        gains = [tuple(g) for g in self.region_gain.tolist()]
        amb_ptr, amb_idx = self.amb_ptr.tolist(), self.amb_idx.tolist()
        amb = [tuple(amb_idx[amb_ptr[k] : amb_ptr[k + 1]]) for k in range(len(amb_ptr) - 1)]
        (x0, y0), (cx, cy) = self.grid_lo.tolist(), self.grid_cell.tolist()
        nx, ny = (int(v) for v in self.grid_shape)
        x1, y1 = x0 + cx * nx + LOCATE_TOL, y0 + cy * ny + LOCATE_TOL
        return x0, y0, x1, y1, cx, cy, nx, ny, self.cell_code.tolist(), amb, rows, gains

    def evaluate_sequential(self, states: npt.ArrayLike) -> tuple[Array, IntArray]:
        """The paper's point location: try every region in turn, state by state (baseline)."""
        x = np.atleast_2d(np.asarray(states, dtype=float))
        u = np.full(len(x), np.nan)
        reg = np.full(len(x), -1, dtype=np.int32)
        gain = self.region_gain
        for i, xi in enumerate(x):
            for r in range(self.n_regions):
                h = self.hs[self.hs_ptr[r] : self.hs_ptr[r + 1]]
                if np.all(h[:, :2] @ xi <= h[:, 2] + LOCATE_TOL):
                    reg[i] = r
                    u[i] = gain[r, :2] @ xi + gain[r, 2]
                    break
        return u, reg

    def digest(self) -> str:
        """A hash of the law's content (regions and gains), 16 hex digits.

        ``key`` names the problem; the digest names the law, so a law synthesized differently
        for the same key (an algorithm change) is told apart.
        """
        h = hashlib.sha256()
        for arr in (self.edges, self.hs_ptr, self.gain, self.gain_idx):
            h.update(np.ascontiguousarray(arr).tobytes())
        return h.hexdigest()[:16]

    def region_polygon(self, i: int) -> Array:
        """(k, 2) vertices of region i."""
        return self.verts[self.vert_ptr[i] : self.vert_ptr[i + 1]]

    def region_halfplanes(self, i: int) -> tuple[Array, Array]:
        """Region i as A (k, 2), b (k,): A xi <= b."""
        h = self.hs[self.hs_ptr[i] : self.hs_ptr[i + 1]]
        return h[:, :2], h[:, 2]

    def neighbours(self, i: int) -> IntArray:
        return self.adj_idx[self.adj_ptr[i] : self.adj_ptr[i + 1]]

    # ---- storage --------------------------------------------------------------------------
    _ARRAYS = ("edges", "hs_ptr", "gain", "gain_idx", "verts", "vert_ptr", "adj_ptr", "adj_idx",
               "grid_lo", "grid_cell", "grid_shape", "cell_code", "amb_ptr", "amb_idx")  # fmt: skip

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write the law to an ``.npz`` file (atomically: a partial file never has the name)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        meta = json.dumps({"format": FORMAT_VERSION, "key": self.key, "problem": self.problem,
                           "n_critical": self.n_critical})  # fmt: skip
        buf = io.BytesIO()
        np.savez_compressed(buf, meta=np.array(meta), **{k: getattr(self, k) for k in self._ARRAYS})
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_bytes(buf.getvalue())
        tmp.replace(path)
        return path

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> ExplicitLaw:
        """Read a law written by ``save``; raises SynthesisError for another format version."""
        with np.load(Path(path), allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            if meta.get("format") != FORMAT_VERSION:
                raise SynthesisError(f"{path}: law file format {meta.get('format')} is not "
                                     f"{FORMAT_VERSION}")  # fmt: skip
            arrays = {k: z[k] for k in cls._ARRAYS}
        return cls(key=meta["key"], problem=meta["problem"], n_critical=int(meta["n_critical"]),
                   **arrays)  # fmt: skip


class LawSet:
    """Several laws located as one batch (e.g. the three axes of a fleet).

    ``evaluate(states)`` with states (n_laws, n, 2) returns u (n_laws, n) and region (n_laws, n).
    """

    def __init__(self, laws: Sequence[ExplicitLaw]) -> None:
        self.laws = list(laws)
        hs_parts, ptr_parts, gain_parts, code_parts, aptr_parts, aidx_parts = [], [], [], [], [], []
        reg_off = cell_off = amb_off = row_off = amb_row_off = 0
        self._reg_off, self._cell_off = [], []
        for law in self.laws:
            hs_parts.append(law.hs)
            ptr_parts.append(law.hs_ptr[:-1].astype(np.int64) + row_off)
            gain_parts.append(law.region_gain)
            code = law.cell_code.astype(np.int64)
            code = np.where(code >= 0, code + reg_off, np.where(code == -1, -1, code - amb_off))
            code_parts.append(code)
            aptr_parts.append(law.amb_ptr[:-1].astype(np.int64) + amb_row_off)
            aidx_parts.append(law.amb_idx.astype(np.int64) + reg_off)
            self._reg_off.append(reg_off)
            self._cell_off.append(cell_off)
            reg_off += law.n_regions
            cell_off += len(law.cell_code)
            amb_off += len(law.amb_ptr) - 1
            row_off += len(law.hs)
            amb_row_off += len(law.amb_idx)
        self.hs = np.concatenate(hs_parts)
        self.hs_ptr = np.concatenate([*ptr_parts, [row_off]])
        self.gain = np.concatenate(gain_parts)
        self.code = np.concatenate(code_parts)
        self.amb_ptr = np.concatenate([*aptr_parts, [amb_row_off]])
        self.amb_idx = np.concatenate(aidx_parts)
        # the rows that cut each cell, per candidate entry (``_cell_rows``)
        self.cell_rows = np.concatenate([_cell_rows(law) for law in self.laws], axis=2)
        self.lo = np.array([law.grid_lo for law in self.laws])
        self.cell = np.array([law.grid_cell for law in self.laws])
        self.shape = np.array([law.grid_shape for law in self.laws], dtype=np.int64)
        self.cell_off = np.array(self._cell_off, dtype=np.int64)
        self.reg_off = np.array(self._reg_off, dtype=np.int64)
        self._n = -1

    def evaluate(self, states: npt.ArrayLike) -> tuple[Array, npt.NDArray[np.int64]]:
        """states (n_laws, n, 2) -> u (n_laws, n) (NaN outside), region (n_laws, n) (-1 outside)."""
        x = np.asarray(states, dtype=float)
        n_laws, n = x.shape[:2]
        if n <= SCALAR_BATCH:
            # a few drones: each law's plain-Python path (no numpy call per state)
            u1 = np.empty((n_laws, n))
            r1 = np.empty((n_laws, n), dtype=np.int64)
            for i, law in enumerate(self.laws):
                for k, (p, dp) in enumerate(x[i].tolist()):
                    u1[i, k], r1[i, k] = law.evaluate_one(p, dp)
            return u1, r1
        if self._n != n:
            self._rep = (np.repeat(self.lo, n, axis=0), np.repeat(self.cell, n, axis=0),
                         np.repeat(self.shape, n, axis=0), np.repeat(self.cell_off, n),
                         np.repeat(self.reg_off, n))  # fmt: skip
            self._n = n
        lo, cell, shape, off, roff = self._rep
        flat = x.reshape(-1, 2)
        reg = _locate_multi(self.hs, self.hs_ptr, self.cell_rows, lo, cell, shape, off,
                            self.code, self.amb_ptr, self.amb_idx, flat)  # fmt: skip
        g = self.gain[np.maximum(reg, 0)]
        with np.errstate(invalid="ignore"):  # a non-finite state: u is set to NaN below
            u = g[:, 0] * flat[:, 0] + g[:, 1] * flat[:, 1] + g[:, 2]
        u[reg < 0] = np.nan
        local = np.where(reg >= 0, reg - roff, -1)
        return u.reshape(n_laws, n), local.reshape(n_laws, n)


def _rows_of(edges: Array) -> Array:
    """Rows [cos(angle), sin(angle), offset] (n, 3) of edges [angle, offset] (n, 2)."""
    return np.column_stack([np.cos(edges[:, 0]), np.sin(edges[:, 0]), edges[:, 1]])


def _cell_of(x: Array, lo: Array, cell: Array, shape: Index) -> tuple[Index, npt.NDArray[np.bool_]]:
    """The grid cell (flat index) of each state (n, 2) and whether it is in the grid.

    ``lo, cell, shape``: (2,) or (n, 2) per state. Column by column: numpy reduces an (n, 2)
    array over its short axis several times slower than these (n,) operations."""
    lo2, cell2 = np.broadcast_to(lo, x.shape), np.broadcast_to(cell, x.shape)
    shape2 = np.broadcast_to(shape, x.shape)
    fx = (x[:, 0] - lo2[:, 0]) / cell2[:, 0]
    fy = (x[:, 1] - lo2[:, 1]) / cell2[:, 1]
    nx, ny = shape2[:, 0], shape2[:, 1]
    # a state on the far edge of the box (within LOCATE_TOL) belongs to the last cell; NaN
    # and inf states are outside (every comparison is False) and never reach the cast
    inside = (fx >= 0.0) & (fy >= 0.0)
    inside &= x[:, 0] <= lo2[:, 0] + cell2[:, 0] * nx + LOCATE_TOL
    inside &= x[:, 1] <= lo2[:, 1] + cell2[:, 1] * ny + LOCATE_TOL
    i = np.minimum(np.where(inside, fx, 0.0).astype(np.int64), nx - 1)
    j = np.minimum(np.where(inside, fy, 0.0).astype(np.int64), ny - 1)
    return np.where(inside, i * ny + j, 0), inside


def _ranges(start: Index, count: Index) -> Index:
    """The concatenation of arange(start[i], start[i] + count[i]) over i (vectorized)."""
    begins = np.cumsum(count) - count
    total = int(count.sum())
    return np.asarray(np.arange(total) - np.repeat(begins - start, count), dtype=np.int64)


#: rows per candidate entry in the batch location table (covers ~95 % of the entries of the
#: benchmark's laws; 4: 0.6 ms for 1000 drones x 3 tracking axes, the largest K, 16: 1.0 ms)
CELL_ROWS = 4


def _cell_rows(law: ExplicitLaw) -> Array:
    """Per entry of the candidate lists (cell c, region r): the rows of r that cut c.

    A row that holds at the four corners of the cell (grown by LOCATE_TOL) holds on all of
    it, so testing it could never reject a state of that cell: leaving it out gives the same
    answer with fewer products (about 2 rows per entry instead of the region's 4-8, and no
    separate path for most regions with many rows). Returns (4, K, E): a0, a1 and b of up to K
    rows per entry (K = CELL_ROWS), padded with 0 <= 1; a runtime table built
    once per law, not stored. Entries that need more than CELL_ROWS rows (a few per cent:
    a region with many short edges in one cell) are marked in the fourth plane and tested
    on all their rows.
    """
    nx, ny = (int(v) for v in law.grid_shape)
    amb_ptr = law.amb_ptr.astype(np.int64)
    n_cells = len(amb_ptr) - 1
    ent_cell_k = np.repeat(np.arange(n_cells), np.diff(amb_ptr))  # amb list of each entry
    code = law.cell_code.astype(np.int64)
    cell_of_list = np.full(n_cells, -1, dtype=np.int64)
    amb = np.flatnonzero(code <= -2)
    cell_of_list[-code[amb] - 2] = amb
    cells = cell_of_list[ent_cell_k]
    regs = law.amb_idx.astype(np.int64)
    r0 = law.hs_ptr[regs].astype(np.int64)
    nr = law.hs_ptr[regs + 1].astype(np.int64) - r0
    pair_ent = np.repeat(np.arange(len(regs)), nr)
    rows = law.hs[_ranges(r0, nr)]  # (P, 3)
    ci, cj = np.divmod(cells[pair_ent], ny)
    x0 = law.grid_lo[0] + ci * law.grid_cell[0] - LOCATE_TOL
    y0 = law.grid_lo[1] + cj * law.grid_cell[1] - LOCATE_TOL
    x1 = law.grid_lo[0] + (ci + 1) * law.grid_cell[0] + LOCATE_TOL
    y1 = law.grid_lo[1] + (cj + 1) * law.grid_cell[1] + LOCATE_TOL
    # the largest a . corner over the cell's corners
    worst = np.maximum(rows[:, 0] * x0, rows[:, 0] * x1)
    worst += np.maximum(rows[:, 1] * y0, rows[:, 1] * y1)
    cuts = worst > rows[:, 2]
    n_cut = np.bincount(pair_ent[cuts], minlength=len(regs))
    out = np.zeros((3 + 1, CELL_ROWS, len(regs)))
    out[2] = 1.0
    ent = pair_ent[cuts]
    # position of each cutting row within its entry; rows past CELL_ROWS are left to the
    # full test of the region (out[3, 0] = 1 marks those entries)
    pos = np.arange(len(ent)) - np.repeat(np.cumsum(n_cut) - n_cut, n_cut)
    fits = pos < CELL_ROWS
    for c in range(3):
        out[c, pos[fits], ent[fits]] = rows[cuts, c][fits]
    out[3, 0] = n_cut > CELL_ROWS
    return out


def _locate_multi(  # noqa: PLR0913 (the grid's arrays, passed flat for speed)
    hs: Array, hs_ptr: Index, cell_rows: Array, lo: Any, cell: Any, shape: Any, off: Any,
    code: Index, amb_ptr: Index, amb_idx: Index, x: Array,
) -> Index:  # fmt: skip
    """Region (global index) of each state (n, 2), -1 for none. ``lo, cell, shape, off`` are
    per state (or broadcast) grid parameters; ``code`` the concatenated cell codes;
    ``cell_rows`` the rows of ``_cell_rows`` for every entry of ``amb_idx``."""
    flat, inside = _cell_of(x, lo, cell, shape)
    c = np.where(inside, code[flat + off], -1).astype(np.int64)
    ambig = np.flatnonzero(c <= -2)
    if len(ambig):
        cid = -c[ambig] - 2
        a0 = amb_ptr[cid].astype(np.int64)
        n_c = amb_ptr[cid + 1].astype(np.int64) - a0
        ent = _ranges(a0, n_c)
        pair_state = np.repeat(np.arange(len(ambig)), n_c)
        px = x[ambig, 0][pair_state]
        py = x[ambig, 1][pair_state]
        h = cell_rows[:, :, ent]  # (4, K, pairs)
        # (K, pairs) reduced over axis 0 (fast in numpy, unlike a short trailing axis)
        worst = (h[0] * px + h[1] * py - h[2]).max(axis=0)
        many = np.flatnonzero(h[3, 0])
        if len(many):
            # entries whose region cuts the cell with more than CELL_ROWS rows: every row
            reg_m = amb_idx[ent[many]].astype(np.int64)
            r0 = hs_ptr[reg_m].astype(np.int64)
            n_r = hs_ptr[reg_m + 1].astype(np.int64) - r0
            rows = hs[_ranges(r0, n_r)]
            xs = np.repeat(px[many], n_r)
            ys = np.repeat(py[many], n_r)
            viol = rows[:, 0] * xs + rows[:, 1] * ys - rows[:, 2]
            worst[many] = np.maximum.reduceat(viol, np.cumsum(n_r) - n_r)
        # the first candidate of each state that holds it (pairs are grouped by state)
        pos = np.where(worst <= LOCATE_TOL, np.arange(len(ent)), len(ent))
        first = np.minimum.reduceat(pos, np.cumsum(n_c) - n_c)
        hit = first < len(ent)
        found = np.full(len(ambig), -1, dtype=np.int64)
        found[hit] = amb_idx[ent[first[hit]]]
        c[ambig] = found
    return c


def _build_grid(
    polygons: Sequence[Array],
    halfspaces: Sequence[tuple[Array, Array]],
    lo: Array,
    cell: Array,
    shape: IntArray,
) -> tuple[Index, IntArray, Index]:
    """Per cell: the one region that covers it, none, or the list of regions that touch it.

    Returns cell codes (ncells,), and the ragged candidate lists (amb_ptr, amb_idx). Region
    indices are int16 for laws of fewer than 32k regions, int32 otherwise.
    """
    nx, ny = int(shape[0]), int(shape[1])
    touch_cell, touch_reg = [], []
    covering = np.full(nx * ny, -1, dtype=np.int64)
    for r, (poly, (a, b)) in enumerate(zip(polygons, halfspaces, strict=True)):
        pmin, pmax = poly.min(axis=0), poly.max(axis=0)
        i0, j0 = np.maximum(np.floor((pmin - lo) / cell).astype(int) - 1, 0)
        i1, j1 = np.minimum(np.floor((pmax - lo) / cell).astype(int) + 1, [nx - 1, ny - 1])
        # the rows at the lattice of cell corners; a cell's corners are four shifted slices
        gx = lo[0] + np.arange(i0, i1 + 2) * cell[0]
        gy = lo[1] + np.arange(j0, j1 + 2) * cell[1]
        lat = gx[:, None, None] * a[:, 0] + gy[None, :, None] * a[:, 1] - b  # (ni+1, nj+1, k)
        out = lat > LOCATE_TOL
        # separated by a polygon edge: all four corners outside it (with the location tolerance)
        sep_edge = (out[:-1, :-1] & out[1:, :-1] & out[:-1, 1:] & out[1:, 1:]).any(axis=2)
        # separated by a cell side: the polygon's bounding box misses the cell
        sep_x = (gx[:-1] > pmax[0] + LOCATE_TOL) | (gx[1:] < pmin[0] - LOCATE_TOL)
        sep_y = (gy[:-1] > pmax[1] + LOCATE_TOL) | (gy[1:] < pmin[1] - LOCATE_TOL)
        touch = ~(sep_edge | sep_x[:, None] | sep_y[None, :])  # (ni, nj)
        inside = (lat <= -LOCATE_TOL).all(axis=2)
        cover = inside[:-1, :-1] & inside[1:, :-1] & inside[:-1, 1:] & inside[1:, 1:]
        flat = np.arange(i0, i1 + 1)[:, None] * ny + np.arange(j0, j1 + 1)[None, :]
        touch_cell.append(flat[touch])
        touch_reg.append(np.full(int(touch.sum()), r))
        covering[flat[cover]] = r
    cells = np.concatenate(touch_cell)
    regs = np.concatenate(touch_reg)
    keep = covering[cells] < 0  # a covered cell needs no candidate list
    cells, regs = cells[keep], regs[keep]
    order = np.lexsort((regs, cells))
    cells, regs = cells[order], regs[order]
    amb_cells, start, count = np.unique(cells, return_index=True, return_counts=True)
    # region indices fit 16 bits for laws of up to 32k regions: half the index storage
    small = len(polygons) < 2**15 - 1 and len(amb_cells) < 2**15 - 2
    itype = np.int16 if small else np.int32
    amb_ptr = np.zeros(len(amb_cells) + 1, dtype=np.int32)
    amb_ptr[1:] = np.cumsum(count)
    amb_idx = regs.astype(itype)
    code = np.full(nx * ny, -1, dtype=itype)
    code[covering >= 0] = covering[covering >= 0]
    code[amb_cells] = -2 - np.arange(len(amb_cells))
    return cast(Index, code), amb_ptr, cast(Index, amb_idx)

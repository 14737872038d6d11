"""An explicit law in an n-D parameter space: H-polytope regions, affine laws, a box tree.

Pure numpy. The law is u(theta) = F_l theta + f_l on R_l = { theta : A_l theta <= b_l },
l = 1..L (theta: (p,), u: (nu,); for the 6-D MPC p = 6 and u = v_0 in m/s^2).

Point location (spec section 9): a bounding-box tree (a packed R-tree). The regions are
sorted along a Morton (Z-order) curve of their bounding boxes (the 2p numbers lo, hi, so
regions close in position and in shape are neighbours), then grouped ``FANOUT`` at a time
into nodes whose box is the union of their members' boxes, level by level up to one root.
Each region is stored once (no duplication across leaves). A query descends every node
whose box holds the state, one level at a time as one vectorized test per level, and checks
the rows of the regions whose box holds it; the state belongs to the candidate it violates
least, when that violation is below ``LOCATE_TOL`` (regions are closed, and neighbours agree
on shared facets, so ties are harmless). No candidate within tolerance: the state is outside
the feasible set (-1). Exact by construction: a region holding the state has its box, and
all its ancestors' boxes, holding it.

Symmetries (optional): when the problem is invariant under theta -> T_g theta with the
input mapped by u -> P_g u (a finite group, e.g. the 6-D MPC's x and y flips and x-y swap),
only the regions meeting the fundamental domain F = { theta : c'theta >= c'T_g theta for
every g } (c a fixed generic vector) are stored. A query maps theta to T_g theta in F (the g
that maximizes c'T_g theta), locates it there, and returns P_g' u: exact, because the law
itself satisfies u(T theta) = P u(theta). Which regions meet F is decided on their bounding
boxes (a superset: never too few).

(Format 2 used a k-d tree whose cells listed every region whose box met them: in 6-D the
boxes overlap so much that its leaves held ~4,400 regions where the sampled states lie.)
"""

from __future__ import annotations

import functools
import io
import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from station.control.mpqp_nd import lp_max
from station.errors import SynthesisError

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int32]

FORMAT_VERSION = 5
#: a state within this distance of a region (unit-normal rows; m, m/s) belongs to it
LOCATE_TOL = 1e-8
#: children per node of the box tree
FANOUT = 16
#: bits per coordinate of the Morton key (2 p coordinates; 2 p * bits <= 63)
MORTON_BITS = 63


@dataclass(frozen=True)
class ExplicitLawND:
    """A piecewise-affine law on H-polytope regions with a box tree for point location.

    The regions are kept in the tree's leaf order; ``region_id`` gives each one's index in
    the list it was built from (what ``locate`` and ``evaluate`` return).

    Attributes
    ----------
    key : the hash of the problem it solves.  meta : JSON-ready facts (problem, synthesis).
    rows : (sum k_l, p + 1) the rows [a, b] (a theta <= b, unit a) of all regions, region l
        holding rows[row_ptr[l]:row_ptr[l + 1]]; row_ptr : (L + 1,).
    gain : (L, nu, p + 1) law [F, f]: u = F theta + f.
    reg_box : (L, 2 p) the regions' bounding boxes (the tree's leaves) as [lo, -hi], so
        that "the box holds theta" is the single test reg_box <= [theta, -theta] (+ tol).
    region_id : (L,) the index of each region in the input list.
    node_box : (N, 2 p) the boxes [lo, -hi] of the tree's nodes, level by level from the root;
        level k holds nodes level_ptr[k]:level_ptr[k + 1], and node j of a level has the
        children FANOUT j .. FANOUT j + FANOUT - 1 of the next level (the last level's
        children are the regions).
    level_ptr : (levels + 1,).  fanout : () FANOUT at construction.
    box_lo, box_hi : (p,) the state box.
    sym_T : (G, p, p), sym_P : (G, nu, nu) the symmetry group (the identity first; G = 1
        without symmetries).  sym_c : (p,) the vector that picks the fundamental domain.
    """

    key: str
    meta: dict[str, Any]
    rows: Array
    row_ptr: IntArray
    gain: Array
    reg_box: Array
    region_id: IntArray
    node_box: Array
    level_ptr: IntArray
    fanout: IntArray
    box_lo: Array
    box_hi: Array
    sym_T: Array
    sym_P: Array
    sym_c: Array

    # ---- construction ---------------------------------------------------------------------
    @classmethod
    def from_regions(
        cls,
        key: str,
        meta: dict[str, Any],
        halfspaces: Sequence[tuple[Array, Array]],
        gains: Array,
        offsets: Array,
        bounds: tuple[Array, Array],
        box_lo: Array,
        box_hi: Array,
        symmetries: Sequence[tuple[Array, Array]] = (),
    ) -> ExplicitLawND:
        """Pack regions into arrays and build the box tree.

        Parameters
        ----------
        halfspaces : L pairs (A (k, p), b (k,)) with unit rows.
        gains : (L, nu, p), offsets : (L, nu): u = gains[l] theta + offsets[l].
        bounds : (lo (L, p), hi (L, p)) bounding boxes of the regions.
        box_lo, box_hi : (p,) the state box.
        symmetries : the non-identity elements (T (p, p), P (nu, nu)) of a group of
            symmetries of the law, u(T theta) = P u(theta) (orthogonal T and P), e.g.
            ``(g.T, g.Pu) for g in ProblemData.symmetries``: only the regions meeting the
            fundamental domain are kept (see the module docstring).
        """
        n_reg = len(halfspaces)
        if n_reg == 0:
            raise SynthesisError("an explicit law needs at least one region")
        lo, hi = (np.asarray(x, dtype=float) for x in bounds)
        p, nu = lo.shape[1], np.asarray(gains).shape[1]
        sym_t = np.array([np.eye(p)] + [np.asarray(t, float) for t, _ in symmetries])
        sym_p = np.array([np.eye(nu)] + [np.asarray(q, float) for _, q in symmetries])
        sym_c = np.sqrt(2.0 + np.arange(p))  # generic: no symmetry of ours fixes it
        w = sym_c[None] - np.einsum("gij,i->gj", sym_t, sym_c)  # F: w_g theta >= 0
        if np.any(np.linalg.norm(w[1:], axis=1) < 1e-9):
            raise SynthesisError("a symmetry fixes the key vector: not a proper group element")
        mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
        meets = np.all(mid @ w.T + half @ np.abs(w).T >= -LOCATE_TOL, axis=1)
        if len(sym_t) > 1:
            # The box test is loose against F's oblique faces; an LP settles it: the least
            # violation s of F's rows over the region (always feasible and bounded, so
            # daqp answers it), and the region is kept when s <= LOCATE_TOL (a region
            # touching F in a face only is kept too).
            wn = w[1:] / np.linalg.norm(w[1:], axis=1)[:, None]
            c = np.zeros(p + 1)
            c[p] = -1.0
            f_rows = np.column_stack([-wn, -np.ones(len(wn))])
            s_row = np.eye(1, p + 1, p) * -1.0
            for j in np.flatnonzero(meets):
                a_j, b_j = halfspaces[int(j)]
                a = np.vstack([np.column_stack([a_j, np.zeros(len(b_j))]), f_rows, s_row])
                b = np.concatenate([b_j, np.zeros(len(wn)), [0.0]])
                try:
                    sol = lp_max(c, a, b)
                except SynthesisError:
                    continue  # neither solver decided: kept (a superset is exact)
                meets[j] = sol is None or -sol[1] <= LOCATE_TOL
        kept = np.flatnonzero(meets)
        lo, hi = lo[kept], hi[kept]
        order_k = np.argsort(_morton(np.hstack([lo, hi])), kind="stable")
        order = kept[order_k]
        n_reg = len(order)
        rows = np.vstack([np.column_stack(halfspaces[j]) for j in order])
        row_ptr = np.zeros(n_reg + 1, dtype=np.int32)
        row_ptr[1:] = np.cumsum([len(halfspaces[j][1]) for j in order])
        gain = np.concatenate([np.asarray(gains, float), np.asarray(offsets, float)[:, :, None]],
                              axis=2)[order]  # fmt: skip
        lo, hi = lo[order_k], hi[order_k]
        node_lo, node_hi, level_ptr = _build_tree(lo, hi, FANOUT)
        return cls(
            key, meta, rows, row_ptr, gain, np.hstack([lo, -hi]), order.astype(np.int32),
            np.hstack([node_lo, -node_hi]), level_ptr, np.array(FANOUT, dtype=np.int32),
            np.asarray(box_lo, float), np.asarray(box_hi, float), sym_t, sym_p, sym_c,
        )  # fmt: skip

    # ---- facts ----------------------------------------------------------------------------
    @property
    def n_regions(self) -> int:
        return int(len(self.row_ptr) - 1)

    @property
    def dim(self) -> int:
        """p, the parameter dimension."""
        return int(self.rows.shape[1] - 1)

    @property
    def n_nodes(self) -> int:
        """Nodes of the box tree (the regions, its leaves, not counted)."""
        return int(len(self.node_box))

    @property
    def reg_lo(self) -> Array:
        """(L, p) lower corners of the regions' boxes (leaf order)."""
        return self.reg_box[:, : self.dim]

    @property
    def reg_hi(self) -> Array:
        """(L, p) upper corners of the regions' boxes (leaf order)."""
        return -self.reg_box[:, self.dim :]

    @property
    def nbytes(self) -> int:
        """Bytes of the arrays that evaluation needs (regions, laws and the tree)."""
        arrays = (self.rows, self.row_ptr, self.gain, self.reg_box, self.region_id,
                  self.node_box, self.level_ptr, self.sym_T, self.sym_P)  # fmt: skip
        return int(sum(a.nbytes for a in arrays))

    # ---- evaluation -----------------------------------------------------------------------
    @functools.cached_property
    def _levels(self) -> list[Array]:
        """The node boxes of each level below the root, then the regions' boxes (views)."""
        lp = self.level_ptr
        out = [self.node_box[lp[k] : lp[k + 1]] for k in range(1, len(lp) - 1)]
        out.append(self.reg_box)
        return out

    def candidates(self, state: Array) -> npt.NDArray[np.int64]:
        """The regions (leaf order) whose bounding box holds one state (p,)."""
        fan = int(self.fanout)
        key = np.concatenate([state, -state]) + LOCATE_TOL
        front = np.zeros(1, dtype=np.int64)
        if not np.all(self.node_box[0] <= key):
            return front[:0]
        span = np.arange(fan)
        for boxes in self._levels:
            kids = (front[:, None] * fan + span).ravel()
            if kids[-1] >= len(boxes):
                kids = kids[kids < len(boxes)]
            front = kids[(boxes[kids] <= key).all(axis=1)]
            if len(front) == 0:
                break
        return front

    def _best(self, cand: npt.NDArray[np.int64], x: Array) -> tuple[int, float]:
        """The least-violated of the candidate regions (leaf order) at x (p,)."""
        if len(cand) == 0:
            return -1, np.inf
        counts = self.row_ptr[cand + 1] - self.row_ptr[cand]
        seg = np.zeros(len(cand), dtype=np.int64)
        seg[1:] = np.cumsum(counts)[:-1]
        idx = np.repeat(self.row_ptr[cand] - seg, counts) + np.arange(int(counts.sum()))
        h = self.rows[idx]
        viol = h[:, :-1] @ x - h[:, -1]
        per = np.maximum.reduceat(viol, seg)
        k = int(np.argmin(per))
        return int(cand[k]), float(per[k])

    def canonical(self, x: Array) -> tuple[Array, int]:
        """x (p,) mapped into the fundamental domain: (T_g x, g)."""
        if len(self.sym_T) == 1:
            return x, 0
        v = self.sym_T @ x
        g = int(np.argmax(v @ self.sym_c))
        return v[g], g

    def _locate_leaf(self, x: Array) -> int:
        """Leaf-order index of the region holding x (p, in the fundamental domain), or -1."""
        best, worst = self._best(self.candidates(x), x)
        return best if worst <= LOCATE_TOL else -1

    def _one(self, state: Array) -> tuple[Array, int]:
        """u (nu,) at one state and the leaf-order region (-1 outside; u is then NaN)."""
        y, g = self.canonical(state)
        leaf = self._locate_leaf(y)
        if leaf < 0:
            return np.full(self.gain.shape[1], np.nan), -1
        k = self.gain[leaf]
        u = k[:, :-1] @ y + k[:, -1]
        return (u if g == 0 else self.sym_P[g].T @ u), leaf

    def locate(self, states: npt.ArrayLike) -> npt.NDArray[np.int64]:
        """Region index of each state, -1 outside the feasible set. states: (n, p) -> (n,).

        With symmetries: the stored region holding the state's image in the fundamental
        domain.
        """
        x = np.atleast_2d(np.asarray(states, dtype=float))
        leaf = np.array([self._locate_leaf(self.canonical(z)[0]) for z in x], dtype=np.int64)
        return np.where(leaf >= 0, self.region_id[np.maximum(leaf, 0)], -1)

    def evaluate(self, states: npt.ArrayLike) -> tuple[Array, npt.NDArray[np.int64]]:
        """The law at a batch of states.

        Parameters
        ----------
        states : (n, p); for the 6-D MPC rows [p_x, dp_x, p_y, dp_y, p_z, dp_z] (m, m/s).

        Returns
        -------
        u : (n, nu) the input (m/s^2 for the 6-D MPC); NaN where outside the feasible set.
        region : (n,) region index (in the list the law was built from), -1 outside.
        """
        x = np.atleast_2d(np.asarray(states, dtype=float))
        u = np.empty((len(x), self.gain.shape[1]))
        leaf = np.empty(len(x), dtype=np.int64)
        for k, z in enumerate(x):
            u[k], leaf[k] = self._one(z)
        return u, np.where(leaf >= 0, self.region_id[np.maximum(leaf, 0)], -1)

    def evaluate_one(self, state: npt.ArrayLike) -> tuple[Array, int]:
        """The law at one state (p,): u (nu,) and the region (-1 outside; u is then NaN).

        The per-step path of a controller: one vectorized box test per tree level, then
        one batch check of the candidates' rows.
        """
        u, leaf = self._one(np.asarray(state, dtype=float).reshape(-1))
        return u, (int(self.region_id[leaf]) if leaf >= 0 else -1)

    # ---- storage --------------------------------------------------------------------------
    _ARRAYS = ("rows", "row_ptr", "gain", "reg_box", "region_id", "node_box", "level_ptr",
               "fanout", "box_lo", "box_hi", "sym_T", "sym_P", "sym_c")  # fmt: skip

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write the law to an ``.npz`` file (atomically: a partial file never has the name)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        meta = json.dumps({"format": FORMAT_VERSION, "key": self.key, "meta": self.meta})
        buf = io.BytesIO()
        np.savez_compressed(buf, meta=np.array(meta), **{k: getattr(self, k) for k in self._ARRAYS})
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_bytes(buf.getvalue())
        tmp.replace(path)
        return path

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> ExplicitLawND:
        """Read a law written by ``save``; raises SynthesisError for another format version."""
        with np.load(Path(path), allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            if meta.get("format") != FORMAT_VERSION:
                raise SynthesisError(
                    f"{path}: law file format {meta.get('format')} is not {FORMAT_VERSION}"
                )
            arrays = {k: z[k] for k in cls._ARRAYS}
        return cls(key=meta["key"], meta=meta["meta"], **arrays)


def _morton(keys: Array) -> npt.NDArray[np.int64]:
    """Morton (Z-order) codes of points keys (L, q): the bits of the q coordinates, scaled
    to [0, 2^bits) each, interleaved (most significant first)."""
    q = keys.shape[1]
    bits = max(1, MORTON_BITS // q)
    span = np.ptp(keys, axis=0)
    scaled = (keys - keys.min(axis=0)) / np.where(span > 0, span, 1.0)
    grid = np.minimum((scaled * 2**bits).astype(np.int64), 2**bits - 1)
    code = np.zeros(len(keys), dtype=np.int64)
    for b in range(bits):
        for d in range(q):
            code |= ((grid[:, d] >> b) & 1) << (b * q + d)
    return code


def _build_tree(lo: Array, hi: Array, fanout: int) -> tuple[Array, Array, IntArray]:
    """The node boxes of a packed box tree over the leaf boxes lo, hi (L, p) in that order.

    Returns node_lo, node_hi (N, p), root first, level by level, and level_ptr.
    """
    p = lo.shape[1]
    levels: list[tuple[Array, Array]] = []
    cur_lo, cur_hi = lo, hi
    while True:
        n = len(cur_lo)
        groups = -(-n // fanout)
        pad = groups * fanout - n
        glo = np.vstack([cur_lo, np.full((pad, p), np.inf)]).reshape(groups, fanout, p).min(1)
        ghi = np.vstack([cur_hi, np.full((pad, p), -np.inf)]).reshape(groups, fanout, p).max(1)
        levels.append((glo, ghi))
        cur_lo, cur_hi = glo, ghi
        if groups == 1:
            break
    levels.reverse()
    level_ptr = np.zeros(len(levels) + 1, dtype=np.int32)
    level_ptr[1:] = np.cumsum([len(v[0]) for v in levels])
    return (np.vstack([v[0] for v in levels]), np.vstack([v[1] for v in levels]), level_ptr)

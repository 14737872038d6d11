"""An explicit law in an n-D parameter space: H-polytope regions, affine laws, a k-d tree.

Pure numpy. The law is u(theta) = F_l theta + f_l on R_l = { theta : A_l theta <= b_l },
l = 1..L (theta: (p,), u: (nu,); for the 6-D MPC p = 6 and u = v_0 in m/s^2).

Point location (spec section 9): a k-d tree over the regions' bounding boxes. Each internal
node splits one coordinate at a threshold; a region whose box straddles the threshold is
listed on both sides, so a leaf lists every region that may hold a point of its cell. A
query walks one root-to-leaf path and checks the leaf's few candidates as one vectorized
batch; the state belongs to the candidate it violates least, when that violation is below
``LOCATE_TOL`` (regions are closed, and neighbours agree on shared facets, so ties are
harmless). No candidate within tolerance: the state is outside the feasible set (-1).
"""

from __future__ import annotations

import io
import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from station.errors import SynthesisError

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int32]

FORMAT_VERSION = 2
#: a state within this distance of a region (unit-normal rows; m, m/s) belongs to it
LOCATE_TOL = 1e-8
#: the tree stops splitting at this many candidates per leaf ...
LEAF_SIZE = 8
#: ... or at this depth, or when a split leaves more than this fraction on one side
MAX_DEPTH = 32
MAX_SHARE = 0.9
#: split thresholds tried per coordinate: these quantiles of the regions' box centres
QUANTILES = (0.3, 0.5, 0.7)


@dataclass(frozen=True)
class ExplicitLawND:
    """A piecewise-affine law on H-polytope regions with a k-d tree for point location.

    Attributes
    ----------
    key : the hash of the problem it solves.  meta : JSON-ready facts (problem, synthesis).
    rows : (sum k_l, p + 1) the rows [a, b] (a theta <= b, unit a) of all regions, region l
        holding rows[row_ptr[l]:row_ptr[l + 1]]; row_ptr : (L + 1,).
    gain : (L, nu, p + 1) law [F, f]: u = F theta + f.
    node_dim : (K,) split coordinate; node_thr : (K,) threshold; node_child : (K, 2) the
        children for theta[dim] < thr and >= thr: >= 0 a node, < 0 the leaf -c - 1.
    leaf_ptr : (nleaves + 1,), leaf_idx : the candidate regions of each leaf (CSR).
    box_lo, box_hi : (p,) the box the tree covers (the state box).
    reg_lo, reg_hi : (L, p) the regions' bounding boxes: a leaf's candidates are first
        narrowed to those whose box holds the state (12 comparisons each in 6-D) before
        their rows are checked.
    """

    key: str
    meta: dict[str, Any]
    rows: Array
    row_ptr: IntArray
    gain: Array
    node_dim: IntArray
    node_thr: Array
    node_child: IntArray
    leaf_ptr: IntArray
    leaf_idx: IntArray
    box_lo: Array
    box_hi: Array
    reg_lo: Array
    reg_hi: Array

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
    ) -> ExplicitLawND:
        """Pack regions into arrays and build the k-d tree.

        Parameters
        ----------
        halfspaces : L pairs (A (k, p), b (k,)) with unit rows.
        gains : (L, nu, p), offsets : (L, nu): u = gains[l] theta + offsets[l].
        bounds : (lo (L, p), hi (L, p)) bounding boxes of the regions.
        box_lo, box_hi : (p,) the state box.
        """
        n_reg = len(halfspaces)
        if n_reg == 0:
            raise SynthesisError("an explicit law needs at least one region")
        rows = np.vstack([np.column_stack([a, b]) for a, b in halfspaces])
        row_ptr = np.zeros(n_reg + 1, dtype=np.int32)
        row_ptr[1:] = np.cumsum([len(b) for _, b in halfspaces])
        gain = np.concatenate([np.asarray(gains, float), np.asarray(offsets, float)[:, :, None]],
                              axis=2)  # fmt: skip
        lo, hi = (np.asarray(x, dtype=float) for x in bounds)
        dims, thrs, child, leaves = _build_tree(lo, hi, np.asarray(box_lo, float),
                                                np.asarray(box_hi, float))  # fmt: skip
        leaf_ptr = np.zeros(len(leaves) + 1, dtype=np.int32)
        leaf_ptr[1:] = np.cumsum([len(v) for v in leaves])
        leaf_idx = (
            np.concatenate(leaves).astype(np.int32) if leaves else np.zeros(0, dtype=np.int32)
        )
        return cls(
            key, meta, rows, row_ptr, gain, np.asarray(dims, dtype=np.int32),
            np.asarray(thrs, float),
            np.asarray(child, dtype=np.int32).reshape(-1, 2), leaf_ptr, leaf_idx,
            np.asarray(box_lo, float), np.asarray(box_hi, float), lo, hi,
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
    def nbytes(self) -> int:
        """Bytes of the arrays that evaluation needs (regions, laws and the tree)."""
        arrays = (self.rows, self.row_ptr, self.gain, self.node_dim, self.node_thr, self.node_child,
                  self.leaf_ptr, self.leaf_idx, self.reg_lo, self.reg_hi)  # fmt: skip
        return int(sum(a.nbytes for a in arrays))

    # ---- evaluation -----------------------------------------------------------------------
    def leaf_of(self, states: Array) -> npt.NDArray[np.int64]:
        """The tree leaf of each state: states (n, p) -> (n,) (every level one numpy step)."""
        x = np.atleast_2d(np.asarray(states, dtype=float))
        node = np.zeros(len(x), dtype=np.int64)
        if len(self.node_dim) == 0:
            return node  # a single leaf (index 0)
        rows = np.arange(len(x))
        active = np.ones(len(x), dtype=bool)
        while np.any(active):
            idx = rows[active]
            nd = node[idx]
            right = x[idx, self.node_dim[nd]] >= self.node_thr[nd]
            node[idx] = self.node_child[nd, right.astype(np.int64)]
            active[idx] = node[idx] >= 0
        return -node - 1

    def locate(self, states: npt.ArrayLike) -> npt.NDArray[np.int64]:
        """Region index of each state, -1 outside the feasible set. states: (n, p) -> (n,)."""
        x = np.atleast_2d(np.asarray(states, dtype=float))
        out = np.full(len(x), -1, dtype=np.int64)
        leaves = self.leaf_of(x)
        order = np.argsort(leaves, kind="stable")
        uniq, start = np.unique(leaves[order], return_index=True)
        stops = np.append(start[1:], len(order))
        for leaf, s0, s1 in zip(uniq, start, stops, strict=True):
            cand = self.leaf_idx[self.leaf_ptr[leaf] : self.leaf_ptr[leaf + 1]]
            if len(cand) == 0:
                continue
            pts = order[s0:s1]
            best, worst = self._best(cand, x[pts])
            ok = worst <= LOCATE_TOL
            out[pts[ok]] = best[ok]
        return out

    def _best(self, cand: IntArray, x: Array) -> tuple[npt.NDArray[np.int64], Array]:
        """The least-violated candidate region of each point x (n, p): (region, violation)."""
        inbox = np.all(
            (self.reg_lo[cand][None] <= x[:, None] + LOCATE_TOL)
            & (self.reg_hi[cand][None] >= x[:, None] - LOCATE_TOL),
            axis=2,
        ).any(axis=0)
        cand = cand[inbox]
        if len(cand) == 0:
            return np.full(len(x), -1, dtype=np.int64), np.full(len(x), np.inf)
        counts = self.row_ptr[cand + 1] - self.row_ptr[cand]
        seg = np.zeros(len(cand), dtype=np.int64)
        seg[1:] = np.cumsum(counts)[:-1]
        idx = np.repeat(self.row_ptr[cand] - seg, counts) + np.arange(int(counts.sum()))
        h = self.rows[idx]
        viol = x @ h[:, :-1].T - h[:, -1]  # (n, rows)
        per = np.maximum.reduceat(viol, seg, axis=1)  # (n, c)
        k = np.argmin(per, axis=1)
        return cand[k].astype(np.int64), per[np.arange(len(x)), k]

    def evaluate(self, states: npt.ArrayLike) -> tuple[Array, npt.NDArray[np.int64]]:
        """The law at a batch of states.

        Parameters
        ----------
        states : (n, p); for the 6-D MPC rows [p_x, dp_x, p_y, dp_y, p_z, dp_z] (m, m/s).

        Returns
        -------
        u : (n, nu) the input (m/s^2 for the 6-D MPC); NaN where outside the feasible set.
        region : (n,) region index, -1 outside.
        """
        x = np.atleast_2d(np.asarray(states, dtype=float))
        reg = self.locate(x)
        g = self.gain[np.maximum(reg, 0)]
        u = np.einsum("nij,nj->ni", g[:, :, :-1], x) + g[:, :, -1]
        u[reg < 0] = np.nan
        return u, reg

    def evaluate_one(self, state: npt.ArrayLike) -> tuple[Array, int]:
        """The law at one state (p,): u (nu,) and the region (-1 outside; u is then NaN).

        The per-step path of a controller: a scalar tree walk, then one batch check.
        """
        x = np.asarray(state, dtype=float).reshape(-1)
        node = 0
        dims, thrs, child = self.node_dim, self.node_thr, self.node_child
        if len(dims):
            while node >= 0:
                node = int(child[node, 1 if x[dims[node]] >= thrs[node] else 0])
            leaf = -node - 1
        else:
            leaf = 0
        cand = self.leaf_idx[self.leaf_ptr[leaf] : self.leaf_ptr[leaf + 1]]
        nu = self.gain.shape[1]
        if len(cand) == 0:
            return np.full(nu, np.nan), -1
        best, worst = self._best(cand, x[None])
        if worst[0] > LOCATE_TOL:
            return np.full(nu, np.nan), -1
        r = int(best[0])
        g = self.gain[r]
        return g[:, :-1] @ x + g[:, -1], r

    # ---- storage --------------------------------------------------------------------------
    _ARRAYS = ("rows", "row_ptr", "gain", "node_dim", "node_thr", "node_child", "leaf_ptr",
               "leaf_idx", "box_lo", "box_hi", "reg_lo", "reg_hi")  # fmt: skip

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


def _build_tree(
    lo: Array, hi: Array, box_lo: Array, box_hi: Array
) -> tuple[list[int], list[float], list[int], list[npt.NDArray[np.int64]]]:
    """A k-d tree over boxes lo, hi (L, p) inside the box [box_lo, box_hi].

    Returns the node split dimensions, thresholds, children (flattened pairs, leaf -c - 1)
    and the candidate list of each leaf. With a single leaf there are no nodes.
    """
    dims: list[int] = []
    thrs: list[float] = []
    child: list[int] = []
    leaves: list[npt.NDArray[np.int64]] = []
    centers = 0.5 * (lo + hi)

    def leaf(idx: npt.NDArray[np.int64]) -> int:
        leaves.append(idx)
        return -len(leaves)

    def split(idx: npt.NDArray[np.int64], nlo: Array, nhi: Array, depth: int) -> int:
        if len(idx) <= LEAF_SIZE or depth >= MAX_DEPTH:
            return leaf(idx)
        # candidate thresholds: quantiles of the box centres, per coordinate (3, p)
        thr = np.quantile(centers[idx], QUANTILES, axis=0)
        mid = 0.5 * (nlo + nhi)
        thr = np.where((thr > nlo) & (thr < nhi), thr, mid)
        n_left = np.sum(lo[idx][:, None, :] < thr[None], axis=0)
        n_right = np.sum(hi[idx][:, None, :] >= thr[None], axis=0)
        score = np.maximum(n_left, n_right)
        flat = int(np.argmin(score))
        qi, d = divmod(flat, score.shape[1])
        if score[qi, d] > MAX_SHARE * len(idx):
            return leaf(idx)
        thr_d = float(thr[qi, d])
        left = idx[lo[idx, d] < thr_d]
        right = idx[hi[idx, d] >= thr_d]
        node = len(dims)
        dims.append(d)
        thrs.append(thr_d)
        child.extend([0, 0])
        lhi, rlo = nhi.copy(), nlo.copy()
        lhi[d], rlo[d] = thr_d, thr_d
        child[2 * node] = split(left, nlo, lhi, depth + 1)
        child[2 * node + 1] = split(right, rlo, nhi, depth + 1)
        return node

    root = split(np.arange(len(lo)), box_lo.copy(), box_hi.copy(), 0)
    if root < 0:  # one leaf: no nodes; leaf_of returns leaf 0
        return [], [], [], leaves
    return dims, thrs, child, leaves

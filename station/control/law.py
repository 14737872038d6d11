"""The explicit law as a value: regions, affine first-input laws, point location, storage.

Pure numpy. Point location uses a uniform grid over the state box (spec section 9): each
cell either lies wholly inside one region (the answer is immediate), touches no region, or
lists the few regions that touch it, which are checked as one vectorized batch. A whole fleet
(or several axes at once, see ``LawSet``) is located in one call.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import numpy as np
import numpy.typing as npt

from station.errors import SynthesisError

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int32]
#: region indices of the location grid: int16 below 32k regions, else int32
Index = npt.NDArray[np.signedinteger[Any]]

FORMAT_VERSION = 1
#: a state within this distance of a region (m, m/s) belongs to it: regions are closed sets
LOCATE_TOL = 1e-9


@dataclass(frozen=True)
class ExplicitLaw:
    """A piecewise-affine law v0(xi) = F_l xi + mu_l on regions R_l = {xi : A_l xi <= b_l}.

    Attributes
    ----------
    key : the hash of the problem it solves.  problem : its parameters (JSON-ready dict).
    hs : (L, mmax, 3) half-planes [a0, a1, b] (a0 p + a1 dp <= b); padded rows are [0, 0, 1].
    gain : (L, 3) law [F0, F1, mu].
    verts, vert_ptr : polygon vertices (sum k, 2), region l has verts[vert_ptr[l]:vert_ptr[l+1]].
    adj_ptr, adj_idx : region adjacency in compressed rows.
    grid_lo (2,), grid_cell (2,), grid_shape (2,), cell_code (ncells,), amb (namb, K):
        the point-location grid (cell_code >= 0: the one region covering the cell, -1: no
        region, <= -2: row -code-2 of ``amb`` lists candidate regions, -1 padded).
    """

    key: str
    problem: dict
    hs: Array
    gain: Array
    verts: Array
    vert_ptr: IntArray
    adj_ptr: IntArray
    adj_idx: IntArray
    grid_lo: Array
    grid_cell: Array
    grid_shape: IntArray
    cell_code: Index
    amb: Index

    # ---- construction ---------------------------------------------------------------------
    @classmethod
    def from_regions(
        cls,
        key: str,
        problem: dict,
        polygons: Sequence[Array],
        halfspaces: Sequence[tuple[Array, Array]],
        gains: Array,
        neighbours: Sequence[set[int]],
        box_lo: Array,
        box_hi: Array,
        cells_per_region: int = 512,
    ) -> ExplicitLaw:
        """Pack regions into arrays and build the point-location grid.

        Parameters
        ----------
        polygons : L arrays (k, 2) counter-clockwise vertices.
        halfspaces : L pairs (A (k, 2), b (k,)).  gains : (L, 3).
        neighbours : L sets of adjacent region indices.
        box_lo, box_hi : (2,) the state box the grid covers.
        """
        n_reg = len(polygons)
        if n_reg == 0:
            raise SynthesisError("an explicit law needs at least one region")
        mmax = max(len(b) for _, b in halfspaces)
        hs = np.zeros((n_reg, mmax, 3))
        hs[:, :, 2] = 1.0
        for i, (a, b) in enumerate(halfspaces):
            hs[i, : len(b), :2] = a
            hs[i, : len(b), 2] = b
        vert_ptr = np.zeros(n_reg + 1, dtype=np.int32)
        vert_ptr[1:] = np.cumsum([len(p) for p in polygons])
        verts = np.vstack(polygons)
        adj_ptr = np.zeros(n_reg + 1, dtype=np.int32)
        adj_ptr[1:] = np.cumsum([len(s) for s in neighbours])
        adj_idx = np.array([j for s in neighbours for j in sorted(s)], dtype=np.int32)
        lo, hi = np.asarray(box_lo, float), np.asarray(box_hi, float)
        span = hi - lo
        n_cells = max(64, cells_per_region * n_reg)
        nx = max(4, round(np.sqrt(n_cells * span[0] / span[1])))
        ny = max(4, round(n_cells / nx))
        shape = np.array([nx, ny], dtype=np.int32)
        cell = span / shape
        code, amb = _build_grid(polygons, halfspaces, lo, cell, shape)
        return cls(
            key, problem, hs, np.asarray(gains, float), verts, vert_ptr, adj_ptr, adj_idx,
            lo, cell, shape, code, amb,
        )  # fmt: skip

    # ---- evaluation -----------------------------------------------------------------------
    @property
    def n_regions(self) -> int:
        return int(self.hs.shape[0])

    @property
    def nbytes(self) -> int:
        """Bytes of the arrays that evaluation needs (regions, laws and the location grid)."""
        index = self.cell_code.nbytes + self.amb.nbytes
        return int(self.hs.nbytes + self.gain.nbytes + index)

    def locate(self, states: npt.ArrayLike) -> IntArray:
        """Region index of each state, -1 outside the feasible set. states: (n, 2) -> (n,)."""
        x = np.atleast_2d(np.asarray(states, dtype=float))
        return _locate(self.hs, self.grid_lo, self.grid_cell, self.grid_shape, self.cell_code,
                       self.amb, x)  # fmt: skip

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
        reg = self.locate(x)
        g = self.gain[np.maximum(reg, 0)]
        u = g[:, 0] * x[:, 0] + g[:, 1] * x[:, 1] + g[:, 2]
        u[reg < 0] = np.nan
        return u, reg

    def evaluate_sequential(self, states: npt.ArrayLike) -> tuple[Array, IntArray]:
        """The paper's point location: try every region in turn, state by state (baseline)."""
        x = np.atleast_2d(np.asarray(states, dtype=float))
        u = np.full(len(x), np.nan)
        reg = np.full(len(x), -1, dtype=np.int32)
        a, b = self.hs[:, :, :2], self.hs[:, :, 2]
        for i, xi in enumerate(x):
            for r in range(self.n_regions):
                if np.all(a[r] @ xi <= b[r] + LOCATE_TOL):
                    reg[i] = r
                    u[i] = self.gain[r, :2] @ xi + self.gain[r, 2]
                    break
        return u, reg

    def digest(self) -> str:
        """A hash of the law's content (regions and gains), 16 hex digits.

        ``key`` names the problem; the digest names the law, so a law synthesized differently
        for the same key (an algorithm change) is told apart.
        """
        h = hashlib.sha256()
        for arr in (self.hs, self.gain):
            h.update(np.ascontiguousarray(arr, dtype=np.float64).tobytes())
        return h.hexdigest()[:16]

    def region_polygon(self, i: int) -> Array:
        """(k, 2) vertices of region i."""
        return self.verts[self.vert_ptr[i] : self.vert_ptr[i + 1]]

    def neighbours(self, i: int) -> IntArray:
        return self.adj_idx[self.adj_ptr[i] : self.adj_ptr[i + 1]]

    # ---- storage --------------------------------------------------------------------------
    _ARRAYS = ("hs", "gain", "verts", "vert_ptr", "adj_ptr", "adj_idx", "grid_lo", "grid_cell",
               "grid_shape", "cell_code", "amb")  # fmt: skip

    def save(self, path: str | os.PathLike) -> Path:
        """Write the law to an ``.npz`` file (atomically: a partial file never has the name)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        meta = json.dumps({"format": FORMAT_VERSION, "key": self.key, "problem": self.problem})
        buf = io.BytesIO()
        np.savez_compressed(buf, meta=np.array(meta), **{k: getattr(self, k) for k in self._ARRAYS})
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_bytes(buf.getvalue())
        tmp.replace(path)
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> ExplicitLaw:
        """Read a law written by ``save``; raises SynthesisError for another format version."""
        with np.load(Path(path), allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            if meta.get("format") != FORMAT_VERSION:
                raise SynthesisError(f"{path}: law file format {meta.get('format')} is not "
                                     f"{FORMAT_VERSION}")  # fmt: skip
            arrays = {k: z[k] for k in cls._ARRAYS}
        return cls(key=meta["key"], problem=meta["problem"], **arrays)


class LawSet:
    """Several laws located as one batch (e.g. the three axes of a fleet).

    ``evaluate(states)`` with states (n_laws, n, 2) returns u (n_laws, n) and region (n_laws, n).
    """

    def __init__(self, laws: Sequence[ExplicitLaw]) -> None:
        self.laws = list(laws)
        kmax = max(law.amb.shape[1] for law in self.laws)
        mmax = max(law.hs.shape[1] for law in self.laws)
        hs_parts, gain_parts, code_parts, amb_parts = [], [], [], []
        self._reg_off, self._cell_off = [], []
        reg_off = cell_off = amb_off = 0
        for law in self.laws:
            hs = np.zeros((law.n_regions, mmax, 3))
            hs[:, :, 2] = 1.0
            hs[:, : law.hs.shape[1]] = law.hs
            hs_parts.append(hs)
            gain_parts.append(law.gain)
            code = law.cell_code.astype(np.int64)
            code = np.where(code >= 0, code + reg_off, np.where(code == -1, -1, code - amb_off))
            code_parts.append(code)
            amb = np.full((law.amb.shape[0], kmax), -1, dtype=np.int64)
            amb[:, : law.amb.shape[1]] = np.where(law.amb >= 0, law.amb + reg_off, -1)
            amb_parts.append(amb)
            self._reg_off.append(reg_off)
            self._cell_off.append(cell_off)
            reg_off += law.n_regions
            cell_off += len(law.cell_code)
            amb_off += law.amb.shape[0]
        self.hs = np.concatenate(hs_parts)
        self.gain = np.concatenate(gain_parts)
        self.code = np.concatenate(code_parts)
        self.amb = np.concatenate(amb_parts) if amb_off else np.full((0, kmax), -1, np.int64)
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
        if self._n != n:
            self._rep = (np.repeat(self.lo, n, axis=0), np.repeat(self.cell, n, axis=0),
                         np.repeat(self.shape, n, axis=0), np.repeat(self.cell_off, n),
                         np.repeat(self.reg_off, n))  # fmt: skip
            self._n = n
        lo, cell, shape, off, roff = self._rep
        flat = x.reshape(-1, 2)
        reg = _locate_multi(self.hs, lo, cell, shape, off, self.code, self.amb, flat)
        g = self.gain[np.maximum(reg, 0)]
        u = g[:, 0] * flat[:, 0] + g[:, 1] * flat[:, 1] + g[:, 2]
        u[reg < 0] = np.nan
        local = np.where(reg >= 0, reg - roff, -1)
        return u.reshape(n_laws, n), local.reshape(n_laws, n)


def _cell_of(
    x: Array, lo: Array, cell: Array, shape: npt.NDArray
) -> tuple[npt.NDArray, npt.NDArray]:
    ij = np.floor((x - lo) / cell).astype(np.int64)
    # a state on the far edge of the box belongs to the last cell
    on_edge = (ij == shape) & (x <= lo + cell * shape + LOCATE_TOL)
    ij = np.where(on_edge, ij - 1, ij)
    inside = np.all((ij >= 0) & (ij < shape), axis=1)
    flat = np.where(inside, ij[:, 0] * shape[..., 1] + ij[:, 1], 0)
    return flat, inside


def _check_candidates(hs: Array, x: Array, cands: npt.NDArray) -> npt.NDArray:
    """The first of each state's candidate regions (n, K) that holds it, -1 for none."""
    h = hs[np.maximum(cands, 0)]  # (n, K, m, 3)
    viol = (h[..., 0] * x[:, None, None, 0] + h[..., 1] * x[:, None, None, 1] - h[..., 2]).max(-1)
    ok = (viol <= LOCATE_TOL) & (cands >= 0)
    first = np.argmax(ok, axis=1)
    found = ok[np.arange(len(x)), first]
    return np.where(found, cands[np.arange(len(x)), first], -1)


def _locate(hs, lo, cell, shape, code, amb, x):  # type: ignore[no-untyped-def]
    return _locate_multi(hs, lo, cell, shape, 0, code, amb, x).astype(np.int32)


def _locate_multi(hs, lo, cell, shape, off, code, amb, x):  # type: ignore[no-untyped-def]
    flat, inside = _cell_of(x, lo, cell, shape)
    c = np.where(inside, code[flat + off], -1).astype(np.int64)
    ambig = np.flatnonzero(c <= -2)
    if len(ambig):
        c[ambig] = _check_candidates(hs, x[ambig], amb[-c[ambig] - 2])
    return c


def _build_grid(
    polygons: Sequence[Array],
    halfspaces: Sequence[tuple[Array, Array]],
    lo: Array,
    cell: Array,
    shape: IntArray,
) -> tuple[Index, Index]:
    """Per cell: the one region that covers it, none, or the list of regions that touch it.

    Region indices are int16 for laws of fewer than 32k regions, int32 otherwise.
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
    kmax = int(count.max()) if len(count) else 1
    # region indices fit 16 bits for laws of up to 32k regions: half the index storage
    small = len(polygons) < 2**15 - 1 and len(amb_cells) < 2**15 - 2
    itype = np.int16 if small else np.int32
    amb = np.full((len(amb_cells), kmax), -1, dtype=itype)
    row = np.repeat(np.arange(len(amb_cells)), count)
    col = np.arange(len(cells)) - np.repeat(start, count)
    amb[row, col] = regs
    code = np.full(nx * ny, -1, dtype=itype)
    code[covering >= 0] = covering[covering >= 0]
    code[amb_cells] = -2 - np.arange(len(amb_cells))
    return cast(Index, code), cast(Index, amb)

"""Multi-parametric QP in an n-D parameter: the explicit solution of the 6-D MPC.

Pure numpy/scipy plus daqp (used both as the QP solver at seed points and as a small dense
LP solver: one LP of 7 variables and ~150 rows takes ~30 us in daqp against ~3 ms through
``scipy.optimize.linprog``, and a region needs ~100 of them). The method is the n-D analogue
of ``station.control.mpqp`` without polygon geometry (spec section 9):

* For an active set W with linearly independent rows (LICQ), the KKT conditions give the
  optimizer z(theta) and the multipliers lambda(theta) as affine functions of theta. The
  critical region is { theta : the inactive rows hold (primal), lambda_W(theta) >= 0 (dual),
  D theta <= d (the state box) }: an H-polytope.
* A region is kept when its Chebyshev ball has a radius above ``MIN_RADIUS`` (full
  dimension). Its minimal H-representation comes from one LP per row: the Chebyshev ball of
  the row's facet { theta in R : a_i theta = b_i }; a row whose facet ball is empty or of zero
  radius is redundant. The same LP gives the facet's centre, a point well inside the facet.
* Exploration steps just across every primal or dual facet (facet centre + ``STEP`` along
  the normal). The neighbour is first guessed combinatorially: W + {i} across a primal facet
  of row i, W - {j} across a dual facet of j (Arnstrom and Axehill); the guess is accepted
  when the KKT conditions of the guess hold at the stepped point (a certificate: that active
  set is then optimal there). Otherwise a QP is solved there by daqp and the region is built
  from its optimal active set: the strictly active rows, all active rows, all active rows but
  one, or the linearly independent support of a non-negative least-squares multiplier (the
  degenerate cases where LICQ fails; Tondel, Johansen and Bemporad 2003).
* Visited active sets are remembered (with their region or "not a region"), so each active
  set is built once. After the queue drains, sampled QP-feasible states that no region holds
  seed more exploration (coverage repair).

Long runs: ``progress`` is called every ``report_every`` processed regions with the counts;
``checkpoint`` (a path) receives the whole exploration state every ``checkpoint_every_s``
seconds and on KeyboardInterrupt, atomically; ``resume=True`` continues from it.
The exploration is deterministic (a FIFO queue), so a resumed run gives the same law as an
uninterrupted one. Wall time is read (``time.perf_counter``) only for the reported elapsed
seconds and the checkpoint interval; nothing computed depends on it.
"""

from __future__ import annotations

import hashlib
import pickle
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import daqp
import numpy as np
import numpy.typing as npt
from scipy.linalg import cho_factor, cho_solve
from scipy.optimize import linprog, nnls

from station.control.mpc import CondensedQP
from station.control.online import ParametricQP
from station.errors import SynthesisError

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

#: regions whose Chebyshev ball is thinner than this (state units: m, m/s) are not kept
MIN_RADIUS = 1e-7
#: a row whose facet ball is below this radius is redundant (it touches the region at most
#: in a lower-dimensional face)
FACET_RADIUS = 1e-9
#: distance stepped across a facet (m or m/s), capped at half the facet's ball radius so
#: that the stepped point crosses that facet alone
STEP = 1e-6
#: a point satisfies an H-representation when every unit-normal row holds within this
INSIDE_TOL = 1e-9
#: smallest pivot ratio of the Cholesky factor of G_W H^-1 G_W' accepted as independent rows
LICQ_TOL = 1e-7
#: multipliers above this (relative to the largest) count as strictly active
ACTIVE_TOL = 1e-9
#: checkpoint file format
CHECKPOINT_VERSION = 1


_EMPTY = np.zeros((0, 0))


# ---- small dense LPs ------------------------------------------------------------------------
_NEG_INF = -1e30


def _daqp_lp(
    c: Array, a: Array, bu: Array, bl: Array, sense: npt.NDArray[np.int32]
) -> tuple[Array | None, int]:
    """max c'x s.t. bl <= a x <= bu (rows with sense 5 are equalities) by daqp: (x, flag)."""
    n = len(c)
    x, _, flag, _ = daqp.solve(
        np.zeros((n, n)), -c, a, bu, bl, sense, eps_prox=1e-1, primal_tol=1e-12
    )
    return (np.asarray(x, dtype=float) if flag == 1 else None), int(flag)


def _highs_lp(
    c: Array, a: Array, b: Array, a_eq: Array | None = None, b_eq: Array | None = None
) -> tuple[Array, float] | None:
    """max c'x s.t. a x <= b, a_eq x = b_eq by HiGHS; None when infeasible."""
    res = linprog(
        -c, A_ub=a, b_ub=b, A_eq=a_eq, b_eq=b_eq, bounds=[(None, None)] * len(c), method="highs"
    )
    if res.status == 2:
        return None
    if res.status != 0:
        raise SynthesisError(f"LP failed in daqp and HiGHS: {res.message}")
    return np.asarray(res.x, dtype=float), float(-res.fun)


def lp_max(c: Array, a: Array, b: Array) -> tuple[Array, float] | None:
    """max c'x s.t. a x <= b (bounded by the caller); None when infeasible.

    daqp's proximal-point LP mode first (~30 us for 7 variables and 150 rows); HiGHS
    (scipy) confirms whatever daqp does not solve, so an "infeasible" is never daqp's alone.

    Parameters
    ----------
    c : (n,).  a : (m, n), b : (m,).

    Returns
    -------
    (x (n,), c'x) or None.
    """
    c = np.ascontiguousarray(c, dtype=float)
    x, _ = _daqp_lp(
        c,
        np.ascontiguousarray(a, dtype=float),
        np.ascontiguousarray(b, dtype=float),
        np.full(len(b), _NEG_INF),
        np.zeros(len(b), dtype=np.int32),
    )
    if x is not None:
        return x, float(c @ x)
    return _highs_lp(c, a, b)


def chebyshev_ball(a: Array, b: Array, r_max: float = 1.0) -> tuple[Array, float] | None:
    """Centre (n,) and radius of the largest ball (capped at r_max) in { x : a x <= b }.

    ``a`` has unit rows. None when the set is empty.
    """
    n = a.shape[1]
    rows = np.vstack([np.column_stack([a, np.ones(len(b))]), np.eye(1, n + 1, n)])
    c = np.zeros(n + 1)
    c[n] = 1.0
    sol = lp_max(c, rows, np.concatenate([b, [r_max]]))
    if sol is None:
        return None
    return sol[0][:n], float(sol[0][n])


def bounding_box_lp(a: Array, b: Array) -> tuple[Array, Array]:
    """lo (n,), hi (n,) of the bounded, non-empty set { x : a x <= b } (2 n LPs)."""
    n = a.shape[1]
    lo, hi = np.empty(n), np.empty(n)
    eye = np.eye(n)
    for k in range(n):
        up, dn = lp_max(eye[k], a, b), lp_max(-eye[k], a, b)
        if up is None or dn is None:
            raise SynthesisError("bounding box of an empty region")
        hi[k], lo[k] = up[1], -dn[1]
    return lo, hi


def irredundant_facets(
    a: Array, b: Array, r_max: float = 1.0, known: npt.NDArray[np.bool_] | None = None
) -> tuple[npt.NDArray[np.bool_], Array, Array]:
    """The irredundant rows of a full-dimensional bounded { x : a x <= b } and their facets.

    Row i is redundant when max a_i x over the other rows (row i relaxed by 1, which keeps
    the LP feasible and bounded) does not exceed b_i + ``FACET_RADIUS``; rows found redundant
    are dropped from later LPs (exact: they do not change the set). For each irredundant row
    a second LP gives the Chebyshev ball of its facet, measured inside the hyperplane.

    Parameters
    ----------
    a : (k, n) unit rows, b : (k,).
    known : (k,) rows already known to be irredundant: their first LP is skipped.

    Returns
    -------
    keep : (k,) bool.  points : (k, n) facet centres.  radius : (k,) facet ball radii
    (zero where not kept or where the facet is thinner than ``FACET_RADIUS``).
    """
    k, n = a.shape
    a = np.ascontiguousarray(a, dtype=float)
    bu = np.array(b, dtype=float)
    bl = np.full(k, _NEG_INF)
    sense = np.zeros(k, dtype=np.int32)
    keep = np.ones(k, dtype=bool)
    pts = np.zeros((k, n))
    rad = np.zeros(k)
    gram = np.clip(a @ a.T, -1.0, 1.0)
    # the facet LP: variables (x, r); rows [a_j, |proj_i a_j|] and the cap r <= r_max
    fa = np.zeros((k + 1, n + 1))
    fa[:k, :n] = a
    fa[k, n] = 1.0
    fbu = np.append(bu, r_max)
    fbl = np.append(bl, _NEG_INF)
    fsense = np.zeros(k + 1, dtype=np.int32)
    fc = np.zeros(n + 1)
    fc[n] = 1.0
    for i in range(k):
        if known is not None and known[i]:
            top = np.inf
        else:
            bu[i] += 1.0
            x, _ = _daqp_lp(a[i].copy(), a, bu, bl, sense)
            bu[i] -= 1.0
            if x is not None:
                top = float(a[i] @ x)
            else:
                rows = np.flatnonzero(keep)
                sol = _highs_lp(a[i], a[rows], bu[rows] + (rows == i))
                top = np.inf if sol is None else sol[1]
        if top <= b[i] + FACET_RADIUS:
            keep[i] = False
            bu[i] = 1e30  # drop it from later LPs
            fbu[i] = 1e30
            continue
        fa[:k, n] = np.sqrt(1.0 - gram[i] ** 2)
        fa[i, n] = 0.0
        fsense[i], fbl[i] = 5, b[i]
        xf, _ = _daqp_lp(fc, fa, fbu, fbl, fsense)
        fsense[i], fbl[i] = 0, _NEG_INF
        if xf is None:
            rows = np.flatnonzero(keep & (np.arange(k) != i))
            sol = _highs_lp(fc, np.vstack([fa[rows], fa[k]]), np.append(fbu[rows], r_max),
                            fa[i : i + 1], b[i : i + 1])  # fmt: skip
            if sol is None:
                continue  # numerically a lower-dimensional face: kept as a row, not crossed
            xf = sol[0]
        pts[i], rad[i] = xf[:n], max(float(xf[n]), 0.0)
    return keep, pts, rad


# ---- regions --------------------------------------------------------------------------------
@dataclass
class RegionND:
    """One critical region in the parameter space (dimension p).

    Attributes
    ----------
    active : the active set (row indices of G).
    A : (k, p) unit normals, b : (k,) offsets: the irredundant rows A theta <= b.
    labels : (k,) what made each row: i < m primal row i, m <= c < 2m the multiplier of row
        c - m, 2m + j the parameter row j of D theta <= d.
    zF : (nz, p), zf : (nz,) the optimizer z = zF theta + zf on the region (the first input
        only, z[:nu], when ``nu`` is given to ``solve_mpqp_nd``).
    center : (p,) Chebyshev centre, radius : its radius.
    facet_points : (k, p) the centre of each facet's ball; facet_radius : (k,) its radius
        (both emptied once the region has been explored).
    lo, hi : (p,) bounding box.
    """

    active: tuple[int, ...]
    A: Array
    b: Array
    labels: IntArray
    zF: Array
    zf: Array
    center: Array
    radius: float
    facet_points: Array
    facet_radius: Array
    lo: Array
    hi: Array


@dataclass
class _Affine:
    """The KKT solution of one active set, with its (redundant) region rows."""

    active: tuple[int, ...]
    rows: Array
    rhs: Array
    labels: IntArray
    zF: Array
    zf: Array


class ProblemData:
    """Precomputed products of a condensed QP (the KKT system in reduced form).

    Parameters
    ----------
    qp : the condensed QP: H (nz, nz), F (nz, p), G (m, nz), w (m,), S (m, p), D (k, p), d (k,).
    nu : how many leading entries of z the regions keep the law of (default all).
    """

    def __init__(self, qp: CondensedQP, nu: int | None = None) -> None:
        self.qp = qp
        self.nu = qp.H.shape[0] if nu is None else nu
        h_chol = cho_factor(qp.H)
        self.HinvF = cho_solve(h_chol, qp.F)
        self.HinvGt = cho_solve(h_chol, qp.G.T)
        self.M = qp.G @ self.HinvGt
        self.ST = self.qp.G @ self.HinvF + qp.S
        self.m = len(qp.w)
        self.p = qp.F.shape[1]
        self._rows = np.arange(self.m)
        self._box_labels = 2 * self.m + np.arange(len(qp.d))
        self.online = ParametricQP(qp)
        dn = np.linalg.norm(qp.D, axis=1)
        self.D, self.d = qp.D / dn[:, None], qp.d / dn
        # The state box of the parameter rows (D is a box in the station's problems; the
        # bounding box is computed in general).
        self.box_lo, self.box_hi = bounding_box_lp(self.D, self.d)

    def fingerprint(self) -> str:
        """A hash of the QP data: a checkpoint or law belongs to exactly one problem."""
        h = hashlib.sha256()
        for arr in (self.qp.H, self.qp.F, self.qp.G, self.qp.w, self.qp.S, self.qp.D, self.qp.d):
            h.update(np.ascontiguousarray(arr, dtype=np.float64).tobytes())
        return h.hexdigest()[:16]

    def affine(self, active: tuple[int, ...]) -> _Affine | None:
        """The affine optimizer and region rows of an active set; None when LICQ fails."""
        qp, m = self.qp, self.m
        w_idx = np.array(active, dtype=np.int64)
        if len(w_idx):
            mww = self.M[np.ix_(w_idx, w_idx)]
            try:
                low = np.linalg.cholesky(mww)
            except np.linalg.LinAlgError:
                return None
            dg = np.abs(np.diag(low))
            if dg.min() < LICQ_TOL * dg.max():
                return None
            rhs = np.column_stack([qp.w[w_idx], self.ST[w_idx]])
            # lambda(theta) = lam[:, 1:] theta + lam[:, 0]
            lam = -np.linalg.solve(low.T, np.linalg.solve(low, rhs))
            mw = self.M[:, w_idx]
            sl_lin = -self.ST - mw @ lam[:, 1:]
            sl_c = -qp.w - mw @ lam[:, 0]
            zF = -(self.HinvF + self.HinvGt[:, w_idx] @ lam[:, 1:])
            zf = -(self.HinvGt[:, w_idx] @ lam[:, 0])
        else:
            lam = np.empty((0, self.p + 1))
            sl_lin, sl_c = -self.ST, -qp.w
            zF, zf = -self.HinvF, np.zeros(qp.H.shape[0])
        mask = np.ones(m, dtype=bool)
        mask[w_idx] = False
        inactive = self._rows[mask]
        rows = np.vstack([sl_lin[mask], -lam[:, 1:], self.D])
        rhs = np.concatenate([-sl_c[mask], lam[:, 0], self.d])
        labels = np.concatenate([inactive, m + w_idx, self._box_labels])
        nrm = np.sqrt(np.einsum("ij,ij->i", rows, rows))
        zero = nrm <= 1e-12
        if np.any(zero):
            if np.any(rhs[zero] < -INSIDE_TOL):
                # 0 <= b < 0: empty (e.g. a multiplier identically negative)
                return _Affine(active, np.zeros((1, self.p)), np.array([-1.0]),
                               self._box_labels[:1], zF, zf)  # fmt: skip
            rows, rhs, labels, nrm = rows[~zero], rhs[~zero], labels[~zero], nrm[~zero]
        rows, rhs = rows / nrm[:, None], rhs / nrm
        return _Affine(active, rows, rhs, labels, zF, zf)

    def holds(self, aff: _Affine, theta: Array, tol: float = INSIDE_TOL) -> bool:
        """The KKT conditions of ``aff`` hold at theta (primal and dual rows, the state box)."""
        return bool(np.all(aff.rows @ theta <= aff.rhs + tol))

    def region(self, aff: _Affine) -> RegionND | None:
        """The full-dimensional critical region of an active set, minimal H-rep; or None."""
        rows, rhs, labels = aff.rows, aff.rhs, aff.labels
        # Rows that cannot bind inside the state box are redundant without an LP.
        mid, half = 0.5 * (self.box_hi + self.box_lo), 0.5 * (self.box_hi - self.box_lo)
        is_box = labels >= 2 * self.m
        cheap = (rows @ mid + np.abs(rows) @ half <= rhs - INSIDE_TOL) & ~is_box
        rows, rhs, labels = rows[~cheap], rhs[~cheap], labels[~cheap]
        # Exact duplicates (a weakly active row appears as primal and dual row): keep one.
        key = np.round(np.column_stack([rows, rhs]), 10)
        _, first = np.unique(key, axis=0, return_index=True)
        first = np.sort(first)
        rows, rhs, labels = rows[first], rhs[first], labels[first]
        ball = chebyshev_ball(rows, rhs)
        if ball is None or ball[1] < MIN_RADIUS:
            return None
        center, radius = ball
        keep, pts, rad = irredundant_facets(rows, rhs)
        a_k, b_k = rows[keep], rhs[keep]
        lo, hi = bounding_box_lp(a_k, b_k)
        return RegionND(
            aff.active, a_k, b_k, labels[keep], aff.zF[: self.nu], aff.zf[: self.nu], center,
            radius, pts[keep],
            rad[keep], lo, hi,
        )  # fmt: skip

    def solve(self, theta: Array) -> tuple[Array, Array] | None:
        """The QP at theta: (z (nz,), lambda (m,)), or None when infeasible."""
        res = self.online.solve(theta)
        return (res.z, res.lam) if res.ok else None

    def candidates_at(self, theta: Array) -> list[tuple[int, ...]]:
        """Active sets to try for the region that holds theta (see the module docstring)."""
        sol = self.solve(theta)
        if sol is None:
            return []
        z, lam = sol
        qp = self.qp
        scale = max(1.0, float(np.abs(lam).max()))
        strong = tuple(int(i) for i in np.flatnonzero(lam > ACTIVE_TOL * scale))
        slack = qp.G @ z - qp.w - qp.S @ theta
        weak = tuple(int(i) for i in np.flatnonzero(slack > -1e-9))
        out = [strong, weak]
        if len(weak) > len(strong):
            out += [tuple(i for i in weak if i != drop) for drop in weak]
        if weak:
            grad = qp.H @ z + qp.F @ theta
            lam_w, _ = nnls(qp.G[list(weak)].T, -grad)
            out.append(tuple(w for w, lw in zip(weak, lam_w, strict=True) if lw > 1e-12))
        seen: set[tuple[int, ...]] = set()
        return [c for c in out if not (c in seen or seen.add(c))]  # type: ignore[func-returns-value]


# ---- exploration ----------------------------------------------------------------------------
@dataclass
class Progress:
    """What the exploration has done so far (passed to the progress callback)."""

    regions: int
    queue: int
    processed: int
    qp_solves: int
    fast_steps: int
    elapsed_s: float
    phase: str = "explore"


@dataclass
class MPQPSolutionND:
    """The regions of the explicit law and what the exploration did."""

    regions: list[RegionND]
    qp_solves: int
    fast_steps: int
    unresolved_facets: int
    repairs: int
    elapsed_s: float
    fingerprint: str


@dataclass
class _State:
    """Everything the exploration needs to continue: what a checkpoint holds."""

    fingerprint: str
    regions: list[RegionND] = field(default_factory=list)
    visited: dict[tuple[int, ...], int] = field(default_factory=dict)
    queue: deque[int] = field(default_factory=deque)
    processed: int = 0
    qp_solves: int = 0
    fast_steps: int = 0
    unresolved: int = 0
    repairs: int = 0
    repair_round: int = 0
    elapsed_s: float = 0.0


def save_checkpoint(path: str | Path, state: _State) -> None:
    """Write the exploration state atomically (a partial file never has the name)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("wb") as fh:
        pickle.dump({"version": CHECKPOINT_VERSION, "state": state}, fh, protocol=5)
    tmp.replace(path)


def load_checkpoint(path: str | Path, fingerprint: str) -> _State:
    """Read a checkpoint of the same problem; raises SynthesisError otherwise."""
    with Path(path).open("rb") as fh:
        blob = pickle.load(fh)  # noqa: S301 -- our own file, written by save_checkpoint
    if not isinstance(blob, dict) or blob.get("version") != CHECKPOINT_VERSION:
        raise SynthesisError(f"{path}: not a checkpoint of version {CHECKPOINT_VERSION}")
    state = blob["state"]
    if not isinstance(state, _State) or state.fingerprint != fingerprint:
        raise SynthesisError(f"{path}: the checkpoint belongs to another problem")
    return state


def solve_mpqp_nd(
    qp: CondensedQP,
    *,
    nu: int | None = None,
    progress: Callable[[Progress], None] | None = None,
    report_every: int = 200,
    checkpoint: str | Path | None = None,
    checkpoint_every_s: float = 300.0,
    resume: bool = False,
    repair_samples: int = 4000,
    repair_rounds: int = 3,
    seed: int = 0,
) -> MPQPSolutionND:
    """Compute every full-dimensional critical region of a condensed mpQP.

    Parameters
    ----------
    qp : the condensed QP (parameter dimension p, e.g. 6 for the 6-D MPC).
    nu : keep the law of z[:nu] only (the first input); default the whole z.
    progress : called every ``report_every`` processed regions (and at the end of each
        phase) with a ``Progress``; it may raise KeyboardInterrupt to stop the run.
    checkpoint : where the exploration state is saved every ``checkpoint_every_s`` seconds
        (between two regions; the state grows to hundreds of MB on a long run, so saving
        is by time, not by count) and on KeyboardInterrupt (then re-raised).
    resume : continue from ``checkpoint`` when it exists.
    repair_samples, repair_rounds, seed : coverage repair: sampled states in the state box
        where the QP is feasible but no region holds them seed more exploration.

    Returns
    -------
    MPQPSolutionND.

    Raises
    ------
    SynthesisError when the origin-side seed gives no region; KeyboardInterrupt after saving.
    """
    data = ProblemData(qp, nu)
    fp = data.fingerprint()
    if resume and checkpoint is not None and Path(checkpoint).exists():
        st = load_checkpoint(checkpoint, fp)
    else:
        st = _State(fp)
    t_start = time.perf_counter() - st.elapsed_s

    def report(phase: str) -> None:
        if progress is not None:
            st.elapsed_s = time.perf_counter() - t_start
            progress(
                Progress(len(st.regions), len(st.queue), st.processed, st.qp_solves,
                         st.fast_steps, st.elapsed_s, phase)
            )  # fmt: skip

    last_save = [time.perf_counter()]

    def save() -> None:
        if checkpoint is not None:
            st.elapsed_s = time.perf_counter() - t_start
            save_checkpoint(checkpoint, st)
            last_save[0] = time.perf_counter()

    def add(aff: _Affine) -> int:
        """Build, record and queue the region of an active set; its index or -1."""
        reg = data.region(aff)
        if reg is None:
            st.visited[aff.active] = -1
            return -1
        st.visited[aff.active] = len(st.regions)
        st.regions.append(reg)
        st.queue.append(len(st.regions) - 1)
        return len(st.regions) - 1

    def resolve(theta: Array) -> bool:
        """Find (and add when new) the region holding theta from a QP solve there."""
        st.qp_solves += 1
        for cand in data.candidates_at(theta):
            known = st.visited.get(cand)
            if known is not None:
                if known >= 0 and inside(st.regions[known], theta):
                    return True
                continue
            aff = data.affine(cand)
            if aff is None or not data.holds(aff, theta):
                continue
            if add(aff) >= 0:
                return True
        return False

    def process(j: int) -> None:
        src = st.regions[j]
        m = data.m
        for e in range(len(src.b)):
            lab = int(src.labels[e])
            if lab >= 2 * m:
                continue  # the state box: the boundary of the parameter set
            if src.facet_radius[e] < FACET_RADIUS:
                st.unresolved += 1
                continue  # too thin to step across: left to the coverage repair
            step = min(STEP, 0.5 * float(src.facet_radius[e]))
            out = src.facet_points[e] + step * src.A[e]
            if np.any(data.D @ out > data.d):
                continue
            cand = (
                tuple(sorted(set(src.active) | {lab}))
                if lab < m
                else tuple(i for i in src.active if i != lab - m)
            )
            known = st.visited.get(cand)
            if known is not None and known >= 0:
                if inside(st.regions[known], out):
                    continue
            elif known is None:
                aff = data.affine(cand)
                if aff is not None and data.holds(aff, out):
                    st.fast_steps += 1
                    if add(aff) >= 0:
                        continue
            if data.solve(out) is None:
                continue  # outside the feasible set
            ok = resolve(out)
            for k in (10.0, 100.0):
                if ok:
                    break
                ok = resolve(src.facet_points[e] + k * step * src.A[e])
            if not ok:
                st.unresolved += 1
        # facet centres are only needed to explore: free them (memory, checkpoint size)
        src.facet_points = _EMPTY
        src.facet_radius = _EMPTY.reshape(0)

    def drain() -> None:
        while st.queue:
            j = st.queue[0]
            n_reg = len(st.regions)
            snap = (st.qp_solves, st.fast_steps, st.unresolved)
            try:
                process(j)
            except KeyboardInterrupt:
                # roll back the partly processed region so the checkpoint is consistent
                for reg in st.regions[n_reg:]:
                    st.visited.pop(reg.active, None)
                del st.regions[n_reg:]
                while st.queue and st.queue[-1] >= n_reg:
                    st.queue.pop()
                st.visited = {k: v for k, v in st.visited.items() if v < n_reg}
                st.qp_solves, st.fast_steps, st.unresolved = snap
                raise
            st.queue.popleft()
            st.processed += 1
            if st.processed % report_every == 0:
                report("explore")
            if checkpoint is not None and time.perf_counter() - last_save[0] > checkpoint_every_s:
                save()

    try:
        if not st.regions:
            origin = 0.5 * (data.box_lo + data.box_hi)
            if not resolve(origin):
                raise SynthesisError(
                    f"no critical region found at the seed theta = {origin.tolist()}"
                )
        drain()
        while st.repair_round < repair_rounds:
            # one generator per round: a resumed run draws the same points
            rng = np.random.default_rng([seed, st.repair_round])
            pts = data.box_lo + (data.box_hi - data.box_lo) * rng.random((repair_samples, data.p))
            holes = uncovered(data, st.regions, pts)
            report("repair")
            for pt in holes:
                if locate_brute(st.regions, pt[None])[0] < 0 and resolve(pt):
                    st.repairs += 1
                    drain()
            st.repair_round += 1
            if not holes:
                break
    except KeyboardInterrupt:
        save()
        raise
    st.elapsed_s = time.perf_counter() - t_start
    report("done")
    if checkpoint is not None:
        save()
    return MPQPSolutionND(
        st.regions, st.qp_solves, st.fast_steps, st.unresolved, st.repairs, st.elapsed_s, fp
    )


def inside(reg: RegionND, theta: Array, tol: float = INSIDE_TOL) -> bool:
    """theta (p,) lies in the closed region (within ``tol`` of every row)."""
    return bool(np.all(reg.A @ theta <= reg.b + tol))


def locate_brute(regions: list[RegionND], pts: Array, tol: float = INSIDE_TOL) -> IntArray:
    """Index of the first region holding each point, -1 when none (checks every region).

    pts : (n, p) -> (n,). For verification and the coverage repair; laws use a tree.
    """
    out = np.full(len(pts), -1, dtype=np.int64)
    if not regions:
        return out
    lo = np.array([r.lo for r in regions])
    hi = np.array([r.hi for r in regions])
    for k, x in enumerate(pts):
        cand = np.flatnonzero(np.all((lo <= x + tol) & (hi >= x - tol), axis=1))
        for j in cand:
            r = regions[j]
            if np.all(r.A @ x <= r.b + tol):
                out[k] = j
                break
    return out


def uncovered(data: ProblemData, regions: list[RegionND], pts: Array) -> list[Array]:
    """The points (p,) of ``pts`` (n, p) where the QP is feasible and no region holds them."""
    holes = []
    by_active = {r.active: j for j, r in enumerate(regions)}
    for x in pts:
        sol = data.solve(x)
        if sol is None:
            continue
        z, lam = sol
        scale = max(1.0, float(np.abs(lam).max()))
        strong = tuple(int(i) for i in np.flatnonzero(lam > ACTIVE_TOL * scale))
        j = by_active.get(strong)
        if j is not None and np.all(regions[j].A @ x <= regions[j].b + INSIDE_TOL):
            continue
        if locate_brute(regions, x[None])[0] >= 0:
            continue
        holes.append(x)
    return holes


def first_input(sol: MPQPSolutionND, nu: int) -> tuple[Array, Array]:
    """Gains (L, nu, p) and offsets (L, nu) of the first input u_0 = z[:nu] per region.

    (The solve must have kept at least nu entries: ``solve_mpqp_nd(..., nu)``.)
    """
    gains = np.array([r.zF[:nu] for r in sol.regions])
    offs = np.array([r.zf[:nu] for r in sol.regions])
    return gains, offs

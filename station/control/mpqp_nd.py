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
* Fewer LPs: the region's bounding box comes first (2p LPs); rows that hold strictly on
  the whole box are dropped without an LP, and rows that rays from the Chebyshev centre
  leave through (``ray_facets``) are facets without an LP, their exit point standing in for
  the facet's centre.
* Symmetries (``symmetries=``, verified by ``ProblemData``): theta -> T theta, z -> P z
  mapping the QP onto itself maps the critical region of W onto that of the permuted active
  set, so every region found is recorded with its images (no LP) and only it is explored.
  The 6-D MPC has 8 (the x and y flips and the x-y swap): 1 region in 8 is explored.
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
from collections.abc import Callable, Sequence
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
CHECKPOINT_VERSION = 2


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
    a: Array,
    b: Array,
    r_max: float = 1.0,
    known: npt.NDArray[np.bool_] | None = None,
    hint: tuple[Array, Array] | None = None,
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
    hint : (points (k, n), radius (k,)) a point of a known row's facet and a lower bound of
        the radius of a ball around it inside the facet (``ray_facets``): where that radius
        is at least ``2 STEP`` (the step across the facet is then the full ``STEP``), the
        point stands in for the facet's Chebyshev centre and the second LP is skipped.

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
        if hint is not None and known is not None and known[i] and hint[1][i] >= 2.0 * STEP:
            pts[i], rad[i] = hint[0][i], min(float(hint[1][i]), r_max)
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


#: rays shot from a region's Chebyshev centre to certify facets without an LP
N_RAYS = 256
_RAYS: dict[int, Array] = {}


def _rays(n: int) -> Array:
    """N_RAYS fixed unit directions in R^n (the coordinate axes both ways, then random)."""
    if n not in _RAYS:
        rng = np.random.default_rng(20261216)
        d = np.vstack([np.eye(n), -np.eye(n), rng.standard_normal((N_RAYS - 2 * n, n))])
        _RAYS[n] = d / np.linalg.norm(d, axis=1)[:, None]
    return _RAYS[n]


def ray_facets(a: Array, b: Array, center: Array) -> tuple[npt.NDArray[np.bool_], Array, Array]:
    """Facets of the bounded { x : a x <= b } certified by rays from an interior ``center``.

    A ray leaves the set through the row it reaches first; when every other row holds with
    a slack s > ``FACET_RADIUS`` at the exit point y, that row is irredundant (y lies in
    the relative interior of its facet) and the ball of radius s around y inside the
    hyperplane lies in the facet (unit rows: the distance inside the hyperplane to another
    row's hyperplane is at least that row's slack). No LP: one (k, N_RAYS) product.

    Returns
    -------
    hit : (k,) rows certified.  points : (k, n) the exit point with the largest slack per
    hit row.  slack : (k,) that slack (0 where not hit).
    """
    k, n = a.shape
    dirs = _rays(n)
    s0 = b - a @ center
    ad = a @ dirs.T  # (k, R)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(ad > 1e-12, s0[:, None] / ad, np.inf)
    first = np.argmin(t, axis=0)
    cols = np.arange(len(dirs))
    tmin = t[first, cols]
    ok = np.isfinite(tmin)
    first, cols, tmin = first[ok], cols[ok], tmin[ok]
    y = center + tmin[:, None] * dirs[cols]  # (r, n)
    sl = b[:, None] - a @ y.T  # (k, r)
    sl[first, np.arange(len(cols))] = np.inf
    ms = sl.min(axis=0) if k > 1 else np.full(len(cols), np.inf)
    good = ms > FACET_RADIUS
    first, y, ms = first[good], y[good], ms[good]
    hit = np.zeros(k, dtype=bool)
    pts = np.zeros((k, n))
    slack = np.zeros(k)
    if len(first):
        order = np.lexsort((-ms, first))  # by row, the largest slack first
        rows_u, at = np.unique(first[order], return_index=True)
        pick = order[at]
        hit[rows_u], pts[rows_u], slack[rows_u] = True, y[pick], np.minimum(ms[pick], 1.0)
    return hit, pts, slack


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


def _mirror_perm(rows: Array, mirrored: Array) -> IntArray | None:
    """sigma with rows[sigma[i]] == mirrored[i] for every i (a permutation), or None.

    Rows are compared rounded to 1e-9 relative to the largest entry; identical rows are
    matched in order.
    """
    scale = max(1.0, float(np.abs(rows).max()))
    keys = [tuple(r) for r in np.round(rows / scale, 9) + 0.0]  # + 0.0: -0.0 -> 0.0
    where: dict[tuple[float, ...], list[int]] = {}
    for j, key in enumerate(keys):
        where.setdefault(key, []).append(j)
    used: dict[tuple[float, ...], int] = {}
    perm = np.empty(len(rows), dtype=np.int64)
    for i, r in enumerate(np.round(mirrored / scale, 9) + 0.0):
        key = tuple(r)
        js, u = where.get(key), used.get(key, 0)
        if js is None or u >= len(js):
            return None
        perm[i], used[key] = js[u], u + 1
    return perm


@dataclass
class _Symmetry:
    """theta -> T theta, z -> P z mapping the mpQP onto itself (verified).

    row_of[i]: the constraint of the image active set that constraint i becomes;
    box_of[k]: likewise for the state-box rows; Pu: the block of P of the kept inputs.
    """

    T: Array
    Pu: Array
    row_of: IntArray
    box_of: IntArray
    signed_perm: bool


class ProblemData:
    """Precomputed products of a condensed QP (the KKT system in reduced form).

    Parameters
    ----------
    qp : the condensed QP: H (nz, nz), F (nz, p), G (m, nz), w (m,), S (m, p), D (k, p), d (k,).
    nu : how many leading entries of z the regions keep the law of (default all).
    symmetries : generators (T (p, p), P (nz, nz)), orthogonal, of symmetries of the mpQP:
        theta -> T theta, z -> P z leaves the cost invariant (P'HP = H, P'FT = F) and maps
        the constraints G z <= w + S theta and D theta <= d onto themselves up to a row
        permutation; P must not mix the first ``nu`` entries of z with the others. Then
        z(T theta) = P z(theta) and the critical region of the image active set is T R:
        each region found brings its images under the whole generated group, without LPs.
        Each element is verified (SynthesisError otherwise). For the 6-D MPC: the x and y
        flips and the x-y swap (the dihedral group of order 8).
    """

    def __init__(
        self,
        qp: CondensedQP,
        nu: int | None = None,
        symmetries: Sequence[tuple[Array, Array]] = (),
    ) -> None:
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
        self.symmetries = self._group(symmetries)

    def _group(self, generators: Sequence[tuple[Array, Array]]) -> list[_Symmetry]:
        """The verified non-identity elements of the group the given symmetries generate."""
        p, nz = self.p, self.qp.H.shape[0]
        elems: list[tuple[Array, Array]] = [(np.eye(p), np.eye(nz))]
        gens = [(np.asarray(t, float), np.asarray(q, float)) for t, q in generators]
        for t, q in gens:
            if t.shape != (p, p) or q.shape != (nz, nz):
                raise SynthesisError(f"a symmetry needs T ({p}, {p}) and P ({nz}, {nz})")
            self._verify(t, q)  # a false generator is refused before the closure
        k = 0
        while k < len(elems):  # closure under products with the generators
            for t, q in gens:
                t2, q2 = t @ elems[k][0], q @ elems[k][1]
                if not any(np.allclose(t2, e[0]) and np.allclose(q2, e[1]) for e in elems):
                    elems.append((t2, q2))
                    if len(elems) > 4096:
                        raise SynthesisError("the symmetries generate a group above 4096")
            k += 1
        out = []
        for t, q in elems[1:]:
            sig, tau = self._verify(t, q)
            inv = np.empty_like(sig)
            inv[sig] = np.arange(len(sig))
            signed_perm = bool(np.all(np.sum(np.abs(t) > 0.5, axis=1) == 1))
            out.append(_Symmetry(t, q[: self.nu, : self.nu], inv, tau, signed_perm))
        return out

    def _verify(self, t: Array, q: Array) -> tuple[IntArray, IntArray]:
        """The row permutations of a symmetry (T, P); SynthesisError when it is not one."""
        qp = self.qp
        ok = (
            np.allclose(t @ t.T, np.eye(self.p)) and np.allclose(q @ q.T, np.eye(len(q)))
            and np.allclose(q.T @ qp.H @ q, qp.H) and np.allclose(q.T @ qp.F @ t, qp.F)
            and np.allclose(q[: self.nu, self.nu :], 0.0)
        )  # fmt: skip
        gsw = np.column_stack([qp.G, qp.S, qp.w])
        sig = _mirror_perm(gsw, np.column_stack([qp.G @ q, qp.S @ t, qp.w])) if ok else None
        dd = np.column_stack([self.D, self.d])
        tau = _mirror_perm(dd, np.column_stack([self.D @ t.T, self.d])) if ok else None
        if sig is None or tau is None:
            raise SynthesisError("a given symmetry does not map the QP onto itself")
        return sig, tau

    def image(self, g: _Symmetry, active: tuple[int, ...]) -> tuple[int, ...]:
        """The active set of the image region g(R_W): sigma^-1(W)."""
        return tuple(sorted(int(g.row_of[i]) for i in active))

    def image_region(self, g: _Symmetry, reg: RegionND) -> RegionND:
        """The region T R of the active set sigma^-1(W), with its law, without an LP.

        On T R, z(theta) = P z(T' theta) = (P zF T') theta + P zf. Facet centres are not
        carried over: an image region is never explored (its neighbours are the images of
        its source's, which are added when those are found).
        """
        m, lab = self.m, reg.labels
        row_of, box_of = g.row_of, g.box_of
        labels = np.where(
            lab < m, row_of[np.minimum(lab, m - 1)],
            np.where(lab < 2 * m, m + row_of[np.clip(lab - m, 0, m - 1)],
                     2 * m + box_of[np.clip(lab - 2 * m, 0, len(box_of) - 1)]),
        )  # fmt: skip
        a = reg.A @ g.T.T
        if g.signed_perm:
            c1, c2 = g.T @ reg.lo, g.T @ reg.hi
            lo, hi = np.minimum(c1, c2), np.maximum(c1, c2)
        else:
            lo, hi = bounding_box_lp(a, reg.b)
        return RegionND(
            self.image(g, reg.active), a, reg.b.copy(), labels.astype(np.int64),
            g.Pu @ reg.zF @ g.T.T, g.Pu @ reg.zf, g.T @ reg.center, reg.radius, _EMPTY,
            _EMPTY.reshape(0), lo, hi,
        )  # fmt: skip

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
        # The region's bounding box (2 p LPs, needed by the law anyway): a row that holds
        # strictly on the whole box never touches the region (exact, see below), so it is
        # dropped without its own LP. Dropping all such rows at once is safe: leaving the
        # region along a segment from its centre, the rows that become tight first are at
        # a point of the region, hence of the box, where the dropped rows are slack.
        lo, hi = bounding_box_lp(rows, rhs)
        mid_r, half_r = 0.5 * (hi + lo), 0.5 * (hi - lo)
        near = rows @ mid_r + np.abs(rows) @ half_r > rhs - INSIDE_TOL
        rows, rhs, labels = rows[near], rhs[near], labels[near]
        # Facets that rays from the centre exit through need neither LP.
        hit, hpts, hrad = ray_facets(rows, rhs, center)
        keep, pts, rad = irredundant_facets(rows, rhs, known=hit, hint=(hpts, hrad))
        a_k, b_k = rows[keep], rhs[keep]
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
    #: regions obtained as the mirror image of another (no LP, not explored)
    mirrors: int = 0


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
    mirrors: int = 0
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
    symmetries: Sequence[tuple[Array, Array]] = (),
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
    symmetries : generators of symmetries of the problem (see ``ProblemData``): every
        region found brings its images without LPs, and only the former are explored.

    Returns
    -------
    MPQPSolutionND.

    Raises
    ------
    SynthesisError when the origin-side seed gives no region; KeyboardInterrupt after saving.
    """
    data = ProblemData(qp, nu, symmetries)
    fp = data.fingerprint()
    # a checkpoint also depends on the symmetries used (image regions are not explored)
    hs = hashlib.sha256(fp.encode())
    for g in data.symmetries:
        hs.update(np.round(np.concatenate([g.T.ravel(), g.Pu.ravel()]), 9).tobytes())
    ckpt_fp = fp if not data.symmetries else f"{fp}-{hs.hexdigest()[:8]}"
    if resume and checkpoint is not None and Path(checkpoint).exists():
        st = load_checkpoint(checkpoint, ckpt_fp)
    else:
        st = _State(ckpt_fp)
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
        """Build, record and queue the region of an active set (and record its images
        under the symmetries, which are not queued); the region's index or -1."""
        reg = data.region(aff)
        if reg is None:
            st.visited[aff.active] = -1
            for g in data.symmetries:
                st.visited.setdefault(data.image(g, aff.active), -1)
            return -1
        j = len(st.regions)
        st.visited[aff.active] = j
        st.regions.append(reg)
        st.queue.append(j)
        for g in data.symmetries:
            twin = data.image(g, aff.active)
            if twin not in st.visited:
                st.visited[twin] = len(st.regions)
                st.regions.append(data.image_region(g, reg))
                st.mirrors += 1
        return j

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
            snap = (st.qp_solves, st.fast_steps, st.unresolved, st.mirrors)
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
                st.qp_solves, st.fast_steps, st.unresolved, st.mirrors = snap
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
        st.regions, st.qp_solves, st.fast_steps, st.unresolved, st.repairs, st.elapsed_s, fp,
        st.mirrors,
    )  # fmt: skip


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

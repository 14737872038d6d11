"""The per-axis MPC problem (spec eq. 8) and its ingredients.

Pure numpy/scipy. One axis of the flat output is a double integrator
xi(k+1) = A xi(k) + B v(k), xi = [p, dp/dt]. This module builds the Riccati weight P, the LQR
gain K, the maximal positive invariant terminal set Xf, the condensed QP in the parameter
xi_0, and the feasible set of xi_0 (computed by backward reachability, independently of the
multi-parametric solver, so that it can certify the solver's coverage).

Condensed QP: with z = [v_0, ..., v_{Np-1}],

    min_z  1/2 z' H z + (F xi_0)' z        s.t.  G z <= w + S xi_0,

plus the parameter-only rows D xi_0 <= d (the state bounds at j = 0).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass
from functools import cached_property
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.linalg import solve_discrete_are

from station.control.flat import InputLimits, box_B
from station.control.polygon import (
    clip,
    edge_halfplanes,
    intersect_halfplanes,
    minkowski_segment,
    normalize_rows,
)
from station.errors import InfeasibleError, SynthesisError

Array = npt.NDArray[np.float64]

#: bumped whenever the synthesis changes in a way that changes a law: part of the cache key
ALGORITHM_VERSION = 4

_AXES = {"x": 0, "y": 1, "z": 2}
#: steps of the invariant-set iteration before giving up (a step is one polygon clip)
MAX_INVARIANT_STEPS = 20000
#: a row whose largest value over a superset of the feasible (z, xi_0) set is within this of
#: its bound (m, m/s) is redundant: removing it moves the QP's feasible set by at most this
REDUNDANT_TOL = 1e-12


def double_integrator(ts_s: float) -> tuple[Array, Array]:
    """A (2, 2) and B (2, 1) of the sampled double integrator (spec eq. 1)."""
    return np.array([[1.0, ts_s], [0.0, 1.0]]), np.array([[ts_s**2 / 2.0], [ts_s]])


@dataclass(frozen=True)
class AxisProblem:
    """The MPC problem (8) of one axis.

    Attributes
    ----------
    axis : a label ("x", "y", "z" or any name).
    horizon : Np, the number of predicted inputs.
    p_max_m, v_max_mps : the state box X = {|p| <= p_max_m, |dp| <= v_max_mps}.
    u_min_mps2, u_max_mps2 : bounds of the axis input v (u_min < 0 < u_max).
    q : diagonal of Q; r : R.  ts_s : sampling time.
    """

    axis: str
    horizon: int
    p_max_m: float
    v_max_mps: float
    u_min_mps2: float
    u_max_mps2: float
    q: tuple[float, float] = (50.0, 5.0)
    r: float = 10.0
    ts_s: float = 0.1

    def __post_init__(self) -> None:
        if not (isinstance(self.horizon, int) and self.horizon >= 1):
            raise ValueError(f"horizon must be an integer >= 1, got {self.horizon!r}")
        if not self.u_min_mps2 < 0.0 < self.u_max_mps2:
            raise InfeasibleError(
                f"axis {self.axis}: the input bounds [{self.u_min_mps2}, {self.u_max_mps2}] m/s^2 "
                "must contain 0 in their interior"
            )
        if self.p_max_m <= 0 or self.v_max_mps <= 0:
            raise ValueError(f"axis {self.axis}: state bounds must be positive")
        if min(self.q) <= 0 or self.r <= 0 or self.ts_s <= 0:
            raise ValueError(f"axis {self.axis}: Q, R and ts_s must be positive")

    @classmethod
    def paper(cls, axis: str, horizon: int = 30) -> AxisProblem:
        """The problem of the paper's simulation study for axis x, y or z (spec section 8)."""
        if axis not in _AXES:
            raise ValueError(f"axis must be one of x, y, z, got {axis!r}")
        i = _AXES[axis]
        vb = float(box_B(InputLimits.paper())[i])
        return cls(
            axis=axis,
            horizon=horizon,
            p_max_m=1.5,
            v_max_mps=(1.0, 1.0, 1.5)[i],
            u_min_mps2=-vb,
            u_max_mps2=vb,
        )

    # ---- identity -------------------------------------------------------------------------
    def params(self) -> dict[str, Any]:
        """The parameters that define the problem (JSON-ready)."""
        d = asdict(self)
        d["q"] = list(self.q)
        return d

    def key(self) -> str:
        """A hash of the problem and the algorithm version: the cache key of its law."""
        blob = json.dumps({"v": ALGORITHM_VERSION, **self.params()}, sort_keys=True)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]

    # ---- ingredients ----------------------------------------------------------------------
    @property
    def A(self) -> Array:
        return double_integrator(self.ts_s)[0]

    @property
    def B(self) -> Array:
        return double_integrator(self.ts_s)[1]

    @property
    def Q(self) -> Array:
        return np.diag(np.asarray(self.q, dtype=float))

    @cached_property
    def P(self) -> Array:
        """(2, 2) solution of the discrete algebraic Riccati equation of (A, B, Q, R)."""
        return np.asarray(
            solve_discrete_are(self.A, self.B, self.Q, np.array([[self.r]])), dtype=float
        )

    @cached_property
    def K(self) -> Array:
        """(1, 2) LQR gain, v = K xi."""
        b, a, p = self.B, self.A, self.P
        gain = np.asarray(-np.linalg.solve(self.r + b.T @ p @ b, b.T @ p @ a), dtype=np.float64)
        return gain

    def state_halfspaces(self) -> tuple[Array, Array]:
        """X as rows C xi <= c: (4, 2), (4,)."""
        c = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
        return c, np.array([self.p_max_m, self.p_max_m, self.v_max_mps, self.v_max_mps])

    @property
    def box_lo(self) -> Array:
        return np.array([-self.p_max_m, -self.v_max_mps])

    @property
    def box_hi(self) -> Array:
        return np.array([self.p_max_m, self.v_max_mps])

    @cached_property
    def terminal_set(self) -> tuple[Array, Array]:
        """The maximal positive invariant set Xf of xi -> (A + B K) xi under X and the input bounds.

        Standard iteration O_{k+1} = O_k ∩ {xi : H (A+BK)^{k+1} xi <= h}, stopped when the new
        rows are redundant. O_k is kept as a polygon and only clipped by the new rows, so a
        step costs O(edges) and rows that are redundant on arrival are never stored: a slow
        closed loop (short sampling time, heavy input weight) needs hundreds of steps, and
        re-intersecting every accumulated row at each step made the set cost O(steps^2).
        Returned without redundant rows (polygon edges, unit normals).

        Returns
        -------
        (m, 2), (m,) with Xf = { xi : Hf xi <= hf }.
        """
        c, cv = self.state_halfspaces()
        k = self.K
        h = np.vstack([c, k, -k])
        hv = np.concatenate([cv, [self.u_max_mps2, -self.u_min_mps2]])
        acl = self.A + self.B @ k
        a_u, b_u, _, _ = normalize_rows(h, hv)
        verts, labels = intersect_halfplanes(a_u, b_u, self.box_lo * 1.01, self.box_hi * 1.01)
        power = np.eye(2)
        for _ in range(MAX_INVARIANT_STEPS):
            power = power @ acl
            new = h @ power
            viol = (verts @ new.T - hv).max(axis=0)
            if np.all(viol <= 1e-10):
                n, off = edge_halfplanes(verts)
                return n, off
            a_n, b_n, _, _ = normalize_rows(new[viol > 1e-10], hv[viol > 1e-10])
            for i in range(len(b_n)):
                verts, labels = clip(verts, labels, a_n[i], float(b_n[i]), 0)
                if len(verts) == 0:
                    raise InfeasibleError(f"axis {self.axis}: the terminal set is empty")
        raise SynthesisError(f"axis {self.axis}: the invariant set iteration did not converge")

    # ---- the condensed QP -----------------------------------------------------------------
    @cached_property
    def qp(self) -> CondensedQP:
        """The condensed QP of (8) in the parameter xi_0 (duplicate rows removed)."""
        return condense(self)

    @cached_property
    def reduced_qp(self) -> CondensedQP:
        """The condensed QP without its redundant rows (``remove_redundant_rows``): the one
        the multi-parametric solver sees. ``qp`` keeps every row for the online verifier."""
        return remove_redundant_rows(self, self.qp)

    @cached_property
    def feasible_set(self) -> tuple[Array, Array, Array]:
        """The feasible set of xi_0 by backward reachability from Xf (independent of the mpQP).

        K_Np = Xf; K_j = {xi in X : exists v in [u_min, u_max] with A xi + B v in K_{j+1}}
        = X ∩ A^-1 (K_{j+1} ⊕ {-B v}): the Minkowski sum of a polygon with a segment is the
        convex hull of the polygon shifted to both ends of the segment, so each step costs
        O(k log k) in the k edges of K_{j+1} (eliminating v by Fourier-Motzkin cost O(k^2)
        rows, most of them redundant).

        Returns
        -------
        A (m, 2), b (m,), vertices (k, 2) counter-clockwise.
        """
        c, cv = self.state_halfspaces()
        hk, hkv = self.terminal_set
        a_inv = np.linalg.inv(self.A)
        b = self.B[:, 0]
        verts, _ = intersect_halfplanes(hk, hkv, self.box_lo * 1.01, self.box_hi * 1.01)
        shifts = (-self.u_max_mps2 * b, -self.u_min_mps2 * b)
        for _ in range(self.horizon):
            summed = minkowski_segment(verts, shifts[0], shifts[1])
            pre = summed @ a_inv.T  # A^-1 keeps orientation: det A = 1
            labels = np.zeros(len(pre), dtype=np.int64)
            for i in range(4):
                pre, labels = clip(pre, labels, c[i], float(cv[i]), 1)
                if len(pre) == 0:
                    raise InfeasibleError(
                        f"axis {self.axis}: the MPC problem has no feasible state"
                    )
            new_hk, new_hkv = edge_halfplanes(pre)
            same = (
                new_hk.shape == hk.shape
                and np.allclose(new_hk, hk, atol=1e-12)
                and np.allclose(new_hkv, hkv, atol=1e-12)
            )
            verts, hk, hkv = pre, new_hk, new_hkv
            if same:
                break  # a fixed point of the recursion: every longer horizon gives this set
        return hk, hkv, verts


@dataclass(frozen=True)
class CondensedQP:
    """min 1/2 z'Hz + (F xi)'z + xi'Y xi  s.t.  G z <= w + S xi;  D xi <= d (parameter rows).

    Shapes: H (n, n), F (n, 2), Y (2, 2), G (m, n), w (m,), S (m, 2), D (4, 2), d (4,).
    ``n_duplicates`` counts the exact duplicate rows removed (e.g. a state bound repeated by
    a facet of the terminal set at the same step) and, in ``AxisProblem.reduced_qp``, the
    redundant rows removed.
    """

    H: Array
    F: Array
    Y: Array
    G: Array
    w: Array
    S: Array
    D: Array
    d: Array
    n_duplicates: int
    #: (m,) the prediction step j of each row's state (0 for the input rows), when known
    step: npt.NDArray[np.int64] | None = None


def remove_duplicate_rows(g: Array, w: Array, s: Array) -> tuple[Array, Array, Array, int]:
    """Drop exact duplicates among the rows ``g z <= w + s xi`` (after scaling each row).

    Two rows that are the same constraint (up to a positive factor) make the KKT matrix of any
    active set holding both singular, so a duplicate is removed once here rather than handled
    as a degenerate active set later. Returns the kept rows and how many were dropped.
    """
    first = _first_of_duplicates(g, w, s)
    return g[first], w[first], s[first], len(w) - len(first)


def _first_of_duplicates(g: Array, w: Array, s: Array) -> npt.NDArray[np.int64]:
    scale = np.linalg.norm(np.hstack([g, s]), axis=1)
    scale[scale == 0] = 1.0
    key = np.round(np.hstack([g, w[:, None], s]) / scale[:, None], 12)
    _, first = np.unique(key, axis=0, return_index=True)
    return np.sort(first)


def condense(problem: AxisProblem) -> CondensedQP:
    """Build the condensed QP of the per-axis problem (8)."""
    n = problem.horizon
    a, b = problem.A, problem.B
    phi = np.zeros((2 * (n + 1), 2))
    gam = np.zeros((2 * (n + 1), n))
    ak = np.eye(2)
    for j in range(n + 1):
        phi[2 * j : 2 * j + 2] = ak
        ak = a @ ak
    for j in range(1, n + 1):
        gam[2 * j : 2 * j + 2] = a @ gam[2 * j - 2 : 2 * j]
        gam[2 * j : 2 * j + 2, j - 1] = b[:, 0]
    qbar = np.kron(np.eye(n + 1), problem.Q)
    qbar[-2:, -2:] = problem.P
    h = 2.0 * (gam.T @ qbar @ gam + problem.r * np.eye(n))
    f = 2.0 * gam.T @ qbar @ phi
    y = phi.T @ qbar @ phi
    c, cv = problem.state_halfspaces()
    hf, hfv = problem.terminal_set
    g_rows, w_rows, s_rows = (
        [np.eye(n), -np.eye(n)],
        [
            np.full(n, problem.u_max_mps2),
            np.full(n, -problem.u_min_mps2),
        ],
        [np.zeros((2 * n, 2))],
    )
    for j in range(1, n):
        g_rows.append(c @ gam[2 * j : 2 * j + 2])
        w_rows.append(cv)
        s_rows.append(-c @ phi[2 * j : 2 * j + 2])
    g_rows.append(hf @ gam[2 * n :])
    w_rows.append(hfv)
    s_rows.append(-hf @ phi[2 * n :])
    steps = [np.zeros(2 * n, dtype=np.int64)]
    steps += [np.full(4, j, dtype=np.int64) for j in range(1, n)]
    steps.append(np.full(len(hfv), n, dtype=np.int64))
    g_all, w_all, s_all = np.vstack(g_rows), np.concatenate(w_rows), np.vstack(s_rows)
    first = _first_of_duplicates(g_all, w_all, s_all)
    h = 0.5 * (h + h.T)
    return CondensedQP(
        H=h, F=f, Y=y, G=g_all[first], w=w_all[first], S=s_all[first], D=c, d=cv,
        n_duplicates=len(w_all) - len(first), step=np.concatenate(steps)[first],
    )  # fmt: skip


def remove_redundant_rows(problem: AxisProblem, qp: CondensedQP) -> CondensedQP:
    """The condensed QP without the state and terminal rows that no feasible point can violate.

    LP-free: the states x_j of every feasible (z, xi_0) lie in forward sets R_j, R_0 the
    feasible set of xi_0 (a polygon) and R_{j+1} = (A R_j ⊕ B [u_min, u_max]) ∩ {kept rows of
    step j+1}. A row c x_{j+1} <= c_v whose largest value over A R_j ⊕ B [u_min, u_max] (the
    vertices of a polygon) is within ``REDUNDANT_TOL`` of c_v is implied by the rows before it
    and is dropped; R_j is a superset of the true states, so the test never drops a row that
    binds. When a row is dropped, the edges of the feasible set are added to the parameter
    rows ``D xi <= d``: the test assumed xi_0 in that set, so the reduced QP must not be
    asked outside it (where the full QP is infeasible). Input rows are kept.
    ``n_duplicates`` adds the rows removed here.

    ``qp.step`` must name each row's prediction step (``condense`` records it).
    """
    n = problem.horizon
    a, b = problem.A, problem.B[:, 0]
    fa, fb, fverts = problem.feasible_set
    if qp.step is None:
        raise ValueError("remove_redundant_rows needs the step of each row (CondensedQP.step)")
    # x_j = Phi_j xi + Gamma_j z: a state row c x_j <= c_v of step j reads
    # c Gamma_j z <= c_v - c Phi_j xi, so c = -S Phi_j^-1.
    phi = [np.linalg.matrix_power(a, j) for j in range(n + 1)]
    keep = np.ones(len(qp.w), dtype=bool)
    rows_c = -qp.S
    step = qp.step
    is_input = step == 0
    reach = fverts
    shifts = (problem.u_min_mps2 * b, problem.u_max_mps2 * b)
    for j in range(1, n + 1):
        cand = minkowski_segment(reach @ a.T, shifts[0], shifts[1])
        idx = np.flatnonzero((step == j) & ~is_input)
        if len(idx):
            c = rows_c[idx] @ np.linalg.inv(phi[j])
            worst = (cand @ c.T).max(axis=0) - qp.w[idx]
            red = worst <= REDUNDANT_TOL * np.maximum(1.0, np.abs(qp.w[idx]))
            keep[idx[red]] = False
            if j == n:
                break  # no later row needs R_n
            a_u, b_u, _, _ = normalize_rows(c[~red], qp.w[idx[~red]])
            labels = np.zeros(len(cand), dtype=np.int64)
            for i in range(len(b_u)):
                cand, labels = clip(cand, labels, a_u[i], float(b_u[i]), 1)
                if len(cand) == 0:
                    break
        reach = cand
        if len(reach) == 0:
            break
    if keep.all():
        return qp
    return CondensedQP(
        H=qp.H, F=qp.F, Y=qp.Y, G=qp.G[keep], w=qp.w[keep], S=qp.S[keep],
        D=np.vstack([qp.D, fa]), d=np.concatenate([qp.d, fb]),
        n_duplicates=qp.n_duplicates + int((~keep).sum()), step=step[keep],
    )  # fmt: skip

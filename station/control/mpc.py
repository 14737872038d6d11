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
from station.control.polygon import edge_halfplanes, intersect_halfplanes, normalize_rows
from station.errors import InfeasibleError, SynthesisError

Array = npt.NDArray[np.float64]

#: bumped whenever the synthesis changes in a way that changes a law: part of the cache key
ALGORITHM_VERSION = 2

_AXES = {"x": 0, "y": 1, "z": 2}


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
        rows are redundant; returned without redundant rows (polygon edges, unit normals).

        Returns
        -------
        (m, 2), (m,) with Xf = { xi : Hf xi <= hf }.
        """
        c, cv = self.state_halfspaces()
        k = self.K
        h = np.vstack([c, k, -k])
        hv = np.concatenate([cv, [self.u_max_mps2, -self.u_min_mps2]])
        acl = self.A + self.B @ k
        rows, rhs = h.copy(), hv.copy()
        power = np.eye(2)
        for _ in range(500):
            a_u, b_u, _, _ = normalize_rows(rows, rhs)
            verts, _ = intersect_halfplanes(a_u, b_u, self.box_lo * 1.01, self.box_hi * 1.01)
            power = power @ acl
            new = h @ power
            if np.all(verts @ new.T <= hv + 1e-10):
                n, off = edge_halfplanes(verts)
                return n, off
            rows, rhs = np.vstack([rows, new]), np.concatenate([rhs, hv])
        raise SynthesisError(f"axis {self.axis}: the invariant set iteration did not converge")

    # ---- the condensed QP -----------------------------------------------------------------
    @cached_property
    def qp(self) -> CondensedQP:
        """The condensed QP of (8) in the parameter xi_0 (duplicate rows removed)."""
        return condense(self)

    @cached_property
    def feasible_set(self) -> tuple[Array, Array, Array]:
        """The feasible set of xi_0 by backward reachability from Xf (independent of the mpQP).

        K_Np = Xf; K_j = {xi in X : exists |v| in bounds with A xi + B v in K_{j+1}}, with v
        eliminated by Fourier-Motzkin and redundant rows removed by half-plane intersection.

        Returns
        -------
        A (m, 2), b (m,), vertices (k, 2) counter-clockwise.
        """
        c, cv = self.state_halfspaces()
        hk, hkv = self.terminal_set
        a, b = self.A, self.B[:, 0]
        verts = np.empty((0, 2))
        for _ in range(self.horizon):
            # rows over (xi, v): hk (A xi + b v) <= hkv, v <= umax, -v <= -umin, xi in X
            rows = np.vstack(
                [
                    np.column_stack([hk @ a, hk @ b]),
                    [[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]],
                    np.column_stack([c, np.zeros(4)]),
                ]
            )
            rhs = np.concatenate([hkv, [self.u_max_mps2, -self.u_min_mps2], cv])
            coef = rows[:, 2]
            pos, neg, zer = coef > 1e-14, coef < -1e-14, np.abs(coef) <= 1e-14
            # Fourier-Motzkin: every (pos, neg) pair eliminates v.
            p_rows = rows[pos] / coef[pos, None]
            p_rhs = rhs[pos] / coef[pos]
            n_rows = rows[neg] / -coef[neg, None]
            n_rhs = rhs[neg] / -coef[neg]
            comb = (p_rows[:, None, :2] + n_rows[None, :, :2]).reshape(-1, 2)
            comb_rhs = (p_rhs[:, None] + n_rhs[None, :]).ravel()
            all_rows = np.vstack([rows[zer][:, :2], comb])
            all_rhs = np.concatenate([rhs[zer], comb_rhs])
            a_u, b_u, _, ok = normalize_rows(all_rows, all_rhs)
            if not ok:
                raise InfeasibleError(f"axis {self.axis}: the MPC problem has no feasible state")
            verts, _ = intersect_halfplanes(a_u, b_u, self.box_lo * 1.01, self.box_hi * 1.01)
            if len(verts) == 0:
                raise InfeasibleError(f"axis {self.axis}: the MPC problem has no feasible state")
            new_hk, new_hkv = edge_halfplanes(verts)
            if (
                new_hk.shape == hk.shape
                and np.allclose(new_hk, hk, atol=1e-12)
                and np.allclose(new_hkv, hkv, atol=1e-12)
            ):
                break  # a fixed point of the recursion: every longer horizon gives this set
            hk, hkv = new_hk, new_hkv
        return hk, hkv, verts


@dataclass(frozen=True)
class CondensedQP:
    """min 1/2 z'Hz + (F xi)'z + xi'Y xi  s.t.  G z <= w + S xi;  D xi <= d (parameter rows).

    Shapes: H (n, n), F (n, 2), Y (2, 2), G (m, n), w (m,), S (m, 2), D (4, 2), d (4,).
    ``n_duplicates`` counts the exact duplicate rows removed (e.g. a state bound repeated by
    a facet of the terminal set at the same step).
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


def remove_duplicate_rows(g: Array, w: Array, s: Array) -> tuple[Array, Array, Array, int]:
    """Drop exact duplicates among the rows ``g z <= w + s xi`` (after scaling each row).

    Two rows that are the same constraint (up to a positive factor) make the KKT matrix of any
    active set holding both singular, so a duplicate is removed once here rather than handled
    as a degenerate active set later. Returns the kept rows and how many were dropped.
    """
    scale = np.linalg.norm(np.hstack([g, s]), axis=1)
    scale[scale == 0] = 1.0
    key = np.round(np.hstack([g, w[:, None], s]) / scale[:, None], 12)
    _, first = np.unique(key, axis=0, return_index=True)
    first = np.sort(first)
    return g[first], w[first], s[first], len(w) - len(first)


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
    g, w, s, dup = remove_duplicate_rows(
        np.vstack(g_rows), np.concatenate(w_rows), np.vstack(s_rows)
    )
    h = 0.5 * (h + h.T)
    return CondensedQP(H=h, F=f, Y=y, G=g, w=w, S=s, D=c, d=cv, n_duplicates=dup)

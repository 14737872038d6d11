"""The 6-D implicit MPC (spec section 7): the three axes stacked, the input in Vc~.

Pure numpy/scipy plus daqp. State ordering (axis by axis, as in ``station.control.mpc``):

    zeta = [p_x, dp_x, p_y, dp_y, p_z, dp_z]   (m, m/s),     v = [v1, v2, v3]   (m/s^2)

A, B, Q, R and the terminal weight are block-diagonal copies of the per-axis ones (the same
Q, R, P on every axis, spec section 8). What couples the axes is the input set: v_j must lie
in the polytope Vc~ (spec eq. 6), not in the box B. The problem at horizon Np:

    min  sum_{j<Np} ( zeta_j' Q zeta_j + v_j' R v_j ) + zeta_Np' blkdiag(P, P, P) zeta_Np
    s.t. zeta_{j+1} = A zeta_j + B v_j,  zeta_j in X (j = 0..Np-1),  v_j in Vc~,
         zeta_Np in Xf

Terminal set Xf: the maximal positive invariant (MPI) set of zeta -> (A + B K) zeta under
zeta in X and K zeta in Vc~ (K = blkdiag of the per-axis LQR gains), computed exactly by the
standard iteration O_{k+1} = O_k ∩ {zeta : H (A+BK)^{k+1} zeta <= h}. A new row is discarded
when it is redundant on O_k: first by a cheap bound over the bounding box of O_0 (sound,
since O_k is inside it), otherwise by a HiGHS LP (support of the row over O_k). The
iteration stops at the first k where every new row is redundant, which certifies
O_{k+1} = O_k, i.e. the MPI set (Gilbert and Tan 1991). A last LP pass removes the
redundant rows of the result. With the paper's parameters it takes 7 iterations and well
under a second, so no approximation is needed.

The problem is condensed into a QP in the 6-D parameter zeta_0 (``condense_linear``) and
solved online by daqp at every ``step``. Defaults l1 = 9, l2 = 3: eight heading angles
(the set keeps the full lateral authority R* along +-x and +-y, and is symmetric in both)
and one ring on the thrust cap, 24 facets; the paper's figure (l1 = 5, l2 = 2, 8 facets) is
available by argument.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.linalg import block_diag, solve_discrete_are
from scipy.optimize import linprog

from station.control.flat import InputLimits, vc_tilde_halfspaces
from station.control.mpc import CondensedQP, double_integrator, remove_duplicate_rows
from station.control.online import ParametricQP
from station.errors import InfeasibleError, SynthesisError

Array = npt.NDArray[np.float64]

#: a row whose support over the current set is within this of its offset is redundant
#: (rows are unit-normalized, so this is a distance in state units: m, m/s or m/s^2)
REDUNDANCY_TOL = 1e-9


# ---- polytopes in n-D ----------------------------------------------------------------------
def _normalize(a: Array, b: Array) -> tuple[Array, Array]:
    """Scale rows a x <= b to unit normals; zero rows must have b >= 0 and are dropped."""
    n = np.linalg.norm(a, axis=1)
    zero = n <= 1e-14
    if np.any(b[zero] < 0):
        raise InfeasibleError("a constraint row 0 <= b with b < 0: the set is empty")
    return a[~zero] / n[~zero, None], b[~zero] / n[~zero]


def _support(c: Array, a: Array, b: Array) -> float:
    """max c'x s.t. a x <= b (HiGHS). +inf when unbounded; raises when a x <= b is empty."""
    res = linprog(-c, A_ub=a, b_ub=b, bounds=[(None, None)] * a.shape[1], method="highs")
    if res.status == 3:
        return float("inf")
    if res.status != 0:
        raise SynthesisError(f"support LP failed: {res.message}")
    return float(-res.fun)


def bounding_box(a: Array, b: Array) -> tuple[Array, Array]:
    """The bounding box of { x : a x <= b }: lo (n,), hi (n,) (2 n LPs; inf when unbounded)."""
    n = a.shape[1]
    eye = np.eye(n)
    hi = np.array([_support(eye[i], a, b) for i in range(n)])
    lo = np.array([-_support(-eye[i], a, b) for i in range(n)])
    return lo, hi


def remove_redundant(a: Array, b: Array, tol: float = REDUNDANCY_TOL) -> tuple[Array, Array]:
    """Drop the redundant rows of { x : a x <= b } (one LP per row, rows unit-normalized).

    Row i is redundant when its support over the other kept rows, with row i itself relaxed
    by 1 (which keeps the LP bounded), does not exceed b_i + tol.
    """
    a, b = _normalize(np.asarray(a, dtype=float), np.asarray(b, dtype=float))
    key = np.round(np.column_stack([a, b]), 12)
    _, first = np.unique(key, axis=0, return_index=True)
    a, b = a[np.sort(first)], b[np.sort(first)]
    keep = np.ones(len(b), dtype=bool)
    for i in range(len(b)):
        keep[i] = False
        rows = np.vstack([a[keep], a[i]])
        rhs = np.concatenate([b[keep], [b[i] + 1.0]])
        keep[i] = _support(a[i], rows, rhs) > b[i] + tol
    return a[keep], b[keep]


def maximal_invariant_set(
    acl: Array, h: Array, hv: Array, max_iter: int = 500
) -> tuple[Array, Array, int]:
    """The maximal positive invariant set of x -> acl x inside { x : h x <= hv }.

    Parameters
    ----------
    acl : (n, n) Schur-stable closed-loop matrix.
    h, hv : (m, n), (m,) the constraint set (bounded, origin in its interior).

    Returns
    -------
    a (k, n), b (k,) irredundant unit-normal rows of the set; the number of iterations.
    """
    h, hv = _normalize(np.asarray(h, dtype=float), np.asarray(hv, dtype=float))
    lo, hi = bounding_box(h, hv)
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        raise SynthesisError("the constraint set of the invariant set iteration is unbounded")
    center, half = (hi + lo) / 2.0, (hi - lo) / 2.0
    rows, rhs = h.copy(), hv.copy()
    power = np.eye(acl.shape[0])
    for k in range(1, max_iter + 1):
        power = power @ acl
        new = h @ power
        keep = []
        for i in range(len(hv)):
            # sup over the bounding box of O_0 (which holds O_k) first: no LP needed when small
            if new[i] @ center + np.abs(new[i]) @ half <= hv[i] + REDUNDANCY_TOL:
                continue
            if _support(new[i], rows, rhs) > hv[i] + REDUNDANCY_TOL:
                keep.append(i)
        if not keep:
            a, b = remove_redundant(rows, rhs)
            return a, b, k
        rows = np.vstack([rows, new[keep]])
        rhs = np.concatenate([rhs, hv[keep]])
    raise SynthesisError(f"the invariant set iteration did not converge in {max_iter} steps")


# ---- condensing ----------------------------------------------------------------------------
def condense_linear(
    a: Array,
    b: Array,
    q: Array,
    r: Array,
    p: Array,
    horizon: int,
    state_rows: tuple[Array, Array],
    input_rows: tuple[Array, Array],
    terminal_rows: tuple[Array, Array],
) -> CondensedQP:
    """Condense a linear MPC into a QP in the parameter x_0.

    min sum_{j<N} x_j'Q x_j + u_j'R u_j + x_N'P x_N  s.t. x_{j+1} = A x_j + B u_j,
    Cx x_j <= cx (j = 1..N-1; j = 0 gives the parameter rows D = Cx, d = cx),
    Cu u_j <= cu (j = 0..N-1), Hf x_N <= hf; with z = [u_0, ..., u_{N-1}].

    Parameters
    ----------
    a (n, n), b (n, m), q (n, n), r (m, m), p (n, n); horizon N >= 1;
    state_rows (Cx, cx), input_rows (Cu, cu), terminal_rows (Hf, hf).

    Returns
    -------
    The ``station.control.mpc.CondensedQP`` with a parameter of dimension n (the same cost
    convention: H = 2 (Gam' Qbar Gam + Rbar), F = 2 Gam' Qbar Phi), duplicate rows removed.
    """
    n, m = b.shape
    phi = np.zeros((n * (horizon + 1), n))
    gam = np.zeros((n * (horizon + 1), m * horizon))
    ak = np.eye(n)
    for j in range(horizon + 1):
        phi[n * j : n * (j + 1)] = ak
        ak = a @ ak
    for j in range(1, horizon + 1):
        gam[n * j : n * (j + 1)] = a @ gam[n * (j - 1) : n * j]
        gam[n * j : n * (j + 1), m * (j - 1) : m * j] = b
    qbar = block_diag(*([q] * horizon + [p]))
    rbar = np.kron(np.eye(horizon), r)
    h = 2.0 * (gam.T @ qbar @ gam + rbar)
    f = 2.0 * gam.T @ qbar @ phi
    y = phi.T @ qbar @ phi
    cx, cxv = state_rows
    cu, cuv = input_rows
    hf, hfv = terminal_rows
    g_rows = [np.kron(np.eye(horizon), cu)]
    w_rows = [np.tile(cuv, horizon)]
    s_rows = [np.zeros((len(cuv) * horizon, n))]
    for j in range(1, horizon):
        g_rows.append(cx @ gam[n * j : n * (j + 1)])
        w_rows.append(cxv)
        s_rows.append(-cx @ phi[n * j : n * (j + 1)])
    g_rows.append(hf @ gam[n * horizon :])
    w_rows.append(hfv)
    s_rows.append(-hf @ phi[n * horizon :])
    g, w, s, dup = remove_duplicate_rows(
        np.vstack(g_rows), np.concatenate(w_rows), np.vstack(s_rows)
    )
    return CondensedQP(
        H=0.5 * (h + h.T), F=f, Y=y, G=g, w=w, S=s, D=cx.copy(), d=cxv.copy(), n_duplicates=dup
    )


# ---- the controller ------------------------------------------------------------------------
@dataclass(frozen=True)
class StepResult:
    """One solve of the 6-D MPC.

    v : (3,) first input (m/s^2).  z : (3 Np,) predicted inputs [v_0, ..., v_{Np-1}].
    cost : the optimal value of the MPC cost (including the zeta_0' Q zeta_0 stage).
    iterations : daqp's count.  solve_s : wall time of the step (build the data, update the
    workspace, solve), for benchmarks only: no output depends on it.
    """

    v: Array
    z: Array
    cost: float
    iterations: int
    solve_s: float


class ImplicitMPC6D:
    """The 6-D MPC of spec section 7 solved online by daqp at every step.

    Parameters
    ----------
    horizon : Np >= 1.
    limits : the input set U that defines Vc~.
    l1, l2 : resolution of Vc~ (spec eq. 6); see the module docstring for the defaults.
    p_max_m, v_max_mps : (3,) the state box X per axis (x, y, z).
    q, r : diagonal of the per-axis Q and the per-axis R (the same on every axis).
    ts_s : sampling time.
    input_set : optional (A (k, 3), b (k,)) replacing Vc~ by { v : A v <= b } (e.g. the box B,
        for which the problem splits into the three per-axis problems (8)).

    Attributes
    ----------
    A (6, 6), B (6, 3), Q (6, 6), R (3, 3), P (6, 6), K (3, 6); ``input_halfspaces``,
    ``state_halfspaces``, ``terminal_set`` as (rows, offsets); ``qp`` the condensed QP;
    ``last_solve_s`` and ``last_iterations`` of the latest ``step``.
    """

    def __init__(
        self,
        horizon: int,
        limits: InputLimits | None = None,
        l1: int = 9,
        l2: int = 3,
        p_max_m: tuple[float, float, float] = (1.5, 1.5, 1.5),
        v_max_mps: tuple[float, float, float] = (1.0, 1.0, 1.5),
        q: tuple[float, float] = (50.0, 5.0),
        r: float = 10.0,
        ts_s: float = 0.1,
        input_set: tuple[npt.ArrayLike, npt.ArrayLike] | None = None,
    ) -> None:
        if not (isinstance(horizon, int) and horizon >= 1):
            raise ValueError(f"horizon must be an integer >= 1, got {horizon!r}")
        pm = np.asarray(p_max_m, dtype=float)
        vm = np.asarray(v_max_mps, dtype=float)
        if pm.shape != (3,) or vm.shape != (3,) or np.any(pm <= 0) or np.any(vm <= 0):
            raise ValueError(
                f"p_max_m and v_max_mps must be 3 positive bounds, got {p_max_m}, {v_max_mps}"
            )
        if min(q) <= 0 or r <= 0 or ts_s <= 0:
            raise ValueError(f"Q, R and ts_s must be positive, got q={q}, r={r}, ts_s={ts_s}")
        self.horizon = horizon
        self.limits = limits if limits is not None else InputLimits.paper()
        self.l1, self.l2 = l1, l2
        self.ts_s = ts_s

        a2, b2 = double_integrator(ts_s)
        q2, r1 = np.diag(np.asarray(q, dtype=float)), np.array([[float(r)]])
        p2 = solve_discrete_are(a2, b2, q2, r1)
        k2 = -np.linalg.solve(r1 + b2.T @ p2 @ b2, b2.T @ p2 @ a2)
        self.A = block_diag(a2, a2, a2)
        self.B = block_diag(b2, b2, b2)
        self.Q = block_diag(q2, q2, q2)
        self.R = float(r) * np.eye(3)
        self.P = block_diag(p2, p2, p2)
        self.K = block_diag(k2, k2, k2)

        if input_set is None:
            av, bv = vc_tilde_halfspaces(self.limits, l1, l2)
        else:
            av, bv = (np.asarray(x, dtype=float) for x in input_set)
        av, bv = _normalize(av, bv)
        if np.any(bv <= 0):
            raise InfeasibleError("the input set must contain v = 0 in its interior")
        self.input_halfspaces = (av, bv)

        bounds = np.column_stack([pm, vm]).ravel()  # [p_x, dp_x, p_y, dp_y, p_z, dp_z]
        cx = np.vstack([np.eye(6), -np.eye(6)])
        self.state_halfspaces = (cx, np.concatenate([bounds, bounds]))

        t_rows = np.vstack([cx, av @ self.K])
        t_rhs = np.concatenate([self.state_halfspaces[1], bv])
        hf, hfv, self.terminal_iterations = maximal_invariant_set(
            self.A + self.B @ self.K, t_rows, t_rhs
        )
        self.terminal_set = (hf, hfv)

        self.qp = condense_linear(
            self.A,
            self.B,
            self.Q,
            self.R,
            self.P,
            horizon,
            self.state_halfspaces,
            self.input_halfspaces,
            self.terminal_set,
        )
        self._solver = ParametricQP(self.qp)
        self.last_solve_s = float("nan")
        self.last_iterations = 0

    def solve(self, zeta: npt.ArrayLike) -> StepResult:
        """Solve the 6-D MPC at zeta_0 = zeta: (6,). Raises ``InfeasibleError``."""
        t0 = time.perf_counter()
        zeta = np.asarray(zeta, dtype=float).reshape(6)
        res = self._solver.solve(zeta)
        dt = time.perf_counter() - t0
        self.last_solve_s, self.last_iterations = dt, res.iterations
        if not res.ok:
            cx, cv = self.state_halfspaces
            excess = float(np.max(cx @ zeta - cv)) if np.all(np.isfinite(zeta)) else np.nan
            where = "outside the state box X" if not excess <= 0 else "not steerable into Xf"
            raise InfeasibleError(
                f"6-D MPC (Np={self.horizon}) infeasible at zeta={np.round(zeta, 6).tolist()}: "
                f"{where} (largest state-bound excess {excess:.3g}, daqp flag {res.exitflag})"
            )
        qp = self.qp
        cost = float(0.5 * res.z @ qp.H @ res.z + (qp.F @ zeta) @ res.z + zeta @ qp.Y @ zeta)
        return StepResult(res.z[:3].copy(), res.z, cost, res.iterations, dt)

    def step(self, zeta: npt.ArrayLike) -> Array:
        """The input v (3,) in m/s^2 at the state zeta (6,); raises ``InfeasibleError``."""
        return self.solve(zeta).v

    __call__ = step

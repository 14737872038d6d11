"""The per-axis MPC (spec eq. 8) solved online: the implicit baseline and the verifier.

Pure numpy plus daqp (a compiled dual active-set QP solver). The condensed QP of
``station.control.mpc`` has a constant Hessian, so one daqp workspace (``daqp.Model``) is set up
once
and only the linear cost ``F xi`` and the right-hand side ``w + S xi`` are updated per solve.
The workspace warm-starts from the previous solve's active set; the optimizer of a strictly
convex QP is unique, so this changes the speed, not the answer (up to daqp's tolerances).

A state outside the state box X (the parameter rows ``D xi <= d``) is infeasible by
definition of (8) and is reported without calling the solver.
"""

from __future__ import annotations

from typing import NamedTuple

import daqp
import numpy as np
import numpy.typing as npt

from station.control.mpc import AxisProblem, CondensedQP

Array = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

#: daqp's exit flag for "optimal solution found"
DAQP_OPTIMAL = 1
#: daqp's primal tolerance. Its default (1e-6) lets a row be violated by up to 1e-6, and the
#: active set reported then can be a neighbour's: the first input was seen off by 3e-5 near a
#: thin region. 1e-10 makes the online QP a verifier to 1e-6 at no measurable cost.
PRIMAL_TOL = 1e-10
#: a parameter row D xi <= d may be exceeded by this much (m or m/s) and still count as held:
#: states on the boundary of X (e.g. sampled on it) must not flip to infeasible by rounding
PARAM_TOL = 1e-9


class QPResult(NamedTuple):
    """One solve of a parametric QP.

    z : (n,) optimizer (NaN when not ok).  lam : (m,) multipliers of the rows ``G z <= ...``
    (NaN when not ok).  ok : an optimal solution was found.  exitflag : daqp's flag (0 when the
    parameter rows failed and the solver was not called).  iterations : daqp's count.
    """

    z: Array
    lam: Array
    ok: bool
    exitflag: int
    iterations: int


class ParametricQP:
    """A condensed QP ``min 1/2 z'Hz + (F theta)'z s.t. G z <= w + S theta, D theta <= d``
    with one daqp workspace, solved for one parameter theta at a time.

    Parameters
    ----------
    qp : the condensed QP (any parameter dimension p: F (n, p), S (m, p), D (k, p)).
    """

    def __init__(self, qp: CondensedQP, primal_tol: float = PRIMAL_TOL) -> None:
        self.qp = qp
        self._h = np.ascontiguousarray(qp.H, dtype=float)
        self._g = np.ascontiguousarray(qp.G, dtype=float)
        self._f = np.zeros(self._h.shape[0])
        self._bu = np.array(qp.w, dtype=float)
        # Lower bounds are absent; daqp treats -1e30 as -infinity.
        self._bl = np.full(len(self._bu), -1e30)
        self._model = daqp.Model()
        flag, _ = self._model.setup(self._h, self._f, self._g, self._bu, self._bl)
        if flag < 0:
            raise RuntimeError(f"daqp setup failed with exit flag {flag}")
        self._model.settings = {"primal_tol": primal_tol}

    @property
    def n_vars(self) -> int:
        return int(self._h.shape[0])

    @property
    def n_rows(self) -> int:
        return int(self._g.shape[0])

    def solve(self, theta: npt.ArrayLike) -> QPResult:
        """Solve at the parameter theta: (p,). See ``QPResult``."""
        qp = self.qp
        theta = np.asarray(theta, dtype=float)
        if not (np.all(np.isfinite(theta)) and np.all(qp.D @ theta <= qp.d + PARAM_TOL)):
            return self._failed(0, 0)
        np.matmul(qp.F, theta, out=self._f)
        np.matmul(qp.S, theta, out=self._bu)
        self._bu += qp.w
        self._model.update(f=self._f, bupper=self._bu)
        z, _, flag, info = self._model.solve()
        if flag != DAQP_OPTIMAL:
            return self._failed(int(flag), int(info["iterations"]))
        return QPResult(
            np.array(z), np.array(info["lam"]), True, int(flag), int(info["iterations"])
        )

    def _failed(self, flag: int, iterations: int) -> QPResult:
        return QPResult(
            np.full(self.n_vars, np.nan), np.full(self.n_rows, np.nan), False, flag, iterations
        )


class AxisSolution(NamedTuple):
    """The online solution of (8) at one state.

    v0 : first input (m/s^2), NaN when infeasible.  z : (Np,) predicted inputs.
    ok : the state is feasible and the QP was solved.  active : rows of ``qp.G`` with a
    positive multiplier (daqp's optimal active set; weakly active rows are not listed).
    """

    v0: float
    z: Array
    ok: bool
    active: tuple[int, ...]


class OnlineAxisMPC:
    """The per-axis MPC (8) solved by daqp at every call.

    Parameters
    ----------
    problem : the axis problem; its condensed QP (``problem.qp``) is built once here.
    """

    def __init__(self, problem: AxisProblem) -> None:
        self.problem = problem
        self.qp = problem.qp
        self._solver = ParametricQP(self.qp)

    def solve(self, xi: npt.ArrayLike) -> AxisSolution:
        """Solve (8) at xi_0 = xi: (2,) [p (m), dp (m/s)]. See ``AxisSolution``."""
        res = self._solver.solve(np.asarray(xi, dtype=float).reshape(2))
        if not res.ok:
            return AxisSolution(float("nan"), res.z, False, ())
        active = tuple(int(i) for i in np.flatnonzero(res.lam > 0.0))
        return AxisSolution(float(res.z[0]), res.z, True, active)

    def solve_batch(self, states: npt.ArrayLike) -> tuple[Array, BoolArray]:
        """Solve (8) at every state of a batch.

        Parameters
        ----------
        states : (n, 2) [p (m), dp (m/s)] per row.

        Returns
        -------
        v : (n,) first inputs (m/s^2), NaN where infeasible.  ok : (n,) feasible and solved.
        """
        states = np.asarray(states, dtype=float).reshape(-1, 2)
        v = np.full(len(states), np.nan)
        ok = np.zeros(len(states), dtype=bool)
        for k, xi in enumerate(states):
            res = self._solver.solve(xi)
            if res.ok:
                v[k], ok[k] = res.z[0], True
        return v, ok

"""The 6-D implicit MPC (spec section 7): input in Vc~, MPI terminal set, closed loop."""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest
from scipy.optimize import linprog
from scipy.spatial import HalfspaceIntersection

from station.control.flat import InputLimits, box_B, vc_tilde_halfspaces
from station.control.impc import (
    ImplicitMPC6D,
    condense_linear,
    maximal_invariant_set,
    remove_redundant,
)
from station.control.mpc import AxisProblem, condense
from station.control.online import OnlineAxisMPC
from station.errors import InfeasibleError

#: daqp's primal tolerance is 1e-6 and the rows of Vc~ and X are unit normals, so a
#: computed input or state may cross a facet by about that distance
SOLVER_TOL = 1e-5
#: qhull's vertices of a 6-D polytope with ~65 facets are accurate to ~1e-9; 1e-7 leaves room
VERTEX_TOL = 1e-7
#: paper initial state (spec section 8), ordered [p_x, dp_x, p_y, dp_y, p_z, dp_z]
ZETA0 = np.array([1.25, -0.8, 0.0, 0.2, 0.5, 0.2])


@cache
def mpc6(horizon: int = 5, l1: int = 9, l2: int = 3) -> ImplicitMPC6D:
    return ImplicitMPC6D(horizon, l1=l1, l2=l2)


@cache
def box_mpc6(horizon: int) -> ImplicitMPC6D:
    vb = box_B(InputLimits.paper())
    a = np.vstack([np.eye(3), -np.eye(3)])
    return ImplicitMPC6D(horizon, input_set=(a, np.concatenate([vb, vb])))


def closed_loop(mpc: ImplicitMPC6D, zeta0: np.ndarray, steps: int) -> tuple:
    zs, vs = [zeta0], []
    for _ in range(steps):
        v = mpc.step(zs[-1])
        vs.append(v)
        zs.append(mpc.A @ zs[-1] + mpc.B @ v)
    return np.array(zs), np.array(vs)


def vertices(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Vertices of { x : a x <= b } (origin interior)."""
    return HalfspaceIntersection(np.column_stack([a, -b]), np.zeros(a.shape[1])).intersections


# ---- structure --------------------------------------------------------------------------
def test_stacked_ingredients_match_the_per_axis_ones() -> None:
    m = mpc6()
    ax = AxisProblem.paper("x", 5)
    for i in range(3):
        blk = slice(2 * i, 2 * i + 2)
        np.testing.assert_array_equal(m.A[blk, blk], ax.A)
        np.testing.assert_array_equal(m.B[blk, i], ax.B[:, 0])
        np.testing.assert_allclose(m.P[blk, blk], ax.P, rtol=1e-12)
        np.testing.assert_allclose(m.K[i, blk], ax.K[0], rtol=1e-12)
    # spec section 8 quotes P to two decimals
    np.testing.assert_allclose(m.P[:2, :2], [[524.37, 223.75], [223.75, 225.97]], atol=0.01)
    assert np.count_nonzero(m.A - np.kron(np.eye(3), ax.A)) == 0


def test_condense_linear_reproduces_the_per_axis_condensing() -> None:
    p = AxisProblem.paper("z", 8)
    ref = condense(p)
    qp = condense_linear(
        p.A,
        p.B,
        p.Q,
        np.array([[p.r]]),
        p.P,
        p.horizon,
        p.state_halfspaces(),
        (np.array([[1.0], [-1.0]]), np.array([p.u_max_mps2, -p.u_min_mps2])),
        p.terminal_set,
    )
    np.testing.assert_allclose(qp.H, ref.H, rtol=1e-12)
    np.testing.assert_allclose(qp.F, ref.F, rtol=1e-12)
    np.testing.assert_allclose(qp.Y, ref.Y, rtol=1e-12)
    # the same rows, in another order
    rows = np.round(np.column_stack([qp.G, qp.w, qp.S]), 10)
    ref_rows = np.round(np.column_stack([ref.G, ref.w, ref.S]), 10)
    np.testing.assert_array_equal(np.unique(rows, axis=0), np.unique(ref_rows, axis=0))


def test_remove_redundant_drops_only_redundant_rows() -> None:
    a = np.array([[1.0, 0], [0, 1], [-1, 0], [0, -1], [1, 1], [1, 1], [3, 0]])
    b = np.array([1.0, 1, 1, 1, 5, 1.5, 10])
    ra, rb = remove_redundant(a, b)
    assert len(rb) == 5  # the box and x + y <= 1.5 (scaled); x + y <= 5, 3x <= 10 dropped
    assert np.any(np.all(np.isclose(np.column_stack([ra, rb]), [*np.ones(2), 1.5] / np.sqrt(2)), 1))


# ---- the terminal set -------------------------------------------------------------------
@pytest.mark.parametrize(("l1", "l2"), [(9, 3), (5, 2)])
def test_terminal_set_is_invariant_and_admissible(l1: int, l2: int) -> None:
    m = mpc6(5, l1, l2)
    hf, hfv = m.terminal_set
    acl = m.A + m.B @ m.K
    av, bv = m.input_halfspaces
    cx, cv = m.state_halfspaces
    # exact: the support of every row of Hf (A+BK) over Xf is within its offset (one LP each)
    for row, off in zip(hf @ acl, hfv, strict=True):
        res = linprog(-row, A_ub=hf, b_ub=hfv, bounds=[(None, None)] * 6, method="highs")
        assert res.status == 0 and -res.fun <= off + 1e-8
    # the same on the vertices (Xf convex and the map linear, so vertices decide)
    verts = vertices(hf, hfv)
    assert len(verts) > 100
    assert np.all(hf @ (acl @ verts.T) <= hfv[:, None] + VERTEX_TOL)
    assert np.all(av @ (m.K @ verts.T) <= bv[:, None] + VERTEX_TOL)  # K zeta in Vc~
    assert np.all(cx @ verts.T <= cv[:, None] + VERTEX_TOL)  # Xf inside X
    # random points of Xf (convex combinations of vertices) stay in it along the LQR loop
    rng = np.random.default_rng(0)
    pts = rng.dirichlet(np.full(len(verts), 0.05), 300) @ verts
    for _ in range(20):
        pts = pts @ acl.T
        assert np.all(pts @ hf.T <= hfv + VERTEX_TOL)


def test_terminal_set_is_maximal_where_the_constraints_decouple() -> None:
    # with the box B as input set the 6-D MPI set is the product of the per-axis MPI sets
    m = box_mpc6(5)
    hf, hfv = m.terminal_set
    verts6 = vertices(hf, hfv)
    for i, axis in enumerate("xyz"):
        ha, hav = AxisProblem.paper(axis, 5).terminal_set
        proj = verts6[:, 2 * i : 2 * i + 2]
        assert np.all(ha @ proj.T <= hav[:, None] + VERTEX_TOL)  # inside the per-axis set
        # and it reaches every facet of the per-axis set: the projection is the whole set
        np.testing.assert_allclose(np.max(ha @ proj.T, axis=1), hav, atol=1e-6)


def test_invariant_set_iteration_on_a_known_case() -> None:
    # x+ = 0.5 x in the box |x_i| <= 1: the box itself is invariant, reached in one step
    a, b, k = maximal_invariant_set(0.5 * np.eye(2), np.vstack([np.eye(2), -np.eye(2)]), np.ones(4))
    assert k == 1 and len(b) == 4


# ---- online solves ----------------------------------------------------------------------
def test_closed_loop_from_the_paper_state() -> None:
    m = mpc6(5)
    zs, vs = closed_loop(m, ZETA0, 400)  # 40 s
    av, bv = m.input_halfspaces
    cx, cv = m.state_halfspaces
    assert np.all(vs @ av.T <= bv + SOLVER_TOL)  # every applied v in Vc~
    assert np.all(zs @ cx.T <= cv + SOLVER_TOL)  # every state in X
    # the closed loop is linear near the origin with spectral radius ~0.89 per step
    assert np.max(np.abs(zs[-1])) < 1e-8
    assert np.isfinite(m.last_solve_s) and m.last_solve_s > 0


def test_optimal_cost_is_a_lyapunov_function() -> None:
    # terminal cost P and invariant Xf give J(zeta+) <= J(zeta) - zeta'Q zeta - v'R v
    m = mpc6(5)
    zeta = ZETA0
    sol = m.solve(zeta)
    # the reported cost is the cost of the predicted trajectory
    x, cost = zeta, 0.0
    for vj in sol.z.reshape(-1, 3):
        cost += x @ m.Q @ x + vj @ m.R @ vj
        x = m.A @ x + m.B @ vj
    np.testing.assert_allclose(sol.cost, cost + x @ m.P @ x, rtol=1e-12)
    for _ in range(80):
        nxt = m.A @ zeta + m.B @ sol.v
        new = m.solve(nxt)
        stage = zeta @ m.Q @ zeta + sol.v @ m.R @ sol.v
        # an active-set solution is exact up to rounding, and once the tail is the LQR law
        # the inequality is an equality: allow rounding of sums of order 1e3 (observed 1e-15)
        assert new.cost <= sol.cost - stage + 1e-9 * max(1.0, sol.cost)
        zeta, sol = nxt, new


def test_predictions_satisfy_every_constraint() -> None:
    m = mpc6(5)
    av, bv = m.input_halfspaces
    cx, cv = m.state_halfspaces
    hf, hfv = m.terminal_set
    rng = np.random.default_rng(1)
    lim = cv[:6]
    checked = 0
    for zeta in rng.uniform(-lim, lim, (300, 6)):
        try:
            sol = m.solve(zeta)
        except InfeasibleError:
            continue
        checked += 1
        v = sol.z.reshape(-1, 3)
        assert np.all(v @ av.T <= bv + SOLVER_TOL)
        traj = [zeta]
        for vj in v:
            traj.append(m.A @ traj[-1] + m.B @ vj)
        traj = np.array(traj)
        assert np.all(traj[:-1] @ cx.T <= cv + SOLVER_TOL)
        assert np.all(hf @ traj[-1] <= hfv + SOLVER_TOL)
    assert checked > 50


def test_box_input_set_splits_into_the_per_axis_mpcs() -> None:
    # with Vc~ replaced by the box B the 6-D QP is three independent problems (8)
    m = box_mpc6(5)
    axes = [OnlineAxisMPC(AxisProblem.paper(a, 5)) for a in "xyz"]
    rng = np.random.default_rng(2)
    agreed = 0
    for zeta in rng.uniform(-m.state_halfspaces[1][:6], m.state_halfspaces[1][:6], (200, 6)):
        per_axis = [ax.solve(zeta[2 * i : 2 * i + 2]) for i, ax in enumerate(axes)]
        if not all(s.ok for s in per_axis):
            with pytest.raises(InfeasibleError):
                m.step(zeta)
            continue
        # two solves of the same strictly convex QP agree to daqp's tolerance
        np.testing.assert_allclose(m.step(zeta), [s.v0 for s in per_axis], atol=1e-6)
        agreed += 1
    assert agreed > 20


def test_vc_tilde_lets_the_6d_mpc_use_more_than_the_box() -> None:
    # at Np = 5, reaching Xf from p_x = 1 m needs more lateral push than vB_1 = 0.8154;
    # Vc~ allows ~1.7 m/s^2 along x (and the 6-D MPC raises v3 to widen it a little)
    m = mpc6(5)
    zeta = np.array([1.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    v = m.step(zeta)
    av, bv = vc_tilde_halfspaces(InputLimits.paper(), 9, 3)
    assert np.all(av @ v <= bv + SOLVER_TOL)
    assert v[0] < -box_B(InputLimits.paper())[0]
    with pytest.raises(InfeasibleError):
        box_mpc6(5).step(zeta)


@pytest.mark.parametrize(
    "zeta",
    [
        [1.5, 1.0, 0, 0, 0, 0],  # at the bound, leaving at full speed
        [0, 0, 0, 0, 2.0, 0],  # outside X
        [0, 0, 0, 0, 0, np.nan],
    ],
)
def test_infeasible_state_raises(zeta: list) -> None:
    with pytest.raises(InfeasibleError, match="infeasible"):
        mpc6(5).step(np.asarray(zeta, dtype=float))


def test_bad_arguments_fail_at_construction() -> None:
    with pytest.raises(ValueError, match="horizon"):
        ImplicitMPC6D(0)
    with pytest.raises(ValueError, match="p_max_m"):
        ImplicitMPC6D(5, p_max_m=(1.5, 1.5))

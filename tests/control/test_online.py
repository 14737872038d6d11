"""The online per-axis MPC (spec eq. 8) solved by daqp."""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from station.control.mpc import AxisProblem
from station.control.online import OnlineAxisMPC

#: daqp's primal feasibility tolerance is 1e-6; rows of G hold entries up to ~Np * ts, so
#: a violation of a few 1e-6 on a row is still "satisfied" to solver accuracy
CONSTRAINT_TOL = 1e-5


@cache
def controller(axis: str, horizon: int) -> OnlineAxisMPC:
    return OnlineAxisMPC(AxisProblem.paper(axis, horizon))


def predicted_states(problem: AxisProblem, xi: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Roll the model forward, independently of the condensed matrices: (Np + 1, 2)."""
    out = [xi]
    for v in z:
        out.append(problem.A @ out[-1] + problem.B[:, 0] * v)
    return np.array(out)


@settings(max_examples=60, deadline=None)
@given(
    axis=st.sampled_from(["x", "z"]),
    horizon=st.sampled_from([5, 30]),
    s=st.tuples(st.floats(-1.0, 1.0), st.floats(-1.0, 1.0)),
)
def test_solution_satisfies_the_constraints(axis: str, horizon: int, s: tuple) -> None:
    mpc = controller(axis, horizon)
    p = mpc.problem
    xi = np.array(s) * p.box_hi
    sol = mpc.solve(xi)
    if not sol.ok:
        # only states outside the feasible set of (8) may fail: check against its polygon
        fa, fb, _ = p.feasible_set
        assert np.max(fa @ xi - fb) > -1e-6
        assert np.isnan(sol.v0)
        return
    qp = mpc.qp
    assert np.all(qp.G @ sol.z <= qp.w + qp.S @ xi + CONSTRAINT_TOL)
    assert sol.v0 == sol.z[0]
    # the same constraints, checked on the predicted trajectory rather than on G, w, S
    traj = predicted_states(p, xi, sol.z)
    assert np.all(np.abs(sol.z) <= p.u_max_mps2 + CONSTRAINT_TOL)
    assert np.all(np.abs(traj[:-1, 0]) <= p.p_max_m + CONSTRAINT_TOL)
    assert np.all(np.abs(traj[:-1, 1]) <= p.v_max_mps + CONSTRAINT_TOL)
    hf, hfv = p.terminal_set
    assert np.all(hf @ traj[-1] <= hfv + CONSTRAINT_TOL)


@pytest.mark.parametrize("axis", ["x", "y", "z"])
@pytest.mark.parametrize("horizon", [5, 30, 100])
def test_unconstrained_near_the_origin(axis: str, horizon: int) -> None:
    mpc = controller(axis, horizon)
    qp = mpc.qp
    for xi in ([0.01, 0.0], [-0.02, 0.01], [0.0, -0.03]):
        xi = np.asarray(xi)
        sol = mpc.solve(xi)
        z_free = -np.linalg.solve(qp.H, qp.F @ xi)
        # the state is chosen so that no row is active at the unconstrained optimum
        assert np.all(qp.G @ z_free < qp.w + qp.S @ xi - 1e-3)
        assert sol.ok and sol.active == ()
        # exact arithmetic gives equality; 1e-9 m/s^2 covers the two linear solves' rounding
        np.testing.assert_allclose(sol.v0, z_free[0], atol=1e-9)
        np.testing.assert_allclose(sol.z, z_free, atol=1e-8)


def test_unconstrained_first_input_is_lqr_at_the_dare_weight() -> None:
    # with the Riccati P as terminal weight, the unconstrained first input is the LQR input
    mpc = controller("x", 5)
    xi = np.array([0.01, -0.01])
    np.testing.assert_allclose(mpc.solve(xi).v0, (mpc.problem.K @ xi)[0], atol=1e-9)


def test_active_set_is_reported() -> None:
    mpc = controller("x", 30)
    qp = mpc.qp
    xi = np.array([1.0, 0.6])  # moving outwards: braking at the input bound is optimal
    sol = mpc.solve(xi)
    assert sol.ok and sol.active
    np.testing.assert_allclose(sol.v0, mpc.problem.u_min_mps2, atol=1e-6)
    slack = qp.G @ sol.z - qp.w - qp.S @ xi
    # the rows daqp lists as active hold with equality to its primal tolerance
    np.testing.assert_allclose(slack[list(sol.active)], 0.0, atol=1e-6)


@pytest.mark.parametrize(
    "xi",
    [
        [1.5, 1.0],  # on the position bound, moving outwards at full speed: cannot stop
        [-1.5, -1.0],
        [2.0, 0.0],  # outside X
        [0.0, 1.2],  # outside X
        [np.nan, 0.0],
    ],
)
def test_infeasible_state_reported(xi: list) -> None:
    sol = controller("x", 5).solve(np.asarray(xi))
    assert not sol.ok
    assert np.isnan(sol.v0) and sol.active == ()


def test_solve_batch_matches_solve_and_flags_infeasible() -> None:
    mpc = controller("y", 30)
    rng = np.random.default_rng(7)
    states = rng.uniform(mpc.problem.box_lo * 1.1, mpc.problem.box_hi * 1.1, (200, 2))
    states[0] = [1.5, 1.0]
    v, ok = mpc.solve_batch(states)
    assert v.shape == ok.shape == (200,)
    assert not ok[0] and np.isnan(v[0])
    assert ok.any() and not ok.all()
    assert np.all(np.isnan(v[~ok]))
    fresh = OnlineAxisMPC(mpc.problem)  # no warm start carried over from the batch
    for k in range(0, 200, 7):
        s = fresh.solve(states[k])
        assert s.ok == ok[k]
        if ok[k]:
            # warm starts change daqp's path, not the unique optimizer: agree to its tolerance
            np.testing.assert_allclose(s.v0, v[k], atol=1e-6)


def test_feasible_set_agrees_with_the_solver() -> None:
    # the backward-reachability polygon of mpc.py and daqp agree away from its boundary
    mpc = controller("x", 5)
    fa, fb, _ = mpc.problem.feasible_set
    rng = np.random.default_rng(3)
    states = rng.uniform(mpc.problem.box_lo, mpc.problem.box_hi, (400, 2))
    margin = np.max(fa @ states.T - fb[:, None], axis=0)
    _, ok = mpc.solve_batch(states)
    clear = np.abs(margin) > 1e-6
    np.testing.assert_array_equal(ok[clear], margin[clear] < 0)

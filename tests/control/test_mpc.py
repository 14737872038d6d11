"""The per-axis MPC ingredients (spec section 5) and the condensed QP."""

import numpy as np
import pytest

from station.control.mpc import AxisProblem, remove_duplicate_rows
from station.control.polygon import area
from station.errors import InfeasibleError


def test_riccati_weight_matches_the_paper():
    p = AxisProblem.paper("x", 5)
    # the paper prints two decimals
    np.testing.assert_allclose(p.P, [[524.37, 223.75], [223.75, 225.97]], atol=0.006)


@pytest.mark.parametrize("axis", ["x", "z"])
def test_terminal_set_is_invariant_and_admissible(axis):
    p = AxisProblem.paper(axis, 5)
    hf, hv = p.terminal_set
    from station.control.polygon import intersect_halfplanes

    verts, _ = intersect_halfplanes(hf, hv, p.box_lo * 1.1, p.box_hi * 1.1)
    acl = p.A + p.B @ p.K
    nxt = verts @ acl.T
    # vertices map inside the set: invariance of a polytope under a linear map (rounding 1e-10)
    assert np.all(nxt @ hf.T <= hv + 1e-10)
    u = verts @ p.K.T
    assert np.all(u <= p.u_max_mps2 + 1e-10) and np.all(u >= p.u_min_mps2 - 1e-10)
    c, cv = p.state_halfspaces()
    assert np.all(verts @ c.T <= cv + 1e-10)
    # redundancy removed: every row is a real edge (two vertices on it)
    on = np.abs(verts @ hf.T - hv) < 1e-9
    assert np.all(on.sum(axis=0) == 2)


def test_feasible_set_grows_with_horizon_and_stays_in_box():
    areas = [area(AxisProblem.paper("x", n).feasible_set[2]) for n in (1, 3, 5, 30)]
    assert all(a <= b + 1e-12 for a, b in zip(areas, areas[1:], strict=False))
    assert areas[-1] <= 3.0 * 2.0 + 1e-12


def test_exact_duplicate_rows_are_removed_once():
    g = np.array([[1.0, 0.0], [2.0, 0.0], [0.0, 1.0]])
    w = np.array([1.0, 2.0, 1.0])
    s = np.zeros((3, 2))
    g2, w2, _, dropped = remove_duplicate_rows(g, w, s)
    assert dropped == 1 and len(w2) == 2
    np.testing.assert_array_equal(g2, [[1.0, 0.0], [0.0, 1.0]])


def test_input_bounds_must_contain_zero():
    with pytest.raises(InfeasibleError, match="axis q"):
        AxisProblem("q", 5, 1.0, 1.0, 0.1, 0.5)


def test_problem_hash_changes_with_parameters():
    a = AxisProblem.paper("x", 30)
    assert a.key() == AxisProblem.paper("x", 30).key()
    assert a.key() != AxisProblem.paper("x", 31).key()
    assert a.key() != AxisProblem.paper("z", 30).key()

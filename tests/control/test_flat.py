"""Flat-output maps and constraint sets (spec sections 2 to 4)."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import minimize

from station.control.flat import (
    G_MPS2,
    InputLimits,
    box_B,
    in_U,
    in_Vc,
    input_map,
    inverse_map,
    vc_tilde_halfspaces,
    vc_tilde_vertices,
)

LIM = InputLimits.paper()


def _sample_vc(rng, n):
    """Uniform samples of Vc by rejection from its bounding box."""
    r = LIM.tmax_mps2 * np.sin(LIM.eps_max_rad)
    pts = rng.uniform([-r, -r, -G_MPS2], [r, r, LIM.tmax_mps2 - G_MPS2], size=(20 * n, 3))
    return pts[in_Vc(pts, LIM)][:n]


@settings(max_examples=200, deadline=None)
@given(
    v=st.tuples(*[st.floats(-3, 3)] * 2, st.floats(-9.0, 4.0)),
    psi=st.floats(-np.pi, np.pi),
)
def test_round_trip_h_of_u_of_v_is_v(v, psi):
    v = np.array([v])
    back = input_map(inverse_map(v, [psi]), [psi])
    # double-precision trigonometry round trip: errors of a few ulps of |v| ~ 10 m/s^2
    np.testing.assert_allclose(back, v, atol=1e-12)


def test_vc_maps_into_U_for_every_yaw():
    rng = np.random.default_rng(1)
    v = _sample_vc(rng, 5000)
    psi = rng.uniform(-np.pi, np.pi, len(v))
    assert in_U(inverse_map(v, psi), LIM, tol=1e-12).all()


def test_box_B_matches_paper_and_vertices_in_Vc():
    vb = box_B(LIM)
    # the paper prints four digits
    np.testing.assert_allclose(vb, [0.8154, 0.8154, 3.27], atol=6e-4)
    corners = np.array(np.meshgrid(*[[-1, 1]] * 3)).reshape(3, -1).T * vb
    assert in_Vc(corners, LIM, tol=1e-9).all()


def test_box_B_agrees_with_numerical_maximization():
    def corners(x):
        return np.array(np.meshgrid(*[[-1, 1]] * 3)).reshape(3, -1).T * x

    def cons(x):
        c = corners(x)
        vz = c[:, 2] + G_MPS2
        r2 = c[:, 0] ** 2 + c[:, 1] ** 2
        return np.concatenate(
            [LIM.tmax_mps2**2 - r2 - vz**2, vz**2 * np.tan(LIM.eps_max_rad) ** 2 - r2]
        )

    res = minimize(
        lambda x: -np.sum(np.log(x)),
        x0=[0.3, 0.3, 1.0],
        constraints=[{"type": "ineq", "fun": cons}],
        bounds=[(1e-3, 5), (1e-3, 5), (1e-3, G_MPS2 - 1e-3)],
        method="SLSQP",
        options={"ftol": 1e-14, "maxiter": 500},
    )
    assert res.success
    # SLSQP converges to ~1e-6 on this smooth problem
    np.testing.assert_allclose(res.x, box_B(LIM), rtol=1e-4)


def test_vc_tilde_inside_vc_and_halfspaces_match_vertices():
    rng = np.random.default_rng(2)
    for l1, l2 in [(5, 2), (8, 3), (16, 4)]:
        verts = vc_tilde_vertices(LIM, l1, l2)
        assert in_Vc(verts, LIM, tol=1e-9).all()
        a, b = vc_tilde_halfspaces(LIM, l1, l2)
        assert np.all(verts @ a.T <= b + 1e-9)
        # random convex combinations of the vertices lie in Vc (Vc is convex) and in {Av<=b}
        w = rng.dirichlet(np.ones(len(verts)), size=2000)
        pts = w @ verts
        assert in_Vc(pts, LIM, tol=1e-9).all()
        assert np.all(pts @ a.T <= b + 1e-9)
        # every facet is supported by at least three vertices (rows are real facets)
        on = np.abs(verts @ a.T - b) < 1e-9
        assert np.all(on.sum(axis=0) >= 3)


def test_vc_tilde_grows_towards_vc():
    rng = np.random.default_rng(3)
    v = _sample_vc(rng, 4000)
    shares = []
    for l1, l2 in [(5, 2), (12, 4), (40, 8)]:
        a, b = vc_tilde_halfspaces(LIM, l1, l2)
        shares.append(np.mean(np.all(v @ a.T <= b + 1e-12, axis=1)))
    assert shares[0] < shares[1] < shares[2] and shares[2] > 0.95

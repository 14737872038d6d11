"""Flat-output maps and constraint sets (spec sections 2 to 4)."""

import numpy as np
import pytest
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


# --- a minimum thrust Tmin in U -----------------------------------------------------------------

TMIN = InputLimits(tmax_mps2=1.42 * G_MPS2, eps_max_rad=0.1745, tmin_mps2=0.6 * G_MPS2)


def test_tmin_cuts_vc_tilde_at_its_floor_and_nothing_else():
    plain = InputLimits(tmax_mps2=TMIN.tmax_mps2, eps_max_rad=TMIN.eps_max_rad)
    a0, b0 = vc_tilde_halfspaces(plain, 9, 3)
    a1, b1 = vc_tilde_halfspaces(TMIN, 9, 3)
    floor = TMIN.tmin_mps2 - G_MPS2
    rng = np.random.default_rng(3)
    pts = rng.uniform([-3, -3, -G_MPS2 - 0.5], [3, 3, 5.0], size=(200_000, 3))
    inside_new = np.all(pts @ a1.T <= b1, axis=1)
    expected = np.all(pts @ a0.T <= b0, axis=1) & (pts[:, 2] >= floor)
    # the same set: points further than 1e-9 m/s^2 from every facet agree exactly
    near = np.min(np.abs(np.hstack([pts @ a1.T - b1, (pts[:, 2] - floor)[:, None]])), axis=1)
    far = near > 1e-9
    np.testing.assert_array_equal(inside_new[far], expected[far])
    assert len(b1) == len(b0) + 1  # one new facet: the floor v3 = Tmin - g
    assert np.isclose(vc_tilde_vertices(TMIN)[:, 2].min(), floor, atol=1e-12)


def test_every_point_of_vc_tilde_with_tmin_maps_into_U_for_every_yaw():
    verts = vc_tilde_vertices(TMIN, 9, 3)
    rng = np.random.default_rng(4)
    w = rng.dirichlet(np.ones(len(verts)) * 0.3, size=20000)
    pts = np.vstack([verts, w @ verts])  # the vertices and convex combinations of them
    yaw = rng.uniform(-np.pi, np.pi, len(pts))
    u = inverse_map(pts, yaw)
    # trigonometry of |v| ~ 10 m/s^2: a few ulps
    assert in_U(u, TMIN, tol=1e-12).all()
    assert in_Vc(pts, TMIN, tol=1e-9).all()  # in squares of m/s^2: ~1e-11 of Tmax^2
    assert u[:, 0].min() >= TMIN.tmin_mps2 - 1e-12
    # and U itself: a thrust under Tmin is out
    assert not in_U([[0.59 * G_MPS2, 0.0, 0.0]], TMIN)[0]
    assert in_U([[0.61 * G_MPS2, 0.0, 0.0]], TMIN)[0]


def test_tmin_bounds_and_box_b():
    with pytest.raises(ValueError, match="tmin_mps2"):
        InputLimits(tmin_mps2=G_MPS2)  # no hover left
    with pytest.raises(ValueError, match="tmin_mps2"):
        # under g but above the ring Tmax cos(eps) = 0.965 g
        InputLimits(tmax_mps2=1.01 * G_MPS2, eps_max_rad=0.3, tmin_mps2=0.98 * G_MPS2)
    # Tmin = 0 is the paper: box_B unchanged (spec section 8)
    # (the paper prints vB = (0.8154, 0.8154, 3.27): 2e-4 covers its rounding of the x, y)
    np.testing.assert_allclose(box_B(InputLimits.paper()), [0.8154, 0.8154, 3.27], atol=2e-4)
    # a Tmin above g - vB_3 caps the box's floor at Tmin - g and keeps it inside Vc
    high = InputLimits(tmin_mps2=0.8 * G_MPS2)
    vb = box_B(high)
    assert vb[2] == pytest.approx(0.2 * G_MPS2)
    corners = np.array(np.meshgrid(*[[-w, w] for w in vb])).reshape(3, -1).T
    assert in_Vc(corners, high, tol=1e-12).all()

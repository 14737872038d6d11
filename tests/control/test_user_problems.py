"""Explicit laws of problems a user configures (issue #13): slow sampling, horizon 1, merged
regions, redundant rows, the one-state path. Every law is checked against the online QP."""

import numpy as np
import pytest
from scipy.spatial import ConvexHull

from station.control import AxisProblem, synthesize
from station.control.online import OnlineAxisMPC, ParametricQP
from station.control.polygon import area, convex_hull, minkowski_segment
from station.control.verify import sample_feasible, verify

#: the online QP (daqp) runs at a primal tolerance of 1e-10 and the law is exact up to
#: rounding (~1e-13 seen), so 1e-6 flags only a real disagreement (as in station/control/verify.py)
QP_ATOL = 1e-6


def _matches_online_qp(p: AxisProblem, law, n: int = 1500, seed: int = 0) -> None:
    x = sample_feasible(p, n, np.random.default_rng(seed))
    u, reg = law.evaluate(x)
    v, ok = OnlineAxisMPC(p).solve_batch(x)
    assert ok.all() and (reg >= 0).all()
    np.testing.assert_allclose(u, v, atol=QP_ATOL)


@pytest.fixture(scope="module")
def slow_axis():
    """ts 0.02 s (a 50 Hz station), horizon 1, heavy input weight: a terminal set of 174
    edges (the closed loop contracts slowly), one region per edge."""
    p = AxisProblem("x", 1, 1.5, 1.0, -0.8154, 0.8154, q=(5.0, 0.5), r=100.0, ts_s=0.02)
    return p, synthesize(p)


def test_slow_sampled_horizon_one_law_is_exact(slow_axis):
    p, law = slow_axis
    assert len(p.terminal_set[1]) > 100  # the slow case this test is about
    _matches_online_qp(p, law)
    res = verify(p, law, samples=1000)
    assert res.ok, res.failures


def test_slow_terminal_set_is_invariant_with_every_row_an_edge(slow_axis):
    p, _ = slow_axis
    from station.control.polygon import intersect_halfplanes

    hf, hv = p.terminal_set
    verts, _ = intersect_halfplanes(hf, hv, p.box_lo * 1.1, p.box_hi * 1.1)
    acl = p.A + p.B @ p.K
    # vertices map inside the set: invariance of a polytope under a linear map (rounding)
    assert np.all((verts @ acl.T) @ hf.T <= hv + 1e-9)
    u = verts @ p.K.T
    assert np.all(u <= p.u_max_mps2 + 1e-10) and np.all(u >= p.u_min_mps2 - 1e-10)
    # no redundant row: each row holds two vertices of the polygon
    assert np.all((np.abs(verts @ hf.T - hv) < 1e-9).sum(axis=0) == 2)


def test_thin_regions_along_the_velocity_bound_are_found():
    """At ts 0.02 s, Np = 3, regions ~1e-6 wide lie along the velocity bound, thinner than
    the step across a facet: they were stepped over (coverage 0.9999997). The hole repair
    now probes closer to the facet."""
    p = AxisProblem("x", 3, 1.5, 1.0, -0.8154, 0.8154, ts_s=0.02)
    law = synthesize(p)
    covered = sum(area(law.region_polygon(i)) for i in range(law.n_regions))
    # areas are sums of polygons clipped at ~1e-11 (verify's AREA_RTOL)
    assert covered == pytest.approx(area(p.feasible_set[2]), rel=1e-7)
    _matches_online_qp(p, law, n=800)


@pytest.mark.parametrize(("ts_s", "horizon"), [(0.02, 3), (0.01, 5)])
def test_thin_steep_regions_keep_the_law_continuous(ts_s, horizon):
    """Fast sampling makes wedges ~1e-9 m wide between regions along near-parallel rows,
    with steep laws (|F| up to 1e4 s^-2): stepped over, the law jumped across them (2.7e-5
    m/s^2 at ts 0.01 s, Np 10). The exploration now compares the laws on either side of
    every facet and fills the wedge; the certificate then holds."""
    p = AxisProblem("x", horizon, 1.5, 1.0, -0.8154, 0.8154, ts_s=ts_s)
    law = synthesize(p)
    res = verify(p, law, samples=500)
    assert res.ok, res.failures
    # the wedges are there (before: missing, and the certificate failed by 2e-5 m/s^2).
    # (The online QP is no oracle inside them: 1-3e-9 m inside a wedge daqp returns the
    # neighbour's active set, off by |F| x depth, ~3e-6.)
    gain_norm = np.hypot(law.region_gain[:, 0], law.region_gain[:, 1])
    assert gain_norm.max() > 1000.0
    _matches_online_qp(p, law, n=500)


@pytest.mark.parametrize(("ts_s", "horizon"), [(0.02, 30), (0.2, 8)])
def test_slow_and_fast_sampling_at_longer_horizons(ts_s, horizon):
    p = AxisProblem("x", horizon, 1.5, 1.0, -0.8154, 0.8154, ts_s=ts_s)
    law = synthesize(p)
    _matches_online_qp(p, law, n=800)
    assert verify(p, law, samples=400).ok


def test_horizon_one_paper_axis_is_exact():
    p = AxisProblem.paper("x", 1)
    law = synthesize(p)
    _matches_online_qp(p, law)
    assert verify(p, law, samples=500).ok


def test_merged_law_has_the_same_input_with_fewer_regions():
    p = AxisProblem("x", 30, 1.5, 1.0, -0.6222, 0.6222)  # a station tracking law
    merged, plain = synthesize(p), synthesize(p, merge=False)
    assert merged.n_critical == plain.n_critical == plain.n_regions
    assert merged.n_regions < plain.n_regions
    assert merged.nbytes < plain.nbytes
    x = sample_feasible(p, 4000, np.random.default_rng(4))
    # both laws are the same affine pieces; merging only joins equal laws (GAIN_TOL 1e-10,
    # states O(1)), so the inputs agree to rounding
    np.testing.assert_allclose(merged.evaluate(x)[0], plain.evaluate(x)[0], atol=1e-9)
    _matches_online_qp(p, merged)
    res = verify(p, merged, samples=1000)
    assert res.ok, res.failures
    # states outside the feasible set stay outside
    out = np.random.default_rng(5).uniform(p.box_lo * 1.3, p.box_hi * 1.3, size=(3000, 2))
    np.testing.assert_array_equal(merged.locate(out) >= 0, plain.locate(out) >= 0)


def test_distinct_laws_are_stored_once():
    law = synthesize(AxisProblem.paper("x", 30))
    assert len(law.gain) < law.n_regions
    # the saturated laws u = +-u_max are among them, once each
    sat = np.isclose(np.abs(law.gain[:, 2]), AxisProblem.paper("x", 30).u_max_mps2)
    # F = 0 there in exact arithmetic; the KKT products leave rounding (~4e-16 seen)
    assert np.sum(sat & np.all(np.abs(law.gain[:, :2]) < 1e-12, axis=1)) == 2


def test_evaluate_one_equals_the_batch_path():
    p = AxisProblem("tight", 10, 1.5, 1.0, -0.45, 0.5)
    law = synthesize(p)
    rng = np.random.default_rng(9)
    x = np.vstack(
        [
            sample_feasible(p, 500, rng),
            rng.uniform(-1.7, 1.7, size=(500, 2)),
            law.verts,  # boundaries, shared vertices
            [[np.nan, 0.0], [0.0, np.inf], [1.5, 1.0], [-1.5, -1.0]],
        ]
    )
    u_b, r_b = law.evaluate(x)  # vectorized (more than SCALAR_BATCH states)
    one = [law.evaluate_one(float(a), float(b)) for a, b in x]
    u_1 = np.array([u for u, _ in one])
    r_1 = np.array([r for _, r in one])
    np.testing.assert_array_equal(r_1, r_b)
    # same region and the same float operations in another order: rounding only
    np.testing.assert_allclose(u_1, u_b, rtol=0, atol=1e-13, equal_nan=True)
    u_s, r_s = law.evaluate(x[:3])  # a tiny batch goes through evaluate_one
    np.testing.assert_array_equal(r_s, r_b[:3])


def test_reduced_qp_has_the_same_optimizer_where_feasible():
    p = AxisProblem("x", 30, 1.5, 1.0, -0.6222, 0.6222, ts_s=0.02)
    full, red = p.qp, p.reduced_qp
    assert len(red.w) < len(full.w)  # this problem has redundant state rows
    x = sample_feasible(p, 300, np.random.default_rng(1))
    a, b = ParametricQP(full), ParametricQP(red)
    for xi in x:
        ra, rb = a.solve(xi), b.solve(xi)
        assert ra.ok and rb.ok
        # two solves of one strictly convex QP at daqp's tolerance
        np.testing.assert_allclose(rb.z, ra.z, atol=1e-7)
    # outside the feasible set the reduced QP refuses, like the full one
    fa, fb, fv = p.feasible_set
    centre = fv.mean(axis=0)
    for v in fv:
        xi = v + 1e-4 * (v - centre)
        assert not a.solve(xi).ok and not b.solve(xi).ok


def test_convex_hull_and_minkowski_segment_match_qhull():
    rng = np.random.default_rng(3)
    for _ in range(20):
        pts = rng.normal(size=(40, 2))
        hull = convex_hull(pts)
        ref = pts[ConvexHull(pts).vertices]
        assert area(hull) == pytest.approx(area(ref), rel=1e-12)
        assert len(hull) == len(ref)
        d0, d1 = rng.normal(size=2), rng.normal(size=2)
        ms = minkowski_segment(hull, d0, d1)
        both = np.vstack([ref + d0, ref + d1])
        assert area(ms) == pytest.approx(area(both[ConvexHull(both).vertices]), rel=1e-12)


def test_law_set_of_a_few_drones_takes_the_scalar_path_with_the_same_answer():
    from station.control import LawSet

    laws = [synthesize(AxisProblem.paper(a, 10)) for a in "xyz"]
    ls = LawSet(laws)
    x = np.random.default_rng(8).uniform(-1.6, 1.6, size=(3, 40, 2))
    u_big, r_big = ls.evaluate(x)  # vectorized
    for k in range(0, 40, 4):
        u, r = ls.evaluate(x[:, k : k + 4])  # 4 drones: evaluate_one per law
        np.testing.assert_array_equal(r, r_big[:, k : k + 4])
        np.testing.assert_allclose(u, u_big[:, k : k + 4], rtol=0, atol=1e-13, equal_nan=True)

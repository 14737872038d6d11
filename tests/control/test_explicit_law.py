"""The explicit law: agreement with the online QP, geometry certificates, storage, location."""

import dataclasses

import numpy as np
import pytest

from station.control import AxisProblem, ExplicitLaw, LawSet, cached_law, synthesize
from station.control.mpqp import solve_mpqp
from station.control.online import OnlineAxisMPC
from station.control.polygon import area, intersection_area
from station.control.verify import sample_feasible, verify


@pytest.fixture(scope="module", params=[("x", 5), ("z", 5), ("x", 30), ("y", 100), ("tight", 10)])
def case(request):
    axis, n = request.param
    if axis == "tight":
        # small, asymmetric input bounds (a tracking box): many thin regions, some of which
        # a QP at default tolerance (1e-6) misses
        p = AxisProblem("tight", n, 1.5, 1.0, -0.45, 0.5)
    else:
        p = AxisProblem.paper(axis, n)
    return p, synthesize(p)


def test_law_matches_online_qp_and_respects_bounds(case):
    p, law = case
    rng = np.random.default_rng(0)
    x = sample_feasible(p, 1500, rng)
    u, reg = law.evaluate(x)
    v, ok = OnlineAxisMPC(p).solve_batch(x)
    assert ok.all() and (reg >= 0).all()
    # daqp's tolerance is 1e-6; the law is exact up to rounding
    np.testing.assert_allclose(u, v, atol=1e-6)
    assert np.all(u <= p.u_max_mps2 + 1e-12) and np.all(u >= p.u_min_mps2 - 1e-12)


def test_certificates_pass(case):
    p, law = case
    res = verify(p, law, samples=500)
    assert res.ok, res.failures
    assert abs(res.coverage - 1.0) < 1e-7


def test_states_outside_feasible_set_get_no_input(case):
    p, law = case
    fa, fb, _ = p.feasible_set
    rng = np.random.default_rng(5)
    x = rng.uniform(p.box_lo * 1.3, p.box_hi * 1.3, size=(4000, 2))
    outside = np.any(x @ fa.T > fb + 1e-6, axis=1)
    u, reg = law.evaluate(x[outside])
    assert (reg == -1).all() and np.isnan(u).all()


def test_grid_location_equals_sequential_search(case):
    _, law = case
    rng = np.random.default_rng(7)
    x = rng.uniform(-1.6, 1.6, size=(800, 2))
    u1, r1 = law.evaluate(x)
    u2, r2 = law.evaluate_sequential(x)
    # a state on a shared facet may be given to either region; the law is continuous there
    np.testing.assert_allclose(u1, u2, atol=1e-9, equal_nan=True)
    np.testing.assert_array_equal(r1 >= 0, r2 >= 0)


def test_adjacency_is_symmetric_and_geometric(case):
    _, law = case
    for i in range(law.n_regions):
        for j in law.neighbours(i):
            assert i in law.neighbours(j)
    # every region of a connected feasible set with more than one region has a neighbour
    if law.n_regions > 1:
        assert all(len(law.neighbours(i)) > 0 for i in range(law.n_regions))


def test_save_load_round_trip(tmp_path, case):
    p, law = case
    path = law.save(tmp_path / "law.npz")
    back = ExplicitLaw.load(path)
    assert back.key == p.key() and back.n_regions == law.n_regions
    x = sample_feasible(p, 300, np.random.default_rng(1))
    np.testing.assert_array_equal(back.evaluate(x)[0], law.evaluate(x)[0])
    assert law.nbytes > 0


def test_law_set_evaluates_axes_as_one_batch():
    laws = [synthesize(AxisProblem.paper(a, 10)) for a in "xyz"]
    ls = LawSet(laws)
    x = np.random.default_rng(3).uniform(-1.6, 1.6, size=(3, 500, 2))
    u, reg = ls.evaluate(x)
    for i, law in enumerate(laws):
        ui, ri = law.evaluate(x[i])
        np.testing.assert_array_equal(ri, reg[i])
        np.testing.assert_array_equal(ui, u[i])


def test_degenerate_active_sets_leave_no_hole_or_overlap():
    """Rows that are linearly dependent on others (v0 + v1 <= 2 vmax, v0 + v2 >= 2 vmin)
    are redundant: the optimizer is unchanged, but active sets holding them lose LICQ and
    several active sets describe one region."""
    p = AxisProblem.paper("x", 10)
    qp, n = p.qp, p.horizon
    extra = np.zeros((2, n))
    extra[0, [0, 1]] = 1.0
    extra[1, [0, 2]] = -1.0
    qp2 = dataclasses.replace(
        qp,
        G=np.vstack([qp.G, extra]),
        w=np.concatenate([qp.w, [2 * p.u_max_mps2, -2 * p.u_min_mps2]]),
        S=np.vstack([qp.S, np.zeros((2, 2))]),
    )
    sol = solve_mpqp(p, qp2)
    polys = [r.verts for r in sol.regions]
    feas = area(p.feasible_set[2])
    # union area equals the feasible area, and no two regions share area (clipping ~1e-11)
    assert abs(sum(area(q) for q in polys) - feas) < 1e-8 * feas
    for i in range(len(polys)):
        for j in range(i + 1, len(polys)):
            assert intersection_area(polys[i], polys[j]) < 1e-10
    x = sample_feasible(p, 1000, np.random.default_rng(2))
    ref = synthesize(p).evaluate(x)[0]
    for r in sol.regions:
        inside = np.all(x @ r.A.T <= r.b + 1e-9, axis=1)
        np.testing.assert_allclose(x[inside] @ r.zF[0] + r.zf[0], ref[inside], atol=1e-9)


def test_intersection_area_of_a_polygon_with_itself_is_its_area():
    sq = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    assert intersection_area(sq, sq) == pytest.approx(1.0)
    assert intersection_area(sq, sq + [0.5, 0.0]) == pytest.approx(0.5)
    assert intersection_area(sq, sq + [2.0, 0.0]) == 0.0


def test_cache_stores_once(tmp_path, monkeypatch):
    monkeypatch.setenv("STATION_CACHE_DIR", str(tmp_path))
    p = AxisProblem.paper("z", 8)
    calls = []
    law, hit = cached_law(p, on_synthesize=calls.append)
    assert not hit and calls == [p]
    law2, hit2 = cached_law(p, on_synthesize=calls.append)
    assert hit2 and len(calls) == 1 and law2.key == law.key
    assert (tmp_path / f"law-{p.key()}.npz").exists()


def test_slivers_and_boundaries_are_located(case):
    """Regions are closed sets located with a 1e-9 tolerance: every vertex of every region
    (shared vertices and facets, the thinnest places of the tiling) finds a region, and no
    kept region is a sliver below MIN_AREA."""
    from station.control.mpqp import MIN_AREA

    p, law = case
    verts = law.verts
    _, reg = law.evaluate(verts)
    assert (reg >= 0).all()
    assert min(area(law.region_polygon(i)) for i in range(law.n_regions)) > MIN_AREA
    # a state a hair outside the feasible set's boundary vertices is outside the law
    fv = p.feasible_set[2]
    centre = fv.mean(axis=0)
    _, reg_out = law.evaluate(fv + 1e-6 * (fv - centre))
    assert (reg_out == -1).all()

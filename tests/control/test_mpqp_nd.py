"""The n-D mpQP solver and its explicit law: exact against the QP, a tiling, resumable.

The 6-D problem at horizon 2 takes minutes; it is measured by ``bench/bench_sixd.py`` and
``station paper --sixd-explicit``. Here: the per-axis 2-D problem (where the 2-D solver gives
a reference) and a coupled 4-D problem (two axes, an octagonal input set, MPI terminal set)
with ~600 regions, solved in a few seconds.
"""

from __future__ import annotations

from functools import cache
from pathlib import Path

import numpy as np
import pytest
from scipy.linalg import block_diag, solve_discrete_are
from scipy.optimize import linprog

from station.control.impc import condense_linear, maximal_invariant_set
from station.control.law_nd import ExplicitLawND
from station.control.mpc import AxisProblem, CondensedQP, double_integrator
from station.control.mpqp import solve_mpqp
from station.control.mpqp_nd import (
    MPQPSolutionND,
    ProblemData,
    Progress,
    first_input,
    lp_max,
    solve_mpqp_nd,
)
from station.control.online import ParametricQP
from station.errors import SynthesisError

#: the law and the QP solve the same KKT system; daqp runs at a primal tolerance of 1e-10
#: (station.control.online), so the optimizers agree to ~1e-9 after the conditioning of H (~1e2)
EXACT_TOL = 1e-7
#: points this deep inside a region (unit rows, state units) are in its interior
INTERIOR = 1e-7


def four_d_qp(horizon: int = 1) -> CondensedQP:
    """x and y axes stacked, input in an octagon of radius 0.8 m/s^2 (couples the axes)."""
    a2, b2 = double_integrator(0.1)
    q2, r1 = np.diag([50.0, 5.0]), np.array([[10.0]])
    p2 = solve_discrete_are(a2, b2, q2, r1)
    k2 = -np.linalg.solve(r1 + b2.T @ p2 @ b2, b2.T @ p2 @ a2)
    a, b = block_diag(a2, a2), block_diag(b2, b2)
    q, r, p, k = block_diag(q2, q2), 10.0 * np.eye(2), block_diag(p2, p2), block_diag(k2, k2)
    ang = np.arange(8) * np.pi / 4
    av, bv = np.column_stack([np.cos(ang), np.sin(ang)]), np.full(8, 0.8)
    cx = np.vstack([np.eye(4), -np.eye(4)])
    bx = np.tile([1.5, 1.0], 2)
    cxv = np.concatenate([bx, bx])
    hf, hfv, _ = maximal_invariant_set(a + b @ k, np.vstack([cx, av @ k]), np.r_[cxv, bv])
    return condense_linear(a, b, q, r, p, horizon, (cx, cxv), (av, bv), (hf, hfv))


@cache
def four_d_solution() -> MPQPSolutionND:
    return solve_mpqp_nd(four_d_qp(), nu=2)


def law_of(sol: MPQPSolutionND, qp: CondensedQP, nu: int) -> ExplicitLawND:
    data = ProblemData(qp)
    gains, offs = first_input(sol, nu)
    bounds = (np.array([r.lo for r in sol.regions]), np.array([r.hi for r in sol.regions]))
    return ExplicitLawND.from_regions(
        "test", {"n": len(sol.regions)}, [(r.A, r.b) for r in sol.regions], gains, offs,
        bounds, data.box_lo, data.box_hi,
    )  # fmt: skip


@cache
def four_d_law() -> ExplicitLawND:
    return law_of(four_d_solution(), four_d_qp(), 2)


def samples_in_box(qp: CondensedQP, n: int, seed: int) -> np.ndarray:
    data = ProblemData(qp)
    rng = np.random.default_rng(seed)
    return data.box_lo + (data.box_hi - data.box_lo) * rng.random((n, qp.F.shape[1]))


def qp_first_inputs(qp: CondensedQP, states: np.ndarray, nu: int) -> tuple[np.ndarray, np.ndarray]:
    solver = ParametricQP(qp)
    u = np.full((len(states), nu), np.nan)
    ok = np.zeros(len(states), dtype=bool)
    for k, x in enumerate(states):
        res = solver.solve(x)
        if res.ok:
            u[k], ok[k] = res.z[:nu], True
    return u, ok


# ---- small LPs ----------------------------------------------------------------------------
def test_lp_max_agrees_with_highs() -> None:
    rng = np.random.default_rng(3)
    a = rng.normal(size=(60, 6))
    a /= np.linalg.norm(a, axis=1)[:, None]
    b = rng.uniform(0.5, 1.5, 60)
    for k in range(20):
        c = rng.normal(size=6)
        sol = lp_max(c, a, b)
        ref = linprog(-c, A_ub=a, b_ub=b, bounds=[(None, None)] * 6, method="highs")
        assert sol is not None
        # both solve to ~1e-9 (daqp's proximal LP at primal_tol 1e-12; HiGHS' default 1e-7
        # feasibility is the looser one)
        np.testing.assert_allclose(sol[1], -ref.fun, atol=1e-6, err_msg=f"objective {k}")
    assert lp_max(np.ones(6), np.vstack([a, -a[:1]]), np.r_[b, -b[0] - 1.0]) is None


# ---- 2-D: the same partition as the polygon-based solver ------------------------------------
def test_two_d_matches_the_polygon_solver() -> None:
    problem = AxisProblem.paper("x", 5)
    sol_nd = solve_mpqp_nd(problem.qp, nu=1)
    sol_2d = solve_mpqp(problem, problem.qp)  # the same rows (issue 13 solves a reduced QP)
    assert {r.active for r in sol_nd.regions} == {r.active for r in sol_2d.regions}
    law = law_of(sol_nd, problem.qp, 1)
    x = samples_in_box(problem.qp, 3000, seed=1)
    u_qp, ok = qp_first_inputs(problem.qp, x, 1)
    u, reg = law.evaluate(x)
    assert np.all(reg[ok] >= 0), "a feasible state outside every region"
    assert np.all(reg[~ok] < 0), "an infeasible state inside a region"
    np.testing.assert_allclose(u[ok], u_qp[ok], atol=EXACT_TOL)


# ---- 4-D: exact, a tiling of the feasible set --------------------------------------------------
def test_four_d_law_is_exact_against_the_qp_and_covers_the_feasible_set() -> None:
    qp, law = four_d_qp(), four_d_law()
    sol = four_d_solution()
    assert sol.unresolved_facets == 0
    assert law.n_regions > 100  # coupled by the octagon: far more than a product of 1-D laws
    x = samples_in_box(qp, 10000, seed=2)
    u_qp, ok = qp_first_inputs(qp, x, 2)
    assert ok.sum() > 500  # ~8 % of the box is feasible
    u, reg = law.evaluate(x)
    assert np.all(reg[ok] >= 0), f"{np.sum(reg[ok] < 0)} feasible states in no region"
    assert np.all(reg[~ok] < 0), "an infeasible state inside a region"
    np.testing.assert_allclose(u[ok], u_qp[ok], atol=EXACT_TOL)
    # one state at a time (the controller's path) gives the same
    for k in np.flatnonzero(ok)[:200]:
        u1, r1 = law.evaluate_one(x[k])
        assert r1 >= 0
        np.testing.assert_allclose(u1, u_qp[k], atol=EXACT_TOL)


def test_four_d_regions_do_not_overlap() -> None:
    sol = four_d_solution()
    x = samples_in_box(four_d_qp(), 4000, seed=4)
    a = np.vstack([r.A for r in sol.regions])
    b = np.concatenate([r.b for r in sol.regions])
    owner = np.repeat(np.arange(len(sol.regions)), [len(r.b) for r in sol.regions])
    viol = x @ a.T - b  # (n, rows)
    worst = np.full((len(x), len(sol.regions)), -np.inf)
    np.maximum.at(worst.T, owner, viol.T)
    interior = (worst < -INTERIOR).sum(axis=1)
    assert interior.max() <= 1, "a sampled state in the interior of two regions"
    assert len({r.active for r in sol.regions}) == len(sol.regions)


def test_law_regions_hold_their_chebyshev_centres_and_laws_are_continuous() -> None:
    sol, law = four_d_solution(), four_d_law()
    centers = np.array([r.center for r in sol.regions])
    u, reg = law.evaluate(centers)
    assert np.all(reg >= 0)
    gains, offs = first_input(sol, 2)
    # at its own centre every region's law is the law the locator returns (a centre is in
    # exactly one region, so this checks the gains were packed in order)
    np.testing.assert_allclose(u, np.einsum("lij,lj->li", gains, centers) + offs, atol=1e-12)


# ---- symmetries: image regions without LPs ------------------------------------------------
def four_d_symmetries() -> list[tuple[np.ndarray, np.ndarray]]:
    """The x flip, the y flip and the x-y swap: the octagon and the box are invariant."""
    flip_x = np.diag([-1.0, -1.0, 1.0, 1.0])
    swap = np.eye(4)[[2, 3, 0, 1]]
    return [(flip_x, np.diag([-1.0, 1.0])), (swap, np.eye(2)[[1, 0]])]


@cache
def four_d_symmetric_solution() -> MPQPSolutionND:
    return solve_mpqp_nd(four_d_qp(), nu=2, symmetries=four_d_symmetries())


def test_symmetric_run_is_exact_covers_and_explores_a_fraction() -> None:
    qp = four_d_qp()
    sym, full = four_d_symmetric_solution(), four_d_solution()
    assert ProblemData(qp, 2, four_d_symmetries()).symmetries.__len__() == 7  # order 8 group
    # most regions are images (a region and its 7 images are found from one exploration)
    assert sym.mirrors > 0.7 * len(sym.regions)
    assert sym.qp_solves < 0.5 * full.qp_solves
    # the same partition: every active set of the full run and no other
    assert {r.active for r in sym.regions} == {r.active for r in full.regions}
    law = law_of(sym, qp, 2)
    x = samples_in_box(qp, 10000, seed=7)
    u_qp, ok = qp_first_inputs(qp, x, 2)
    u, reg = law.evaluate(x)
    assert np.all(reg[ok] >= 0), f"{np.sum(reg[ok] < 0)} feasible states in no region"
    assert np.all(reg[~ok] < 0), "an infeasible state inside a region"
    np.testing.assert_allclose(u[ok], u_qp[ok], atol=EXACT_TOL)
    # the image of a region's centre lies in the image region, where the law is the image
    # of the law: u(T c) = Pu u(c)
    data = ProblemData(qp, 2, four_d_symmetries())
    by_active = {r.active: r for r in sym.regions}
    for r in sym.regions[:100]:
        for g in data.symmetries:
            img = by_active[data.image(g, r.active)]
            tc = g.T @ r.center
            assert np.all(img.A @ tc <= img.b - 0.5 * r.radius)
            assert np.all((img.lo <= tc) & (tc <= img.hi))
            np.testing.assert_allclose(
                img.zF @ tc + img.zf, g.Pu @ (r.zF @ r.center + r.zf), atol=1e-12
            )


def test_a_law_storing_one_fundamental_domain_is_exact_and_covers(tmp_path: Path) -> None:
    qp, sol = four_d_qp(), four_d_symmetric_solution()
    data = ProblemData(qp, 2, four_d_symmetries())
    gains, offs = first_input(sol, 2)
    bounds = (np.array([r.lo for r in sol.regions]), np.array([r.hi for r in sol.regions]))
    law = ExplicitLawND.from_regions(
        "test", {}, [(r.A, r.b) for r in sol.regions], gains, offs, bounds, data.box_lo,
        data.box_hi, [(g.T, g.Pu) for g in data.symmetries],
    )  # fmt: skip
    assert law.n_regions < 0.4 * len(sol.regions)  # ~1/8 plus those straddling the domain
    x = samples_in_box(qp, 10000, seed=9)
    u_qp, ok = qp_first_inputs(qp, x, 2)
    u, reg = law.evaluate(x)
    assert np.all(reg[ok] >= 0), f"{np.sum(reg[ok] < 0)} feasible states in no region"
    assert np.all(reg[~ok] < 0), "an infeasible state inside a region"
    np.testing.assert_allclose(u[ok], u_qp[ok], atol=EXACT_TOL)
    for k in np.flatnonzero(ok)[:300]:
        u1, r1 = law.evaluate_one(x[k])
        np.testing.assert_allclose(u1, u_qp[k], atol=EXACT_TOL)
    back = ExplicitLawND.load(law.save(tmp_path / "law.npz"))
    np.testing.assert_array_equal(back.evaluate(x[:300])[0], u[:300])


def test_the_six_d_mpc_has_the_dihedral_symmetries() -> None:
    from station.analysis.paper_sixd import sixd_symmetries
    from station.control.impc import ImplicitMPC6D

    for horizon in (1, 2):
        mpc = ImplicitMPC6D(horizon)
        data = ProblemData(mpc.qp, 3, sixd_symmetries(mpc))
        assert len(data.symmetries) == 7  # x flip, y flip, x-y swap generate an order-8 group
        # and the z flip is not one (thrust and gravity: Vc~ is not symmetric in v_z)
        flip_z = np.diag([1.0, 1.0, 1.0, 1.0, -1.0, -1.0])
        p_z = np.kron(np.eye(horizon), np.diag([1.0, 1.0, -1.0]))
        with pytest.raises(SynthesisError, match="does not map"):
            ProblemData(mpc.qp, 3, [(flip_z, p_z)])


def test_box_tree_candidates_are_exactly_the_boxes_holding_the_state() -> None:
    law = four_d_law()
    x = samples_in_box(four_d_qp(), 500, seed=8)
    for z in x:
        brute = np.flatnonzero(np.all((law.reg_lo <= z + 1e-8) & (law.reg_hi >= z - 1e-8), axis=1))
        np.testing.assert_array_equal(np.sort(law.candidates(z)), brute)
    assert law.n_nodes < law.n_regions / 8  # each region stored once, FANOUT 16 per node


def test_a_false_symmetry_is_refused() -> None:
    rot = np.eye(4)
    c, s = np.cos(0.3), np.sin(0.3)
    rot[np.ix_([0, 2], [0, 2])] = [[c, -s], [s, c]]
    rot[np.ix_([1, 3], [1, 3])] = [[c, -s], [s, c]]
    with pytest.raises(SynthesisError, match="does not map the QP onto itself"):
        ProblemData(four_d_qp(), 2, [(rot, np.array([[c, -s], [s, c]]))])


# ---- storage and long runs --------------------------------------------------------------------
def test_save_load_round_trip(tmp_path: Path) -> None:
    law = four_d_law()
    path = law.save(tmp_path / "law.npz")
    back = ExplicitLawND.load(path)
    assert back.key == law.key and back.meta == law.meta
    for name in ExplicitLawND._ARRAYS:
        np.testing.assert_array_equal(getattr(back, name), getattr(law, name), err_msg=name)
    assert back.nbytes == law.nbytes > 0
    x = samples_in_box(four_d_qp(), 500, seed=5)
    u0, r0 = law.evaluate(x)
    u1, r1 = back.evaluate(x)
    np.testing.assert_array_equal(r0, r1)
    np.testing.assert_array_equal(u0, u1)


def test_interrupted_run_resumes_to_the_same_law(tmp_path: Path) -> None:
    ckpt = tmp_path / "run.ckpt"
    seen: list[Progress] = []

    def stop_early(p: Progress) -> None:
        seen.append(p)
        if p.processed >= 150:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        solve_mpqp_nd(four_d_qp(), nu=2, progress=stop_early, report_every=50,
                      checkpoint=ckpt, checkpoint_every_s=1e9)  # fmt: skip
    assert ckpt.exists()
    assert seen and seen[-1].regions > 0 and seen[-1].queue > 0
    resumed = solve_mpqp_nd(four_d_qp(), nu=2, checkpoint=ckpt, resume=True)
    full = four_d_solution()
    assert [r.active for r in resumed.regions] == [r.active for r in full.regions]
    for r0, r1 in zip(full.regions, resumed.regions, strict=True):
        np.testing.assert_array_equal(r0.A, r1.A)
        np.testing.assert_array_equal(r0.zF, r1.zF)


def test_interrupted_symmetric_run_resumes_to_the_same_law(tmp_path: Path) -> None:
    ckpt = tmp_path / "run.ckpt"

    def stop_early(p: Progress) -> None:
        if p.processed >= 20:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        solve_mpqp_nd(four_d_qp(), nu=2, progress=stop_early, report_every=10, checkpoint=ckpt,
                      checkpoint_every_s=1e9, symmetries=four_d_symmetries())  # fmt: skip
    # a checkpoint of the symmetric run is not one of the plain run (images are not explored)
    with pytest.raises(SynthesisError, match="another problem"):
        solve_mpqp_nd(four_d_qp(), nu=2, checkpoint=ckpt, resume=True)
    resumed = solve_mpqp_nd(four_d_qp(), nu=2, checkpoint=ckpt, resume=True,
                            symmetries=four_d_symmetries())  # fmt: skip
    full = four_d_symmetric_solution()
    assert resumed.mirrors == full.mirrors > 0
    assert [r.active for r in resumed.regions] == [r.active for r in full.regions]
    for r0, r1 in zip(full.regions, resumed.regions, strict=True):
        np.testing.assert_array_equal(r0.A, r1.A)
        np.testing.assert_array_equal(r0.zF, r1.zF)


def test_checkpoint_of_another_problem_is_refused(tmp_path: Path) -> None:
    ckpt = tmp_path / "run.ckpt"

    def stop(p: Progress) -> None:
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        solve_mpqp_nd(four_d_qp(), progress=stop, report_every=1, checkpoint=ckpt)
    with pytest.raises(SynthesisError, match="another problem"):
        solve_mpqp_nd(AxisProblem.paper("x", 3).qp, checkpoint=ckpt, resume=True)


# ---- the command ------------------------------------------------------------------------------
def test_paper_sixd_options_parse_and_an_interrupt_exits_130(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    import station.analysis.paper_sixd
    from station.cli.main import build_parser, main

    ckpt = str(tmp_path / "c.ckpt")
    args = build_parser().parse_args(
        ["paper", "--sixd-explicit", "--horizon", "2", "--checkpoint", ckpt, "--resume"]
    )
    assert args.sixd_explicit and args.resume and args.checkpoint == ckpt
    assert args.samples == 10000

    def interrupted(*_a: object, **_k: object) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(station.analysis.paper_sixd, "run_sixd_explicit", interrupted)
    assert main(["paper", "--sixd-explicit", "--horizon", "2", "--checkpoint", ckpt]) == 130
    err = capsys.readouterr().err
    assert ckpt in err and "--resume" in err

"""The tracking layer: box inside dV, u in U for feasible references, fallback, closed loop."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

from station.analysis.scenarios import SCENARIOS, run_scenario, scenario_reference
from station.control.flat import InputLimits, in_U, vc_tilde_halfspaces
from station.control.tracking import AXES, TrackingController
from station.errors import InfeasibleError
from trajectories import TrackingBox, circle, pontryagin_difference, setpoint, vref_box

HORIZON = 10  # small laws, fast synthesis; the layer does not depend on Np
LIMITS = InputLimits.paper()
# A v (|A| rows unit, |v| < 20 m/s^2) is exact to ~1e-14; the box is strictly inside dV.
TOL_SET = 1e-12


@pytest.fixture(scope="module")
def ctrls(cache) -> dict[str, TrackingController]:  # type: ignore[no-untyped-def]
    return {
        s: TrackingController.from_reference(scenario_reference(s), horizon=HORIZON)
        for s in SCENARIOS
    }


def _in_vc_tilde(v: np.ndarray, ctrl: TrackingController, tol: float = TOL_SET) -> np.ndarray:
    return np.all(v @ ctrl.vc_a.T <= ctrl.vc_b + tol, axis=1)


def _sample_feasible(ctrl: TrackingController, rng: np.random.Generator, n: int) -> np.ndarray:
    """(3, n, 2) error states inside every law's feasible set (rejection from the state box)."""
    out = np.empty((3, n, 2))
    for i, p in enumerate(ctrl.problems):
        got = np.empty((0, 2))
        while len(got) < n:
            x = rng.uniform(p.box_lo, p.box_hi, size=(4 * n, 2))
            got = np.vstack([got, x[ctrl.laws[i].locate(x) >= 0]])
        out[i] = got[:n]
    return out


def _box_corners(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    return TrackingBox(np.asarray(lo), np.asarray(hi)).vertices()


@pytest.mark.parametrize("name", SCENARIOS)
def test_tracking_box_lies_inside_dV(ctrls, name: str) -> None:
    ctrl = ctrls[name]
    lo, hi = vref_box(scenario_reference(name))
    assert_allclose(ctrl.vref_lo, lo, atol=0)  # the controller's Vref is the fleet's box
    a2, b2 = pontryagin_difference(ctrl.vc_a, ctrl.vc_b, lo, hi)
    corners = ctrl.box.vertices()
    assert np.all(corners @ a2.T < b2)  # strictly inside dV
    # equivalently: every box corner plus every Vref corner lies in Vc~
    sums = (corners[:, None, :] + _box_corners(lo, hi)[None, :, :]).reshape(-1, 3)
    assert np.all(_in_vc_tilde(sums, ctrl, tol=0.0))
    # symmetric, and x = y because Vc~ with l1 = 9 is symmetric under x <-> y (to rounding
    # of the barrier solution, 1e-10 in log-volume)
    assert_allclose(ctrl.box.lo_mps2, -ctrl.box.hi_mps2, atol=0)
    if name != "square":  # the square's Vref is not symmetric in x and y
        assert_allclose(ctrl.box.hi_mps2[0], ctrl.box.hi_mps2[1], rtol=1e-8)
    assert np.all(ctrl.box.hi_mps2 >= 0.1)


def test_laws_are_cached_by_problem_hash(ctrls, cache) -> None:  # type: ignore[no-untyped-def]
    first = ctrls["square"]
    again = TrackingController.from_reference(scenario_reference("square"), horizon=HORIZON)
    assert again.cache_hits == (True, True, True)
    assert again.law_keys == first.law_keys == tuple(p.key() for p in first.problems)
    assert all((cache / f"law-{k}.npz").exists() for k in first.law_keys)
    for i, p in enumerate(first.problems):
        assert (p.u_min_mps2, p.u_max_mps2) == (first.box.lo_mps2[i], first.box.hi_mps2[i])
        assert p.horizon == HORIZON and p.axis == AXES[i]
    assert (first.problems[2].p_max_m, first.problems[2].v_max_mps) == (1.5, 1.5)


@pytest.mark.parametrize("name", SCENARIOS)
def test_feasible_reference_and_error_give_u_in_U(ctrls, name: str) -> None:
    """v_ref anywhere in Vref (corners included), error anywhere in the feasible set, any yaw."""
    ctrl = ctrls[name]
    rng = np.random.default_rng(7)
    n = 3000
    lo, hi = ctrl.vref_lo, ctrl.vref_hi
    v_ref = rng.uniform(lo, hi, size=(n, 3))
    v_ref[:8] = _box_corners(lo, hi)  # the worst cases
    err = _sample_feasible(ctrl, rng, n)
    ref_pos = rng.uniform(-1.0, 1.0, size=(n, 3))
    ref_vel = rng.uniform(-0.5, 0.5, size=(n, 3))
    pos = ref_pos + err[:, :, 0].T
    vel = ref_vel + err[:, :, 1].T
    yaw = rng.uniform(-np.pi, np.pi, n)
    out = ctrl.step(pos, vel, yaw, ref_pos, ref_vel, v_ref)
    assert out.in_law.all() and not out.fallback.any() and not out.clipped.any()
    assert np.all(out.region >= 0)
    assert np.all(np.isfinite(out.u)) and np.all(in_U(out.u, LIMITS))  # no tolerance
    # v = d_v + v_ref exactly (no clip), d_v in the box, v in Vc~
    assert_allclose(out.v_mps2, out.d_v + v_ref, atol=1e-15)
    assert np.all(ctrl.box.contains(out.d_v))
    assert np.all(_in_vc_tilde(out.v_mps2, ctrl))
    # d_v is the law itself: the same as evaluating each axis law alone
    for i in range(3):
        u_i, _ = ctrl.laws[i].evaluate(err[i])
        assert_allclose(out.d_v[:, i], u_i, atol=1e-15)


@pytest.mark.parametrize("seed", [1, 2])
def test_random_reference_tracked_inside_U(cache, seed: int) -> None:  # type: ignore[no-untyped-def]
    """A random gentle mission: the controller built for it keeps u in U along it."""
    rng = np.random.default_rng(seed)
    n_drones = int(rng.integers(1, 4))
    # Gentle (|v_ref| <= 0.3 m/s^2): the per-axis synthesis (station/mpqp.py) currently fails
    # for input bounds below about 0.5 m/s^2 at Np = 10, i.e. for more aggressive missions.
    c = circle(rng.uniform(-0.5, 0.5, 2), rng.uniform(0.2, 0.5), rng.uniform(0.5, 1.5),
               rng.uniform(10.0, 14.0), n_drones=n_drones, spin_s=2.0)  # fmt: skip
    ref = (
        c
        if seed % 2
        else setpoint(c.start_pos_m, c.start_pos_m + rng.uniform(-1, 1, 3), max_accel_mps2=0.3)
    )
    ctrl = TrackingController.from_reference(ref, horizon=HORIZON)
    t = np.linspace(0.0, ref.duration_s, 400)
    rs = ref.evaluate(t)
    m = n_drones * len(t)
    err = _sample_feasible(ctrl, rng, m)
    flat = [x.reshape(m, 3) for x in (rs.pos_m, rs.vel_mps, rs.acc_mps2)]
    out = ctrl.step(flat[0] + err[:, :, 0].T, flat[1] + err[:, :, 1].T,
                    rng.uniform(-np.pi, np.pi, m), *flat)  # fmt: skip
    assert not out.fallback.any()
    assert np.all(in_U(out.u, LIMITS))


def test_error_outside_the_feasible_set_falls_back_inside_U(ctrls) -> None:
    ctrl = ctrls["circle"]
    err_p = np.array([[5.0, 0.0, 0.0], [1.49, -1.49, 1.49], [-40.0, 3.0, -2.0], [0.0, 0.0, 0.0],
                      [1e6, -1e6, 1e6], [np.nan, 0.0, 0.0], [0.1, 0.1, 0.1]])  # fmt: skip
    err_v = np.array([[0.0, 0.0, 0.0], [0.99, -0.99, 1.49], [-10.0, 0.5, 9.0], [3.0, -3.0, 5.0],
                      [1e6, 1e6, -1e6], [0.0, np.inf, 0.0], [0.0, 0.0, 0.0]])  # fmt: skip
    n = len(err_p)
    ref_pos = np.tile([0.5, 0.0, 1.0], (n, 1))
    ref_vel = np.tile([0.0, 0.3, 0.0], (n, 1))
    v_ref = np.tile(ctrl.vref_hi, (n, 1))
    out = ctrl.step(ref_pos + err_p, ref_vel + err_v, np.full(n, 0.4), ref_pos, ref_vel, v_ref)
    assert np.all(np.isfinite(out.u)) and np.all(np.isfinite(out.v_mps2))
    assert np.all(in_U(out.u, LIMITS))
    assert out.fallback[:6].all() and not out.fallback[6]
    expect_in = np.array([[0, 1, 1], [0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0],
                          [0, 0, 1],  # a non-finite error counts as outside
                          [1, 1, 1]], dtype=bool)  # fmt: skip
    assert np.array_equal(out.in_law, expect_in)
    assert not out.clipped.any()  # v_ref in Vref and d_v in the box: no clip needed
    assert np.all(ctrl.box.contains(out.d_v, tol=1e-15))
    # the projected state: on the ray to 0, just inside the feasible set, and its law's input
    err = np.stack([err_p[:5].T, err_v[:5].T], axis=-1)  # (3, 5, 2)
    proj = ctrl.project(err)
    for i in range(3):
        h_a, h_b = ctrl.feasible_set(i)
        out_i = ~out.in_law[:5, i]
        p, e = proj[i][out_i], err[i][out_i]
        assert np.all(p @ h_a.T <= h_b)
        # on the boundary up to the 1e-6 relative margin of the projection
        assert np.all(np.max(p @ h_a.T - h_b, axis=1) > -2e-6 * h_b.max())
        cross = p[:, 0] * e[:, 1] - p[:, 1] * e[:, 0]
        assert_allclose(cross, 0.0, atol=1e-12 * np.abs(e).max())  # on the ray to 0
        assert np.all(p * e >= 0.0)  # same direction, not reflected
        assert_allclose(proj[i][~out_i], err[i][~out_i], atol=0)
        u_i, reg = ctrl.laws[i].evaluate(proj[i])
        assert np.all(reg >= 0)
        assert_allclose(out.d_v[:5, i], u_i, atol=1e-15)
    # the law already saturates towards the error: the fallback pushes back at full authority
    assert_allclose(out.d_v[0, 0], ctrl.box.lo_mps2[0], rtol=1e-9)


def test_project_leaves_feasible_states_alone(ctrls) -> None:
    ctrl = ctrls["square"]
    err = _sample_feasible(ctrl, np.random.default_rng(3), 500)
    assert_allclose(ctrl.project(err), err, atol=0)


def test_reference_outside_vref_is_clipped_into_Vc_tilde(ctrls) -> None:
    ctrl = ctrls["setpoint"]
    rng = np.random.default_rng(5)
    n = 2000
    v_ref = rng.uniform([-8.0, -8.0, -12.0], [8.0, 8.0, 12.0], size=(n, 3))  # mostly far out
    v_ref[0] = [0.0, 0.0, -9.81]  # free fall: the apex of Vc~, T = 0
    v_ref[1] = [np.nan, 0.0, 0.0]
    zero = np.zeros((n, 3))
    yaw = rng.uniform(-np.pi, np.pi, n)
    yaw[2] = np.nan
    out = ctrl.step(zero, zero, yaw, zero, zero, v_ref)
    assert np.all(np.isfinite(out.u)) and np.all(in_U(out.u, LIMITS))
    assert np.all(_in_vc_tilde(out.v_mps2, ctrl, tol=0.0))
    outside = ~_in_vc_tilde(v_ref, ctrl, tol=0.0) & np.all(np.isfinite(v_ref), axis=1)
    assert outside.sum() > n // 2
    assert np.array_equal(out.clipped, outside)
    assert np.all(out.fallback[outside]) and out.fallback[1] and out.fallback[2]
    # the clip scales towards 0: the direction is kept
    k = np.flatnonzero(outside)
    cos = np.sum(out.v_mps2[k] * v_ref[k], axis=1) / (
        np.linalg.norm(out.v_mps2[k], axis=1) * np.linalg.norm(v_ref[k], axis=1))  # fmt: skip
    assert_allclose(cos, 1.0, atol=1e-12)
    assert_allclose(out.v_mps2[1], [0.0, 0.0, 0.0], atol=0)  # non-finite v_ref -> 0


def test_step_shapes_and_batch_of_one(ctrls) -> None:
    ctrl = ctrls["setpoint"]
    z = np.zeros(3)
    out = ctrl.step(z + 0.1, z, 0.0, z, z, z)
    assert out.u.shape == out.v_mps2.shape == out.d_v.shape == out.in_law.shape == (1, 3)
    assert out.fallback.shape == out.clipped.shape == (1,)
    with pytest.raises(ValueError, match="ref_vel_mps"):
        ctrl.step(np.zeros((2, 3)), np.zeros((2, 3)), np.zeros(2), np.zeros((2, 3)),
                  np.zeros((3, 3)), np.zeros((2, 3)))  # fmt: skip
    with pytest.raises(ValueError, match="yaw_rad"):
        ctrl.step(*(np.zeros((2, 3)),) * 2, np.zeros(3), *(np.zeros((2, 3)),) * 3)


def test_bad_boxes_are_refused_at_construction(cache) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(InfeasibleError, match="axis z"):
        TrackingController(TrackingBox(np.array([-0.5, -0.5, 0.0]), np.array([0.5, 0.5, 1.0])),
                           horizon=HORIZON)  # fmt: skip
    with pytest.raises(InfeasibleError, match="leaves Vc~"):
        TrackingController(TrackingBox(np.full(3, -2.0), np.full(3, 2.0)), horizon=HORIZON)
    a, b = vc_tilde_halfspaces(LIMITS, 9, 3)
    assert np.all(b > 0)


@pytest.mark.parametrize("name", SCENARIOS)
def test_closed_loop_converges_inside_U(ctrls, name: str) -> None:
    res = run_scenario(name, horizon=HORIZON, controller=ctrls[name])
    n = {"circle": 4, "square": 4, "setpoint": 1}[name]
    assert res["n_drones"] == n and len(res["rms_cm"]) == n
    assert res["inside_U"] == 1.0
    assert res["fallback_steps"] == [0] * n
    # after the 5 s transient the error is the discretization residual of the reference
    # (|p(t+ts) - (A xi + B v_ref)| <= ts^3/6 max|jerk|): a few millimetres at most
    assert max(res["rms_after_transient_cm"]) < 1.0
    assert max(res["max_err_after_transient_cm"]) < 2.0
    # the start offset dominates the whole-run figure: it is far larger
    assert min(res["rms_cm"]) > 5.0 * max(res["rms_after_transient_cm"])
    for d in range(n):
        assert res["rms_cm"][d] == pytest.approx(sum(res["rms_axis_cm"][d].values()))
    assert set(res["boxes"]) == set(AXES)
    assert all(res["boxes"][a]["lo"] < 0 < res["boxes"][a]["hi"] for a in AXES)


def test_nonlinear_plant_matches_exact_linearization(ctrls) -> None:
    lin = run_scenario("square", horizon=HORIZON, controller=ctrls["square"])
    nl = run_scenario("square", horizon=HORIZON, controller=ctrls["square"], plant="nonlinear")
    # h(u(v, psi), psi) = v to rounding (spec section 2)
    assert_allclose(nl["rms_cm"], lin["rms_cm"], rtol=1e-9)
    assert nl["inside_U"] == 1.0


def test_large_offset_recovers_through_the_fallback(ctrls) -> None:
    """2-3 m off (beyond pbar = 1.5 m): projected error, still u in U, and convergence."""
    res = run_scenario("setpoint", offset_m=(3.0, 3.0, -3.0), horizon=HORIZON,
                       controller=ctrls["setpoint"], settle_s=15.0, transient_s=12.0)  # fmt: skip
    assert res["inside_U"] == 1.0
    assert res["fallback_steps"][0] > 5 and res["clipped_steps"] == [0]
    assert res["max_err_after_transient_cm"][0] < 5.0


def test_unknown_scenario_and_plant() -> None:
    from station.errors import ConfigError

    with pytest.raises(ConfigError, match="scenario"):
        scenario_reference("spiral")
    with pytest.raises(ConfigError, match="plant"):
        run_scenario("setpoint", plant="quantum")


# --- a minimum thrust and a disturbance estimate -----------------------------------------------


def test_tmin_and_a_disturbance_estimate_keep_u_in_U_and_the_laws_exact(cache) -> None:  # type: ignore[no-untyped-def]
    """Tmin 0.75 g binds the box's floor once 0.15 g of estimate is set aside: every input
    with v_ref in Vref, an estimate anywhere in [-D, D] and an error in the feasible set asks
    for T >= Tmin, and the laws of the smaller box still equal the online QP."""
    from station.control.verify import verify

    g = LIMITS.g_mps2
    lim = InputLimits(tmax_mps2=1.42 * g, eps_max_rad=0.1745, tmin_mps2=0.75 * g)
    ref = scenario_reference("circle")
    dist = np.array([0.0, 0.0, 0.15 * g])
    ctrl = TrackingController.from_reference(ref, horizon=HORIZON, limits=lim,
                                             dist_lo_mps2=-dist, dist_hi_mps2=dist)  # fmt: skip
    free = TrackingController.from_reference(ref, horizon=HORIZON, dist_lo_mps2=-dist,
                                             dist_hi_mps2=dist)  # fmt: skip
    assert ctrl.box.lo_mps2[2] > free.box.lo_mps2[2]  # Tmin is what bounds the box here
    assert ctrl.vref_lo is not None and ctrl.vref_hi is not None
    # the floor is met exactly at the worst corner: box floor + Vref floor - D = Tmin - g
    assert_allclose(
        ctrl.box.lo_mps2[2] + ctrl.vref_lo[2] - dist[2], lim.tmin_mps2 - g, atol=1e-6
    )  # fmt: skip  (the barrier solver stops 1e-10 in log-volume)
    rng = np.random.default_rng(11)
    n = 4000
    v_ref = rng.uniform(ctrl.vref_lo, ctrl.vref_hi, size=(n, 3))
    v_ref[:8] = _box_corners(ctrl.vref_lo, ctrl.vref_hi)
    d_hat = np.zeros((n, 3))
    d_hat[:, 2] = rng.uniform(-dist[2], dist[2], n)
    d_hat[:8:2, 2], d_hat[1:8:2, 2] = dist[2], -dist[2]  # the estimate at its bounds
    err = _sample_feasible(ctrl, rng, n)
    ref_pos = rng.uniform(-1.0, 1.0, size=(n, 3))
    out = ctrl.step(ref_pos + err[:, :, 0].T, err[:, :, 1].T, rng.uniform(-np.pi, np.pi, n),
                    ref_pos, np.zeros((n, 3)), v_ref - d_hat)  # fmt: skip
    assert not out.clipped.any() and not out.fallback.any()
    assert np.all(in_U(out.u, lim))  # no tolerance: T >= Tmin, T <= Tmax, tilt
    assert out.u[:, 0].min() >= lim.tmin_mps2
    for problem, law in zip(ctrl.problems, ctrl.laws, strict=True):
        res = verify(problem, law, samples=2000)
        assert not res.failures, (problem.axis, res.failures)

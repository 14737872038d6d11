"""Tests of the pre-flight feasibility layer: Vref box, dV = Vc~ (-) Vref, tracking box."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose
from scipy.optimize import minimize

from station.control.flat import InputLimits, box_B, in_U, in_Vc, inverse_map, vc_tilde_halfspaces
from station.errors import InfeasibleError
from trajectories import (
    Reference,
    TrackingBox,
    check_feasible,
    check_workspace,
    circle,
    concatenate,
    hold,
    landing,
    max_volume_box,
    pontryagin_difference,
    setpoint,
    square_formation,
    takeoff,
    time_scale_until_feasible,
    tracking_box,
    vref_box,
    waypoints,
)

LIMITS = InputLimits.paper()
A_VC, B_VC = vc_tilde_halfspaces(LIMITS, 17, 4)
# Solver gap 1e-10 in log-volume; vertices are strictly inside by construction.
TOL_SET = 1e-9  # set membership slack for float rounding of A v (|A| <= 1, |v| < 20)


def _gentle_flight() -> Reference:
    up = takeoff([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]], 1.0)
    c = circle((0.5, 0.0), 0.5, 1.0, 6.0, n_drones=2, phase0_rad=np.pi, spin_s=2.0)
    return concatenate([up, setpoint(up.end_pos_m, c.start_pos_m), c, landing(c.end_pos_m)])


def _dense_acc(ref: Reference, n: int = 40001) -> np.ndarray:
    return ref.evaluate(np.linspace(0.0, ref.duration_s, n)).acc_mps2


REFS = {
    "flight": _gentle_flight,
    "circle": lambda: circle((0.0, 0.0), 0.7, 1.0, 4.0, n_drones=4, laps=2),
    "formation": lambda: square_formation(
        0.5, (0.0, 0.0), 1.0, 8.0, path="rounded_square", path_size_m=1.0, spin_s=2.0
    ),
    "waypoints": lambda: waypoints([[0, 0, 0.5], [1, 0, 1], [1, 1, 1], [0, 1, 0.5]]),
}


@pytest.mark.parametrize("name", sorted(REFS))
@pytest.mark.parametrize("spi", [2, 16])
def test_vref_box_bounds_the_acceleration_everywhere(name: str, spi: int) -> None:
    ref = REFS[name]()
    lo, hi = vref_box(ref, samples_per_interval=spi)
    acc = _dense_acc(ref)
    # The margin makes the bound hold between samples, even with 2 samples per interval.
    assert np.all(acc >= lo) and np.all(acc <= hi)
    assert np.all(lo <= 0.0) and np.all(hi >= 0.0)  # the hold at rest is part of the flight
    lo_d, hi_d = vref_box(ref, per_drone=True, samples_per_interval=spi)
    assert lo_d.shape == hi_d.shape == (ref.n_drones, 3)
    assert_allclose(lo_d.min(axis=0), lo, atol=0)  # the fleet box is the hull, exactly
    assert_allclose(hi_d.max(axis=0), hi, atol=0)  # same numbers, min/max only
    if spi == 16:
        # And it is tight: the margin h/2 max|jerk| is a few percent of the range at most.
        span = np.maximum(hi - lo, 1e-3)
        assert np.all(hi - acc.max(axis=(0, 1)) <= 0.05 * span)
        assert np.all(acc.min(axis=(0, 1)) - lo <= 0.05 * span)


@settings(max_examples=30, deadline=None)
@given(
    lo=st.lists(st.floats(-1.0, 0.0), min_size=3, max_size=3),
    hi=st.lists(st.floats(0.0, 1.0), min_size=3, max_size=3),
    seed=st.integers(0, 2**31),
)
def test_pontryagin_difference_is_exact(lo: list[float], hi: list[float], seed: int) -> None:
    lo_a, hi_a = np.array(lo), np.array(hi)
    a2, b2 = pontryagin_difference(A_VC, B_VC, lo_a, hi_a)
    assert_allclose(a2, A_VC, atol=0)  # the normals are copied, not recomputed
    corners = TrackingBox(lo_a, hi_a).vertices()
    # Exact: every row is attained with equality by some box corner (1e-12: rounding of a
    # 3-term dot product of numbers below 10).
    assert_allclose(np.max(A_VC @ corners.T, axis=1), B_VC - b2, atol=1e-12)
    rng = np.random.default_rng(seed)
    if np.all(b2 > 0):  # points of the difference plus points of the box stay in Vc~
        d = rng.uniform(-1, 1, (200, 3)) * 0.1 * b2.min()
        d = d[np.all(d @ A_VC.T <= b2, axis=1)]
        r = rng.uniform(lo_a, hi_a, (d.shape[0], 3))
        assert np.all((d + r) @ A_VC.T <= B_VC + TOL_SET)


def _slsqp_box(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Reference solution of the max-volume box by SLSQP with the exact gradient."""
    g = np.hstack([np.minimum(a, 0.0), np.maximum(a, 0.0)])

    def f(x: np.ndarray) -> float:
        return -float(np.sum(np.log(np.maximum(x[3:] - x[:3], 1e-300))))

    def df(x: np.ndarray) -> np.ndarray:
        w = x[3:] - x[:3]
        return np.concatenate([1.0 / w, -1.0 / w])

    eps = 0.5 * np.min(b / np.abs(a).sum(axis=1))
    cons = [{"type": "ineq", "fun": lambda x: b - g @ x, "jac": lambda x: -g}]
    bounds = [(None, 0.0)] * 3 + [(0.0, None)] * 3
    x0 = np.concatenate([np.full(3, -eps), np.full(3, eps)])
    res = minimize(
        f,
        x0,
        jac=df,
        bounds=bounds,
        constraints=cons,
        method="SLSQP",
        options={"ftol": 1e-14, "maxiter": 500},
    )
    assert res.success, res.message
    return res.x


@pytest.mark.parametrize("l1,l2", [(5, 2), (17, 4), (33, 8)])
def test_max_volume_box_is_inside_and_optimal(l1: int, l2: int) -> None:
    a, b = vc_tilde_halfspaces(LIMITS, l1, l2)
    a2, b2 = pontryagin_difference(a, b, [-0.3, -0.2, -0.5], [0.4, 0.2, 0.6])
    box = max_volume_box(a2, b2, min_half_width_mps2=0.0)
    assert np.all(box.lo_mps2 < 0.0) and np.all(box.hi_mps2 > 0.0)
    assert np.all(box.vertices() @ a2.T <= b2)  # strictly feasible iterates: no slack needed
    ref = _slsqp_box(a2, b2)
    # Barrier gap 1e-10 in log-volume; SLSQP ftol 1e-14 on the same objective.
    assert np.log(box.volume) >= np.log(np.prod(ref[3:] - ref[:3])) - 1e-8
    # The optimum is unique but shallow: 1e-8 in log-volume lets the corners move ~1e-4.
    assert_allclose(np.concatenate([box.lo_mps2, box.hi_mps2]), ref, atol=1e-4)


def test_symmetric_box_at_hover_is_the_papers_box_B() -> None:
    # With Vref = {0} the symmetric max-volume box in Vc~ (l1 = 17, l2 = 4) is eq. (7)'s B:
    # B touches Vc only on the cone, which this Vc~ reproduces on the axes' planes.
    box = max_volume_box(A_VC, B_VC, symmetric=True)
    assert_allclose(box.hi_mps2, box_B(LIMITS), rtol=1e-6)  # barrier gap 1e-10 in log-volume
    assert_allclose(box.lo_mps2, -box.hi_mps2, atol=0)  # built as (-w, w)


def test_max_volume_box_can_touch_the_origin_without_a_min_half_width() -> None:
    # Why the high-level default keeps 0.1 m/s^2 of authority: the cone of Vc~ narrows
    # downwards, so once Vref eats into its sides the biggest box has dlo_z = 0.
    ref = circle((0.0, 0.0), 0.5, 1.0, 8.0, n_drones=4, spin_s=2.0)
    bare = tracking_box(ref, A_VC, B_VC, min_half_width_mps2=0.0)
    assert isinstance(bare, TrackingBox)
    assert -bare.lo_mps2[2] < 1e-6
    kept = tracking_box(ref, A_VC, B_VC)
    assert isinstance(kept, TrackingBox)
    assert_allclose(kept.lo_mps2[2], -0.1, atol=1e-6)  # active bound, within the barrier gap
    assert kept.volume < bare.volume


def _naive_candidate(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    v_b = box_B(LIMITS)
    alpha = min(1.0, float(np.min(B_VC / (np.abs(A_VC) @ v_b))))  # largest scaling in Vc~
    return -alpha * v_b - lo, alpha * v_b - hi


random_refs = st.one_of(
    st.builds(
        lambda r, p, n, s: circle((0.0, 0.0), r, 1.0, p, n_drones=n, spin_s=s),
        st.floats(0.2, 1.0),
        st.floats(3.0, 12.0),
        st.integers(1, 4),
        st.sampled_from([0.0, 1.5]),
    ),
    st.builds(
        lambda x, y, z, d: setpoint([0.0, 0.0, 0.5], (x, y, z), duration_s=d),
        st.floats(-1.0, 1.0),
        st.floats(-1.0, 1.0),
        st.floats(0.2, 1.5),
        st.floats(1.0, 4.0),
    ),
    st.builds(
        lambda s, p: square_formation(s, (0.0, 0.0), 1.0, p, path_size_m=0.5, spin_s=1.0),
        st.floats(0.2, 1.0),
        st.floats(4.0, 12.0),
    ),
)


@settings(max_examples=25, deadline=None)
@given(ref=random_refs, seed=st.integers(0, 2**31))
def test_random_feasible_references_track_inside_U(ref: Reference, seed: int) -> None:
    try:
        check_feasible(ref, A_VC, B_VC, min_half_width_mps2=0.0)
    except InfeasibleError:
        ref, _ = time_scale_until_feasible(ref, A_VC, B_VC, min_half_width_mps2=0.05)
    box = tracking_box(ref, A_VC, B_VC, min_half_width_mps2=0.0)
    assert isinstance(box, TrackingBox)
    lo, hi = vref_box(ref)
    _, b2 = pontryagin_difference(A_VC, B_VC, lo, hi)
    assert np.all(box.vertices() @ A_VC.T <= b2)  # all 8 vertices in dV
    # Not worse than the naive candidate: B scaled into Vc~, then Pontryagin-minus Vref.
    c_lo, c_hi = _naive_candidate(lo, hi)
    if np.all(c_lo < 0.0) and np.all(c_hi > 0.0):
        assert box.volume >= np.prod(c_hi - c_lo) * (1 - 1e-8)  # barrier gap 1e-10
    # v = v_ref + d_v with d_v in the box lies in Vc~, hence in Vc, hence u in U for any yaw.
    rng = np.random.default_rng(seed)
    t = rng.uniform(0.0, ref.duration_s, 200)
    v_ref = ref.evaluate(t).acc_mps2.reshape(-1, 3)
    d_v = rng.uniform(box.lo_mps2, box.hi_mps2, v_ref.shape)
    d_v[:8] = box.vertices()  # the corners, the worst case
    v = v_ref + d_v
    assert np.all(v @ A_VC.T <= B_VC + TOL_SET)
    assert np.all(in_Vc(v, LIMITS, tol=TOL_SET))
    yaw = rng.uniform(-np.pi, np.pi, v.shape[0])
    assert np.all(in_U(inverse_map(v, yaw), LIMITS, tol=TOL_SET))


def _aggressive_fleet() -> Reference:
    start = np.array([[0.0, 0.0, 1.0], [0.5, 0.0, 1.0], [1.0, 0.0, 1.0]])
    target = start + [[0.2, 0.0, 0.0], [0.0, -1.5, 0.0], [0.1, 0.1, 0.0]]
    return concatenate([hold(start, 1.0), setpoint(start, target, duration_s=1.2)]).with_drone_ids(
        ["cf1", "cf2", "cf3"]
    )


def test_rejection_names_drone_segment_bound_and_amount() -> None:
    ref = _aggressive_fleet()
    with pytest.raises(InfeasibleError) as info:
        check_feasible(ref, A_VC, B_VC)
    msg = str(info.value)
    assert "drone cf2" in msg and "segment 1 'setpoint'" in msg
    assert "v_ref y" in msg and ("upper bound" in msg or "lower bound" in msg)
    assert "exceeded by" in msg and "times slower" in msg
    # The slow-down it quotes is the one time_scale_until_feasible finds for that drone
    # (check_feasible looks at each drone's own Vref first).
    quoted = float(msg.split("flying ")[1].split(" times")[0])
    _, factor = time_scale_until_feasible(ref.select([1]), A_VC, B_VC)
    assert quoted == pytest.approx(factor, rel=2e-3)  # message rounds to 3 digits
    with pytest.raises(InfeasibleError, match="drone cf2"):
        tracking_box(ref, A_VC, B_VC, per_drone=True)
    with pytest.raises(InfeasibleError, match="max_factor 1.2.*drone cf2"):
        time_scale_until_feasible(ref, A_VC, B_VC, max_factor=1.2)


def test_per_drone_boxes_are_at_least_the_fleet_box() -> None:
    ref = _gentle_flight()
    fleet = tracking_box(ref, A_VC, B_VC)
    each = tracking_box(ref, A_VC, B_VC, per_drone=True)
    assert isinstance(fleet, TrackingBox) and isinstance(each, tuple) and len(each) == 2
    for box in each:
        assert box.volume >= fleet.volume * (1 - 1e-8)  # a smaller Vref; barrier gap 1e-10


def test_time_scaling_finds_the_least_factor() -> None:
    ref = circle((0.0, 0.0), 1.0, 1.0, 2.0, n_drones=4, spin_s=1.0)
    with pytest.raises(InfeasibleError):
        check_feasible(ref, A_VC, B_VC)
    slow, factor = time_scale_until_feasible(ref, A_VC, B_VC, min_half_width_mps2=0.2)
    assert factor > 1.0
    assert slow.duration_s == pytest.approx(factor * ref.duration_s, rel=1e-12)
    box = tracking_box(slow, A_VC, B_VC, min_half_width_mps2=0.2)
    assert isinstance(box, TrackingBox) and np.all(box.hi_mps2 >= 0.2 - 1e-9)
    with pytest.raises(InfeasibleError):  # the factor is exact: 1e-4 less is not enough
        check_feasible(ref.time_scaled(factor * (1 - 1e-4)), A_VC, B_VC, min_half_width_mps2=0.2)
    same, one = time_scale_until_feasible(slow, A_VC, B_VC, min_half_width_mps2=0.2)
    assert same is slow and one == 1.0
    with pytest.raises(InfeasibleError, match="no time scaling helps"):
        time_scale_until_feasible(ref, A_VC, B_VC, min_half_width_mps2=5.0)


def test_max_volume_box_rejects_a_polytope_without_the_origin() -> None:
    _, b2 = pontryagin_difference(A_VC, B_VC, [0.0, 0.0, 0.0], [3.0, 0.0, 0.0])
    with pytest.raises(InfeasibleError, match="does not contain"):
        max_volume_box(A_VC, b2)


def _first_exit_sampling_every_drone(ref: Reference, lo, hi) -> str | None:
    """The workspace check as it was before its convex-hull shortcut: every drone sampled."""
    from trajectories.feasibility import SAMPLES_PER_INTERVAL, _sample_grid

    lo, hi = np.asarray(lo), np.asarray(hi)
    for j, seg in enumerate(ref.segments):
        tau = _sample_grid(seg, SAMPLES_PER_INTERVAL)[0].ravel()
        p = seg.spline(tau)
        over = np.maximum(p - hi, lo - p)
        if np.any(over > 0.0):
            n, d, i = np.unravel_index(int(np.argmax(over)), over.shape)
            t = ref.segment_starts_s[j] + tau[n]
            axis, x = "xyz"[i], p[n, d, i]
            return (
                f"drone {ref.drone_ids[d]}, segment {j} {seg.name!r}, t = {t:.2f} s, "
                f"{axis} = {x:.3f} m is {over[n, d, i]:.3g} m"
            )
    return None


@pytest.mark.parametrize("seed", range(8))
def test_the_workspace_check_samples_only_drones_whose_spline_can_leave(seed: int) -> None:
    # many drones, a few of them sent outside (or grazing the box): the first violation
    # reported is the one sampling every drone finds
    rng = np.random.default_rng(seed)
    n = 200
    a = rng.uniform([-1.0, -1.0, 0.2], [1.0, 1.0, 1.3], (n, 3))
    b = a.copy()
    out = rng.random(n) < 0.02 * (seed % 3)
    b[out] += rng.normal(0.0, 0.6, (int(out.sum()), 3))
    ref = concatenate([hold(a, 0.5), setpoint(a, b, duration_s=2.0), hold(b, 0.5)])
    ref = ref.with_drone_ids([f"d{k}" for k in range(n)])
    lo, hi = (-1.2, -1.2, 0.0), (1.2, 1.2, 1.5)
    want = _first_exit_sampling_every_drone(ref, lo, hi)
    if want is None:
        check_workspace(ref, lo, hi)
    else:
        with pytest.raises(InfeasibleError) as info:
            check_workspace(ref, lo, hi)
        assert want in str(info.value)


def test_workspace_rejection_names_drone_segment_axis_and_amount() -> None:
    check_workspace(_gentle_flight(), (-1.0, -1.0, 0.0), (2.0, 1.0, 1.5))  # lands on the floor
    ref = _aggressive_fleet()
    with pytest.raises(InfeasibleError) as info:
        check_workspace(ref, (-1.0, -1.0, 0.0), (2.0, 1.0, 1.5))
    msg = str(info.value)
    assert "drone cf2, segment 1 'setpoint'" in msg
    # cf2 ends at y = -1.5 m (the last sample is the segment end): 0.5 m below -1.0 m.
    assert "y = -1.500 m is 0.5 m below the lower bound -1.000 m" in msg
    with pytest.raises(InfeasibleError, match="drone cf1, segment 0 'hold'.*above the upper"):
        check_workspace(ref, (-1.0, -2.0, 0.0), (2.0, 1.0, 0.9))

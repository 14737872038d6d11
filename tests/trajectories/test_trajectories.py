"""Tests of the B-spline references: derivatives, continuity, shapes, waypoints."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose
from scipy.interpolate import BSpline

from station.errors import ConfigError, InfeasibleError
from trajectories import (
    Reference,
    circle,
    concatenate,
    hold,
    landing,
    setpoint,
    square_formation,
    square_offsets,
    takeoff,
    waypoints,
)

TS_S = 0.1  # the station's sampling time (spec section 8)


def _flight() -> Reference:
    """Take-off, transfer onto a circle, the circle with spin-up/down, landing: one drone."""
    up = takeoff([0.2, -0.3, 0.0], 1.0)
    c = circle((0.0, 0.0), 0.5, 1.0, 6.0, n_drones=1, spin_s=2.0)
    go = setpoint(up.end_pos_m, c.start_pos_m)
    return concatenate([up, go, c, landing(c.end_pos_m)])


SHAPES = {
    "setpoint": lambda: setpoint([[0.0, 0.0, 0.5], [1.0, 0.0, 0.5]], (0.6, 0.6, 0.8)),
    "circle": lambda: circle((0.1, -0.2), 0.6, 1.0, 8.0, n_drones=4, laps=2),
    "circle_spin": lambda: circle((0.0, 0.0), 0.5, 1.2, 6.0, n_drones=3, ccw=False, spin_s=1.5),
    "formation_circle": lambda: square_formation(0.4, (0.0, 0.0), 1.0, 10.0, spin_s=2.0),
    "formation_square": lambda: square_formation(
        0.4, (0.0, 0.0), 1.0, 12.0, path="rounded_square", path_size_m=1.0
    ),
    "waypoints": lambda: waypoints(
        [[0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [1.0, 1.0, 1.2], [0.0, 1.0, 1.0]]
    ),
    "flight": _flight,
}


@pytest.mark.parametrize("name", sorted(SHAPES))
def test_shapes_are_fleet_batches(name: str) -> None:
    ref = SHAPES[name]()
    t = np.linspace(0.0, ref.duration_s, 37)
    s = ref.evaluate(t)
    for arr in (s.pos_m, s.vel_mps, s.acc_mps2, s.jerk_mps3):
        assert arr.shape == (ref.n_drones, t.size, 3)
        assert np.all(np.isfinite(arr))


@pytest.mark.parametrize("name", sorted(SHAPES))
def test_derivatives_match_finite_differences(name: str) -> None:
    ref = SHAPES[name]()
    h = 1e-4
    # Stay off segment joints, where the jerk may jump.
    t = np.linspace(0.0, ref.duration_s, 101)[1:-1] + 0.37 * np.pi * 1e-3
    s = ref.evaluate(t)
    sp, sm = ref.evaluate(t + h), ref.evaluate(t - h)
    # Central differences err by h^2/6 max|next derivative|; snap and crackle of these curves
    # are below 1e3 in SI units, so 1e-8 * 1e3 / 6 < 1e-5, far above float rounding / h.
    assert_allclose((sp.pos_m - sm.pos_m) / (2 * h), s.vel_mps, atol=1e-5)
    assert_allclose((sp.vel_mps - sm.vel_mps) / (2 * h), s.acc_mps2, atol=1e-5)
    assert_allclose((sp.acc_mps2 - sm.acc_mps2) / (2 * h), s.jerk_mps3, atol=1e-4)


def test_holds_before_start_and_after_end() -> None:
    ref = _flight()
    s = ref.evaluate(np.array([-5.0, -1e-9, ref.duration_s + 1e-9, ref.duration_s + 30.0]))
    # A hold is exact: the stored first and last points, zero derivatives.
    assert_allclose(s.pos_m[0, :2], np.repeat(ref.start_pos_m, 2, axis=0), atol=0)
    assert_allclose(s.pos_m[0, 2:], np.repeat(ref.end_pos_m, 2, axis=0), atol=0)
    for arr in (s.vel_mps, s.acc_mps2, s.jerk_mps3):
        assert_allclose(arr, 0.0, atol=0)
    assert ref.ends_at_rest


def test_concatenated_flight_is_continuous_at_joints() -> None:
    ref = _flight()
    assert [seg.name for seg in ref.segments] == ["takeoff", "setpoint", "circle", "landing"]
    eps = 1e-9
    for tj in ref.segment_starts_s[1:-1]:
        a, b = ref.evaluate(np.array([tj - eps])), ref.evaluate(np.array([tj + eps]))
        # Across 2 ns a C2 curve moves by at most 2e-9 * max|derivative| (< 10 in SI units);
        # the interpolated circle meets its end conditions to about 1e-9 (solver rounding).
        assert_allclose(a.pos_m, b.pos_m, atol=1e-7)
        assert_allclose(a.vel_mps, b.vel_mps, atol=1e-7)
        assert_allclose(a.acc_mps2, b.acc_mps2, atol=1e-6)


def test_concatenate_rejects_a_jump_and_names_it() -> None:
    up = takeoff([0.0, 0.0, 0.0], 1.0)
    moving = circle((0.0, 0.0), 0.5, 1.0, 6.0)  # no spin-up: starts at cruise speed
    with pytest.raises(InfeasibleError, match=r"joint 0 .*'takeoff' -> 'circle'.*drone 0"):
        concatenate([up, moving])
    at_start = setpoint(up.end_pos_m, moving.start_pos_m)
    with pytest.raises(InfeasibleError, match=r"velocity .* axis y"):
        concatenate([up, at_start, moving])
    with pytest.raises(ConfigError, match="drones"):
        concatenate([up, takeoff([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]], 1.0)])


def test_sampled_double_integrator_holds_up_to_the_taylor_remainder() -> None:
    ref = _flight()
    t = np.arange(0.0, ref.duration_s, TS_S)
    s, s1 = ref.evaluate(t), ref.evaluate(t + TS_S)
    jmax = np.max(np.abs(ref.evaluate(np.linspace(0, ref.duration_s, 20001)).jerk_mps3))
    pos_res = s1.pos_m - s.pos_m - TS_S * s.vel_mps - 0.5 * TS_S**2 * s.acc_mps2
    vel_res = s1.vel_mps - s.vel_mps - TS_S * s.acc_mps2
    # Spec eq. (1) with v_ref = acceleration is exact up to the integral Taylor remainders
    # ts^3/6 max|jerk| and ts^2/2 max|jerk|; 1 % slack for the sampled max|jerk|.
    assert np.max(np.abs(pos_res)) <= 1.01 * TS_S**3 / 6 * jmax
    assert np.max(np.abs(vel_res)) <= 1.01 * TS_S**2 / 2 * jmax
    assert TS_S**3 / 6 * jmax < 1e-3  # a millimetre: "closely" for this flight


def test_setpoint_reaches_test1_target_within_limits() -> None:
    ref = setpoint([0.0, 0.0, 0.3], (0.6, 0.6, 0.8), max_speed_mps=0.4, max_accel_mps2=0.8)
    s = ref.evaluate(np.linspace(0.0, ref.duration_s, 4001))
    assert_allclose(ref.end_pos_m, [[0.6, 0.6, 0.8]], atol=1e-12)  # B-spline end = last coef
    assert_allclose(ref.start_state()[1:3], 0.0, atol=1e-12)  # rest to rest, exactly
    assert_allclose(ref.end_state()[1:3], 0.0, atol=1e-12)
    speed = np.linalg.norm(s.vel_mps, axis=2).max()
    accel = np.linalg.norm(s.acc_mps2, axis=2).max()
    # The duration is set by the tighter limit, reached exactly at the smoothstep's peak;
    # the dense sampling finds the peak to 1e-6 relative.
    assert speed <= 0.4 * (1 + 1e-9) and accel <= 0.8 * (1 + 1e-9)
    assert max(speed / 0.4, accel / 0.8) == pytest.approx(1.0, rel=1e-5)
    # Straight line: every point is on the segment from start to target.
    d = s.pos_m[0] - [0.0, 0.0, 0.3]
    u = np.array([0.6, 0.6, 0.5]) / np.linalg.norm([0.6, 0.6, 0.5])
    assert_allclose(d - np.outer(d @ u, u), 0.0, atol=1e-12)  # float rounding only


def test_takeoff_and_landing_move_straight_up_and_down() -> None:
    p0 = np.array([[0.3, -0.2, 0.02], [-0.5, 0.4, 0.0]])
    up = takeoff(p0, 0.9)
    # End = last B-spline coefficient: exact up to float rounding.
    assert_allclose(up.end_pos_m, [[0.3, -0.2, 0.9], [-0.5, 0.4, 0.9]], atol=1e-12)
    down = landing(up.end_pos_m + [0.1, 0.0, 0.1], ground_z_m=0.05)
    assert_allclose(down.end_pos_m, [[0.4, -0.2, 0.05], [-0.4, 0.4, 0.05]], atol=1e-12)
    s = down.evaluate(np.linspace(0.0, down.duration_s, 50))
    # x, y coefficients are all equal: the basis sums to one up to rounding.
    assert_allclose(s.pos_m[:, :, :2], s.pos_m[:, :1, :2].repeat(50, axis=1), atol=1e-12)
    # Descent stays within the landing speed limit (default 0.3 m/s).
    assert np.abs(s.vel_mps[:, :, 2]).max() <= 0.3 * (1 + 1e-9)
    with pytest.raises(ConfigError, match="hover_z_m"):
        takeoff(p0, -1.0)


def test_hold_stays_put() -> None:
    ref = hold([0.1, 0.2, 0.3], 2.0)
    s = ref.evaluate(np.linspace(0.0, 2.0, 9))
    assert_allclose(s.pos_m[0], np.tile([0.1, 0.2, 0.3], (9, 1)), atol=1e-15)  # all coefs equal
    assert_allclose(s.vel_mps, 0.0, atol=1e-12)  # differences of equal coefficients


@settings(max_examples=15, deadline=None)
@given(
    radius=st.floats(0.2, 1.5),
    altitude=st.floats(0.3, 2.0),
    period=st.floats(3.0, 20.0),
    n=st.integers(1, 6),
    ccw=st.booleans(),
    cx=st.floats(-1.0, 1.0),
)
def test_circle_radius_period_altitude_direction(
    radius: float, altitude: float, period: float, n: int, ccw: bool, cx: float
) -> None:
    ref = circle((cx, 0.5), radius, altitude, period, n_drones=n, laps=2, ccw=ccw)
    assert ref.duration_s == pytest.approx(2 * period, rel=1e-12)
    t = np.linspace(0.0, period, 301)
    s, s_next = ref.evaluate(t), ref.evaluate(t + period)
    rel = s.pos_m[:, :, :2] - [cx, 0.5]
    # Quintic interpolation at 64 points per lap errs by ~(2 pi / 64)^6 / 720 relative,
    # about 1e-9; its derivatives lose a factor (64 / 2 pi) each.
    assert_allclose(np.linalg.norm(rel, axis=2), radius, rtol=1e-7)
    assert_allclose(s.pos_m[:, :, 2], altitude, atol=1e-9)  # constant data: solver rounding
    assert_allclose(s_next.pos_m, s.pos_m, atol=1e-7 * radius)  # periodic
    speed = np.linalg.norm(s.vel_mps, axis=2)
    assert_allclose(speed, 2 * np.pi * radius / period, rtol=1e-6)
    # Direction: the angular momentum z sign; spread: equal phase gaps 2 pi / n.
    lz = rel[..., 0] * s.vel_mps[..., 1] - rel[..., 1] * s.vel_mps[..., 0]
    assert np.all(np.sign(lz) == (1 if ccw else -1))
    ang = np.arctan2(rel[:, 0, 1], rel[:, 0, 0])
    gaps = np.mod(np.diff(np.concatenate([ang, ang[:1]])), 2 * np.pi)
    if n > 1:
        assert_allclose(gaps, 2 * np.pi / n, atol=1e-7)  # same interpolation error


def test_circle_spin_up_starts_and_ends_at_rest_on_the_circle() -> None:
    ref = circle((0.0, 0.0), 0.8, 1.0, 8.0, n_drones=2, laps=1.5, spin_s=3.0)
    assert ref.duration_s == pytest.approx(1.5 * 8.0 + 6.0)
    assert_allclose(ref.start_state()[1:3], 0.0, atol=1e-9)  # solver rounding of the fit
    assert_allclose(ref.end_state()[1:3], 0.0, atol=1e-9)
    t = np.linspace(0.0, ref.duration_s, 2001)
    s = ref.evaluate(t)
    # Spin-up leaves the snap discontinuous: interpolation error ~1e-7 of the radius.
    assert_allclose(np.linalg.norm(s.pos_m[..., :2], axis=2), 0.8, rtol=1e-6)
    cruise = (t > 3.0 + 0.2) & (t < ref.duration_s - 3.2)
    assert_allclose(
        np.linalg.norm(s.vel_mps[:, cruise], axis=2), 2 * np.pi * 0.8 / 8.0, rtol=1e-5
    )  # same interpolation error, one derivative up
    with pytest.raises(ConfigError, match="whole number of laps"):
        circle((0.0, 0.0), 0.8, 1.0, 8.0, laps=1.5)


@pytest.mark.parametrize("path", ["circle", "rounded_square"])
def test_square_formation_keeps_its_shape(path: str) -> None:
    ref = square_formation(0.6, (0.2, 0.1), 1.0, 10.0, path=path, path_size_m=0.8, spin_s=2.0)
    s = ref.evaluate(np.linspace(0.0, ref.duration_s, 501))
    centre = s.pos_m.mean(axis=0)  # (n, 3): offsets sum to zero for 4 corners
    # The fit is linear in the samples: offsets are reproduced to float rounding.
    assert_allclose(
        s.pos_m - centre,
        np.broadcast_to(
            np.pad(square_offsets(0.6, 4), ((0, 0), (0, 1)))[:, None, :], s.pos_m.shape
        ),
        atol=1e-9,
    )
    assert_allclose(s.pos_m[..., 2], 1.0, atol=1e-9)  # constant data: solver rounding
    rel = centre[:, :2] - [0.2, 0.1]
    if path == "circle":
        assert_allclose(np.linalg.norm(rel, axis=1), 0.8, rtol=1e-6)  # interpolation error
    else:  # inside the control square (convex hull property), close to its sides
        assert np.all(np.abs(rel) <= 0.4 + 1e-6)  # plus the interpolation error
        assert np.max(np.abs(rel)) > 0.39
    assert_allclose(
        np.diff(square_offsets(1.0, 4), axis=0, append=[[-0.5, -0.5]]),
        [[1, 0], [0, 1], [-1, 0], [0, -1]],
        atol=1e-15,
    )  # corners, ccw; halves of 1.0 are exact in binary


def _waypoint_objective(ref: Reference) -> float:
    c = ref.segments[0].spline.c
    return float(np.sum(np.diff(c, axis=0) ** 2))


def test_waypoints_interpolate_rest_to_rest_and_are_minimal() -> None:
    pts = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [1.0, 1.0, 1.5], [0.0, 1.0, 1.0]])
    ref = waypoints(pts, duration_s=12.0)
    spl = ref.segments[0].spline
    assert ref.duration_s == pytest.approx(12.0)
    # Waypoint times follow chord lengths; the KKT solve meets the constraints to ~1e-12.
    chords = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    tau = 12.0 * np.concatenate([[0.0], np.cumsum(chords)]) / chords.sum()
    assert_allclose(spl(tau)[:, 0], pts, atol=1e-9)  # KKT solve residual, ~1e-12
    assert_allclose(ref.start_state()[1:3], 0.0, atol=1e-9)  # same solve residual
    assert_allclose(ref.end_state()[1:3], 0.0, atol=1e-9)
    # C2 everywhere, even at the knots: simple knots of a quintic give C4.
    for nu in range(3):
        d = spl.derivative(nu) if nu else spl
        knots = np.unique(spl.t)[1:-1]
        assert_allclose(d(knots - 1e-10), d(knots + 1e-10), atol=1e-7)  # 2e-10 * derivative
    # Optimality: any constraint-preserving perturbation of the control points raises the
    # objective (strictly convex QP on the affine feasible set).
    k, knots_all = spl.k, spl.t
    n_c = spl.c.shape[0]
    basis = BSpline(knots_all, np.eye(n_c), k)
    ends = np.array([0.0, 12.0])
    e_mat = np.vstack([basis(tau), basis(ends, nu=1), basis(ends, nu=2)])
    null = np.linalg.svd(e_mat)[2][e_mat.shape[0] :]
    rng = np.random.default_rng(0)
    best = _waypoint_objective(ref)
    for _ in range(20):
        pert = null.T @ rng.normal(size=(null.shape[0], 3)) * 1e-3
        c2 = spl.c + pert[:, None, :]
        assert float(np.sum(np.diff(c2, axis=0) ** 2)) > best

    # More knots per leg: a tauter curve, closer to the polyline length.
    def length(r: Reference) -> float:
        p = r.evaluate(np.linspace(0.0, r.duration_s, 4001)).pos_m[0]
        return float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1)))

    lengths = [length(waypoints(pts, duration_s=12.0, knots_per_leg=q)) for q in (1, 2, 4)]
    assert lengths[0] > lengths[1] > lengths[2] > chords.sum() - 1e-3


def test_waypoints_respect_speed_and_accel_limits() -> None:
    pts = [[0.0, 0.0, 1.0], [0.8, 0.3, 1.2], [0.2, 1.0, 0.8]]
    ref = waypoints(pts, max_speed_mps=0.3, max_accel_mps2=0.4)
    s = ref.evaluate(np.linspace(0.0, ref.duration_s, 8001))
    v = np.linalg.norm(s.vel_mps, axis=2).max()
    a = np.linalg.norm(s.acc_mps2, axis=2).max()
    # Limits measured on a 256-per-interval grid, whose sampled peak is low by < 1e-4.
    assert v <= 0.3 * (1 + 1e-4) and a <= 0.4 * (1 + 1e-4)
    assert max(v / 0.3, a / 0.4) == pytest.approx(1.0, rel=1e-3)
    with pytest.raises(ConfigError, match="coincide"):
        waypoints([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])


def test_time_scaling_scales_derivatives() -> None:
    ref = SHAPES["circle_spin"]()
    k = 1.7
    slow = ref.time_scaled(k)
    assert slow.duration_s == pytest.approx(k * ref.duration_s, rel=1e-12)
    t = np.linspace(0.0, ref.duration_s, 77)
    a, b = ref.evaluate(t), slow.evaluate(k * t)
    # Scaling the knots is exact up to float rounding in the knot products.
    assert_allclose(b.pos_m, a.pos_m, atol=1e-12)
    assert_allclose(b.vel_mps, a.vel_mps / k, atol=1e-11)
    assert_allclose(b.acc_mps2, a.acc_mps2 / k**2, atol=1e-10)
    assert_allclose(b.jerk_mps3, a.jerk_mps3 / k**3, atol=1e-9)


def test_select_and_drone_ids() -> None:
    ref = SHAPES["circle"]().with_drone_ids(["cf1", "cf2", "cf3", "cf4"])
    sub = ref.select([2, 0])
    assert sub.drone_ids == ("cf3", "cf1")
    t = np.linspace(0.0, 3.0, 5)
    assert_allclose(sub.evaluate(t).pos_m, ref.evaluate(t).pos_m[[2, 0]], atol=0)  # same coefs
    with pytest.raises(ConfigError, match="drone ids"):
        ref.with_drone_ids(["a"])

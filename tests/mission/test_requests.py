"""Planning operator requests (station.mission.requests): pure, no station, no bus."""

from __future__ import annotations

import re
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from station.config import parse_fleet
from station.mission.modes import LANDED, TAKEOFF, TRACKING, WAITING, ModeState
from station.mission.planning import build_mission, pairs_of
from station.mission.requests import (
    DroneReferences,
    Now,
    RequestLimits,
    RequestRefused,
    _split,
    _with_parts,
    check_separation,
    future_positions,
    interactive_plan,
    plan_follow,
    plan_go_to,
    plan_hold,
    plan_land,
    plan_takeoff,
    quintic,
)
from station.mission.separation import normalized_distance
from station.mission.step import references
from trajectories import circle, vref_box

DOC = {
    "name": "req",
    "controller": {"horizon": 5},
    "mission": {
        "takeoff_height_m": 0.5,
        "trajectory": {
            "shape": "circle",
            "radius_m": 0.3,
            "altitude_m": 0.5,
            "period_s": 5.0,
            "laps": 1,
            "spin_s": 1.0,
        },
    },  # fmt: skip
    "drones": [
        {"kind": "sim", "id": "cf1", "initial_pos_m": [0.5, 0.0, 0.0]},
        {"kind": "sim", "id": "cf2", "initial_pos_m": [-0.5, 0.0, 0.0]},
    ],
}
BOX = 0.5  # the certified Vref box of these tests: [-0.5, 0.5]^3 m/s^2


@pytest.fixture(scope="module")
def fleet():
    return parse_fleet(DOC)


@pytest.fixture(scope="module")
def limits(fleet):
    ws = fleet.workspace
    return RequestLimits((-BOX,) * 3, (BOX,) * 3, tuple(ws.lo_m), tuple(ws.hi_m),  # type: ignore[arg-type]
                         pairs=pairs_of(fleet), max_time_scale=4.0)  # fmt: skip


@pytest.fixture(scope="module")
def plan0(fleet):
    return interactive_plan(build_mission(fleet), 0.5)


def now_of(plan, modes: ModeState, t_s: float, pos: np.ndarray) -> Now:
    p, v, a = references(modes, t_s, plan, pos)
    return Now(t_s, modes, p, v, a, pos)


def flying(plan, limits, t_s: float = 10.0):
    """Both drones took off at t = 0 to 0.5 m (3 s); at ``t_s`` they hover."""
    pos = plan.initial_pos_m.copy()
    planned = plan_takeoff(plan, now_of(plan, ModeState.initial(2), 0.0, pos), [0, 1], 0.5, 3.0,
                           limits)  # fmt: skip
    modes = ModeState.initial(2)
    modes = replace(modes, mode=np.full(2, TRACKING, dtype=np.int8), mission_t0_s=np.zeros(2))
    hover = pos.copy()
    hover[:, 2] = 0.5
    return planned.plan, modes, now_of(planned.plan, modes, t_s, hover)


def test_quintic_meets_its_boundary_values():
    rng = np.random.default_rng(1)
    p0, v0, a0, p1, v1, a1 = (rng.normal(size=(3, 3)) for _ in range(6))
    ref = quintic(p0, v0, a0, p1, 2.0, v1=v1, a1=a1)
    s0, s1 = ref.start_state(), ref.end_state()
    # one polynomial evaluated at its knots: exact up to float rounding
    for got, want in zip((s0[0], s0[1], s0[2], s1[0], s1[1], s1[2]), (p0, v0, a0, p1, v1, a1),
                         strict=True):  # fmt: skip
        np.testing.assert_allclose(got, want, atol=1e-12)


def test_drone_references_evaluate_each_part_on_its_own_clock():
    a = quintic([[0, 0, 1]], [[0, 0, 0]], [[0, 0, 0]], [[1, 0, 1]], 2.0)
    b = quintic([[0, 1, 1]], [[0, 0, 0]], [[0, 0, 0]], [[0, 2, 1]], 4.0)
    ref = DroneReferences.of([a, b], [3.0, 5.0], ["cf1", "cf2"])
    s = ref.evaluate(np.array([3.0, 4.0, 7.0, 100.0]))
    np.testing.assert_allclose(s.pos_m[0, :, 0], [0.0, 0.5, 1.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(s.pos_m[1, 1:, 1], [1.0, 1.5, 2.0], atol=1e-12)  # 4.0: before
    np.testing.assert_allclose(ref.end_s(), [5.0, 9.0])


def test_takeoff_starts_from_the_floor_under_each_drone_and_sends_start(plan0, limits):
    pos = plan0.initial_pos_m + [[0.01, -0.02, -0.003], [0.0, 0.01, 0.002]]  # noise, drift
    planned = plan_takeoff(plan0, now_of(plan0, ModeState.initial(2), 0.0, pos), [0, 1], 0.6,
                           3.0, limits)  # fmt: skip
    assert [c.command for c in planned.commands] == ["start", "start"]
    ref = planned.plan.reference
    s = ref.evaluate(np.array([0.0, planned.duration_s]))
    np.testing.assert_allclose(s.pos_m[:, 0, :2], pos[:, :2], atol=1e-12)
    np.testing.assert_allclose(s.pos_m[:, 0, 2], 0.0, atol=1e-12)
    np.testing.assert_allclose(s.pos_m[:, 1, 2], 0.6, atol=1e-12)
    np.testing.assert_allclose(planned.plan.initial_pos_m[:, :2], pos[:, :2])


def test_takeoff_refused_unless_waiting(plan0, limits):
    modes = replace(ModeState.initial(2), mode=np.array([WAITING, TRACKING], dtype=np.int8))
    with pytest.raises(RequestRefused, match="drone cf2 is tracking"):
        plan_takeoff(plan0, now_of(plan0, modes, 0.0, plan0.initial_pos_m), [0, 1], 0.5, 3.0,
                     limits)  # fmt: skip


def test_go_to_outside_the_workspace_is_refused_naming_drone_bound_and_excess(plan0, limits):
    plan, modes, now = flying(plan0, limits)
    hi_x = limits.ws_hi_m[0]
    with pytest.raises(RequestRefused) as err:
        plan_go_to(plan, now, [1], np.array([[hi_x + 0.25, 0.0, 0.5]]), 3.0, limits)
    text = str(err.value)
    assert "drone cf2" in text and "x =" in text
    assert f"upper workspace bound {hi_x:.3f} m" in text
    assert re.search(r"is 0\.250 m above", text), text


def test_too_fast_go_to_from_rest_is_slowed_down_just_enough(plan0, limits):
    plan, modes, now = flying(plan0, limits)
    target = np.array([[0.5, 0.6, 0.5]])  # 0.6 m in 1 s: peak 5.77 * 0.6 = 3.5 m/s^2 > BOX
    planned = plan_go_to(plan, now, [0], target, 1.0, limits)
    asked = quintic(now.ref_pos_m[[0]], 0 * target, 0 * target, target, 1.0)
    need = vref_box(asked)[1][1] / BOX  # the y upper bound over the box: v_ref ~ 1 / T^2
    assert planned.time_scale == pytest.approx(np.sqrt(need), rel=1e-5)
    assert planned.duration_s == pytest.approx(planned.time_scale, rel=1e-12)
    part = planned.plan.reference.parts[0]
    lo, hi = vref_box(part)
    assert np.all(hi <= BOX + 1e-9) and np.all(lo >= -BOX - 1e-9)
    assert "time-scaled by" in planned.note


def test_far_too_fast_go_to_is_refused_with_the_bound(plan0, limits):
    plan, modes, now = flying(plan0, limits)
    with pytest.raises(RequestRefused, match=r"too fast: drone cf1: v_ref y upper .* by .* m/s\^2"):
        plan_go_to(plan, now, [0], np.array([[0.5, 1.5, 0.5]]), 0.1, limits)


@settings(max_examples=25, deadline=None)
@given(
    v=st.tuples(*[st.floats(-0.3, 0.3)] * 3),
    a=st.tuples(*[st.floats(-0.2, 0.2)] * 3),
    dt=st.floats(0.0, 0.5),
)
def test_a_request_in_motion_continues_position_velocity_acceleration(plan0, limits, v, a, dt):
    plan, modes, now = flying(plan0, limits)
    # the drone is in the middle of a move: its reference at the request has v and a
    moving = replace(
        now, ref_vel_mps=now.ref_vel_mps + [v, v], ref_acc_mps2=now.ref_acc_mps2 + [a, a]
    )
    t = now.t_s + dt
    moving = replace(moving, t_s=t)
    planned = plan_go_to(plan, moving, [0], np.array([[0.2, 0.3, 0.7]]), 4.0, limits)
    s = planned.plan.reference.evaluate(np.array([t]))  # mission clock: t0 = 0
    # the new part starts on the state it was given (one polynomial at its first knot)
    np.testing.assert_allclose(s.pos_m[0, 0], moving.ref_pos_m[0], atol=1e-12)
    np.testing.assert_allclose(s.vel_mps[0, 0], moving.ref_vel_mps[0], atol=1e-12)
    np.testing.assert_allclose(s.acc_mps2[0, 0], moving.ref_acc_mps2[0], atol=1e-12)


def test_two_drones_sent_to_one_point_are_refused_naming_the_pair(plan0, limits):
    plan, modes, now = flying(plan0, limits)
    with pytest.raises(RequestRefused, match=r"separation: cf1 and cf2 would come to 0\.\d\d"):
        plan_go_to(plan, now, [0], np.array([[-0.5, 0.0, 0.5]]), 3.0, limits)


def test_a_swap_is_staggered_into_safe_waves(plan0, limits):
    plan, modes, now = flying(plan0, limits)
    swap = now.ref_pos_m[[1, 0]]
    planned = plan_go_to(plan, now, [0, 1], swap, 3.0, limits)
    assert planned.duration_s > 3.0  # more than one wave
    assert re.search(r"in [2-9] waves \(separation\)", planned.note), planned.note
    t = now.t_s + np.arange(0.0, planned.duration_s + 0.5, 0.01)
    p = future_positions(planned.plan, modes, now.t_s, t, now.pos_m)
    d = np.linalg.norm((p[0] - p[1]) / limits.pairs.radii_m[0], axis=-1)
    assert d.min() >= limits.pairs.plan_threshold[0] - 0.02  # the check samples every 0.02 s
    np.testing.assert_allclose(p[:, -1], swap, atol=1e-9)
    check_separation(planned.plan, modes, now.t_s, now.pos_m, limits, planned.duration_s)


def test_land_descends_to_the_floor_then_asks_the_mode_machine(plan0, limits):
    plan, modes, now = flying(plan0, limits)
    planned = plan_land(plan, now, [0, 1], 3.0, limits)
    assert planned.lands == (0, 1)
    assert planned.land_at_s == pytest.approx((now.t_s + planned.duration_s,) * 2)
    end = planned.plan.reference.evaluate(np.array([now.t_s + planned.duration_s]))
    np.testing.assert_allclose(end.pos_m[:, 0, 2], 0.0, atol=1e-12)


def test_hold_brakes_to_rest_from_motion(plan0, limits):
    plan, modes, now = flying(plan0, limits)
    moving = replace(now, ref_vel_mps=now.ref_vel_mps + [[0.3, 0.0, 0.0], [0.0, -0.2, 0.0]])
    planned = plan_hold(plan, moving)
    s = planned.plan.reference.evaluate(np.array([now.t_s, now.t_s + planned.duration_s]))
    np.testing.assert_allclose(s.vel_mps[:, 0], moving.ref_vel_mps, atol=1e-12)
    np.testing.assert_allclose(s.vel_mps[:, 1], 0.0, atol=1e-12)
    np.testing.assert_allclose(s.acc_mps2[:, 1], 0.0, atol=1e-12)


def test_follow_transfers_to_the_start_and_slows_a_fast_trajectory(plan0, limits):
    plan, modes, now = flying(plan0, limits)
    fast = circle((0.0, 0.0), 0.3, 0.8, 1.5, n_drones=2, spin_s=1.0)  # far beyond the box
    planned = plan_follow(plan, now, [0, 1], fast, limits)
    assert planned.time_scale > 1.0
    for i in (0, 1):
        part = planned.plan.reference.parts[i]
        lo, hi = vref_box(part)
        assert np.all(hi <= BOX + 1e-6) and np.all(lo >= -BOX - 1e-6)  # vref_box is a bound
        s = part.evaluate(np.array([0.0]))
        np.testing.assert_allclose(s.pos_m[0, 0], now.ref_pos_m[i], atol=1e-12)


def test_requests_for_a_waiting_drone_are_refused(plan0, limits):
    modes = replace(ModeState.initial(2), mode=np.array([TAKEOFF, WAITING], dtype=np.int8))
    now = now_of(plan0, modes, 1.0, plan0.initial_pos_m)
    with pytest.raises(RequestRefused, match="go_to refused: drone cf2 is waiting"):
        plan_go_to(plan0, now, [1], np.array([[0.0, 0.0, 1.0]]), 2.0, limits)


def test_land_lands_waiting_drones_at_once_and_skips_landed_ones(plan0, limits):
    modes = replace(ModeState.initial(2), mode=np.array([WAITING, LANDED], dtype=np.int8))
    planned = plan_land(plan0, now_of(plan0, modes, 1.0, plan0.initial_pos_m), [0, 1], 2.0,
                        limits)  # fmt: skip
    assert [(c.command, c.drone) for c in planned.commands] == [("land", 0)]
    assert planned.lands == ()


def test_hold_of_some_drones_leaves_the_others_on_their_course(plan0, limits):
    plan, modes, now = flying(plan0, limits)
    going = plan_go_to(plan, now, [0, 1], now.ref_pos_m + [0.0, 0.0, 0.3], 4.0, limits).plan
    later = now_of(going, modes, now.t_s + 1.0, now.pos_m)
    held = plan_hold(going, later, [1])
    assert held.drones == (1,)
    assert held.plan.reference.parts[0] is going.reference.parts[0]
    t = np.array([now.t_s + 4.0 + held.duration_s])
    end = held.plan.reference.evaluate(t).pos_m[:, 0]
    assert end[0, 2] == pytest.approx(0.8, abs=1e-9)  # cf1 still arrives
    assert end[1, 2] < 0.8 - 0.05  # cf2 stopped on the way up


@settings(max_examples=30, deadline=None)
@given(st.lists(st.tuples(st.floats(-0.6, 0.6), st.floats(-0.6, 0.6), st.floats(0.3, 1.2)),
                min_size=2, max_size=2))  # fmt: skip
def test_the_separation_check_agrees_with_every_sample_of_every_pair(plan0, limits, targets):
    plan, modes, now = flying(plan0, limits)
    # the plan as a go-to builds it, before any check: both drones to their targets in 3 s
    ref = quintic(now.ref_pos_m, 0 * now.ref_pos_m, 0 * now.ref_pos_m, np.array(targets), 3.0)
    new = _with_parts(plan, dict(enumerate(_split(ref, 2))), {0: now.t_s, 1: now.t_s})
    times = now.t_s + np.arange(0.0, 3.0 + 0.03, 0.02)
    p = future_positions(new, modes, now.t_s, times, now.pos_m)

    brute = bool(
        np.any(normalized_distance(p, limits.pairs) < limits.pairs.plan_threshold[:, None])
    )
    try:
        check_separation(new, modes, now.t_s, now.pos_m, limits, 3.0 + 0.02)
        refused = False
    except RequestRefused:
        refused = True
    assert refused == brute


@pytest.mark.parametrize("seed", range(4))
def test_the_box_index_finds_every_pair_whose_boxes_come_near(seed, monkeypatch):
    """The k-d tree on the future's bounding boxes (forced on) returns a superset of the
    pairs whose boxes are nearer than their planning threshold, for resting and far-moving
    drones and mixed radii: what the check then filters, as it filters every pair."""
    import station.mission.separation as sep
    from station.mission.separation import Pairs

    monkeypatch.setattr(sep, "PRUNE_ABOVE_PAIRS", 0)
    rng = np.random.default_rng(400 + seed)
    n = 300
    radii = np.where(rng.random((n, 1)) < 0.3, [0.25, 0.2, 0.5], [0.12, 0.12, 0.3])
    pairs = Pairs.of(radii, 0.05)
    lo = rng.uniform([-5, -5, 0.0], [5, 5, 2.0], (n, 3))
    size = np.where(
        rng.random((n, 1)) < 0.1, rng.uniform(0, 3, (n, 3)), rng.uniform(0, 0.4, (n, 3))
    )
    hi = lo + size  # a tenth of them move far, the rest hover or creep
    ok = rng.random(n) < 0.95
    a, b = sep.box_pairs(lo, hi, ok, pairs, pairs.plan_threshold_max)
    gap = np.maximum(0.0, np.maximum(lo[pairs.j] - hi[pairs.i], lo[pairs.i] - hi[pairs.j]))
    near = (np.linalg.norm(gap / pairs.radii_m, axis=1) < pairs.plan_threshold) & ok[
        pairs.i] & ok[pairs.j]  # fmt: skip
    want = set(zip(pairs.i[near].tolist(), pairs.j[near].tolist(), strict=True))
    assert len(want) > 30  # pairs to find
    got = list(zip(a.tolist(), b.tolist(), strict=True))
    assert got == sorted(set(got)) and all(x < y for x, y in got)  # pair order, no repeat
    assert want <= set(got)
    assert len(got) < 0.2 * pairs.n_pairs  # and it did prune

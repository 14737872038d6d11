"""The per-drone mode machine: own segments by property, transitions by scenario."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from station.mission.modes import (
    HOLD,
    LANDED,
    LANDING,
    MODES,
    STOPPED,
    TAKEOFF,
    TRACKING,
    WAITING,
    Faults,
    MissionPhases,
    ModeCommand,
    ModeParams,
    ModeState,
    advance,
    airborne,
    axis_durations,
    mode_counts,
    motors_off,
    own_reference,
    terminal,
)
from trajectories import setpoint

PHASES = MissionPhases(takeoff_end_s=5.0, landing_start_s=20.0, end_s=25.0)
PARAMS = ModeParams(hold_s=1.0, hold_lo_m=(-1.9, -1.9, 0.0), hold_hi_m=(1.9, 1.9, 2.4))
INIT = np.array([[0.5, 0.0, 0.0], [-0.5, 0.0, 0.0], [0.0, 0.5, 0.0]])


def segment(p0, v0, a0, p1, T, t0=0.0) -> ModeState:
    n = len(p0)
    s = ModeState.initial(n)
    return ModeState(
        mode=np.full(n, HOLD, dtype=np.int8), mission_t0_s=s.mission_t0_s,
        own=np.ones(n, dtype=bool), seg_p0_m=np.asarray(p0, float),
        seg_v0_mps=np.asarray(v0, float), seg_a0_mps2=np.asarray(a0, float),
        seg_p1_m=np.asarray(p1, float), seg_t0_s=np.full(n, t0),
        seg_T_s=np.asarray(T, float), fault=s.fault,
    )  # fmt: skip


vec = arrays(np.float64, (2, 3), elements=st.floats(-2.0, 2.0))
durations = arrays(np.float64, (2, 3), elements=st.floats(0.5, 8.0))


# --- own segments -----------------------------------------------------------------------------


@settings(max_examples=60, deadline=None)
@given(p0=vec, v0=vec, a0=vec, p1=vec, T=durations)
def test_own_segment_meets_its_boundary_values(p0, v0, a0, p1, T):
    s = segment(p0, v0, a0, p1, T, t0=3.0)
    p, v, a = own_reference(s, 3.0)
    # exact polynomial identities at tau = 0: only rounding of a few products
    np.testing.assert_allclose(p, p0, atol=1e-12)
    np.testing.assert_allclose(v, v0, atol=1e-12)
    np.testing.assert_allclose(a, a0, atol=1e-12)
    p, v, a = own_reference(s, 3.0 + float(T.max()) + 1.0)  # after the end: held at rest
    # at tau = 1 the basis sums cancel terms of size |v0| T + |a0| T^2 ~ 150: 1e-12 relative
    np.testing.assert_allclose(p, p1, atol=1e-10)
    np.testing.assert_allclose(v, 0.0, atol=1e-10)
    np.testing.assert_allclose(a, 0.0, atol=1e-10)


@settings(max_examples=40, deadline=None)
@given(p0=vec, v0=vec, a0=vec, p1=vec, T=durations, frac=st.floats(0.05, 0.95))
def test_own_segment_derivatives_match_finite_differences(p0, v0, a0, p1, T, frac):
    s = segment(p0, v0, a0, p1, T)
    t = frac * float(T.min())
    h = 1e-5
    pp, vp, _ = own_reference(s, t + h)
    pm, vm, _ = own_reference(s, t - h)
    _, v, a = own_reference(s, t)
    # central differences: error h^2/6 max|p'''| (<~ 1e-8 here) plus rounding eps |p| / h
    np.testing.assert_allclose((pp - pm) / (2 * h), v, atol=1e-6)
    np.testing.assert_allclose((vp - vm) / (2 * h), a, atol=1e-6)


def test_own_segment_from_rest_is_the_trajectories_setpoint_curve():
    p0 = np.array([[0.1, -0.3, 0.8], [1.0, 1.0, 1.0]])
    p1 = np.array([[0.6, 0.6, 0.8], [1.0, 0.0, 0.2]])
    ref = setpoint(p0, p1, duration_s=4.0)
    s = segment(p0, np.zeros((2, 3)), np.zeros((2, 3)), p1, np.full((2, 3), 4.0))
    for t in np.linspace(0.0, 4.0, 17):
        got = own_reference(s, t)
        want = ref.evaluate([t])
        # the same quintic in two bases (Bernstein B-spline vs Hermite): rounding only
        for g, w in zip(got, (want.pos_m, want.vel_mps, want.acc_mps2), strict=True):
            np.testing.assert_allclose(g, w[:, 0], atol=1e-12)


def test_braking_from_speed_never_reverses_and_stays_within_the_deceleration():
    v0 = np.array([[0.38, -0.2, 0.0]])
    T = axis_durations(np.zeros((1, 3)), v0, 0.3, 0.5, 1.0)
    assert T[0, 0] == pytest.approx(1.5 * 0.38 / 0.5)  # braking bound, above the 1 s floor
    p0 = np.array([[0.6, 0.0, 1.0]])
    s = segment(p0, v0, np.zeros((1, 3)), p0 + 0.5 * v0 * T, T)
    ts = np.linspace(0.0, float(T.max()), 400)
    vel = np.array([own_reference(s, t)[1][0] for t in ts])
    acc = np.array([own_reference(s, t)[2][0] for t in ts])
    assert np.all(vel[:, 0] >= -1e-12) and np.all(vel[:, 1] <= 1e-12)  # monotone braking
    # peak deceleration 1.5 |v0| / T = the accel limit on the x axis (sampled: <= the peak)
    assert np.max(np.abs(acc[:, 0])) <= 0.5 + 1e-9


# --- transitions ------------------------------------------------------------------------------


def step(state, t, pos, *, faults=None, commands=(), reference=None):
    n = state.n
    return advance(state, t, pos, faults or Faults.none(n), PHASES, PARAMS, INIT,
                   reference=reference, commands=commands)  # fmt: skip


def flying(t_start=0.0) -> ModeState:
    s, ev, _ = step(ModeState.initial(3), t_start, INIT, commands=[ModeCommand("start")])
    assert [e.new for e in ev] == [TAKEOFF] * 3
    return s


def test_mission_schedule_from_start_to_landed():
    s = flying(10.0)
    pos = INIT + [0.0, 0.0, 1.0]
    s, ev, _ = step(s, 14.9, pos)
    assert not ev and (s.mode == TAKEOFF).all()
    s, ev, _ = step(s, 15.0, pos)
    assert [(e.old, e.new, e.reason) for e in ev] == [(TAKEOFF, TRACKING, "mission schedule")] * 3
    s, ev, _ = step(s, 30.0, pos)
    assert (s.mode == LANDING).all()
    s, ev, _ = step(s, 34.9, INIT)  # on the ground, but the reference has not ended
    assert (s.mode == LANDING).all()
    s, ev, _ = step(s, 35.0, INIT)
    assert (s.mode == LANDED).all() and ev[0].reason == "on the ground"


def test_a_landing_still_high_after_its_reference_times_out():
    s = flying()
    s, _, _ = step(s, 21.0, INIT + [0, 0, 1.0])
    high = INIT + [0.0, 0.0, 0.3]
    s, ev, _ = step(s, 25.0 + PARAMS.landed_timeout_s - 0.01, high)
    assert (s.mode == LANDING).all()
    s, ev, _ = step(s, 25.0 + PARAMS.landed_timeout_s, high)
    assert (s.mode == LANDED).all() and ev[0].reason == "landing timed out"


def test_a_fault_holds_its_drone_only_then_lands_it_even_if_it_clears():
    s = flying()
    pos = INIT + [0.0, 0.0, 1.0]
    s, _, _ = step(s, 6.0, pos)
    f = Faults.none(3)
    f = Faults(f.stale | np.array([False, True, False]), f.outside, f.worker_lost,
               {1: "stale state: none for 0.40 s"})  # fmt: skip
    ref = (pos, np.tile([0.3, 0.0, 0.0], (3, 1)), np.zeros((3, 3)))
    s, ev, _ = step(s, 7.0, pos, faults=f, reference=ref)
    assert [(e.drone, e.new, e.reason) for e in ev] == [(1, HOLD, "stale state: none for 0.40 s")]
    assert s.mode.tolist() == [TRACKING, HOLD, TRACKING]
    assert s.fault == ("", "stale state: none for 0.40 s", "")
    # the hold starts from the reference the drone followed: continuous, braking to rest
    p, v, _ = own_reference(s, 7.0)
    np.testing.assert_allclose(p[1], pos[1], atol=1e-12)  # exact at tau = 0
    np.testing.assert_allclose(v[1], [0.3, 0.0, 0.0], atol=1e-12)
    end = 7.0 + float(s.seg_T_s[1].max())
    s, ev, _ = step(s, end - 0.01, pos)  # fault gone: still latched
    assert s.mode[1] == HOLD
    s, ev, _ = step(s, end, pos)
    assert [(e.drone, e.new) for e in ev] == [(1, LANDING)]
    assert ev[0].reason == "hold over (stale state: none for 0.40 s)"
    assert s.mode.tolist() == [TRACKING, LANDING, TRACKING]
    np.testing.assert_allclose(s.seg_p1_m[1, 2], PARAMS.ground_z_m)


def test_hold_point_is_brought_back_inside_the_hold_box():
    s = flying()
    out = INIT + [0.0, 0.0, 1.0]
    out[2] = [2.3, 0.5, 1.0]  # left the workspace on x
    f = Faults(np.zeros(3, bool), np.array([False, False, True]), np.zeros(3, bool))
    s, ev, _ = step(s, 6.0, out, faults=f, reference=(out, np.zeros((3, 3)), np.zeros((3, 3))))
    assert s.mode[2] == HOLD and ev[0].reason == "outside the workspace"
    assert s.seg_p1_m[2].tolist() == [1.9, 0.5, 1.0]


def test_worker_lost_holds_and_waiting_drones_with_a_fault_refuse_start():
    f = Faults(np.zeros(3, bool), np.zeros(3, bool), np.array([True, False, False]),
               {0: "worker sim-a lost"})  # fmt: skip
    s, ev, notes = step(ModeState.initial(3), 0.0, INIT, faults=f,
                        commands=[ModeCommand("start")])  # fmt: skip
    assert s.mode.tolist() == [WAITING, TAKEOFF, TAKEOFF]
    assert notes == ["drone 0: start refused: worker sim-a lost"]
    s, ev, _ = step(s, 1.0, INIT, faults=f)
    assert s.mode[0] == WAITING  # on the ground, motors off: nothing to hold


def test_start_is_refused_far_from_the_initial_position_or_without_a_state():
    pos = INIT.copy()
    pos[0] = [1.5, 0.0, 0.0]
    pos[1] = np.nan
    s, ev, notes = step(ModeState.initial(3), 0.0, pos, commands=[ModeCommand("start")])
    assert s.mode.tolist() == [WAITING, WAITING, TAKEOFF]
    assert notes[0].startswith("drone 0: start refused: 1.00 m from its initial position")
    assert notes[1] == "drone 1: start refused: no state yet"


def test_land_and_stop_commands():
    s = flying()
    pos = INIT + [0.0, 0.0, 1.0]
    s, _, _ = step(s, 6.0, pos)
    s, ev, _ = step(s, 7.0, pos, commands=[ModeCommand("land", 0, "zenoh")])
    assert [(e.drone, e.new, e.reason) for e in ev] == [(0, LANDING, "land command (zenoh)")]
    assert s.own[0] and not s.own[1:].any()
    s, ev, _ = step(s, 7.1, pos, commands=[ModeCommand("stop", None, "stdin")])
    assert (s.mode == STOPPED).all() and motors_off(s.mode).all()
    s2, ev, notes = step(s, 7.2, pos, commands=[ModeCommand("start", 1)])
    assert (s2.mode == STOPPED).all() and notes == ["drone 1: start ignored, it is stopped"]
    # land before take-off: nothing to fly, landed at once
    s, ev, _ = step(ModeState.initial(3), 0.0, INIT, commands=[ModeCommand("land")])
    assert (s.mode == LANDED).all() and ev[0].reason == "land command (operator) before take-off"


def test_commands_apply_in_order_within_a_step():
    s = flying()
    pos = INIT + [0.0, 0.0, 1.0]
    s, ev, _ = step(s, 6.0, pos, commands=[ModeCommand("land", 2), ModeCommand("stop", 2)])
    assert [(e.drone, e.new) for e in ev if e.drone == 2] == [(2, LANDING), (2, STOPPED)]


def test_advance_is_pure():
    s = flying()
    before = {k: np.copy(v) for k, v in vars(s).items() if isinstance(v, np.ndarray)}
    pos = INIT + [0.0, 0.0, 1.0]
    pos_copy = pos.copy()
    f = Faults(np.ones(3, bool), np.zeros(3, bool), np.zeros(3, bool))
    a = step(s, 6.0, pos, faults=f, commands=[ModeCommand("land", 0)])
    b = step(s, 6.0, pos, faults=f, commands=[ModeCommand("land", 0)])
    for k, v in before.items():
        np.testing.assert_array_equal(getattr(s, k), v)  # inputs untouched
    np.testing.assert_array_equal(pos, pos_copy)
    assert a[0].mode.tolist() == b[0].mode.tolist() and a[1] == b[1] and a[2] == b[2]


def test_mode_sets():
    modes = np.arange(len(MODES))
    assert [MODES[m] for m in modes[motors_off(modes)]] == ["waiting", "landed", "stopped"]
    assert [MODES[m] for m in modes[airborne(modes)]] == ["takeoff", "tracking", "hold", "landing"]
    assert [MODES[m] for m in modes[terminal(modes)]] == ["landed", "stopped"]
    assert mode_counts([TRACKING, TRACKING, HOLD])["tracking"] == 2

"""Properties of the vectorized simulator core (drones/sim.py)."""

from __future__ import annotations

import numpy as np
import pytest

from drones.sim import CUT_AFTER_S, LEVEL_AFTER_S, Commands, SimFleet
from drones.thrust import ThrustModel
from station.control.flat import G_MPS2, InputLimits, box_B, inverse_map

DT = 0.01  # the simulated drone process's physics tick


def unlocked(fleet: SimFleet) -> SimFleet:
    """Send the firmware's unlock (one setpoint with thrust 0) without advancing time."""
    fleet.deliver(Commands.every(fleet.n, 0.0))
    return fleet


def fly(fleet: SimFleet, seconds: float, cmd: Commands | None) -> None:
    """Step in DT ticks, resending cmd every tick (None: no setpoints at all)."""
    for _ in range(round(seconds / DT)):
        fleet.step(DT, cmd)


def test_hover_thrust_holds_position():
    model = ThrustModel(mass_kg=0.032, hover_pwm=np.array([42000.0, 38000.0, 45000.0]))
    hover = model.thrust_from_pwm(model.hover_pwm)
    start = np.array([[0.0, 0.0, 1.0], [1.0, -2.0, 0.5], [3.0, 1.0, 2.0]])
    fleet = unlocked(SimFleet(start, initial_thrust_mps2=hover, thrust_max_mps2=model.tmax_mps2))
    fly(fleet, 5.0, Commands.every(3, hover))
    # hover = g up to rounding (~1e-15 m/s^2): 5 s of it moves a drone by < 1e-12 m.
    np.testing.assert_allclose(fleet.pos_m, start, atol=1e-9)
    np.testing.assert_allclose(fleet.vel_mps, 0.0, atol=1e-9)


def test_lifts_off_above_hover_thrust_from_the_ground():
    fleet = unlocked(SimFleet([[0.0, 0.0, 0.0]]))
    fly(fleet, 1.0, Commands.every(1, 1.2 * G_MPS2))
    assert fleet.pos_m[0, 2] > 0.5  # ~0.5 * 0.2 g * (1 s - lag)^2 = 0.88 m
    assert fleet.vel_mps[0, 2] > 1.0


def test_constant_flat_setpoint_reproduces_commanded_acceleration():
    """Eq. (4) then the model (2): once the lags settle, acc = v (+ wind) exactly."""
    limits = InputLimits.paper()
    rng = np.random.default_rng(3)
    n = 40
    v = rng.uniform(-1.0, 1.0, (n, 3)) * box_B(limits)
    yaw = rng.uniform(-np.pi, np.pi, n)
    wind = np.zeros((n, 3))
    wind[n // 2 :] = rng.normal(0.0, 0.3, (n - n // 2, 3))
    u = inverse_map(v, yaw)
    fleet = unlocked(
        SimFleet(np.tile([0.0, 0.0, 50.0], (n, 1)), initial_yaw_rad=yaw, wind_mps2=wind)
    )
    cmd = Commands.every(n, u[:, 0], u[:, 1], u[:, 2], 0.0)
    fly(fleet, 1.0, cmd)  # 20 attitude and 50 thrust time constants: residual ~ e^-20
    v0, p0 = fleet.vel_mps.copy(), fleet.pos_m.copy()
    fly(fleet, 0.5, cmd)
    acc = (fleet.vel_mps - v0) / 0.5
    # e^-20 * 14 m/s^2 ~ 3e-8 m/s^2 of lag residual; float error is ~1e-12.
    np.testing.assert_allclose(acc, v + wind, atol=1e-6)
    # constant acceleration: the position follows the exact parabola too
    np.testing.assert_allclose(fleet.pos_m, p0 + v0 * 0.5 + 0.125 * (v + wind), atol=1e-6)
    np.testing.assert_allclose(fleet.att_rad[:, 2], yaw, atol=1e-12)  # yaw rate 0: yaw held


def test_rests_on_the_ground_with_zero_thrust():
    n = 3
    fleet = unlocked(SimFleet(np.zeros((n, 3)), wind_mps2=[0.5, -0.5, 0.0]))
    # zero thrust, tilted commands, sideways wind: nothing moves it along or through the floor
    fly(fleet, 2.0, Commands.every(n, 0.0, 0.1, -0.1, 0.0))
    np.testing.assert_array_equal(fleet.pos_m, 0.0)
    np.testing.assert_array_equal(fleet.vel_mps, 0.0)


def test_falling_drone_lands_and_stops():
    fleet = unlocked(SimFleet([[0.0, 0.0, 1.0]]))
    fly(fleet, 1.0, Commands.every(1, 0.0))  # free fall: 1 m takes 0.45 s
    assert fleet.pos_m[0, 2] == 0.0
    np.testing.assert_array_equal(fleet.vel_mps, 0.0)


def test_watchdog_levels_after_half_a_second_then_cuts_and_locks():
    thrust = G_MPS2
    fleet = unlocked(SimFleet([[0.0, 0.0, 10.0]], initial_thrust_mps2=thrust))
    fleet.step(DT, Commands.every(1, thrust, 0.1, -0.1, 0.0))  # one setpoint, then silence
    fly(fleet, LEVEL_AFTER_S - 2 * DT, None)
    np.testing.assert_allclose(fleet.att_rad[0, :2], [0.1, -0.1], atol=1e-4)  # e^-9.6 lag
    assert not fleet.leveling[0]
    fly(fleet, 0.4, None)  # 0.4 s = 8 tau after levelling began at 0.5 s
    assert fleet.leveling[0]
    np.testing.assert_allclose(fleet.att_rad[0, :2], 0.0, atol=1e-4)
    assert fleet.thrust_mps2[0] == pytest.approx(thrust)  # levelling keeps the thrust
    assert not fleet.cut[0]
    fly(fleet, CUT_AFTER_S - 0.9 + 0.2, None)  # to 2.2 s: cut 0.2 s = 10 thrust taus ago
    assert fleet.cut[0] and fleet.supervisor_locked[0] and not fleet.crashed[0]
    assert fleet.thrust_mps2[0] < 1e-3
    fly(fleet, 3.0, None)
    assert fleet.pos_m[0, 2] == 0.0  # fell to the ground
    # Locked until reboot: neither setpoints nor the thrust-0 "unlock" bring it back
    fly(fleet, 0.5, Commands.every(1, 1.3 * G_MPS2))
    unlocked(fleet)
    fly(fleet, 0.5, Commands.every(1, 1.3 * G_MPS2))
    assert fleet.pos_m[0, 2] == 0.0 and fleet.supervisor_locked[0]


def test_a_three_second_link_loss_in_flight_keeps_the_drone_down():
    fleet = unlocked(SimFleet([[0.0, 0.0, 1.0]], initial_thrust_mps2=G_MPS2))
    fly(fleet, 1.0, Commands.every(1, G_MPS2))
    fly(fleet, 3.0, None)
    fly(fleet, 2.0, Commands.every(1, 1.3 * G_MPS2))  # the link is back
    assert fleet.pos_m[0, 2] == 0.0 and fleet.cut[0]


def test_silence_on_the_ground_is_harmless_and_short_gaps_change_nothing():
    fleet = unlocked(SimFleet([[0.0, 0.0, 0.0]]))
    fly(fleet, 5.0, None)  # never flew: no watchdog
    assert not fleet.cut[0] and not fleet.leveling[0]
    fly(fleet, 1.0, Commands.every(1, 1.2 * G_MPS2))
    assert fleet.pos_m[0, 2] > 0.1
    gap = SimFleet([[0.0, 0.0, 1.0]], initial_thrust_mps2=G_MPS2)
    ref = SimFleet([[0.0, 0.0, 1.0]], initial_thrust_mps2=G_MPS2)
    cmd = Commands.every(1, G_MPS2, 0.05, 0.0, 0.0)
    for f in (unlocked(gap), unlocked(ref)):
        fly(f, 1.0, cmd)
    fly(gap, 0.4, None)  # under 0.5 s: the held setpoint flies on
    fly(ref, 0.4, cmd)
    np.testing.assert_allclose(gap.pos_m, ref.pos_m, rtol=0.0, atol=1e-12)
    assert not gap.leveling[0]


def test_under_half_a_g_for_a_second_in_flight_is_a_crash():
    fleet = unlocked(SimFleet([[0.0, 0.0, 50.0]], initial_thrust_mps2=G_MPS2))
    fly(fleet, 0.5, Commands.every(1, G_MPS2))
    fly(fleet, 0.9, Commands.every(1, 0.4 * G_MPS2))
    assert not fleet.cut[0]
    fly(fleet, 0.3, Commands.every(1, 0.4 * G_MPS2))
    assert fleet.crashed[0] and fleet.cut[0]
    # free fall is a valid flight mode, not a crash
    falling = unlocked(SimFleet([[0.0, 0.0, 50.0]], initial_thrust_mps2=G_MPS2, thrust_tau_s=0.0))
    fly(falling, 0.5, Commands.every(1, G_MPS2))
    fly(falling, 1.5, Commands.every(1, 0.05 * G_MPS2))
    assert not falling.crashed[0]


def test_new_fleet_starts_locked():
    fleet = SimFleet([[0.0, 0.0, 0.0]])
    fly(fleet, 0.5, Commands.every(1, 1.3 * G_MPS2))
    assert fleet.pos_m[0, 2] == 0.0


def test_zero_time_constants_follow_commands_at_once():
    fleet = unlocked(SimFleet([[0.0, 0.0, 1.0]], attitude_tau_s=0.0, thrust_tau_s=0.0))
    fleet.step(DT, Commands.every(1, 11.0, 0.1, -0.05, 0.0))
    np.testing.assert_allclose(fleet.att_rad[0, :2], [0.1, -0.05], rtol=0, atol=1e-15)
    assert fleet.thrust_mps2[0] == 11.0


def test_thrust_is_clipped_to_the_physical_maximum():
    fleet = unlocked(SimFleet([[0.0, 0.0, 0.0]], thrust_max_mps2=12.0))
    fly(fleet, 0.5, Commands.every(1, 100.0))
    assert fleet.thrust_mps2[0] <= 12.0


def test_one_step_call_advances_1000_drones_like_one_at_a_time():
    n = 1000
    rng = np.random.default_rng(7)
    start = np.column_stack([rng.uniform(-5, 5, (n, 2)), rng.uniform(0.0, 3.0, n)])
    thrust = rng.uniform(0.0, 14.0, n)
    roll, pitch = rng.uniform(-0.17, 0.17, (2, n))
    yawrate = rng.uniform(-1.0, 1.0, n)
    tau = rng.uniform(0.03, 0.08, n)
    batch = unlocked(SimFleet(start, attitude_tau_s=tau, initial_thrust_mps2=G_MPS2))
    batch.step(0.3, Commands.every(n, thrust, roll, pitch, yawrate))
    assert batch.pos_m.shape == (n, 3)
    for i in rng.choice(n, 5, replace=False):
        one = unlocked(
            SimFleet(start[i : i + 1], attitude_tau_s=tau[i], initial_thrust_mps2=G_MPS2)
        )
        one.step(0.3, Commands.every(1, thrust[i], roll[i], pitch[i], yawrate[i]))
        # identical arithmetic per row: equal to rounding
        np.testing.assert_allclose(one.pos_m[0], batch.pos_m[i], rtol=0, atol=1e-12)
        np.testing.assert_allclose(one.att_rad[0], batch.att_rad[i], rtol=0, atol=1e-12)


def test_measurement_is_delayed_and_noisy_but_the_truth_is_not():
    n = 2
    lat = np.array([0.0, 0.05])
    fleet = unlocked(SimFleet(np.tile([0.0, 0.0, 100.0], (n, 1)), latency_s=lat))
    truth_z = {}
    cmd = Commands.every(n, 0.0)
    for k in range(30):  # free fall, z changes every tick
        fleet.step(DT, cmd)
        truth_z[k + 1] = fleet.pos_m[0, 2]
    m = fleet.measure()
    assert m.pos_m[0, 2] == fleet.pos_m[0, 2]  # no latency: the truth
    assert m.pos_m[1, 2] == pytest.approx(truth_z[30 - 5], abs=1e-12)  # 50 ms = 5 ticks ago

    noisy = SimFleet(np.tile([1.0, 2.0, 0.0], (4000, 1)), noise_pos_m=0.01, seed=1)
    m = noisy.measure()
    err = m.pos_m - noisy.pos_m
    # std estimate of 12000 samples: relative sd ~ 0.6 %, 5 % is > 8 sigma
    assert np.std(err) == pytest.approx(0.01, rel=0.05)
    np.testing.assert_array_equal(noisy.pos_m[:, :2], [[1.0, 2.0]] * 4000)


def test_invalid_inputs_are_rejected():
    with pytest.raises(ValueError, match="initial_pos_m"):
        SimFleet([[0.0, 0.0, -1.0]])
    with pytest.raises(ValueError, match="attitude_tau_s"):
        SimFleet([[0.0, 0.0, 0.0]], attitude_tau_s=-0.01)
    fleet = SimFleet(np.zeros((2, 3)))
    with pytest.raises(ValueError, match="dt_s"):
        fleet.step(0.0)
    with pytest.raises(ValueError, match="finite"):
        fleet.step(DT, Commands.every(2, np.nan))


def test_steady_steps_advance_the_fleet_as_the_substep_loop_does():
    """The batched step (SimFleet._steady_step) against the substep loop, through a flight with
    every discrete event: boot lock, unlock, take-off from the ground, drones left on it, the
    watchdog's level-out and cut, a fall and touchdown, a crash, a landing; with wind, drag,
    zero time constants, latency and noise. Steps of 10 ms, with some odd lengths."""
    n = 12
    rng = np.random.default_rng(11)
    start = np.column_stack([rng.uniform(-2, 2, (n, 2)), np.zeros(n)])
    start[6:10, 2] = 1.5  # four start in the air
    kw = dict(
        initial_yaw_rad=rng.uniform(-np.pi, np.pi, n),
        attitude_tau_s=np.r_[0.0, rng.uniform(0.03, 0.08, n - 1)],
        thrust_tau_s=np.r_[rng.uniform(0.01, 0.03, n - 1), 0.0],
        wind_mps2=rng.normal(0.0, 0.2, (n, 3)),
        drag_per_s=np.r_[np.zeros(6), rng.uniform(0.1, 0.5, n - 6)],
        latency_s=np.r_[np.zeros(n // 2), np.full(n - n // 2, 0.02)],
        noise_pos_m=0.002,
        seed=5,
    )
    batched = SimFleet(start, **kw)
    loop = SimFleet(start, batch_substeps=False, **kw)

    def cmd(fresh, thrust, tilt=0.05):
        c = Commands.every(n, thrust, rng.uniform(-tilt, tilt, n), rng.uniform(-tilt, tilt, n),
                           rng.uniform(-0.5, 0.5, n))  # fmt: skip
        c.fresh[:] = fresh
        return c

    every = np.ones(n, dtype=bool)
    flyers = np.arange(n) < 10  # drones 10 and 11 stay on the ground, motors off
    silent = flyers & (np.arange(n) >= 3)  # 0-2 go silent in flight: level-out, cut, fall
    hover = np.where(flyers, 1.02 * G_MPS2, 0.0)
    script = (
        [(DT, cmd(every, 1.3 * G_MPS2))] * 5  # boot lock: ignored
        + [(DT, cmd(every, 0.0))] * 20  # unlock, on the ground
        + [(DT, cmd(every, np.where(flyers, 1.3 * G_MPS2, 0.0)))] * 60  # take-off
        + [(DT, cmd(every, hover))] * 60
        + [(0.0137, cmd(silent, hover))] * 40
        + [(0.25, cmd(silent, hover))] * 2  # long steps: several history records each
        + [(DT, cmd(silent, hover))] * 150  # drones 0-2: levelled at 0.5 s, cut at 2 s
        + [(DT, cmd(silent, np.where(np.arange(n) == 3, 0.3 * G_MPS2, hover)))] * 130  # crash
        + [(DT, cmd(silent, 0.9 * G_MPS2))] * 100  # the rest descend
        + [(DT, cmd(silent, 0.0))] * 300  # motors off: they fall and touch down
        + [(0.0004, None)] * 5  # shorter than a substep
    )
    for k, (dt, c) in enumerate(script):
        batched.step(dt, c)
        loop.step(dt, c)
        where = f"step {k}"
        # closed-form lags against iterated ones differ by rounding (~1e-16 per substep);
        # integrated twice over ~8,000 substeps that stays far under 1e-9 m
        np.testing.assert_allclose(batched.pos_m, loop.pos_m, rtol=0, atol=1e-9, err_msg=where)
        np.testing.assert_allclose(batched.vel_mps, loop.vel_mps, rtol=0, atol=1e-9, err_msg=where)
        yaw_gap = np.angle(np.exp(1j * (batched.att_rad[:, 2] - loop.att_rad[:, 2])))
        np.testing.assert_allclose(yaw_gap, 0.0, atol=1e-9, err_msg=where)
        np.testing.assert_allclose(batched.att_rad[:, :2], loop.att_rad[:, :2], atol=1e-12)
        np.testing.assert_allclose(batched.thrust_mps2, loop.thrust_mps2, atol=1e-12)
        for flag in ("cut", "leveling", "crashed", "locked", "flying"):
            np.testing.assert_array_equal(getattr(batched, flag), getattr(loop, flag), where)
        np.testing.assert_array_equal(batched.setpoint_age_s, loop.setpoint_age_s, where)
        np.testing.assert_allclose(batched.low_acc_s, loop.low_acc_s, atol=1e-12)
        m_b, m_l = batched.measure(), loop.measure()  # same seed: the same noise draws
        np.testing.assert_allclose(m_b.pos_m, m_l.pos_m, rtol=0, atol=1e-9, err_msg=where)
        np.testing.assert_allclose(m_b.vel_mps, m_l.vel_mps, rtol=0, atol=1e-9, err_msg=where)
    # the flight had every event, and the batched step did most of it
    assert loop.cut[:3].all() and not loop.crashed[:3].any() and (loop.pos_m[:3, 2] == 0).all()
    assert loop.crashed[3]
    assert (loop.pos_m[:, 2] == 0.0).all() and (loop.pos_m[10:, :2] == start[10:, :2]).all()
    assert loop.steady_steps == 0
    assert batched.steady_steps > 0.6 * len(script)


def test_steady_steps_handle_tilts_past_ninety_degrees():
    """A tilt beyond +-pi/2 has a negative cosine: the batched step must not take it from the
    sine (it computes the cosine then)."""
    start = [[0.0, 0.0, 50.0], [1.0, 0.0, 50.0]]
    kw = dict(initial_thrust_mps2=G_MPS2, attitude_tau_s=0.02)
    batched, loop = SimFleet(start, **kw), SimFleet(start, batch_substeps=False, **kw)
    cmd = Commands.every(2, G_MPS2, [2.0, 0.1], [-1.8, 0.0], [0.3, -0.3])
    for f in (batched, loop):
        unlocked(f)
        fly(f, 0.4, cmd)
    assert batched.att_rad[0, 0] > 0.5 * np.pi and batched.steady_steps > 30
    np.testing.assert_allclose(batched.pos_m, loop.pos_m, rtol=0, atol=1e-9)  # as above
    np.testing.assert_allclose(batched.vel_mps, loop.vel_mps, rtol=0, atol=1e-9)

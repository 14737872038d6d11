"""Offset-free hover: the disturbance (hover-thrust) estimate of the control step, in closed
loop in-process with both simulator plants (drones/firmware.py, drones/sim.py).

The station's step (``station.mission.step.control_step``, its explicit laws from the cache) at
10 Hz, the plant at 100 Hz, the true state as the motion capture's measurement (plus the
plant's own noise and delay), simulated time, no processes.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest

from drones.firmware import hover_pwm
from drones.firmware_bindings import BUILD_HINT
from drones.sim import Commands
from drones.simproc import plant_from_config
from station.config import Fleet, parse_fleet
from station.control.disturbance import HoverObserver
from station.control.flat import G_MPS2, in_U, inverse_map
from station.mission.modes import TRACKING, ModeCommand, airborne
from station.mission.planning import build_controller, build_mission
from station.mission.step import LoopState, RunStats, StateBatch, StepConfig, control_step
from tests.drones.test_firmware import _bindings_built

Array = npt.NDArray[np.float64]
PLANT_DT_S = 0.01
STATION_EVERY = 10  # the station ticks at 10 Hz


def hover_doc(model: str, *, hold_s: float = 20.0, **drone: Any) -> dict[str, Any]:
    """One drone: take off to 1 m above (0, 0), hold (0, 0, 1) for hold_s, land."""
    d: dict[str, Any] = {"kind": "sim", "id": "cf1", "initial_pos_m": [0.0, 0.0, 0.0],
                         "model": model, **drone}  # fmt: skip
    return {
        "name": "hovertest",
        "controller": {"tmax_g": 1.35},
        "mission": {"takeoff_height_m": 1.0,
                    "trajectory": {"shape": "setpoint", "target_m": [0.0, 0.0, 1.0],
                                   "hold_s": hold_s}},
        "drones": [d],
    }  # fmt: skip


@dataclass
class Flight:
    """Per station tick: time (s), true position, reference, estimate, mode; plus stats."""

    t_s: Array
    pos_m: Array  # (k, n, 3) true
    ref_m: Array  # (k, n, 3)
    dist_mps2: Array  # (k, n, 3)
    mode: npt.NDArray[np.int8]  # (k, n)
    thrust_mps2: Array  # (k, n)
    inside_U: npt.NDArray[np.bool_]  # (k, n)
    stats: RunStats
    notices: list[str]

    def in_mode(self, mode: int) -> npt.NDArray[np.bool_]:
        return np.asarray(self.mode == mode)


def fly(fleet: Fleet, seconds: float, *, seed: int = 0) -> Flight:
    """The fleet's mission in closed loop with its own plant (model of its drones)."""
    plan = build_mission(fleet)
    ctrl = build_controller(fleet, plan)
    cfg = StepConfig.from_fleet(fleet)
    plant = plant_from_config(fleet.drones, max_substep_s=0.005, seed=seed)
    loop = LoopState.initial(plan)
    n = plan.n
    stats = RunStats(n)
    rows: dict[str, list[Any]] = {k: [] for k in ("t", "pos", "ref", "dist", "mode", "T", "in")}
    notices: list[str] = []
    for k in range(round(seconds / PLANT_DT_S)):
        t = k * PLANT_DT_S
        cmds = Commands.none(n)
        if k % STATION_EVERY == 0:
            m = plant.measure()
            states = StateBatch(m.pos_m, m.vel_mps, m.yaw_rad, np.zeros(n), np.ones(n, bool))
            start = [ModeCommand("start")] if k == STATION_EVERY else []  # after a motors-off one
            r = control_step(t, states, plan, loop, ctrl, cfg, commands=start)
            loop = r.state
            stats.add(r)
            notices.extend(r.notices)
            fly_now = airborne(r.mode)
            thrust = np.where(fly_now, r.thrust_mps2, 0.0)
            cmds = Commands.every(n, thrust, r.roll_rad, r.pitch_rad, 0.0)
            assert r.dist_mps2 is not None
            for key, val in (("t", t), ("pos", plant.pos_m.copy()), ("ref", r.ref_pos_m),
                             ("dist", r.dist_mps2), ("mode", r.mode), ("T", r.thrust_mps2),
                             ("in", in_U(np.column_stack([r.thrust_mps2, r.roll_rad,
                                                          r.pitch_rad]), cfg.limits))):  # fmt: skip
                rows[key].append(val)
        plant.step(PLANT_DT_S, cmds)
    return Flight(
        np.array(rows["t"]), np.array(rows["pos"]), np.array(rows["ref"]),
        np.array(rows["dist"]), np.array(rows["mode"]), np.array(rows["T"]),
        np.array(rows["in"]), stats, notices,
    )  # fmt: skip


FIRMWARE = [pytest.mark.firmware, pytest.mark.skipif(not _bindings_built(), reason=BUILD_HINT)]
HEAVY = 1.1
"""The plant is 10 % heavier than the fleet file's thrust model says."""
HOLD_TOL_M = 0.01
"""The issue's target for the hold error once the estimate has converged."""


def heavy_doc(model: str, *, enabled: bool = True, **kw: Any) -> dict[str, Any]:
    if model == "firmware":
        # the station believes 33 g (hover_pwm of 33 g), the airframe weighs 36.3 g
        doc = hover_doc("firmware", hover_pwm=round(hover_pwm(0.033)),
                        plant_mass_kg=0.033 * HEAVY, **kw)  # fmt: skip
    else:
        # the first-order plant's thrust is its thrust model: a drone that needs 10 % more
        # thrust to hover than believed is a constant -0.1 g of vertical acceleration
        doc = hover_doc("first_order", wind_mps2=[0.0, 0.0, -G_MPS2 * (HEAVY - 1)], **kw)
    doc["controller"]["hover_estimate"] = {"enabled": enabled}
    return doc


def hold_figures(f: Flight) -> dict[str, float]:
    """Hold error (true z - reference) over the hold after it converged, and when it did."""
    err = f.pos_m[:, 0, 2] - f.ref_m[:, 0, 2]
    hold = f.in_mode(TRACKING)[:, 0]
    t_hold = f.t_s[hold]
    within = np.abs(err[hold]) < HOLD_TOL_M
    # the first time from which the error stays under 1 cm for the rest of the hold
    bad = np.flatnonzero(~within)
    first_ok = 0 if bad.size == 0 else bad[-1] + 1
    settle_s = float(t_hold[first_ok]) if first_ok < t_hold.size else np.inf
    late = hold & (f.t_s >= t_hold[0] + 5.0)
    fly = airborne(f.mode[:, 0])
    return {
        "takeoff_end_s": float(t_hold[0]),
        "settle_s": settle_s,
        "late_max_m": float(np.max(np.abs(err[late]))),
        "max_z_m": float(f.pos_m[:, 0, 2].max()),
        "inside_U": float(np.mean(f.inside_U[fly, 0])),
        "dist_g": float(f.dist_mps2[late][:, 0, 2].mean() / G_MPS2),
    }


def check_offset_free(model: str) -> None:
    off = hold_figures(fly(parse_fleet(heavy_doc(model, enabled=False)), 20.0))
    on_flight = fly(parse_fleet(heavy_doc(model)), 20.0)
    on = hold_figures(on_flight)
    # without the estimate the explicit law sags by d / k_p ~ 0.98 / 2 m (no integral action)
    assert off["late_max_m"] > 0.3
    assert on["late_max_m"] < HOLD_TOL_M
    # converged by the end of the climb (measured: under 1 cm from the first tick of the
    # hold on; the climb takes 6.4 s, the estimate calibrates at 0.1 m, ~3.5 s in); 1 s
    # allowed
    assert on["settle_s"] - on["takeoff_end_s"] < 1.0
    # it estimated the truth: -0.1 g is hover at 1.1 g through a thrust model of 1 g; 2 %
    # covers the firmware plant's PWM rounding and battery compensation
    assert on["dist_g"] == pytest.approx(-(HEAVY - 1.0), rel=0.02)
    # no overshoot to speak of, far under the workspace ceiling (2.5 m): the drone waits on
    # the floor ~2.5 s until the law's thrust lifts it (the estimate cannot learn there) and
    # is 45 cm behind the climb at 0.1 m, where the first sample calibrates the estimate;
    # the law closing that gap overshoots 1 m by about 1 cm (measured 0.95 cm firmware,
    # 0.65 cm first-order), 2 cm allowed
    assert on["max_z_m"] < 1.0 + 0.02
    assert on["inside_U"] == 1.0
    fly_now = airborne(on_flight.mode[:, 0])
    assert np.all(on_flight.thrust_mps2[fly_now, 0] >= 0.6 * G_MPS2)  # Tmin, default 0.6 g
    assert not on_flight.notices


@pytest.mark.parametrize("model", [pytest.param("firmware", marks=FIRMWARE), "first_order"])
def test_a_drone_10_percent_heavier_than_believed_holds_without_offset(model: str) -> None:
    check_offset_free(model)


def test_an_estimate_at_its_bound_is_held_there_reported_and_stays_certified() -> None:
    # 17 % more hover thrust than believed: more than the 15 % the box has room for, less
    # than the z box's own authority (~0.18 g), which must lift the drone off the floor
    # before the estimate can learn (the floor carries a drone that is still on it)
    doc = hover_doc("first_order", wind_mps2=[0.0, 0.0, -0.17 * G_MPS2], hold_s=10.0)
    doc["controller"]["tmax_g"] = 1.42
    f = fly(parse_fleet(doc), 14.0)
    fly_now = airborne(f.mode[:, 0])
    assert np.all(f.inside_U[fly_now, 0])
    np.testing.assert_allclose(f.dist_mps2[-1, 0, 2], -0.15 * G_MPS2, rtol=1e-12)
    assert len(f.notices) == 1 and "hover-thrust estimate at its bound" in f.notices[0]
    assert "drone 0:" in f.notices[0]  # the runner names the drone


# --- the estimator alone ----------------------------------------------------------------------


def test_the_estimate_calibrates_on_the_first_sample_whatever_the_law_does() -> None:
    obs = HoverObserver(-0.15 * G_MPS2, 0.05 * G_MPS2, time_constant_s=1.0)
    rng = np.random.default_rng(1)
    theta_true = np.array([1.0 / 1.1 - 1.0, 1.0 / 0.97 - 1.0])  # 10 % heavier, 3 % lighter
    theta, vz, ts = np.zeros(2), np.zeros(2), 0.1
    count = np.zeros(2, dtype=np.int64)
    for _ in range(50):
        v3 = rng.uniform(-3.0, 3.0, 2)  # any input: the estimate does not depend on it
        new_vz = vz + ts * ((1.0 + theta_true) * (v3 + G_MPS2) - G_MPS2)
        theta, sat, count = obs.update(theta, vz, new_vz, v3, ts, np.ones(2, bool), count)
        vz = new_vz
        # on the exact model every sample is theta itself: the first one calibrates, the
        # others keep it (float rounding of the velocity difference only)
        np.testing.assert_allclose(theta, theta_true, rtol=0, atol=1e-12)
        assert not sat.any()
    assert np.all(count == 50)
    # the compensation: theta times the thrust sent, along z only; in hover the exact d
    hover_v3 = G_MPS2 / (1.0 + theta_true) - G_MPS2
    d = obs.compensation(theta, hover_v3)
    np.testing.assert_allclose(d[:, 2], -hover_v3, atol=1e-12)
    assert np.all(d[:, :2] == 0.0)


def test_the_estimate_averages_noise_first_then_forgets_at_its_time_constant() -> None:
    tau, ts = 1.0, 0.1
    obs = HoverObserver(-2.0, 2.0, time_constant_s=tau)
    n = 4000  # drones: a batch of independent noisy runs
    rng = np.random.default_rng(2)
    theta, count = np.zeros(n), np.zeros(n, dtype=np.int64)
    raws = rng.normal(-0.05, 0.02, (30, n))  # theta -0.05, a noise of 0.02 per sample
    zero, hover = np.zeros(n), np.zeros(n)  # the thrust sent: g (v3 = 0)
    for k, raw in enumerate(raws, start=1):
        theta, _, count = obs.update(theta, zero, raw * G_MPS2 * ts, hover, ts, np.ones(n, bool),
                                     count)  # fmt: skip
        if k <= 10:  # the running mean: exactly the mean of the samples so far
            np.testing.assert_allclose(theta, raws[:k].mean(axis=0), atol=1e-12)
    # then a first-order filter: a step of the samples decays as exp(-dt / tau) per sample
    before = theta.copy()
    after, _, _ = obs.update(theta, zero, 0.04 * G_MPS2 * ts + zero, hover, ts,
                             np.ones(n, bool), count)  # fmt: skip
    np.testing.assert_allclose(after - 0.04, (before - 0.04) * np.exp(-ts / tau), atol=1e-12)


def test_the_estimate_is_clipped_held_when_not_observed_and_ignores_bad_samples() -> None:
    obs = HoverObserver(-0.15 * G_MPS2, 0.05 * G_MPS2, time_constant_s=0.1)
    lo, hi = obs.theta_range
    # the bounds: their hover compensation is the range of d (15 % heavier, 5 % lighter)
    np.testing.assert_allclose([1 / (1 + lo), 1 / (1 + hi)], [1.15, 0.95], rtol=1e-12)
    theta, count = np.zeros(4), np.zeros(4, dtype=np.int64)
    vz0 = np.zeros(4)
    vz1 = np.array([-1.0, -1.0, np.nan, -1.0])  # -10 m/s^2 over 0.1 s: a very heavy drone
    sent = np.array([0.0, 0.0, 0.0, -0.9 * G_MPS2])  # the last: under the sampling thrust
    ok = np.array([True, False, True, True])
    theta, sat, count = obs.update(theta, vz0, vz1, sent, 0.1, ok, count)
    # clipped to the bound at once, but not reported before settle_samples
    assert theta[0] == lo and not sat[0]
    for _ in range(obs.settle_samples):
        theta, sat, count = obs.update(theta, vz0, vz1, sent, 0.1, ok, count)
    assert theta[0] == lo and sat[0]
    assert theta[1] == 0.0 and not sat[1] and count[1] == 0  # not observed: held
    assert theta[2] == 0.0 and not sat[2] and count[2] == 0  # a NaN velocity is no sample
    assert theta[3] == 0.0 and count[3] == 0  # 0.1 g of thrust sent: no sample
    held, _, same = obs.update(theta, vz0, vz1, sent, 2.0, np.ones(4, bool), count)  # a gap
    np.testing.assert_array_equal(held, theta)
    np.testing.assert_array_equal(same, count)
    up = theta
    for _ in range(30):  # a lighter drone: clipped to the other, smaller bound
        up, sat, count = obs.update(up, vz0, -vz1, sent, 0.1, ok, count)
    assert up[0] == hi and sat[0]
    # the compensation never leaves [lo, hi] m/s^2, whatever the thrust
    d = obs.compensation(np.array([lo, hi]), np.array([0.4 * G_MPS2, 0.4 * G_MPS2]))
    np.testing.assert_allclose(d[:, 2], [-0.15 * G_MPS2, 0.05 * G_MPS2], rtol=1e-12)
    with pytest.raises(ValueError, match="must hold 0"):
        HoverObserver(0.1, 1.0)


def test_the_box_sets_aside_room_for_the_estimate() -> None:
    fleet = parse_fleet(heavy_doc("first_order"))
    plan = build_mission(fleet)
    ctrl = build_controller(fleet, plan)
    assert ctrl.dist_lo_mps2[2] == pytest.approx(-0.15 * G_MPS2)
    assert ctrl.dist_hi_mps2[2] == pytest.approx(0.05 * G_MPS2)
    # every corner of box + Vref - [lo, hi] lies in Vc~ (with Tmin): v = d_v + v_ref - d_hat
    # is certified for every estimate the step can hold
    assert ctrl.vref_lo is not None and ctrl.vref_hi is not None
    lo = ctrl.box.lo_mps2 + ctrl.vref_lo - ctrl.dist_hi_mps2
    hi = ctrl.box.hi_mps2 + ctrl.vref_hi - ctrl.dist_lo_mps2
    corners = np.array(np.meshgrid(*zip(lo, hi, strict=True))).reshape(3, -1).T
    assert np.all(corners @ ctrl.vc_a.T <= ctrl.vc_b + 1e-9)  # 1e-9: the barrier's margin
    assert np.all(in_U(inverse_map(corners, 0.3), ctrl.limits, tol=1e-9))
    off = build_controller(parse_fleet(heavy_doc("first_order", enabled=False)), plan)
    # the room is taken from the box: the maximum-volume box of a smaller set (its shape may
    # change: with room above hover only, z gives up more than x-y)
    assert off.box.volume > ctrl.box.volume


def test_the_closing_summary_shows_each_drones_hover_thrust() -> None:
    from station.runtime.summary import RunSummary

    def summary(hover: list[float]) -> RunSummary:
        return RunSummary(
            fleet="f", drone_ids=("cf1", "cf2"), duration_s=1.0, ticks=10, overruns=0,
            max_tick_ms=1.0, mean_tick_ms=1.0, rms_err_m=[0.01, 0.02], inside_share=[1.0, 1.0],
            final_modes=["landed", "landed"], faults=["", ""], dropped={}, log_path=None,
            hover_thrust=hover,
        )  # fmt: skip

    s = summary([1.1, float("nan")])
    text = s.text()
    assert "hover" in text.splitlines()[1]
    assert "x1.100" in next(line for line in text.splitlines() if "cf1" in line)
    assert s.to_dict()["drones"]["cf1"]["hover_thrust"] == 1.1
    assert s.to_dict()["drones"]["cf2"]["hover_thrust"] is None
    assert "hover" not in summary([]).text()  # the estimate off: no column

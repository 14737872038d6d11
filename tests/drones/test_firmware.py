"""The firmware simulation model (drones/firmware.py).

Tests marked ``firmware`` run the Crazyflie firmware's own C code through its bindings and
skip, with the command that builds them, when they are not built. The others check the
ported parts (packet, decoder, battery compensation, supervisor tables) without them.
"""

from __future__ import annotations

import struct

import numpy as np
import pytest

from drones.firmware import (
    CB_ARMED,
    CB_IS_FLYING,
    CB_WDT_TIMEOUT,
    CB_WDT_WARNING,
    THRUST_MAX_N,
    UINT16_MAX,
    RpytDecoder,
    SupState,
    cflib_setpoint_packet,
    compensate_battery,
    hover_pwm,
    motor_thrust_n,
    next_state,
)
from drones.firmware_bindings import BUILD_HINT, firmware_dir
from drones.radio import CflibSetpoint, setpoint_to_cflib
from drones.sim import Commands
from station.control.flat import G_MPS2
from station.errors import StationError


def _bindings_built() -> bool:
    return (
        any(firmware_dir().glob("_cffirmware*.so")) and (firmware_dir() / "cffirmware.py").exists()
    )


def firmware(test):
    """Marked ``firmware``; skipped with the build command when the bindings are absent."""
    return pytest.mark.firmware(pytest.mark.skipif(not _bindings_built(), reason=BUILD_HINT)(test))


MASS = 0.033
HOVER = hover_pwm(MASS)


# --- ported parts, no bindings needed ----------------------------------------------------------


def test_packet_is_cflibs_own_packing_with_pitch_negated() -> None:
    data = cflib_setpoint_packet(3.5, -2.25, 10.0, 44200)
    assert data == struct.pack("<fffH", 3.5, 2.25, 10.0, 44200)
    with pytest.raises(ValueError):
        cflib_setpoint_packet(0.0, 0.0, 0.0, 70000)


def test_decoder_thrust_lock_applies_before_the_first_packet_only() -> None:
    dec = RpytDecoder()
    sp = dec.decode(struct.pack("<fffH", 1.0, 2.0, 30.0, 40000), tick=5)
    assert sp.thrust == 0.0 and dec.thrust_locked  # locked at boot
    assert (sp.roll_deg, sp.pitch_deg, sp.yawrate_deg_s) == (1.0, 2.0, -30.0)  # yaw inverted
    assert sp.timestamp == 5
    dec.decode(struct.pack("<fffH", 0.0, 0.0, 0.0, 0), tick=6)
    assert not dec.thrust_locked
    assert dec.decode(struct.pack("<fffH", 0.0, 0.0, 0.0, 40000), 7).thrust == 40000.0
    assert dec.decode(struct.pack("<fffH", 0.0, 0.0, 0.0, 999), 8).thrust == 0.0  # < MIN_THRUST
    assert dec.decode(struct.pack("<fffH", 0.0, 0.0, 0.0, 65000), 9).thrust == 60000.0
    assert not dec.thrust_locked  # nothing after the first packet locks it again


def test_battery_compensation_makes_thrust_linear_in_pwm() -> None:
    pwm = np.array([8000.0, 20000.0, 44200.0, 60000.0, 65535.0])
    for battery_v in (3.3, 3.8, 4.2):
        ratio = compensate_battery(pwm, battery_v)
        thrust = motor_thrust_n(ratio / UINT16_MAX * battery_v)
        # the inverse of the cubic is exact up to float rounding
        np.testing.assert_allclose(thrust, pwm / UINT16_MAX * THRUST_MAX_N, rtol=1e-9)
    assert compensate_battery([5000.0], 3.8)[0] == 0.0  # under THRUST_MIN: off
    assert round(HOVER) == 44199  # 33 g: the dependency fact "near PWM 44,200"


def test_supervisor_tables_watchdog_path() -> None:
    flying = CB_ARMED | CB_IS_FLYING
    assert next_state(SupState.FLYING, flying) == SupState.FLYING
    assert next_state(SupState.FLYING, flying | CB_WDT_WARNING) == SupState.WARNING_LEVEL_OUT
    lvl = SupState.WARNING_LEVEL_OUT
    assert next_state(lvl, flying) == SupState.FLYING  # a setpoint came back in time
    assert next_state(lvl, flying | CB_WDT_WARNING | CB_WDT_TIMEOUT) == SupState.EXCEPT_FREE_FALL
    assert next_state(SupState.EXCEPT_FREE_FALL, 0) == SupState.LOCKED
    for cond in (0, flying, CB_ARMED, flying | CB_WDT_TIMEOUT):
        assert next_state(SupState.LOCKED, cond) == SupState.LOCKED  # until reboot
    # on the ground (ReadyToFly) silence is harmless
    assert next_state(SupState.READY_TO_FLY, CB_ARMED | CB_WDT_TIMEOUT) == SupState.READY_TO_FLY


def test_missing_bindings_say_how_to_build(tmp_path, monkeypatch) -> None:
    from drones.firmware import FirmwareFleet

    monkeypatch.setenv("STATION_FIRMWARE_DIR", str(tmp_path / "no-bindings"))
    with pytest.raises(StationError, match="station firmware build --source"):
        FirmwareFleet([[0.0, 0.0, 0.0]], believed_hover_pwm=HOVER)


# --- the firmware in the loop -----------------------------------------------------------------


def _flipped(axis: str):
    def convert(sp, thrust) -> CflibSetpoint:
        c = setpoint_to_cflib(sp, thrust)
        if axis == "pitch":
            return CflibSetpoint(c.roll_deg, -c.pitch_deg, c.yawrate_deg_s, c.thrust_pwm)
        return CflibSetpoint(-c.roll_deg, c.pitch_deg, c.yawrate_deg_s, c.thrust_pwm)

    return convert


def _fleet(pos, **kw):
    from drones.firmware import FirmwareFleet

    return FirmwareFleet(np.atleast_2d(pos), believed_hover_pwm=HOVER, mass_kg=MASS, **kw)


def _pd_commands(fleet, target: np.ndarray, kp: float = 2.0, kd: float = 2.5) -> Commands:
    """A plain PD position loop mapped through the flat map (spec eq. 4, yaw 0)."""
    v = kp * (target - fleet.pos_m) - kd * fleet.vel_mps
    v = np.clip(v, -1.5, 1.5)
    thrust = np.sqrt(v[:, 0] ** 2 + v[:, 1] ** 2 + (v[:, 2] + G_MPS2) ** 2)
    roll = np.arcsin(-v[:, 1] / thrust)
    pitch = np.arctan(v[:, 0] / (v[:, 2] + G_MPS2))
    return Commands.every(fleet.n, thrust, roll, pitch, 0.0)


def _fly(fleet, target, seconds: float, period_s: float = 0.02) -> None:
    for _ in range(round(seconds / period_s)):
        fleet.deliver(_pd_commands(fleet, np.asarray(target, dtype=float)))
        fleet.step(period_s)


def _takeoff(fleet, target) -> None:
    fleet.deliver(Commands.every(fleet.n, 0.0))  # the radio worker's unlock: thrust 0
    fleet.step(0.3)  # boot: the supervisor arms (Crazyflie 2.1: automatically)
    assert fleet.supervisor_states == ["READY_TO_FLY"] * fleet.n
    _fly(fleet, target, 4.0)


@firmware
def test_level_hover_at_the_hover_pwm_holds_altitude() -> None:
    f = _fleet([0.0, 0.0, 0.0])
    _takeoff(f, [0.0, 0.0, 1.0])
    assert f.supervisor_states == ["FLYING"]
    np.testing.assert_allclose(f.pos_m[0], [0.0, 0.0, 1.0], atol=0.02)  # PD settled
    pwm = round(HOVER)
    z0 = f.pos_m[0, 2].copy()
    vz0 = f.vel_mps[0, 2]
    for _ in range(200):  # 2 s of the bare hover PWM, level, at 100 Hz
        f.deliver_packet(0, cflib_setpoint_packet(0.0, 0.0, 0.0, pwm))
        f.step(0.01)
    # thrust = weight to 1e-5 (PWM rounding): only the velocity left by the PD carries it
    assert abs(f.pos_m[0, 2] - z0 - 2.0 * vz0) < 0.005
    assert abs(f.vel_mps[0, 2] - vz0) < 0.002
    assert np.all(np.abs(f.att_rad[0, :2]) < 1e-4)


@firmware
@pytest.mark.parametrize("axis", ["pitch", "roll"])
def test_flipped_sign_through_the_firmware_diverges(axis: str) -> None:
    target = np.array([0.0, 0.0, 1.0])
    start = np.array([0.3, 0.3, 0.0])
    good = _fleet(start)
    _takeoff(good, start + [0.0, 0.0, 1.0])
    bad = _fleet(start, convert=_flipped(axis))
    _takeoff(bad, [*start[:2], 1.0])  # hover at the start first: zero error, no divergence yet
    assert np.linalg.norm(bad.pos_m[0] - [*start[:2], 1.0]) < 0.1
    _fly(good, target, 6.0)
    _fly(bad, target, 6.0)
    k = 0 if axis == "pitch" else 1
    assert abs(good.pos_m[0, k]) < 0.03  # converged from 0.3 m
    assert abs(bad.pos_m[0, k]) > 1.0  # ran away from the target
    assert good.supervisor_states == ["FLYING"]


@firmware
def test_two_seconds_of_silence_in_flight_lock_the_drone_until_reboot() -> None:
    f = _fleet([0.0, 0.0, 0.0])
    _takeoff(f, [0.0, 0.0, 1.0])
    f.run_s(0.6)  # the supervisor looks every 40 ms: at 0.5 to 0.54 s it levels out
    assert f.supervisor_states == ["WARNING_LEVEL_OUT"]  # levelled, thrust kept
    assert f.pos_m[0, 2] > 0.9
    f.run_s(1.55)  # 2.15 s of silence: free fall after 2.0-2.04 s, Locked 40 ms later
    assert f.supervisor_states == ["LOCKED"]
    assert np.all(f.ratios == 0)
    f.run_s(1.0)
    assert f.pos_m[0, 2] == 0.0  # fell
    f.deliver(Commands.every(1, 0.0))  # the thrust-0 "unlock" does not help
    f.step(0.1)
    _fly(f, [0.0, 0.0, 1.0], 1.0)
    assert f.supervisor_states == ["LOCKED"]
    assert f.pos_m[0, 2] == 0.0 and np.all(f.ratios == 0)


@firmware
def test_a_short_gap_changes_nothing_visible() -> None:
    runs = []
    for gap in (False, True):
        f = _fleet([0.0, 0.0, 0.0])
        _takeoff(f, [0.0, 0.0, 1.0])
        if gap:
            f.step(0.3)  # nothing arrives: the commander holds the last setpoint
        else:
            for _ in range(15):  # the same packet resent every 20 ms
                f.deliver_packet(0, f.last_payload[0])
                f.step(0.02)
        _fly(f, [0.0, 0.0, 1.0], 1.0)
        seen = {s for _, s in f.onboard[0].supervisor.history}
        assert SupState.WARNING_LEVEL_OUT not in seen and f.supervisor_states == ["FLYING"]
        runs.append(f.pos_m[0].copy())
    np.testing.assert_array_equal(runs[0], runs[1])  # the same flight, bit for bit


@firmware
def test_thrust_under_half_a_g_for_a_second_in_flight_is_a_crash() -> None:
    f = _fleet([0.0, 0.0, 20.0])  # high enough not to reach the floor in the test
    f.deliver(Commands.every(1, 0.0))
    f.step(0.3)
    _fly(f, [0.0, 0.0, 19.0], 2.0)
    assert f.supervisor_states == ["FLYING"]
    for _ in range(80):  # 0.8 s at 0.4 g: accelerometer z = 0.4 g < 0.5 g, not yet 1 s
        f.deliver_packet(0, cflib_setpoint_packet(0.0, 0.0, 0.0, round(0.4 * HOVER)))
        f.step(0.01)
    assert f.supervisor_states == ["FLYING"]
    for _ in range(30):  # 1.1 s
        f.deliver_packet(0, cflib_setpoint_packet(0.0, 0.0, 0.0, round(0.4 * HOVER)))
        f.step(0.01)
    assert f.supervisor_states == ["CRASHED"]
    assert np.all(f.ratios == 0)


@firmware
def test_each_drone_has_its_own_firmware_state() -> None:
    alone = _fleet([0.0, 0.0, 0.0])
    pair = _fleet([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    for f in (alone, pair):
        f.deliver(Commands.every(f.n, 0.0))
        f.step(0.3)
    for _ in range(100):
        alone.deliver_packet(0, cflib_setpoint_packet(2.0, 0.0, 0.0, 47000))
        pair.deliver_packet(0, cflib_setpoint_packet(2.0, 0.0, 0.0, 47000))
        pair.deliver_packet(1, cflib_setpoint_packet(-5.0, 3.0, 20.0, 52000))
        alone.step(0.01)
        pair.step(0.01)
    # drone 1's PID state would move drone 0 by ~0.3 mm if the two shared the C statics;
    # 1e-12 m allows the rounding of batched numpy over 1 or 2 drones
    np.testing.assert_allclose(alone.pos_m[0], pair.pos_m[0], rtol=0.0, atol=1e-12)
    assert abs(pair.pos_m[1, 0] - 1.0) > 0.01


# --- the fleet file and the simulator process ---------------------------------------------------

CONFIGS = __import__("pathlib").Path(__file__).resolve().parents[2] / "configs"


def test_firmware_fleet_file_promises_four_firmware_drones_on_the_circle() -> None:
    from station.config import PWM_MAX, SimDrone, load_fleet

    fleet = load_fleet(CONFIGS / "firmware.yaml")
    assert len(fleet.drones) == 4
    assert all(isinstance(d, SimDrone) and d.model == "firmware" for d in fleet.drones)
    assert fleet.mission.trajectory.shape == "circle"
    # U never asks for more than PWM 60,000 gives through each drone's thrust model
    assert all(fleet.controller.tmax_g <= PWM_MAX / d.hover_pwm for d in fleet.drones)


def test_model_fields_belong_to_their_model() -> None:
    from station.config import SimDrone

    base = {"kind": "sim", "id": "cf1", "initial_pos_m": (0.0, 0.0, 0.0)}
    assert SimDrone(**base).model == "first_order"
    assert SimDrone(**base, model="firmware", plant_mass_kg=0.031).plant_mass_kg == 0.031
    with pytest.raises(ValueError, match="attitude_tau_s belongs to model first_order"):
        SimDrone(**base, model="firmware", attitude_tau_s=0.05)
    with pytest.raises(ValueError, match="plant_mass_kg belongs to model firmware"):
        SimDrone(**base, plant_mass_kg=0.031)
    with pytest.raises(ValueError):
        SimDrone(**base, model="mujoco")


def test_simulator_process_picks_the_plant_per_model(tmp_path, monkeypatch) -> None:
    from drones.sim import SimFleet
    from drones.simproc import plant_from_config
    from station.config import SimDrone
    from station.errors import ConfigError

    fo = SimDrone(kind="sim", id="a", initial_pos_m=(0.0, 0.0, 0.0))
    fw = SimDrone(kind="sim", id="b", initial_pos_m=(1.0, 0.0, 0.0), model="firmware")
    assert isinstance(plant_from_config([fo], max_substep_s=1e-3, seed=0), SimFleet)
    with pytest.raises(ConfigError, match="one simulator process runs one model"):
        plant_from_config([fo, fw], max_substep_s=1e-3, seed=0)
    if _bindings_built():
        from drones.firmware import FirmwareFleet

        plant = plant_from_config([fw], max_substep_s=1e-3, seed=0)
        assert isinstance(plant, FirmwareFleet) and plant.mass_kg[0] == fw.mass_kg
    monkeypatch.setenv("STATION_FIRMWARE_DIR", str(tmp_path / "no-bindings"))
    with pytest.raises(StationError, match="station firmware build --source"):
        plant_from_config([fw], max_substep_s=1e-3, seed=0)


@firmware
def test_yaw_rate_sign_through_the_firmware_is_counter_clockwise() -> None:
    f = _fleet([0.0, 0.0, 0.0])
    _takeoff(f, [0.0, 0.0, 1.0])
    for _ in range(100):  # 1 s at +0.5 rad/s (counter-clockwise seen from +z)
        c = _pd_commands(f, np.array([0.0, 0.0, 1.0]))
        c.yawrate_rad_s[:] = 0.5
        f.deliver(c)
        f.step(0.01)
    # the firmware integrates the desired yaw and its PID follows with a short lag
    assert 0.35 < f.att_rad[0, 2] < 0.55

"""The workers' silence policy (drones/failsafe.py) flown on both plants through SimWorker.

A "station" (an altitude PD loop at 10 Hz, the true state as its measurement) takes a drone to
1 m and holds it there, then goes silent for a while (or for good: a killed station) and comes
back. Simulated time, the worker loop as SimWorker.run has it (10 ms periods), no sleeps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pytest

from drones.failsafe import DESCENT_MPS, RIDE_THROUGH_S, SilencePolicy, open_loop_descent_s
from drones.firmware import hover_pwm
from drones.firmware_bindings import BUILD_HINT
from drones.sim import Commands, SimFleet
from drones.simproc import SimWorker
from station.config import parse_fleet
from station.control.flat import G_MPS2
from station.io.bus import MemoryBus
from station.messages import setpoint_key, station_alive_key
from station.topology import MOTORS_CUT_AFTER_S
from tests.drones.test_firmware import _bindings_built
from tests.drones.test_simproc import STATION, fleet_doc, setpoint

MS = 1_000_000
PERIOD_NS = 10 * MS  # the worker's loop (state_rate_hz 100)
STATION_EVERY = 10  # the station ticks at 10 Hz
PAUSE_AT_S = 6.0
FIRMWARE = [
    pytest.mark.firmware,
    pytest.mark.skipif(not _bindings_built(), reason=BUILD_HINT),
]
MAX_DESCENT_MPS = 0.45
"""Bound on the descent speed of a worker landing (nominal 0.3 m/s; measured 0.34)."""


@dataclass
class Flight:
    z: list[float] = field(default_factory=list)
    vz: list[float] = field(default_factory=list)
    t: list[float] = field(default_factory=list)
    phases: list[str] = field(default_factory=list)


def worker(model: str, **extra: object) -> SimWorker:
    extra["model"] = model
    if model == "firmware":
        extra["hover_pwm"] = round(hover_pwm(0.033))  # the station's belief, the true mass
    doc = fleet_doc(7447, **extra)
    doc["controller"] = {"tmax_g": 1.3}
    w = SimWorker("simtest", "sim", parse_fleet(doc).drones, MemoryBus(), state_rate_hz=100)
    w.follower.on_token(station_alive_key("simtest", STATION), True)
    return w


def fly(
    model: str,
    pause_s: float,
    total_s: float = 16.0,
    station_stops: bool = True,
    **drone: object,
) -> tuple[SimWorker, Flight]:
    """Take off to 1 m, hover, pause the station at PAUSE_AT_S for pause_s (inf: killed);
    after the pause the station stops the drone (``station_stops``) or just flies on."""
    w = worker(model, **drone)
    out = Flight()
    seq, last_tick, stopped = 0, 0.0, False
    key = setpoint_key("simtest", "a")
    for k in range(round(total_s * 1e9 / PERIOD_NS)):
        now = k * PERIOD_NS
        t = now / 1e9
        paused = PAUSE_AT_S <= t < PAUSE_AT_S + pause_s
        if k % STATION_EVERY == 0 and not paused:
            z, vz = float(w.sim.pos_m[0, 2]), float(w.sim.vel_mps[0, 2])
            ref = min(1.0, 0.4 * t)  # a gentle take-off ramp
            thrust = G_MPS2 + 4.0 * (ref - z) - 3.0 * vz
            # the runner's _after_pause: a drone is stopped after a pause the worker lands in
            stopped |= t - last_tick > MOTORS_CUT_AFTER_S["sim"] and station_stops
            last_tick = t
            seq += 1
            msg = setpoint("a", seq, 0.0, mode="stopped") if stopped else setpoint("a", seq, thrust)
            assert w.accept(key, msg, now)
        for c in w.due_commands(now):
            w.sim.deliver(c)
        w.sim.step(PERIOD_NS / 1e9)
        out.t.append(w.sim.t_s)
        out.z.append(float(w.sim.pos_m[0, 2]))
        out.vz.append(float(w.sim.vel_mps[0, 2]))
        out.phases.append(w.policies[0].phase)
    return w, out


def not_locked(w: SimWorker) -> bool:
    if isinstance(w.sim, SimFleet):
        return not bool(w.sim.supervisor_locked[0] or w.sim.crashed[0])
    return w.sim.supervisor_states[0] not in ("LOCKED", "CRASHED", "EXCEPT_FREE_FALL")


def motors_off(w: SimWorker) -> bool:
    if isinstance(w.sim, SimFleet):
        return bool(w.sim.cmd[0, 0] == 0.0 and w.sim.thrust_mps2[0] < 1e-6)
    return bool(not w.sim.ratios[0].any())


def check_short_pause(model: str) -> None:
    w, f = fly(model, 0.3, total_s=8.0)
    z, t = np.array(f.z), np.array(f.t)
    before = z[(t > PAUSE_AT_S - 0.5) & (t <= PAUSE_AT_S)]
    during = z[(t > PAUSE_AT_S) & (t < PAUSE_AT_S + 1.5)]
    assert abs(before.mean() - 1.0) < 0.03
    assert np.abs(during - before.mean()).max() < 0.03  # under 3 cm
    assert "landing" not in f.phases and not_locked(w)
    assert w.policies[0].phase == "station"


def check_long_pause(model: str, pause_s: float, **drone: object) -> None:
    w, f = fly(model, pause_s, **drone)
    z, vz, t = np.array(f.z), np.array(f.vz), np.array(f.t)
    after = t > PAUSE_AT_S
    assert z[after][-1] < 0.05 and w.policies[0].landings == 1
    assert w.policies[0].phase == ("landed" if math.isinf(pause_s) else "station")
    assert motors_off(w)
    assert not_locked(w)
    assert vz[after].min() > -MAX_DESCENT_MPS  # bounded descent, never a free fall
    if pause_s == 1.0:
        assert w.ignored > 0  # back while the worker was landing: the station waited
    land = np.flatnonzero(np.array(f.phases) == "landing")
    last_rx = PAUSE_AT_S - STATION_EVERY * PERIOD_NS / 1e9  # the last tick before the pause
    assert t[land[0]] == pytest.approx(last_rx + RIDE_THROUGH_S, abs=0.025)
    touchdown = t[land[-1]] - PAUSE_AT_S
    assert touchdown < RIDE_THROUGH_S + 1.0 / DESCENT_MPS + 1.5


@pytest.mark.parametrize("model", ["first_order", pytest.param("firmware", marks=FIRMWARE)])
def test_a_short_pause_changes_nothing_visible(model: str) -> None:
    check_short_pause(model)


@pytest.mark.parametrize("pause_s", [1.0, 3.0, math.inf])
@pytest.mark.parametrize("model", ["first_order", pytest.param("firmware", marks=FIRMWARE)])
def test_a_long_pause_or_a_killed_station_lands_under_control(model: str, pause_s: float) -> None:
    check_long_pause(model, pause_s)


@pytest.mark.firmware
@pytest.mark.skipif(not _bindings_built(), reason=BUILD_HINT)
def test_firmware_plant_heavier_than_believed_still_lands_under_control() -> None:
    """10 % more mass than the thrust model believes: the descent loop integrates it out."""
    check_long_pause("firmware", 3.0, plant_mass_kg=0.0363)


def test_a_station_that_missed_the_pause_cannot_relift() -> None:
    w, f = fly("first_order", 1.0, station_stops=False)
    assert w.policies[0].phase == "landed" and f.z[-1] < 0.05 and motors_off(w)


# --- the pure policy ----------------------------------------------------------------------


def test_policy_phases_and_levelling() -> None:
    p = SilencePolicy()
    assert p.tick(0).motors_off and p.phase == "idle"
    assert p.on_station(11.0, 0.1, -0.1, 0.2, 0)
    assert p.tick(100 * MS).roll_rad == 0.1  # within 0.15 s: the station's setpoint
    s = p.tick(200 * MS)
    assert (s.thrust_mps2, s.roll_rad, s.pitch_rad, s.yawrate_rad_s) == (11.0, 0.0, 0.0, 0.0)
    assert p.phase == "riding"
    assert p.on_station(10.0, 0.0, 0.0, 0.0, 400 * MS) and p.phase == "station"
    p.tick(901 * MS, 1.0, 0.0)
    assert p.phase == "landing" and p.in_control
    assert not p.on_station(10.0, 0.0, 0.0, 0.0, 950 * MS)  # ignored while landing
    assert p.tick(960 * MS, 0.004, -0.1).motors_off and p.phase == "landed"
    assert not p.on_station(10.0, 0.0, 0.0, 0.0, 2000 * MS)  # not re-lifted ...
    assert p.on_station(0.0, 0.0, 0.0, 0.0, 2100 * MS)  # ... until the station says motors off
    assert p.on_station(10.0, 0.0, 0.0, 0.0, 2200 * MS)  # then it may fly it again


def test_policy_motors_off_silence_is_harmless() -> None:
    p = SilencePolicy()
    p.on_station(0.0, 0.0, 0.0, 0.0, 0)
    assert p.tick(10_000 * MS).motors_off and p.phase == "station" and p.landings == 0


def test_policy_lands_closed_loop_when_it_starts_between_two_altitude_samples() -> None:
    """Motion-capture altitudes every third worker period (30 ms): the landing that starts
    on a period without one is still closed loop (it once went open loop then, now and then,
    in test_cflib_path's mocap landing) and touches down at the nominal descent speed."""
    p = SilencePolicy()
    p.on_station(G_MPS2, 0.0, 0.0, 0.0, 0)
    fleet = SimFleet([[0.0, 0.0, 1.0]], initial_thrust_mps2=G_MPS2, thrust_tau_s=0.0)
    fleet.deliver(Commands.every(1, 0.0))  # the boot unlock
    fleet.deliver(Commands.every(1, G_MPS2))
    now, started, off_at = 0, None, None
    while now < 10_000 * MS and off_at is None:
        now += PERIOD_NS
        sample = (now // PERIOD_NS) % 3 == 1
        z, vz = float(fleet.pos_m[0, 2]), float(fleet.vel_mps[0, 2])
        s = p.tick(now, z if sample else None, vz if sample else None)
        if p.phase == "landing" and started is None:
            started = (now, sample)
        if s.motors_off and p.phase == "landed":
            off_at = now
        fleet.deliver(Commands.every(1, s.thrust_mps2))
        fleet.step(PERIOD_NS / 1e9)
    assert started is not None and not started[1]  # it began between two samples
    assert p._closed_loop  # noqa: SLF001
    assert off_at is not None and fleet.pos_m[0, 2] < 0.05
    took_s = (off_at - started[0]) / 1e9
    # 1 m at 0.3 m/s, slowing near the floor; open loop would take about 1.2 s (too fast)
    assert 1.0 / MAX_DESCENT_MPS < took_s < 1.0 / DESCENT_MPS + 3.0, took_s


def test_policy_open_loop_descent_from_the_last_known_altitude() -> None:
    """No altitude while landing: the open-loop profile, then motors off by time."""
    p = SilencePolicy()
    p.on_station(G_MPS2, 0.0, 0.0, 0.0, 0)
    p.tick(0, 1.0, 0.0)  # the last known altitude: 1 m
    fleet = SimFleet([[0.0, 0.0, 1.0]], initial_thrust_mps2=G_MPS2, thrust_tau_s=0.0)
    fleet.deliver(Commands.every(1, 0.0))  # the boot unlock
    fleet.deliver(Commands.every(1, G_MPS2))
    now, vmin, sent_off_at = 0, 0.0, None
    while now < 10_000 * MS:
        now += PERIOD_NS
        s = p.tick(now)
        if s.motors_off and sent_off_at is None:
            sent_off_at = now / 1e9
            assert fleet.pos_m[0, 2] == 0.0  # on the ground before motors off
        fleet.deliver(Commands.every(1, s.thrust_mps2))
        fleet.step(PERIOD_NS / 1e9)
        vmin = min(vmin, float(fleet.vel_mps[0, 2]))
    assert sent_off_at == pytest.approx(RIDE_THROUGH_S + open_loop_descent_s(1.0) + 0.5, abs=0.02)
    # open loop, 0.1 m/s^2 under hover after the start: 0.52 m/s at the floor from 1 m
    assert vmin > -0.6 and fleet.pos_m[0, 2] == 0.0

"""Separation in flight: a wind gust in the simulator pushes a drone into the lane of another
one; the monitor holds both. Closed loop of the pure step with ``SimFleet``, then the runner
over a MemoryBus on a simulated clock with a recording, replayed and checked independently."""

from __future__ import annotations

import dataclasses
import io
from pathlib import Path

import numpy as np
import pytest
import yaml

from drones.sim import Commands, SimFleet
from station.analysis.logs import load_log
from station.analysis.summary import summarize
from station.config import parse_fleet
from station.io.bus import MemoryBus
from station.io.console import Console
from station.io.mcap_read import read_messages
from station.io.recorder import Recorder, run_metadata
from station.messages import (
    AIRBORNE_MODES,
    Setpoint,
    State,
    decode,
    encode,
    setpoint_key,
    state_key,
)
from station.mission.modes import HOLD, LANDED, ModeCommand
from station.mission.planning import build_controller, build_mission
from station.mission.separation import normalized_distance
from station.mission.step import LoopState, StateBatch, StepConfig, control_step
from station.runtime.runner import StationRunner

TS = 0.1
GUST_MPS2 = 0.7
"""The gust on cf1 (+y, towards cf2's lane): 0.86 of the law's 0.815 m/s^2 x-y box."""
GUST_TICKS = (82, 97)
"""Ticks of the gust in the step loop (the start command at tick 2): cf1 is pushed off its
hover point just before cf2 passes it."""

# cf1 hovers at (0, 0, 1); cf2 flies from (-1, 0.26, 1) to (1, 0.26, 1): planned 0.26 m from
# cf1 (2.17 of the ellipsoid, the plan needs 1.85), passing it ~10 s into the mission.
DOC = {
    "name": "gust",
    "controller": {"horizon": 5},
    "mission": {
        "takeoff_height_m": 1.0,
        "trajectory": {
            "shape": "setpoint",
            "targets_m": {"cf1": [0.0, 0.0, 1.0], "cf2": [1.0, 0.26, 1.0]},
            "hold_s": 10.0,
        },
    },
    "drones": [
        {"kind": "sim", "id": "cf1", "initial_pos_m": [0.0, 0.0, 0.0]},
        {"kind": "sim", "id": "cf2", "initial_pos_m": [-1.0, 0.26, 0.0]},
    ],
}


def fly_with_gust(monitor: bool, ticks: int = 260):
    """The step in closed loop with the simulator; returns (events, min normalized distance of
    the true positions while both fly, sampled every 10 ms)."""
    fleet = parse_fleet(DOC)
    plan = build_mission(fleet)
    ctrl = build_controller(fleet, plan)
    cfg = StepConfig.from_fleet(fleet)
    if not monitor:
        cfg = dataclasses.replace(cfg, pairs=None)
    sim = SimFleet(plan.initial_pos_m)
    state = LoopState.initial(plan)
    events = []
    d_min = np.inf
    for k in range(ticks):
        m = sim.measure()
        states = StateBatch(m.pos_m, m.vel_mps, m.yaw_rad, np.zeros(2), np.ones(2, bool))
        start = [ModeCommand("start")] if k == 2 else ()
        r = control_step(k * TS, states, plan, state, ctrl, cfg, commands=start)
        state = r.state
        events.extend(r.events)
        sim.wind_mps2[0] = (0.0, GUST_MPS2, 0.0) if GUST_TICKS[0] <= k < GUST_TICKS[1] else 0.0
        cmd = Commands.every(2, r.thrust_mps2, r.roll_rad, r.pitch_rad, r.yawrate_rad_s)
        for s in range(10):
            sim.step(TS / 10, cmd if s == 0 else None)
            if np.all(sim.pos_m[:, 2] > 0.05):
                d_min = min(d_min, float(normalized_distance(sim.pos_m, plan.pairs)[0]))
    return events, d_min


def test_a_gust_towards_a_passing_drone_makes_both_hold_and_keeps_them_apart():
    events, d_min = fly_with_gust(monitor=True)
    holds = [e for e in events if e.new == HOLD]
    assert sorted(e.drone for e in holds) == [0, 1]
    assert holds[0].t_s == holds[1].t_s  # the same tick
    assert holds[0].reason.startswith("separation: cf2 predicted at ")
    assert holds[1].reason.startswith("separation: cf1 predicted at ")
    # true positions, every 10 ms: nobody inside the other's ellipsoid (measured 1.48)
    assert d_min > 1.2
    # the same gust without the monitor: cf2 flies on into cf1 (measured 0.11)
    events, d_min = fly_with_gust(monitor=False)
    assert not [e for e in events if e.new == HOLD]
    assert d_min < 0.5


# --- the runner, the recording and the replay -------------------------------------------------


class SimClock:
    def __init__(self) -> None:
        self.ns = 1_000_000_000_000
        self.on_sleep = None

    def monotonic(self) -> int:
        return self.ns

    def wall(self) -> int:
        return self.ns + 1_700_000_000_000_000_000

    def sleep(self, s: float) -> None:
        self.ns += round(s * 1e9)
        if self.on_sleep is not None:
            self.on_sleep()


@pytest.fixture(scope="module")
def gust_run(tmp_path_factory):
    """The runner flies the gust scenario over a MemoryBus with the simulator; recorded."""
    tmp = tmp_path_factory.mktemp("gust")
    fleet = parse_fleet(DOC)
    plan = build_mission(fleet)
    ctrl = build_controller(fleet, plan)
    bus, clock, out = MemoryBus(), SimClock(), io.StringIO()
    path = tmp / "run.mcap"
    recorder = Recorder(path, run_metadata(yaml.safe_dump(DOC), {}))
    latest: dict[str, Setpoint] = {}
    bus.subscribe(setpoint_key("gust", "*"), lambda k, p: latest.__setitem__(
        decode(Setpoint, p).drone, decode(Setpoint, p)))  # fmt: skip
    console = Console(out, live=False)
    runner = StationRunner(
        fleet, plan, ctrl, bus, recorder=recorder, console=console,
        clock_ns=clock.monotonic, wall_ns=clock.wall, sleep=clock.sleep,
    )  # fmt: skip
    sim = SimFleet(plan.initial_pos_m)
    sim.locked[:] = False  # a real worker unlocks on the waiting setpoints before the start
    statuses: list[str] = []
    seq = [0]

    def publish() -> None:
        m = sim.measure()
        for i, d in enumerate(plan.drone_ids):
            seq[0] += 1
            msg = State(seq=seq[0], stamp_ns=clock.wall(), drone=d, pos_m=tuple(m.pos_m[i]),
                        vel_mps=tuple(m.vel_mps[i]), yaw_rad=float(m.yaw_rad[i]))  # fmt: skip
            bus.publish(state_key("gust", d), encode(msg))

    last = [clock.ns]

    def advance() -> None:
        dt = (clock.ns - last[0]) / 1e9
        last[0] = clock.ns
        if dt > 0 and latest:
            sp = [latest[d] for d in plan.drone_ids]
            cmd = Commands.every(2, [s.thrust_mps2 for s in sp], [s.roll_rad for s in sp],
                                 [s.pitch_rad for s in sp])  # fmt: skip
            k = runner.ticks
            gust = GUST_TICKS[0] - 1 <= k < GUST_TICKS[1] - 1  # the start is the first tick
            sim.wind_mps2[0] = (0.0, GUST_MPS2, 0.0) if gust else 0.0
            for s in range(10):
                sim.step(dt / 10, cmd if s == 0 else None)
        if runner.ticks and runner.ticks % 5 == 0:
            statuses.append(runner.status_line(runner_last[0], clock.ns / 1e9))
        publish()

    runner_last = [None]
    original_tick = runner.tick

    def tick(now_ns, commands=()):
        r = original_tick(now_ns, commands)
        runner_last[0] = r
        return r

    runner.tick = tick  # type: ignore[method-assign]
    clock.on_sleep = advance
    publish()
    runner.wait_for_states(1.0)
    summary = runner.run(handle_signals=False, max_ticks=400)
    recorder.close()
    return summary, out.getvalue(), statuses, path


def test_the_runner_holds_the_pair_logs_and_shows_it(gust_run):
    summary, out, statuses, path = gust_run
    assert summary.final_modes == ["landed", "landed"]
    assert "cf1, cf2: tracking -> hold (separation: " in out or (
        "cf1: tracking -> hold (separation: cf2" in out and "cf2: tracking -> hold" in out
    )
    assert any("| closest cf1-cf2 " in s for s in statuses)
    records = [m for t, _, m in read_messages(path) if t == "/station/separation"]
    assert len(records) == summary.ticks
    conflicted = [r for r in records if r["conflicts"]]
    assert conflicted and conflicted[0]["conflicts"][0]["a"] == "cf1"
    assert conflicted[0]["conflicts"][0]["predicted"] < 1.42  # the monitor's limit
    # on the ground nobody is watched
    assert records[0]["min_normalized"] is None and records[0]["pair"] == []


def independent_min_separation(path: Path):
    """From the raw log: each drone's states interpolated on the union of the state stamps,
    counted where one of the pair is airborne by its newest setpoint (plain Python loops)."""
    states: dict[str, list[tuple[int, list[float]]]] = {}
    modes: dict[str, list[tuple[int, str]]] = {}
    for topic, _, msg in read_messages(path):
        parts = topic.split("/")
        if len(parts) == 3 and parts[2] == "state":
            states.setdefault(parts[1], []).append((msg["stamp_ns"], msg["pos_m"]))
        elif len(parts) == 3 and parts[2] == "setpoint":
            modes.setdefault(parts[1], []).append((msg["stamp_ns"], msg["mode"]))
    grid = sorted({t for rows in states.values() for t, _ in rows})
    radii = np.array([0.12, 0.12, 0.3])  # the default ellipsoid: the fleet sets none
    out = {}
    a, b = "cf1", "cf2"
    sa, sb = sorted(states[a]), sorted(states[b])

    def at(rows, t):
        ts = np.array([r[0] for r in rows], dtype=float) - grid[0]
        ps = np.array([r[1] for r in rows])
        if not rows[0][0] <= t <= rows[-1][0]:
            return None
        return np.array([np.interp(t - grid[0], ts, ps[:, k]) for k in range(3)])

    def flying(d, t):
        now = [m for s, m in sorted(modes[d]) if s <= t]
        return bool(now) and now[-1] in AIRBORNE_MODES

    best = (np.inf, None)
    for t in grid:
        pa, pb = at(sa, t), at(sb, t)
        if pa is None or pb is None or not (flying(a, t) or flying(b, t)):
            continue
        d = float(np.linalg.norm((pa - pb) / radii))
        if d < best[0]:
            best = (d, t)
    out[(a, b)] = best
    return out


def test_replay_reports_the_minimum_separation_as_computed_from_the_states(gust_run):
    _, _, _, path = gust_run
    s = summarize(load_log(path))
    sep = s["separation"]
    assert sep["radii_source"] == "fleet" and sep["stride"] == 1
    (row,) = sep["pairs"]
    d, t = independent_min_separation(path)[("cf1", "cf2")]
    # the same interpolation of the same numbers: equal to rounding
    assert row["min_normalized"] == pytest.approx(d, rel=1e-12)
    assert row["t_ns"] == t
    assert sep["inside"] == 0 and row["min_normalized"] > 1.0


def test_crossed_starts_fly_the_square_formation_without_any_pair_inside():
    # each drone stands under the opposite corner of the formation's first position: in fleet
    # order all four transfers would cross the centre; the slots make them straight up
    doc = {
        "name": "crossed",
        "controller": {"horizon": 5},
        "mission": {"takeoff_height_m": 1.0, "trajectory": {
            "shape": "square", "side_m": 0.8, "path_radius_m": 0.4, "altitude_m": 1.0,
            "period_s": 12.0, "laps": 1}},
        "drones": [
            {"kind": "sim", "id": f"cf{i + 1}", "initial_pos_m": p}
            for i, p in enumerate([[0.8, 0.4, 0], [0.0, 0.4, 0], [0.0, -0.4, 0], [0.8, -0.4, 0]])
        ],
    }  # fmt: skip
    fleet = parse_fleet(doc)
    plan = build_mission(fleet)
    ctrl = build_controller(fleet, plan)
    cfg = StepConfig.from_fleet(fleet)
    sim = SimFleet(plan.initial_pos_m, noise_pos_m=0.002, seed=1)
    state = LoopState.initial(plan)
    n = plan.n
    events, d_min, modes = [], np.inf, None
    for k in range(int(plan.phases.end_s / TS) + 40):
        m = sim.measure()
        states = StateBatch(m.pos_m, m.vel_mps, m.yaw_rad, np.zeros(n), np.ones(n, bool))
        start = [ModeCommand("start")] if k == 2 else ()
        r = control_step(k * TS, states, plan, state, ctrl, cfg, commands=start)
        state, modes = r.state, r.mode
        events.extend(r.events)
        cmd = Commands.every(n, r.thrust_mps2, r.roll_rad, r.pitch_rad, r.yawrate_rad_s)
        for s in range(10):
            sim.step(TS / 10, cmd if s == 0 else None)
            fly = sim.pos_m[:, 2] > 0.05
            d = normalized_distance(sim.pos_m, plan.pairs)
            watched = fly[plan.pairs.i] | fly[plan.pairs.j]
            if np.any(watched):
                d_min = min(d_min, float(d[watched].min()))
    assert modes.tolist() == [LANDED] * n
    assert not [e for e in events if e.new == HOLD]
    # 0.8 m square: the references are 6.67 apart; the drones keep that to their error
    # (measured 6.65)
    assert d_min > 6.0

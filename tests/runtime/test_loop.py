"""The control step (pure) in closed loop with a flat-model plant, and the runner over an
in-memory bus on a simulated clock (no Zenoh, no processes, no waiting)."""

from __future__ import annotations

import contextlib
import io
import json
import os
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import yaml
from pydantic_core import to_json

from station.config import load_fleet, parse_fleet
from station.control.flat import G_MPS2, inverse_map
from station.errors import ConfigError
from station.io.bus import MemoryBus
from station.io.console import Console
from station.io.mcap_read import read_messages, read_metadata
from station.messages import (
    MODES,
    Command,
    Setpoint,
    State,
    command_key,
    decode,
    encode,
    setpoint_key,
    state_key,
    worker_alive_key,
)
from station.mission.modes import (
    HOLD,
    LANDED,
    LANDING,
    STOPPED,
    TAKEOFF,
    TRACKING,
    WAITING,
    ModeCommand,
)
from station.mission.planning import build_mission
from station.mission.step import (
    LoopState,
    RunStats,
    StateBatch,
    StepConfig,
    control_step,
)
from station.runtime.runner import StationRunner
from station.runtime.workers import worker_argv
from station.topology import WorkerSpec, plan_workers

REPO = Path(__file__).resolve().parents[2]
TS = 0.1


def fleet_doc(**mission: object) -> dict:
    trajectory = {"shape": "circle", "radius_m": 0.3, "altitude_m": 0.5, "period_s": 4.0,
                  "laps": 1, "spin_s": 1.0}  # fmt: skip
    trajectory.update(mission)
    return {
        "name": "looptest",
        "controller": {"horizon": 5},
        "mission": {"takeoff_height_m": 0.5, "trajectory": trajectory},
        "drones": [
            {"kind": "sim", "id": "a", "initial_pos_m": [0.3, 0.0, 0.0]},
            {"kind": "sim", "id": "b", "initial_pos_m": [-0.3, 0.0, 0.0]},
        ],
    }


class PD:
    """Stand-in tracking controller: feed-forward plus PD on the error, through the map (4)."""

    def __init__(self, nan_for: int | None = None) -> None:
        self.nan_for = nan_for
        self.law_keys = ("pd-x", "pd-y", "pd-z")

    def step(self, pos, vel, yaw, rp, rv, ra):
        v = np.clip(ra - 4.0 * (pos - rp) - 3.0 * (vel - rv), -3.0, 3.0)
        u = inverse_map(v, yaw)
        if self.nan_for is not None:
            u[self.nan_for] = np.nan
        n = len(pos)
        return SimpleNamespace(u=u, v_mps2=v, d_v=v - ra, in_law=np.ones((n, 3), bool),
                               fallback=np.zeros(n, bool))  # fmt: skip


class FlatPlant:
    """The exact-linearized model: a double integrator per axis driven by v, on a floor."""

    def __init__(self, p0) -> None:
        self.pos = np.array(p0, dtype=float)
        self.vel = np.zeros_like(self.pos)

    def apply(self, r, dt: float) -> None:
        a = np.where((r.thrust_mps2 > 0.0)[:, None], r.v_mps2, [0.0, 0.0, -G_MPS2])
        rest = (self.pos[:, 2] <= 0.0) & (a[:, 2] <= 0.0)
        a[rest] = 0.0
        self.vel[rest] = 0.0
        self.pos += self.vel * dt + 0.5 * dt * dt * a
        self.vel += a * dt
        low = self.pos[:, 2] < 0.0
        self.pos[low, 2] = 0.0
        self.vel[low] = 0.0


def fly(fleet, controller, ticks, *, commands=None, mute=None, outside_at=None, lost=None):
    """Closed loop in simulated time; returns (results, plant, stats, truth).

    mute: {drone index: first tick without a fresh state}; lost: {index: tick}; truth[k] is
    the plant's position when step k was computed.
    """
    plan = build_mission(fleet)
    cfg = StepConfig.from_fleet(fleet)
    state = LoopState.initial(plan)
    plant = FlatPlant(plan.initial_pos_m)
    n = plan.n
    last = np.zeros(n)
    meas_pos = plant.pos.copy()
    meas_vel = plant.vel.copy()
    stats = RunStats(n)
    out = []
    truth = []
    commands = commands or {0: [ModeCommand("start")]}
    for k in range(ticks):
        t = 100.0 + k * TS
        fresh = np.ones(n, bool)
        for i, k0 in (mute or {}).items():
            fresh[i] = k < k0
        meas_pos[fresh], meas_vel[fresh] = plant.pos[fresh], plant.vel[fresh]
        last[fresh] = t
        if outside_at is not None and k == outside_at[1]:
            meas_pos[outside_at[0]] = [2.2, 0.0, 0.5]
        worker_lost = np.array([k >= (lost or {}).get(i, 1 << 30) for i in range(n)])
        states = StateBatch(meas_pos.copy(), meas_vel.copy(), np.zeros(n), t - last, fresh.copy())
        r = control_step(t, states, plan, state, controller, cfg,
                         commands=commands.get(k, ()), worker_lost=worker_lost,
                         lost_why={i: f"worker of {i} lost" for i in range(n)})  # fmt: skip
        stats.add(r)
        state = r.state
        out.append(r)
        truth.append(plant.pos.copy())
        plant.apply(r, TS)
    return out, plant, stats, truth


def modes_of(results, i):
    seq = [MODES[results[0].mode[i]]]
    for r in results[1:]:
        if MODES[r.mode[i]] != seq[-1]:
            seq.append(MODES[r.mode[i]])
    return seq


# --- the mission ------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["fleet.yaml", "square.yaml", "setpoint.yaml"])
def test_shipped_missions_start_at_the_drones_and_end_on_the_floor(name):
    fleet = load_fleet(REPO / "configs" / name)
    plan = build_mission(fleet)
    p0 = np.array([d.initial_pos_m for d in fleet.drones])
    ref = plan.reference
    # exact: the take-off's first control points are the initial positions
    np.testing.assert_allclose(ref.start_pos_m, p0, atol=1e-12)
    np.testing.assert_allclose(ref.end_pos_m[:, 2], fleet.workspace.lo_m[2], atol=1e-9)
    assert 0 < plan.phases.takeoff_end_s < plan.phases.landing_start_s < plan.phases.end_s
    assert plan.phases.end_s == ref.duration_s
    up = ref.evaluate([plan.phases.takeoff_end_s])
    np.testing.assert_allclose(up.pos_m[:, 0, 2], fleet.mission.takeoff_height_m, atol=1e-9)


def test_waypoints_and_no_landing():
    doc = fleet_doc()
    doc["mission"] = {
        "takeoff_height_m": 0.5,
        "land": False,
        "trajectory": {"shape": "waypoints", "points_by_drone_m": {
            "a": [[0.3, 0.0, 0.8], [0.8, 0.5, 0.8]], "b": [[-0.3, 0.0, 0.8], [-0.8, 0.5, 0.8]]}},
    }  # fmt: skip
    plan = build_mission(parse_fleet(doc))
    assert plan.phases.landing_start_s == np.inf
    np.testing.assert_allclose(
        plan.reference.end_pos_m, [[0.8, 0.5, 0.8], [-0.8, 0.5, 0.8]], atol=1e-8
    )  # fmt: skip  (waypoint fit: 1e-8 by construction)


def test_bad_missions_name_the_field():
    with pytest.raises(ConfigError, match=r"mission\.trajectory: .*discontinuous"):
        build_mission(parse_fleet(fleet_doc(spin_s=0.0)))
    doc = fleet_doc()
    doc["mission"]["trajectory"] = {"shape": "waypoints", "points_by_drone_m": {
        "a": [[0.3, 0.0, 0.8], [0.8, 0.5, 0.8]],
        "b": [[-0.3, 0.0, 0.8], [-0.8, 0.5, 0.8], [-0.8, 0.0, 0.8]]}}  # fmt: skip
    with pytest.raises(ConfigError, match=r"mission\.trajectory: points_by_drone_m: .*same number"):
        build_mission(parse_fleet(doc))


# --- the step in closed loop ------------------------------------------------------------------


def test_whole_mission_in_closed_loop():
    fleet = parse_fleet(fleet_doc())
    results, plant, stats, _ = fly(fleet, PD(), 150)
    for i in range(2):
        assert modes_of(results, i) == ["takeoff", "tracking", "landing", "landed"]
    # flat plant + PD with feed-forward: the error is the lag of the PD, a few mm
    assert np.all(stats.rms_err_m < 0.02)
    assert np.all(stats.inside_share == 1.0)
    np.testing.assert_allclose(plant.pos[:, 2], 0.0, atol=1e-12)
    last = results[-1]
    assert last.thrust_mps2.tolist() == [0.0, 0.0]
    np.testing.assert_array_equal(last.v_mps2, [[0.0, 0.0, -G_MPS2]] * 2)


def test_whole_mission_with_the_tracking_controller():
    from station.mission.planning import build_controller

    fleet = parse_fleet(fleet_doc())
    ctrl = build_controller(fleet, build_mission(fleet))
    results, plant, stats, _ = fly(fleet, ctrl, 150)
    assert all(modes_of(results, i)[-1] == "landed" for i in range(2))
    # the explicit MPC on the exact-linearized model tracks to the reference's sampling error
    assert np.all(stats.rms_err_m < 0.02)
    assert np.all(stats.inside_share == 1.0)


def test_a_stale_drone_is_dead_reckoned_held_and_landed_alone():
    fleet = parse_fleet(fleet_doc(laps=3))
    mute_at = 70  # in flight on the circle
    results, plant, stats, truth = fly(fleet, PD(), 160, mute={1: mute_at})
    seq_b = modes_of(results, 1)
    assert seq_b == ["takeoff", "tracking", "hold", "landing", "landed"]
    hold_k = next(k for k, r in enumerate(results) if r.mode[1] == HOLD)
    # the newest state is 0.1 s old at the muting tick: stale once older than 0.3 s
    assert hold_k == mute_at + 3
    assert "stale state: none for 0.40 s (limit 0.3 s)" in results[hold_k].events[0].reason
    landed_k = next(k for k, r in enumerate(results) if r.mode[1] == LANDED)
    # a flew on until it came round the circle upon b, landing where it held: then the
    # separation monitor held a too
    sep_k = next(k for k, r in enumerate(results) if r.mode[0] == HOLD)
    assert mute_at + 10 < sep_k < landed_k
    assert all(r.mode[0] == TRACKING for r in results[mute_at:sep_k])
    assert results[sep_k].events[0].reason.startswith("separation: b predicted at ")
    for r in results[mute_at:landed_k]:
        assert r.dead_reckoned[1] and not r.dead_reckoned[0]
    # the flat plant is the dead-reckoning model: the prediction is the truth, to rounding
    # accumulated over ~50 steps (and the floor, which both treat as a hard stop)
    for k in range(mute_at, landed_k):
        np.testing.assert_allclose(results[k].pos_m[1], truth[k][1], atol=1e-9)
    assert plant.pos[1, 2] == 0.0


def test_workspace_exit_and_lost_worker_hold_their_drone():
    fleet = parse_fleet(fleet_doc(laps=3))
    results, _, _, _ = fly(fleet, PD(), 90, outside_at=(0, 70), lost={1: 75})
    ev = [e for r in results for e in r.events if e.new == HOLD]
    assert [(e.drone, e.reason) for e in ev] == [
        (0, "outside the workspace: x = 2.20 m, not in [-2, 2]"),
        (1, "worker of 1 lost"),
    ]
    assert results[-1].mode.tolist() == [LANDING, LANDING]


def test_motors_off_and_stop():
    fleet = parse_fleet(fleet_doc())
    results, _, _, _ = fly(fleet, PD(), 40, commands={5: [ModeCommand("start", 0)],
                                                   30: [ModeCommand("stop")]})  # fmt: skip
    assert results[0].mode.tolist() == [WAITING, WAITING]
    assert results[0].thrust_mps2.tolist() == [0.0, 0.0]
    assert results[10].mode.tolist() == [TAKEOFF, WAITING]
    assert results[10].thrust_mps2[0] > 0.0 and results[10].thrust_mps2[1] == 0.0
    assert results[30].mode.tolist() == [STOPPED, STOPPED]
    assert results[30].thrust_mps2.tolist() == [0.0, 0.0]  # at once, in flight too
    np.testing.assert_array_equal(results[30].v_mps2, [[0.0, 0.0, -G_MPS2]] * 2)


def test_a_non_finite_controller_output_becomes_level_hover():
    fleet = parse_fleet(fleet_doc())
    results, _, stats, _ = fly(fleet, PD(nan_for=1), 20)
    r = results[10]
    assert r.replaced.tolist() == [False, True]
    assert (r.thrust_mps2[1], r.roll_rad[1], r.pitch_rad[1]) == (G_MPS2, 0.0, 0.0)
    assert stats.replaced_steps[1] == 20 and stats.replaced_steps[0] == 0


def test_control_step_is_pure():
    fleet = parse_fleet(fleet_doc())
    plan = build_mission(fleet)
    cfg = StepConfig.from_fleet(fleet)
    s0 = LoopState.initial(plan)
    states = StateBatch(plan.initial_pos_m.copy(), np.zeros((2, 3)), np.zeros(2), np.zeros(2),
                        np.ones(2, bool))  # fmt: skip
    copy = StateBatch(states.pos_m.copy(), states.vel_mps.copy(), states.yaw_rad.copy(),
                      states.age_s.copy(), states.new.copy())  # fmt: skip
    a = control_step(1.0, states, plan, s0, PD(), cfg, commands=[ModeCommand("start")])
    b = control_step(1.0, states, plan, s0, PD(), cfg, commands=[ModeCommand("start")])
    for f in ("pos_m", "vel_mps", "yaw_rad", "age_s"):
        np.testing.assert_array_equal(getattr(states, f), getattr(copy, f))
    assert s0.modes.mode.tolist() == [WAITING, WAITING]
    for f in ("thrust_mps2", "roll_rad", "pitch_rad", "v_mps2", "ref_pos_m", "mode"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))


# --- the runner over an in-memory bus on a simulated clock ------------------------------------


class SimClock:
    """Monotonic and wall clocks that only move when the runner sleeps."""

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


class Harness:
    """A runner, a MemoryBus, a flat plant publishing states, and what the runner sent."""

    def __init__(
        self, tmp_path: Path | None = None, *, bus: MemoryBus | None = None,
        controller: PD | None = None, **mission: object,
    ) -> None:  # fmt: skip
        from station.io.recorder import Recorder, run_metadata

        self.fleet = parse_fleet(fleet_doc(**mission))
        self.plan = build_mission(self.fleet)
        self.bus = bus or MemoryBus()
        self.clock = SimClock()
        self.out = io.StringIO()
        self.recorder = None
        if tmp_path is not None:
            self.recorder = Recorder(tmp_path / "run.mcap", run_metadata("fleet text", {"x": "k"}))
        self.setpoints: dict[str, list[Setpoint]] = {"a": [], "b": []}
        self.raw: list[bytes] = []
        self.bus.subscribe(setpoint_key("looptest", "*"), self._on_setpoint)
        self.runner = StationRunner(
            self.fleet, self.plan, controller or PD(), self.bus, recorder=self.recorder,
            workers=[WorkerSpec("sim-a", "sim", ("a",)), WorkerSpec("sim-b", "sim", ("b",))],
            console=Console(self.out, live=False), clock_ns=self.clock.monotonic,
            wall_ns=self.clock.wall, sleep=self.clock.sleep,
        )  # fmt: skip
        self.plant = FlatPlant(self.plan.initial_pos_m)
        self.seq = 0
        self.last_ns = self.clock.ns

    def _on_setpoint(self, key: str, payload: bytes) -> None:
        sp = decode(Setpoint, payload)
        self.setpoints[sp.drone].append(sp)
        self.raw.append(payload)

    def publish_states(self, only=("a", "b")) -> None:
        for i, d in enumerate(("a", "b")):
            if d not in only:
                continue
            self.seq += 1
            msg = State(seq=self.seq, stamp_ns=self.clock.wall(), drone=d,
                        pos_m=tuple(self.plant.pos[i]), vel_mps=tuple(self.plant.vel[i]),
                        yaw_rad=0.0)  # fmt: skip
            self.bus.publish(state_key("looptest", d), encode(msg))

    def advance_plant(self) -> None:
        """Apply the newest setpoints to the plant up to now, then publish fresh states."""
        dt = (self.clock.ns - self.last_ns) / 1e9
        self.last_ns = self.clock.ns
        if self.setpoints["a"] and dt > 0:
            sp = [self.setpoints[d][-1] for d in ("a", "b")]
            r = SimpleNamespace(thrust_mps2=np.array([s.thrust_mps2 for s in sp]),
                                v_mps2=np.array([s.v_mps2 for s in sp]))  # fmt: skip
            self.plant.apply(r, dt)
        self.publish_states()


def test_runner_publishes_one_setpoint_per_drone_and_drops_what_is_malformed():
    h = Harness()
    h.publish_states()
    h.bus.publish(state_key("looptest", "zz"), b"{}")  # a drone of no fleet of ours
    h.runner.tick(h.clock.ns)
    assert [len(h.setpoints[d]) for d in "ab"] == [1, 1]
    assert h.setpoints["a"][0].mode == "waiting" and h.setpoints["a"][0].thrust_mps2 == 0.0
    assert h.runner.dropped["state"] == 1
    # garbage and a body naming another drone: dropped and counted; a malformed command too
    h.bus.publish(state_key("looptest", "a"), b"\xffnot json")
    h.bus.publish(
        state_key("looptest", "b"),
        encode(
            State(seq=1, stamp_ns=1, drone="a", pos_m=(0, 0, 0), vel_mps=(0, 0, 0), yaw_rad=0.0)
        ),
    )
    h.bus.publish(command_key("looptest"), b'{"v": 1, "command": "fly"}')
    h.clock.sleep(TS)
    h.runner.tick(h.clock.ns)
    assert h.runner.dropped == {"state": 3, "command": 1}
    assert [len(h.setpoints[d]) for d in "ab"] == [2, 2]
    assert h.setpoints["b"][-1].seq == 2  # the tick number


def test_runner_commands_over_the_bus_and_lost_workers():
    h = Harness()
    token_a = h.bus.declare_token(worker_alive_key("looptest", "sim-a"))
    h.bus.declare_token(worker_alive_key("looptest", "sim-b"))
    h.publish_states()
    h.runner.tick(h.clock.ns, [ModeCommand("start", None, "test")])
    for _ in range(70):  # past take-off (3.1 s): tracking
        h.clock.sleep(TS)
        h.advance_plant()
        h.runner.tick(h.clock.ns)
    assert [h.setpoints[d][-1].mode for d in "ab"] == ["tracking", "tracking"]
    token_a.undeclare()  # the worker of a died
    h.clock.sleep(TS)
    h.advance_plant()
    h.runner.tick(h.clock.ns)
    assert [h.setpoints[d][-1].mode for d in "ab"] == ["hold", "tracking"]
    assert h.runner.loop.modes.fault[0] == "worker sim-a lost"
    assert "worker sim-a lost: its drones a hold, then land" in h.out.getvalue()
    cmd = Command(seq=1, stamp_ns=h.clock.wall(), command="stop", drone="b")
    h.bus.publish(command_key("looptest"), encode(cmd))
    h.clock.sleep(TS)
    h.advance_plant()
    h.runner.tick(h.clock.ns)
    assert [h.setpoints[d][-1].mode for d in "ab"] == ["hold", "stopped"]
    assert h.setpoints["b"][-1].thrust_mps2 == 0.0


def test_runner_run_lands_at_the_duration_records_everything_and_sums_up(tmp_path):
    h = Harness(tmp_path)
    h.clock.on_sleep = h.advance_plant
    h.publish_states()
    h.runner.wait_for_states(1.0)
    summary = h.runner.run(duration_s=5.0, handle_signals=False)
    h.recorder.close()
    assert summary.ok and summary.final_modes == ["landed", "landed"]
    assert summary.overruns == 0  # simulated time: the work takes none
    text = summary.text()
    assert "station up: fleet looptest, 2 drones" in text and "landed 2" in text
    out = h.out.getvalue()
    assert "a, b: tracking -> landing (land command (duration))" in out
    topics: dict[str, int] = {}
    setpoints = []
    first: dict[str, int] = {}
    for topic, log_ns, msg in read_messages(tmp_path / "run.mcap"):
        topics[topic] = topics.get(topic, 0) + 1
        first.setdefault(topic, log_ns)
        if topic == "/a/setpoint" or topic == "/b/setpoint":
            setpoints.append(msg)
    for leaf in ("state", "pose", "reference", "setpoint", "mode"):
        assert topics[f"/a/{leaf}"] > 0 and topics[f"/b/{leaf}"] > 0
    assert topics["/station/tick"] == summary.ticks
    # the states the first tick used (taken while waiting for the drones) are in the log
    assert first["/a/state"] <= first["/a/setpoint"] and first["/b/state"] <= first["/b/setpoint"]
    # recorded verbatim: exactly what went on the bus, in order
    assert setpoints == [json.loads(p) for p in h.raw]
    assert read_metadata(tmp_path / "run.mcap")["laws"] == {"x": "k"}


def test_runner_ctrl_c_lands_then_stops():
    h = Harness(laps=5)
    ticks = {"n": 0}

    def on_sleep():
        h.advance_plant()
        ticks["n"] += 1
        if ticks["n"] in (60, 65):
            h.runner.interrupt()

    h.clock.on_sleep = on_sleep
    h.publish_states()
    summary = h.runner.run(handle_signals=False)
    out = h.out.getvalue()
    assert "Ctrl-C: landing everyone" in out and "Ctrl-C again: motors off" in out
    assert [s.mode for s in h.setpoints["a"][58:68]].count("landing") >= 4
    assert summary.final_modes == ["stopped", "stopped"] and not summary.ok


def test_runner_wait_for_states_names_the_missing_drone_and_its_worker():
    from station.errors import StationError

    h = Harness()
    h.bus.declare_token(worker_alive_key("looptest", "sim-a"))
    h.publish_states(only=("a",))
    with pytest.raises(StationError, match=r"no state after 2 s from 1 of 2 drones: b \(worker "
                       r"sim-b: token never seen\)"):  # fmt: skip
        h.runner.wait_for_states(2.0)


def test_worker_plan(tmp_path):
    doc = fleet_doc()
    doc["drones"] += [{"kind": "sim", "id": f"s{i}", "initial_pos_m": [1.0, -1.5 + 0.3 * i, 0.0]}
                      for i in range(4)]  # fmt: skip
    doc["drones"].append({"kind": "crazyflie", "id": "cf", "radio_uri": "radio://1/80/2M/E7E7E7E701",
                          "initial_pos_m": [-1.0, 1.0, 0.0]})  # fmt: skip
    fleet = parse_fleet(doc)
    plan = plan_workers(fleet)
    assert [(w.name, w.kind, w.drone_ids) for w in plan] == [
        ("sim-a", "sim", ("a", "b")), ("sim-s0", "sim", ("s0", "s1")),
        ("sim-s2", "sim", ("s2",)), ("sim-s3", "sim", ("s3",)), ("radio1", "radio", ("cf",)),
    ]  # fmt: skip
    assert [w.name for w in plan_workers(fleet, 1)] == ["sim", "radio1"]
    path = tmp_path / "f.yaml"
    path.write_text(yaml.safe_dump(doc))
    argv = worker_argv(plan[0], str(path))
    assert argv[1:] == ["-m", "drones.simproc", "--fleet", str(path), "--drones", "a,b",
                        "--worker", "sim-a", "--nice", "5"]  # fmt: skip


# --- recording ----------------------------------------------------------------------------------


def test_record_payloads_are_the_recorder_builders_json():
    """The per-tick rows format the same JSON as the recorder's dict builders."""
    from station.io import recorder as rec
    from station.runtime.recording import PoseRows, SentSetpoints, StepRows

    stamp = 1_700_000_000_123_456_789
    pos, yaw = (0.1, -2.5e-7, 1.0000000000000002), 2.9
    # the same numbers: each the shortest text that reads back to the same double
    ((_, pose, _, _, _),) = PoseRows(["/a/pose"], [stamp], [pos], [yaw], 3).records()
    assert json.loads(pose) == rec.pose_record(stamp, pos, yaw)
    p, v, a = (1.0, 2.0, 3.0), (0.1, 0.2, 0.3), (-1e-300, 0.0, 9.81)
    x = (*pos, 0.25, -0.5, 0.0, yaw, 0.01, 0.0, -0.02)
    sent = SentSetpoints(4, stamp, "ab", ["a", "b"], np.ones((2, 7)), ["tracking"] * 2, {})
    refs = np.array([[*p, *v, *a], [np.nan, 0.0, 0.0, *v, *a]])
    topics = (["/a/reference", "/b/reference"], ["/a/setpoint", "/b/setpoint"],
              ["/a/input", "/b/input"])  # fmt: skip
    rows = StepRows(topics, refs, np.array([x, x]), [False, True], sent, stamp, [5, 6], 3)
    out = rows.records()
    # the builders' keys in the builders' order: the same bytes as their dicts serialized
    assert out[0][1] == to_json(rec.reference_record(stamp, p, v, a))
    assert out[2][1] == to_json(rec.input_record(stamp, x[:3], x[3:6], yaw, False, 5, x[7:]))
    assert out[5][1] == to_json(rec.input_record(stamp, x[:3], x[3:6], yaw, True, 6, x[7:]))
    assert json.loads(out[5][1])["dead_reckoned"] is True
    # non-finite: the recorder's dicts, which it stores with null
    assert isinstance(out[3][1], dict)


def test_json_objects_cuts_one_serialization_into_each_objects_json():
    """``_json_objects`` gives each dict's own JSON, also when a value holds the cut (then
    one call per dict), and for nested dicts."""
    from station.runtime.recording import _json_objects

    objs = [{"stamp_ns": k, "pos_m": [0.1 * k, -2.5e-7, 1e300], "name": f"d{k}",
             "inner": {"stamp_ns": k, "x": [k]}, "ok": k % 2 == 0} for k in range(5)]  # fmt: skip
    assert _json_objects(objs) == [to_json(o) for o in objs]
    tricky = [*objs[:2], {**objs[2], "name": 'a,{"stamp_ns":1'}, *objs[3:]]
    assert _json_objects(tricky) == [to_json(o) for o in tricky]
    assert json.loads(_json_objects(tricky)[2])["name"] == 'a,{"stamp_ns":1'
    assert _json_objects([]) == []


_DYING_STATION = """
import os, signal, sys
from station.messages import Setpoint, encode
from station.runtime.recording import RecorderProcess

rp = RecorderProcess(sys.argv[1], {"fleet": {"text": "name: x"}, "laws": {"x": "k1"}})
sp = encode(Setpoint(seq=1, stamp_ns=5, drone="a", thrust_mps2=9.81, roll_rad=0.0,
                     pitch_rad=0.0, yawrate_rad_s=0.0, v_mps2=(0.0, 0.0, 0.0), mode="tracking"))
rp.write_batch([("/a/setpoint", sp, 10, "Setpoint", 5)] * 3)
rp.write_batch([("/a/mode", {"stamp_ns": 5, "mode": "hold", "reason": "r"}, 11, "Mode", None),
                ("/a/bogus", b"{}", 12, "NoSuchSchema", None)])
assert rp.drain(10.0)  # the records are in the pipe to the recording process
print(rp.pid, flush=True)
sys.stdin.readline()  # the test kills us here, with SIGKILL: no goodbye on the pipe
"""


def test_recorder_process_round_trip_and_finishes_the_file_when_its_station_dies(tmp_path):
    """A station killed by SIGKILL: its recording child still finishes the file."""
    from mcap.reader import make_reader

    out = tmp_path / "a.mcap"
    station = subprocess.Popen(
        [sys.executable, "-c", _DYING_STATION, str(out)], cwd=REPO,
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        child_pid = int(station.stdout.readline())  # the batches are in the recorder's pipe
        station.kill()
        station.wait(10.0)
        assert _wait_until(lambda: not _alive(child_pid), 30.0)  # it finished and exited
    finally:
        if station.poll() is None:
            station.kill()
            station.wait(10.0)
        station.stdin.close()
        station.stdout.close()
    with open(out, "rb") as f:
        assert make_reader(f).get_summary() is not None  # finished: summary and footer
    sp = {"v": 1, "seq": 1, "stamp_ns": 5, "sender": "", "drone": "a", "thrust_mps2": 9.81,
          "roll_rad": 0.0, "pitch_rad": 0.0, "yawrate_rad_s": 0.0, "v_mps2": [0.0, 0.0, 0.0],
          "mode": "tracking"}  # fmt: skip
    got = [(t, m) for t, _, m in read_messages(out)]
    assert got[:3] == [("/a/setpoint", sp)] * 3
    assert got[3] == ("/a/mode", {"stamp_ns": 5, "mode": "hold", "reason": "r"})
    assert len(got) == 4  # the record with an unknown schema cost itself only
    assert read_metadata(out) == {"fleet": {"text": "name: x"}, "laws": {"x": "k1"}}


def _wait_until(done: Callable[[], bool], timeout_s: float) -> bool:
    """Poll ``done`` (every 20 ms) until it holds or ``timeout_s`` passes."""
    deadline = time.monotonic() + timeout_s
    while not done():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.02)
    return True


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie (exited, not yet reaped by its dead parent's init) counts as gone
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] != "Z"
    except OSError:
        return False


def test_recorder_process_refuses_a_path_it_cannot_write(tmp_path):
    from station.errors import StationError
    from station.runtime.recording import RecorderProcess

    with pytest.raises(StationError, match="cannot record to .*nope"):
        RecorderProcess(tmp_path / "nope" / "a.mcap", {})


def test_a_disk_that_refuses_the_log_at_the_start_refuses_the_run():
    """/dev/full: every write fails with ENOSPC, as on a full disk."""
    from station.errors import StationError
    from station.runtime.recording import RecorderProcess

    with pytest.raises(StationError, match="cannot record to /dev/full: .*No space left"):
        RecorderProcess("/dev/full", {"fleet": {"text": "name: x"}})


@pytest.fixture
def small_disk(tmp_path):
    """A 256 KiB tmpfs: a disk that fills during a run (needs root, as CI has)."""
    mnt = tmp_path / "disk"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(mnt)],
                       capture_output=True, text=True)  # fmt: skip
    if r.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here: {r.stderr.strip()}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=True)


def test_a_disk_that_fills_stops_the_recording_not_the_run(small_disk):
    from station.runtime.recording import RecorderProcess

    rp = RecorderProcess(small_disk / "run.mcap", {"fleet": {"text": "name: x"}})
    try:
        for k in range(2000):  # ~20 kB per batch, incompressible: 256 KiB fill at once
            payload = {"stamp_ns": 1, "mode": "hold", "reason": os.urandom(1000).hex()}
            rp.write_batch([("/a/mode", payload, k, "Mode", None)] * 10)
            if _wait_until(lambda: bool(rp.problems()), 0.01):
                break
        assert _wait_until(lambda: bool(rp.problems()) and "disk" in rp.problems()[0], 10.0)
        assert "the disk refused the log" in rp.problems()[0]
        rp.write_batch([("/a/mode", payload, 0, "Mode", None)])  # ignored, never blocks
    finally:
        rp.close(timeout_s=10.0)


def test_a_disk_refusal_found_by_the_background_flush_is_reported(small_disk):
    """Writes that fit in one chunk, then none: only the recorder's background flush meets
    the full disk. Every later write and the close say so (the recording child stops on
    that OSError, with the disk's reason)."""
    from station.io.recorder import Recorder

    r = Recorder(small_disk / "run.mcap", flush_interval_s=0.05)  # header on the disk
    with open(small_disk / "filler", "wb", buffering=0) as f, contextlib.suppress(OSError):
        while f.write(b"\0" * 4096):  # then the disk fills up
            pass
    reason = os.urandom(20_000).hex()  # ~20 kB compressed, more than the pages left
    r.write("/a/mode", {"stamp_ns": 0, "mode": "hold", "reason": reason}, 0, "Mode")  # buffered
    assert r._failed is None
    assert _wait_until(lambda: r._failed is not None, 10.0)  # the flusher met the full disk
    with pytest.raises(OSError, match="No space left"):
        r.write("/a/mode", {"stamp_ns": 0, "mode": "hold", "reason": ""}, 0, "Mode")
    with pytest.raises(OSError, match="No space left"):
        r.close()
    r.close()  # once is enough


def test_step_rows_written_by_the_recording_child_match_the_in_process_records(tmp_path):
    """``RecorderProcess`` (and the echo) take a step as ``StepRows`` and format the per-drone
    records themselves; the log must hold byte for byte what the tick's own formatting writes
    (a ``Recorder`` sink), non-finite rows included; a sink without rows gets them expanded."""
    from mcap.reader import make_reader

    from station.io.recorder import Recorder
    from station.runtime.recording import FanOut, RecorderProcess, TickRecorder

    n = 5
    ids = [f"d{k}" for k in range(n)]
    rng = np.random.default_rng(3)
    r = SimpleNamespace(
        ref_pos_m=rng.normal(size=(n, 3)), ref_vel_mps=rng.normal(size=(n, 3)),
        ref_acc_mps2=rng.normal(size=(n, 3)), pos_m=rng.normal(size=(n, 3)),
        vel_mps=rng.normal(size=(n, 3)), yaw_rad=rng.normal(size=n),
        dist_mps2=rng.normal(size=(n, 3)), dead_reckoned=np.array([0, 1, 0, 0, 1], bool),
        events=[], separation=None)  # fmt: skip
    r.ref_pos_m[1, 2] = np.nan  # falls back to the dict (null in the log)
    r.vel_mps[3, 0] = np.inf
    sent = [f'{{"seq":{k}}}'.encode() for k in range(n)]
    stamps = [1_000 + k for k in range(n)]

    class Collect:
        path = ""

        def __init__(self) -> None:
            self.batches: list = []

        def write_batch(self, records) -> None:
            self.batches.append(records)

        def problems(self) -> list[str]:
            return []

    meta = {"fleet": {"text": "name: x"}}
    with Recorder(tmp_path / "direct.mcap", meta) as direct:
        tr = TickRecorder(direct, ids)
        tr.step(r, sent, 777, stamps, 999)
        tr.poses([0, 2, 3], np.array(stamps), r.pos_m, r.yaw_rad, 999)
        tr.flush()
    collect = Collect()
    with RecorderProcess(tmp_path / "child.mcap", meta) as child:
        tr = TickRecorder(FanOut([child, collect]), ids)
        assert tr._rows  # the fan-out takes rows: the tick formats nothing
        tr.step(r, sent, 777, stamps, 999)
        tr.poses([0, 2, 3], np.array(stamps), r.pos_m, r.yaw_rad, 999)
        tr.flush()

    def messages_of(path):
        with open(path, "rb") as f:
            return [(c.topic, m.data, m.log_time, m.publish_time)
                    for _, c, m in make_reader(f).iter_messages(log_time_order=False)]  # fmt: skip

    written = messages_of(tmp_path / "direct.mcap")
    assert len(written) == 3 * n + 3  # and the poses of the 3 drones with a new state
    assert messages_of(tmp_path / "child.mcap") == written
    (batch,) = collect.batches  # the sink without rows got the records themselves
    assert [(t, p, lt, lt)  # the log's publish time is its log time (the SDK's writer)
            for t, p, lt, _, _ in batch if isinstance(p, bytes)] == \
        [w for w in written if b"null" not in w[1]]  # fmt: skip
    assert sum(isinstance(p, dict) for _, p, *_ in batch) == 2  # the two non-finite rows
    assert {t for t, *_ in written} >= {"/d1/reference", "/d3/input", "/d4/setpoint", "/d2/pose"}


def test_runner_wait_for_states_wants_them_to_keep_coming():
    """One state per drone says the worker is up, not that its stream flows: the wait
    returns only after STEADY_S of fresh states, and names the drones whose states stop."""
    from station.errors import StationError
    from station.runtime.runner import STEADY_S

    h = Harness()
    h.clock.on_sleep = h.publish_states  # a state per drone per poll
    start = h.clock.ns
    h.runner.wait_for_states(5.0)
    assert (h.clock.ns - start) / 1e9 >= STEADY_S
    h = Harness()
    h.clock.on_sleep = lambda: h.publish_states(only=("a",))  # b sent one, then nothing
    h.publish_states()
    why = r"states not steady after 2 s: 1 of 2 drones' newest state older than 0.3 s"
    with pytest.raises(StationError, match=why + r" \(controller.stale_state_s\): b"):
        h.runner.wait_for_states(2.0)

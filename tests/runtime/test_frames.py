"""Frames: a multi-drone worker's states as one StateFrame, its setpoints as one SetpointBatch.

In memory first (the station's intake and sender against a SimWorker on a MemoryBus), then
``station up`` with real processes: every state the simulator sent is in the log, and
``station replay --check`` passes on it.
"""

from __future__ import annotations

import io
import json
import re
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from drones.simproc import SimWorker
from station.analysis.logs import load_log
from station.config import load_fleet, parse_fleet
from station.io.bus import MemoryBus
from station.io.clock import PHASE_MARGIN_NS
from station.io.console import Console
from station.io.mcap_read import read_messages
from station.io.recorder import Recorder, run_metadata
from station.messages import (
    MAX_FRAME_DRONES,
    Setpoint,
    SetpointBatch,
    StateFrame,
    decode,
    encode,
    pack_rows,
    setpoint_key,
    station_alive_key,
    worker_alive_key,
    worker_setpoints_key,
    worker_states_key,
)
from station.mission.planning import build_mission
from station.runtime.runner import StationRunner
from station.topology import WorkerSpec
from tests.runtime.test_loop import PD, SimClock, fleet_doc

FLEET = "looptest"


def frame(worker: str, drones: tuple[str, ...], seq: int, stamp_ns: int, z: float = 0.0,
          sender: str = "5e") -> bytes:  # fmt: skip
    rows = np.zeros((len(drones), 7))
    rows[:, 2] = z
    return encode(StateFrame(seq=seq, stamp_ns=stamp_ns, sender=sender, worker=worker,
                             drones=drones, data=pack_rows(rows)))  # fmt: skip


class Harness:
    """A runner on a MemoryBus with one simulator worker ``sim`` serving a and b."""

    def __init__(self, tmp_path: Path | None = None, workers: list[WorkerSpec] | None = None,
                 decimation: int = 1, real_wall: bool = False) -> None:  # fmt: skip
        doc = fleet_doc()
        doc["recording"] = {"state_decimation": decimation}
        self.fleet = parse_fleet(doc)
        self.bus = MemoryBus()
        self.clock = SimClock()
        self.recorder = None
        if tmp_path is not None:
            self.recorder = Recorder(tmp_path / "run.mcap", run_metadata("fleet", {"x": "k"}))
        self.singles: list[Setpoint] = []
        self.batches: list[SetpointBatch] = []
        self.bus.subscribe(setpoint_key(FLEET, "*"),
                           lambda k, p: self.singles.append(decode(Setpoint, p)))  # fmt: skip
        self.bus.subscribe(worker_setpoints_key(FLEET, "*"),
                           lambda k, p: self.batches.append(decode(SetpointBatch, p)))  # fmt: skip
        self.runner = StationRunner(
            self.fleet, build_mission(self.fleet), PD(), self.bus, recorder=self.recorder,
            workers=workers if workers is not None else [WorkerSpec("sim", "sim", ("a", "b"))],
            console=Console(io.StringIO(), live=False), clock_ns=self.clock.monotonic,
            wall_ns=time.time_ns if real_wall else self.clock.wall, sleep=self.clock.sleep,
        )  # fmt: skip

    @property
    def drops(self) -> dict[str, int]:
        return self.runner.dropped


def test_frames_feed_the_station_and_its_setpoints_come_back_as_one_batch():
    h = Harness(real_wall=True)  # the SimWorker stamps its frames with the wall clock
    sim = SimWorker(FLEET, "sim", h.fleet.drones, h.bus, state_rate_hz=100)
    sim.follower.on_token(station_alive_key(FLEET, h.runner.station_id), True)
    h.runner.tick(h.clock.ns)  # no frame yet: per-drone setpoints, as to any worker
    assert [s.drone for s in h.singles] == ["a", "b"] and h.batches == []
    sim.publish_states()
    h.runner.tick(h.clock.ns)
    assert len(h.singles) == 2  # none more: a worker that sends frames gets batches
    (b,) = h.batches
    assert b.worker == "sim" and b.drones == ("a", "b") and b.seq == 2
    assert b.sender == h.runner.station_id
    np.testing.assert_array_equal(h.runner.intake.states.pos_m, sim.sim.measure().pos_m)
    rows = b.rows()
    assert b.mode_names() == ["waiting", "waiting"] and np.all(rows[:, 0] == 0.0)
    # and the worker takes it (through the station follower and the seq guard)
    assert sim.accept_batch(encode(b), 0)
    assert len(sim.pending()) == 2
    assert not sim.accept_batch(encode(b), 0)  # the same batch again: a replay
    assert sim.dropped == 1


def test_the_log_holds_the_setpoints_each_batch_carried(tmp_path):
    h = Harness(tmp_path, real_wall=True)
    sim = SimWorker(FLEET, "sim", h.fleet.drones, h.bus, state_rate_hz=100)
    h.runner.command("start")
    for _ in range(15):  # into takeoff: thrust, attitude and v non-zero
        sim.publish_states()
        h.runner.tick(h.clock.ns)
        h.clock.sleep(0.1)
    h.runner.records.flush()
    h.recorder.close()
    logged = {(m["drone"], m["seq"]): m for t, _, m in read_messages(tmp_path / "run.mcap")
              if t.endswith("/setpoint")}  # fmt: skip
    assert len(h.batches) == 15 and h.batches[-1].mode_names() == ["takeoff", "takeoff"]
    for b in h.batches:
        for k, d in enumerate(b.drones):
            sp = decode(Setpoint, json.dumps(logged[(d, b.seq)]).encode())
            row = b.rows()[k]
            assert (sp.sender, sp.stamp_ns, sp.mode) == (b.sender, b.stamp_ns, b.mode_names()[k])
            assert [sp.thrust_mps2, sp.roll_rad, sp.pitch_rad, sp.yawrate_rad_s, *sp.v_mps2] == (
                row.tolist()
            )  # the same floats: repr and float64 bytes both round-trip exactly


def test_the_tick_takes_the_newest_of_many_frames_and_records_every_one(tmp_path):
    h = Harness(tmp_path)
    for k in range(1, 51):  # 50 frames between two ticks: 0.5 s at 100 Hz
        h.bus.publish(worker_states_key(FLEET, "sim"),
                      frame("sim", ("a", "b"), k, h.clock.wall(), z=0.01 * k))  # fmt: skip
    h.runner.tick(h.clock.ns)
    st = h.runner.intake.states
    np.testing.assert_array_equal(st.pos_m[:, 2], [0.5, 0.5])  # the 50th: newest wins
    assert st.frames_received == 50 and h.drops == {}
    h.runner.records.flush()
    h.recorder.close()
    frames = [m for t, _, m in read_messages(tmp_path / "run.mcap") if t == "/@frames/sim"]
    assert [f["seq"] for f in frames] == list(range(1, 51))  # every one, in order
    log = load_log(tmp_path / "run.mcap")
    assert log.drones["a"].state_seq.tolist() == list(range(1, 51))
    np.testing.assert_array_equal(log.drones["b"].state_pos_m[:, 2], 0.01 * np.arange(1, 51))


@pytest.mark.parametrize("decimation", [1, 3, 7])
def test_state_decimation_keeps_one_in_n_per_worker_and_per_drone(tmp_path, decimation):
    h = Harness(tmp_path, decimation=decimation)
    from station.messages import State, state_key

    for k in range(1, 31):
        h.bus.publish(worker_states_key(FLEET, "sim"), frame("sim", ("a", "b"), k, h.clock.wall()))
    h.runner.tick(h.clock.ns)
    for k in range(1, 31):  # per-drone states of b, from another sender
        h.bus.publish(state_key(FLEET, "b"), encode(State(
            seq=k, stamp_ns=h.clock.wall(), drone="b", pos_m=(0, 0, 0), vel_mps=(0, 0, 0),
            yaw_rad=0.0, sender="77")))  # fmt: skip
    h.clock.sleep(0.1)
    h.runner.tick(h.clock.ns)
    h.runner.records.flush()
    h.recorder.close()
    msgs = list(read_messages(tmp_path / "run.mcap"))
    kept = [m["seq"] for t, _, m in msgs if t == "/@frames/sim"]
    assert kept == list(range(1, 31, decimation))
    assert [m["seq"] for t, _, m in msgs if t == "/b/state"] == list(range(1, 31, decimation))


def test_malformed_foreign_replayed_and_stale_frames_are_dropped_and_counted():
    h = Harness(workers=[WorkerSpec("sim-a", "sim", ("a",)), WorkerSpec("sim-b", "sim", ("b",))])
    key_a = worker_states_key(FLEET, "sim-a")
    now = h.clock.wall()
    h.bus.publish(key_a, frame("sim-a", ("a",), 5, now, z=0.3))  # the good one
    bad = [
        (key_a, b"\xffnot json"),
        (key_a, b"{}"),
        (key_a, frame("sim-b", ("b",), 1, now)),  # another worker's frame on sim-a's key
        (key_a, frame("sim-a", ("a", "b"), 6, now)),  # a drone it does not serve
        (key_a, frame("sim-a", ("a", "zz"), 7, now)),  # and a drone of no fleet
        (key_a, frame("sim-a", ("a",), 5, now, z=9.0)),  # replayed seq
        (key_a, frame("sim-a", ("a",), 8, now - 10**10, z=9.0)),  # stamped 10 s ago
        (key_a, frame("sim-a", ("a",), 9, now + 10**10, z=9.0)),  # 10 s in the future
    ]
    for key, payload in bad:
        h.bus.publish(key, payload)
    # frames of other stations' drones (a shard hears the other shards' workers): ignored
    h.bus.publish(worker_states_key(FLEET, "sim-c"), frame("sim-c", ("zz", "yy"), 1, now))
    h.runner.tick(h.clock.ns)
    assert h.drops == {"frame": len(bad)}
    assert h.runner.intake.states.pos_m[0, 2] == 0.3  # no bad frame reached the step
    assert np.isnan(h.runner.intake.states.pos_m[1, 2])  # b: never heard from
    # a restarted worker (a new sender) starts its own count
    h.bus.publish(key_a, frame("sim-a", ("a",), 1, now, z=0.4, sender="99"))
    h.clock.sleep(0.1)
    h.runner.tick(h.clock.ns)
    assert h.runner.intake.states.pos_m[0, 2] == 0.4 and h.drops == {"frame": len(bad)}
    assert [(b.worker, b.drones) for b in h.batches[-1:]] == [("sim-a", ("a",))]


def test_batches_a_worker_must_refuse():
    h = Harness(real_wall=True)
    sim = SimWorker(FLEET, "sim", h.fleet.drones, h.bus, state_rate_hz=100)
    station = "ab"
    sim.follower.on_token(station_alive_key(FLEET, station), True)

    def batch(seq: int, worker: str = "sim", drones=("a", "b"), sender: str = station) -> bytes:
        rows = np.tile([9.81, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0], (len(drones), 1))
        return encode(SetpointBatch(seq=seq, stamp_ns=1, sender=sender, worker=worker,
                                    drones=drones, data=pack_rows(rows),
                                    modes="2" * len(drones)))  # fmt: skip

    assert sim.accept_batch(batch(1), 0)
    refused = [b"junk", batch(2, worker="sim-x"), batch(3, drones=("a", "zz")),
               batch(4, sender="cd"), batch(1)]  # fmt: skip
    for payload in refused:
        assert not sim.accept_batch(payload, 0)
    assert sim.dropped == len(refused) and sim.follower.refused == 1
    # what a drone gets from a batch is what it gets from the same per-drone setpoint
    sp = Setpoint(seq=1, stamp_ns=1, sender=station, drone="a", thrust_mps2=9.81, roll_rad=0.0,
                  pitch_rad=0.0, yawrate_rad_s=0.0, v_mps2=(0, 0, 0), mode="tracking")  # fmt: skip
    assert sim.accept(setpoint_key(FLEET, "a"), encode(sp), 0)
    cmds = sorted((i, c) for _, i, c in sim.pending())
    assert cmds[0][1] == cmds[1][1]  # a from the batch, a from its own setpoint


def test_a_bridges_frames_feed_the_station_but_its_drones_setpoints_go_to_their_radio():
    """The motion-capture bridge sends frames and reads no batch: its drones' setpoints go
    to their radio worker, per drone until that worker's token says it reads its batch key
    (a radio worker of several drones: ``topology.reads_batches``), then as one batch."""
    h = Harness(workers=[WorkerSpec("mocap", "mocap", ("a", "b")),
                         WorkerSpec("radio0", "radio", ("a", "b"))])  # fmt: skip
    mocap = worker_states_key(FLEET, "mocap")
    h.bus.publish(mocap, frame("mocap", ("a", "b"), 1, h.clock.wall(), z=0.2))
    # the radio worker may not feed its bridged drones' states: only the bridge does
    h.bus.publish(worker_states_key(FLEET, "radio0"), frame("radio0", ("a",), 1, h.clock.wall(),
                                                           z=9.0))  # fmt: skip
    h.runner.tick(h.clock.ns)
    np.testing.assert_array_equal(h.runner.intake.states.pos_m[:, 2], [0.2, 0.2])
    assert h.drops == {"frame": 1}
    assert h.runner.intake.states.routes == {}  # the bridge's frames route nothing
    assert [s.drone for s in h.singles] == ["a", "b"] and h.batches == []
    token = h.bus.declare_token(worker_alive_key(FLEET, "radio0"))
    h.clock.sleep(0.1)
    h.bus.publish(mocap, frame("mocap", ("a", "b"), 2, h.clock.wall(), z=0.3))
    h.runner.tick(h.clock.ns)
    assert len(h.singles) == 2  # none more
    (b,) = h.batches
    assert (b.worker, b.drones, b.seq) == ("radio0", ("a", "b"), 2)
    token.undeclare()


def test_the_station_sends_a_real_radio_worker_of_two_drones_one_batch_per_tick():
    """The runner and a RadioWorker (fake links) on one bus: per-drone setpoints before the
    worker is up, then, its token seen, one batch per tick, which each link flies."""
    import threading

    from drones.radio import RadioDrone, RadioWorker
    from tests.drones.test_radio import FakeConnection, wait_for

    h = Harness(real_wall=True, workers=[WorkerSpec("mocap", "mocap", ("a", "b")),
                                         WorkerSpec("radio0", "radio", ("a", "b"))])  # fmt: skip
    h.runner.tick(h.clock.ns)
    assert [s.drone for s in h.singles] == ["a", "b"] and h.batches == []
    drones = [RadioDrone(d, f"radio://0/80/2M/E7E7E7E70{k}", 0.032, 42000, mocap_bridge=True)
              for k, d in enumerate(("a", "b"))]  # fmt: skip
    worker = RadioWorker(FLEET, "radio0", drones, h.bus, connection_factory=FakeConnection)
    stop = threading.Event()
    thread = threading.Thread(target=worker.run, args=(stop,), daemon=True)
    thread.start()
    try:
        assert wait_for(lambda: {"a", "b"} <= worker.links.keys())
        assert wait_for(lambda: "radio0" in h.runner.intake.states.routes)
        for _ in range(3):
            h.clock.sleep(0.1)
            h.runner.tick(h.clock.ns)
        assert len(h.singles) == 2  # none since the worker's token
        assert [(b.worker, b.drones, b.seq) for b in h.batches] == [
            ("radio0", ("a", "b"), seq) for seq in (2, 3, 4)]  # fmt: skip
        links = [worker.links[d] for d in ("a", "b")]
        assert wait_for(lambda: all(k.last_setpoint is not None and k.last_setpoint.seq == 4
                                    for k in links))  # fmt: skip
        assert all(k.dropped == 0 and k.phase == "station" for k in links)
        assert worker.batch_drops == 0 and worker.foreign == 0
    finally:
        stop.set()
        thread.join(5.0)
    assert not thread.is_alive()


def test_a_radio_worker_of_one_drone_keeps_the_per_drone_setpoints():
    h = Harness(workers=[WorkerSpec("mocap", "mocap", ("a", "b")),
                         WorkerSpec("radio0", "radio", ("a",)),
                         WorkerSpec("radio1", "radio", ("b",))])  # fmt: skip
    tokens = [h.bus.declare_token(worker_alive_key(FLEET, w)) for w in ("radio0", "radio1")]
    h.bus.publish(worker_states_key(FLEET, "mocap"), frame("mocap", ("a", "b"), 1, h.clock.wall()))
    h.runner.tick(h.clock.ns)
    h.clock.sleep(0.1)
    h.runner.tick(h.clock.ns)
    assert [s.drone for s in h.singles] == ["a", "b", "a", "b"] and h.batches == []
    assert h.runner.intake.states.routes == {}
    for t in tokens:
        t.undeclare()


def test_a_large_fleet_is_chunked_into_frames_of_at_most_max_frame_drones():
    from station.config import SimDrone

    n = MAX_FRAME_DRONES + 7
    drones = [SimDrone(kind="sim", id=f"d{i}", initial_pos_m=(0.5 * i, 0.0, 0.0))
              for i in range(n)]  # fmt: skip
    bus = MemoryBus()
    got: list[StateFrame] = []
    bus.subscribe(worker_states_key(FLEET, "*"), lambda k, p: got.append(decode(StateFrame, p)))
    SimWorker(FLEET, "sim", drones, bus, state_rate_hz=100).publish_states()
    assert [len(f.drones) for f in got] == [MAX_FRAME_DRONES, 7]
    assert [d for f in got for d in f.drones] == [d.id for d in drones]


# --- real processes ---------------------------------------------------------------------------


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


SIX = """\
name: frames
zenoh:
  mode: router
  listen: ["tcp/127.0.0.1:{port}"]
controller:
  horizon: 10
mission:
  takeoff_height_m: 0.4
  trajectory:
    shape: setpoint
    targets_m: {{{targets}}}
    hold_s: 0.5
recording:
  state_decimation: {decimation}
drones:
{drones}
sim:
  state_rate_hz: 100
"""


def fly(tmp: Path, decimation: int) -> tuple[Path, int]:
    """``station up`` of six sim drones in one process; the log and the frames dropped."""
    from station.runtime.up import UpOptions, up

    drones = "\n".join(
        f"  - {{kind: sim, id: d{i}, initial_pos_m: [{0.6 * i - 1.5}, 0, 0], noise_pos_m: 0.002}}"
        for i in range(6)
    )
    path = tmp / "fleet.yaml"
    targets = ", ".join(f"d{i}: [{0.6 * i - 1.4}, 0.1, 0.4]" for i in range(6))
    path.write_text(SIX.format(port=free_port(), drones=drones, decimation=decimation,
                               targets=targets))  # fmt: skip
    out = io.StringIO()
    # one simulator process for the six drones: one frame per period
    status = up(load_fleet(path), UpOptions(log_dir=tmp / "logs", duration_s=1.0, sim_procs=1),
                Console(out, live=False))  # fmt: skip
    assert status == 0, out.getvalue()
    (log,) = (tmp / "logs").glob("*.mcap")
    m = re.search(r"messages dropped: .*?frame (\d+)", out.getvalue())
    return log, int(m.group(1)) if m else 0


@pytest.mark.integration
@pytest.mark.parametrize("decimation", [1, 4])
def test_six_sim_drones_fly_on_frames_every_state_recorded_and_replay_checks(
    cache, tmp_path, decimation
):
    log, dropped = fly(tmp_path, decimation)
    msgs = list(read_messages(log))
    frames = [m for t, _, m in msgs if t == "/@frames/sim"]
    assert not [t for t, _, _ in msgs if t.endswith("/state")]  # no per-drone state at all
    seqs = [f["seq"] for f in frames]
    # the simulator counts its frames (seq): from the first the station heard to the last,
    # every one it sent is in the log, one in ``decimation``, but for those the station
    # refused and counted (stale on arrival: a loaded machine starving the station's thread)
    gaps = np.diff(seqs) - decimation
    assert gaps.min() >= 0 and gaps.sum() <= dropped, (gaps.sum(), dropped)
    t_s = (frames[-1]["stamp_ns"] - frames[0]["stamp_ns"]) / 1e9
    assert len(frames) >= 0.8 * 100 * t_s / decimation  # 100 Hz: the frames kept coming
    assert len(frames) > 150 / decimation  # takeoff, hold, landing: a few seconds of flight
    run = load_log(log)
    for i in range(6):
        d = run.drones[f"d{i}"]
        assert d.state_seq.size == len(frames)
        assert d.state_pos_m[:, 2].max() > 0.1  # took off (it lands 1 s after the start)
        assert d.sp_mode[-1] == "landed"
    r = subprocess.run([sys.executable, "-m", "station.cli.main", "replay", str(log), "--check",
                        "--json"], capture_output=True, text=True, timeout=300)  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    s = json.loads(r.stdout)
    assert s["check"]["ok"] and s["check"]["compared"] > 0 and s["malformed"]["total"] == 0


class SteppingClock(SimClock):
    """A SimClock whose sleeps pass every whole ms on their way, calling ``on_ms`` at each
    (and at the end of the sleep)."""

    def __init__(self) -> None:
        super().__init__()
        self.on_ms = None

    def sleep(self, s: float) -> None:
        end = self.ns + round(s * 1e9)
        while self.ns < end:
            self.ns = min(end, (self.ns // 1_000_000 + 1) * 1_000_000)
            if self.on_ms is not None:
                self.on_ms()


class TickWatch:
    """A tick hook: the newest state's age (ms) and the clock at each step; ``work_s`` of the
    stepping clock passes after it (the tick's work, frames coming meanwhile)."""

    def __init__(self, clock: SteppingClock, ages_ms: list[float], starts: list[int],
                 work_s: float = 0.0) -> None:  # fmt: skip
        self.clock, self.ages_ms, self.starts, self.work_s = clock, ages_ms, starts, work_s

    def before_step(self, r, t_s, states, wall_ns):
        self.ages_ms.append((wall_ns - int(r.intake.states.stamp_ns.max())) / 1e6)
        self.starts.append(self.clock.ns)
        return []

    def after_step(self, r, result, wall_ns):
        if self.work_s:
            self.clock.sleep(self.work_s)


@pytest.mark.parametrize("align", [True, False])
def test_the_tick_grid_moves_onto_the_frames_arrivals(align):
    """A simulator's frames at 100 Hz, 3 ms after the station's ticks: aligned, the tick
    starts ~0.5 ms after a frame (the newest state 0.5 ms old instead of 7); the period stays
    100 ms."""
    fleet = parse_fleet(fleet_doc())
    bus, clock = MemoryBus(), SteppingClock()
    t0 = clock.ns
    seq = [0]

    def on_ms() -> None:
        if (clock.ns - t0) % 10_000_000 == 3_000_000:  # frames at phase 3 ms of each 10 ms
            seq[0] += 1
            bus.publish(worker_states_key(FLEET, "sim"),
                        frame("sim", ("a", "b"), seq[0], clock.wall()))  # fmt: skip

    clock.on_ms = on_ms
    runner = StationRunner(
        fleet, build_mission(fleet), PD(), bus, workers=[WorkerSpec("sim", "sim", ("a", "b"))],
        console=Console(io.StringIO(), live=False), clock_ns=clock.monotonic,
        wall_ns=clock.wall, sleep=clock.sleep, align_ticks=align,
    )  # fmt: skip
    ages_ms: list[float] = []
    starts: list[int] = []
    runner.hooks.append(TickWatch(clock, ages_ms, starts))
    clock.sleep(0.05)  # 5 frames before the loop starts (on a tick grid at phase 0)
    runner.run(handle_signals=False, max_ticks=40)
    late = ages_ms[20:]
    if align:
        assert runner.times.shifts_ms, "the grid never moved"
        assert max(late) <= PHASE_MARGIN_NS / 1e6  # the margin after the frame's arrival
    else:
        assert not runner.times.shifts_ms and min(late) >= 7.0
    assert set(np.diff(starts[20:])) == {100_000_000}  # the period: unchanged


@pytest.mark.parametrize("work_ms", [0, 98])
def test_an_aligned_tick_waits_for_a_late_frame_instead_of_taking_the_one_before(work_ms):
    """Frames at 100 Hz, phase 3 ms; once the grid is aligned (ticks ~0.5 ms after a frame),
    the frame just before every second tick comes 3 ms late. The tick waits for it (~2.5 ms,
    recorded as its ``wait``) and takes it fresh; without the wait its state would be the
    previous frame's, 10 ms older. The deadlines keep their 100 ms grid. A tick whose work
    takes 98 ms of its 100 does not wait: the wait would make it overrun."""
    fleet = parse_fleet(fleet_doc())
    bus, clock = MemoryBus(), SteppingClock()
    t0 = clock.ns
    seq = [0]
    starts: list[int] = []
    late_at: list[int] = []  # clock times of frames held back
    held: list[int] = []  # the ticks whose frame came late

    def send() -> None:
        seq[0] += 1
        bus.publish(worker_states_key(FLEET, "sim"),
                    frame("sim", ("a", "b"), seq[0], clock.wall()))  # fmt: skip

    def on_ms() -> None:
        if late_at and clock.ns >= late_at[0]:
            late_at.pop(0)
            send()
        if (clock.ns - t0) % 10_000_000 == 3_000_000:
            nxt = starts[-1] + 100_000_000 if len(starts) > 3 else None
            if nxt is not None and 0 < nxt - clock.ns <= 2_000_000 and len(starts) % 2:
                late_at.append(clock.ns + 3_000_000)  # this one comes 3 ms late
                held.append(len(starts))
            else:
                send()

    clock.on_ms = on_ms
    out = io.StringIO()
    runner = StationRunner(
        fleet, build_mission(fleet), PD(), bus, workers=[WorkerSpec("sim", "sim", ("a", "b"))],
        console=Console(out, live=False), clock_ns=clock.monotonic,
        wall_ns=clock.wall, sleep=clock.sleep,
    )  # fmt: skip
    ages_ms: list[float] = []
    runner.hooks.append(TickWatch(clock, ages_ms, starts, work_s=work_ms / 1e3))
    clock.sleep(0.05)
    runner.run(handle_signals=False, max_ticks=40)
    assert len(starts) >= 20, out.getvalue()  # the two drones land after ~2 s
    assert len(held) >= 4, held
    waits = np.array(runner.times.wait_ms)
    if work_ms:
        assert runner.overruns == 0 and not waits.any(), (runner.overruns, waits)
        return
    assert np.all((waits[held] > 1.0) & (waits[held] <= 3.0)), waits  # ~2.5 ms
    assert max(np.array(ages_ms)[held]) <= 1.0, ages_ms  # not the frame before: 10 ms older
    others = np.ones(len(waits), dtype=bool)
    others[held] = False
    others[: held[0]] = False
    assert np.all(waits[others] == 0.0), waits  # the ticks whose frame was on time: no wait
    grid = (np.array(starts) - waits * 1e6)[held[0] :]
    # the deadlines' period: unchanged (0.1 ms: the float seconds of a sleep, rounded to ns)
    assert np.all(np.abs(np.diff(grid) - 100_000_000) < 100_000), np.diff(grid)


def test_sent_setpoints_are_the_setpoints_encoded_and_travel_to_the_recorder_as_arrays():
    import pickle

    from station.messages import MODES
    from station.runtime.recording import SentSetpoints

    rng = np.random.default_rng(5)
    ids = ["a", "b", "c"]
    rows = rng.normal(size=(3, 7))
    modes = [MODES[k] for k in (1, 3, 0)]
    own = encode(Setpoint(seq=9, stamp_ns=123, sender="5e", drone="c", thrust_mps2=0.0,
                          roll_rad=0.0, pitch_rad=0.0, yawrate_rad_s=0.0,
                          v_mps2=(0.0, 0.0, -9.81), mode=modes[2]))  # fmt: skip
    sent = SentSetpoints(9, 123, "5e", ids, rows, modes, {2: own})
    back = pickle.loads(pickle.dumps(sent))
    want = (
        [
            encode(
                Setpoint(
                    seq=9,
                    stamp_ns=123,
                    sender="5e",
                    drone=d,
                    thrust_mps2=q[0],
                    roll_rad=q[1],
                    pitch_rad=q[2],
                    yawrate_rad_s=q[3],
                    v_mps2=tuple(q[4:]),
                    mode=m,
                )
            )  # fmt: skip
            for d, q, m in zip(ids[:2], rows.tolist(), modes, strict=False)
        ]
        + [own]
    )
    assert list(sent) == want and list(back) == want  # byte for byte, as encode writes them
    assert [sent[k] for k in range(3)] == want and sent[-1] == own and len(sent) == 3


def test_a_shard_skips_the_frames_of_another_shards_worker_undecoded_for_a_second():
    from station.runtime.intake import FOREIGN_SKIP_S, Drops, StateIntake

    bus, now = MemoryBus(), [0]
    drops = Drops()
    intake = StateIntake(bus, FLEET, ("a", "b"), drops, stale_s=0.3, wall_ns=time.time_ns,
                         workers={"sim": ("a", "b")}, clock_ns=lambda: now[0])  # fmt: skip
    other = worker_states_key(FLEET, "sim-z")
    bus.publish(other, frame("sim-z", ("z1", "z2"), 1, time.time_ns()))  # none of ours
    assert drops.total() == 0
    bus.publish(other, b"not even json")  # skipped, not decoded: nothing counted
    assert drops.total() == 0
    now[0] += round(FOREIGN_SKIP_S * 1e9) + 1  # a second later it is looked at again
    bus.publish(other, b"not even json")
    assert drops.total() == 1
    # our own worker's frames are never skipped
    bus.publish(worker_states_key(FLEET, "sim"), frame("sim", ("a", "b"), 1, time.time_ns()))
    intake.take(now[0])
    assert intake.frame_fresh.tolist() == [0, 1]

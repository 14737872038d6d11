"""The simulated-drone process: its loop over an in-memory bus, then as a real process."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from drones.simproc import SimWorker, select_sim_drones
from station.config import load_fleet, parse_fleet
from station.control.flat import G_MPS2
from station.errors import ConfigError
from station.io.bus import MemoryBus, ZenohBus
from station.messages import (
    Setpoint,
    SetpointBatch,
    State,
    StateFrame,
    Status,
    decode,
    encode,
    setpoint_key,
    state_key,
    station_alive_key,
    status_key,
    worker_alive_key,
    worker_states_key,
)

REPO = Path(__file__).resolve().parents[2]
MS = 1_000_000


def fleet_doc(port: int, **sim_drone: object) -> dict:
    drone = {"kind": "sim", "noise_pos_m": 0.0}
    drone.update(sim_drone)
    return {
        "name": "simtest",
        "zenoh": {"mode": "router", "listen": [f"tcp/127.0.0.1:{port}"], "lease_ms": 1000},
        "mission": {
            "trajectory": {
                "shape": "setpoint",
                "targets_m": {"a": [0.0, 0.0, 1.0], "b": [1.0, 0.0, 1.0]},
            }
        },
        "sim": {"state_rate_hz": 100, "physics_substeps": 10},
        "drones": [
            {**drone, "id": "a", "initial_pos_m": [0.0, 0.0, 0.0]},
            {**drone, "id": "b", "initial_pos_m": [1.0, 0.0, 0.0]},
        ],
    }


def setpoint(drone: str, seq: int, thrust: float, mode: str = "tracking", **kw: float) -> bytes:
    return encode(
        Setpoint(
            seq=seq,
            stamp_ns=time.time_ns(),
            sender=STATION,
            drone=drone,
            thrust_mps2=thrust,
            roll_rad=kw.get("roll", 0.0),
            pitch_rad=kw.get("pitch", 0.0),
            yawrate_rad_s=0.0,
            v_mps2=(0.0, 0.0, thrust - G_MPS2),
            mode=mode,
        )
    )


# --- the loop's parts, in memory ------------------------------------------------------------


STATION = "5a"  # the session id of the station the tests' setpoints come from


def worker(**sim_drone: object) -> SimWorker:
    fleet = parse_fleet(fleet_doc(7447, **sim_drone))
    w = SimWorker("simtest", "sim", fleet.drones, MemoryBus(), state_rate_hz=100)
    w.follower.on_token(station_alive_key("simtest", STATION), True)  # that station is alive
    return w


def test_setpoints_reach_the_sim_through_the_pwm_model_unlock_first():
    w = worker()
    assert w.sim.locked.all()  # never had a setpoint
    assert w.accept(setpoint_key("simtest", "a"), setpoint("a", 1, 1.2 * G_MPS2), 0)
    assert w.accept(setpoint_key("simtest", "b"), setpoint("b", 1, 12.0, mode="landed"), 0)
    deliveries = w.due_commands(0)
    assert len(deliveries) == 2  # the unlock, then the setpoints
    assert deliveries[0].fresh.tolist() == [True, True]
    assert deliveries[0].thrust_mps2.tolist() == [0.0, 0.0]
    sent = deliveries[1]
    # 1.2 g through the 42000-PWM model: 50400 PWM, exactly 1.2 g again
    assert sent.thrust_mps2[0] == pytest.approx(1.2 * G_MPS2, abs=G_MPS2 / 42000)
    assert sent.thrust_mps2[1] == 0.0  # landed: motors off
    for c in deliveries:
        w.sim.deliver(c)
    assert not w.sim.locked.any()


def test_malformed_and_foreign_setpoints_are_dropped_and_counted():
    w = worker()
    key = setpoint_key("simtest", "a")
    assert not w.accept(key, b"{not json", 0)
    assert not w.accept(key, setpoint("b", 1, 9.0), 0)  # body names another drone
    assert not w.accept("swarm/simtest/setpoint", setpoint("a", 1, 9.0), 0)  # bad key
    assert not w.accept(setpoint_key("simtest", "zz"), b"whatever", 0)  # not ours: ignored
    assert w.dropped == 3
    assert w.due_commands(0) == []


def test_setpoint_latency_delays_delivery():
    w = worker(latency_s=0.05)
    w.accept(setpoint_key("simtest", "a"), setpoint("a", 1, 11.0), 0)
    assert w.due_commands(49 * MS) == []
    assert len(w.due_commands(50 * MS)) == 2


def test_setpoints_queue_in_arrival_order_and_the_newest_due_wins():
    w = worker()
    w.accept(setpoint_key("simtest", "a"), setpoint("a", 1, 9.0), 0)
    w.accept(setpoint_key("simtest", "a"), setpoint("a", 2, 10.0), 0)
    w.accept(setpoint_key("simtest", "b"), setpoint("b", 1, 11.0), 0)
    assert [(i, round(c[0], 1)) for _, i, c in w.pending()] == [(0, 9.0), (0, 10.0), (1, 11.0)]
    deliveries = w.due_commands(0)
    sent = deliveries[-1]
    assert sent.fresh.tolist() == [True, True] and w.pending() == []
    assert sent.thrust_mps2.tolist() == pytest.approx([10.0, 11.0], abs=G_MPS2 / 42000)


def test_a_batch_reaches_each_drone_after_its_own_latency():
    w = worker()
    w.latency_ns[1] = 50 * MS  # b's link is slower
    rows = np.tile([11.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0], (2, 1))
    b = SetpointBatch.of_rows(rows, seq=1, stamp_ns=time.time_ns(), sender=STATION,
                              worker="sim", drones=("a", "b"), modes="22")  # fmt: skip
    assert w.accept_batch(encode(b), 0)
    assert w.due_commands(0)[-1].fresh.tolist() == [True, False]
    assert [i for _, i, _ in w.pending()] == [1]  # b's part of the batch waits
    assert w.due_commands(49 * MS) == []
    assert w.due_commands(50 * MS)[-1].fresh.tolist() == [False, True]
    assert w.pending() == []


def test_a_change_of_watchdog_or_failsafe_phase_is_seen():
    w = worker()
    before = w.status_shown()
    assert before[0] == ("cut", "idle")  # boot-locked, never flown
    w.sim.locked[1] = False
    w.policies[0].phase = "landing"
    now = w.status_shown()
    assert now[1] == ("ok", "idle") and now[0] == ("cut", "landing")
    assert before.changed(now) == [0, 1]
    before.update(now, [1])
    assert before.changed(now) == [0]


def test_a_drones_first_setpoint_sends_no_status_every_other_change_does():
    from drones.simproc import StatusShown, status_changes

    def shown_as(watchdog: list[int], phases: list[str]) -> StatusShown:
        return StatusShown(np.array(watchdog, dtype=np.int8), phases)

    n = 6
    shown = shown_as([2] * n, ["idle"] * n)  # boot-locked, never fed
    assert status_changes(shown, shown_as([0] * n, ["station"] * n), cap=50) == []
    assert shown[0] == ("ok", "station")  # taken as shown: the heartbeats show it
    now = shown_as([0, 1, 0, 2, 0, 0], ["station", "station", "riding", "station", "landing",
                                        "landed"])  # fmt: skip
    assert status_changes(shown, now, cap=50) == [1, 2, 3, 4, 5]
    assert status_changes(shown, now, cap=2) == [1, 2]  # the rest in the next periods
    shown.update(now, [1, 2, 3, 4, 5])
    back = shown_as([0] * n, ["station"] * 4 + now.phases[4:])  # level, riding, cut: over
    assert status_changes(shown, back, cap=50) == [1, 2, 3]  # the way back goes out too
    # a drone fed while another is still on the ground, never fed: only the fed one is quiet
    late = shown_as([2, 0], ["idle", "idle"])
    assert status_changes(late, shown_as([2, 0], ["idle", "station"]), cap=50) == []
    assert status_changes(late, shown_as([1, 0], ["riding", "station"]), cap=50) == [0]


def test_selecting_drones():
    fleet = parse_fleet(fleet_doc(7447))
    assert [d.id for d in select_sim_drones(fleet, ["b"])] == ["b"]
    with pytest.raises(ConfigError, match="nope"):
        select_sim_drones(fleet, ["nope"])


# --- the real process over Zenoh on loopback ------------------------------------------------


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Watch:
    """Latest State and Status per drone and the liveliness events, with waits."""

    def __init__(self, bus: ZenohBus) -> None:
        self.cond = threading.Condition()
        self.states: dict[str, State] = {}
        self.status: dict[str, Status] = {}
        self.watchdog_seen: dict[str, list[str]] = {"a": [], "b": []}
        self.failsafe_seen: dict[str, list[str]] = {"a": [], "b": []}
        self.alive: dict[str, bool] = {}
        bus.subscribe(state_key("simtest", "*"), self._on_state)
        bus.subscribe(worker_states_key("simtest", "*"), self._on_frame)
        bus.subscribe(status_key("simtest", "*"), self._on_status)
        bus.watch_liveliness(worker_alive_key("simtest", "*"), self._on_alive)

    def _on_state(self, key: str, payload: bytes) -> None:
        msg = decode(State, payload)
        with self.cond:
            self.states[msg.drone] = msg
            self.cond.notify_all()

    def _on_frame(self, key: str, payload: bytes) -> None:
        f = decode(StateFrame, payload)
        with self.cond:
            for d, row in zip(f.drones, f.rows().tolist(), strict=True):
                self.states[d] = State(seq=f.seq, stamp_ns=f.stamp_ns, drone=d,
                                       pos_m=tuple(row[:3]), vel_mps=tuple(row[3:6]),
                                       yaw_rad=row[6])  # fmt: skip
            self.cond.notify_all()

    def _on_status(self, key: str, payload: bytes) -> None:
        msg = decode(Status, payload)
        wd = msg.detail.split("watchdog=")[1].split()[0]
        with self.cond:
            self.status[msg.drone] = msg
            seen = self.watchdog_seen[msg.drone]
            if not seen or seen[-1] != wd:
                seen.append(wd)
            fs = msg.detail.split("failsafe=")[1].split()[0]
            seen = self.failsafe_seen[msg.drone]
            if not seen or seen[-1] != fs:
                seen.append(fs)
            self.cond.notify_all()

    def _on_alive(self, key: str, alive: bool) -> None:
        with self.cond:
            self.alive[key.rsplit("/", 1)[1]] = alive
            self.cond.notify_all()

    def wait(self, predicate, timeout_s: float, what: str) -> None:
        with self.cond:
            if not self.cond.wait_for(predicate, timeout_s):
                raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


class Sender:
    """A station: its liveliness token, and one drone's setpoint at 20 Hz until stopped."""

    def __init__(self, bus: ZenohBus, drone: str, thrust: float) -> None:
        self.bus, self.drone, self.thrust = bus, drone, thrust
        self.token = bus.declare_token(station_alive_key("simtest", STATION))
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        seq = 0
        while not self.stop.wait(0.05):
            seq += 1
            self.bus.publish(
                setpoint_key("simtest", self.drone), setpoint(self.drone, seq, self.thrust)
            )

    def close(self) -> None:
        self.stop.set()
        self.thread.join(2.0)
        self.token.undeclare()


@pytest.fixture
def router_and_process(tmp_path):
    port = free_port()
    path = tmp_path / "fleet.yaml"
    path.write_text(yaml.safe_dump(fleet_doc(port)))
    fleet = load_fleet(path)
    log = open(tmp_path / "simproc.log", "wb")  # a file, not a pipe: a full pipe would block it
    with ZenohBus(fleet.zenoh) as bus:
        watch = Watch(bus)
        proc = subprocess.Popen(
            [sys.executable, "-m", "drones.simproc", "--fleet", str(path)],
            cwd=REPO,
            stdout=log,
            stderr=subprocess.STDOUT,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )
        try:
            yield bus, watch, proc
        finally:
            if proc.poll() is None:
                proc.kill()
            proc.wait(10.0)
            log.close()


@pytest.mark.integration
def test_simproc_flies_lands_on_silence_and_its_token_dies_with_it(router_and_process):
    bus, watch, proc = router_and_process
    watch.wait(lambda: watch.alive.get("sim") is True, 20.0, "the worker's token")
    watch.wait(lambda: {"a", "b"} <= watch.states.keys(), 5.0, "states of both drones")
    assert watch.states["a"].pos_m[2] == 0.0

    bus.publish(setpoint_key("simtest", "a"), b"\x00garbage")  # dropped, never fatal
    sender = Sender(bus, "a", 1.1 * G_MPS2)  # above hover: lifts off
    try:
        watch.wait(lambda: watch.states["a"].pos_m[2] > 0.1, 5.0, "drone a to lift off")
        watch.wait(lambda: watch.watchdog_seen["a"][-1:] == ["ok"], 2.0, "watchdog ok")
        assert watch.states["b"].pos_m[2] == 0.0  # no setpoints: stays on the ground
    finally:
        sender.close()
    # the station went silent: after 0.5 s the worker lands the drone itself, motors off at
    # touchdown; the firmware watchdog never fires (no level-out, no cut)
    watch.wait(lambda: "landing" in watch.failsafe_seen["a"], 2.0, "the worker's landing")
    watch.wait(lambda: watch.failsafe_seen["a"][-1] == "landed", 20.0, "touchdown")
    # the Status says landed as the motors go off (a few mm up): on the floor just after
    watch.wait(lambda: watch.states["a"].pos_m[2] == 0.0, 2.0, "drone a on the floor")
    seen = watch.watchdog_seen["a"]  # "cut" before the first setpoint: the boot thrust lock
    assert seen[seen.index("ok") :] == ["ok"]
    assert "dropped=1" in watch.status["a"].detail
    assert proc.poll() is None  # the garbage did not kill it

    proc.kill()  # a crash: Zenoh withdraws the token when the TCP link closes
    t_kill = time.monotonic()
    watch.wait(lambda: watch.alive.get("sim") is False, 1.0, "the token to go")
    assert time.monotonic() - t_kill < 1.0


@pytest.mark.integration
def test_simproc_closes_cleanly_on_sigterm(router_and_process):
    bus, watch, proc = router_and_process
    watch.wait(lambda: watch.alive.get("sim") is True, 20.0, "the worker's token")
    proc.send_signal(signal.SIGTERM)
    watch.wait(lambda: watch.alive.get("sim") is False, 1.0, "the token to go")
    assert proc.wait(5.0) == 0
    watch.wait(
        lambda: watch.status.get("a") is not None and watch.status["a"].link == "closed",
        1.0,
        "the final closed status",
    )


def _run_with_slow_steps(w: SimWorker, slow_s: float, late_periods: int, frames_wanted: int):
    """Run ``w`` in a thread until ``frames_wanted`` frames, the physics step of
    ``late_periods`` periods (one in 10, or all with ``late_periods < 0``) taking ``slow_s``
    longer. Returns the simulated time of each frame."""
    frames: list[float] = []
    w.bus.subscribe(worker_states_key("simtest", "sim"), lambda k, p: frames.append(w.sim.t_s))
    step, slow = w.sim.step, [0]

    def step_slowly(dt_s: float) -> None:
        step(dt_s)
        if late_periods < 0 or (len(frames) % 10 == 5 and slow[0] < late_periods):
            slow[0] += 1
            time.sleep(slow_s)

    w.sim.step = step_slowly  # type: ignore[method-assign]
    stop = threading.Event()
    t = threading.Thread(target=w.run, args=(stop,), daemon=True)
    t.start()
    deadline = time.monotonic() + 20.0
    while len(frames) < frames_wanted and time.monotonic() < deadline:
        time.sleep(0.01)
    stop.set()
    t.join(5.0)
    assert late_periods < 0 or slow[0] == late_periods
    return frames


def test_a_late_period_delays_the_next_frame_and_drops_none():
    """A period that ends late (here 1.2 periods) is followed at once by the next: its
    frame is late, no deadline goes without one (before: the next deadline was skipped).

    1.2, not 1.5: the catch-up period must end before the next deadline, and at 1.5 it had
    only ~3 ms for a 17 ms physics step and its frame, which a slower machine overran (late
    twice in a row: a skip, as it should be; 0-8 skips in 25 runs here)."""
    w = worker()
    frames = _run_with_slow_steps(w, 0.012, 8, 100)
    assert w.overruns >= 8
    assert all(b > a for a, b in zip(frames, frames[1:], strict=False))  # time moves on
    # 8 if a late period dropped the next deadline (a few allowed for a machine that stalls
    # the test's thread for over a period on its own)
    assert w.skipped <= 3, w.skipped


def test_an_overloaded_simulator_skips_deadlines_and_still_sleeps():
    """Every period 1.5 periods late: one catch-up, then a skip to the next deadline ahead
    (never back-to-back periods flat out), each skipped deadline counted."""
    w = worker()
    status: list[bytes] = []
    w.bus.subscribe(status_key("simtest", "a"), lambda k, p: status.append(p))
    _run_with_slow_steps(w, 0.015, -1, 20)
    assert w.overruns >= 15
    assert w.skipped >= 5, (w.skipped, w.ticks)  # about one per two periods
    closed = decode(Status, status[-1])  # the last Status says how many
    assert closed.link == "closed" and f"skipped={w.skipped}" in closed.detail


@pytest.mark.parametrize("frames", [True, False])
def test_every_key_the_worker_publishes_on_is_prepared_before_it_says_it_is_up(frames):
    """Its publishers are declared before its token (``Bus.prepare``): a simulator of 1,000
    drones that declared each Status key at its first message declared most of them in its
    fleet's take-off, and stalled the station's first ticks."""
    fleet = parse_fleet(fleet_doc(7447))
    bus = MemoryBus()
    w = SimWorker("simtest", "sim", fleet.drones, bus, state_rate_hz=100, frames=frames)
    at_token: list[set[str]] = []
    bus.watch_liveliness(worker_alive_key("simtest", "sim"),
                         lambda k, alive: alive and at_token.append(set(bus.prepared)))  # fmt: skip
    stop = threading.Event()
    t = threading.Thread(target=w.run, args=(stop,), daemon=True)
    t.start()
    deadline = time.monotonic() + 10.0
    status = {status_key("simtest", d) for d in ("a", "b")}
    while not status <= set(bus.published) and time.monotonic() < deadline:
        time.sleep(0.01)
    stop.set()
    t.join(5.0)
    assert status <= set(bus.published), bus.published  # both drones' Status went out
    assert at_token and set(bus.published) <= at_token[0], (bus.published, at_token)
    states = {worker_states_key("simtest", "sim")} if frames else {
        state_key("simtest", d) for d in ("a", "b")}  # fmt: skip
    assert states <= set(bus.published)


@pytest.mark.parametrize("n", [1, 3, 1000])
def test_status_goes_out_a_few_drones_per_period_every_drone_every_half_second(n):
    from drones.simproc import STATUS_PERIOD_S, status_due

    period_ns, status_ns = 10_000_000, round(STATUS_PERIOD_S * 1e9)  # a 100 Hz loop
    sent_at: dict[int, list[int]] = {i: [] for i in range(n)}
    sent, rnd, most = 0, 0, 0
    for k in range(300):  # 3 s
        t = k * period_ns
        due, sent, rnd = status_due(t, n, status_ns, sent, rnd)
        now = [i for r in due for i in r]
        most = max(most, len(now))
        for i in now:
            sent_at[i].append(t)
    for i, times in sent_at.items():  # one Status per drone per 0.5 s, evenly
        # drone i is due at (i / n + k) 0.5 s and goes out in the first period from then on
        first = -(-i * status_ns // n // period_ns) * period_ns
        assert times[0] == first, (i, times)
        assert np.all(np.diff(times) == status_ns)
        assert len(times) == len(range(first, 300 * period_ns, status_ns))
    # never a burst: at most the drones of one period (+1 for the rounding)
    assert most <= -(-n * period_ns // status_ns) + 1


def test_a_large_simulator_sends_slow_heartbeats_and_a_status_on_every_change():
    from drones.simproc import STATUS_HEARTBEATS_PER_S, status_heartbeat_s

    assert status_heartbeat_s(4) == 0.5 and status_heartbeat_s(1000) == 5.0
    doc = fleet_doc(7447)
    doc["workspace"] = {"lo_m": [-5.0, -5.0, 0.0], "hi_m": [5.0, 5.0, 2.5]}
    doc["drones"] = [{"kind": "sim", "id": f"s{k}", "initial_pos_m": [-4.0 + 0.3 * (k % 20),
                      -4.0 + 0.3 * (k // 20), 0.0]} for k in range(400)]  # fmt: skip
    doc["mission"]["trajectory"]["targets_m"] = {
        d["id"]: [*d["initial_pos_m"][:2], 1.0] for d in doc["drones"]
    }
    fleet = parse_fleet(doc)
    bus = MemoryBus()
    seen: list[str] = []
    bus.subscribe(status_key("simtest", "*"), lambda k, p: seen.append(k))
    w = SimWorker("simtest", "sim", fleet.drones, bus, state_rate_hz=100)
    stop = threading.Event()
    t = threading.Thread(target=w.run, args=(stop,), daemon=True)
    t0 = time.monotonic()
    t.start()
    deadline = time.monotonic() + 10.0
    while len(seen) < 100 and time.monotonic() < deadline:
        time.sleep(0.01)
    w.policies[7].phase = "landing"  # a change: its Status goes out within a period or so
    mark = len(seen)
    soon = time.monotonic() + 0.5  # its next heartbeat is ~1.5 s away
    while status_key("simtest", "s7") not in seen[mark:] and time.monotonic() < soon:
        time.sleep(0.005)
    stop.set()
    t.join(5.0)
    elapsed = time.monotonic() - t0
    assert status_key("simtest", "s7") in seen[mark:]
    heartbeats = len(seen) - 1 - 400  # less the change and the final "closed" of each
    # 400 drones: one heartbeat each per 2 s, i.e. STATUS_HEARTBEATS_PER_S per second
    # (+ the first period's and a loop period's worth of rounding)
    assert heartbeats <= STATUS_HEARTBEATS_PER_S * elapsed + 10, (heartbeats, elapsed)

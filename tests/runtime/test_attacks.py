"""The attacks and faults of issue #9 on real ``station up`` processes (loopback Zenoh, the
access rules on): each ends with the fleet flying on or landing under control, and the summary
and exit status telling the truth.

Who attacks, and with what: an outsider has no credentials (it cannot open a session); an
insider script has the operator's (it may send commands, nothing else reaches the fleet); a
buggy worker has a worker's (its lies about its own drone are dropped and counted). The same
faults on an in-memory bus: ``tests/runtime/test_faults.py``.

Every wait is on an event with a timeout; a fixed SIGSTOP length is the fault itself.
"""

from __future__ import annotations

import os
import re
import signal
import time
from pathlib import Path

import pytest
from test_integration import (
    DRONES,
    Observer,
    Proc,
    Run,
    law_cache,
    operator,
    run,
    station_argv,
    summary_of,
)

from station.config import load_fleet
from station.io.bus import BusError, ZenohBus
from station.io.security import worker_security
from station.messages import (
    Command,
    Setpoint,
    SetpointBatch,
    State,
    StateFrame,
    command_key,
    decode,
    encode,
    new_sender_id,
    pack_rows,
    setpoint_key,
    state_key,
    station_alive_key,
    worker_alive_key,
    worker_states_key,
)

pytestmark = pytest.mark.integration

__all__ = ["law_cache", "run"]  # the fixtures of test_integration.py


class Watch(Observer):
    """An ``Observer`` that also keeps who sent each setpoint and the last thrust per drone."""

    def __init__(self, fleet_path: Path, creds: Path) -> None:
        self.senders: set[str] = set()
        self.thrust: dict[str, list[tuple[str, float]]] = {d: [] for d in DRONES}
        self.state_sender: dict[str, tuple[str, int]] = {}
        self.frame_sender: dict[str, tuple[str, int]] = {}  # per worker: its frames' sender, seq
        super().__init__(fleet_path, creds)

    def _on_frame(self, key: str, payload: bytes) -> None:
        f = decode(StateFrame, payload)
        with self.cond:
            self.frame_sender[f.worker] = (f.sender, f.seq)
        super()._on_frame(key, payload)

    def _on_batch(self, key: str, payload: bytes) -> None:
        b = decode(SetpointBatch, payload)
        with self.cond:
            self.senders.add(b.sender)
            for d, mode, row in zip(b.drones, b.mode_names(), b.rows().tolist(), strict=True):
                self.thrust[d].append((mode, row[0]))
        super()._on_batch(key, payload)

    def _on_state(self, key: str, payload: bytes) -> None:
        try:
            s = decode(State, payload)
        except Exception:
            return
        with self.cond:
            self.state_sender[s.drone] = (s.sender, s.seq)
        super()._on_state(key, payload)

    def _on_setpoint(self, key: str, payload: bytes) -> None:
        sp = decode(Setpoint, payload)
        with self.cond:
            self.senders.add(sp.sender)
            self.thrust[sp.drone].append((sp.mode, sp.thrust_mps2))
        super()._on_setpoint(key, payload)


def rss_kib(pid: int) -> int:
    with open(f"/proc/{pid}/status") as f:
        return int(re.search(r"VmRSS:\s+(\d+)", f.read()).group(1))  # type: ignore[union-attr]


def figures(summary: str) -> dict[str, object]:
    """Overruns, worst tick, worst RMS and final modes as the summary prints them."""
    m = re.search(r"overruns (\d+) of (\d+) ticks .*max ([\d.]+) ms", summary)
    assert m, summary
    rms = re.search(r"worst rms error ([\d.]+) cm", summary)
    return {
        "overruns": int(m.group(1)), "ticks": int(m.group(2)), "max_tick_ms": float(m.group(3)),
        "worst_rms_cm": float(rms.group(1)) if rms else None,
        "final": re.search(r"final modes: (.*)", summary).group(1),  # type: ignore[union-attr]
    }  # fmt: skip


def dropped(summary: str) -> dict[str, int]:
    line = summary.split("dropped:")[1].splitlines()[0]
    return {k: int(v) for k, v in re.findall(r"(\w+) (\d+)", line)}


# --- Takeover and lies from outsiders and insiders --------------------------------------------


def test_outsider_cannot_connect_and_operator_setpoints_states_tokens_are_refused(run):
    st = run.start("--duration", "7")
    fleet = load_fleet(run.fleet_path)
    with pytest.raises(BusError):  # no credentials at all: no session
        ZenohBus(fleet.zenoh.client_of()).close()
    obs = Watch(run.fleet_path, run.creds)
    fake = new_sender_id()
    try:
        obs.wait_all("tracking", 30.0)
        with ZenohBus(fleet.zenoh.client_of(), operator(run.creds)) as insider:
            # an insider script gone wrong: takeover setpoints, lies, forged tokens
            tokens = [insider.declare_token(station_alive_key("itest", fake)),
                      insider.declare_token(worker_alive_key("itest", "sim-cf1"))]  # fmt: skip
            now = time.time_ns()
            for k in range(50):
                sp = Setpoint(seq=10**12 + k, stamp_ns=time.time_ns(), sender=fake, drone="cf1",
                              thrust_mps2=0.0, roll_rad=0.0, pitch_rad=0.0, yawrate_rad_s=0.0,
                              v_mps2=(0.0, 0.0, 0.0), mode="stopped")  # fmt: skip
                insider.publish(setpoint_key("itest", "cf1"), encode(sp))
                lie = State(seq=10**12 + k, stamp_ns=now, sender=fake, drone="cf2",
                            pos_m=(2.0, 2.0, 0.1), vel_mps=(0.0, 0.0, 0.0),
                            yaw_rad=0.0)  # fmt: skip
                insider.publish(state_key("itest", "cf2"), encode(lie))
            # the fleet flies on: ten more ticks, all tracking
            obs.wait(lambda: len(obs.thrust["cf1"]) > 0, 1.0, "setpoints")
            n0 = len(obs.thrust["cf1"])
            obs.wait(lambda: len(obs.thrust["cf1"]) >= n0 + 10, 3.0, "10 more ticks")
            assert all(obs.mode(d) == "tracking" for d in DRONES), obs.modes
            for t in tokens:
                t.undeclare()
        code = st.wait(40.0)
    finally:
        obs.close()
    out = st.text
    assert fake not in obs.senders  # the router never forwarded the forged setpoints
    assert "another station" not in out  # the forged station token never reached it
    assert "worker sim-cf1 is up (not expected)" not in out
    summary = summary_of(out)
    assert code == 0, out
    assert "final modes: landed 4" in summary
    assert "state" not in dropped(summary)  # the lies never reached the station either
    for d in DRONES:
        assert [m for m, _ in obs.thrust[d]].count("stopped") == 0


def test_a_buggy_worker_lies_about_its_drone_dropped_and_counted(run):
    st = run.start("--duration", "7")
    fleet = load_fleet(run.fleet_path)
    obs = Watch(run.fleet_path, run.creds)
    sec = worker_security(fleet, "sim-cf1", run.creds / "sim-cf1.credentials")
    key = state_key("itest", "cf1")
    liar = new_sender_id()
    try:
        obs.wait_all("tracking", 30.0)
        with ZenohBus(fleet.zenoh.client_of(), sec) as worker:
            now = time.time_ns()

            def lie(seq: int, stamp: int) -> bytes:
                return encode(State(seq=seq, stamp_ns=stamp, sender=liar, drone="cf1",
                                    pos_m=(1.5, 1.5, 0.05), vel_mps=(0.0, 0.0, 0.0),
                                    yaw_rad=0.0))  # fmt: skip

            crash = lie(1, now).replace(str(now).encode(), str(2**63).encode())  # > int64
            assert str(2**63).encode() in crash
            with obs.cond:  # the simulator process sends frames: replay one of its own
                real, real_seq = obs.frame_sender["sim-cf1"]
            rows = pack_rows([[1.5, 1.5, 0.05, 0.0, 0.0, 0.0, 0.0]])
            backwards = encode(StateFrame(seq=real_seq - 20, stamp_ns=time.time_ns(),
                                          sender=real, worker="sim-cf1", drones=("cf1",),
                                          data=rows))  # fmt: skip
            frame_key = worker_states_key("itest", "sim-cf1")
            lies = [(key, crash), (key, lie(2, now - 86_400 * 10**9)),
                    (key, lie(3, now + 3600 * 10**9)), (frame_key, backwards)]  # fmt: skip
            for lie_key, payload in lies:
                # one lie per tick: the station keeps the newest state (and the newest refused
                # one) per key between two ticks, so lies within one tick count once
                n0 = len(obs.thrust["cf1"])
                worker.publish(lie_key, payload)
                obs.wait(lambda n0=n0: len(obs.thrust["cf1"]) >= n0 + 2, 2.0, "two ticks")
            n0 = len(obs.thrust["cf1"])
            obs.wait(lambda: len(obs.thrust["cf1"]) >= n0 + 10, 3.0, "10 more ticks")
            assert all(obs.mode(d) == "tracking" for d in DRONES), obs.modes
        code = st.wait(40.0)
    finally:
        obs.close()
    out = st.text
    summary = summary_of(out)
    assert code == 0, out
    assert "final modes: landed 4" in summary
    f = figures(summary)
    assert f["worst_rms_cm"] is not None and f["worst_rms_cm"] < 5.0, summary
    # stamp 2**63, a day old, an hour ahead, a frame's seq backwards: each dropped, counted
    assert dropped(summary).get("state", 0) >= 3, summary
    assert dropped(summary).get("frame", 0) >= 1, summary


# --- Commands --------------------------------------------------------------------------------


def test_an_operator_command_flood_keeps_the_loop_at_10_hz(run):
    st = run.start("--duration", "9")
    fleet = load_fleet(run.fleet_path)
    obs = Watch(run.fleet_path, run.creds)
    sender = new_sender_id()
    sent = 0
    try:
        obs.wait_all("tracking", 30.0)
        rss0 = rss_kib(st.proc.pid)
        with ZenohBus(fleet.zenoh.client_of(), operator(run.creds)) as op:
            key = command_key("itest")
            t_end = time.monotonic() + 3.0  # the flood lasts 3 s (the fault being injected)
            while time.monotonic() < t_end:
                for _ in range(500):
                    sent += 1
                    cmd = Command(seq=sent, stamp_ns=time.time_ns(), sender=sender,
                                  command="start")  # fmt: skip
                    op.publish(key, encode(cmd))
            rate = sent / 3.0
        rss1 = rss_kib(st.proc.pid)
        assert all(obs.mode(d) == "tracking" for d in DRONES), obs.modes
        code = st.wait(40.0)
    finally:
        obs.close()
    out = st.text
    summary = summary_of(out)
    assert code == 0, out
    assert "final modes: landed 4" in summary
    f = figures(summary)
    print(f"command flood {rate:.0f}/s for 3 s: {f}, RSS {rss0} -> {rss1} KiB")
    assert rate > 1000
    assert rss1 - rss0 < 50_000, (rss0, rss1)  # bounded queues: no growth with the flood
    assert dropped(summary).get("command", 0) > 0  # the queue's overflow, counted
    # the loop kept its 10 Hz (both cores shared with the flood and 4 simulators)
    assert f["overruns"] <= 3, summary


# --- Two stations ----------------------------------------------------------------------------


def test_a_second_station_of_the_fleet_refuses_to_start_and_disturbs_nothing(run, tmp_path):
    st = run.start("--duration", "7")
    obs = Watch(run.fleet_path, run.creds)
    try:
        obs.wait_all("tracking", 30.0)
        second = Proc(station_argv("--fleet", str(run.fleet_path), "--no-spawn",
                                   "--log-dir", str(tmp_path / "logs2"),
                                   "--credentials-dir", str(tmp_path / "creds2")),
                      run.env)  # fmt: skip
        try:
            code2 = second.wait(60.0)
        finally:
            if second.proc.poll() is None:
                second.proc.kill()
                second.wait(10.0)
        assert code2 != 0, second.text
        assert re.search(r"another station of fleet 'itest'", second.text), second.text
        assert all(obs.mode(d) == "tracking" for d in DRONES), obs.modes
        code = st.wait(40.0)
    finally:
        obs.close()
    summary = summary_of(st.text)
    assert code == 0, st.text
    assert "final modes: landed 4" in summary
    assert len(obs.senders) == 1  # one station's setpoints only


# --- Pauses ----------------------------------------------------------------------------------


def _pause(run: Run, seconds: float) -> tuple[Proc, Watch, int]:
    st = run.start("--duration", "8")
    obs = Watch(run.fleet_path, run.creds)
    try:
        obs.wait_all("tracking", 30.0)
        obs.wait(lambda: all(obs.z.get(d, 0) > 0.4 for d in DRONES), 5.0, "altitude")
        os.kill(st.proc.pid, signal.SIGSTOP)
        try:
            time.sleep(seconds)  # the fault: the station frozen this long
        finally:
            os.kill(st.proc.pid, signal.SIGCONT)
        code = st.wait(40.0)
    finally:
        obs.close()
    return st, obs, code


def test_a_station_frozen_3_s_finds_its_drones_stopped_and_never_relifts_them(run):
    st, obs, code = _pause(run, 3.0)
    out = st.text
    summary = summary_of(out)
    assert code == 1, out  # stopped drones are not a clean landing
    assert re.search(r"the station paused 3\.\d s: the workers of cf1\.\.cf4|the station paused "
                     r"3\.\d s", out), out  # fmt: skip
    assert "final modes: stopped 4" in summary, summary
    assert re.search(r"paused 3\.\d s: 4 drone\(s\) landed by their worker", summary), summary
    for d in DRONES:  # once stopped, only motors-off setpoints: never re-lifted
        seq = obs.thrust[d]
        first = next(i for i, (m, _) in enumerate(seq) if m == "stopped")
        assert all(m == "stopped" and t == 0.0 for m, t in seq[first:]), seq[first:]
        assert obs.z[d] < 0.06  # on the floor


def test_a_station_frozen_0_1_s_is_ridden_through(run):
    st, obs, code = _pause(run, 0.1)
    out = st.text
    summary = summary_of(out)
    assert code == 0, out
    assert "final modes: landed 4" in summary
    assert "paused" not in out and "lost" not in out
    for d in DRONES:
        assert [m for _, m in obs.modes[d]] == ["takeoff", "tracking", "landing", "landed"]


def test_a_station_frozen_0_3_s_flies_on_or_lands_and_says_which(run):
    # 0.3 s is the stale limit itself: the first tick after waking sees states last taken
    # 0.3-0.4 s ago unless Zenoh delivered the buffered ones first (a race: both outcomes were
    # measured). Either the flight goes on (exit 0), or every drone whose state went stale
    # holds, then lands, the summary names the fault, exit 1. Never motors cut, never a crash.
    st, obs, code = _pause(run, 0.3)
    out = st.text
    summary = summary_of(out)
    assert "final modes: landed 4" in summary
    assert "paused" not in out and "stopped" not in summary
    # a drone that came round the circle upon a held one is held by the separation monitor
    faulted = [d for d in DRONES
               if re.search(rf"{d}\s+landed .* (stale state|separation: cf)", summary)]  # fmt: skip
    assert not faulted or any(re.search(rf"{d}\s+landed .* stale state", summary)
                              for d in DRONES), summary  # fmt: skip
    assert code == (1 if faulted else 0), out
    for d in DRONES:
        seq = [m for _, m in obs.modes[d]]
        want = ["takeoff", "tracking", "hold", "landing", "landed"] if d in faulted else [
            "takeoff", "tracking", "landing", "landed"]  # fmt: skip
        assert seq == want, (d, seq)


def test_a_station_frozen_1_5_s_has_its_drones_landed_by_their_workers(run):
    # 1.5 s: longer than the workers' ride-through (0.5 s, drones/failsafe.py) and the Zenoh
    # lease (1 s). Each worker lands its drones itself under control; on waking the station
    # marks them stopped (a pause over 0.6 s) and never re-lifts them.
    st, obs, code = _pause(run, 1.5)
    out = st.text
    summary = summary_of(out)
    assert code == 1, out  # the mission did not end as flown: the exit status says so
    assert "final modes: stopped 4" in summary, summary
    assert re.search(r"paused 1\.\d s: 4 drone\(s\) landed by their worker", summary), summary
    for d in DRONES:
        seq = obs.thrust[d]
        first = next(i for i, (m, _) in enumerate(seq) if m == "stopped")
        assert all(m == "stopped" and t == 0.0 for m, t in seq[first:]), seq[first:]
        # coming down under its worker when the station ends (from 1 m at 0.3 m/s, started
        # 0.5 s into the pause; the descent speed is tested in tests/drones/test_failsafe.py)
        assert obs.z[d] < 0.5, obs.z


# --- Recording -------------------------------------------------------------------------------


def test_a_killed_recorder_loses_the_log_not_the_flight(run):
    st = run.start("--duration", "7")
    obs = Watch(run.fleet_path, run.creds)
    try:
        obs.wait_all("tracking", 30.0)
        os.kill(run.child_pids()["recorder"], signal.SIGKILL)
        st.wait_line(r"RECORDING LOST", 5.0)
        assert all(obs.mode(d) == "tracking" for d in DRONES), obs.modes
        code = st.wait(40.0)
    finally:
        obs.close()
    out = st.text
    summary = summary_of(out)
    assert code == 1, out
    assert "final modes: landed 4" in summary
    assert "ERROR:" in summary and re.search(r"record", summary.split("ERROR:")[1]), summary
    for d in DRONES:
        assert [m for _, m in obs.modes[d]] == ["takeoff", "tracking", "landing", "landed"]

"""Two shards on one machine, as a user runs them: ``station up`` of a sharded fleet starts one
``station up --shard`` child per shard, each with its simulator processes and its own log.

Real Zenoh routers on 127.0.0.1 (free ports, scouting off), real processes, every wait on an
event with a timeout, every process stopped by PID (the orphans of a killed shard too).
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from test_integration import REPO, Proc, free_port, write_fleet
from test_integration import law_cache as law_cache  # the session's law cache fixture

from station.config import ZenohSettings
from station.io.bus import ZenohBus
from station.io.mcap_read import read_messages, read_metadata
from station.io.security import client_security
from station.messages import (
    Command,
    Setpoint,
    SetpointBatch,
    State,
    StateFrame,
    command_key,
    decode,
    encode,
    setpoint_key,
    worker_setpoints_key,
    worker_states_key,
)
from station.messages import state_key as state_key_of

pytestmark = pytest.mark.integration

SHARDS = {"a": ("cf1", "cf2"), "b": ("cf3", "cf4")}
DRONES = SHARDS["a"] + SHARDS["b"]


class ShardedRun:
    """``station up`` of a two-shard fleet; every process it started killed by PID at the end."""

    def __init__(self, tmp_path: Path, cache: Path, laps: float = 1.0) -> None:
        self.ports = {s: free_port() for s in SHARDS}
        shards = {
            s: {"drones": list(ids), "zenoh": {
                "mode": "router", "listen": [f"tcp/127.0.0.1:{self.ports[s]}"],
                "connect": [] if s == "a" else [f"tcp/127.0.0.1:{self.ports['a']}"]}}
            for s, ids in SHARDS.items()
        }  # fmt: skip
        self.fleet_path = write_fleet(tmp_path / "fleet.yaml", self.ports["a"], laps=laps,
                                      shards=shards)  # fmt: skip
        self.log_dir = tmp_path / "logs"
        self.creds = tmp_path / "creds"
        self.env = {**os.environ, "PYTHONUNBUFFERED": "1", "STATION_CACHE_DIR": str(cache)}
        self.proc: Proc | None = None

    def start(self, *args: str) -> Proc:
        argv = [sys.executable, "-m", "station.cli.main", "up", "--fleet", str(self.fleet_path),
                "--log-dir", str(self.log_dir), "--credentials-dir", str(self.creds),
                *args]  # fmt: skip
        self.proc = Proc(argv, self.env)
        return self.proc

    def shard_pid(self, shard: str) -> int:
        assert self.proc is not None
        _, m = self.proc.wait_line(rf"^shard {shard} \(.*\): pid (\d+)", 30.0)
        return int(m.group(1))

    def shard_log(self, shard: str) -> Path:
        assert self.proc is not None
        _, m = self.proc.wait_line(rf"^shard {shard} \(.*\): pid \d+, log (\S+)", 30.0)
        return Path(m.group(1)) if os.path.isabs(m.group(1)) else REPO / m.group(1)

    def children_of_shards(self) -> list[int]:
        """Simulators and recorders the shards spawned (orphans when a shard was killed)."""
        pids = []
        for shard in SHARDS:
            try:
                text = self.shard_log(shard).read_text(errors="replace")
            except (OSError, AssertionError):
                continue
            pids += [int(p) for p in re.findall(r"spawned \S+ \(.*\) pid (\d+)", text)]
            pids += [int(p) for p in re.findall(r"recording \S+ \(pid (\d+)\)", text)]
        return pids

    def client(self, shard: str, user: str = "operator") -> ZenohBus:
        settings = ZenohSettings(mode="client", listen=[],
                                 connect=[f"tcp/127.0.0.1:{self.ports[shard]}"])  # fmt: skip
        return ZenohBus(settings, client_security(self.creds / f"{user}.credentials", user))

    def cleanup(self) -> None:
        orphans = self.children_of_shards() if self.proc is not None else []
        shard_pids = []
        if self.proc is not None:
            shard_pids = [int(p) for p in re.findall(r"^shard \S+ \(.*\): pid (\d+)",
                                                     self.proc.text, re.M)]  # fmt: skip
            if self.proc.proc.poll() is None:
                self.proc.proc.kill()
            self.proc.wait(10.0)
        for pid in shard_pids + orphans:
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass


@pytest.fixture
def sharded(tmp_path, law_cache):
    runs: list[ShardedRun] = []

    def make(laps: float = 1.0) -> ShardedRun:
        runs.append(ShardedRun(tmp_path, law_cache, laps))
        return runs[-1]

    yield make
    for r in runs:
        r.cleanup()


class Watch:
    """States (z) and setpoint modes of every drone, seen by a client of one shard's router."""

    def __init__(self, bus: ZenohBus) -> None:
        self.bus = bus
        self.cond = threading.Condition()
        self.z: dict[str, float] = {}
        self.modes: dict[str, list[str]] = {d: [] for d in DRONES}
        bus.subscribe(state_key_of("itest", "*"), self._on_state)
        bus.subscribe(setpoint_key("itest", "*"), self._on_setpoint)
        # simulator processes speak frames (states) and batches (setpoints)
        bus.subscribe(worker_states_key("itest", "*"), self._on_frame)
        bus.subscribe(worker_setpoints_key("itest", "*"), self._on_batch)

    def _on_frame(self, key: str, payload: bytes) -> None:
        for s in decode(StateFrame, payload).states():
            self._state(s)

    def _on_batch(self, key: str, payload: bytes) -> None:
        for sp in decode(SetpointBatch, payload).setpoints():
            self._setpoint(sp)

    def _on_state(self, key: str, payload: bytes) -> None:
        self._state(decode(State, payload))

    def _state(self, s: State) -> None:
        with self.cond:
            self.z[s.drone] = s.pos_m[2]
            self.cond.notify_all()

    def _on_setpoint(self, key: str, payload: bytes) -> None:
        self._setpoint(decode(Setpoint, payload))

    def _setpoint(self, sp: Setpoint) -> None:
        with self.cond:
            if not self.modes[sp.drone] or self.modes[sp.drone][-1] != sp.mode:
                self.modes[sp.drone].append(sp.mode)
                self.cond.notify_all()

    def wait(self, predicate, timeout_s: float, what: str) -> None:
        with self.cond:
            if not self.cond.wait_for(predicate, timeout_s):
                raise AssertionError(f"timed out after {timeout_s} s waiting for {what}; "
                                     f"z {self.z}, modes {self.modes}")  # fmt: skip

    def mode(self, d: str) -> str | None:
        return self.modes[d][-1] if self.modes[d] else None


def command(what: str, seq: int) -> bytes:
    return encode(Command(seq=seq, stamp_ns=time.time_ns(), sender="0e", command=what))  # type: ignore[arg-type]


def mode_stamps(log: Path, mode: str) -> dict[str, int]:
    """Per drone, the tick stamp of its first change to ``mode`` in the log."""
    out: dict[str, int] = {}
    for topic, _, msg in read_messages(log):
        if topic.endswith("/mode") and msg["mode"] == mode:
            out.setdefault(topic.split("/")[1], msg["stamp_ns"])
    return out


def test_two_shards_fly_the_fleet_split_in_two_on_one_clock_and_land(sharded):
    run = sharded()
    st = run.start()
    code = st.wait(150.0)
    out = st.text
    assert code == 0, out
    logs = {s: run.log_dir / f"{m}-{s}.mcap" for s in SHARDS
            for m in [re.search(r"replay the run: station replay \S*?(itest-\S+)-\*\.mcap",
                                out).group(1)]}  # fmt: skip
    for shard, ids in SHARDS.items():
        meta = read_metadata(logs[shard])
        assert meta["shard"]["name"] == shard and meta["shard"]["drones"] == ",".join(ids)
        landed = mode_stamps(logs[shard], "landed")
        assert sorted(landed) == list(ids)  # every drone of the shard landed, only those
        console = run.shard_log(shard).read_text()
        assert "final modes: landed 2" in console and "dropped: none" in console, console
    # one clock: every drone's take-off is stamped on the same tick of the wall-clock grid
    takeoff = {**mode_stamps(logs["a"], "takeoff"), **mode_stamps(logs["b"], "takeoff")}
    assert sorted(takeoff) == sorted(DRONES)
    spread_ms = (max(takeoff.values()) - min(takeoff.values())) / 1e6
    assert spread_ms < 20.0, takeoff  # one tick (sleep jitter of ms); the next is 100 ms later
    # the two logs are one run: summarized and checked together
    rep = subprocess.run(
        [sys.executable, "-m", "station.cli.main", "replay", str(logs["a"]), str(logs["b"]),
         "--check", "--json"], cwd=REPO, env=run.env, capture_output=True, text=True,
        timeout=120,
    )  # fmt: skip
    assert rep.returncode == 0, rep.stderr
    summary = json.loads(rep.stdout)
    assert summary["drones"] == list(DRONES)
    assert [s["name"] for s in summary["shards"]] == ["a", "b"]
    assert summary["check"]["ok"] and summary["check"]["compared"] > 0
    assert summary["separation"]["inside"] == 0  # across shards too: the log has every pair


def test_a_killed_shard_lands_only_its_drones_while_the_other_flies_on(sharded):
    run = sharded(laps=4.0)  # 4 laps of 5 s: tracking long enough to kill a shard in it
    st = run.start()
    pid_a = run.shard_pid("a")
    st.wait_line(r"fleet-wide start sent", 90.0)
    with run.client("b") as bus:
        watch = Watch(bus)
        watch.wait(lambda: all(watch.mode(d) == "tracking" for d in DRONES), 30.0, "tracking")
        os.kill(pid_a, signal.SIGKILL)
        killed = time.monotonic()
        # shard a's workers hear no setpoint: ride through 0.5 s, then land at 0.3 m/s
        watch.wait(lambda: all(watch.z.get(d, 1.0) < 0.05 for d in SHARDS["a"]), 10.0,
                   "shard a's drones on the ground")  # fmt: skip
        down_s = time.monotonic() - killed
        with watch.cond:
            assert all(watch.mode(d) == "tracking" for d in SHARDS["b"]), watch.modes
            assert all(watch.z[d] > 0.4 for d in SHARDS["b"]), watch.z  # at 0.5 m, flying on
        assert down_s > 0.5  # not before the workers' ride-through
        # a fleet-wide land over the surviving shard's router reaches it
        bus.publish(command_key("itest"), command("land", 1))
        watch.wait(lambda: all(watch.mode(d) == "landed" for d in SHARDS["b"]), 15.0,
                   "shard b landed")  # fmt: skip
    assert st.wait(40.0) == 1  # the killed shard's exit status makes the run's
    console_b = run.shard_log("b").read_text()
    assert "land command (zenoh, sender 0e)" in console_b and "final modes: landed 2" in console_b


def test_fleet_wide_start_and_land_from_an_operator_reach_both_shards(sharded):
    run = sharded(laps=4.0)
    st = run.start("--wait-start")
    st.wait_line(r"every shard flies its drones' loop", 90.0)
    with run.client("a") as bus, run.client("b", "monitor") as other:
        watch = Watch(other)  # what shard b's router sees
        watch.wait(lambda: all(watch.mode(d) == "waiting" for d in DRONES), 10.0, "waiting")
        bus.publish(command_key("itest"), command("start", 1))  # on shard a's router
        watch.wait(lambda: all(watch.mode(d) == "tracking" for d in DRONES), 20.0, "tracking")
        bus.publish(command_key("itest"), command("land", 2))
        watch.wait(lambda: all(watch.mode(d) == "landed" for d in DRONES), 20.0, "landed")
    assert st.wait(30.0) == 0, st.text
    for shard in SHARDS:
        text = run.shard_log(shard).read_text()
        assert "waiting -> takeoff (start command (zenoh, sender 0e))" in text, text
        assert "land command (zenoh, sender 0e)" in text, text


def test_a_second_copy_of_a_shard_refuses_to_start(sharded):
    run = sharded(laps=4.0)
    st = run.start("--wait-start")
    st.wait_line(r"every shard flies its drones' loop", 90.0)
    # the same shard again, on another port (as from another machine): its token is held
    doc = run.fleet_path.read_text().replace(f"127.0.0.1:{run.ports['b']}",
                                             f"127.0.0.1:{free_port()}")  # fmt: skip
    copy = run.fleet_path.with_name("copy.yaml")
    copy.write_text(doc)
    argv = [sys.executable, "-m", "station.cli.main", "up", "--fleet", str(copy), "--shard", "b",
            "--log-dir", str(run.log_dir / "copy"), "--run-credentials", str(run.creds),
            "--no-spawn"]  # fmt: skip
    second = subprocess.run(argv, cwd=REPO, env=run.env, capture_output=True, text=True,
                            timeout=120)  # fmt: skip
    assert second.returncode == 1, second.stdout + second.stderr
    assert "is another copy of shard b running" in second.stderr, second.stderr
    # the fleet is undisturbed; SIGTERM to station up (as Ctrl-C) is one fleet-wide land
    st.proc.send_signal(signal.SIGTERM)
    assert st.wait(30.0) == 0, st.text
    assert "signal: fleet-wide land" in st.text
    for shard in SHARDS:
        text = run.shard_log(shard).read_text()
        assert "waiting -> landed (land command (zenoh" in text and "dropped: none" in text, text

"""``station up`` as a user runs it: real Zenoh sessions on 127.0.0.1 (multicast and gossip
scouting off, free ports), real simulated-drone processes, the MCAP file read back.

Every wait is on an event with a timeout; every process started here is stopped by PID.
The missions are short (0.5 m take-off, one 5 s lap of a 0.3 m circle, Np = 5 laws) so that
the file runs in about two minutes on two cores.
"""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import yaml
from mcap.reader import make_reader

from station.config import load_fleet
from station.io.bus import ZenohBus
from station.io.mcap_read import read_messages, read_metadata
from station.io.security import SessionSecurity, client_security, worker_security
from station.messages import (
    Command,
    Setpoint,
    SetpointBatch,
    State,
    StateFrame,
    Status,
    command_key,
    decode,
    encode,
    setpoint_key,
    state_key,
    status_key,
    worker_setpoints_key,
    worker_states_key,
)

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[2]
DRONES = ("cf1", "cf2", "cf3", "cf4")
START = ([0.3, 0.0, 0.0], [0.0, 0.3, 0.0], [-0.3, 0.0, 0.0], [0.0, -0.3, 0.0])


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def write_fleet(path: Path, port: int, laps: float = 1.0, **top: object) -> Path:
    doc = {
        "name": "itest",
        "zenoh": {"mode": "router", "listen": [f"tcp/127.0.0.1:{port}"], "lease_ms": 1000},
        "controller": {"horizon": 5},
        "mission": {
            "takeoff_height_m": 0.5,
            "trajectory": {
                "shape": "circle",
                "radius_m": 0.3,
                "altitude_m": 0.5,
                "period_s": 5.0,
                "laps": laps,
                "spin_s": 1.0,
            },
        },  # fmt: skip
        "sim": {"state_rate_hz": 50, "physics_substeps": 10},
        "drones": [
            {"kind": "sim", "id": d, "initial_pos_m": p, "noise_pos_m": 0.002}
            for d, p in zip(DRONES, START, strict=True)
        ],
    }
    doc.update(top)
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def station_argv(*args: str) -> list[str]:
    """``station up ARGS`` as a user runs it (the console script is ``station.cli.main:main``)."""
    return [sys.executable, "-m", "station.cli.main", "up", *args]


@pytest.fixture(scope="session")
def law_cache(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("law-cache")


class Proc:
    """A process whose output lines are collected by a thread and waited for."""

    def __init__(self, argv: list[str], env: dict[str, str], stdin: bool = False) -> None:
        self.lines: list[tuple[float, str]] = []
        self.cond = threading.Condition()
        self.proc = subprocess.Popen(
            argv, cwd=REPO, env=env, text=True, stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT, stdin=subprocess.PIPE if stdin else subprocess.DEVNULL,
        )  # fmt: skip
        self.reader = threading.Thread(target=self._read, daemon=True)
        self.reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            with self.cond:
                self.lines.append((time.monotonic(), line.rstrip("\n")))
                self.cond.notify_all()
        with self.cond:
            self.cond.notify_all()

    @property
    def text(self) -> str:
        with self.cond:
            return "\n".join(line for _, line in self.lines)

    def wait_line(self, pattern: str, timeout_s: float) -> tuple[float, re.Match[str]]:
        rx = re.compile(pattern)

        def found():
            for t, line in self.lines:
                m = rx.search(line)
                if m:
                    return t, m
            return None

        with self.cond:
            ok = self.cond.wait_for(lambda: found() or self.proc.poll() is not None, timeout_s)
            hit = found()
        if not ok or hit is None:
            raise AssertionError(f"no line matching {pattern!r} within {timeout_s} s; "
                                 f"output:\n{self.text}")  # fmt: skip
        return hit

    def wait(self, timeout_s: float) -> int:
        code = self.proc.wait(timeout_s)
        self.close()
        return code

    def close(self) -> None:
        self.reader.join(5.0)
        for f in (self.proc.stdin, self.proc.stdout):
            if f is not None:
                f.close()

    def send(self, line: str) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()


class Run:
    """One ``station up`` with its spawned workers, killed by PID at the end."""

    def __init__(self, tmp_path: Path, cache: Path) -> None:
        self.tmp = tmp_path
        self.port = free_port()
        self.fleet_path = write_fleet(tmp_path / "fleet.yaml", self.port)
        self.log_dir = tmp_path / "logs"
        self.env = {**os.environ, "PYTHONUNBUFFERED": "1", "STATION_CACHE_DIR": str(cache)}
        self.creds = tmp_path / "creds"  # this run's credentials (0700 dir, 0600 files)
        self.station: Proc | None = None
        self.others: list[subprocess.Popen] = []

    def start(self, *args: str, stdin: bool = False) -> Proc:
        argv = station_argv("--fleet", str(self.fleet_path), "--log-dir", str(self.log_dir),
                            "--credentials-dir", str(self.creds), *args)  # fmt: skip
        self.station = Proc(argv, self.env, stdin=stdin)
        self.station.wait_line(r"^station: fleet itest", 60.0)  # the router is listening
        return self.station

    def child_pids(self) -> dict[str, int]:
        assert self.station is not None
        text = self.station.text
        pids = {m.group(1): int(m.group(2)) for m in
                re.finditer(r"spawned (\S+) \(.*\) pid (\d+)", text)}  # fmt: skip
        m = re.search(r"recording (\S+) \(pid (\d+)\)", text)
        if m:
            pids["recorder"] = int(m.group(2))
        return pids

    def simproc(self, drone: str) -> subprocess.Popen:
        log = open(self.tmp / f"simproc-{drone}.log", "wb")  # noqa: SIM115 (closed with the run)
        p = subprocess.Popen(
            [sys.executable, "-m", "drones.simproc", "--fleet", str(self.fleet_path),
             "--drones", drone, "--worker", f"sim-{drone}",
             "--credentials", str(self.creds / f"sim-{drone}.credentials")],
            cwd=REPO, env=self.env, stdout=log, stderr=subprocess.STDOUT,
        )  # fmt: skip
        log.close()
        self.others.append(p)
        return p

    def cleanup(self) -> None:
        pids = self.child_pids() if self.station is not None else {}
        if self.station is not None:
            if self.station.proc.poll() is None:
                self.station.proc.kill()
            self.station.wait(10.0)
        for pid in pids.values():
            try:  # the station stops its children; these are the orphans of a killed one
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        for p in self.others:
            if p.poll() is None:
                p.kill()
            p.wait(10.0)


@pytest.fixture
def run(tmp_path, law_cache):
    r = Run(tmp_path, law_cache)
    yield r
    r.cleanup()


def operator(creds: Path) -> SessionSecurity:
    return client_security(creds / "operator.credentials", "operator")


class Observer:
    """A client session of the station's router: setpoints, states, statuses, with waits."""

    def __init__(self, fleet_path: Path, creds: Path) -> None:
        fleet = load_fleet(fleet_path)  # the operator role: it reads all and sends commands
        self.bus = ZenohBus(fleet.zenoh.client_of(), operator(creds))
        self.cond = threading.Condition()
        self.modes: dict[str, list[tuple[float, str]]] = {d: [] for d in DRONES}
        self.z: dict[str, float] = {}
        self.max_z: dict[str, float] = {d: 0.0 for d in DRONES}
        self.status: dict[str, list[str]] = {d: [] for d in DRONES}
        self.bus.subscribe(setpoint_key("itest", "*"), self._on_setpoint)
        self.bus.subscribe(state_key("itest", "*"), self._on_state)
        self.bus.subscribe(status_key("itest", "*"), self._on_status)
        # the simulator processes speak frames: states and setpoints of all their drones
        self.bus.subscribe(worker_states_key("itest", "*"), self._on_frame)
        self.bus.subscribe(worker_setpoints_key("itest", "*"), self._on_batch)

    def _on_setpoint(self, key: str, payload: bytes) -> None:
        sp = decode(Setpoint, payload)
        self._mode(sp.drone, sp.mode)

    def _mode(self, drone: str, mode: str) -> None:
        with self.cond:
            seq = self.modes[drone]
            if not seq or seq[-1][1] != mode:
                seq.append((time.monotonic(), mode))
                self.cond.notify_all()

    def _on_batch(self, key: str, payload: bytes) -> None:
        b = decode(SetpointBatch, payload)
        for d, mode in zip(b.drones, b.mode_names(), strict=True):
            self._mode(d, mode)

    def _on_frame(self, key: str, payload: bytes) -> None:
        f = decode(StateFrame, payload)
        with self.cond:
            for d, row in zip(f.drones, f.rows().tolist(), strict=True):
                self.z[d] = row[2]
                self.max_z[d] = max(self.max_z[d], row[2])
            self.cond.notify_all()

    def _on_state(self, key: str, payload: bytes) -> None:
        try:
            s = decode(State, payload)
        except Exception:
            return  # the malformed-message test's own garbage
        with self.cond:
            self.z[s.drone] = s.pos_m[2]
            self.max_z[s.drone] = max(self.max_z[s.drone], s.pos_m[2])
            self.cond.notify_all()

    def _on_status(self, key: str, payload: bytes) -> None:
        try:
            s = decode(Status, payload)
        except Exception:
            return
        with self.cond:
            self.status[s.drone].append(s.detail)
            self.cond.notify_all()

    def mode(self, d: str) -> str | None:
        return self.modes[d][-1][1] if self.modes[d] else None

    def wait(self, predicate, timeout_s: float, what: str) -> None:
        with self.cond:
            if not self.cond.wait_for(predicate, timeout_s):
                raise AssertionError(f"timed out after {timeout_s} s waiting for {what}; "
                                     f"modes {self.modes}")  # fmt: skip

    def wait_all(self, mode: str, timeout_s: float) -> None:
        self.wait(lambda: all(self.mode(d) == mode for d in DRONES), timeout_s, f"all {mode}")

    def close(self) -> None:
        self.bus.close()


def summary_of(text: str) -> str:
    return text[text.index("station up: fleet itest") :]


# --- the whole mission ------------------------------------------------------------------------


def test_four_drone_processes_fly_the_circle_and_land(run):
    st = run.start()
    obs = Observer(run.fleet_path, run.creds)
    try:
        for d in DRONES:  # the spawn lines come after the router's line, one per process
            st.wait_line(rf"spawned sim-{d} ", 20.0)
        pids = run.child_pids()
        sims = {k: v for k, v in pids.items() if k.startswith("sim-")}
        assert sorted(sims) == [f"sim-{d}" for d in DRONES] and len(set(sims.values())) == 4
        for d in DRONES:  # each process's liveliness token reached the station's router
            st.wait_line(rf"worker sim-{d} is up", 20.0)
        code = st.wait(60.0)
        out = st.text
        assert code == 0, out
        # every drone process's statuses reached this other client through the router
        assert all(obs.status[d] for d in DRONES)
        assert all(obs.max_z[d] > 0.45 for d in DRONES)  # flew at the 0.5 m altitude
        assert [m for _, m in obs.modes["cf3"]] == ["takeoff", "tracking", "landing",
                                                    "landed"]  # fmt: skip
    finally:
        obs.close()
    summary = summary_of(out)
    assert "final modes: landed 4" in summary
    assert re.search(r"overruns \d+ of \d+ ticks", summary)  # counted; timing is the bench's
    rms = [float(x) for x in re.findall(r"landed\s+([\d.]+) cm\s+100\.0%", summary)]
    assert len(rms) == 4 and max(rms) < 5.0, summary  # cm; Np = 5, 2 mm noise: ~1 cm
    log = Path(re.search(r"log (\S+\.mcap)", summary).group(1))
    assert log.parent == run.log_dir and log.name.startswith("itest-")
    counts: dict[str, int] = {}
    top: dict[str, float] = {}
    for topic, _, msg in read_messages(log):
        counts[topic] = counts.get(topic, 0) + 1
        if topic.endswith("/pose"):
            top[topic] = max(top.get(topic, 0.0), msg["pose"]["position"]["z"])
    for d in DRONES:
        for leaf in ("pose", "reference", "setpoint", "mode", "status"):
            assert counts.get(f"/{d}/{leaf}", 0) > 0, (d, leaf)
        assert counts.get(f"/@frames/sim-{d}", 0) > 0  # its states: frames of its process
        assert top[f"/{d}/pose"] > 0.45
    assert counts["/station/tick"] > 100
    meta = read_metadata(log)
    assert meta["fleet"]["text"] == run.fleet_path.read_text()
    assert set(meta["laws"]) == {"x", "y", "z", "x_digest", "y_digest", "z_digest"}


# --- faults -----------------------------------------------------------------------------------


class MutableBus:
    """A bus whose publishes on one key can be muted: a drone whose position source died."""

    def __init__(self, bus: ZenohBus, key: str) -> None:
        self.bus, self.key = bus, key
        self.muted = threading.Event()

    def publish(self, key: str, payload: bytes) -> None:
        if key == self.key and self.muted.is_set():
            return
        self.bus.publish(key, payload)

    def __getattr__(self, name: str):
        return getattr(self.bus, name)


def test_stale_state_of_one_drone_lands_it_alone(run):
    from drones.simproc import SimWorker

    st = run.start("--no-spawn", "--sim-procs", "4")
    for d in DRONES[:3]:
        run.simproc(d)
    fleet = load_fleet(run.fleet_path)
    obs = Observer(run.fleet_path, run.creds)
    stop = threading.Event()
    cf4_creds = worker_security(fleet, "sim-cf4", run.creds / "sim-cf4.credentials")
    with ZenohBus(fleet.zenoh.client_of(), cf4_creds) as client:
        bus = MutableBus(client, worker_states_key("itest", "sim-cf4"))  # its frames
        worker = SimWorker("itest", "sim-cf4", [fleet.drone("cf4")], bus, state_rate_hz=50)
        thread = threading.Thread(target=worker.run, args=(stop,), daemon=True)
        thread.start()
        try:
            obs.wait_all("tracking", 30.0)
            bus.muted.set()  # cf4's states stop; its process and token live on
            t_mute = time.monotonic()
            obs.wait(lambda: obs.mode("cf4") == "hold", 2.0, "cf4 to hold")
            t_hold = obs.modes["cf4"][-1][0]
            # stale 0.3 s after the last state, which left up to one state period (20 ms at
            # 50 Hz) before the mute; seen at the next tick (<= 0.1 s) plus delivery
            assert 0.3 - 0.02 - 0.005 < t_hold - t_mute < 0.7
            obs.wait(lambda: obs.mode("cf4") == "landed", 15.0, "cf4 to land")
            # a fault of cf4 only: the others flew on, unless they came round the circle upon
            # cf4 holding or landing on it (or upon another held drone): then the separation
            # monitor held them too
            for d in DRONES[:3]:
                seq = [m for _, m in obs.modes[d]]
                assert seq[:2] == ["takeoff", "tracking"] and seq[2:3] in ([], ["hold"]), seq
            # dead-reckoned, held and landed for real: the simulated cf4 ends on the floor.
            # Open loop for ~7 s, the dead reckoning drifts by up to ~0.1 m (a 2 mm-noise
            # velocity error integrated), so the motors may be cut a few cm above the floor:
            # the drone then drops (0.15 s from 0.12 m); 1 s is ample for that drop
            deadline = time.monotonic() + 1.0
            while worker.sim.pos_m[0, 2] >= 0.06 and time.monotonic() < deadline:
                time.sleep(0.01)  # polling the in-process simulator: no event to wait on
            assert worker.sim.pos_m[0, 2] < 0.06, worker.sim.pos_m
        finally:
            stop.set()
            thread.join(5.0)
    try:
        cmd = Command(seq=1, stamp_ns=time.time_ns(), command="land")
        obs.bus.publish(command_key("itest"), encode(cmd))  # land the others over Zenoh
        code = st.wait(30.0)
    finally:
        obs.close()
    out = st.text
    assert code == 1, out  # a drone faulted
    assert re.search(r"cf4: tracking -> hold \(stale state: none for 0\.\d+ s", out)
    for d in DRONES[:3]:
        if re.search(rf"{d}: tracking -> hold", out):
            assert re.search(rf"{d}: tracking -> hold \(separation: cf\d predicted", out), out
    assert "command land all (zenoh, sender -)" in out
    summary = summary_of(out)
    assert re.search(r"cf4\s+landed .* stale state", summary), summary
    assert "final modes: landed 4" in summary


def test_killing_a_drone_process_is_noticed_within_a_second_then_ctrl_c_lands(run):
    st = run.start()
    obs = Observer(run.fleet_path, run.creds)
    try:
        obs.wait_all("tracking", 30.0)
        pid = run.child_pids()["sim-cf2"]
        os.kill(pid, signal.SIGKILL)
        t_kill = time.monotonic()
        obs.wait(lambda: obs.mode("cf2") == "hold", 1.0, "cf2 to hold")
        t_hold = obs.modes["cf2"][-1][0]
        assert t_hold - t_kill < 1.0
        t_line, _ = st.wait_line(r"worker sim-cf2 lost", 1.0)
        assert t_line - t_kill < 1.0
        assert all(obs.mode(d) == "tracking" for d in ("cf1", "cf3", "cf4"))
        st.proc.send_signal(signal.SIGINT)  # Ctrl-C: everyone lands
        st.wait_line(r"Ctrl-C: landing everyone", 5.0)
        obs.wait(lambda: all(obs.mode(d) == "landing" for d in ("cf1", "cf3", "cf4")), 2.0,
                 "the others to land")  # fmt: skip
        code = st.wait(30.0)
    finally:
        obs.close()
    out = st.text
    assert code == 1, out
    assert "cf2: tracking -> hold (worker sim-cf2 lost)" in out
    assert "final modes: landed 4" in summary_of(out)


def test_killing_the_station_leaves_the_drones_to_their_workers_landing(run):
    st = run.start()
    obs = Observer(run.fleet_path, run.creds)
    try:
        obs.wait_all("tracking", 30.0)
        obs.wait(lambda: all(obs.z.get(d, 0) > 0.4 for d in DRONES), 5.0, "altitude")
    finally:
        obs.close()
    pids = run.child_pids()
    log = Path(re.search(r"recording (\S+) \(pid", st.text).group(1))
    st.proc.kill()  # no landing, no goodbye: the drones stop getting setpoints
    st.wait(10.0)
    # take the router's place so the orphaned drone processes can be heard again
    fleet = load_fleet(run.fleet_path)
    seen: dict[str, list[str]] = {d: [] for d in DRONES}  # the firmware watchdog's states
    phases: dict[str, list[str]] = {d: [] for d in DRONES}  # the worker's silence policy
    z: dict[str, list[float]] = {d: [] for d in DRONES}
    vz: dict[str, list[float]] = {d: [] for d in DRONES}
    cond = threading.Condition()

    def on_status(key: str, payload: bytes) -> None:
        s = decode(Status, payload)
        wd = s.detail.split("watchdog=")[1].split()[0]
        fs = s.detail.split("failsafe=")[1].split()[0]
        with cond:
            if not seen[s.drone] or seen[s.drone][-1] != wd:
                seen[s.drone].append(wd)
            if not phases[s.drone] or phases[s.drone][-1] != fs:
                phases[s.drone].append(fs)
            cond.notify_all()

    def on_state(key: str, payload: bytes) -> None:  # the simulator processes send frames
        f = decode(StateFrame, payload)
        with cond:
            for d, row in zip(f.drones, f.rows().tolist(), strict=True):
                z[d].append(row[2])
                vz[d].append(row[5])
            cond.notify_all()

    # a router on the station's port admitting the run's users (the killed station left its
    # credentials behind: it had no chance to remove them), so the workers reconnect to it
    router = SessionSecurity(user="station", password="-",
                             dictionary_file=str(run.creds / "dictionary.txt"))  # fmt: skip
    with ZenohBus(fleet.zenoh, router) as bus:
        bus.subscribe(status_key("itest", "*"), on_status)
        bus.subscribe(worker_states_key("itest", "*"), on_state)
        with cond:
            # after 0.5 s without a setpoint each worker lands its drones (0.3 m/s), motors
            # off on the floor (z within the 2 mm position noise of 0)
            ok = cond.wait_for(lambda: all(phases[d][-1:] == ["landed"] and z[d]
                                           and abs(z[d][-1]) < 0.01 for d in DRONES),
                               20.0)  # fmt: skip
        assert ok, (phases, seen, {d: z[d][-1:] for d in DRONES})
    for d in DRONES:
        assert seen[d] == ["ok"], seen  # the firmware watchdog never levelled nor cut them
        assert min(vz[d]) > -0.6, min(vz[d])  # a controlled descent, never a free fall
    for name, pid in pids.items():  # the drone processes still run (real drones would)
        if name != "recorder":
            assert _alive(pid), name
    # the recording process saw its station die and finished the file: summary and footer
    deadline = time.monotonic() + 10.0
    while _alive(pids["recorder"]) and time.monotonic() < deadline:
        time.sleep(0.05)  # polling a condition with a deadline: the recorder is not our child
    assert not _alive(pids["recorder"])
    with open(log, "rb") as f:
        assert make_reader(f).get_summary() is not None
    assert any(t == "/cf1/setpoint" for t, _, _ in read_messages(log))


def _alive(pid: int) -> bool:
    """Running (a zombie whose new parent has not reaped it yet counts as gone)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except (FileNotFoundError, ProcessLookupError):
        return False


# --- bad input --------------------------------------------------------------------------------


def test_malformed_messages_on_every_key_are_survived(run):
    st = run.start("--wait-start", "--duration", "6", stdin=True)
    obs = Observer(run.fleet_path, run.creds)
    stop = threading.Event()
    fleet = load_fleet(run.fleet_path)
    # junk from senders the access rules admit on those keys (a buggy worker, a buggy operator
    # script): what outsiders send is refused by the router (tests/io/test_security.py)
    sessions = {w: ZenohBus(fleet.zenoh.client_of(),
                            worker_security(fleet, w, run.creds / f"{w}.credentials"))
                for w in ("sim-cf1", "sim-cf2", "sim-cf4")}  # fmt: skip
    sessions["operator"] = obs.bus
    junk = [
        ("sim-cf1", state_key("itest", "cf1"), b"\x00garbage"),
        ("sim-cf2", state_key("itest", "cf2"), encode(State(seq=1, stamp_ns=1, drone="cf3",
                                                            pos_m=(9, 9, 9), vel_mps=(0, 0, 0),
                                                            yaw_rad=0.0))),
        ("sim-cf4", status_key("itest", "cf4"), b"[1, 2, 3]"),
        ("operator", command_key("itest"), b'{"v": 2, "command": "start"}'),
        ("operator", command_key("itest"), encode(Command(seq=1, stamp_ns=1, command="stop",
                                                          drone="zz"))),
    ]  # fmt: skip

    def inject() -> None:
        while not stop.wait(0.1):
            for who, key, payload in junk:
                sessions[who].publish(key, payload)

    injector = threading.Thread(target=inject, daemon=True)
    try:
        st.wait_line(r"waiting for a start command", 30.0)
        injector.start()
        obs.wait(lambda: all(obs.mode(d) == "waiting" for d in DRONES), 10.0, "setpoints")
        st.send("start")  # from the terminal
        obs.wait_all("tracking", 20.0)
        code = st.wait(40.0)
    finally:
        stop.set()
        injector.join(5.0)
        for who, bus in sessions.items():
            if who != "operator":
                bus.close()
        obs.close()
    out = st.text
    assert code == 0, out
    assert "command start all (stdin)" in out
    summary = summary_of(out)
    assert "final modes: landed 4" in summary
    dropped = dict(re.findall(r"(command|state|status) (\d+)", summary.split("dropped:")[1]))
    assert set(dropped) == {"command", "state", "status"} and all(
        int(v) > 5 for v in dropped.values()
    )


def test_a_bad_fleet_file_exits_2_and_names_the_field(tmp_path, law_cache):
    env = {**os.environ, "STATION_CACHE_DIR": str(law_cache)}
    bad = write_fleet(tmp_path / "bad.yaml", free_port())
    doc = yaml.safe_load(bad.read_text())
    doc["mission"]["trajectory"]["radius_m"] = -0.3
    bad.write_text(yaml.safe_dump(doc))
    p = subprocess.run(station_argv("--fleet", str(bad), "--log-dir", str(tmp_path / "logs")),
                       cwd=REPO, env=env,
                       capture_output=True, text=True, timeout=60)  # fmt: skip
    assert p.returncode == 2, p.stderr
    assert f"{bad}: mission.trajectory.radius_m: " in p.stderr
    doc["mission"]["trajectory"]["radius_m"] = 0.3
    doc["mission"]["trajectory"]["spin_s"] = 0.0  # valid alone; the mission cannot start at speed
    bad.write_text(yaml.safe_dump(doc))
    p = subprocess.run(station_argv("--fleet", str(bad), "--log-dir", str(tmp_path / "logs")),
                       cwd=REPO, env=env,
                       capture_output=True, text=True, timeout=60)  # fmt: skip
    assert p.returncode == 2, p.stderr
    assert f"{bad}: mission.trajectory: discontinuous reference" in p.stderr
    assert not list(tmp_path.glob("**/*.mcap"))  # refused before anything started

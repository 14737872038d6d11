"""``station up --interactive`` scripted by ``station.client.Fleet``, as a user runs them: real
``station up`` processes with their simulated drones, real Zenoh on 127.0.0.1 (scouting off,
free ports), the examples run as scripts, the MCAP log read back and ``replay --check``ed.

Every wait is on an event with a timeout; every process started here is stopped by PID.
Two drones, Np = 5 laws: each run takes 20-40 s on two cores.
"""

from __future__ import annotations

import json
import os
import re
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

from station.client import Fleet, Refused
from station.config import load_fleet
from station.errors import ConfigError
from station.io.bus import BusError, ZenohBus
from station.io.mcap_read import read_messages
from station.io.security import client_security
from station.messages import Answer, Request, encode, request_key

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[2]
DRONES = ("cf1", "cf2")
START = ([0.4, 0.0, 0.0], [-0.4, 0.0, 0.0])


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def write_fleet(path: Path, port: int) -> Path:
    doc = {
        "name": "itest",
        "zenoh": {"mode": "router", "listen": [f"tcp/127.0.0.1:{port}"], "lease_ms": 1000},
        # stale_state_s 0.8 (default 0.3): on a shared two-core machine a sim worker stalled
        # for 0.3 s holds the fleet (seen at load 8); these tests are about scripting, and the
        # stale-state hold has its own tests (tests/runtime/test_faults.py)
        "controller": {"horizon": 5, "stale_state_s": 0.8},
        "mission": {  # not flown with --interactive: it sizes the controller (its Vref box)
            "takeoff_height_m": 0.5,
            "trajectory": {
                "shape": "circle",
                "radius_m": 0.3,
                "altitude_m": 0.5,
                "period_s": 5.0,
                "laps": 1,
                "spin_s": 1.0,
            },
        },  # fmt: skip
        "sim": {"state_rate_hz": 50, "physics_substeps": 10},
        "drones": [
            {"kind": "sim", "id": d, "initial_pos_m": p, "noise_pos_m": 0.002}
            for d, p in zip(DRONES, START, strict=True)
        ],
    }
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


class Proc:
    """A process whose output lines are collected by a thread and waited for."""

    def __init__(self, argv: list[str], env: dict[str, str]) -> None:
        self.lines: list[tuple[float, str]] = []
        self.cond = threading.Condition()
        self.proc = subprocess.Popen(
            argv, cwd=REPO, env=env, text=True, stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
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
            self.cond.wait_for(lambda: found() or self.proc.poll() is not None, timeout_s)
            hit = found()
        if hit is None:
            raise AssertionError(f"no line matching {pattern!r} within {timeout_s} s; "
                                 f"output:\n{self.text}")  # fmt: skip
        return hit

    def wait(self, timeout_s: float) -> int:
        code = self.proc.wait(timeout_s)
        self.close()
        return code

    def close(self) -> None:
        self.reader.join(5.0)
        if self.proc.stdout is not None:
            self.proc.stdout.close()


class Station:
    """One ``station up --interactive`` with its spawned workers, killed by PID at the end."""

    def __init__(self, tmp: Path, cache: Path, *extra: str) -> None:
        self.tmp = tmp
        self.fleet_path = write_fleet(tmp / "fleet.yaml", free_port())
        self.creds = tmp / "creds"
        self.log_dir = tmp / "logs"
        self.env = {**os.environ, "PYTHONUNBUFFERED": "1", "STATION_CACHE_DIR": str(cache)}
        argv = [sys.executable, "-m", "station.cli.main", "up", "--fleet", str(self.fleet_path),
                "--interactive", "--log-dir", str(self.log_dir), "--credentials-dir",
                str(self.creds), *extra]  # fmt: skip
        self.proc = Proc(argv, self.env)
        self.scripts: list[Proc] = []
        self.proc.wait_line(r"waiting for an operator script", 120.0)

    def script(self, *argv: str) -> Proc:
        p = Proc([sys.executable, *argv], self.env)
        self.scripts.append(p)
        return p

    def log(self) -> Path:
        (path,) = self.log_dir.glob("*.mcap")
        return path

    def cleanup(self) -> None:
        text = self.proc.text
        pids = [int(m) for m in re.findall(r"spawned \S+ \(.*\) pid (\d+)", text)]
        pids += [int(m) for m in re.findall(r"recording \S+ \(pid (\d+)\)", text)]
        for p in [*self.scripts, self.proc]:
            if p.proc.poll() is None:
                p.proc.kill()
            p.proc.wait(10.0)
            p.close()
        for pid in pids:  # the station stops its children; these are a killed one's orphans
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass


@pytest.fixture(scope="module")
def law_cache(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("law-cache-interactive")


@pytest.fixture
def station(tmp_path, law_cache):
    made: list[Station] = []

    def start(*extra: str) -> Station:
        s = Station(tmp_path, law_cache, *extra)
        made.append(s)
        return s

    yield start
    for s in made:
        s.cleanup()


def requests_of(log: Path) -> list[dict]:
    return [m for topic, _, m in read_messages(log) if topic == "/station/request"]


def max_z(log: Path, drone: str) -> float:
    # the pose of the state each tick used (the states themselves arrive in the simulator's
    # frames, /@frames/<worker>)
    return max(m["pose"]["position"]["z"] for topic, _, m in read_messages(log)
               if topic == f"/{drone}/pose")  # fmt: skip


@pytest.mark.parametrize(
    ("example", "extra"),
    [("takeoff_land.py", ()), ("figure8.py", ()), ("formation.py", ("--spacing", "0.6"))],
)
def test_each_example_flies_the_simulated_fleet_and_lands(station, example, extra):
    st = station()
    script = st.script(str(REPO / "examples" / example), "--fleet", str(st.fleet_path),
                       "--credentials", str(st.creds), *extra)  # fmt: skip
    assert script.wait(180.0) == 0, script.text
    flown = ("cf1",) if example == "takeoff_land.py" else DRONES
    for d in flown:
        st.proc.wait_line(rf"{d}.*landing -> landed \(on the ground\)", 30.0)
    if example == "takeoff_land.py":  # the other drone waits for the next script: land it
        with Fleet.connect(st.fleet_path, st.creds) as fleet:
            fleet.land()
            fleet.wait(10.0)
        st.proc.wait_line(r"cf2: waiting -> landed \(land command \(operator land\)", 10.0)
    assert st.proc.wait(60.0) == 0, st.proc.text
    log = st.log()
    answers = requests_of(log)
    kinds = [a["request"]["request"] for a in answers if a["accepted"]]
    assert kinds[:2] == ["connect", "takeoff"] and "land" in kinds, kinds
    for d in flown:
        assert max_z(log, d) > 0.7  # all examples fly at 0.8 m or higher
    if example == "figure8.py":
        # replay --check on an interactive run: every setpoint is what the laws give
        check = subprocess.run(
            [sys.executable, "-m", "station.cli.main", "replay", "--check", str(log)],
            cwd=REPO, env=st.env, capture_output=True, text=True, timeout=300,
        )  # fmt: skip
        assert check.returncode == 0, check.stdout + check.stderr
        assert re.search(r"check\s+OK: \d+ setpoints re-run", check.stdout), check.stdout


def test_refused_and_time_scaled_requests_and_one_operator_at_a_time(station):
    st = station()
    with Fleet.connect(st.fleet_path, st.creds) as fleet:
        fleet.wait_for_states()
        # a second operator script is refused while this one is connected
        with pytest.raises(Refused, match=r"operator [0-9a-f]+ is connected: one operator at a"):
            Fleet.connect(st.fleet_path, st.creds)
        # a monitor cannot query the station at all (the router's rules drop the get)
        fleet_file = load_fleet(st.fleet_path)
        monitor = client_security(st.creds / "monitor.credentials", "monitor")
        with ZenohBus(fleet_file.zenoh.client_of(), monitor) as bus:
            req = Request(seq=1, stamp_ns=1, sender="ab", request="connect")
            assert bus.query(request_key("itest"), encode(req), 1.0) == []
        with pytest.raises(Refused, match="go_to refused: drone cf1 is waiting"):
            fleet["cf1"].go_to((0.4, 0.0, 0.5), 2.0)
        events = []
        fleet.on_event(events.append)
        fleet.takeoff(0.6, 3.0)
        fleet.wait(30.0)
        first = fleet.next_event(timeout_s=5.0)  # mode changes as they happen
        assert first is not None and (first.old, first.new) == ("waiting", "takeoff")
        assert "operator takeoff" in first.reason
        with pytest.raises(Refused) as err:  # outside the workspace (x up to 2 m)
            fleet["cf1"].go_to((2.5, 0.0, 0.6), 3.0)
        assert re.search(r"drone cf1 target x = 2\.500 m is 0\.500 m above the upper "
                         r"workspace bound 2\.000 m", str(err.value)), err.value  # fmt: skip
        fast = fleet["cf1"].go_to((0.4, 0.3, 0.6), 1.0)  # 0.3 m in 1 s: time-scaled
        assert fast.time_scale > 1.0
        assert fast.duration_s == pytest.approx(1.0 * fast.time_scale, rel=1e-9)
        assert "time-scaled by" in fast.reason
        with pytest.raises(Refused, match=r"too fast: drone cf2: v_ref .* by up to 4"):
            fleet["cf2"].go_to((-0.4, -1.9, 0.6), 0.2)
        fleet.wait(30.0)
        x, y, z = fleet.states()["cf1"].pos_m  # the time-scaled move was flown to its end
        assert np.hypot(x - 0.4, y - 0.3) < 0.05 and abs(z - 0.6) < 0.05  # sim noise + lag
        fleet.land(2.0)
        fleet.wait(30.0)
        assert {s.mode for s in fleet.states().values()} == {"landed"}
    seen = {(e.drone, e.new) for e in events}
    assert {(d, m) for d in DRONES for m in ("takeoff", "tracking", "landing", "landed")} <= seen
    assert st.proc.wait(60.0) == 0, st.proc.text
    answers = [Answer.model_validate_json(json.dumps(a)) for a in requests_of(st.log())]
    refused = [a for a in answers if not a.accepted]
    # the second operator, waiting, workspace, too fast (CI once logged a fifth: its reasons
    # are in the message if it recurs)
    assert len(refused) == 4, [(a.request.request, a.reason) for a in refused]
    assert any("one operator at a time" in a.reason for a in refused)
    scaled = [a for a in answers if a.time_scale > 1.0 and a.request.request == "go_to"]
    assert [a.request.targets_m for a in scaled] == [((0.4, 0.3, 0.6),)]


def test_a_lost_script_leaves_the_fleet_holding_then_landing(station):
    st = station("--operator-timeout", "3")
    code = (
        "import sys, time\n"
        "from station.client import Fleet\n"
        "f = Fleet.connect(sys.argv[1], sys.argv[2])\n"
        "f.wait_for_states(); f.takeoff(0.6, 3.0); f.wait(30)\n"
        "f.go_to({'cf1': (1.2, 0.0, 0.6), 'cf2': (-1.2, 0.0, 0.6)}, 6.0)\n"
        "while f.states()['cf1'].pos_m[0] < 0.6:\n"
        "    f.sleep(0.05)\n"
        "print('moving', flush=True)\n"
        "f.sleep(600)\n"
    )
    script = st.script("-c", code, str(st.fleet_path), str(st.creds))
    script.wait_line("^moving$", 60.0)  # in the middle of the 6 s move, at full speed
    script.proc.kill()  # SIGKILL: the token goes with the process
    t_lost, _ = st.proc.wait_line(r"operator \S+ lost: 2 drone\(s\) hold, then land after 3 s", 10)
    t_land, _ = st.proc.wait_line(r"no operator for 3 s: landing", 10.0)
    assert t_land - t_lost == pytest.approx(3.0, abs=0.5)  # one tick and the output's latency
    for d in DRONES:
        st.proc.wait_line(rf"{d}.*landing -> landed", 30.0)
    assert st.proc.wait(60.0) == 0, st.proc.text
    # while holding, the drones stopped where they were: short of their 1.2 m targets
    log = st.log()
    for d in DRONES:
        xs = [abs(m["pose"]["position"]["x"]) for topic, _, m in read_messages(log)
              if topic == f"/{d}/pose"]  # fmt: skip
        assert 0.45 < max(xs) < 1.1, max(xs)
    kinds = [(a["request"]["request"], a["reason"][:20]) for a in requests_of(log)]
    assert any(r.startswith("operator") for _, r in kinds), kinds


def test_a_script_without_credentials_or_station_says_so(tmp_path, monkeypatch):
    path = write_fleet(tmp_path / "fleet.yaml", free_port())
    monkeypatch.delenv("STATION_CREDENTIALS", raising=False)
    with pytest.raises(ConfigError, match="no credentials: pass credentials="):
        Fleet.connect(path)
    creds = tmp_path / "operator.credentials"
    creds.write_text("operator:a-long-enough-secret\n")
    creds.chmod(0o600)
    with pytest.raises(BusError, match="cannot open Zenoh client session as user 'operator'"):
        Fleet.connect(path, creds)  # nobody listens on that port


def test_a_new_script_takes_over_a_holding_fleet(station):
    st = station("--operator-timeout", "3")
    code = (
        "import sys\n"
        "from station.client import Fleet\n"
        "f = Fleet.connect(sys.argv[1], sys.argv[2])\n"
        "f.wait_for_states(); f.takeoff(0.6, 3.0); f.wait(30)\n"
        "print('up', flush=True)\n"
        "f.sleep(600)\n"
    )
    script = st.script("-c", code, str(st.fleet_path), str(st.creds))
    script.wait_line("^up$", 60.0)
    script.proc.kill()
    st.proc.wait_line(r"operator \S+ lost: 2 drone\(s\) hold", 10.0)
    with Fleet.connect(st.fleet_path, st.creds) as fleet:  # within the 3 s: takes over
        fleet.wait_for_states()
        fleet.go_to({"cf1": (0.4, 0.3, 0.7)}, 2.0)
        fleet.wait(30.0)
        fleet.land(2.0)  # the go-to and the landing outlast the 3 s timeout
        fleet.wait(30.0)
        assert {s.mode for s in fleet.states().values()} == {"landed"}
    assert st.proc.wait(60.0) == 0, st.proc.text
    assert "no operator for" not in st.proc.text  # the timeout was cancelled by the takeover
    assert len(re.findall(r"operator \S+ connected", st.proc.text)) == 2

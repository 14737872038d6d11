"""The motion-capture bridge: filter, lost bodies, libmotioncapture's mock, fleet file, ACL."""

from __future__ import annotations

import math
import re
import signal
import socket
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from drones.mocap import (
    BridgeDrone,
    MocapBridge,
    PoseFilter,
    connect_config,
    open_system,
    run_bridge,
    yaw_of_quaternion,
)
from station.config import load_fleet, parse_fleet
from station.errors import ConfigError, StationError
from station.io.bus import MemoryBus, ZenohBus
from station.io.security import (
    acl_rules,
    fleet_credentials,
    remove_run_credentials,
    station_security,
    worker_security,
)
from station.messages import (
    MAX_FRAME_DRONES,
    MAX_PAYLOAD_BYTES,
    State,
    StateFrame,
    decode,
    encode,
    setpoint_key,
    state_key,
    worker_alive_key,
    worker_states_key,
)
from station.runtime.workers import worker_argv
from station.topology import plan_workers

MS = 1_000_000
REPO = Path(__file__).resolve().parents[2]


def fleet_doc(**mocap: object) -> dict:
    cf = {"kind": "crazyflie", "pose_source": "mocap"}
    return {
        "name": "lab",
        "mission": {"trajectory": {"shape": "setpoint",
                                   "targets_m": {"cf1": [0, 0, 1], "cf2": [1, 0, 1]}}},
        "mocap": {"system": "mock", **mocap},
        "drones": [
            {**cf, "id": "cf1", "radio_uri": "radio://0/80/2M/E7E7E7E701",
             "initial_pos_m": [0.25, -0.5, 0.0]},
            {**cf, "id": "cf2", "radio_uri": "radio://0/80/2M/E7E7E7E702",
             "initial_pos_m": [1.0, 0.0, 0.0], "mocap_body": "cf2.body"},
        ],
    }  # fmt: skip


def test_yaw_of_quaternion_matches_a_rotation_about_z_and_ignores_tilt():
    for yaw in np.linspace(-3.1, 3.1, 13):
        q = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
        assert yaw_of_quaternion(*q) == pytest.approx(yaw, abs=1e-12)
    # yaw 0.7 then roll 0.2 (ZYX): the yaw is still 0.7
    cy, sy, cr, sr = math.cos(0.35), math.sin(0.35), math.cos(0.1), math.sin(0.1)
    q = (cy * cr, cy * sr, sy * sr, sy * cr)
    assert yaw_of_quaternion(*q) == pytest.approx(0.7, abs=1e-12)


def test_pose_filter_converges_to_a_constant_velocity_and_restarts_after_reset():
    f = PoseFilter(tau_s=0.02)
    v = f.update(0, (0.0, 0.0, 0.0))
    assert v == (0.0, 0.0, 0.0)
    for k in range(1, 101):  # 100 Hz, 1 m/s along x, -0.5 along z
        v = f.update(k * 10 * MS, (0.01 * k, 0.0, -0.005 * k))
    # 1 s is 50 time constants: the low-pass has settled to the raw difference (float rounding)
    np.testing.assert_allclose(v, (1.0, 0.0, -0.5), atol=1e-9)
    f.reset()
    assert f.update(2000 * MS, (5.0, 5.0, 5.0)) == (0.0, 0.0, 0.0)  # no jump across a gap


def test_bridge_reports_lost_bodies_and_restarts_their_velocity():
    drones = [BridgeDrone("cf1", "cf1"), BridgeDrone("cf2", "b2")]
    bridge = MocapBridge(drones, lost_after_s=0.1, velocity_tau_s=0.0, sender="ab")
    pose = lambda x: ((x, 0.0, 1.0), (1.0, 0.0, 0.0, 0.0))  # noqa: E731
    states, lost, back = bridge.on_frame(0, {"cf1": pose(0.0), "b2": pose(1.0)})
    assert [s.drone for s in states] == ["cf1", "cf2"] and back == ["cf1", "cf2"] and not lost
    states, lost, back = bridge.on_frame(10 * MS, {"cf1": pose(0.01)})  # b2 occluded
    assert [s.drone for s in states] == ["cf1"] and not lost
    assert states[0].vel_mps[0] == pytest.approx(1.0)
    states, lost, _ = bridge.on_frame(90 * MS, {"cf1": pose(0.09), "b2": pose(math.nan)})
    assert not lost  # 90 ms: not yet (NaN is not a pose)
    states, lost, _ = bridge.on_frame(110 * MS, {"cf1": pose(0.11)})
    assert lost == ["cf2"] and bridge.lost == {"cf2"}
    states, lost, back = bridge.on_frame(500 * MS, {"cf1": pose(0.5), "b2": pose(3.0)})
    assert back == ["cf2"]
    assert next(s for s in states if s.drone == "cf2").vel_mps == (0.0, 0.0, 0.0)


def test_fleet_mocap_section_is_validated():
    fleet = parse_fleet(fleet_doc(host="10.0.0.5", rate_hz=120))
    assert [d.id for d in fleet.mocap_drones] == ["cf1", "cf2"]
    assert [d.body_name for d in fleet.mocap_drones] == ["cf1", "cf2.body"]
    bad = [
        (fleet_doc(system="kinect"), "mocap.system"),
        (fleet_doc(rate_hz=0), "mocap.rate_hz"),
        (fleet_doc(options={"hostname": "x"}), "options.hostname: set by the bridge"),
        (fleet_doc(host="a b"), "mocap.host"),
        (fleet_doc(extra=1), "mocap.extra: unknown key"),
    ]
    doc = fleet_doc()
    doc["drones"][1]["mocap_body"] = "cf1"
    bad.append((doc, "drones[1].mocap_body: rigid body 'cf1' is also the body of drones[0]"))
    doc = fleet_doc()
    doc["drones"][0]["pose_source"] = "onboard"
    doc["drones"][0]["mocap_body"] = "x"
    bad.append((doc, "drones[0].mocap_body: drone 'cf1' has pose_source onboard"))
    doc = fleet_doc()
    for d in doc["drones"]:
        d["pose_source"] = "onboard"
        d.pop("mocap_body", None)
    bad.append((doc, "mocap: no crazyflie drone has pose_source mocap"))
    doc = fleet_doc()
    doc["drones"][0]["mocap_body"] = "cf(1)"
    bad.append((doc, "drones[0].mocap_body"))
    for d, msg in bad:
        with pytest.raises(ConfigError, match=re.escape(msg)):
            parse_fleet(d, "f.yaml")
    doc = fleet_doc()
    doc["drones"][0]["requires_arming"] = True
    assert parse_fleet(doc).drones[0].requires_arming is True
    assert parse_fleet(fleet_doc()).drones[1].requires_arming is False  # safe default: 2.1


def test_station_up_plans_the_bridge_first_and_starts_drones_mocap():
    fleet = parse_fleet(fleet_doc())
    specs = plan_workers(fleet)
    assert [(s.name, s.kind, s.drone_ids) for s in specs] == [
        ("mocap", "mocap", ("cf1", "cf2")),
        ("radio0", "radio", ("cf1", "cf2")),
    ]
    # per drone the last spec wins: the radio, whose failsafe timing the station uses
    assert {d: s.kind for s in specs for d in s.drone_ids} == {"cf1": "radio", "cf2": "radio"}
    argv = worker_argv(specs[0], "f.yaml")
    assert argv[1:3] == ["-m", "drones.mocap"] and "--worker" in argv
    doc = fleet_doc()
    del doc["mocap"]
    assert [s.kind for s in plan_workers(parse_fleet(doc))] == ["radio"]  # no section, no bridge


def test_bridge_acl_puts_only_its_drones_states_and_its_frames():
    acl = acl_rules("lab", {"radio0": ["cf1", "cf2"], "radio1": ["cf3"]},
                    bridges={"mocap": ["cf1", "cf2"]})  # fmt: skip
    rules = {r["id"]: r for r in acl["rules"]}
    policy = next(p for p in acl["policies"] if p["subjects"] == ["bridge-mocap"])
    puts = [rules[r] for r in policy["rules"] if "put" in rules[r]["messages"]]
    assert len(puts) == 1 and puts[0]["flows"] == ["ingress"]
    assert puts[0]["key_exprs"] == ["swarm/lab/cf1/state", "swarm/lab/cf2/state",
                                    "swarm/lab/@worker/mocap/states"]  # fmt: skip
    # and the radio worker may now receive its own drones' states (to forward them), and the
    # bridge's frames (all its drones': the worker keeps its own)
    bridged = ["swarm/lab/cf1/state", "swarm/lab/cf2/state", "swarm/lab/@worker/mocap/states"]
    assert rules["worker-radio0-bridged"]["key_exprs"] == bridged
    assert rules["worker-radio0-bridged"]["flows"] == ["egress"]
    assert rules["worker-radio0-states"]["key_exprs"] == bridged
    assert "worker-radio1-bridged" not in rules  # cf3 is not bridged: its worker gets none
    # the radio worker no longer puts its bridged drones' states: only the bridge does
    assert rules["worker-radio0-put"]["key_exprs"] == [
        "swarm/lab/cf1/status",
        "swarm/lab/cf2/status",
        "swarm/lab/@worker/radio0/states",
    ]
    assert "swarm/lab/cf3/state" in rules["worker-radio1-put"]["key_exprs"]
    with pytest.raises(ValueError, match="both bridges"):
        acl_rules("lab", {"radio0": ["cf1"]}, bridges={"m1": ["cf1"], "m2": ["cf1"]})
    with pytest.raises(ValueError, match="cannot be both"):
        acl_rules("lab", {"mocap": ["cf1"]}, bridges={"mocap": ["cf1"]})


def _run_mock_bridge(bridge: MocapBridge, cfg: dict[str, str], n: int):
    """Run the bridge on libmotioncapture's mock until ``n`` messages came; (States on the
    per-drone keys, StateFrames on the bridge's key, liveliness changes)."""
    mc = open_system("mock", cfg)
    bus = MemoryBus()
    got: list[State] = []
    frames: list[StateFrame] = []
    alive: list[tuple[str, bool]] = []
    bus.watch_liveliness(worker_alive_key("lab", "*"), lambda k, a: alive.append((k, a)))
    subs = [
        bus.subscribe(state_key("lab", "*"), lambda k, p: got.append(decode(State, p))),
        bus.subscribe(worker_states_key("lab", "*"),
                      lambda k, p: frames.append(decode(StateFrame, p))),
    ]  # fmt: skip
    stop = threading.Event()
    t = threading.Thread(target=run_bridge, args=("lab", bridge, mc, bus, stop), daemon=True)
    t.start()
    deadline = time.monotonic() + 5.0
    while len(got) + len(frames) < n and time.monotonic() < deadline:
        time.sleep(0.01)
    stop.set()
    t.join(2.0)
    for s in subs:
        s.undeclare()
    assert not t.is_alive()
    return got, frames, alive


def test_bridge_on_libmotioncapture_mock_publishes_one_frame_per_frame_read():
    fleet = parse_fleet(fleet_doc(rate_hz=100))
    system, cfg = connect_config(fleet)
    assert system == "mock" and "cf2.body(1.0,0.0,0.0,1,0,0,0)" in cfg["rigid_bodies"]
    cfg["rigid_bodies"] += ";cf3(2.0,1.0,0.5,1,0,0,0)"
    # a drone whose body the system does not have: reported lost, never published
    cfg["rigid_bodies"] = cfg["rigid_bodies"].replace("cf1(", "other(")
    bridge = MocapBridge([BridgeDrone("cf1", "cf1"), BridgeDrone("cf2", "cf2.body"),
                          BridgeDrone("cf3", "cf3")])  # fmt: skip
    got, frames, alive = _run_mock_bridge(bridge, cfg, 50)
    assert got == [] and len(frames) >= 50  # several drones: frames only, on its own key
    assert len(frames) == bridge.frames  # one StateFrame per motion-capture frame read
    assert {f.worker for f in frames} == {"mocap"}
    assert all(f.drones == ("cf2", "cf3") for f in frames)  # cf1's body is not in the system
    assert [f.seq for f in frames] == list(range(1, len(frames) + 1))
    assert bridge.lost == {"cf1"}
    cf2, cf3 = frames[-1].states()
    np.testing.assert_allclose(cf2.pos_m, (1.0, 0.0, 0.0))
    np.testing.assert_allclose(cf3.pos_m, (2.0, 1.0, 0.5))
    assert cf2.vel_mps == (0.0, 0.0, 0.0) and cf2.yaw_rad == 0.0
    assert alive[0] == ("swarm/lab/@alive/mocap", True) and alive[-1][1] is False


def test_a_bridge_of_one_drone_keeps_its_per_drone_state_key():
    fleet = parse_fleet(fleet_doc(rate_hz=100))
    _, cfg = connect_config(fleet)
    bridge = MocapBridge([BridgeDrone("cf2", "cf2.body")])
    got, frames, _ = _run_mock_bridge(bridge, cfg, 50)
    assert frames == [] and len(got) >= 50
    assert {s.drone for s in got} == {"cf2"} and len(got) == bridge.frames
    np.testing.assert_allclose(got[-1].pos_m, (1.0, 0.0, 0.0))


def test_a_frame_of_many_bodies_is_chunked_into_frames_of_at_most_max_frame_drones():
    n = MAX_FRAME_DRONES + 3
    bridge = MocapBridge([BridgeDrone(f"d{k}", f"b{k}") for k in range(n)], sender="bc")
    bodies = {f"b{k}": ((0.01 * k, 0.0, 1.0), (1.0, 0.0, 0.0, 0.0)) for k in range(n)}
    del bodies["b7"]  # occluded: left out of its frame
    states, _, _ = bridge.on_frame(1_000 * MS, bodies, wall_ns=5)
    first, second = bridge.state_frames(states, "mocap")
    assert len(first.drones) == MAX_FRAME_DRONES and len(second.drones) == n - 1 - MAX_FRAME_DRONES
    assert (first.seq, second.seq) == (1, 2) and first.stamp_ns == second.stamp_ns == 5
    assert "d7" not in first.drones + second.drones
    assert [s.model_dump() for s in first.states() + second.states()] == [
        s.model_dump() | {"seq": 1 if k < MAX_FRAME_DRONES else 2} for k, s in enumerate(states)
    ]  # the same states, row for row (the frame's seq replaces the States')
    assert len(encode(first)) <= MAX_PAYLOAD_BYTES


def test_unknown_system_fails_naming_it():
    with pytest.raises(StationError, match="motion capture vicon2 at 'h': Unknown"):
        open_system("vicon2", {"hostname": "h"})


# --- a real bridge process behind the station's secured router ------------------------------


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.integration
def test_bridge_process_publishes_through_the_acl_and_may_put_nothing_else(tmp_path):
    """``python -m drones.mocap`` as ``station up`` starts it (its spec, argv and credentials),
    on the mock system: the station's router receives both drones' states (one frame per
    motion-capture frame: it serves two); the radio worker (user radio0) receives them too;
    the bridge's user cannot put a setpoint."""
    doc = fleet_doc(rate_hz=50)
    doc["zenoh"] = {"mode": "router", "listen": [f"tcp/127.0.0.1:{free_port()}"],
                    "lease_ms": 1000}  # fmt: skip
    path = tmp_path / "fleet.yaml"
    path.write_text(yaml.safe_dump(doc))
    fleet = load_fleet(path)
    specs = plan_workers(fleet)
    workers = {s.name: s.drone_ids for s in specs}
    creds = fleet_credentials(fleet, workers, tmp_path / "run")
    states: dict[str, State] = {}
    worker_states: list[str] = []
    setpoints: list[bytes] = []
    log = open(tmp_path / "mocap.log", "wb")  # noqa: SIM115 (closed below)
    with ZenohBus(fleet.zenoh, station_security(fleet, workers, creds)) as station:

        def on_state(key: str, payload: bytes) -> None:
            st = decode(State, payload)
            if st.sender == "ee":
                heard_marked.append(st)

        def on_frame(key: str, payload: bytes) -> None:
            states.update({s.drone: s for s in decode(StateFrame, payload).states()})

        heard_marked: list[State] = []
        station.subscribe(state_key("lab", "*"), on_state)
        station.subscribe(worker_states_key("lab", "*"), on_frame)
        station.subscribe(setpoint_key("lab", "*"), lambda k, p: setpoints.append(p))
        with ZenohBus(
            fleet.zenoh.client_of(), worker_security(fleet, "radio0", creds.files["radio0"])
        ) as radio:
            radio.subscribe(worker_states_key("lab", "mocap"),
                            lambda k, p: worker_states.append(k))  # fmt: skip
            proc = subprocess.Popen(worker_argv(specs[0], str(path), creds.files["mocap"]),
                                    stdout=log, stderr=subprocess.STDOUT, cwd=REPO)  # fmt: skip
            try:
                deadline = time.monotonic() + 20.0
                while time.monotonic() < deadline and not (
                    {"cf1", "cf2"} <= states.keys() and worker_states
                ):
                    assert proc.poll() is None, (tmp_path / "mocap.log").read_text()
                    time.sleep(0.02)
                assert {"cf1", "cf2"} <= states.keys(), (tmp_path / "mocap.log").read_text()
                np.testing.assert_allclose(states["cf1"].pos_m, (0.25, -0.5, 0.0))
                np.testing.assert_allclose(states["cf2"].pos_m, (1.0, 0.0, 0.0))
                assert worker_states  # the radio worker hears its drones' bridge frames
                # the bridge's user: its drones' states go through, a setpoint does not
                marked = State(seq=1, sender="ee", stamp_ns=1, drone="cf1", pos_m=(0, 0, 9),
                               vel_mps=(0, 0, 0), yaw_rad=0.0)  # fmt: skip
                with ZenohBus(
                    fleet.zenoh.client_of(), worker_security(fleet, "mocap", creds.files["mocap"])
                ) as rogue:
                    deadline = time.monotonic() + 5.0
                    while not heard_marked and time.monotonic() < deadline:
                        rogue.publish(setpoint_key("lab", "cf1"), b"x")
                        rogue.publish(state_key("lab", "cf1"), encode(marked))
                        time.sleep(0.01)
                assert heard_marked, "the bridge user's own state put never arrived"
                assert setpoints == []
            finally:
                proc.send_signal(signal.SIGTERM)
                try:
                    assert proc.wait(5.0) == 0
                finally:
                    if proc.poll() is None:
                        proc.kill()
                        proc.wait()
                    log.close()
    remove_run_credentials(creds)

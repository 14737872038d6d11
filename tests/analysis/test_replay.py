"""Replay of station logs: summary numbers, controller re-run, truncated files, republishing.

The logs are written with the real Recorder by a small closed loop (the real tracking controller
on a double-integrator plant, states at 100 Hz, ticks at 10 Hz); the expected numbers are
computed here from the generator's own lists, in plain Python, not by the replay code.
"""

from __future__ import annotations

import json
import math
import os
import re
import socket
import subprocess
import sys
import threading
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from station import messages as m
from station.analysis import check as checking
from station.analysis import logs as replay
from station.analysis import publish as publishing
from station.analysis import summary
from station.cli.main import main
from station.io import mcap_read
from station.io import recorder as rec

TIMEOUT_S = 10.0
BASE_NS = 1_700_000_000_000_000_000  # wall-clock-like stamps: int64 ns, not float-safe
STATE_DT_NS = 10_000_000  # 100 Hz
TICK_NS = 100_000_000  # 10 Hz
TICK_OFFSET_NS = 3_000_000  # ticks fall between two states: the error is interpolated
LATENCY_NS = 2_000_000  # a state is logged 2 ms after its stamp
COMPUTE_NS = 500_000  # a setpoint is logged 0.5 ms after its tick
G = 9.81
HORIZON = 5

FLEET_YAML = """\
name: replaytest
controller:
  horizon: 5
mission:
  takeoff_height_m: 1.0
  trajectory:
    shape: setpoint
    targets_m: {cf1: [0.4, 0.3, 1.2], cf2: [-0.3, 0.5, 0.9]}
    hold_s: 2.0
drones:
  - {kind: sim, id: cf1, initial_pos_m: [0.0, 0.0, 0.0]}
  - {kind: sim, id: cf2, initial_pos_m: [0.5, 0.0, 0.0]}
"""
DRONES = ("cf1", "cf2")
START = np.array([[0.0, 0.0, 1.0], [0.5, 0.0, 1.0]])
TARGET = np.array([[0.4, 0.3, 1.2], [-0.3, 0.5, 0.9]])
OFFSET = np.array([0.12, -0.05, 0.08])  # the drones start off their reference


def reference():
    from trajectories import setpoint

    # 6 s: at Np = 5 a faster transfer (smaller tracking box) hit a synthesis failure
    return setpoint(START, TARGET, duration_s=6.0).with_drone_ids(DRONES)


def controller(fleet=None, drone_ids=None):
    from station.control.tracking import TrackingController

    return TrackingController.from_reference(reference(), horizon=HORIZON)


@dataclass
class Truth:
    """What the generator wrote, in plain lists (the test's independent record)."""

    states: dict = field(default_factory=lambda: {d: [] for d in DRONES})  # (stamp, pos)
    refs: dict = field(default_factory=lambda: {d: [] for d in DRONES})  # (stamp, pos)
    setpoints: dict = field(default_factory=lambda: {d: [] for d in DRONES})  # (u, mode)
    modes: list = field(default_factory=list)
    first_log_ns: int = 0
    last_log_ns: int = 0
    n_messages: int = 0
    ticks: int = 0
    law_keys: tuple = ()
    dead_reckoned: int = 0


def write_log(
    path: Path,
    duration_s: float = 3.0,
    *,
    tamper=None,
    laws=None,
    chunk_size: int = rec.CHUNK_SIZE,
    malformed: bool = True,
    worker_dies: bool = False,
    inputs: bool = False,
    dist_z_mps2: float = 0.0,
) -> Truth:
    """A closed-loop run of two drones recorded as the station records one.

    ``tamper(drone, tick, setpoint) -> setpoint`` alters what is recorded (not what is flown).
    ``worker_dies``: cf2's states stop when it is put on hold; once its newest state is older
    than ``stale_state_s`` (0.3 s) the station flies it on a dead-reckoned state, which is not
    in the log. ``inputs``: the proposed ``/<drone>/input`` record of what was fed to the
    controller is written each tick. ``dist_z_mps2``: the station compensates that hover-thrust
    estimate (it feeds the controller the reference input minus it, and records it in the
    input record only).
    """
    ctrl = controller()
    ref = reference()
    truth = Truth(law_keys=ctrl.law_keys)
    n_ticks = int(round(duration_s / 0.1))
    pos = START + OFFSET
    vel = np.zeros((2, 3))
    v_applied = np.zeros((2, 3))
    events: list[tuple[int, str, object, str]] = []  # (log_ns, topic, msg, schema)
    state_seq = 0
    hold_from = n_ticks - 8  # cf2 is put on hold (a fault) for the last 8 ticks
    hold_pos = None
    n_states = n_ticks * 10
    last: dict[int, tuple[int, np.ndarray, np.ndarray]] = {}  # newest logged state per drone
    for j in range(n_states):
        stamp = BASE_NS + j * STATE_DT_NS
        for i, d in enumerate(DRONES):
            if worker_dies and i == 1 and j >= hold_from * 10:
                continue
            last[i] = (stamp + LATENCY_NS, pos[i].copy(), vel[i].copy())
            st = m.State(
                seq=state_seq,
                stamp_ns=stamp,
                drone=d,
                pos_m=tuple(pos[i]),
                vel_mps=tuple(vel[i]),
                yaw_rad=0.1 * (i + 1),
            )
            state_seq += 1
            events.append((stamp + LATENCY_NS, rec.drone_topic(d, "state"), m.encode(st), "State"))
            events.append(
                (
                    stamp + LATENCY_NS,
                    rec.drone_topic(d, "pose"),
                    rec.pose_record(stamp, pos[i], 0.1 * (i + 1)),
                    "foxglove.PoseInFrame",
                )
            )
            truth.states[d].append((stamp, pos[i].copy()))
        if j % 10 == 0:
            k = j // 10
            tick = stamp + TICK_OFFSET_NS
            rs = ref.evaluate([k * 0.1])
            rp, rv, ra = rs.pos_m[:, 0], rs.vel_mps[:, 0], rs.acc_mps2[:, 0]
            modes = ["waiting" if k < 2 else "tracking" for _ in DRONES]
            if k >= hold_from:
                modes[1] = "hold"
                if hold_pos is None:
                    hold_pos = pos[1].copy()
                rp, rv, ra = rp.copy(), rv.copy(), ra.copy()
                rp[1], rv[1], ra[1] = hold_pos, 0.0, 0.0
            for i, d in enumerate(DRONES):
                change = None
                if k == 0:
                    change = ("waiting", "start")
                elif k == 2:
                    change = ("tracking", "reference started")
                elif k == hold_from and i == 1:
                    change = ("hold", "stale state (test fault)")
                if change:
                    events.append(
                        (tick, rec.drone_topic(d, "mode"), rec.mode_record(tick, *change), "Mode")
                    )
                    truth.modes.append((d, tick, *change))
            # the station's latest-value read at the tick: the newest state logged before it
            fed_pos = np.array([last[i][1] for i in range(2)])
            fed_vel = np.array([last[i][2] for i in range(2)])
            dead = [tick - last[i][0] > 0.3e9 for i in range(2)]
            for i in range(2):
                if dead[i]:  # some dead-reckoned state: not the logged one
                    fed_pos[i] += 0.01 * (k - hold_from)
            dist = np.array([0.0, 0.0, dist_z_mps2])
            out = ctrl.step(fed_pos, fed_vel, [0.1, 0.2], rp, rv, ra - dist)
            if inputs:
                for i, d in enumerate(DRONES):
                    events.append(
                        (
                            tick,
                            f"/{d}/input",
                            rec.input_record(
                                tick, fed_pos[i], fed_vel[i], 0.1 * (i + 1), dead[i], dist_mps2=dist
                            ),  # fmt: skip
                            "Input",
                        )
                    )
            truth.dead_reckoned += sum(dead)
            for i, d in enumerate(DRONES):
                if modes[i] == "waiting":
                    u, v = (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
                else:
                    u, v = tuple(out.u[i]), tuple(out.v_mps2[i])
                v_applied[i] = v
                sp = m.Setpoint(
                    seq=k,
                    stamp_ns=tick,
                    drone=d,
                    thrust_mps2=u[0],
                    roll_rad=u[1],
                    pitch_rad=u[2],
                    yawrate_rad_s=0.0,
                    v_mps2=v,
                    mode=modes[i],
                )
                if tamper is not None:
                    sp = tamper(d, k, sp)
                events.append(
                    (
                        tick,
                        rec.drone_topic(d, "reference"),
                        rec.reference_record(tick, rp[i], rv[i], ra[i]),
                        "Reference",
                    )
                )
                events.append(
                    (tick + COMPUTE_NS, rec.drone_topic(d, "setpoint"), m.encode(sp), "Setpoint")
                )
                truth.refs[d].append((tick, rp[i].copy()))
                truth.setpoints[d].append(((sp.thrust_mps2, sp.roll_rad, sp.pitch_rad), sp.mode))
            seq = k if k < 15 else k + 1  # one tick number skipped: a missed tick
            overrun = k == 7
            events.append(
                (
                    tick + COMPUTE_NS,
                    rec.TICK_TOPIC,
                    rec.tick_record(tick, seq, 0.2 + 0.01 * k, overrun, int(k >= 7), 2),
                    "Tick",
                )
            )
            truth.ticks += 1
        # the plant: a double integrator under the flat input last sent (zero-order hold)
        dt = STATE_DT_NS * 1e-9
        pos = pos + vel * dt + 0.5 * v_applied * dt**2
        vel = vel + v_applied * dt
    if malformed:
        # a state with a NaN: stored as null by the recorder, invalid on reading
        bad = {
            "v": 1,
            "seq": 10**6,
            "stamp_ns": BASE_NS + 5,
            "drone": "cf1",
            "pos_m": [math.nan, 0.0, 1.0],
            "vel_mps": [0.0, 0.0, 0.0],
            "yaw_rad": 0.0,
        }
        events.append(
            (BASE_NS + 5 * STATE_DT_NS + 1, rec.drone_topic("cf1", "state"), bad, "State")
        )
    events.sort(key=lambda e: e[0])
    meta = rec.run_metadata(
        FLEET_YAML, laws if laws is not None else dict(zip("xyz", ctrl.law_keys, strict=True))
    )
    with rec.Recorder(path, meta, chunk_size=chunk_size) as r:
        for log_ns, topic, msg, schema in events:
            r.write(topic, msg, log_ns, schema)
    truth.first_log_ns = events[0][0]
    truth.last_log_ns = events[-1][0]
    truth.n_messages = len(events)
    return truth


@pytest.fixture(scope="module")
def honest(cache, tmp_path_factory):
    path = tmp_path_factory.mktemp("logs") / "honest.mcap"
    return path, write_log(path)


# --- summary ----------------------------------------------------------------------------------


def expected_rms(states: list, refs: list) -> list[float]:
    """Plain-Python RMS per axis of (state interpolated at each reference time) - reference.

    states, refs : ``(stamp_ns, pos)`` lists; references outside the states' span are left out.
    """
    states = sorted(states, key=lambda x: x[0])
    sq = [0.0, 0.0, 0.0]
    n = 0
    for t, rp in refs:
        if not states[0][0] <= t <= states[-1][0]:
            continue
        for (t0, p0), (t1, p1) in zip(states, states[1:], strict=False):
            if t0 <= t <= t1:
                a = (t - t0) / (t1 - t0)
                for k in range(3):
                    e = (1 - a) * p0[k] + a * p1[k] - rp[k]
                    sq[k] += e * e
                n += 1
                break
    return [math.sqrt(x / n) for x in sq]


def airborne_refs(truth: Truth, drone: str) -> list:
    """The references of the ticks whose setpoint has an airborne mode (not waiting)."""
    return [
        r
        for r, (_, mode) in zip(truth.refs[drone], truth.setpoints[drone], strict=True)
        if mode != "waiting"
    ]


def test_summary_numbers_match_an_independent_computation(honest):
    path, truth = honest
    s = summary.summarize(replay.load_log(path))
    assert s["fleet"] == "replaytest" and s["drones"] == list(DRONES)
    assert s["truncated"] is False and s["end_reason"] == "complete"
    assert s["messages"] == truth.n_messages
    assert s["duration_s"] == pytest.approx((truth.last_log_ns - truth.first_log_ns) * 1e-9)
    assert s["time_base"] == "stamp"
    tmax, eps = 1.42 * G, 0.1745  # the fleet defaults (tmax_g <= PWM_MAX / hover_pwm)
    assert s["limits"]["source"] == "fleet"
    for d in DRONES:
        got = s["per_drone"][d]
        # RMS over ~30 samples of numbers ~0.1 m: both sides sum the same squares in a
        # different order, so they agree to a few ulps; 1e-12 m is far below any real error
        np.testing.assert_allclose(
            [got["rms_m"][a] for a in "xyz"],
            expected_rms(truth.states[d], airborne_refs(truth, d)),
            rtol=0,
            atol=1e-12,
        )
        # every reference lies inside the states' span; the 2 waiting ticks are left out
        assert got["samples"] == truth.ticks - 2
        us = [u for u, _ in truth.setpoints[d]]
        use = got["input_use"]
        assert use["thrust"]["max"] == pytest.approx(max(u[0] for u in us) / tmax, rel=1e-15)
        assert use["roll"]["max"] == pytest.approx(max(abs(u[1]) for u in us) / eps, rel=1e-15)
        assert use["pitch"]["max"] == pytest.approx(max(abs(u[2]) for u in us) / eps, rel=1e-15)
        assert [(x["mode"], x["reason"]) for x in got["modes"]] == [
            (mode, why) for dd, _, mode, why in truth.modes if dd == d
        ]
    assert s["per_drone"]["cf1"]["rms_m"]["x"] > 0.01  # the start offset is felt
    assert [(f["drone"], f["mode"]) for f in s["faults"]] == [("cf2", "hold")]
    t = s["ticks"]
    assert t["count"] == truth.ticks and t["overruns"] == 1 and t["overrun_ticks"] == 1
    assert t["missed_seq"] == 1
    assert t["compute_ms"]["max"] == pytest.approx(0.2 + 0.01 * (truth.ticks - 1))
    assert s["malformed"]["total"] == 1 and s["malformed"]["by_topic"] == {"/cf1/state": 1}


def test_interpolation_and_log_time_base():
    """Linear motion: the interpolated error is exact, on either time base."""
    d = replay.DroneLog(
        drone="a",
        state_t_ns=np.array([0, 10, 20], dtype=np.int64) + BASE_NS,
        state_log_ns=np.array([5, 15, 25], dtype=np.int64),
        state_seq=np.arange(3),
        state_pos_m=np.array([[0.0, 0, 0], [1, 2, 3], [2, 4, 6]]),
        state_vel_mps=np.zeros((3, 3)),
        state_yaw_rad=np.zeros(3),
        ref_t_ns=np.array([-1, 5, 20, 21], dtype=np.int64) + BASE_NS,
        ref_log_ns=np.array([4, 10, 25, 26], dtype=np.int64),
        ref_pos_m=np.zeros((4, 3)),
        ref_vel_mps=np.zeros((4, 3)),
        ref_acc_mps2=np.zeros((4, 3)),
        sp_t_ns=np.zeros(0, dtype=np.int64),
        sp_log_ns=np.zeros(0, dtype=np.int64),
        sp_seq=np.zeros(0, dtype=np.int64),
        sp_u=np.zeros((0, 3)),
        sp_yawrate_rad_s=np.zeros(0),
        sp_v_mps2=np.zeros((0, 3)),
        sp_mode=[],
        modes=[],
    )
    t, err = summary.tracking_error(d, "stamp")
    assert (t - BASE_NS).tolist() == [5, 20]
    np.testing.assert_allclose(err, [[0.5, 1.0, 1.5], [2, 4, 6]], rtol=0, atol=1e-15)
    t, err = summary.tracking_error(d, "log")
    assert t.tolist() == [10, 25]
    np.testing.assert_allclose(err, [[0.5, 1.0, 1.5], [2, 4, 6]], rtol=0, atol=1e-15)


# --- check ------------------------------------------------------------------------------------


def test_check_passes_on_an_honest_log(honest):
    path, truth = honest
    res = checking.check(replay.load_log(path), factory=controller)
    assert res.ok, res.problems
    assert res.laws_ok
    # every setpoint of a controlled mode: both drones, all ticks after the 2 waiting ones
    assert res.compared == 2 * (truth.ticks - 2) and res.unmatched == 0
    # same code, same inputs (JSON keeps floats exactly), same law file: bit-identical
    assert max(res.max_abs.values()) == 0.0


def test_check_fails_on_altered_setpoints(cache, tmp_path):
    def tamper(drone, k, sp):
        if drone == "cf2" and k == 12:
            return sp.model_copy(update={"roll_rad": sp.roll_rad + 1e-6})
        return sp

    path = tmp_path / "altered.mcap"
    write_log(path, tamper=tamper)
    res = checking.check(replay.load_log(path), factory=controller)
    assert not res.ok and res.laws_ok and res.exceed == 1
    assert res.worst["drone"] == "cf2" and res.worst["quantity"] == "roll"
    assert res.max_abs["roll"] == pytest.approx(1e-6, rel=1e-6)  # the alteration, found
    assert res.max_abs["thrust"] == 0.0


def test_check_fails_when_the_law_hashes_differ(cache, tmp_path):
    path = tmp_path / "otherlaw.mcap"
    write_log(path, 1.0, laws={"x": "0" * 16, "y": "1" * 16, "z": "2" * 16})
    res = checking.check(replay.load_log(path), factory=controller)
    assert not res.ok and not res.laws_ok and res.exceed == 0
    assert any("law hashes differ" in p for p in res.problems)


@pytest.fixture
def input_schema():
    """The recorder knows the ``Input`` schema of ``/<drone>/input``."""
    assert "Input" in rec.SCHEMAS


def test_check_skips_dead_reckoned_setpoints_it_cannot_reproduce(cache, tmp_path):
    path = tmp_path / "dead.mcap"
    truth = write_log(path, worker_dies=True)
    assert truth.dead_reckoned >= 3
    res = checking.check(replay.load_log(path), factory=controller)
    assert res.ok, res.problems
    assert res.skipped == truth.dead_reckoned and res.explicit == 0
    assert any("dead-reckoned" in n for n in res.notes) and not res.problems
    assert max(res.max_abs.values()) == 0.0


def test_check_with_recorded_inputs_reproduces_dead_reckoned_setpoints(
    cache, tmp_path, input_schema
):
    path = tmp_path / "inputs.mcap"
    truth = write_log(path, worker_dies=True, inputs=True)
    res = checking.check(replay.load_log(path), factory=controller)
    assert res.ok, res.problems
    assert res.skipped == 0 and res.compared == res.explicit == 2 * (truth.ticks - 2)
    assert max(res.max_abs.values()) == 0.0

    def tamper(drone, k, sp):  # a dead-reckoned tick: only the recorded input can catch it
        if drone == "cf2" and k == truth.ticks - 1:
            return sp.model_copy(update={"thrust_mps2": sp.thrust_mps2 + 1e-7})
        return sp

    write_log(path, worker_dies=True, inputs=True, tamper=tamper)
    res = checking.check(replay.load_log(path), factory=controller)
    assert not res.ok and res.exceed == 1 and res.worst["quantity"] == "thrust"


def test_check_applies_the_recorded_hover_estimate(cache, tmp_path, input_schema):
    path = tmp_path / "estimate.mcap"
    truth = write_log(path, inputs=True, dist_z_mps2=-0.7)
    log = replay.load_log(path)
    assert {tuple(v) for v in log.drones["cf1"].input_dist.values()} == {(0.0, 0.0, -0.7)}
    # the summary shows it (in g: the z component over g)
    got = summary.summarize(log)["per_drone"]["cf1"]["hover_estimate_g"]
    assert got == pytest.approx(-0.7 / 9.81, rel=1e-12)
    res = checking.check(log, factory=controller)
    assert res.ok, res.problems
    assert res.compared == res.explicit == 2 * (truth.ticks - 2)
    assert max(res.max_abs.values()) == 0.0
    # the same setpoints without the estimate in the record: every one differs
    write_log(path, inputs=True)
    plain = replay.load_log(path)
    for d in plain.drones.values():
        d.input_dist = {t: (0.0, 0.0, -0.7) for t in d.input_dist}
    assert not checking.check(plain, factory=controller).ok


# --- truncated files --------------------------------------------------------------------------


def test_truncated_log_is_summarized_and_says_where_it_ends(cache, tmp_path):
    full = tmp_path / "full.mcap"
    truth = write_log(full, 3.0, chunk_size=4096)  # small chunks: a cut keeps most of them
    cut = tmp_path / "cut.mcap"
    data = full.read_bytes()
    cut.write_bytes(data[: int(len(data) * 0.6)])  # mid-chunk, summary and footer gone
    log = replay.load_log(cut)
    s = summary.summarize(log)
    assert s["truncated"] is True and s["end_reason"] != "complete"
    assert 0 < s["messages"] < truth.n_messages
    assert truth.first_log_ns < s["last_message_ns"] < truth.last_log_ns
    assert s["duration_s"] == pytest.approx((s["last_message_ns"] - truth.first_log_ns) * 1e-9)
    # what is there is analysed: the drones, their error and their inputs
    assert s["drones"] == list(DRONES)
    assert all(s["per_drone"][d]["samples"] > 5 for d in DRONES)
    assert checking.check(log, factory=controller).ok  # the complete records re-run exactly
    # the CLI says so, in text and JSON
    r = run_cli(["replay", str(cut)])
    assert r.returncode == 0, r.stderr
    assert "CUT SHORT" in r.stdout and "ends at" in r.stdout
    r = run_cli(["replay", str(cut), "--json"])
    out = json.loads(r.stdout)
    assert out["truncated"] is True and out["last_message_ns"] == s["last_message_ns"]


def test_not_an_mcap_file_is_an_error(tmp_path):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"hello")
    assert main(["replay", str(bad)]) == 1
    assert main(["replay", str(tmp_path / "missing.mcap")]) == 1


# --- CLI --------------------------------------------------------------------------------------


def run_cli(args, env=None):
    return subprocess.run(
        [sys.executable, "-m", "station.cli.main", *args],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, **(env or {})},
    )


def test_cli_text_and_json(honest, capsys):
    path, truth = honest
    assert main(["replay", str(path), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["messages"] == truth.n_messages and out["truncated"] is False
    assert main(["replay", str(path)]) == 0
    text = capsys.readouterr().out
    for word in (
        "replaytest",
        "rms_x_cm",
        "T/Tmax",
        "overruns 1",
        "missed 1",
        "malformed 1",
        "stale state (test fault)",
    ):
        assert word in text


# --- publish ----------------------------------------------------------------------------------


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.mark.integration
def test_publish_delivers_to_a_zenoh_subscriber(honest, capsys):
    from station.config import ZenohSettings
    from station.io.bus import ZenohBus

    path, truth = honest
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    got: dict[str, int] = {}
    lock = threading.Lock()
    done = threading.Event()
    states: list[m.State] = []

    def on_sample(key: str, payload: bytes) -> None:
        with lock:
            got[key] = got.get(key, 0) + 1
            if key.endswith("/cf1/state") and len(states) < 3:
                states.append(m.decode(m.State, payload))
            if sum(got.values()) >= truth.n_messages:
                done.set()

    with ZenohBus(ZenohSettings(mode="router", listen=[endpoint])) as sub_bus:
        sub_bus.subscribe("swarm/replaytest-replay/**", on_sample)
        # "**" never matches a verbatim "@" chunk: the station topics need their own
        sub_bus.subscribe("swarm/replaytest-replay/@station/*", on_sample)
        # rate 30: the 3 s log in ~0.1 s, through its real deadlines
        assert (
            main(
                ["replay", str(path), "--publish", "--rate", "30", "--connect", endpoint, "--json"]
            )
            == 0
        )
        assert done.wait(TIMEOUT_S), sorted(got.items())
    out = json.loads(capsys.readouterr().out)["publish"]
    assert out["published"] == truth.n_messages and out["fleet"] == "replaytest-replay"
    span_s = (truth.last_log_ns - truth.first_log_ns) * 1e-9
    assert out["seconds"] >= span_s / 30 - 1e-3  # deadlines: never faster than scaled time
    assert got["swarm/replaytest-replay/cf1/state"] == 10 * truth.ticks + 1  # the bad one too
    assert got["swarm/replaytest-replay/cf2/setpoint"] == truth.ticks
    assert got["swarm/replaytest-replay/@station/tick"] == truth.ticks
    assert states[0].drone == "cf1"  # wire payloads decode as wire messages


def test_wire_keys():
    assert publishing.wire_key("f", "/cf1/state") == "swarm/f/cf1/state"
    assert publishing.wire_key("f", "/cf1/pose") == "swarm/f/cf1/pose"
    assert publishing.wire_key("f", "/station/tick") == "swarm/f/@station/tick"
    assert publishing.wire_key("f", "/odd topic/x") == "swarm/f/@replay/_/x"


# --- a real short simulated run ------------------------------------------------------------

SIM_FLEET = """\
name: simrun
zenoh:
  mode: router
  listen: ["tcp/127.0.0.1:{port}"]
controller:
  horizon: 10
mission:
  takeoff_height_m: 0.4
  trajectory:
    shape: setpoint
    targets_m: {{cf1: [0.1, 0.1, 0.4], cf2: [-0.5, 0.1, 0.4]}}
    hold_s: 0.5
drones:
  - {{kind: sim, id: cf1, initial_pos_m: [0.0, 0.0, 0.0], noise_pos_m: 0.002}}
  - {{kind: sim, id: cf2, initial_pos_m: [-0.5, 0.0, 0.0], noise_pos_m: 0.002}}
sim:
  state_rate_hz: 50
"""


@pytest.fixture(scope="module")
def sim_log(cache, tmp_path_factory):
    """``station up``: two simulated drones take off, land after 1 s (~3 s of flight)."""
    import io

    from station.config import load_fleet
    from station.io.console import Console
    from station.runtime.up import UpOptions, up

    d = tmp_path_factory.mktemp("simrun")
    fleet_path = d / "fleet.yaml"
    fleet_path.write_text(SIM_FLEET.format(port=free_port()))
    out = io.StringIO()
    status = up(
        load_fleet(fleet_path),
        UpOptions(log_dir=d / "logs", duration_s=1.0),
        Console(out, live=False),
    )
    assert status == 0, out.getvalue()
    (log,) = (d / "logs").glob("*.mcap")
    (d / "printed.txt").write_text(out.getvalue())  # the run's closing summary, for comparison
    return log


def raw_messages(path: Path) -> list[tuple[str, int, dict]]:
    """Every message of a complete file, read with the mcap library directly."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        return [
            (c.topic, msg.log_time, json.loads(msg.data))
            for _, c, msg in make_reader(f).iter_messages()
        ]


def frame_states(msgs: list[tuple[str, int, dict]], drone: str) -> list[tuple[int, list]]:
    """``(stamp_ns, pos_m)`` of ``drone`` in the recorded frames (``/@frames/<worker>``)."""
    from station.messages import StateFrame

    out = []
    for t, _, o in msgs:
        if t.startswith("/@frames/") and drone in o["drones"]:
            f = StateFrame.model_validate_json(json.dumps(o))
            out.append((f.stamp_ns, f.rows()[f.drones.index(drone), :3].tolist()))
    return out


@pytest.mark.integration
def test_real_run_summary_and_check(sim_log):
    msgs = raw_messages(sim_log)
    r = run_cli(["replay", str(sim_log), "--check", "--json"])
    assert r.returncode == 0, r.stdout + r.stderr
    s = json.loads(r.stdout)
    assert s["fleet"] == "simrun" and s["drones"] == ["cf1", "cf2"] and not s["truncated"]
    assert s["messages"] == len(msgs)
    airborne = {"takeoff", "tracking", "hold", "landing"}
    for d in ("cf1", "cf2"):
        states = sorted(
            [(o["stamp_ns"], o["pos_m"]) for t, _, o in msgs if t == f"/{d}/state"]
            + frame_states(msgs, d)
        )
        modes = {o["stamp_ns"]: o["mode"] for t, _, o in msgs if t == f"/{d}/setpoint"}
        refs = [(o["stamp_ns"], o["pos_m"]) for t, _, o in msgs if t == f"/{d}/reference"]
        flying = [(t, p) for t, p in refs if modes[t] in airborne]
        # same sums in another order: a few ulps apart, 1e-12 m is far below any real error
        np.testing.assert_allclose(
            [s["per_drone"][d]["rms_m"][a] for a in "xyz"],
            expected_rms(states, flying),
            rtol=0,
            atol=1e-12,
        )
        assert 0 < s["per_drone"][d]["rms_m"]["z"] < 0.1
        assert [m["mode"] for m in s["per_drone"][d]["modes"]] == ["takeoff", "landing", "landed"]
    c = s["check"]
    n_air = sum(1 for t, _, o in msgs if t.endswith("/setpoint") and o["mode"] in airborne)
    assert c["ok"] and c["laws_ok"] and c["compared"] == n_air and c["unmatched"] == 0
    assert max(c["max_abs"].values()) <= checking.CHECK_ATOL
    assert s["ticks"]["count"] >= 25 and s["malformed"]["total"] == 0
    # what the run printed at its end: the same drones, ticks and overruns
    printed = (sim_log.parent.parent / "printed.txt").read_text()
    m = re.search(r"overruns (\d+) of (\d+) ticks", printed)
    assert m, printed
    assert (s["ticks"]["overruns"], s["ticks"]["count"]) == (int(m.group(1)), int(m.group(2)))
    assert re.search(r"fleet simrun, 2 drones", printed)
    for d in ("cf1", "cf2"):
        final = re.search(rf"^\s+{d}\s+(\w+)", printed, re.M)
        assert final and final.group(1) == s["per_drone"][d]["modes"][-1]["mode"]


@pytest.mark.integration
def test_real_run_altered_setpoint_fails_the_check(sim_log, tmp_path):
    from mcap.reader import make_reader
    from mcap.writer import Writer

    altered = tmp_path / "altered.mcap"
    done = False
    with open(sim_log, "rb") as f, open(altered, "wb") as out:
        reader = make_reader(f)
        w = Writer(out)
        w.start()
        for md in reader.iter_metadata():
            w.add_metadata(md.name, dict(md.metadata))
        ids: dict[int, int] = {}
        schemas: dict[int, int] = {}
        for schema, channel, msg in reader.iter_messages():
            if schema.id not in schemas:
                schemas[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in ids:
                ids[channel.id] = w.register_channel(
                    channel.topic, channel.message_encoding, schemas[schema.id]
                )
            data = msg.data
            if channel.topic == "/cf1/setpoint" and not done:
                obj = json.loads(data)
                if obj["mode"] == "landing":
                    obj["pitch_rad"] += 1e-8  # far below anything a drone would notice
                    data, done = json.dumps(obj).encode(), True
            w.add_message(ids[channel.id], msg.log_time, data, msg.publish_time)
        w.finish()
    assert done
    r = run_cli(["replay", str(altered), "--check"])
    assert r.returncode == 1, r.stdout + r.stderr
    assert "check     FAILED" in r.stdout and "pitch" in r.stdout


@pytest.mark.integration
def test_real_run_cut_short(sim_log, tmp_path):
    cut = tmp_path / "cut.mcap"
    data = sim_log.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    full = summary.summarize(replay.load_log(sim_log))
    s = summary.summarize(replay.load_log(cut))
    assert s["truncated"] and not full["truncated"]
    assert 0 < s["messages"] < full["messages"]
    assert s["last_message_ns"] < full["last_message_ns"]
    assert s["drones"] == ["cf1", "cf2"] and s["fleet"] == "simrun"


@pytest.mark.integration
def test_regions_of_a_recorded_fleet(sim_log, tmp_path, capsys):
    """The laws a real run flew with, rebuilt from its log, are the recorded ones."""
    out = tmp_path / "fleet-regions.png"
    assert main(["regions", "--log", str(sim_log), "--plot", str(out), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    recorded = replay.load_log(sim_log).laws
    assert {a: v["key"] for a, v in res["axes"].items()} == {a: recorded[a] for a in "xyz"}
    assert res["horizon"] == 10
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"  # tests/test_plots.py checks PNGs


def test_recover_round_trip(honest, tmp_path):
    """A log rewritten by ``recover`` summarizes to the same numbers."""
    path, truth = honest
    fixed = tmp_path / "fixed.mcap"
    report = mcap_read.recover(path, fixed)
    assert report.messages == truth.n_messages and not report.truncated
    a, b = (summary.summarize(replay.load_log(p)) for p in (path, fixed))
    assert a["per_drone"] == b["per_drone"] and a["ticks"] == b["ticks"]

"""The radio worker through cflib's real classes, over a fake CRTP link (tests/drones/fakecf.py).

cflib's ``Crazyflie`` connects (platform version, log TOC, memories, parameter TOC), its
``Log`` blocks deliver battery and estimate, its ``Commander`` / ``Supervisor`` /
``Localization`` pack the packets, its link-error path reports a lost link; the packets that
reach the fake firmware are decoded with the firmware model's RPYT decoder
(``drones.firmware.RpytDecoder``) to check what would fly.
"""

from __future__ import annotations

import math
import struct
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
import pytest

from drones.cflib_link import CrazyflieConnection
from drones.firmware import RpytDecoder
from drones.radio import DroneLink, RadioDrone, RadioWorker
from drones.thrust import ThrustModel
from station.config import Fleet
from station.control.flat import G_MPS2
from station.io.bus import MemoryBus, ZenohBus
from station.io.security import fleet_credentials, station_security, worker_security
from station.messages import (
    MODES,
    Setpoint,
    SetpointBatch,
    State,
    StateFrame,
    Status,
    decode,
    encode,
    pack_rows,
    setpoint_key,
    state_key,
    station_alive_key,
    status_key,
    worker_setpoints_key,
    worker_states_key,
)
from station.topology import plan_workers
from tests.drones.fakecf import FakeFirmware, register, unregister
from tests.drones.test_firmware import firmware  # the marker, skipped without the bindings

MS = 1_000_000
MODEL = ThrustModel(mass_kg=0.033, hover_pwm=44200)


@pytest.fixture
def fw(request) -> Iterator[FakeFirmware]:
    f = register(FakeFirmware(f"fakecf://{request.node.name}"))
    yield f
    unregister(f)


def sp(seq: int, thrust: float = G_MPS2, mode: str = "tracking", roll: float = 0.0,
       pitch: float = 0.0, yawrate: float = 0.0, sender: str = "5a") -> Setpoint:  # fmt: skip
    return Setpoint(seq=seq, stamp_ns=seq, sender=sender, drone="cf1", thrust_mps2=thrust,
                    roll_rad=roll, pitch_rad=pitch, yawrate_rad_s=yawrate,
                    v_mps2=(0.0, 0.0, 0.0), mode=mode)  # fmt: skip


def wait_for(predicate, timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.005)
    return predicate()


def decoded(fw: FakeFirmware) -> list:
    """Every RPYT packet the fake firmware got, through the firmware's decoder in order."""
    dec = RpytDecoder()
    return [dec.decode(p, k) for k, (_, p) in enumerate(fw.setpoints())]


@pytest.fixture
def conn(fw: FakeFirmware) -> Iterator[CrazyflieConnection]:
    c = CrazyflieConnection(fw.uri, log_estimate=True)
    yield c
    c.close()


def test_cflib_connects_logs_and_sends_what_the_firmware_decodes(fw, conn):
    fw.values.update({"pm.vbat": 3.85, "stateEstimate.z": 0.42, "stabilizer.yaw": 90.0,
                      "stateEstimate.vz": -0.1})  # fmt: skip
    conn.open(5.0)
    assert conn.snapshot()[0] == "up" and fw.connects == 1
    assert wait_for(lambda: conn.snapshot()[1] is not None and conn.take_estimate() is not None)
    assert conn.snapshot()[1] == pytest.approx(3.85, rel=1e-6)  # float32 on the wire
    fw.values["stateEstimate.z"] = 0.5
    assert wait_for(lambda: (e := conn.take_estimate()) is not None and e[0][2] > 0.45)
    pos, vel, yaw = conn.take_estimate() or ((0, 0, 0.5), (0, 0, -0.1), math.pi / 2)
    assert yaw == pytest.approx(math.pi / 2, rel=1e-6)  # degrees on board, radians here
    link = DroneLink("cf1", conn.cf, MODEL)
    link.unlock(0)
    # forward: +x acceleration (positive pitch), a counter-clockwise yaw rate, 1.1 g
    link.on_setpoint(sp(1, thrust=1.1 * G_MPS2, pitch=0.1, roll=-0.05, yawrate=0.3), 1 * MS)
    assert wait_for(lambda: len(fw.setpoints()) >= 2)
    first, fly = decoded(fw)[:2]
    assert first.thrust == 0.0  # the unlock
    assert fly.thrust == MODEL.pwm_from_thrust(1.1 * G_MPS2)  # unlocked: the PWM flies
    assert fly.roll_deg == pytest.approx(math.degrees(-0.05), rel=1e-6)
    # the firmware's legacy frame: a right-handed +pitch arrives as a negative wire pitch
    assert fly.pitch_deg == pytest.approx(-math.degrees(0.1), rel=1e-6)
    # after the decoder's inversion the firmware turns at +0.3 rad/s (counter-clockwise)
    assert -fly.yawrate_deg_s == pytest.approx(-math.degrees(0.3), rel=1e-6)


def test_a_lost_link_is_reported_by_cflib_and_reopened(fw, conn):
    conn.open(5.0)
    fw.go_silent(report=True)
    assert wait_for(lambda: conn.snapshot()[0] == "lost")
    assert "Too many packets lost" in conn.snapshot()[2]
    with pytest.raises(Exception, match="no answer within 0.3 s"):
        conn.open(0.3)  # still off the air: the bounded open gives up
    fw.come_back()
    conn.open(5.0)
    assert conn.snapshot()[0] == "up" and fw.connects == 2


def run_worker(fw: FakeFirmware, drone: RadioDrone, bus: MemoryBus):
    bus.declare_token(station_alive_key("lab", "5a"))  # the station the setpoints come from
    worker = RadioWorker("lab", "radio0", [drone], bus, connect_timeout_s=0.2, retry_s=0.05,
                         connection_factory=lambda d: CrazyflieConnection(
                             fw.uri, log_estimate=d.pose_source == "onboard"),
                         status_hz=20.0)  # fmt: skip
    stop = threading.Event()
    thread = threading.Thread(target=worker.run, args=(stop,), daemon=True)
    thread.start()
    return worker, stop, thread


def statuses(bus: MemoryBus, seen: list[Status]):
    return bus.subscribe(status_key("lab", "cf1"), lambda k, p: seen.append(decode(Status, p)))


def station_sends(bus: MemoryBus, stop: threading.Event, thrust: list[float], sender="5a"):
    """A 10 Hz station thread: airborne setpoints at thrust[0] (0: motors off, stopped)."""

    def loop() -> None:
        seq = 0
        while not stop.wait(0.1):
            seq += 1
            mode = "stopped" if thrust[0] == 0.0 else "tracking"
            bus.publish(setpoint_key("lab", "cf1"),
                        encode(sp(seq, thrust=thrust[0], mode=mode, sender=sender)))  # fmt: skip

    t = threading.Thread(target=loop, daemon=True)
    t.start()
    return t


def test_worker_short_loss_in_flight_resumes_long_one_lands_and_waits_for_motors_off(fw):
    bus = MemoryBus()
    seen: list[Status] = []
    sub = statuses(bus, seen)
    drone = RadioDrone("cf1", fw.uri, 0.033, 44200, pose_source="mocap")
    worker, stop, thread = run_worker(fw, drone, bus)
    station_stop = threading.Event()
    thrust = [1.05 * G_MPS2]
    station = station_sends(bus, station_stop, thrust)
    try:
        assert wait_for(lambda: any(s.thrust > 0 for s in decoded(fw)))
        # a loss of 0.7-1.5 s in flight: cflib reports it, the worker says so
        lost_at = time.monotonic()
        fw.go_silent(report=True)
        assert wait_for(lambda: any(s.link == "lost" for s in seen))
        n_before = len(fw.setpoints())
        time.sleep(0.7)  # the outage itself; reopening adds up to 0.25 s (timeout + retry)
        fw.come_back()
        assert wait_for(lambda: worker.links["cf1"].reconnect_rule != "")
        down_s = time.monotonic() - lost_at
        link = worker.links["cf1"]
        assert link.losses == 1 and "the worker lands it" in link.reconnect_rule, down_s
        assert link.phase in ("landing", "landed")
        # what reached the drone after the reconnect: a levelled descent under hover, then
        # motors off, never the station's 1.05 g again (ignored until it says motors off)
        assert wait_for(lambda: link.phase == "landed", 8.0)
        after = decoded(fw)[n_before:]
        hover = MODEL.pwm_from_thrust(G_MPS2)
        flying = [s for s in after if s.thrust > 0]
        assert flying and all(s.thrust < hover for s in flying)
        assert all(s.roll_deg == 0.0 and s.pitch_deg == 0.0 for s in flying)
        assert after[-1].thrust == 0.0
        assert link.ignored > 0
        # the station says motors off (stopped), then may fly again
        thrust[0] = 0.0
        assert wait_for(lambda: link.phase == "station")
        thrust[0] = 1.05 * G_MPS2
        assert wait_for(lambda: decoded(fw)[-1].thrust == MODEL.pwm_from_thrust(1.05 * G_MPS2))
        assert any("losses=1" in s.detail for s in seen if s.link == "up")
    finally:
        station_stop.set()
        station.join(2.0)
        stop.set()
        thread.join(5.0)
        sub.undeclare()
    assert not thread.is_alive()


def test_worker_loss_over_two_seconds_in_flight_is_a_locked_drone_motors_off(fw):
    bus = MemoryBus()
    drone = RadioDrone("cf1", fw.uri, 0.033, 44200, pose_source="mocap")
    worker, stop, thread = run_worker(fw, drone, bus)
    station_stop = threading.Event()
    station = station_sends(bus, station_stop, [1.05 * G_MPS2])
    try:
        assert wait_for(lambda: any(s.thrust > 0 for s in decoded(fw)))
        fw.go_silent(report=True)
        assert wait_for(lambda: "cf1" in worker.links and not worker.links["cf1"].link_up)
        n_before = len(fw.setpoints())
        time.sleep(2.1)  # past the firmware's 2 s cut: it is Locked on the floor
        fw.come_back()
        link = worker.links["cf1"]
        assert wait_for(lambda: link.reconnect_rule != "")
        assert "locked the drone" in link.reconnect_rule and link.locked
        time.sleep(0.3)  # the station keeps sending 1.05 g meanwhile
        after = decoded(fw)[n_before:]
        assert after and all(s.thrust == 0.0 for s in after)  # keep-alives, motors off
    finally:
        station_stop.set()
        station.join(2.0)
        stop.set()
        thread.join(5.0)


def test_ground_loss_unlocks_again_and_a_short_flying_loss_resumes():

    class Rec:
        def __init__(self) -> None:
            self.calls: list[tuple] = []
            self.commander = self

        def send_setpoint(self, r, p, y, t):
            self.calls.append((r, p, y, t))

        def send_stop_setpoint(self):
            self.calls.append("stop")

    cf = Rec()
    link = DroneLink("cf1", cf, MODEL)
    link.unlock(0)
    link.link_lost(10 * MS)
    assert link.reconnected(Rec(), 500 * MS).startswith("on the ground")
    assert link.cf.calls == [(0.0, 0.0, 0.0, 0)]  # the unlock again (a reboot needs it)
    link.on_setpoint(sp(1, thrust=G_MPS2), 600 * MS)
    link.link_lost(610 * MS)
    link.on_setpoint(sp(2, thrust=1.1 * G_MPS2), 700 * MS)  # the station flies on meanwhile
    fresh = Rec()
    assert "resume" in link.reconnected(fresh, 900 * MS)  # 0.29 s: the firmware held it
    assert fresh.calls[0][3] == MODEL.pwm_from_thrust(G_MPS2)  # the last received, resent
    link.on_setpoint(sp(3, thrust=1.1 * G_MPS2), 950 * MS)
    assert fresh.calls[-1][3] == MODEL.pwm_from_thrust(1.1 * G_MPS2) and link.phase == "station"


def test_worker_forwards_the_bridge_states_as_extpos_and_lands_on_their_altitude(fw):
    bus = MemoryBus()
    drone = RadioDrone("cf1", fw.uri, 0.033, 44200, pose_source="mocap", mocap_bridge=True)
    worker, stop, thread = run_worker(fw, drone, bus)
    z = [0.8]
    bridge_stop = threading.Event()

    def bridge() -> None:  # 100 Hz states, as drones.mocap publishes them
        seq = 0
        while not bridge_stop.wait(0.01):
            seq += 1
            bus.publish(state_key("lab", "cf1"), encode(State(
                seq=seq, sender="bc", stamp_ns=seq, drone="cf1", pos_m=(0.1, -0.2, z[0]),
                vel_mps=(0.0, 0.0, -0.3 if z[0] > 0 else 0.0), yaw_rad=0.0)))  # fmt: skip
            z[0] = max(0.0, z[0] - 0.003) if worker.links.get("cf1") and worker.links[
                "cf1"].phase == "landing" else z[0]  # fmt: skip

    b = threading.Thread(target=bridge, daemon=True)
    b.start()
    try:
        assert wait_for(lambda: len(fw.extpos()) >= 10)
        _, pose = fw.extpos()[-1]
        np.testing.assert_allclose(pose, (0.1, -0.2, 0.8), rtol=1e-6)  # float32 on the wire
        # one station setpoint, then silence: the worker lands it closed loop on the mocap z
        bus.publish(setpoint_key("lab", "cf1"), encode(sp(1, thrust=G_MPS2)))
        # 0.8 m at 3 mm per bridge period is ~2.7 s on a quiet machine; 20 s leaves room for
        # a loaded CI machine where the 10 ms bridge waits stretch (it failed once at 10 s)
        assert wait_for(lambda: worker.links["cf1"].phase == "landed", 20.0)
        assert z[0] <= 0.06  # touchdown judged on the bridge's altitude
        assert worker.links["cf1"].policy._closed_loop  # noqa: SLF001 (closed, not open loop)
    finally:
        bridge_stop.set()
        b.join(2.0)
        stop.set()
        thread.join(5.0)


def test_extpose_packs_a_full_pose_through_cflib(fw, conn):
    conn.open(5.0)
    link = DroneLink("cf1", conn.cf, MODEL)
    link.send_pose((1.0, 2.0, 0.5), (0.0, 0.0, math.sqrt(0.5), math.sqrt(0.5)))
    link.send_pose((1.0, 2.0, 0.5))
    assert wait_for(lambda: fw.extposes() and fw.packets(6, 0))
    np.testing.assert_allclose(fw.extposes()[0][1], (1, 2, 0.5, 0, 0, 0.5**0.5, 0.5**0.5),
                               rtol=1e-6)  # fmt: skip
    assert struct.unpack("<fff", fw.packets(6, 0)[0][1]) == (1.0, 2.0, 0.5)


# --- arming: through cflib and the fake link into the firmware model ------------------------


def _fly_through_the_firmware(requires_arming: bool, auto_arming: bool):
    """A DroneLink on cflib's Crazyflie over the fake link; every packet the fake firmware
    gets goes to a FirmwareFleet (the firmware's decoder, supervisor, PID, rigid body).
    1 s on the ground (thrust-0 keep-alives), 2 s at 1.3 g, then motors off, 1 s."""
    from drones.firmware import FirmwareFleet

    plant = FirmwareFleet([[0.0, 0.0, 0.0]], believed_hover_pwm=44200, auto_arming=auto_arming)
    lock = threading.Lock()

    def on_packet(port: int, ch: int, data: bytes) -> None:
        with lock:
            plant.deliver_crtp(0, port, ch, data)

    f = register(FakeFirmware(f"fakecf://arming-{requires_arming}-{auto_arming}",
                              on_packet=on_packet))  # fmt: skip
    conn = CrazyflieConnection(f.uri)
    try:
        conn.open(5.0)
        link = DroneLink("cf1", conn.cf, MODEL, requires_arming=requires_arming)
        link.unlock(0)
        z_max = 0.0
        for k in range(400):  # 10 ms steps of simulated time; packets go through at once
            t_ns = k * 10 * MS
            if k == 100:
                link.on_setpoint(sp(1, thrust=1.3 * G_MPS2), t_ns)
            elif 100 < k < 300 and k % 10 == 0:
                link.on_setpoint(sp(k, thrust=1.3 * G_MPS2), t_ns)
            elif k == 300:
                link.on_setpoint(sp(k, thrust=0.0, mode="landed"), t_ns)
            link.tick(t_ns)
            with lock:
                plant.step(0.01)
                z_max = max(z_max, float(plant.pos_m[0, 2]))
        return z_max, f.arming_requests(), plant.supervisor_states[0], link
    finally:
        conn.close()
        unregister(f)


@firmware
def test_a_brushless_drone_is_armed_before_take_off_and_disarmed_once_down():
    z_max, requests, state, link = _fly_through_the_firmware(True, auto_arming=False)
    assert z_max > 0.3  # 2 s at 1.3 g: it flew
    assert [arm for _, arm in requests][0] is True and requests[-1][1] is False
    assert not link.armed


@firmware
def test_an_unarmed_brushless_drone_does_not_spin():
    z_max, requests, state, _ = _fly_through_the_firmware(False, auto_arming=False)
    assert requests == [] and z_max == 0.0  # no arming request: the supervisor keeps it off
    assert state == "PRE_FL_CHECKS_PASSED"


@firmware
def test_a_brushed_drone_arms_itself_and_gets_no_request():
    z_max, requests, _, _ = _fly_through_the_firmware(False, auto_arming=True)
    assert requests == [] and z_max > 0.3


# --- a simulated drone in the whole loop ----------------------------------------------------


class _PlantCapture:
    """The motion capture of a FirmwareFleet: frames at 100 Hz of its true pose."""

    def __init__(self, plant, lock: threading.Lock) -> None:
        self.plant, self.lock = plant, lock

    def waitForNextFrame(self) -> None:  # noqa: N802 (libmotioncapture's name)
        time.sleep(0.01)

    def read(self, _mc) -> dict:
        from scipy.spatial.transform import Rotation

        with self.lock:
            pos = tuple(float(v) for v in self.plant.pos_m[0])
            x, y, z, w = Rotation.from_matrix(self.plant.rot[0]).as_quat()
        return {"cf1": (pos, (w, x, y, z))}


@firmware
def test_mocap_drone_in_the_loop_lands_on_the_bridge_states_when_the_station_dies():
    """Station (10 Hz altitude PD on the bridge's states) -> bus -> radio worker -> cflib ->
    fake link -> firmware model -> its true pose -> bridge -> bus -> station and worker. The
    station lifts the drone to 1 m and dies; the worker lands it closed loop on the bridge's
    altitude (not open loop), the firmware never levels, cuts or locks it."""
    from drones.firmware import FirmwareFleet
    from drones.mocap import BridgeDrone, MocapBridge, run_bridge

    plant = FirmwareFleet([[0.0, 0.0, 0.0]], believed_hover_pwm=44200)
    lock = threading.Lock()

    def on_packet(port: int, ch: int, data: bytes) -> None:
        with lock:
            plant.deliver_crtp(0, port, ch, data)

    f = register(FakeFirmware("fakecf://in-the-loop", on_packet=on_packet))
    bus = MemoryBus()
    stop = threading.Event()
    trace: list[tuple[float, float, float, str]] = []  # t, z, vz, supervisor state

    def physics() -> None:  # the plant in real time
        t0 = time.monotonic()
        while not stop.is_set():
            time.sleep(0.002)
            with lock:
                plant.step(max(1e-9, time.monotonic() - t0 - plant.t_s))
                trace.append((plant.t_s, float(plant.pos_m[0, 2]), float(plant.vel_mps[0, 2]),
                              plant.supervisor_states[0]))  # fmt: skip

    cap = _PlantCapture(plant, lock)
    bridge = MocapBridge([BridgeDrone("cf1", "cf1")], sender="bc")
    states: list[State] = []
    bus.subscribe(state_key("lab", "cf1"), lambda k, p: states.append(decode(State, p)))
    threads = [
        threading.Thread(target=physics, daemon=True),
        threading.Thread(
            target=run_bridge,
            args=("lab", bridge, cap, bus, stop),
            kwargs={"read": cap.read},
            daemon=True,
        ),  # fmt: skip
    ]
    for t in threads:
        t.start()
    drone = RadioDrone("cf1", f.uri, 0.033, 44200, pose_source="mocap", mocap_bridge=True)
    worker, wstop, wthread = run_worker(f, drone, bus)
    try:
        assert wait_for(lambda: "cf1" in worker.links and len(states) > 5)
        seq = 0
        settled = 0
        deadline = time.monotonic() + 15.0
        while settled < 10 and time.monotonic() < deadline:  # 1 s within 5 cm of 1 m
            st = states[-1]
            z, vz = st.pos_m[2], st.vel_mps[2]
            thrust = G_MPS2 + 2.0 * (1.0 - z) - 2.0 * vz
            seq += 1
            bus.publish(setpoint_key("lab", "cf1"), encode(sp(seq, thrust=min(max(
                thrust, 0.6 * G_MPS2), 1.3 * G_MPS2))))  # fmt: skip
            settled = settled + 1 if abs(z - 1.0) < 0.05 and abs(vz) < 0.1 else 0
            time.sleep(0.1)
        assert settled >= 10, states[-1]
        killed = len(trace)  # the station dies here
        link = worker.links["cf1"]
        assert wait_for(lambda: link.phase == "landed", 12.0)
        assert link.policy._closed_loop  # noqa: SLF001 (on the bridge's altitude)
        time.sleep(0.5)
        with lock:
            after = trace[killed:]
            z_end = float(plant.pos_m[0, 2])
        assert z_end < 0.01
        k = min(range(len(after)), key=lambda j: after[j][2])
        # never a fall (0.3 m/s nominal; a drop from the 5 cm "resting" rule would be ~1 m/s)
        assert after[k][2] > -0.6, after[max(0, k - 30) : k + 5 : 5]
        visited = {s for *_, s in after}
        assert visited <= {"FLYING", "LANDED", "READY_TO_FLY"}, visited  # no level-out or lock
        assert len(f.extpos()) > 100  # the estimator got the bridge's positions meanwhile
    finally:
        wstop.set()
        wthread.join(5.0)
        stop.set()
        for t in threads:
            t.join(2.0)
        unregister(f)


def test_onboard_drone_states_stop_with_the_link_so_the_station_holds_it(fw):
    """pose_source onboard: the worker publishes the logged estimate as the drone's State;
    with the link gone no State comes, so the station's stale-state rule (stale_state_s,
    0.3 s by default) holds, then lands the drone; after the reconnect the States resume."""
    fw.values.update({"stateEstimate.z": 0.0})
    bus = MemoryBus()
    got: list[int] = []
    bus.subscribe(state_key("lab", "cf1"), lambda k, p: got.append(time.monotonic_ns()))
    drone = RadioDrone("cf1", fw.uri, 0.033, 44200, pose_source="onboard")
    worker, stop, thread = run_worker(fw, drone, bus)
    try:
        assert wait_for(lambda: len(got) > 20)  # the 100 Hz estimate log block
        fw.go_silent(report=True)
        assert wait_for(lambda: "cf1" in worker.links and not worker.links["cf1"].link_up)
        n = len(got)
        time.sleep(0.5)
        assert len(got) == n  # nothing while the link is down: the station's state goes stale
        fw.come_back()
        assert wait_for(lambda: len(got) > n + 20)
        assert "on the ground" in worker.links["cf1"].reconnect_rule
    finally:
        stop.set()
        thread.join(5.0)


def test_arming_is_repeated_in_flight_and_dropped_at_the_workers_touchdown(fw, conn):
    """cflib's Supervisor packs the requests (protocol 12: the supervisor port); the worker's
    own landing after station silence ends with a disarm, as the station's landing does."""
    conn.open(5.0)
    link = DroneLink("cf1", conn.cf, MODEL, requires_arming=True)
    link.unlock(0)
    assert fw.arming_requests() == []  # never armed on the ground
    link.on_setpoint(sp(1, thrust=G_MPS2), 0)
    for k in range(1, 26):  # 2.5 s of station setpoints at 10 Hz
        link.on_setpoint(sp(k + 1, thrust=G_MPS2), k * 100 * MS)
        link.tick(k * 100 * MS)
    assert wait_for(lambda: len(fw.arming_requests()) == 3)  # at 0, 1 and 2 s
    assert all(arm for _, arm in fw.arming_requests())
    t = 2500 * MS
    while link.phase != "landed" and t < 15_000 * MS:  # silent: the worker lands it
        t += 10 * MS
        link.tick(t)
    assert link.phase == "landed" and not link.armed
    assert wait_for(lambda: fw.arming_requests()[-1][1] is False)
    assert decoded(fw)[-1].thrust == 0.0


# --- one radio, several drones: batches in, frames out, over Zenoh and the fleet's rules -----


@contextmanager
def secured_radio(tmp_path, doc: dict, uris: dict[str, str]) -> Iterator[tuple[Any, ...]]:
    """The station's router with the fleet's rules, and a RadioWorker ``radio0`` (its drones
    on fake links ``uris``) on a session authenticated as ``radio0``: (router session,
    worker, fleet, credentials)."""
    from tests.io.test_security import free_port

    doc["zenoh"] = {"mode": "router", "listen": [f"tcp/127.0.0.1:{free_port()}"],
                    "connect_timeout_ms": 1000}  # fmt: skip
    fleet = Fleet.model_validate(doc)
    workers = {w.name: w.drone_ids for w in plan_workers(fleet)}
    creds = fleet_credentials(fleet, workers, tmp_path / "run")
    bridged = {d.id for d in fleet.mocap_drones}
    drones = [RadioDrone(d, uris[d], 0.033, 44200, pose_source=fleet.drone(d).pose_source,
                         mocap_bridge=d in bridged) for d in workers["radio0"]]  # fmt: skip
    with ZenohBus(fleet.zenoh, station_security(fleet, workers, creds)) as station:
        station.declare_token(station_alive_key("t", "5a"))  # whose setpoints it follows
        security = worker_security(fleet, "radio0", creds.files["radio0"])
        with ZenohBus(fleet.zenoh.client_of(), security) as bus:

            def connect(d: RadioDrone) -> CrazyflieConnection:
                return CrazyflieConnection(d.radio_uri, log_estimate=d.pose_source == "onboard")

            worker = RadioWorker(
                "t",
                "radio0",
                drones,
                bus,
                connect_timeout_s=0.2,
                retry_s=0.05,
                status_hz=20.0,
                connection_factory=connect,
            )
            stop = threading.Event()
            thread = threading.Thread(target=worker.run, args=(stop,), daemon=True)
            thread.start()
            try:
                yield station, worker, fleet, creds
            finally:
                stop.set()
                thread.join(5.0)
                assert not thread.is_alive()


def batch_of(seq: int, drones: tuple[str, ...], thrust: float, mode: str) -> bytes:
    rows = np.zeros((len(drones), 7))
    rows[:, 0] = thrust
    return encode(SetpointBatch(seq=seq, stamp_ns=time.time_ns(), sender="5a", worker="radio0",
                                drones=drones, data=pack_rows(rows),
                                modes=str(MODES.index(mode)) * len(drones)))  # fmt: skip


def test_two_bridged_drones_fly_on_batches_and_land_on_their_own_bridge_frames(tmp_path):
    """The station's batches (one per tick for cf1 and cf2) reach each firmware as RPYT
    setpoints; the bridge's frames (cf1, cf2 and radio1's cf3) reach each estimator with its
    own drone's position only; when the station goes silent each drone is landed closed loop
    on its own altitude from the frames, as with per-drone keys."""
    from tests.io.test_security import mocap_fleet_doc

    fws = {d: register(FakeFirmware(f"fakecf://batches-{d}")) for d in ("cf1", "cf2")}
    z = {"cf1": 0.8, "cf2": 0.5, "cf3": 3.0}
    uris = {d: f.uri for d, f in fws.items()}
    try:
        with secured_radio(tmp_path, mocap_fleet_doc("x"), uris) as (station, worker, fleet,
                                                                    creds):  # fmt: skip
            singles: list[str] = []
            station.subscribe(setpoint_key("t", "*"), lambda k, p: singles.append(k))
            done = threading.Event()
            flying = [True]
            bridge_sec = worker_security(fleet, "mocap", creds.files["mocap"])

            def bridge(bus: ZenohBus) -> None:  # 100 Hz frames, as drones.mocap sends them
                seq = 0
                while not done.wait(0.01):
                    seq += 1
                    vz = dict.fromkeys(z, 0.0)
                    for d in ("cf1", "cf2"):
                        link = worker.links.get(d)
                        if link is not None and link.phase == "landing" and z[d] > 0.0:
                            z[d], vz[d] = max(0.0, z[d] - 0.003), -0.3
                    ids = ("cf1", "cf2", "cf3")
                    rows = [[0.5 * (k + 1), 0.0, z[d], 0.0, 0.0, vz[d], 0.0]
                            for k, d in enumerate(ids)]  # fmt: skip
                    bus.publish(worker_states_key("t", "mocap"), encode(StateFrame(
                        seq=seq, stamp_ns=time.time_ns(), sender="bc", worker="mocap",
                        drones=ids, data=pack_rows(rows))))  # fmt: skip

            def ticks() -> None:  # the station at 10 Hz: one batch per tick
                seq = 0
                while flying[0] and not done.wait(0.1):
                    seq += 1
                    station.publish(
                        worker_setpoints_key("t", "radio0"),
                        batch_of(seq, ("cf1", "cf2"), 1.05 * G_MPS2, "tracking"),
                    )

            with ZenohBus(fleet.zenoh.client_of(), bridge_sec) as bridge_bus:
                threads = [threading.Thread(target=bridge, args=(bridge_bus,), daemon=True),
                           threading.Thread(target=ticks, daemon=True)]  # fmt: skip
                for t in threads:
                    t.start()
                try:
                    pwm = MODEL.pwm_from_thrust(1.05 * G_MPS2)
                    for f in fws.values():
                        assert wait_for(lambda f=f: any(s.thrust == pwm for s in decoded(f)))
                        assert wait_for(lambda f=f: len(f.extpos()) >= 10)
                    for k, f in enumerate(fws.values()):
                        poses = np.array([p for _, p in f.extpos()])
                        np.testing.assert_allclose(poses[:, 0], 0.5 * (k + 1), rtol=1e-6)  # f32
                        assert np.all(poses[:, 2] < 1.0)  # never cf3's 3 m: not its drone
                    assert set(worker.poses) == {"cf1", "cf2"}  # cf3's rows are not kept
                    flying[0] = False  # the station dies: the worker lands both on the frames
                    for d in fws:
                        assert wait_for(lambda d=d: worker.links[d].phase == "landed", 20.0)
                        assert z[d] <= 0.06  # touchdown judged on the bridge's altitude
                        assert worker.links[d].policy._closed_loop  # noqa: SLF001
                        assert worker.links[d].dropped == 0 and worker.links[d].stops == 1
                    assert singles == [] and worker.batch_drops == 0
                    for f in fws.values():  # never a stop setpoint in the air
                        assert decoded(f)[-1].thrust == 0.0
                finally:
                    done.set()
                    for t in threads:
                        t.join(2.0)
    finally:
        for f in fws.values():
            unregister(f)


def test_two_onboard_drones_come_as_one_frame_per_period_and_a_lost_link_leaves_it(tmp_path):
    """Onboard estimates of two drones on one radio: one StateFrame per loop period on the
    worker's key, none per drone; while cf1's link is down the frames carry cf2 only (the
    station's stale-state rule then holds cf1), after the reconnect both again."""
    from tests.io.test_security import mocap_fleet_doc

    doc = mocap_fleet_doc("x")
    del doc["mocap"]
    for d in doc["drones"]:
        d["pose_source"] = "onboard"
    fws = {d: register(FakeFirmware(f"fakecf://frames-{d}")) for d in ("cf1", "cf2")}
    fws["cf1"].values.update({"stateEstimate.z": 0.25})
    fws["cf2"].values.update({"stateEstimate.z": 0.75})
    frames: list[StateFrame] = []
    singles: list[str] = []
    try:
        with secured_radio(tmp_path, doc, {d: f.uri for d, f in fws.items()}) as (station, *_):
            station.subscribe(worker_states_key("t", "radio0"),
                              lambda k, p: frames.append(decode(StateFrame, p)))  # fmt: skip
            station.subscribe(state_key("t", "*"), lambda k, p: singles.append(k))
            assert wait_for(lambda: {d for f in frames for d in f.drones} == {"cf1", "cf2"})
            assert wait_for(lambda: len(frames) > 20)
            last = {s.drone: s for f in frames for s in f.states()}
            assert last["cf1"].pos_m[2] == pytest.approx(0.25) and last["cf2"].pos_m[2] == 0.75
            seqs = [f.seq for f in frames]
            assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))  # every frame arrived
            fws["cf1"].go_silent(report=True)
            assert wait_for(lambda: frames and frames[-1].drones == ("cf2",))
            n = len(frames)
            assert wait_for(lambda: len(frames) > n + 20)
            assert all(f.drones == ("cf2",) for f in frames[n:])  # cf1's states stop
            fws["cf1"].come_back()
            assert wait_for(lambda: "cf1" in frames[-1].drones)
            assert singles == []  # two drones: frames only
    finally:
        for f in fws.values():
            unregister(f)

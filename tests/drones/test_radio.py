"""The radio worker's core against fake Crazyflies (no radio here) and the thrust model."""

from __future__ import annotations

import math
import os
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from cflib.crazyflie.commander import Commander
from cflib.utils.callbacks import Caller

from drones.cflib_link import CrazyflieConnection, LinkError
from drones.failsafe import DESCENT_MPS, RIDE_THROUGH_S
from drones.radio import (
    UNLOCK,
    CflibSetpoint,
    DroneLink,
    RadioDrone,
    RadioWorker,
    setpoint_to_cflib,
)
from drones.thrust import PWM_MAX, PWM_MIN, ThrustModel
from station.config import load_fleet
from station.control.flat import G_MPS2, inverse_map
from station.errors import ConfigError
from station.io.bus import MemoryBus, ZenohBus
from station.messages import (
    MODES,
    Setpoint,
    SetpointBatch,
    StateFrame,
    Status,
    decode,
    encode,
    pack_rows,
    setpoint_key,
    state_key,
    station_alive_key,
    status_key,
    worker_alive_key,
    worker_setpoints_key,
    worker_states_key,
)
from station.topology import radio_index

MS = 1_000_000  # ns
MODEL = ThrustModel(mass_kg=0.032, hover_pwm=42000)


def sp(
    seq: int = 1,
    thrust: float = G_MPS2,
    roll: float = 0.0,
    pitch: float = 0.0,
    yawrate: float = 0.0,
    mode: str = "tracking",
    drone: str = "cf1",
    sender: str = "5a",
) -> Setpoint:
    return Setpoint(
        seq=seq,
        stamp_ns=seq,
        sender=sender,
        drone=drone,
        thrust_mps2=thrust,
        roll_rad=roll,
        pitch_rad=pitch,
        yawrate_rad_s=yawrate,
        v_mps2=(0.0, 0.0, 0.0),
        mode=mode,
    )


class FakeCommander:
    """Records the cflib Commander calls a DroneLink makes."""

    def __init__(self) -> None:
        self.calls: list[tuple] = []

    def send_setpoint(self, roll, pitch, yawrate, thrust) -> None:
        # what cflib itself rejects: a non-integer or out-of-range thrust
        assert isinstance(thrust, int) and 0 <= thrust <= 0xFFFF
        self.calls.append(("setpoint", roll, pitch, yawrate, thrust))

    def send_stop_setpoint(self) -> None:
        self.calls.append(("stop",))

    def send_notify_setpoint_stop(self, remain_valid_milliseconds=0) -> None:
        self.calls.append(("notify", remain_valid_milliseconds))


class FakeCrazyflie:
    def __init__(self) -> None:
        self.commander = FakeCommander()


def setpoints(cf: FakeCrazyflie) -> list[tuple]:
    return [c for c in cf.commander.calls if c[0] == "setpoint"]


# --- thrust model ---------------------------------------------------------------------------


def test_thrust_model_hover_pwm_gives_g_and_round_trips():
    model = ThrustModel(mass_kg=np.array([0.03, 0.035]), hover_pwm=np.array([42000.0, 45000.0]))
    np.testing.assert_allclose(model.thrust_from_pwm(model.hover_pwm), G_MPS2, rtol=1e-15)
    np.testing.assert_array_equal(model.pwm_from_thrust(G_MPS2), [42000, 45000])
    t = np.array([5.0, 12.0])
    back = model.thrust_from_pwm(model.pwm_from_thrust(t))
    # PWM is an integer: the round trip is exact to half a PWM step, g / hover_pwm / 2
    np.testing.assert_allclose(back, t, atol=0.5 * G_MPS2 / 42000)
    np.testing.assert_allclose(model.force_n(G_MPS2), [0.03 * G_MPS2, 0.035 * G_MPS2])


def test_thrust_model_clips_to_the_pwm_range():
    assert MODEL.pwm_from_thrust(0.0) == PWM_MIN
    assert MODEL.pwm_from_thrust(-3.0) == PWM_MIN
    assert MODEL.pwm_from_thrust(100.0) == PWM_MAX
    assert MODEL.tmax_mps2 == pytest.approx(G_MPS2 * 60000 / 42000)  # 1.43 g
    with pytest.raises(ValueError, match="finite"):
        MODEL.pwm_from_thrust(math.nan)
    with pytest.raises(ConfigError, match="hover_pwm"):
        ThrustModel(mass_kg=0.03, hover_pwm=70000)
    with pytest.raises(ConfigError, match="mass_kg"):
        ThrustModel(mass_kg=0.0, hover_pwm=40000)


# --- unit conversion ------------------------------------------------------------------------


def test_conversion_degrees_pwm_and_yawrate_sign():
    c = setpoint_to_cflib(sp(thrust=G_MPS2, roll=0.1, pitch=-0.05, yawrate=0.5), MODEL)
    assert c.roll_deg == pytest.approx(math.degrees(0.1))
    assert c.pitch_deg == pytest.approx(math.degrees(-0.05))
    # RPYT yaw rate is inverted in the firmware: our counter-clockwise is cflib's negative
    assert c.yawrate_deg_s == pytest.approx(-math.degrees(0.5))
    assert c.thrust_pwm == 42000 and isinstance(c.thrust_pwm, int)
    assert setpoint_to_cflib(sp(thrust=0.0), MODEL).thrust_pwm == PWM_MIN  # flying: never 0
    assert setpoint_to_cflib(sp(thrust=50.0), MODEL).thrust_pwm == PWM_MAX
    for mode in ("waiting", "landed", "stopped"):  # motors off, level
        assert setpoint_to_cflib(sp(thrust=12.0, roll=0.1, mode=mode), MODEL) == UNLOCK


class PacketSink:
    """A cf for cflib's real Commander: keeps the packets it would put on the radio."""

    def __init__(self) -> None:
        self.packets = []

    def send_packet(self, pk) -> None:
        self.packets.append(pk)


def test_pitch_for_forward_acceleration_reaches_the_wire_as_legacy_nose_down():
    """+x acceleration needs positive (right-handed) pitch; the firmware's legacy frame has
    pitch inverted, so the wire must carry a negative pitch: cflib's own negation does it."""
    u = inverse_map([[1.0, 0.0, 0.0]], [0.0])[0]
    assert u[2] > 0.0  # eq. (4): tilt towards +x is positive pitch
    c = setpoint_to_cflib(sp(thrust=u[0], roll=u[1], pitch=u[2]), MODEL)
    assert c.pitch_deg == pytest.approx(math.degrees(u[2]))  # passed through, not negated
    sink = PacketSink()
    Commander(sink).send_setpoint(c.roll_deg, c.pitch_deg, c.yawrate_deg_s, c.thrust_pwm)
    roll, pitch, yawrate, thrust = struct.unpack("<fffH", bytes(sink.packets[0].data))
    assert pitch == pytest.approx(-math.degrees(u[2]), rel=1e-6)  # float32 on the wire
    assert thrust == c.thrust_pwm


# --- DroneLink ------------------------------------------------------------------------------


def test_unlock_sends_one_zero_thrust_setpoint_first():
    cf = FakeCrazyflie()
    link = DroneLink("cf1", cf, MODEL)
    link.unlock(0)
    link.on_setpoint(sp(), 1 * MS)
    assert cf.commander.calls[0] == ("setpoint", 0.0, 0.0, 0.0, 0)
    assert cf.commander.calls[1][4] == 42000


def test_keepalive_resends_the_last_setpoint_at_10_hz_then_levelled():
    cf = FakeCrazyflie()
    link = DroneLink("cf1", cf, MODEL)
    link.unlock(0)
    link.on_setpoint(sp(roll=0.05), 0)
    sends_ns = []
    for t in range(1, 450):  # 1 ms ticks up to 0.449 s: the station is late, not gone
        n = len(cf.commander.calls)
        link.tick(t * MS)
        if len(cf.commander.calls) > n:
            sends_ns.append(t * MS)
    assert np.all(np.diff([0, *sends_ns]) <= 100 * MS) and len(sends_ns) == 4
    assert cf.commander.calls[2] == ("setpoint", pytest.approx(math.degrees(0.05)), 0.0, -0.0,
                                     42000)  # fmt: skip
    # after 0.15 s of silence: the last thrust, levelled (the firmware watchdog never fires)
    for call in cf.commander.calls[3:]:
        assert call == ("setpoint", 0.0, 0.0, -0.0, 42000)
    assert link.phase == "riding" and link.stops == 0


def test_idle_link_keeps_the_drone_unlocked_with_motors_off():
    cf = FakeCrazyflie()
    link = DroneLink("cf1", cf, MODEL)
    link.unlock(0)
    for t in range(1, 2001, 10):  # 2 s without a station: thrust-0 keep-alives only
        link.tick(t * MS)
    assert len(setpoints(cf)) >= 20
    assert all(c[4] == 0 for c in setpoints(cf))
    assert ("stop",) not in cf.commander.calls


class FakeHighLevel:
    def __init__(self, calls: list[tuple]) -> None:
        self.calls = calls

    def land(self, absolute_height_m, duration_s, group_mask=0, yaw=0.0) -> None:
        self.calls.append(("land", absolute_height_m, duration_s, yaw))

    def stop(self, group_mask=0) -> None:
        self.calls.append(("hl_stop",))


class FakeHighLevelCrazyflie(FakeCrazyflie):
    def __init__(self) -> None:
        super().__init__()
        self.high_level_commander = FakeHighLevel(self.commander.calls)


def test_station_silence_hands_the_drone_to_the_high_level_land_never_a_stop():
    cf = FakeHighLevelCrazyflie()
    link = DroneLink("cf1", cf, MODEL, high_level=True)
    link.unlock(0)
    link.on_setpoint(sp(seq=1, thrust=11.0), 0)
    for t in range(1, 12_000):  # 1 ms ticks; the on-board estimate says 1.2 m
        link.tick(t * MS, 1.2, 0.0)
    calls = cf.commander.calls
    land = calls.index(("land", 0.0, pytest.approx(1.2 / DESCENT_MPS), None))
    assert calls[land - 1] == ("notify", 0)  # the streamed setpoints give up their priority
    notify_at = [i for i, c in enumerate(calls) if c[0] == "notify"]
    assert len(notify_at) == 1 and link.stops == 1
    assert all(c[0] == "setpoint" and c[4] > 0 for c in calls[1 : land - 1])  # flying
    hl_stop = calls.index(("hl_stop",))
    assert calls[land + 1 : hl_stop] == []  # nothing streamed while the firmware lands it
    assert calls[hl_stop + 1 :] and all(c == ("setpoint", 0.0, 0.0, 0.0, 0) for c in
                                        calls[hl_stop + 1 :])  # fmt: skip
    assert ("stop",) not in calls  # never a stop setpoint while flying
    assert link.phase == "landed"


def test_high_level_land_starts_after_the_ride_through_and_ignores_the_station():
    cf = FakeHighLevelCrazyflie()
    link = DroneLink("cf1", cf, MODEL, high_level=True)
    link.on_setpoint(sp(seq=1, thrust=11.0), 0)
    link.tick(int(RIDE_THROUGH_S * 1e9))
    assert link.phase == "riding"
    link.tick(int(RIDE_THROUGH_S * 1e9) + 1)
    assert link.phase == "landing" and cf.commander.calls[-1][0] == "land"
    assert not link.on_setpoint(sp(seq=2, thrust=11.0), 600 * MS)  # the station came back
    assert link.ignored == 1 and cf.commander.calls[-1][0] == "land"  # ... and waits


def test_without_high_level_an_open_loop_descent_then_motors_off_never_a_stop():
    cf = FakeCrazyflie()
    link = DroneLink("cf1", cf, MODEL)
    link.unlock(0)
    link.on_setpoint(sp(seq=1, thrust=G_MPS2), 0)
    link.tick(1 * MS, 1.0, 0.0)  # the last altitude known: 1 m
    for t in range(2, 8000):
        link.tick(t * MS)
    calls = setpoints(cf)
    hover = MODEL.pwm_from_thrust(G_MPS2)
    off = next(i for i, c in enumerate(calls) if i > 1 and c[4] == 0)
    descent = calls[2:off]
    assert all(c[1] == c[2] == 0.0 for c in descent)  # levelled
    assert all(MODEL.pwm_from_thrust(0.9 * G_MPS2) < c[4] <= hover for c in descent)
    assert min(c[4] for c in descent) < hover  # under hover: it descends
    assert all(c[4] == 0 for c in calls[off:]) and ("stop",) not in cf.commander.calls
    assert link.phase == "landed"
    # the station returns (restarted: a new session) and says stopped, then flies again
    assert not link.on_setpoint(sp(seq=0, thrust=11.0, sender="b0"), 9000 * MS)
    assert link.on_setpoint(sp(seq=1, thrust=0.0, mode="stopped", sender="b0"), 9100 * MS)
    assert link.on_setpoint(sp(seq=2, thrust=11.0, sender="b0"), 9200 * MS)
    assert cf.commander.calls[-1][4] == MODEL.pwm_from_thrust(11.0) and link.phase == "station"


def test_malformed_foreign_and_stale_setpoints_are_dropped_and_counted():
    cf = FakeCrazyflie()
    link = DroneLink("cf1", cf, MODEL)
    assert link.handle_payload(encode(sp(seq=5)), 0) is not None
    n = len(cf.commander.calls)
    bad = [
        b"not json",
        b'{"v": 1}',
        encode(sp(seq=6)).replace(b'"thrust_mps2":9.81', b'"thrust_mps2":NaN'),
        encode(sp(seq=7)).replace(b'"v":1', b'"v":2'),
        encode(sp(seq=8, drone="cf2")),
        encode(sp(seq=5)),  # stale: not newer than the last accepted
        b"",
    ]
    for payload in bad:
        assert link.handle_payload(payload, 10 * MS) is None
    assert link.dropped == len(bad)
    assert len(cf.commander.calls) == n  # nothing reached the drone
    assert link.handle_payload(encode(sp(seq=9, thrust=12.0)), 20 * MS) is not None
    assert cf.commander.calls[-1][4] == MODEL.pwm_from_thrust(12.0)


def test_shutdown_stops_the_motors():
    cf = FakeCrazyflie()
    link = DroneLink("cf1", cf, MODEL)
    link.on_setpoint(sp(), 0)
    link.shutdown()
    assert cf.commander.calls[-1] == ("stop",)


# --- connection timeout ---------------------------------------------------------------------


class SilentCrazyflie:
    """A cflib-like Crazyflie whose open_link never gets an answer (a silent link)."""

    def __init__(self) -> None:
        self.connected = Caller()
        self.connection_failed = Caller()
        self.connection_lost = Caller()
        self.packet_received = Caller()
        self.commander = FakeCommander()
        self.closed = threading.Event()

    def open_link(self, uri: str) -> None:
        self.closed.wait(30.0)  # blocks like cflib against a silent radio

    def close_link(self) -> None:
        self.closed.set()


def test_open_link_is_bounded_by_a_timeout():
    cf = SilentCrazyflie()
    conn = CrazyflieConnection("radio://0/80/2M/E7E7E7E7E7", crazyflie_factory=lambda: cf)
    t0 = time.monotonic()
    with pytest.raises(LinkError, match="no answer within 0.3 s"):
        conn.open(0.3)
    assert time.monotonic() - t0 < 2.0
    assert cf.closed.is_set()  # the half-open link was closed
    assert conn.snapshot()[0] == "lost"


def test_connection_failure_is_reported():
    class Failing(SilentCrazyflie):
        def open_link(self, uri: str) -> None:
            self.connection_failed.call(uri, "Too many packets lost")

    conn = CrazyflieConnection("radio://0/80/2M/E7", crazyflie_factory=Failing)
    with pytest.raises(LinkError, match="Too many packets lost"):
        conn.open(5.0)


def test_radio_index():
    assert radio_index("radio://0/80/2M/E7E7E7E7E7") == 0
    assert radio_index("radio://1/80/2M") == 1
    assert radio_index("usb://0") is None


# --- the worker loop over an in-memory bus --------------------------------------------------


class FakeConnection:
    """Stands in for CrazyflieConnection: connects at once, reports a battery and a pose."""

    def __init__(self, drone: RadioDrone) -> None:
        self.cf = FakeCrazyflie()
        self.link = "closed"
        self.opened = threading.Event()
        self.estimates = [((1.0, 2.0, 0.5), (0.1, 0.0, 0.0), math.radians(90.0))]

    def open(self, timeout_s: float) -> None:
        self.link = "up"
        self.opened.set()

    def snapshot(self):
        return self.link, 3.9, ""

    def take_estimate(self):
        return self.estimates.pop() if self.estimates else None

    def close(self) -> None:
        self.link = "closed"


def wait_for(predicate, timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.005)
    return predicate()


MODEL_CF1_14 = int(ThrustModel(0.032, 42000).pwm_from_thrust(14.0))


def test_worker_forwards_bus_setpoints_and_reports_status_and_onboard_state():
    bus = MemoryBus()
    drones = [
        RadioDrone("cf1", "radio://0/80/2M/E7E7E7E701", 0.032, 42000, pose_source="onboard"),
        RadioDrone("cf2", "radio://0/80/2M/E7E7E7E702", 0.032, 40000),
    ]
    conns: dict[str, FakeConnection] = {}

    def factory(d: RadioDrone) -> FakeConnection:
        conns[d.id] = FakeConnection(d)
        return conns[d.id]

    status = bus.subscribe_latest(status_key("lab", "*"))
    states = bus.subscribe_latest(state_key("lab", "*"))
    frames: list[StateFrame] = []  # two drones: the onboard states come as frames
    bus.subscribe(worker_states_key("lab", "radio0"), lambda k, p: frames.append(
        decode(StateFrame, p)))  # fmt: skip
    alive: list[tuple[str, bool]] = []
    bus.watch_liveliness(worker_alive_key("lab", "*"), lambda k, a: alive.append((k, a)))
    bus.declare_token(station_alive_key("lab", "5a"))  # the station the setpoints come from
    worker = RadioWorker("lab", "radio0", drones, bus, connection_factory=factory)
    stop = threading.Event()
    thread = threading.Thread(target=worker.run, args=(stop,))
    thread.start()
    try:
        assert wait_for(lambda: len(conns) == 2 and all(c.opened.is_set() for c in conns.values()))
        assert wait_for(lambda: "cf1" in worker.links and "cf2" in worker.links)
        assert wait_for(lambda: bool(frames))
        (st,) = frames[0].states()  # cf2 is a mocap drone: the station has its pose
        assert frames[0].worker == "radio0" and st.drone == "cf1"
        assert st.pos_m == (1.0, 2.0, 0.5) and st.yaw_rad == pytest.approx(math.pi / 2)
        assert st.vel_mps == (0.1, 0.0, 0.0)
        assert states.take() == {}  # and no per-drone State

        bus.publish(setpoint_key("lab", "cf1"), encode(sp(seq=1, thrust=G_MPS2)))
        bus.publish(setpoint_key("lab", "cf2"), b"garbage")
        cf1, cf2 = conns["cf1"].cf.commander, conns["cf2"].cf.commander
        assert wait_for(lambda: any(c[0] == "setpoint" and c[4] == 42000 for c in cf1.calls))
        assert wait_for(lambda: worker.links["cf2"].dropped == 1)
        assert cf1.calls[0] == ("setpoint", 0.0, 0.0, 0.0, 0)  # unlocked on connection
        assert all(c[4] == 0 for c in cf2.calls if c[0] == "setpoint")
        # a second station (alive, its own session) cannot steer a drone this worker serves
        bus.declare_token(station_alive_key("lab", "66"))
        bus.publish(setpoint_key("lab", "cf1"), encode(sp(seq=99, thrust=14.0, sender="66")))
        assert wait_for(lambda: worker.links["cf1"].dropped == 1)
        assert worker.follower.station == "5a"
        assert not any(c[0] == "setpoint" and c[4] == MODEL_CF1_14 for c in cf1.calls)

        seen: dict[str, bytes] = {}
        assert wait_for(lambda: seen.update(status.take()) or len(seen) == 2)
        s1 = decode(Status, seen[status_key("lab", "cf1")])
        assert s1.link == "up" and s1.battery_v == 3.9
        # station silent: after 0.5 s the worker lands the drone itself, never a stop setpoint
        assert wait_for(lambda: worker.links["cf1"].phase == "landing", 2.0)
        assert ("stop",) not in cf1.calls and worker.links["cf1"].stops == 1
    finally:
        stop.set()
        thread.join(5.0)
    assert not thread.is_alive()
    assert alive == [("swarm/lab/@alive/radio0", True), ("swarm/lab/@alive/radio0", False)]
    final = decode(Status, status.take()[status_key("lab", "cf2")])
    assert final.link == "closed"
    assert conns["cf2"].cf.commander.calls[-1] == ("stop",)


def batch(seq: int, drones: tuple[str, ...], thrust: float, worker: str = "radio0",
          sender: str = "5a") -> bytes:  # fmt: skip
    rows = np.zeros((len(drones), 7))
    rows[:, 0] = thrust
    return encode(SetpointBatch(seq=seq, stamp_ns=seq, sender=sender, worker=worker,
                                drones=drones, data=pack_rows(rows),
                                modes=str(MODES.index("tracking")) * len(drones)))  # fmt: skip


def test_a_worker_takes_its_drones_from_a_batch_and_refuses_what_it_must():
    """One drone served (the fleet file puts two on this radio): the station's batch for
    both still reaches it, the other drone's row is not its business; a malformed batch, one
    for another worker, one from a station it does not follow, or a replayed tick, is not
    flown; the per-drone key keeps working (one drone: its keys as ever)."""
    bus = MemoryBus()
    conns: dict[str, FakeConnection] = {}

    def factory(d: RadioDrone) -> FakeConnection:
        conns[d.id] = FakeConnection(d)
        conns[d.id].estimates = []
        return conns[d.id]

    bus.declare_token(station_alive_key("lab", "5a"))
    bus.declare_token(station_alive_key("lab", "66"))
    drone = RadioDrone("cf1", "radio://0/80/2M/E7E7E7E701", 0.032, 42000)
    worker = RadioWorker("lab", "radio0", [drone], bus, connection_factory=factory)
    stop = threading.Event()
    thread = threading.Thread(target=worker.run, args=(stop,))
    thread.start()
    key = worker_setpoints_key("lab", "radio0")
    pwm = {t: int(ThrustModel(0.032, 42000).pwm_from_thrust(t)) for t in (9.0, 10.0, 11.0, 12.0)}
    try:
        assert wait_for(lambda: "cf1" in worker.links)
        cf1 = conns["cf1"].cf.commander
        bus.publish(key, batch(1, ("cf1", "cf2"), 9.0))
        assert wait_for(lambda: any(c[0] == "setpoint" and c[4] == pwm[9.0] for c in cf1.calls))
        assert worker.foreign == 1  # cf2's row
        bus.publish(key, b"junk")
        bus.publish(key, batch(2, ("cf1",), 10.0, worker="radio1"))  # another worker's
        assert wait_for(lambda: worker.batch_drops == 2)
        bus.publish(key, batch(3, ("cf1",), 11.0, sender="66"))  # not the station it follows
        assert wait_for(lambda: worker.links["cf1"].dropped == 1)
        bus.publish(key, batch(1, ("cf1",), 12.0))  # tick 1 again: a replay
        assert wait_for(lambda: worker.links["cf1"].dropped == 2)
        flown = {c[4] for c in cf1.calls if c[0] == "setpoint"}
        assert pwm[10.0] not in flown and pwm[11.0] not in flown and pwm[12.0] not in flown
        bus.publish(setpoint_key("lab", "cf1"), encode(sp(seq=4, thrust=10.0, sender="5a")))
        assert wait_for(lambda: any(c[0] == "setpoint" and c[4] == pwm[10.0] for c in cf1.calls))
    finally:
        stop.set()
        thread.join(5.0)
    assert not thread.is_alive()


# --- hardware -------------------------------------------------------------------------------


@pytest.mark.hardware
def test_real_crazyflie_connects_and_reports_battery():
    """Needs a Crazyradio and a powered Crazyflie on CF_URI (motors stay off)."""
    uri = os.environ.get("CF_URI", "radio://0/80/2M/E7E7E7E7E7")
    conn = CrazyflieConnection(uri)
    conn.open(10.0)
    try:
        link = DroneLink("hw", conn.cf, MODEL)
        link.unlock(time.monotonic_ns())
        assert wait_for(lambda: conn.snapshot()[1] is not None, 5.0)
        link_state, battery, _ = conn.snapshot()
        assert link_state == "up" and 2.5 < battery < 4.5
        link.shutdown()
    finally:
        conn.close()


def test_cflib_setpoint_is_a_plain_value():
    assert CflibSetpoint(1.0, 2.0, 3.0, 4) == CflibSetpoint(1.0, 2.0, 3.0, 4)


# --- the process, as a user runs it (no Crazyradio on this machine) -------------------------


@pytest.mark.integration
def test_radio_process_without_a_radio_reports_lost_links_and_exits_cleanly(tmp_path):
    repo = Path(__file__).resolve().parents[2]
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    doc = yaml.safe_load((repo / "configs" / "crazyflie.yaml").read_text())
    doc["zenoh"] = {"mode": "router", "listen": [f"tcp/127.0.0.1:{port}"]}
    path = tmp_path / "cf.yaml"
    path.write_text(yaml.safe_dump(doc))
    fleet = load_fleet(path)
    first = fleet.drone_ids[0]
    cond = threading.Condition()
    statuses: dict[str, Status] = {}
    alive: dict[str, bool] = {}

    def on_status(key: str, payload: bytes) -> None:
        with cond:
            msg = decode(Status, payload)
            statuses[msg.drone] = msg
            cond.notify_all()

    def on_alive(key: str, up: bool) -> None:
        with cond:
            alive[key] = up
            cond.notify_all()

    token = worker_alive_key(fleet.name, "radio0")
    log = open(tmp_path / "radio.log", "wb")
    with ZenohBus(fleet.zenoh) as bus:
        bus.subscribe(status_key(fleet.name, "*"), on_status)
        bus.watch_liveliness(worker_alive_key(fleet.name, "*"), on_alive)
        proc = subprocess.Popen(
            [sys.executable, "-m", "drones.radio", "--fleet", str(path), "--connect-timeout", "1"],
            cwd=repo,
            stdout=log,
            stderr=subprocess.STDOUT,
        )
        try:
            with cond:
                assert cond.wait_for(lambda: alive.get(token) is True, 20.0)
                assert cond.wait_for(
                    lambda: first in statuses and statuses[first].link == "lost", 10.0
                )
            assert "cannot connect" in statuses[first].detail
            assert "Traceback" not in statuses[first].detail
            proc.send_signal(signal.SIGTERM)
            with cond:
                assert cond.wait_for(lambda: alive.get(token) is False, 5.0)
            assert proc.wait(5.0) == 0
        finally:
            if proc.poll() is None:
                proc.kill()
            proc.wait(10.0)
            log.close()

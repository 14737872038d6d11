"""The fleet monitor over an in-process bus: what it shows, and that it never publishes."""

from __future__ import annotations

import json
from pathlib import Path

from station import messages
from station.config import load_fleet
from station.io.bus import MemoryBus
from station.io.monitor import FleetMonitor
from station.topology import WorkerSpec


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_the_table_and_the_station_going_away() -> None:
    bus, clock = MemoryBus(), Clock()
    station = bus.declare_token(messages.station_alive_key("f", "5a"))
    worker = bus.declare_token(messages.worker_alive_key("f", "sim"))
    mon = FleetMonitor(bus, "f", ["cf1", "cf2"], [WorkerSpec("sim", "sim", ("cf1", "cf2"))],
                       clock=clock)  # fmt: skip
    bus.publish(messages.state_key("f", "cf1"), messages.encode(messages.State(
        seq=1, stamp_ns=5, drone="cf1", pos_m=(0.0, 0.0, 1.0), vel_mps=(0, 0, 0),
        yaw_rad=0.0)))  # fmt: skip
    bus.publish(messages.setpoint_key("f", "cf1"), messages.encode(messages.Setpoint(
        seq=1, stamp_ns=7, drone="cf1", thrust_mps2=9.8, roll_rad=0.0, pitch_rad=0.0,
        yawrate_rad_s=0.0, v_mps2=(0, 0, 0), mode="tracking")))  # fmt: skip
    bus.publish(messages.status_key("f", "cf1"), messages.encode(messages.Status(
        seq=1, stamp_ns=7, drone="cf1", link="up", battery_v=3.91)))  # fmt: skip
    ref = {"stamp_ns": 7, "pos_m": [0.0, 0.0, 1.0], "vel_mps": [0, 0, 0], "acc_mps2": [0, 0, 0]}
    inp = {"stamp_ns": 7, "pos_m": [0.03, 0.04, 1.0], "vel_mps": [0, 0, 0], "yaw_rad": 0.0}
    bus.publish(messages.drone_record_key("f", "cf1", "reference"), json.dumps(ref).encode())
    bus.publish(messages.drone_record_key("f", "cf1", "input"), json.dumps(inp).encode())
    tick = {"stamp_ns": 7, "seq": 42, "compute_ms": 2.5, "overrun": False, "overruns_total": 0,
            "n_drones": 2}  # fmt: skip
    bus.publish(messages.station_record_key("f", "tick"), json.dumps(tick).encode())
    bus.publish(messages.state_key("f", "cf2"), b"not json")
    clock.t += 0.05
    screen = "\n".join(mon.table())
    assert "station: up | tick 42" in screen and "work 2.50 ms" in screen
    line = next(row for row in screen.splitlines() if row.startswith("cf1"))
    assert line.split()[:5] == ["cf1", "tracking", "5.0", "cm", "9.80"], line
    assert "3.91 V" in line and " up " in line and "50 ms" in line and "sim up" in line
    assert "malformed messages ignored: 1" in screen
    assert next(r for r in screen.splitlines() if r.startswith("cf2")).split()[1] == "-"

    station.undeclare()
    clock.t += 5.0
    assert "station: GONE" in "\n".join(mon.table())
    worker.undeclare()
    assert "sim LOST" in "\n".join(mon.table())
    # the monitor only listened: the bus saw exactly what this test published
    assert sum(bus.published.values()) == 7  # the seven puts above
    assert bus._tokens == {}  # and it declared no liveliness token of its own
    mon.close()


def test_the_monitor_authenticates_as_a_monitor(tmp_path) -> None:
    from station.io.monitor import monitor_security
    from station.io.security import write_secret_file

    creds = write_secret_file(tmp_path / "monitor.credentials", "monitor:" + "s" * 20 + "\n")
    fleet = load_fleet(Path(__file__).resolve().parents[2] / "configs" / "fleet.yaml")
    sec = monitor_security(fleet, creds, None)
    assert sec is not None and sec.user == "monitor"
    assert monitor_security(fleet, None, None) is None  # no security section, no file


def test_echo_frames_of_a_large_fleet_reach_the_monitor_in_a_few_puts() -> None:
    """``station up``'s echo puts the references and inputs of a tick as echo frames (each
    under the bus's 64 KiB bound), and the monitor pairs them per drone as it does the
    per-drone records of ``station replay --publish``."""
    from station.io.recorder import reference_record
    from station.runtime.echo import BusEcho

    n = 1000
    ids = [f"d{k}" for k in range(n)]
    bus = MemoryBus()
    mon = FleetMonitor(bus, "f", ids)
    echo = BusEcho(bus, "f", ids)
    batch = []
    for k, d in enumerate(ids):
        ref = json.dumps(reference_record(7, (0.0, 0.0, 1.0), (0.0,) * 3, (0.0,) * 3)).encode()
        inp = json.dumps({"stamp_ns": 7, "pos_m": [0.001 * k, 0.0, 1.0]}).encode()
        batch += [(f"/{d}/reference", ref, 1, "Reference", None),
                  (f"/{d}/input", inp, 1, "ControlInput", None),
                  (f"/{d}/setpoint", b"{}", 1, "Setpoint", 7)]  # fmt: skip
    tick = {"stamp_ns": 7, "seq": 3, "compute_ms": 1.0, "overrun": False, "overruns_total": 0,
            "n_drones": n}  # fmt: skip
    batch.append(("/station/tick", tick, 1, "Tick", None))
    echo.write_batch(batch)
    echo.close()
    assert echo.problems() == []
    frames = bus.published[messages.echo_frame_key("f")]
    size = sum(len(t) + len(p) + 2 for t, p, *_ in batch if t.endswith(("reference", "input")))
    least = -(-size // 60_000)
    assert least >= 2  # this fleet does not fit one frame
    # greedy packing wastes less than one record (~100 B) per 60 kB frame
    assert least <= frames <= least + 1, (frames, size)
    assert bus.published[messages.station_record_key("f", "tick")] == 1
    assert not any(k.endswith(("/reference", "/input", "/setpoint")) for k in bus.published)
    assert mon.malformed == 0
    for k in range(n):  # every drone, whichever frame carried it (none was oversized)
        err = mon.rows[f"d{k}"].err_m
        assert err is not None and abs(err - 0.001 * k) < 1e-12, (k, err)
    assert "station: up | tick 3" in "\n".join(mon.table())
    mon.close()


def test_echo_with_nobody_watching_puts_nothing_and_starts_once_watched() -> None:
    from station.runtime.echo import BusEcho

    bus = MemoryBus()
    echo = BusEcho(bus, "f", ["d0"])
    tick = {"stamp_ns": 7, "seq": 1, "compute_ms": 1.0, "overrun": False, "overruns_total": 0,
            "n_drones": 1}  # fmt: skip
    batch = [("/d0/reference", b'{"stamp_ns":7}', 1, "Reference", None),
             ("/station/tick", tick, 1, "Tick", None)]  # fmt: skip
    echo.write_batch(batch)
    echo.close()
    assert bus.published == {}  # no subscription matches: no put at all
    got: list[str] = []
    bus.subscribe(messages.fleet_prefix("f") + "/@station/**", lambda k, p: got.append(k))
    echo = BusEcho(bus, "f", ["d0"])
    echo.write_batch(batch)
    echo.close()
    assert sorted(got) == sorted([messages.echo_frame_key("f"),
                                  messages.station_record_key("f", "tick")])  # fmt: skip


def test_echo_frames_round_trip_and_bad_ones_are_counted() -> None:
    rows = [("/cf1/reference", b'{"stamp_ns":1}'), ("/cf2/input", b'{"stamp_ns":2}')]
    frame = messages.encode_echo_frame(rows)
    assert messages.decode_echo_frame(frame) == rows
    assert messages.decode_echo_frame(messages.encode_echo_frame([])) == []
    for bad in (b"", b"swarm-echo 2\n", frame[:-1], messages.ECHO_FRAME_MAGIC + b"no tab\n"):
        try:
            messages.decode_echo_frame(bad)
        except messages.MessageError:
            continue
        raise AssertionError(f"accepted {bad!r}")
    try:
        messages.encode_echo_frame([("/cf1/reference", b"{\n}")])
        raise AssertionError("a payload with a newline was framed")
    except messages.MessageError:
        pass
    bus = MemoryBus()
    mon = FleetMonitor(bus, "f", ["cf1"])
    bus.publish(messages.echo_frame_key("f"), b"garbage")
    bus.publish(messages.echo_frame_key("f"), messages.encode_echo_frame(
        [("/cf1/reference", b"[1]"), ("/zz/input", b'{"stamp_ns":1}')]))  # fmt: skip
    assert mon.malformed == 2  # the frame that is not one, the record that is not a record
    assert mon.rows["cf1"].err_m is None
    mon.close()

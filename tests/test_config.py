"""Fleet files: the shipped ones load; every kind of mistake names file, field path, reason."""

from __future__ import annotations

import copy
import os
import re
import threading
import time
from pathlib import Path
from typing import Any

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from station.config import (
    MAX_DRONES,
    MAX_LAPS,
    MAX_MISSION_S,
    MAX_PERIOD_S,
    MAX_WAYPOINTS,
    MIN_WAYPOINT_SPEED_MPS,
    CrazyflieDrone,
    Fleet,
    SimDrone,
    ZenohSettings,
    check_exposure,
    is_loopback_endpoint,
    load_fleet,
    parse_fleet,
)
from station.errors import ConfigError
from station.textfiles import MAX_FLEET_FILE_BYTES, MAX_YAML_DEPTH, read_credentials_file

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
SHIPPED = sorted(CONFIGS.glob("*.yaml"))

MINIMAL: dict[str, Any] = {
    "name": "t",
    "mission": {
        "trajectory": {
            "shape": "circle",
            "radius_m": 0.5,
            "altitude_m": 1.0,
            "period_s": 8.0,
        }
    },
    "drones": [
        {"kind": "sim", "id": "cf1", "initial_pos_m": [0.5, 0.0, 0.0]},
        {"kind": "sim", "id": "cf2", "initial_pos_m": [-0.5, 0.0, 0.0]},
        {
            "kind": "crazyflie",
            "id": "cf3",
            "radio_uri": "radio://0/80/2M/E7E7E7E703",
            "initial_pos_m": [0.0, 0.5, 0.0],
        },
    ],
}


def write(tmp_path: Path, doc: Any, name: str = "fleet.yaml") -> Path:
    path = tmp_path / name
    path.write_text(doc if isinstance(doc, str) else yaml.safe_dump(doc), encoding="utf-8")
    return path


def error_of(tmp_path: Path, doc: Any) -> str:
    path = write(tmp_path, doc)
    with pytest.raises(ConfigError) as info:
        load_fleet(path)
    message = str(info.value)
    assert str(path) in message, "the message names the file"
    return message


def changed(edit: Any) -> dict[str, Any]:
    doc = copy.deepcopy(MINIMAL)
    edit(doc)
    return doc


def test_shipped_configs_exist() -> None:
    names = {p.name for p in SHIPPED}
    assert {"fleet.yaml", "square.yaml", "setpoint.yaml", "crazyflie.yaml"} <= names


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.name)
def test_every_shipped_config_loads(path: Path) -> None:
    fleet = load_fleet(path)
    assert fleet.source_path == str(path)
    assert fleet.source_text == path.read_text(encoding="utf-8")
    assert fleet.drones
    assert fleet.zenoh.mode == "router"
    assert all(ep.startswith("tcp/127.0.0.1:") for ep in fleet.zenoh.listen)


def test_shipped_configs_say_what_they_promise() -> None:
    fleet = load_fleet(CONFIGS / "fleet.yaml")
    t = fleet.mission.trajectory
    assert len(fleet.drones) == 4 and all(isinstance(d, SimDrone) for d in fleet.drones)
    assert t.shape == "circle" and t.altitude_m == 1.0 and 0.5 <= t.radius_m <= 0.8
    assert t.period_s >= 8.0

    square = load_fleet(CONFIGS / "square.yaml")
    assert square.mission.trajectory.shape == "square"
    assert square.mission.trajectory.altitude_m == 1.0

    sp = load_fleet(CONFIGS / "setpoint.yaml")
    assert len(sp.drones) == 1
    assert sp.mission.trajectory.shape == "setpoint"
    assert sp.mission.trajectory.target_m == (0.6, 0.6, 0.8)

    cf = load_fleet(CONFIGS / "crazyflie.yaml")
    assert all(isinstance(d, CrazyflieDrone) for d in cf.drones)
    assert [d.radio_uri for d in cf.drones] == [  # type: ignore[union-attr]
        f"radio://0/80/2M/E7E7E7E70{i}" for i in range(1, 5)
    ]


def test_defaults() -> None:
    fleet = parse_fleet(copy.deepcopy(MINIMAL))
    c = fleet.controller
    assert (c.horizon, c.ts_s, c.q, c.r, c.tmax_g, c.eps_max_rad) == (
        30,
        0.1,
        (50.0, 5.0),
        10.0,
        1.42,  # the paper's 1.45 asks for more than PWM 60,000 gives at hover_pwm 42,000
        0.1745,
    )
    assert (c.l1, c.l2, c.stale_state_s) == (9, 3, 0.3)
    assert c.p_err_max_m == (1.5, 1.5, 1.5) and c.v_err_max_mps == (1.0, 1.0, 1.5)
    assert fleet.workspace.lo_m == (-2.0, -2.0, 0.0) and fleet.workspace.hi_m == (2.0, 2.0, 2.5)
    assert fleet.mission.takeoff_height_m == 1.0 and fleet.mission.land is True
    assert fleet.zenoh.listen == ["tcp/127.0.0.1:7447"] and fleet.zenoh.lease_ms == 1000
    assert fleet.sim.state_rate_hz == 100.0
    d = fleet.drones[0]
    assert isinstance(d, SimDrone)
    assert (d.mass_kg, d.hover_pwm, d.pose_source, d.attitude_tau_s) == (
        0.033,
        42000,
        "mocap",
        0.05,
    )
    assert fleet.drone_ids == ["cf1", "cf2", "cf3"] and fleet.drone("cf3").kind == "crazyflie"
    # No shared mutable defaults between two fleets.
    assert parse_fleet(copy.deepcopy(MINIMAL)).zenoh.listen is not fleet.zenoh.listen


def test_fleet_is_immutable() -> None:
    fleet = parse_fleet(copy.deepcopy(MINIMAL))
    with pytest.raises(ValueError):
        fleet.name = "other"  # type: ignore[misc]


@pytest.mark.parametrize(
    "edit, path",
    [
        (lambda d: d.update(colour="red"), "colour"),
        (lambda d: d["mission"].update(speed=1), "mission.speed"),
        (lambda d: d["mission"]["trajectory"].update(radiuss=1), "mission.trajectory.radiuss"),
        (lambda d: d["drones"][1].update(mas_kg=0.03), "drones[1].mas_kg"),
        (lambda d: d["drones"][2].update(noise_pos_m=0.1), "drones[2].noise_pos_m"),
        (lambda d: d.update(zenoh={"multicast": True}), "zenoh.multicast"),
        (lambda d: d.update(controller={"horizn": 5}), "controller.horizn"),
        (lambda d: d.update(workspace={"lo": [0, 0, 0]}), "workspace.lo"),
        (lambda d: d.update(sim={"rate": 5}), "sim.rate"),
    ],
)
def test_unknown_key_rejected_with_its_path(tmp_path: Path, edit: Any, path: str) -> None:
    message = error_of(tmp_path, changed(edit))
    assert f": {path}: unknown key" in message


@pytest.mark.parametrize(
    "uri",
    [
        "radio://0/80/2M",
        "radio://0/80/2M/E7E7E7E7",
        "radio://0/80/3M/E7E7E7E701",
        "radio://0/126/2M/E7E7E7E701",
        "usb://0",
        "radio://0/80/2M/E7E7E7E7G1",
        "radio://a/80/2M/E7E7E7E701",
    ],
)
def test_bad_radio_uri(tmp_path: Path, uri: str) -> None:
    message = error_of(tmp_path, changed(lambda d: d["drones"][2].update(radio_uri=uri)))
    assert "drones[2].radio_uri:" in message and "radio://" in message


def test_good_radio_uris() -> None:
    for uri in ("radio://0/0/250K/0123456789", "radio://1/125/1M/e7e7e7e7e7"):
        doc = changed(lambda d, u=uri: d["drones"][2].update(radio_uri=u))
        parse_fleet(doc)


def test_duplicate_ids_and_uris(tmp_path: Path) -> None:
    message = error_of(tmp_path, changed(lambda d: d["drones"][2].update(id="cf1")))
    assert "drones[2].id: duplicate drone id 'cf1' (also drones[0])" in message

    def two_radios(d: dict[str, Any]) -> None:
        twin = dict(d["drones"][2], id="cf4", initial_pos_m=[0.0, -0.5, 0.0])
        twin["radio_uri"] = "radio://0/80/2M/e7e7e7e703"  # addresses are case-insensitive
        d["drones"].append(twin)

    message = error_of(tmp_path, changed(two_radios))
    assert "drones[3].radio_uri:" in message and "drones[2]" in message


@pytest.mark.parametrize(
    "edit, path",
    [
        (lambda d: d["drones"][0].update(mass_kg=-1), "drones[0].mass_kg"),
        (lambda d: d["drones"][0].update(mass_kg=float("nan")), "drones[0].mass_kg"),
        (lambda d: d["drones"][1].update(hover_pwm=70000), "drones[1].hover_pwm"),
        (lambda d: d["drones"][1].update(initial_pos_m=[0, 0]), "drones[1].initial_pos_m"),
        (lambda d: d["drones"][1].update(latency_s=-0.1), "drones[1].latency_s"),
        (lambda d: d["drones"][1].update(pose_source="gps"), "drones[1].pose_source"),
        (lambda d: d["mission"]["trajectory"].update(radius_m=0), "mission.trajectory.radius_m"),
        (
            lambda d: d["mission"]["trajectory"].update(period_s="fast"),
            "mission.trajectory.period_s",
        ),
        (
            lambda d: d["mission"]["trajectory"].update(direction="up"),
            "mission.trajectory.direction",
        ),
        (lambda d: d.update(controller={"horizon": 0}), "controller.horizon"),
        (lambda d: d.update(controller={"q": [50]}), "controller.q"),
        (lambda d: d.update(controller={"tmax_g": 0.9}), "controller.tmax_g"),
        (lambda d: d.update(controller={"l1": 3}), "controller.l1"),
        (lambda d: d.update(controller={"p_err_max_m": [1, 1, -1]}), "controller.p_err_max_m[2]"),
        (lambda d: d.update(zenoh={"lease_ms": 5}), "zenoh.lease_ms"),
        (lambda d: d.update(zenoh={"listen": ["localhost"]}), "zenoh.listen"),
        (lambda d: d.update(name="lab 4"), "name"),
        (lambda d: d.update(drones=[]), "drones"),
        (lambda d: d["drones"][0].update(id="a/b"), "drones[0].id"),
    ],
)
def test_bad_values_named_by_field_path(tmp_path: Path, edit: Any, path: str) -> None:
    message = error_of(tmp_path, changed(edit))
    assert re.search(rf": {re.escape(path)}(\[\d+\])?: ", message), message


def test_unknown_kind_and_shape(tmp_path: Path) -> None:
    message = error_of(tmp_path, changed(lambda d: d["drones"][1].update(kind="blimp")))
    assert "drones[1]:" in message and "'sim', 'crazyflie'" in message
    message = error_of(tmp_path, changed(lambda d: d["mission"]["trajectory"].update(shape="8")))
    assert "mission.trajectory:" in message and "'circle'" in message


def test_missing_fields(tmp_path: Path) -> None:
    message = error_of(tmp_path, changed(lambda d: d["drones"][2].pop("radio_uri")))
    assert "drones[2].radio_uri: required field is missing" in message
    message = error_of(tmp_path, changed(lambda d: d.pop("mission")))
    assert "mission: required field is missing" in message


def test_several_errors_one_line_each(tmp_path: Path) -> None:
    def two(d: dict[str, Any]) -> None:
        d["drones"][0]["mass_kg"] = 0
        d["drones"][1]["hover_pwm"] = 1

    lines = error_of(tmp_path, changed(two)).splitlines()
    assert len(lines) == 2
    assert "drones[0].mass_kg" in lines[0] and "drones[1].hover_pwm" in lines[1]


@pytest.mark.parametrize(
    "edit, needle",
    [
        (lambda d: d["drones"][1].update(initial_pos_m=[5, 0, 0]), "drones[1].initial_pos_m"),
        (lambda d: d["drones"][1].update(initial_pos_m=[0.55, 0, 0]), "drones[1].initial_pos_m"),
        (lambda d: d["mission"]["trajectory"].update(radius_m=3), "mission.trajectory.center_m"),
        (lambda d: d["mission"]["trajectory"].update(altitude_m=4), "mission.trajectory.center_m"),
        (lambda d: d["mission"].update(takeoff_height_m=3), "mission.takeoff_height_m"),
        (lambda d: d.update(workspace={"lo_m": [0, 0, 0], "hi_m": [1, 1, 0]}), "workspace:"),
        (lambda d: d.update(controller={"stale_state_s": 0.05}), "controller:"),
        (lambda d: d.update(controller={"tmax_g": 1.45}), "set tmax_g <= 1.428"),
        (lambda d: d["drones"][2].update(hover_pwm=44200), "drone 'cf3' can give"),
    ],
)
def test_cross_field_rules(tmp_path: Path, edit: Any, needle: str) -> None:
    assert needle in error_of(tmp_path, changed(edit))


def _setpoint_doc(trajectory: dict[str, Any], n_drones: int = 1) -> dict[str, Any]:
    doc = copy.deepcopy(MINIMAL)
    doc["drones"] = doc["drones"][:n_drones]
    doc["mission"]["trajectory"] = {"shape": "setpoint", **trajectory}
    return doc


def test_setpoint_forms(tmp_path: Path) -> None:
    parse_fleet(_setpoint_doc({"target_m": [0.6, 0.6, 0.8]}))
    two = {"targets_m": {"cf1": [0.5, 0.5, 1.0], "cf2": [-0.5, 0.5, 1.0]}}
    assert parse_fleet(_setpoint_doc(two, 2)).mission.trajectory.targets_m["cf2"] == (
        -0.5,
        0.5,
        1.0,
    )

    message = error_of(tmp_path, _setpoint_doc({"target_m": [0.6, 0.6, 0.8]}, 2))
    assert "mission.trajectory.target_m" in message and "collide" in message
    message = error_of(tmp_path, _setpoint_doc({"targets_m": {"cf1": [0, 0, 1]}}, 2))
    assert "mission.trajectory.targets_m" in message and "missing cf2" in message
    many = _setpoint_doc({"targets_m": {"cf1": [0, 0, 1]}}, 1)
    one = many["drones"][0]
    many["drones"] = [
        {**one, "id": f"cf{k}", "initial_pos_m": [-1.9 + 0.35 * k, 0.0, 0.0]} for k in range(1, 11)
    ]
    message = error_of(tmp_path, many)
    assert "missing cf10, cf2, cf3, cf4, cf5, cf6 and 3 more" in message  # one line, not 9 ids
    message = error_of(tmp_path, _setpoint_doc({}))
    assert "exactly one of target_m" in message
    message = error_of(tmp_path, _setpoint_doc({"target_m": [0, 0, 9]}))
    assert "mission.trajectory.target_m: outside the workspace (z = 9" in message


def test_waypoints_and_square() -> None:
    doc = copy.deepcopy(MINIMAL)
    doc["drones"] = doc["drones"][:1]
    doc["mission"]["trajectory"] = {
        "shape": "waypoints",
        "points_m": [[0, 0, 1], [1, 0, 1], [1, 1, 1.5]],
        "speed_mps": 0.4,
    }
    assert len(parse_fleet(doc).mission.trajectory.points_m) == 3
    doc["mission"]["trajectory"]["points_m"] = [[0, 0, 1]]
    with pytest.raises(ConfigError, match=r"mission.trajectory.points_m: "):
        parse_fleet(doc)
    doc = copy.deepcopy(MINIMAL)
    doc["mission"]["trajectory"] = {
        "shape": "square",
        "side_m": 0.8,
        "path_radius_m": 0.4,
        "altitude_m": 1.0,
        "period_s": 12.0,
    }
    assert parse_fleet(doc).mission.trajectory.shape == "square"


@pytest.mark.parametrize(
    "text, needle",
    [
        ("", "empty"),
        ("- a\n- b\n", "a list, not a mapping"),
        ("name: [unclosed\n", "not valid YAML"),
        ("name: a\nname: b\n", "duplicate key 'name'"),
        ("name: !!python/object:os.system x\n", "not valid YAML"),
    ],
)
def test_unreadable_documents(tmp_path: Path, text: str, needle: str) -> None:
    assert needle in error_of(tmp_path, text)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="nope.yaml: cannot read"):
        load_fleet(tmp_path / "nope.yaml")


def test_built_in_code_without_a_file() -> None:
    fleet = Fleet.model_validate(copy.deepcopy(MINIMAL))
    assert fleet.source_path is None and fleet.source_text is None


# --- fleet-file edges: absurd sizes, deep nesting, special files, merge keys -----------------


def _circle(**kw: Any) -> dict[str, Any]:
    doc = copy.deepcopy(MINIMAL)
    doc["mission"]["trajectory"].update(kw)
    return doc


@pytest.mark.parametrize(
    "doc, path",
    [
        (_circle(laps=1e9), "mission.trajectory.laps"),
        (_circle(laps=MAX_LAPS * 1.01), "mission.trajectory.laps"),
        (_circle(period_s=1e12), "mission.trajectory.period_s"),
        (_circle(spin_s=1e12), "mission.trajectory.spin_s"),
        (_circle(laps=MAX_LAPS, period_s=MAX_PERIOD_S), "mission.trajectory"),
        ({**MINIMAL, "workspace": {"lo_m": [-1e300, -2, 0], "hi_m": [2, 2, 2]}},
         "workspace.lo_m[0]"),
        ({**MINIMAL, "zenoh": {"connect_timeout_ms": 10**15}}, "zenoh.connect_timeout_ms"),
        ({**MINIMAL, "sim": {"seed": 10**40}}, "sim.seed"),
    ],
)  # fmt: skip
def test_absurd_sizes_are_config_errors(tmp_path: Path, doc: Any, path: str) -> None:
    message = error_of(tmp_path, doc)
    assert f": {path}: " in message, message


def test_mission_duration_limit_is_stated(tmp_path: Path) -> None:
    message = error_of(tmp_path, _circle(laps=MAX_LAPS, period_s=MAX_PERIOD_S))
    assert "MAX_MISSION_S" in message and f"{MAX_MISSION_S:g} s" in message
    load_fleet(write(tmp_path, _circle(laps=MAX_LAPS, period_s=30.0, spin_s=2.0)))


def test_setpoint_and_waypoint_durations_are_bounded(tmp_path: Path) -> None:
    one = {**copy.deepcopy(MINIMAL), "drones": MINIMAL["drones"][:1]}
    one["mission"] = {"trajectory": {"shape": "setpoint", "target_m": [0, 0, 1], "hold_s": 1e9}}
    assert ": mission.trajectory.hold_s: " in error_of(tmp_path, one)
    one["mission"] = {
        "trajectory": {"shape": "waypoints", "points_m": [[0, 0, 1], [1, 0, 1]], "speed_mps": 1e-9}
    }
    assert ": mission.trajectory.speed_mps: " in error_of(tmp_path, one)
    one["mission"]["trajectory"].update(speed_mps=MIN_WAYPOINT_SPEED_MPS,
                                        points_m=[[-1.9, 0, 1], [1.9, 0, 1]] * 10)  # fmt: skip
    assert "MAX_MISSION_S" in error_of(tmp_path, one)  # 72 m at 1 cm/s: two hours
    one["mission"]["trajectory"]["points_m"] = [[0, 0, 1]] * (MAX_WAYPOINTS + 1)
    assert ": mission.trajectory.points_m: " in error_of(tmp_path, one)


def test_drone_count_is_bounded(tmp_path: Path) -> None:
    doc = copy.deepcopy(MINIMAL)
    doc["drones"] = [
        {"kind": "sim", "id": f"d{i}", "initial_pos_m": [-1.9 + 0.25 * (i % 16), 0.0, 0.0]}
        for i in range(MAX_DRONES + 1)
    ]
    message = error_of(tmp_path, doc)
    assert ": drones: " in message and str(MAX_DRONES) in message


@pytest.mark.parametrize("seed", range(4))
def test_drones_starting_too_close_are_refused_naming_the_first_pair(seed: int) -> None:
    import math
    import random

    from station.config import MIN_SEPARATION_M, parse_fleet

    rng = random.Random(seed)
    n = 60
    pts = [[rng.uniform(-1.9, 1.9), rng.uniform(-1.9, 1.9), rng.choice([0.0, 0.1, 0.3])]
           for _ in range(n)]  # fmt: skip
    doc = copy.deepcopy(MINIMAL)
    doc["drones"] = [{"kind": "sim", "id": f"d{i}", "initial_pos_m": p} for i, p in enumerate(pts)]
    # the first pair a loop over every pair meets (i ascending, then j < i ascending)
    first = next(((i, j) for i in range(n) for j in range(i)
                  if math.dist(pts[i], pts[j]) < MIN_SEPARATION_M), None)  # fmt: skip
    assert first is not None  # 60 drones in 4 m x 4 m: some start too close
    i, j = first
    with pytest.raises(ConfigError) as info:
        parse_fleet(doc)
    assert (
        f"drones[{i}].initial_pos_m: {math.dist(pts[i], pts[j]):.3f} m from drones[{j}] "
        f"(at least {MIN_SEPARATION_M} m apart)"
    ) in str(info.value)


def _loads_within(path: Path, seconds: float = 10.0) -> str:
    """The ConfigError message of load_fleet(path), failing (not hanging) if it blocks."""
    out: list[BaseException] = []

    def run() -> None:
        try:
            load_fleet(path)
        except BaseException as exc:  # noqa: BLE001 (reported to the test thread)
            out.append(exc)

    t = threading.Thread(target=run, daemon=True)
    t.start()
    t.join(seconds)
    assert not t.is_alive(), f"load_fleet({path}) still running after {seconds} s"
    assert out and isinstance(out[0], ConfigError), out
    message = str(out[0])
    assert str(path) in message, message
    return message


def test_deep_flow_nesting_is_refused_quickly(tmp_path: Path) -> None:
    depth = 100_000
    path = write(tmp_path, "name: " + "[" * depth + "]" * depth + "\n")
    t0 = time.monotonic()
    message = _loads_within(path)
    assert "nested deeper than" in message and "MAX_YAML_DEPTH" in message
    assert "Traceback" not in message
    assert time.monotonic() - t0 < 5.0


def test_deep_block_nesting_is_refused(tmp_path: Path) -> None:
    lines = [("  " * i) + "a:" for i in range(MAX_YAML_DEPTH + 5)]
    path = write(tmp_path, "\n".join(lines) + " 1\n")
    assert "nested deeper than" in _loads_within(path)


def test_nesting_at_the_limit_is_yaml_not_a_depth_error(tmp_path: Path) -> None:
    depth = MAX_YAML_DEPTH - 2  # the document mapping and the value's own level
    path = write(tmp_path, "name: " + "[" * depth + "]" * depth + "\n")
    message = _loads_within(path)
    assert "nested deeper" not in message and ": name: " in message


def test_alias_bomb_is_refused(tmp_path: Path) -> None:
    lines = ["a0: &a0 [x, x, x, x, x, x, x, x, x, x]"]
    for i in range(1, 9):
        lines.append(f"a{i}: &a{i} [" + ", ".join([f"*a{i - 1}"] * 10) + "]")
    path = write(tmp_path, "\n".join(lines) + "\n")  # 10**9 strings once expanded
    assert "MAX_YAML_NODES" in _loads_within(path)


def test_fifo_does_not_hang(tmp_path: Path) -> None:
    fifo = tmp_path / "fleet.yaml"
    os.mkfifo(fifo)
    assert "a FIFO" in _loads_within(fifo)


def test_directory_and_devices_are_refused(tmp_path: Path) -> None:
    assert "a directory" in _loads_within(tmp_path)
    if os.path.exists("/dev/zero"):
        assert "a character device" in _loads_within(Path("/dev/zero"))


def test_file_size_is_capped(tmp_path: Path) -> None:
    path = tmp_path / "big.yaml"
    path.write_bytes(b"# " + b"x" * MAX_FLEET_FILE_BYTES + b"\n")
    message = _loads_within(path)
    assert "over the limit" in message and str(MAX_FLEET_FILE_BYTES) in message


def test_binary_file_is_a_clear_error(tmp_path: Path) -> None:
    path = tmp_path / "bin.yaml"
    path.write_bytes(b"name: \xff\xfe\n")
    assert "not UTF-8" in _loads_within(path)


MERGE = """
name: t
mission:
  trajectory: {shape: circle, radius_m: 0.5, altitude_m: 1.0, period_s: 8.0}
x-drone: &drone
  kind: sim
  mass_kg: 0.034
  noise_pos_m: 0.002
drones:
  - <<: *drone
    id: cf1
    initial_pos_m: [0.5, 0.0, 0.0]
  - <<: *drone
    id: cf2
    mass_kg: 0.030
    initial_pos_m: [-0.5, 0.0, 0.0]
"""


def test_yaml_merge_keys_work(tmp_path: Path) -> None:
    # The fleet model forbids unknown keys: the anchor lives inside a drone here.
    text = MERGE.replace("x-drone: &drone\n  kind: sim\n  mass_kg: 0.034\n  noise_pos_m: 0.002\n",
                         "")  # fmt: skip
    text = text.replace(
        "  - <<: *drone\n    id: cf1\n",
        "  - &drone\n    kind: sim\n    mass_kg: 0.034\n    noise_pos_m: 0.002\n    id: cf1\n",
        1,
    )
    fleet = load_fleet(write(tmp_path, text))
    cf1, cf2 = fleet.drones
    assert (cf1.id, cf1.mass_kg, cf2.id, cf2.mass_kg) == ("cf1", 0.034, "cf2", 0.030)
    assert isinstance(cf2, SimDrone) and cf2.noise_pos_m == 0.002
    assert cf2.initial_pos_m == (-0.5, 0.0, 0.0)  # the mapping's own key overrides the merge


def test_merge_key_with_unknown_anchor_key_is_still_unknown(tmp_path: Path) -> None:
    assert ": x-drone: unknown key" in error_of(tmp_path, MERGE)


def test_duplicates_next_to_a_merge_key_are_still_errors(tmp_path: Path) -> None:
    text = MERGE.replace("    id: cf2\n", "    id: cf2\n    id: cf3\n")
    assert "duplicate key 'id'" in error_of(tmp_path, text)


# --- security section and network exposure ----------------------------------------------------

GOOD_CREDENTIALS = """\
# fleet t
station:station-password-1
sim:sim-password-0001

operator:operator-password
"""


def _secure(tmp_path: Path, doc: dict[str, Any], creds: str = GOOD_CREDENTIALS,
            mode: int = 0o600) -> Path:  # fmt: skip
    cred = tmp_path / "fleet.credentials"
    cred.write_text(creds, encoding="utf-8")
    cred.chmod(mode)
    doc = {**copy.deepcopy(doc), "security": {"credentials_file": "fleet.credentials",
                                              **doc.get("security", {})}}  # fmt: skip
    return write(tmp_path, doc)


def test_security_section_loads_with_paths_relative_to_the_fleet_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = _secure(tmp_path, MINIMAL)
    monkeypatch.chdir("/")
    fleet = load_fleet(path)
    assert fleet.security is not None
    assert fleet.security.credentials_file == str(tmp_path / "fleet.credentials")
    assert fleet.security.operators == ["operator"] and fleet.security.monitors == ["monitor"]
    assert read_credentials_file(fleet.security.credentials_file)["sim"] == "sim-password-0001"
    assert load_fleet(write(tmp_path, MINIMAL, "plain.yaml")).security is None


@pytest.mark.parametrize("mode", [0o640, 0o604, 0o644, 0o660, 0o602])
def test_credentials_readable_by_others_are_refused(tmp_path: Path, mode: int) -> None:
    path = _secure(tmp_path, MINIMAL, mode=mode)
    with pytest.raises(ConfigError) as info:
        load_fleet(path)
    message = str(info.value)
    assert message.startswith(f"{path}: security.credentials_file: ")
    assert "fleet.credentials" in message and "chmod 600" in message


@pytest.mark.parametrize(
    "creds, needle",
    [
        ("", "no 'user:password' line"),
        ("station\n", "line 1: expected 'user:password'"),
        ("sta tion:long-enough-password\n", "user name"),
        ("station:short\n", "shorter than"),
        ("station:has a space in it\n", "printable ASCII"),
        ("station:long-enough-pw:with-colon\n", "printable ASCII"),
        ("station:long-enough-password\nstation:long-enough-password2\n", "given twice"),
    ],
)
def test_malformed_credentials(tmp_path: Path, creds: str, needle: str) -> None:
    path = _secure(tmp_path, MINIMAL, creds=creds)
    with pytest.raises(ConfigError) as info:
        load_fleet(path)
    message = str(info.value)
    assert "security.credentials_file" in message and needle in message, message
    assert "long-enough" not in message, "a password must never be printed"


def test_missing_or_special_credentials_file(tmp_path: Path) -> None:
    doc = {**MINIMAL, "security": {"credentials_file": "nope.txt"}}
    assert "security.credentials_file" in error_of(tmp_path, doc)
    os.mkfifo(tmp_path / "fifo")
    doc = {**MINIMAL, "security": {"credentials_file": "fifo"}}
    assert "a FIFO" in _loads_within(write(tmp_path, doc))


def test_security_section_is_strict(tmp_path: Path) -> None:
    doc = {**MINIMAL, "security": {"credentials_file": "c", "password": "x"}}
    assert ": security.password: unknown key" in error_of(tmp_path, doc)
    doc = {**MINIMAL, "security": {"credentials_file": "c", "operators": ["station"]}}
    assert "reserved" in error_of(tmp_path, doc)
    doc = {**MINIMAL, "security": {"credentials_file": "c", "monitors": ["operator"]}}
    assert "also in operators" in error_of(tmp_path, doc)


@pytest.mark.parametrize(
    "endpoint, loopback",
    [
        ("tcp/127.0.0.1:7447", True),
        ("tcp/127.0.0.2:7447", True),
        ("tcp/[::1]:7447", True),
        ("tls/localhost:7447", True),
        ("tcp/127.0.0.1:7447#iface=lo", True),
        ("unixsock-stream//tmp/zenoh.sock", True),
        ("tcp/0.0.0.0:7447", False),
        ("tcp/[::]:7447", False),
        ("tcp/192.168.1.10:7447", False),
        ("tls/station.lab:7447", False),
    ],
)
def test_is_loopback_endpoint(endpoint: str, loopback: bool) -> None:
    assert is_loopback_endpoint(endpoint) is loopback


@pytest.mark.parametrize("endpoint", ["tcp/0.0.0.0:7447", "tcp/192.168.1.10:7447", "tcp/[::]:1"])
def test_listening_beyond_loopback_needs_security(tmp_path: Path, endpoint: str) -> None:
    doc = {**MINIMAL, "zenoh": {"listen": ["tcp/127.0.0.1:7447", endpoint]}}
    message = error_of(tmp_path, doc)
    assert ": zenoh.listen[1]: " in message and "allow_remote" in message
    message = str(pytest.raises(ConfigError, load_fleet, _secure(tmp_path, doc)).value)
    assert ": zenoh.listen[1]: " in message and "allow_remote: true" in message
    doc["security"] = {"allow_remote": True}
    message = str(pytest.raises(ConfigError, load_fleet, _secure(tmp_path, doc)).value)
    assert ": zenoh.listen[1]: " in message and "tls/" in message


def _tls_files(tmp_path: Path) -> dict[str, str]:
    for name in ("ca.pem", "cert.pem", "key.pem"):
        (tmp_path / name).write_text("-----BEGIN PLACEHOLDER-----\n", encoding="utf-8")
    (tmp_path / "key.pem").chmod(0o600)
    return {"ca_file": "ca.pem", "cert_file": "cert.pem", "key_file": "key.pem"}


def test_remote_tls_listen_with_allow_remote_loads(tmp_path: Path) -> None:
    doc = {
        **MINIMAL,
        "zenoh": {"listen": ["tcp/127.0.0.1:7447", "tls/0.0.0.0:7448"]},
        "security": {"allow_remote": True, "tls": _tls_files(tmp_path)},
    }
    fleet = load_fleet(_secure(tmp_path, doc))
    assert fleet.security is not None and fleet.security.tls is not None
    assert fleet.security.tls.key_file == str(tmp_path / "key.pem")
    # workers run on the station's machine: they connect through loopback only
    assert fleet.zenoh.client_of().connect == ["tcp/127.0.0.1:7447"]


def test_tls_endpoint_needs_tls_settings_and_a_private_key(tmp_path: Path) -> None:
    doc = {**MINIMAL, "zenoh": {"listen": ["tls/127.0.0.1:7448"]}}
    assert ": zenoh.listen[0]: " in error_of(tmp_path, doc)
    doc["security"] = {"tls": _tls_files(tmp_path)}
    load_fleet(_secure(tmp_path, doc))
    (tmp_path / "key.pem").chmod(0o644)
    message = str(pytest.raises(ConfigError, load_fleet, _secure(tmp_path, doc)).value)
    assert "security.tls.key_file" in message and "key.pem" in message


def test_check_exposure_for_command_line_settings() -> None:
    settings = ZenohSettings(mode="router", listen=["tcp/0.0.0.0:7447"])
    with pytest.raises(ValueError, match=r"^--listen\[0\]: 'tcp/0\.0\.0\.0:7447'"):
        check_exposure(settings, None, prefix="--")
    check_exposure(ZenohSettings(mode="router", listen=["tcp/127.0.0.1:7447"]), None)


# --- property: any document is a Fleet or a ConfigError, never another exception --------------

_yaml_scalar = (
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=20)
    | st.sampled_from([10**40, -(10**40), 1e308, float("nan"), float("inf"), "0.0.0.0", "<<"])
)  # fmt: skip
_yaml_value = st.recursive(
    _yaml_scalar,
    lambda inner: (
        st.lists(inner, max_size=4)
        | st.dictionaries(st.text(max_size=10) | st.integers(), inner, max_size=4)
    ),
    max_leaves=15,
)
_FIELDS = ["name", "zenoh", "controller", "workspace", "mission", "sim", "security", "drones"]


@settings(deadline=None, max_examples=150, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_any_document_is_a_fleet_or_a_config_error(tmp_path_factory: Any, data: Any) -> None:
    doc = copy.deepcopy(MINIMAL)
    for _ in range(data.draw(st.integers(1, 3))):
        doc[data.draw(st.sampled_from(_FIELDS))] = data.draw(_yaml_value)
    path = tmp_path_factory.mktemp("prop") / "fleet.yaml"
    path.write_text(yaml.safe_dump(doc, allow_unicode=True), encoding="utf-8")
    try:
        load_fleet(path)
    except ConfigError as exc:
        assert str(path) in str(exc)


@settings(deadline=None, max_examples=150, suppress_health_check=[HealthCheck.too_slow])
@given(text=st.text(max_size=300) | st.binary(max_size=300).map(lambda b: b.decode("latin-1")))
def test_any_text_is_a_fleet_or_a_config_error(tmp_path_factory: Any, text: str) -> None:
    path = tmp_path_factory.mktemp("prop") / "fleet.yaml"
    path.write_text(text, encoding="utf-8", errors="surrogatepass")
    try:
        load_fleet(path)
    except ConfigError as exc:
        assert str(path) in str(exc)

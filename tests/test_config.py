"""Fleet files: the shipped ones load; every kind of mistake names file, field path, reason."""

from __future__ import annotations

import copy
import re
from pathlib import Path
from typing import Any

import pytest
import yaml

from station.config import (
    CrazyflieDrone,
    Fleet,
    SimDrone,
    load_fleet,
    parse_fleet,
)
from station.errors import ConfigError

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
    assert "mission.trajectory.targets_m" in message and "missing ['cf2']" in message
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

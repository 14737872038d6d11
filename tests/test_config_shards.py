"""The fleet file's ``shards`` and ``routers``: every drone in exactly one shard, and every
mistake named by file, field, shard and drone."""

from __future__ import annotations

import copy
import re
from pathlib import Path
from typing import Any

import pytest

from station.config import load_fleet, parse_fleet
from station.errors import ConfigError
from station.identity import worker_shard

CONFIGS = Path(__file__).resolve().parents[1] / "configs"

FLEET: dict[str, Any] = {
    "name": "t",
    "zenoh": {"listen": ["tcp/127.0.0.1:7500"]},
    "mission": {
        "trajectory": {"shape": "circle", "radius_m": 0.6, "altitude_m": 1.0, "period_s": 8.0}
    },  # fmt: skip
    "drones": [
        {"kind": "sim", "id": "a1", "initial_pos_m": [0.5, 0.0, 0.0]},
        {"kind": "sim", "id": "a2", "initial_pos_m": [-0.5, 0.0, 0.0]},
        {"kind": "sim", "id": "b1", "initial_pos_m": [0.0, 0.5, 0.0]},
        {"kind": "sim", "id": "b2", "initial_pos_m": [0.0, -0.5, 0.0]},
    ],
}


def fleet(**top: Any) -> Any:
    doc = copy.deepcopy(FLEET)
    doc.update(top)
    return parse_fleet(doc, "f.yaml")


def error(**top: Any) -> str:
    with pytest.raises(ConfigError) as info:
        fleet(**top)
    return str(info.value)


def test_a_list_and_a_glob_split_the_fleet_and_derive_each_shards_router() -> None:
    f = fleet(shards={"a": {"drones": ["a2", "a1"]}, "b": {"match": "b*"}})
    assert f.shard_drones("a") == ["a1", "a2"]  # fleet order, whatever the list's order
    assert f.shard_drones("b") == ["b1", "b2"]
    assert [f.shard_of(d) for d in f.drone_ids] == ["a", "a", "b", "b"]
    a, b = f.shard_zenoh("a"), f.shard_zenoh("b")
    assert (a.mode, a.listen, a.connect) == ("router", ["tcp/127.0.0.1:7500"], [])
    # the second shard listens one port up and connects to the first: one connected network
    assert (b.mode, b.listen, b.connect) == ("router", ["tcp/127.0.0.1:7501"],
                                             ["tcp/127.0.0.1:7500"])  # fmt: skip
    assert worker_shard(f, ["b1", "b2"]) == "b"
    with pytest.raises(ConfigError, match=r"^t: shards: one worker's drones must belong to "
                                          r"one shard; a2 is in a, b1 is in b"):  # fmt: skip
        worker_shard(f, ["a2", "b1"])
    assert worker_shard(fleet(), ["a1"]) is None


def test_a_shard_of_its_own_router_keeps_it() -> None:
    own = {"mode": "router", "listen": ["tcp/127.0.0.1:7600"], "connect": ["tcp/127.0.0.1:7500"]}
    f = fleet(shards={"a": {"match": "a*"}, "b": {"match": "b*", "zenoh": own}})
    assert f.shard_zenoh("b").listen == ["tcp/127.0.0.1:7600"]


@pytest.mark.parametrize(
    ("shards", "message"),
    [
        ({"a": {"match": "*"}, "b": {"match": "b*"}},
         "f.yaml: shards: drone 'b1' is in shards a and b (every drone belongs to exactly one "
         "shard)"),
        ({"a": {"drones": ["a1", "a2"]}, "b": {"drones": ["b1"]}},
         "f.yaml: shards: drone 'b2' is in no shard"),
        ({"a": {"drones": ["a1", "a2", "a3"]}, "b": {"match": "b*"}},
         "f.yaml: shards.a.drones[2]: no drone with id 'a3'"),
        ({"a": {"match": "a*"}, "b": {"match": "b*"}, "c": {"match": "c*"}},
         "f.yaml: shards.c: owns no drone (match 'c*' names none)"),
        ({"a": {"match": "a*", "drones": ["a1"]}, "b": {"match": "b*"}},
         "f.yaml: shards.a: give exactly one of drones (a list of ids) or match (a glob)"),
        ({"a": {}, "b": {"match": "b*"}},
         "f.yaml: shards.a: give exactly one of drones"),
        ({"a": {"match": "a?"}, "b": {"match": "b*"}},
         "f.yaml: shards.a.match: String should match pattern"),
        ({"a": {"match": "a*", "zenoh": {"mode": "peer"}}, "b": {"match": "b*"}},
         "f.yaml: shards.a: zenoh.mode: a shard's session is its machine's router"),
        ({"a": {"match": "a*", "zenoh": {"listen": ["tcp/0.0.0.0:7447"]}}, "b": {"match": "b*"}},
         "f.yaml: shards.a.zenoh.listen[0]: 'tcp/0.0.0.0:7447' is reachable from other "
         "machines"),
        ({"a": {"match": "a*", "bogus": 1}, "b": {"match": "b*"}},
         "f.yaml: shards.a.bogus: unknown key"),
    ],
)  # fmt: skip
def test_every_shard_mistake_is_named(shards: dict[str, Any], message: str) -> None:
    assert message in error(shards=shards)


def test_routers_are_checked_like_the_fleets_own_session() -> None:
    msg = error(routers={"sim1": {"listen": ["tcp/10.0.0.3:7447"]}})
    assert "f.yaml: routers.sim1.listen[0]: 'tcp/10.0.0.3:7447' is reachable from other" in msg
    msg = error(shards={"sim1": {"match": "*"}}, routers={"sim1": {}})
    assert "f.yaml: shards.sim1: 'sim1' is also the name of routers.sim1" in msg


def test_one_crazyradio_belongs_to_one_shard() -> None:
    radios = [
        {"kind": "crazyflie", "id": f"r{k}", "radio_uri": f"radio://0/80/2M/E7E7E7E70{k}",
         "initial_pos_m": [0.5 * k - 1.0, 1.0, 0.0]}
        for k in (1, 2)
    ]  # fmt: skip
    doc = copy.deepcopy(FLEET)
    doc["drones"] = doc["drones"] + radios
    doc["shards"] = {"a": {"drones": ["a1", "a2", "b1", "b2", "r1"]}, "b": {"drones": ["r2"]}}
    with pytest.raises(ConfigError, match=re.escape(
            "f.yaml: shards: drone 'r2' (shard b) is on Crazyradio 0 of shard a")):  # fmt: skip
        parse_fleet(doc, "f.yaml")


def test_the_shipped_sharded_fleet_splits_the_default_fleet_in_two() -> None:
    whole = load_fleet(CONFIGS / "fleet.yaml")
    sharded = load_fleet(CONFIGS / "fleet-sharded.yaml")
    assert sharded.drone_ids == whole.drone_ids
    assert sharded.mission == whole.mission
    halves = [sharded.shard_drones(s) for s in sharded.shards or {}]
    assert sorted(sum(halves, [])) == sorted(whole.drone_ids)
    assert [len(h) for h in halves] == [2, 2]


def test_a_fleet_with_a_motion_capture_bridge_is_not_sharded_yet() -> None:
    doc = copy.deepcopy(FLEET)
    doc["drones"].append({"kind": "crazyflie", "id": "r1", "radio_uri": "radio://0/80/2M/E7E7E7E701",
                          "initial_pos_m": [1.0, 1.0, 0.0]})  # fmt: skip
    doc["mocap"] = {"system": "mock"}
    doc["shards"] = {"a": {"match": "a*"}, "b": {"drones": ["b1", "b2", "r1"]}}
    msg = r"f.yaml: shards: a fleet with a motion-capture bridge \(mocap section\) cannot be"
    with pytest.raises(ConfigError, match=msg):
        parse_fleet(doc, "f.yaml")

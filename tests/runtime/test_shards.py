"""Shards without processes: the fleet-wide start on the shared tick grid, one shard's rows of
the whole plan, its narrowed subscriptions and the per-shard copy check (MemoryBus)."""

from __future__ import annotations

import io

import numpy as np
import pytest
from test_loop import PD, fleet_doc

from station.config import parse_fleet
from station.errors import ConfigError, StationError
from station.identity import shard_alive_key
from station.io.bus import MemoryBus
from station.io.console import Console
from station.messages import (
    Command,
    State,
    command_key,
    decode,
    encode,
    state_key,
    station_alive_key,
)
from station.mission.modes import ModeCommand
from station.mission.planning import build_mission
from station.runtime.runner import StationRunner
from station.runtime.shards import (
    START_LEAD_S,
    FleetCommands,
    ShardBus,
    ShardRole,
    forward_stdin,
    grid_start_ns,
    run_router,
    shard_fleet,
    shard_plan,
    shard_workers,
)

PERIOD_NS = 100_000_000


def sharded(**top: object):
    doc = fleet_doc()
    doc["shards"] = {"sa": {"drones": ["a"]}, "sb": {"drones": ["b"]}}
    doc.update(top)
    return parse_fleet(doc)


def start(stamp_ns: int, drone: str | None = None, sender: str = "0a") -> tuple:
    msg = Command(seq=1, stamp_ns=stamp_ns, sender=sender, command="start", drone=drone)
    return ModeCommand("start", None if drone is None else 0, "zenoh"), msg


def test_a_fleet_wide_start_is_applied_on_the_grid_tick_after_its_lead() -> None:
    role = ShardRole("f", "sa", PERIOD_NS)
    stamp = 12_345_000_000  # 12.345 s: + 0.3 s lead = 12.645 s, next grid tick 12.7 s
    assert role.start_tick_ns(stamp) == 12_700_000_000
    out = Console(io.StringIO(), live=False)
    cmd, msg = start(stamp)
    assert role.hold(cmd, msg, out)
    assert role.due(12_600_000_000) == []  # the tick before: not yet
    # a tick a little early (sleep jitter) is still that tick: within half a period
    assert role.due(12_697_000_000) == [cmd]
    assert role.start_wall_ns == 12_700_000_000
    assert role.due(12_800_000_000) == []  # applied once
    # what is not a fleet-wide start from the bus passes at once
    for cmd, msg in (start(stamp, drone="a"), start(stamp, sender="")):
        assert not role.hold(cmd, msg, out)
    land = Command(seq=2, stamp_ns=stamp, sender="0a", command="land")
    assert not role.hold(ModeCommand("land", None, "zenoh"), land, out)


@pytest.mark.parametrize("received_after_s", [0.0, 0.05, 0.29])
def test_shards_receiving_one_start_at_different_times_take_off_on_one_tick(
    received_after_s: float,
) -> None:
    """Each shard ticks on the wall-clock grid with its own jitter; the tick it applies the
    start on depends only on the command's stamp."""
    stamp = 1_000_012_345_678
    taken = []
    rng = np.random.default_rng(1)
    for arrival_s in (0.0, received_after_s):
        role = ShardRole("f", "s", PERIOD_NS)
        cmd, msg = start(stamp)
        held = False
        k = (stamp + round(arrival_s * 1e9)) // PERIOD_NS + 1
        while True:
            wall = k * PERIOD_NS + int(rng.integers(-3_000_000, 3_000_000))  # +-3 ms jitter
            if not held:
                held = role.hold(cmd, msg, Console(io.StringIO(), live=False))
            if role.due(wall):
                taken.append(k)
                break
            k += 1
    assert taken[0] == taken[1]
    assert taken[0] * PERIOD_NS >= stamp + START_LEAD_S * 1e9


def test_the_tick_grid_starts_on_a_multiple_of_the_period_of_the_wall_clock() -> None:
    mono, wall = 5_000_000_123, 1_765_000_000_042_000_000 + 37_654_321
    start_ns = grid_start_ns(PERIOD_NS, lambda: mono, lambda: wall)
    assert 0 <= start_ns - mono < PERIOD_NS
    assert (wall + start_ns - mono) % PERIOD_NS == 0


def test_a_shard_flies_its_rows_of_the_whole_fleets_plan() -> None:
    fleet = sharded()
    whole = build_mission(fleet)
    part = shard_plan(whole, shard_fleet(fleet, "sb").drone_ids)
    assert part.drone_ids == ("b",)
    for t in np.linspace(0.0, whole.reference.duration_s, 50):
        mine, all_ = part.reference.evaluate(t), whole.reference.evaluate(t)
        np.testing.assert_array_equal(mine.pos_m, all_.pos_m[[1]])
        np.testing.assert_array_equal(mine.vel_mps, all_.vel_mps[[1]])
    assert part.phases == whole.phases
    np.testing.assert_array_equal(part.initial_pos_m, whole.initial_pos_m[[1]])
    # a lone simulator is still named after its first drone: unique across the shards
    assert [w.name for w in shard_workers(fleet, "sa")] == ["sim-a"]
    assert shard_fleet(fleet, "sb").zenoh.listen == ["tcp/127.0.0.1:7448"]


def test_a_shard_subscribes_to_its_own_drones_states_only() -> None:
    bus = MemoryBus()
    latest = ShardBus(bus, "f", ["a1"]).subscribe_latest(state_key("f", "*"))
    for d in ("a1", "b1"):
        msg = State(seq=1, stamp_ns=1, drone=d, pos_m=(0.0, 0.0, 0.0), vel_mps=(0.0, 0.0, 0.0),
                    yaw_rad=0.0)  # fmt: skip
        bus.publish(state_key("f", d), encode(msg))
    assert list(latest.take()) == [state_key("f", "a1")]
    assert latest.take_rejected() == {}  # the other shard's state never reached it
    latest.undeclare()


def runner(fleet, shard: str, bus: MemoryBus) -> StationRunner:
    sub = shard_fleet(fleet, shard)
    plan = shard_plan(build_mission(fleet), sub.drone_ids)
    role = ShardRole(fleet.name, shard, PERIOD_NS)
    others = [d for d in fleet.drone_ids if d not in plan.drone_ids]
    r = StationRunner(sub, plan, PD(), ShardBus(bus, fleet.name, plan.drone_ids, others),
                      console=Console(io.StringIO(), live=False), shard=role)  # fmt: skip
    bus.declare_token(role.token_key(r.station_id))  # as station up does
    return r


def test_two_shards_of_a_fleet_run_but_a_second_copy_of_one_refuses() -> None:
    fleet = sharded()
    bus = MemoryBus()
    a = runner(fleet, "sa", bus)
    b = runner(fleet, "sb", bus)  # another shard of the same fleet: fine
    with pytest.raises(StationError, match=r"another station of fleet 'looptest' is running "
                       rf"\(station {a.station_id}\): one station per shard \(sa\)"):  # fmt: skip
        runner(fleet, "sa", bus)
    assert sorted(bus.alive_tokens(station_alive_key("looptest"))) == sorted(
        station_alive_key("looptest", r.station_id) for r in (a, b)
    )
    assert bus.alive_tokens(shard_alive_key("looptest", "sb")) == [
        shard_alive_key("looptest", "sb", b.station_id)
    ]


def test_a_shards_stdin_commands_go_to_the_whole_fleet() -> None:
    bus = MemoryBus()
    got: list[Command] = []
    bus.subscribe(command_key("looptest"), lambda k, p: got.append(decode(Command, p)))
    out = io.StringIO()
    cmds = FleetCommands(bus, sharded(), watch=False)
    lines = io.StringIO("start\n\nfly away\nstop b\nland no/such\n")
    forward_stdin(lines, cmds, Console(out, live=False)).join(5.0)
    assert [(c.command, c.drone) for c in got] == [("start", None), ("stop", "b")]
    assert len({c.sender for c in got}) == 1 and [c.seq for c in got] == [1, 2]
    text = out.getvalue()
    assert "unknown command 'fly away'" in text and "command 'land no/such' not sent" in text


def test_station_router_names_what_is_missing() -> None:
    import threading

    stop = threading.Event()
    out = Console(io.StringIO(), live=False)
    with pytest.raises(ConfigError, match=r"^looptest: routers: no router 'h1' \(the file has "
                                          r"none\)"):  # fmt: skip
        run_router(sharded(), "h1", None, stop, out)
    with pytest.raises(ConfigError, match=r"security: a router of its own needs the fleet's "
                                          r"credentials file"):  # fmt: skip
        run_router(sharded(routers={"h1": {}}), "h1", None, stop, out)


def test_a_command_for_another_shards_drone_is_that_shards_not_a_drop() -> None:
    bus = MemoryBus()
    seen: list[bytes] = []
    ShardBus(bus, "looptest", ["a"], others=["b"]).subscribe(
        command_key("looptest"), lambda k, p: seen.append(p)
    )

    def cmd(drone: str | None) -> bytes:
        return encode(Command(seq=1, stamp_ns=1, sender="0a", command="stop", drone=drone))

    payloads = [cmd("b"), cmd("a"), cmd(None), cmd("zz"), b"{not json"]
    for p in payloads:
        bus.publish(command_key("looptest"), p)
    assert seen == payloads[1:]  # own, fleet-wide, unknown and malformed go on to be checked
    # end to end: shard sa's station counts no drop for a command to shard sb's drone
    fleet = sharded()
    a = runner(fleet, "sa", bus)
    stop_b = Command(seq=2, stamp_ns=a.wall_ns(), sender="0a", command="stop", drone="b")
    bus.publish(command_key("looptest"), encode(stop_b))
    a._take_inputs(a.clock_ns(), a.wall_ns())
    assert a.dropped == {}

"""Faults and lies the station must survive: stale, future and replayed messages, floods, a
second station, a pause, a failing tick. The runner over a MemoryBus on a simulated clock."""

from __future__ import annotations

import pytest
from test_loop import PD, TS, Harness

from station.errors import StationError
from station.messages import (
    Command,
    State,
    Status,
    command_key,
    encode,
    state_key,
    station_alive_key,
    status_key,
)
from station.mission.modes import ModeCommand


def fly_to_tracking(h: Harness) -> None:
    h.publish_states()
    h.runner.tick(h.clock.ns, [ModeCommand("start", None, "test")])
    for _ in range(40):  # past take-off (3.1 s)
        h.clock.sleep(TS)
        h.advance_plant()
        h.runner.tick(h.clock.ns)
    assert [h.setpoints[d][-1].mode for d in "ab"] == ["tracking", "tracking"]


def state(h: Harness, seq: int, stamp_ns: int, z: float = 1.0, sender: str = "77") -> bytes:
    return encode(State(seq=seq, stamp_ns=stamp_ns, sender=sender, drone="a", pos_m=(0.0, 0.0, z),
                        vel_mps=(0.0, 0.0, 0.0), yaw_rad=0.0))  # fmt: skip


def test_old_future_and_replayed_states_are_dropped_and_counted() -> None:
    h = Harness()
    now = h.clock.wall()
    key = state_key("looptest", "a")
    h.bus.publish(key, state(h, 5, now))
    h.runner.tick(h.clock.ns)
    assert h.runner.intake.states.stamp_ns[0] == now  # fresh: taken
    cases = [
        state(h, 6, now - 5 * 10**9, z=0.5),  # 5 s old (the stale limit is 0.3 s)
        state(h, 7, now + 3600 * 10**9, z=0.5),  # an hour in the future
        state(h, 5, now, z=0.5),  # the same seq again from the same sender
        state(h, 4, now, z=0.5),  # an older seq
    ]
    for k, payload in enumerate(cases, start=1):
        h.bus.publish(key, payload)
        h.clock.sleep(TS)
        h.runner.tick(h.clock.ns)
        assert h.runner.dropped["state"] == k
        assert h.runner.intake.states.pos_m[0, 2] == 1.0  # the lie never reached the step
    # a restarted worker (a new sender) counts its own seq from the start
    h.bus.publish(key, state(h, 1, h.clock.wall(), z=0.7, sender="88"))
    h.clock.sleep(TS)
    h.runner.tick(h.clock.ns)
    assert h.runner.intake.states.pos_m[0, 2] == 0.7
    by_sender = h.runner.intake.drops.by_sender
    assert by_sender[("state", "77")] == 4


def test_a_replayed_state_never_hides_a_newer_good_one() -> None:
    h = Harness()
    now = h.clock.wall()
    key = state_key("looptest", "a")
    h.bus.publish(key, state(h, 5, now))
    h.runner.tick(h.clock.ns)
    h.clock.sleep(TS)
    # between two ticks: the worker's next state, then a replay of an old one (same sender)
    h.bus.publish(key, state(h, 6, h.clock.wall(), z=0.9))
    h.bus.publish(key, state(h, 3, h.clock.wall(), z=0.5))
    h.runner.tick(h.clock.ns)
    assert h.runner.intake.states.pos_m[0, 2] == 0.9  # the good one was taken, not hidden
    assert h.runner.dropped["state"] == 1  # the replay, counted


def test_an_out_of_range_stamp_costs_its_message_only() -> None:
    h = Harness()
    h.publish_states()
    raw = state(h, 9, h.clock.wall()).replace(str(h.clock.wall()).encode(), str(2**63).encode())
    h.bus.publish(state_key("looptest", "b"), raw.replace(b'"a"', b'"b"'))
    h.runner.tick(h.clock.ns)  # never raises
    assert h.runner.dropped["state"] == 1
    assert [len(h.setpoints[d]) for d in "ab"] == [1, 1]


def command(h: Harness, seq: int, what: str, stamp_ns: int, sender: str = "0c") -> bytes:
    return encode(Command(seq=seq, stamp_ns=stamp_ns, sender=sender, command=what))  # type: ignore[arg-type]


def test_old_replayed_and_flooding_commands_are_refused() -> None:
    h = Harness()
    fly_to_tracking(h)
    key = command_key("looptest")
    h.bus.publish(key, command(h, 1, "stop", h.clock.wall() - 10 * 10**9))  # 10 s old
    h.bus.publish(key, command(h, 2, "land", h.clock.wall()))
    h.bus.publish(key, command(h, 2, "stop", h.clock.wall()))  # replayed seq
    h.clock.sleep(TS)
    h.advance_plant()
    h.runner.tick(h.clock.ns)
    assert [h.setpoints[d][-1].mode for d in "ab"] == ["landing", "landing"]
    assert h.runner.dropped["command"] == 2
    # a flood: only the newest MAX_QUEUED_COMMANDS reach the tick, the rest are counted
    from station.runtime.intake import MAX_QUEUED_COMMANDS

    for k in range(3, 10_003):
        h.bus.publish(key, command(h, k, "land", h.clock.wall(), sender="0d"))
    h.clock.sleep(TS)
    h.advance_plant()
    h.runner.tick(h.clock.ns)
    assert h.runner.dropped["command"] == 2 + 10_000 - MAX_QUEUED_COMMANDS
    assert h.out.getvalue().count("command land all (zenoh, sender 0d)") == MAX_QUEUED_COMMANDS


def test_a_second_station_of_the_fleet_refuses_to_start() -> None:
    h = Harness()
    assert h.bus.alive_tokens(station_alive_key("looptest")) == [
        station_alive_key("looptest", h.runner.station_id)
    ]
    with pytest.raises(StationError, match=r"another station of fleet 'looptest' is running"):
        Harness(bus=h.bus)
    assert all(sp.sender == h.runner.station_id for sp in h.setpoints["a"])


@pytest.mark.parametrize("pause_s", [1, 3])
def test_after_a_pause_the_workers_land_in_no_drone_is_relifted(pause_s: int) -> None:
    h = Harness()
    fly_to_tracking(h)
    h.publish_states()  # buffered when the station froze (its Zenoh threads froze too)
    h.clock.ns += pause_s * 10**9  # the station freezes: the workers land the drones at 0.5 s
    h.runner.tick(h.clock.ns)  # the states it finds buffered are 3 s old: not trusted
    assert h.runner.dropped["state"] == 2  # both drones' last states, 1 or 3 s old
    assert [h.setpoints[d][-1].mode for d in "ab"] == ["stopped", "stopped"]
    for _ in range(5):
        h.clock.sleep(TS)
        h.advance_plant()
        h.runner.tick(h.clock.ns)
        assert all(h.setpoints[d][-1].thrust_mps2 == 0.0 for d in "ab")  # never re-lifted
    out = h.out.getvalue()
    assert f"the station paused {pause_s}.0 s" in out and "the workers land them" in out


@pytest.mark.parametrize("pause_ns", [3 * 10**8, 55 * 10**7])
def test_a_short_pause_is_ridden_through(pause_ns: int) -> None:
    h = Harness()
    fly_to_tracking(h)
    # 0.3 s: under the workers' 0.5 s ride-through; 0.55 s: the workers may have taken over,
    # but the station, under its 0.6 s, never sends a stop to a drone a worker may still fly
    h.clock.ns += pause_ns
    h.advance_plant()
    h.runner.tick(h.clock.ns)
    assert [h.setpoints[d][-1].mode for d in "ab"] == ["tracking", "tracking"]


class Failing(PD):
    """A controller that raises from its ``after``-th call on (a bug in the loop)."""

    def __init__(self, after: int) -> None:
        super().__init__()
        self.calls, self.after = 0, after

    def step(self, *args):  # type: ignore[no-untyped-def]
        self.calls += 1
        if self.calls >= self.after:
            raise OverflowError("Python int too large to convert to C long")
        return super().step(*args)


def test_a_failing_tick_lands_everyone_then_gives_up_and_says_so() -> None:
    h = Harness(controller=Failing(after=45), laps=5)
    h.clock.on_sleep = h.advance_plant
    h.publish_states()
    summary = h.runner.run(handle_signals=False)
    assert not summary.ok
    assert summary.errors[0].startswith("a tick failed: OverflowError")
    assert "3 ticks failed in a row" in summary.errors[1]
    assert "tick failed (OverflowError" in h.out.getvalue()
    assert "ERROR: a tick failed" in summary.text()


def test_a_worker_reporting_its_radio_link_lost_makes_that_drone_hold_though_states_flow() -> None:
    # a motion-capture Crazyflie: the bridge's poses keep coming while its radio link is down,
    # so no stale state would ever stop the station tracking a drone that gets no setpoint
    h = Harness()
    fly_to_tracking(h)
    lost = Status(seq=1, sender="99", stamp_ns=h.clock.wall(), drone="a", link="lost",
                  detail="radio link lost")  # fmt: skip
    h.bus.publish(status_key("looptest", "a"), encode(lost))
    for _ in range(3):
        h.clock.sleep(TS)
        h.advance_plant()
        h.publish_states()  # fresh states of both drones all along
        h.runner.tick(h.clock.ns)
    assert h.setpoints["a"][-1].mode == "hold"
    assert h.setpoints["b"][-1].mode == "tracking"  # the other drone flies on
    assert "a: its worker reports the radio link lost" in h.out.getvalue()

"""Swarm separation: the pure parts (distances, the whole-mission check, slots, waves) and
the planner's use of them (refusals that name the pair, shipped configs)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from station.config import load_fleet, parse_fleet
from station.errors import ConfigError
from station.mission.planning import build_mission
from station.mission.separation import (
    SLACK,
    Pairs,
    assign_slots,
    check_reference,
    monitor,
    normalized_distance,
)
from trajectories import concatenate, hold, setpoint

REPO = Path(__file__).resolve().parents[2]
R = (0.12, 0.12, 0.3)


def fleet_doc(trajectory, starts, **extra):
    return {
        "name": "sep",
        "mission": {"takeoff_height_m": 1.0, "trajectory": trajectory},
        "drones": [
            {"kind": "sim", "id": f"cf{i + 1}", "initial_pos_m": list(p)}
            for i, p in enumerate(starts)
        ],
        **extra,
    }


SQUARE = {"shape": "square", "side_m": 0.8, "path_radius_m": 0.4, "altitude_m": 1.0,
          "period_s": 12.0, "laps": 1}  # fmt: skip
# under the formation's first corners (0, -0.4), (0.8, -0.4), (0.8, 0.4), (0, 0.4), but each
# drone under the opposite corner: flown in fleet order every transfer crosses the centre
CROSSED = [(0.8, 0.4, 0.0), (0.0, 0.4, 0.0), (0.0, -0.4, 0.0), (0.8, -0.4, 0.0)]


def test_normalized_distance_and_pair_radii():
    pairs = Pairs.of([R, R, (0.2, 0.1, 0.5)], margin_m=0.05)
    # a pair takes the larger radius of its two drones on each axis
    np.testing.assert_array_equal(pairs.radii_m, [R, (0.2, 0.12, 0.5), (0.2, 0.12, 0.5)])
    pos = np.array([[0.0, 0.0, 1.0], [0.12, 0.0, 1.0], [0.0, 0.0, 1.5]])
    # exact by construction: on the ellipsoid in x (1.0); 0.5 m above with a 0.5 m radius
    np.testing.assert_allclose(normalized_distance(pos, pairs), [1.0, 1.0, np.hypot(0.6, 1.0)])
    np.testing.assert_allclose(pairs.plan_threshold, 1.0 + 0.1 / 0.12)
    np.testing.assert_allclose(pairs.monitor_threshold, 1.0 + 0.05 / 0.12)


@pytest.mark.parametrize("seed", range(5))
def test_the_mission_check_cannot_miss_a_close_pass(seed):
    # two drones on random straight rest-to-rest moves: compare with a 100x denser grid
    rng = np.random.default_rng(seed)
    a, b = rng.uniform(-1, 1, (2, 3)), rng.uniform(-1, 1, (2, 3))
    ref = concatenate([hold(a, 0.5), setpoint(a, b, duration_s=2.0)])
    pairs = Pairs.of([R, R], 0.0)
    (c,) = check_reference(ref, pairs)
    t = np.linspace(0.0, ref.duration_s, 200_001)
    dense = normalized_distance(ref.evaluate(t).pos_m, pairs)[0]
    # the check samples the true curve: never below the true minimum (to rounding), and by
    # its grid bound never above it by more than the slack
    assert dense.min() - 1e-9 <= c.normalized <= dense.min() + SLACK
    assert c.distance_m == pytest.approx(
        np.linalg.norm(np.subtract(*ref.evaluate([c.t_s]).pos_m[:, 0]))
    )


def test_slot_assignment_uncrosses_the_square():
    slots = assign_slots(np.array(CROSSED) + [0, 0, 1.0],
                         np.array([[0, -0.4, 1], [0.8, -0.4, 1], [0.8, 0.4, 1], [0, 0.4, 1]]),
                         R)  # fmt: skip
    assert slots.tolist() == [2, 3, 0, 1]


def test_crossed_starts_fly_the_square_apart():
    plan = build_mission(parse_fleet(fleet_doc(SQUARE, CROSSED)))
    assert plan.slots.tolist() == [2, 3, 0, 1]
    # each drone's trajectory starts right above it: no transfer at all
    assert [s.name for s in plan.reference.segments] == ["takeoff", "square_formation", "landing"]
    assert min(c.normalized for c in plan.closest) > 6.0  # 0.8 m side / 0.12 m


def test_an_unsafe_formation_is_refused_naming_the_pair_time_and_distance():
    circle = {"shape": "circle", "radius_m": 0.6, "altitude_m": 1.0, "period_s": 10.0}
    ang = np.linspace(0, 2 * np.pi, 40, endpoint=False)
    starts = np.column_stack([1.8 * np.cos(ang), 1.8 * np.sin(ang), np.zeros(40)])
    with pytest.raises(ConfigError) as info:
        build_mission(parse_fleet(fleet_doc(circle, starts)))
    msg = str(info.value)
    assert msg.startswith("<fleet>: separation: cf")
    # neighbours on a 0.6 m circle of 40: chord 2 * 0.6 * sin(pi / 40) = 0.094 m
    assert "s into the trajectory itself (circle): 0.094 m apart, 0.78 of their separation" in msg
    assert "the plan needs at least 1.85" in msg


def test_a_tracking_margin_too_large_for_the_formation_is_refused():
    doc = fleet_doc(SQUARE, CROSSED, separation={"margin_m": 0.5})
    with pytest.raises(ConfigError, match=r"separation: cf\d and cf\d at .* 0\.800 m apart"):
        build_mission(parse_fleet(doc))


def test_head_on_transfers_are_staggered_or_detoured():
    # goals next to the other's start: no order of straight moves is safe; a detour in
    # altitude is (one drone climbs, the other crosses under it, the first crosses above)
    tg = {"cf1": [1.0, 0.009, 1.0], "cf2": [-1.0, -0.009, 1.0]}
    doc = fleet_doc({"shape": "setpoint", "targets_m": tg}, [(-1.0, 0, 0), (1.0, 0, 0)])
    plan = build_mission(parse_fleet(doc))
    assert plan.transfer_waves == 4
    assert all(c.ok for c in plan.closest)
    # crossing paths (goals away from the starts): waiting is enough
    tg = {"cf1": [0.8, 0.8, 1.0], "cf2": [0.8, -0.8, 1.0]}
    doc = fleet_doc({"shape": "setpoint", "targets_m": tg}, [(0.0, -0.8, 0), (0.0, 0.8, 0)])
    plan = build_mission(parse_fleet(doc))
    assert plan.transfer_waves == 2 and all(c.ok for c in plan.closest)


def test_per_drone_radii_override():
    doc = fleet_doc(SQUARE, CROSSED)
    doc["drones"][0]["separation_radii_m"] = [0.9, 0.9, 0.3]  # wider than the 0.8 m square
    with pytest.raises(ConfigError, match=r"separation: cf1 and cf\d"):
        build_mission(parse_fleet(doc))
    with pytest.raises(ConfigError, match=r"separation_radii_m"):
        doc["drones"][0]["separation_radii_m"] = [0.1, 0.1]
        parse_fleet(doc)


@pytest.mark.parametrize("path", sorted((REPO / "configs").glob("*.yaml")), ids=lambda p: p.name)
def test_every_shipped_config_is_safe_by_the_planner(path):
    plan = build_mission(load_fleet(path))
    assert all(c.ok for c in plan.closest)


def test_monitor_predicts_at_constant_velocity():
    pairs = Pairs.of([R, R, R], 0.05)
    pos = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [0.0, 1.0, 0.0]])
    vel = np.array([[0.6, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    watched = np.array([True, True, False])
    m = monitor(pos, vel, watched, pairs, horizon_s=1.0)
    # pair (0, 1): 1 m apart closing at 0.6 m/s: 0.4 m left after 1 s = 3.33 of the ellipsoid
    np.testing.assert_allclose(m.now[0], 1.0 / 0.12)
    np.testing.assert_allclose(m.predicted[0], 0.4 / 0.12)
    assert not m.conflict.any()
    m = monitor(pos, vel, watched, pairs, horizon_s=1.6)  # at the other one in 1.67 s
    np.testing.assert_allclose(m.predicted[0], 0.04 / 0.12, atol=1e-12)
    assert m.conflict.tolist() == [True, False, False]
    # a pair of drones on the ground is not watched
    m = monitor(pos, vel, np.zeros(3, bool), pairs, horizon_s=1.0)
    assert np.isnan(m.now).all() and not m.conflict.any()


@pytest.mark.parametrize("seed", range(3))
def test_the_k_d_tree_pruning_of_a_large_fleet_misses_no_conflict(seed, monkeypatch):
    import station.mission.separation as sep

    rng = np.random.default_rng(seed)
    n = 250  # 31125 pairs: pruned
    radii = np.where(rng.random((n, 1)) < 0.1, [0.2, 0.2, 0.5], R)
    pairs = Pairs.of(radii, 0.05)
    pos = rng.uniform([-2, -2, 0], [2, 2, 2], (n, 3))
    vel = rng.normal(0.3, 0.3, (n, 3))
    watched = rng.random(n) < 0.9
    pruned = monitor(pos, vel, watched, pairs, 1.0)
    monkeypatch.setattr(sep, "PRUNE_ABOVE_PAIRS", 10**9)
    full = monitor(pos, vel, watched, pairs, 1.0)
    assert full.conflict.sum() > 10  # a crowded sky: the comparison means something
    np.testing.assert_array_equal(pruned.conflict, full.conflict)
    kept = np.isfinite(pruned.now)
    np.testing.assert_array_equal(pruned.now[kept], full.now[kept])
    assert pruned.worst() == full.worst()


def test_the_plan_says_what_separation_did():
    from station.mission.planning import separation_note

    note = separation_note(build_mission(parse_fleet(fleet_doc(SQUARE, CROSSED))))
    assert note.startswith("separation: closest planned pair cf")
    assert "6.67 of the ellipsoid" in note and "(needs 1.85)" in note
    assert "4 drone(s) take another formation slot" in note


@pytest.mark.parametrize(
    ("separation", "match"),
    [
        ({"radii_m": [0.0, 0.12, 0.3]}, r"separation\.radii_m\[0\]: Input should be greater"),
        ({"margin_m": -0.01}, r"separation\.margin_m"),
        ({"horizon_s": 0}, r"separation\.horizon_s"),
        ({"radius_m": 0.1}, r"separation\.radius_m: unknown key"),
    ],
)
def test_bad_separation_settings_name_the_field(separation, match):
    with pytest.raises(ConfigError, match=match):
        parse_fleet(fleet_doc(SQUARE, CROSSED, separation=separation))


@pytest.mark.parametrize("seed", range(6))
def test_the_sliced_k_d_tree_gives_the_brute_force_answers_on_random_fleets(seed, monkeypatch):
    """Random fleets, fast and slow, some drones unknown (NaN) or on the ground: the pruned
    monitor flags exactly the pairs the full computation flags, with the same numbers."""
    import station.mission.separation as sep

    rng = np.random.default_rng(100 + seed)
    n = int(rng.integers(210, 400))  # above PRUNE_ABOVE_PAIRS pairs: pruned
    radii = np.where(rng.random((n, 1)) < 0.2, [0.2, 0.2, 0.5], R)
    pairs = Pairs.of(radii, 0.05)
    side = rng.uniform(2.0, 8.0)
    pos = rng.uniform([-side, -side, 0.0], [side, side, 3.0], (n, 3))
    speed_mps = [0.1, 1.0, 3.0][seed % 3]
    d = rng.normal(size=(n, 3))
    vel = speed_mps * d / np.linalg.norm(d, axis=1, keepdims=True)  # all directions
    vel[rng.random(n) < 0.05] *= 5.0  # a few much faster ones
    pos[rng.random(n) < 0.03] = np.nan
    watched = rng.random(n) < 0.9
    horizon_s = float(rng.uniform(0.5, 2.0))
    pruned = monitor(pos, vel, watched, pairs, horizon_s)
    monkeypatch.setattr(sep, "PRUNE_ABOVE_PAIRS", 10**9)
    full = monitor(pos, vel, watched, pairs, horizon_s)
    assert full.conflict.sum() >= 3  # conflicts to find: the comparison means something
    np.testing.assert_array_equal(pruned.conflict, full.conflict)
    assert pruned.conflicts() == full.conflicts()
    kept = np.isfinite(pruned.now)
    assert kept.sum() < 0.2 * np.isfinite(full.now).sum()  # the index did prune
    # same operations on the same pairs: bit-identical, no tolerance
    np.testing.assert_array_equal(pruned.now[kept], full.now[kept])
    np.testing.assert_array_equal(pruned.predicted[kept], full.predicted[kept])
    np.testing.assert_array_equal(pruned.in_s[kept], full.in_s[kept])
    # looking at the computed rows only answers as looking at every pair
    for m in (pruned, full):
        every = sep.MonitorResult(m.pairs, m.now, m.predicted, m.in_s, m.conflict)
        assert m.worst() == every.worst() and m.conflicts() == every.conflicts()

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
    c = check_reference(ref, pairs).closest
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
    assert plan.check.closest.normalized > 6.0  # 0.8 m side / 0.12 m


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
    assert plan.check.ok and plan.check.closest.ok
    # crossing paths (goals away from the starts): waiting is enough
    tg = {"cf1": [0.8, 0.8, 1.0], "cf2": [0.8, -0.8, 1.0]}
    doc = fleet_doc({"shape": "setpoint", "targets_m": tg}, [(0.0, -0.8, 0), (0.0, 0.8, 0)])
    plan = build_mission(parse_fleet(doc))
    assert plan.transfer_waves == 2 and plan.check.ok and plan.check.closest.ok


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
    assert plan.check.ok and (plan.check.closest is None or plan.check.closest.ok)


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
    assert m.pairs.n_pairs == 0 and m.worst() is None and m.conflicts() == []


def brute_monitor(pos, vel, watched, radii, margin_m, horizon_s):
    """The monitor's answers from every pair, written out here: {(i, j): (now, predicted,
    in_s)} of the pairs watched, and the conflicts as ``MonitorResult.conflicts`` lists them."""
    n = len(pos)
    vel = np.where(watched[:, None], vel, 0.0)
    known = np.isfinite(pos).all(axis=1) & np.isfinite(vel).all(axis=1)
    out, conflicts = {}, []
    for i in range(n):
        for j in range(i + 1, n):
            if not ((watched[i] or watched[j]) and known[i] and known[j]):
                continue
            r = np.maximum(radii[i], radii[j])
            dp, dv = (pos[i] - pos[j]) / r, (vel[i] - vel[j]) / r
            # closest point of the segment dp + s horizon dv, s in [0, 1]
            s = 0.0 if not dv.any() else float(np.clip(-(dp @ dv) / (dv @ dv) / horizon_s, 0, 1))
            pred = float(np.linalg.norm(dp + s * horizon_s * dv))
            out[i, j] = (float(np.linalg.norm(dp)), pred, s * horizon_s)
            if pred < 1.0 + margin_m / r.min():
                conflicts.append((i, j, *out[i, j]))
    conflicts.sort(key=lambda c: c[3])  # stable: pair order among equals
    return out, conflicts


def by_pair(m):
    return {(int(a), int(b)): (float(x), float(y), float(z))
            for a, b, x, y, z in zip(m.pairs.i, m.pairs.j, m.now, m.predicted, m.in_s,
                                     strict=True)}  # fmt: skip


@pytest.mark.parametrize("seed", range(6))
def test_the_sliced_k_d_tree_gives_the_brute_force_answers_on_random_fleets(seed, monkeypatch):
    """Random fleets, fast and slow, some drones unknown (NaN) or on the ground: the pruned
    monitor flags exactly the pairs every pair's computation flags, with the same numbers."""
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
    assert not pairs.every_built  # no array of every pair was made
    monkeypatch.setattr(sep, "PRUNE_ABOVE_PAIRS", 10**9)
    full = monitor(pos, vel, watched, pairs, horizon_s)
    brute, brute_conflicts = brute_monitor(pos, vel, watched, radii, 0.05, horizon_s)
    assert len(brute_conflicts) >= 3  # conflicts to find: the comparison means something
    assert pruned.conflicts() == full.conflicts()  # same operations on the same pairs
    # against the loop above: the same pairs in the same order, numbers to rounding (the
    # vectorised and the scalar arithmetic differ in the last bits)
    got = pruned.conflicts()
    assert [c[:2] for c in got] == [c[:2] for c in brute_conflicts]
    np.testing.assert_allclose([c[2:] for c in got], [c[2:] for c in brute_conflicts],
                               rtol=1e-12, atol=1e-12)  # fmt: skip
    assert set(by_pair(full)) == set(brute)
    kept = by_pair(pruned)
    assert len(kept) < 0.2 * len(brute)  # the index did prune
    full_by = by_pair(full)
    assert all(full_by[p] == v for p, v in kept.items())  # bit-identical where computed
    # the closest pair now: the same when it is near enough to be a candidate
    w = full.worst()
    if full.now[w] < pairs.monitor_threshold_max:
        pw = pruned.worst()
        assert (pruned.pairs.i[pw], pruned.pairs.j[pw], pruned.now[pw]) == (
            full.pairs.i[w], full.pairs.j[w], full.now[w])  # fmt: skip


def random_mission(rng, n, side_m):
    """n drones holding at random places, then flying random straight moves (some drones
    resting), then holding: a reference with crossings and near passes."""
    a = rng.uniform([-side_m, -side_m, 0.5], [side_m, side_m, 2.0], (n, 3))
    b = a + rng.normal(0.0, side_m / 2, (n, 3)) * (rng.random((n, 1)) < 0.7)
    b[:, 2] = np.clip(b[:, 2], 0.3, 2.5)
    c = b + rng.normal(0.0, 0.3, (n, 3))
    return concatenate([hold(a, 0.4), setpoint(a, b, duration_s=float(rng.uniform(1.0, 4.0))),
                        setpoint(b, c, duration_s=1.5), hold(c, 0.3)])  # fmt: skip


def brute_check(ref, pairs, slack=SLACK):
    """Every pair sampled on the check's fine grid over the whole reference (every coarse
    interval cut into COARSE / slack steps): {(i, j): (min d, t at the first min)}."""
    import station.mission.separation as sep

    steps = int(np.ceil(sep.COARSE / slack)) + 1
    grids = [t for t, _ in sep._segment_grids(ref, pairs, sep.COARSE)]
    ts = [np.linspace(t[k], t[k + 1], steps) for t in grids for k in range(t.size - 1)]
    t = np.unique(np.concatenate(ts))
    d = normalized_distance(ref.evaluate(t).pos_m, pairs)  # (P, K)
    k = np.argmin(d, axis=1)
    return {(int(i), int(j)): (float(d[p, k[p]]), float(t[k[p]]))
            for p, (i, j) in enumerate(zip(pairs.i, pairs.j, strict=True))}  # fmt: skip


@pytest.mark.parametrize("seed", range(6))
def test_the_indexed_mission_check_gives_the_brute_force_answers(seed, monkeypatch):
    """Random fleets and references: the check with its k-d tree (forced on these small
    fleets) fails the same pairs as sampling every pair on its fine grid everywhere, with the
    same distances, and finds the closest pair within the coarse bound."""
    import station.mission.separation as sep

    rng = np.random.default_rng(200 + seed)
    n = int(rng.integers(20, 60))
    radii = np.where(rng.random((n, 1)) < 0.3, [0.2, 0.2, 0.5], R)
    pairs = Pairs.of(radii, float(rng.uniform(0.0, 0.1)))
    ref = random_mission(rng, n, side_m=float(rng.uniform(1.0, 3.0)))
    monkeypatch.setattr(sep, "PRUNE_ABOVE_PAIRS", 0)
    got = check_reference(ref, pairs)
    monkeypatch.setattr(sep, "PRUNE_ABOVE_PAIRS", 10**9)
    every = check_reference(ref, pairs)
    assert got == every  # the index finds what looking at every pair finds, bit for bit
    brute = brute_check(ref, pairs)
    need = {p: 1.0 + 2.0 * pairs.margin_m / np.maximum(radii[p[0]], radii[p[1]]).min() + SLACK
            for p in brute}  # fmt: skip
    failing = {p for p, (d, _) in brute.items() if d < need[p]}
    assert len(failing) >= 2  # a crowded sky: the comparison means something
    assert {(c.i, c.j) for c in got.failing} == failing
    for c in got.failing:
        # the same samples, evaluated through another path (Reference.evaluate): rounding
        assert c.normalized == pytest.approx(brute[c.i, c.j][0], rel=1e-12)
        assert c.threshold == pytest.approx(need[c.i, c.j], rel=1e-12)
    # the closest pair: the check samples a far pair only coarsely (within COARSE of its
    # fine samples, by the module docstring's bound), a near one as finely as here
    lowest = min(d for d, _ in brute.values())
    assert lowest - 1e-12 <= got.closest.normalized <= lowest + sep.COARSE
    assert got.closest.normalized == pytest.approx(min(c.normalized for c in got.failing))


@pytest.mark.parametrize("seed", range(4))
def test_the_coarse_query_is_conservative(seed, monkeypatch):
    """At one coarse sample, the k-d tree returns every pair within the reach in normalized
    distance, whatever its radii, and the closest pair (which may lie beyond the reach)."""
    import station.mission.separation as sep

    monkeypatch.setattr(sep, "PRUNE_ABOVE_PAIRS", 0)
    rng = np.random.default_rng(300 + seed)
    n = 400
    radii = np.where(rng.random((n, 1)) < 0.5, [0.3, 0.25, 0.6], R)  # half of them large
    pairs = Pairs.of(radii, 0.05)
    pos = rng.uniform([-4, -4, 0.0], [4, 4, 3.0], (n, 3)) * [1, 1, seed % 2 + 0.5]
    reach = pairs.plan_threshold_max + SLACK + sep.COARSE
    a, b = sep._coarse_pairs(pos, pairs, reach)
    d = normalized_distance(pos, pairs)
    within = {(int(i), int(j)) for i, j, x in zip(pairs.i, pairs.j, d, strict=True)
              if x <= reach}  # fmt: skip
    assert len(within) > 50  # pairs to find
    found = set(zip(a.tolist(), b.tolist(), strict=True))
    assert within <= found
    k = int(np.argmin(d))
    assert (int(pairs.i[k]), int(pairs.j[k])) in found
    # and the tree did prune: far fewer pairs than all of them
    assert len(found) < 0.1 * pairs.n_pairs


@pytest.mark.parametrize("seed", range(5))
def test_staggering_with_the_box_index_gives_the_same_waves(seed, monkeypatch):
    """Random transfers, some drones staying: the waves found checking only the pairs whose
    move boxes come near (k-d tree, forced on) are the waves found checking every pair."""
    import station.mission.separation as sep

    rng = np.random.default_rng(500 + seed)
    n = 150  # on a 15 x 10 grid, 0.7 m apart: moves of one cell, most pairs far apart
    radii = np.where(rng.random((n, 1)) < 0.3, [0.2, 0.2, 0.5], R)
    pairs = Pairs.of(radii, 0.05)
    start = np.column_stack([np.arange(n) % 15 * 0.7, np.arange(n) // 15 * 0.7, np.ones(n)])
    steps = np.array([[0.7, 0, 0], [-0.7, 0, 0], [0, 0.7, 0], [0, -0.7, 0], [0.35, 0.35, 0.1]])
    moves = rng.random(n) < 0.5
    end = start + steps[rng.integers(0, len(steps), n)] * moves[:, None]
    monkeypatch.setattr(sep, "PRUNE_ABOVE_PAIRS", 0)
    got = sep.stagger_transfer(start, end, pairs, ceiling_m=3.0)
    lo, hi = np.minimum(start, end), np.maximum(start, end)
    a, _ = sep.box_pairs(lo, hi, np.ones(n, bool), pairs, pairs.plan_threshold_max + SLACK)
    assert a.size < 0.2 * pairs.n_pairs  # the index leaves most pairs out
    monkeypatch.setattr(sep, "PRUNE_ABOVE_PAIRS", 10**9)
    every = sep.stagger_transfer(start, end, pairs, ceiling_m=3.0)
    assert len(every) >= 3  # moves that conflict: the comparison means something
    assert len(got) == len(every)
    for g, e in zip(got, every, strict=True):
        np.testing.assert_array_equal(g, e)


def test_no_array_of_every_pair_in_a_large_fleets_planning_and_loop():
    """300 drones on a 0.6 m grid (44,850 pairs): build_mission and a monitor step make no
    all-pairs array, and the check still sees the drones' closest pair."""
    side, n = 18, 300
    starts = [(0.6 * (k % side), 0.6 * (k // side), 0.0) for k in range(n)]
    tg = {f"cf{k + 1}": [x, y, 1.0] for k, (x, y, _) in enumerate(starts)}
    doc = fleet_doc({"shape": "setpoint", "targets_m": tg, "hold_s": 1.0}, starts)
    doc["workspace"] = {"lo_m": [-1.0, -1.0, 0.0], "hi_m": [12.0, 12.0, 2.5]}
    plan = build_mission(parse_fleet(doc))
    assert not plan.pairs.every_built
    c = plan.check.closest
    assert plan.check.ok and c.normalized == pytest.approx(0.6 / 0.12)  # grid neighbours
    pos = plan.reference.evaluate([plan.phases.takeoff_end_s]).pos_m[:, 0]
    m = monitor(pos, np.zeros_like(pos), np.ones(n, bool), plan.pairs, 1.0)
    assert not plan.pairs.every_built and m.conflicts() == []
    assert m.pairs.n_pairs < 5 * n  # only neighbours: the query radius is a few ellipsoids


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

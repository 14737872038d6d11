"""The separation summary of a large fleet (above PRUNE_ABOVE_PAIRS pairs): the pairs it
lists and the closest pair are those the computation over every pair gives."""

from __future__ import annotations

import numpy as np
import pytest

from station.analysis import summary
from station.analysis.logs import DroneLog, RunLog, TickLog

BASE_NS = 1_700_000_000_000_000_000


def drone_log(name: str, t_ns: np.ndarray, pos: np.ndarray, modes: list[str]) -> DroneLog:
    """States at ``t_ns`` (K,) and ``pos`` (K, 3); setpoints in ``modes`` at the same stamps
    (none: the drone counts as airborne throughout)."""
    k, z = len(t_ns), np.zeros
    sp_t = t_ns if modes else z(0, dtype=np.int64)
    m = len(sp_t)
    return DroneLog(
        drone=name, state_t_ns=t_ns, state_log_ns=t_ns, state_seq=np.arange(k),
        state_pos_m=pos, state_vel_mps=z((k, 3)), state_yaw_rad=z(k),
        ref_t_ns=z(0, dtype=np.int64), ref_log_ns=z(0, dtype=np.int64), ref_pos_m=z((0, 3)),
        ref_vel_mps=z((0, 3)), ref_acc_mps2=z((0, 3)),
        sp_t_ns=sp_t, sp_log_ns=sp_t, sp_seq=np.arange(m), sp_u=z((m, 3)),
        sp_yawrate_rad_s=z(m), sp_v_mps2=z((m, 3)), sp_mode=modes, modes=[],
    )  # fmt: skip


def run_log(drones: dict[str, DroneLog]) -> RunLog:
    z = np.zeros(0, dtype=np.int64)
    return RunLog(
        path="<synthetic>", metadata={}, fleet_text=None, laws={}, truncated=False,
        end_reason="complete", first_log_ns=BASE_NS, last_log_ns=BASE_NS, topic_counts={},
        malformed={}, malformed_examples=[], drones=drones,
        ticks=TickLog(z, z, np.zeros(0), np.zeros(0, bool), z), raw=[],
    )  # fmt: skip


def random_run(seed: int, n: int, side_m: float) -> RunLog:
    """n drones drifting about (each its own stamps), a few landed at times, some never
    reporting a setpoint (airborne), one with a single state."""
    rng = np.random.default_rng(seed)
    drones = {}
    for k in range(n):
        m = int(rng.integers(15, 40))
        t = BASE_NS + np.sort(rng.choice(np.arange(0, 3_000_000_000, 10_000_000), m, False))
        start = rng.uniform([-side_m, -side_m, 0.3], [side_m, side_m, 2.0])
        pos = start + np.cumsum(rng.normal(0.0, 0.03, (m, 3)), axis=0)
        if k == 7:
            t, pos = t[:1], pos[:1]
        modes: list[str] = []
        if rng.random() < 0.7:
            modes = ["tracking" if rng.random() < 0.8 else "landed" for _ in range(len(t))]
        drones[f"d{k}"] = drone_log(f"d{k}", t.astype(np.int64), pos, modes)
    return run_log(drones)


@pytest.mark.parametrize(("seed", "side_m"), [(0, 3.0), (1, 3.0), (2, 12.0), (3, 400.0)])
def test_the_summary_of_a_large_fleet_lists_the_pairs_every_pair_would(seed, side_m, monkeypatch):
    log = random_run(seed, 240, side_m)  # 28,680 pairs: above PRUNE_ABOVE_PAIRS
    near = summary.separation_summary(log, BASE_NS)
    monkeypatch.setattr(summary, "PRUNE_ABOVE_PAIRS", 10**9)
    full = summary.separation_summary(log, BASE_NS)
    assert full["reach"] is None and len(full["pairs"]) > 20_000  # every pair
    reach = near["reach"]
    assert reach >= summary.SEPARATION_REACH
    assert near["stride"] == full["stride"] == 1  # the same stamps: the same numbers
    # the closest pair, wherever it is (400 m: far beyond SEPARATION_REACH)
    assert near["pairs"][0] == full["pairs"][0]
    assert near["min_normalized"] == full["min_normalized"]
    assert near["inside"] == full["inside"]
    within = [r for r in full["pairs"] if r["min_normalized"] <= reach]
    assert len(within) < 0.2 * len(full["pairs"])  # the search did prune
    assert sorted(near["pairs"], key=lambda r: (r["a"], r["b"])) == sorted(
        within, key=lambda r: (r["a"], r["b"]))  # fmt: skip
    if side_m == 3.0:
        assert len(within) > 100  # a crowded sky: the comparison means something

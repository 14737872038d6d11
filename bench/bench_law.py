"""Law evaluation for fleets of 1, 10, 100, 1000 drones x 3 axes (prints one JSON object).

Compares, in one run: batched grid point location of the three axes as one batch (LawSet),
the paper's sequential search over all regions, and the online QP (daqp) per drone and axis.
``--track``: the station's own tracking laws (the default box of ``station track``, as in
bench_core.py: x, y +-0.622 m/s^2, z +-2.493 m/s^2) instead of the paper's laws.
Usage: python bench/bench_law.py [--horizon 30] [--repeat 50] [--track]
"""

import argparse
import json
import time

import numpy as np

from station.control import AxisProblem, LawSet, synthesize
from station.control.online import OnlineAxisMPC
from station.control.verify import sample_feasible

#: the default tracking box of ``station track`` (as bench_core.TRACK_X, TRACK_Z)
TRACK_X, TRACK_Z = 0.6222, 2.4933


def best_time(fn, repeat):
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--horizon", type=int, default=30)
    ap.add_argument("--repeat", type=int, default=50)
    ap.add_argument("--track", action="store_true", help="the station's tracking laws")
    args = ap.parse_args()
    if args.track:
        tx, tz = TRACK_X, TRACK_Z
        problems = [AxisProblem("x", args.horizon, 1.5, 1.0, -tx, tx),
                    AxisProblem("y", args.horizon, 1.5, 1.0, -tx, tx),
                    AxisProblem("z", args.horizon, 1.5, 1.5, -tz, tz)]  # fmt: skip
    else:
        problems = [AxisProblem.paper(a, args.horizon) for a in "xyz"]
    laws = [synthesize(p) for p in problems]
    ls = LawSet(laws)
    online = [OnlineAxisMPC(p) for p in problems]
    rng = np.random.default_rng(0)
    out = {
        "laws": "track" if args.track else "paper",
        "horizon": args.horizon,
        "regions": [law.n_regions for law in laws],
        "fleets": {},
    }
    for n in (1, 10, 100, 1000):
        states = np.stack([sample_feasible(p, n, rng) for p in problems])  # (3, n, 2)
        t_grid = best_time(lambda s=states: ls.evaluate(s), args.repeat)
        n_seq = min(n, 100)  # the baselines are slow: time a subset, scale per drone
        t_seq = (
            best_time(
                lambda s=states, k=n_seq: [
                    law.evaluate_sequential(s[i, :k]) for i, law in enumerate(laws)
                ],
                max(3, args.repeat // 10),
            )
            * n
            / n_seq
        )
        t_qp = (
            best_time(
                lambda s=states, k=n_seq: [online[i].solve_batch(s[i, :k]) for i in range(3)],
                max(3, args.repeat // 10),
            )
            * n
            / n_seq
        )
        out["fleets"][n] = {
            "grid_ms": t_grid * 1e3,
            "sequential_ms": t_seq * 1e3,
            "online_qp_ms": t_qp * 1e3,
            "speedup_vs_sequential": t_seq / t_grid,
            "speedup_vs_qp": t_qp / t_grid,
            "qp_us_per_axis_solve": t_qp / (3 * n) * 1e6,
        }
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()

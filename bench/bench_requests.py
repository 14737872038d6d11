"""How long the station takes to plan one operator request (``station.mission.requests``),
which it does inside a 100 ms tick of ``station up --interactive``.

Per fleet size (drones on a grid 0.6 m apart, hovering at 1 m): a go-to of one drone, a
go-to of every drone (a shift of 0.3 m, one wave), a follow of every drone (a 12 s
figure-eight), each planned ``--repeat`` times; prints the median and worst time (ms), then
one JSON object. Pure numpy: no station, no bus.

Usage: python bench/bench_requests.py [--sizes 4,16,49] [--repeat 5]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from dataclasses import replace
from functools import partial

import numpy as np

from station.client import spline_of_points
from station.config import parse_fleet
from station.mission.modes import TRACKING, ModeState
from station.mission.planning import pairs_of
from station.mission.requests import (
    Now,
    RequestLimits,
    interactive_plan,
    plan_follow,
    plan_go_to,
    plan_takeoff,
)
from station.mission.step import references
from trajectories import Reference, Segment


def fleet_of(n: int):
    k = int(np.ceil(np.sqrt(n)))
    pts = [[0.6 * (i % k) - 0.3 * k, 0.6 * (i // k) - 0.3 * k, 0.0] for i in range(n)]
    return parse_fleet({
        "name": "bench", "controller": {"horizon": 5},
        "workspace": {"lo_m": [-6, -6, 0], "hi_m": [6, 6, 2.5]},
        "mission": {"takeoff_height_m": 1.0,
                    "trajectory": {"shape": "setpoint", "target_m": None,
                                   "targets_m": {f"d{i}": [p[0], p[1], 1.0]
                                                 for i, p in enumerate(pts)}, "hold_s": 1.0}},
        "drones": [{"kind": "sim", "id": f"d{i}", "initial_pos_m": p} for i, p in enumerate(pts)],
    })  # fmt: skip


def timed(fn, repeat: int) -> tuple[float, float]:
    ms = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        ms.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(ms), max(ms)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", default="4,16,49")
    p.add_argument("--repeat", type=int, default=5)
    args = p.parse_args()
    out = {}
    print(f"{'drones':>6}  {'request':<14} {'median ms':>10} {'max ms':>8}")
    for n in (int(x) for x in args.sizes.split(",")):
        from station.mission.planning import build_mission

        fleet = fleet_of(n)
        plan = interactive_plan(build_mission(fleet), 1.0)
        ws = fleet.workspace
        lim = RequestLimits((-1.0,) * 3, (1.0,) * 3, tuple(ws.lo_m), tuple(ws.hi_m),  # type: ignore[arg-type]
                            pairs=pairs_of(fleet))  # fmt: skip
        pos = plan.initial_pos_m.copy()
        modes0 = ModeState.initial(n)
        p0, v0, a0 = references(modes0, 0.0, plan, pos)
        plan = plan_takeoff(plan, Now(0.0, modes0, p0, v0, a0, pos), range(n), 1.0, 4.0, lim).plan
        modes = replace(modes0, mode=np.full(n, TRACKING, dtype=np.int8), mission_t0_s=np.zeros(n))
        hover = pos + [0.0, 0.0, 1.0]
        now = Now(10.0, modes, *references(modes, 10.0, plan, hover), hover)
        t = np.linspace(0.0, 12.0, 121)
        u = t / 12.0
        phi = 2 * np.pi * u**3 * (10 - 15 * u + 6 * u * u)
        eight = np.column_stack([t, 0.2 * np.sin(phi), 0.1 * np.sin(2 * phi), 0 * t])
        parts = [spline_of_points(eight + [0.0, *hover[i]]) for i in range(n)]
        from scipy.interpolate import BSpline

        spl = parts[0].segments[0].spline
        c = np.concatenate([q.segments[0].spline.c for q in parts], axis=1)
        traj = Reference((Segment("eight", BSpline(spl.t, c, 5, extrapolate=False)),))
        cases = {
            "go_to one": partial(plan_go_to, plan, now, [0], hover[[0]] + [0.2, 0, 0], 3.0, lim),
            "go_to all": partial(plan_go_to, plan, now, range(n), hover + [0.3, 0, 0], 3.0, lim),
            "follow all": partial(plan_follow, plan, now, range(n), traj, lim),
        }
        for name, fn in cases.items():
            med, worst = timed(fn, args.repeat)
            out[f"{n}/{name}"] = {"median_ms": med, "max_ms": worst}
            print(f"{n:>6}  {name:<14} {med:>10.1f} {worst:>8.1f}")
    print(json.dumps(out))


if __name__ == "__main__":
    main()

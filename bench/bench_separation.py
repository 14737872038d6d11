"""Separation at scale: planning and the in-flight monitor for 1,000 and 10,000 drones (prints
one table and one JSON line per run; not a timed test).

    python bench/bench_separation.py                          # 1000, 10000 drones, this tree
    python bench/bench_separation.py --baseline /work/main    # and another checkout, same run
    python bench/bench_separation.py --sizes 1000 --ticks 20

The fleet: drones on a 0.6 m grid, each hovering at 0.5 m above its start (the fleet
``bench/bench_scale.py`` flies). Each measurement runs in a child process of its own (one
checkout's ``station`` on its path), one after the other, and prints:

- ``parse_s``: the fleet file's validation (``parse_fleet``);
- ``build_s``: ``build_mission`` (take-off, hold, landing, and the whole-mission separation
  check), and ``check_s``: ``check_reference`` alone on the same plan;
- ``build_peak_mb``: the peak of Python-traced memory (``tracemalloc``, numpy included)
  during ``build_mission``, in a second run (tracing slows allocations down);
- ``monitor_ms`` p50 / max over ``--ticks`` calls of ``separation.monitor`` on hover states
  (reference plus 2 cm of noise, velocities of 0.1 m/s in all directions, every drone
  airborne), and during the climb (every drone at 0.3 m/s upwards plus the same noise);
  ``monitor_peak_mb``: its traced peak; ``pairs``: the pairs it computed;
- ``rss_mb``: the child's maximum resident set size at its end (``ru_maxrss``).

A checkout whose ``MAX_DRONES`` is below the fleet size reports the refusal instead. Run it
under ``nice -n 10`` on a shared machine: it is CPU-bound for seconds to minutes.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SPACING_M = 0.6


def fleet_doc(n: int) -> dict[str, Any]:
    """The grid of ``bench/bench_scale.py``'s ``fleet_text``, as a fleet document."""
    side = int(np.ceil(np.sqrt(n)))
    half = SPACING_M * (side - 1) / 2
    drones, targets = [], {}
    for k in range(n):
        x, y = -half + SPACING_M * (k % side), -half + SPACING_M * (k // side)
        drones.append({"kind": "sim", "id": f"d{k}", "initial_pos_m": [x, y, 0.0]})
        targets[f"d{k}"] = [x, y, 0.5]
    lim = half + 2.0
    return {
        "name": "separation-bench",
        "workspace": {"lo_m": [-lim, -lim, 0.0], "hi_m": [lim, lim, 2.5]},
        "mission": {
            "takeoff_height_m": 0.5,
            "trajectory": {"shape": "setpoint", "hold_s": 5.0, "targets_m": targets},
        },
        "drones": drones,
    }


def one(n: int, ticks: int) -> dict[str, Any]:
    """The figures of one fleet size, in this process (``station`` as found on sys.path)."""
    from station.config import parse_fleet
    from station.errors import ConfigError
    from station.mission import separation
    from station.mission.planning import build_mission

    out: dict[str, Any] = {"n": n, "station": str(Path(separation.__file__).parents[2])}
    doc = fleet_doc(n)
    t0 = time.perf_counter()
    try:
        fleet = parse_fleet(doc)
    except ConfigError as exc:
        out["refused"] = str(exc)[:160]
        return out
    out["parse_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    plan = build_mission(fleet)
    out["build_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    separation.check_reference(plan.reference, plan.pairs)
    out["check_s"] = time.perf_counter() - t0
    tracemalloc.start()
    build_mission(fleet)
    out["build_peak_mb"] = tracemalloc.get_traced_memory()[1] / 1e6
    tracemalloc.stop()

    rng = np.random.default_rng(0)
    ref = plan.reference
    watched = np.ones(n, dtype=bool)
    horizon_s = fleet.separation.horizon_s
    cases = {
        "hover": (ref.evaluate([plan.phases.takeoff_end_s + 1.0]).pos_m[:, 0], 0.0),
        "climb": (ref.evaluate([plan.phases.takeoff_end_s / 2]).pos_m[:, 0], 0.3),
    }
    for name, (p, up_mps) in cases.items():
        times, pairs = [], 0
        for _ in range(ticks):
            pos = p + rng.normal(0.0, 0.02, (n, 3))
            d = rng.normal(size=(n, 3))
            vel = 0.1 * d / np.linalg.norm(d, axis=1, keepdims=True) + [0.0, 0.0, up_mps]
            t0 = time.perf_counter()
            m = separation.monitor(pos, vel, watched, plan.pairs, horizon_s)
            times.append(time.perf_counter() - t0)
            pairs = int(np.isfinite(m.now).sum())  # main: NaN for pairs left out
        tracemalloc.start()
        separation.monitor(pos, vel, watched, plan.pairs, horizon_s)
        peak = tracemalloc.get_traced_memory()[1] / 1e6
        tracemalloc.stop()
        ms = 1e3 * np.array(times)
        out[f"monitor_{name}_ms"] = [float(np.median(ms)), float(ms.max())]
        out[f"monitor_{name}_peak_mb"] = peak
        out[f"monitor_{name}_pairs"] = pairs
    out["rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e3
    return out


def child(root: Path, n: int, ticks: int) -> dict[str, Any]:
    python = root / ".venv" / "bin" / "python"
    exe = str(python) if python.exists() else sys.executable
    env = {**os.environ, "PYTHONPATH": str(root)}
    cmd = [exe, str(Path(__file__).resolve()), "--one", str(n), "--ticks", str(ticks)]
    done = subprocess.run(cmd, env=env, cwd=root, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        return {"n": n, "station": str(root), "failed": done.stderr.strip()[-400:]}
    result: dict[str, Any] = json.loads(done.stdout.strip().splitlines()[-1])
    return result


def row(label: str, r: dict[str, Any]) -> str:
    if "refused" in r or "failed" in r:
        return f"{label:>8} {r['n']:>6}  {r.get('refused') or r.get('failed')}"
    h, c = r["monitor_hover_ms"], r["monitor_climb_ms"]
    return (
        f"{label:>8} {r['n']:>6} {r['parse_s']:8.2f} {r['build_s']:8.2f} {r['check_s']:8.2f} "
        f"{r['build_peak_mb']:9.0f} {h[0]:7.1f}/{h[1]:<7.1f} {c[0]:7.1f}/{c[1]:<7.1f} "
        f"{r['monitor_hover_peak_mb']:8.1f} {r['monitor_hover_pairs']:8d} {r['rss_mb']:7.0f}"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="1000,10000")
    ap.add_argument("--ticks", type=int, default=20)
    ap.add_argument("--baseline", type=Path, default=None, help="another checkout to compare")
    ap.add_argument("--one", type=int, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one is not None:
        print(json.dumps(one(args.one, args.ticks)))
        return
    roots = [("this", REPO)] + ([("baseline", args.baseline)] if args.baseline else [])
    print(f"{'':>8} {'drones':>6} {'parse_s':>8} {'build_s':>8} {'check_s':>8} "
          f"{'build_MB':>9} {'hover ms p50/max':>15} {'climb ms p50/max':>15} "
          f"{'mon_MB':>8} {'pairs':>8} {'rss_MB':>7}")  # fmt: skip
    results = []
    for n in (int(s) for s in args.sizes.split(",")):
        for label, root in roots:
            r = child(root, n, args.ticks)
            results.append({"label": label, **r})
            print(row(label, r), flush=True)
    for r in results:
        print(json.dumps(r))


if __name__ == "__main__":
    main()

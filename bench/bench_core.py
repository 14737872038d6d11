"""Explicit laws over problems a user may configure, against the online QP in the same run.

Per problem: regions, synthesis time, law bytes (``law.nbytes``, point location included),
bytes per region, evaluation time per state for 1 state and for a batch of 3,000, the online
QP (daqp, warm-started) for the same states, and the largest |u_law - u_QP| over the batch.

Problems: the paper's three axes at Np = 100; horizons 1..100; sampling times 0.01..0.2 s
(0.02 s: a 50 Hz station); weights and bounds over two decades; asymmetric input bounds; and
the station's own tracking laws (the default tracking box of ``station track``, Np = 30).

Synthesis of one problem is stopped after ``--max-synth-s`` seconds (reported as a timeout),
so that a slow problem cannot hold the run. Synthesis is timed once, as wall clock (synth_s)
and as this process's CPU time (synth_cpu_s, less sensitive to other load); evaluations are
best-of-repeat wall clock. On a shared machine figures are noisy: compare within one run.
Multithreaded BLAS on a busy machine slows the larger matrix products many times over, so
the figures in the README were taken with ``OPENBLAS_NUM_THREADS=1``.

Usage: python bench/bench_core.py [--quick] [--json] [--max-synth-s 300] [--only NAME ...]
"""

from __future__ import annotations

import argparse
import json
import signal
import time

import numpy as np

from station.control import AxisProblem, synthesize
from station.control.online import OnlineAxisMPC
from station.control.verify import sample_feasible

#: the default tracking box of ``station track`` (README): x, y +-0.622, z +-2.493 m/s^2
TRACK_X, TRACK_Z = 0.6222, 2.4933


def problems() -> list[tuple[str, AxisProblem]]:
    """(name, problem) of the benchmark, the ``--quick`` ones first (see QUICK)."""
    px = AxisProblem.paper("x", 30)
    out = [
        ("paper-x-N100", AxisProblem.paper("x", 100)),
        ("paper-y-N100", AxisProblem.paper("y", 100)),
        ("paper-z-N100", AxisProblem.paper("z", 100)),
        ("slow-ts0.02-N1", AxisProblem("x", 1, 1.5, 1.0, px.u_min_mps2, px.u_max_mps2, ts_s=0.02)),
        (
            "slow-ts0.01-r100-N1",
            AxisProblem("x", 1, 1.5, 1.0, -0.8154, 0.8154, q=(5.0, 0.5), r=100.0, ts_s=0.01),
        ),
        ("track-x-N30", AxisProblem("x", 30, 1.5, 1.0, -TRACK_X, TRACK_X)),
        ("track-z-N30", AxisProblem("z", 30, 1.5, 1.5, -TRACK_Z, TRACK_Z)),
        ("asym-N10", AxisProblem("tight", 10, 1.5, 1.0, -0.45, 0.5)),
        ("x-N1", AxisProblem.paper("x", 1)),
        ("x-N5", AxisProblem.paper("x", 5)),
        ("ts0.02-N30", AxisProblem("x", 30, 1.5, 1.0, px.u_min_mps2, px.u_max_mps2, ts_s=0.02)),
        (
            "ts0.02-r100-N1",
            AxisProblem("x", 1, 1.5, 1.0, -0.8154, 0.8154, q=(5.0, 0.5), r=100.0, ts_s=0.02),
        ),  # fmt: skip
        ("ts0.01-N1", AxisProblem("x", 1, 1.5, 1.0, px.u_min_mps2, px.u_max_mps2, ts_s=0.01)),
        ("ts0.01-N10", AxisProblem("x", 10, 1.5, 1.0, px.u_min_mps2, px.u_max_mps2, ts_s=0.01)),
        ("ts0.05-N50", AxisProblem("x", 50, 1.5, 1.0, px.u_min_mps2, px.u_max_mps2, ts_s=0.05)),
        ("ts0.2-N30", AxisProblem("x", 30, 1.5, 1.0, px.u_min_mps2, px.u_max_mps2, ts_s=0.2)),
        ("q500-r1-N30", AxisProblem("x", 30, 1.5, 1.0, -0.8154, 0.8154, q=(500.0, 50.0), r=1.0)),
        ("q5-r100-N30", AxisProblem("x", 30, 1.5, 1.0, -0.8154, 0.8154, q=(5.0, 0.5), r=100.0)),
        ("q50-5-r0.1-N30", AxisProblem("x", 30, 1.5, 1.0, -0.8154, 0.8154, r=0.1)),
        ("umax0.1-N30", AxisProblem("x", 30, 1.5, 1.0, -0.1, 0.1)),
        ("umax8-N30", AxisProblem("x", 30, 1.5, 1.0, -8.0, 8.0)),
        ("asym-0.2+2-N30", AxisProblem("x", 30, 1.5, 1.0, -0.2, 2.0)),
        ("box0.2-N30", AxisProblem("x", 30, 0.2, 0.1, -0.8154, 0.8154)),
        ("box15-N30", AxisProblem("x", 30, 15.0, 10.0, -0.8154, 0.8154)),
        ("track-x-N100", AxisProblem("x", 100, 1.5, 1.0, -TRACK_X, TRACK_X)),
        ("track-x-ts0.02-N30", AxisProblem("x", 30, 1.5, 1.0, -TRACK_X, TRACK_X, ts_s=0.02)),
    ]
    return out


QUICK = (
    "paper-x-N100",
    "paper-z-N100",
    "slow-ts0.02-N1",
    "slow-ts0.01-r100-N1",
    "track-x-N30",
    "asym-N10",
    "x-N1",
)


class _Timeout(Exception):
    pass


def _alarm(signum, frame):  # noqa: ARG001
    raise _Timeout


def best_time(fn, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def one_state_us(fn, states: np.ndarray, repeat: int = 5) -> float:
    """Best over ``repeat`` passes of the mean time of ``fn(state)`` over ``states``."""
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        for s in states:
            fn(s)
        best = min(best, (time.perf_counter() - t0) / len(states))
    return best * 1e6


def run(name: str, p: AxisProblem, max_synth_s: float, n_batch: int) -> dict:
    row: dict = {"problem": name, "horizon": p.horizon, "ts_s": p.ts_s}
    signal.signal(signal.SIGALRM, _alarm)
    signal.setitimer(signal.ITIMER_REAL, max_synth_s)
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        law = synthesize(p)  # fresh problem: terminal set, feasible set and QP built in here
    except _Timeout:
        row.update(synth_s=None, timeout=True)
        return row
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0.0)
    row["synth_s"] = time.perf_counter() - t0
    # CPU time of this process: less sensitive than wall time to other load on the machine
    row["synth_cpu_s"] = time.process_time() - c0
    # critical regions of the mpQP; stored regions after merging (laws that merge)
    row["regions"] = int(getattr(law, "n_critical", 0) or law.n_regions)
    row["stored_regions"] = law.n_regions
    row["bytes"] = law.nbytes
    row["bytes_per_region"] = law.nbytes / row["regions"]
    rng = np.random.default_rng(0)
    x = sample_feasible(p, n_batch, rng)
    online = OnlineAxisMPC(p)
    one = getattr(law, "evaluate_one", None)
    few = x[:200]
    if one is not None:
        row["law_1_us"] = one_state_us(lambda s: one(float(s[0]), float(s[1])), few)
    else:
        row["law_1_us"] = one_state_us(lambda s: law.evaluate(s[None]), few)
    row["law_1_batch_us"] = one_state_us(lambda s: law.evaluate(s[None]), few)
    row["qp_1_us"] = one_state_us(online.solve, few)
    row[f"law_{n_batch}_us_per_state"] = best_time(lambda: law.evaluate(x), 20) / n_batch * 1e6
    t_qp = best_time(lambda: online.solve_batch(x), 2)
    row[f"qp_{n_batch}_us_per_state"] = t_qp / n_batch * 1e6
    u, reg = law.evaluate(x)
    v, ok = online.solve_batch(x)
    both = ok & (reg >= 0)
    row["located"] = float((reg >= 0).mean())
    row["max_abs_diff"] = float(np.max(np.abs(u[both] - v[both]))) if both.any() else None
    return row


COLS = [
    ("problem", "{:>20}", 20),
    ("regions", "{:>7}", 7),
    ("stored_regions", "{:>6}", 6),
    ("synth_s", "{:>8.3f}", 8),
    ("synth_cpu_s", "{:>8.3f}", 8),
    ("bytes", "{:>9}", 9),
    ("bytes_per_region", "{:>7.0f}", 7),
    ("law_1_us", "{:>7.2f}", 7),
    ("qp_1_us", "{:>7.2f}", 7),
    ("law_3000_us_per_state", "{:>8.3f}", 8),
    ("qp_3000_us_per_state", "{:>8.2f}", 8),
    ("max_abs_diff", "{:>9.2e}", 9),
]
HEAD = ["problem", "regions", "stored", "synth_s", "cpu_s", "bytes", "B/reg", "law1_us", "qp1_us",
        "law3k_us", "qp3k_us", "max_diff"]  # fmt: skip


def fmt_row(row: dict) -> str:
    out = []
    for (k, f, w), _ in zip(COLS, HEAD, strict=True):
        val = row.get(k)
        if val is None:
            out.append(("timeout" if row.get("timeout") else "-").rjust(w))
        else:
            out.append(f.format(val))
    return " ".join(out)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="a handful of problems")
    ap.add_argument("--json", action="store_true", help="one JSON object per line")
    ap.add_argument("--max-synth-s", type=float, default=300.0)
    ap.add_argument("--only", nargs="*", default=None, help="problem names")
    args = ap.parse_args()
    chosen = [
        (n, p)
        for n, p in problems()
        if (args.only is None or n in args.only) and (not args.quick or n in QUICK)
    ]
    if not args.json:
        print(" ".join(h.rjust(w) for (_, _, w), h in zip(COLS, HEAD, strict=True)))
    for name, p in chosen:
        row = run(name, p, args.max_synth_s, 3000)
        print(json.dumps(row) if args.json else fmt_row(row), flush=True)


if __name__ == "__main__":
    main()

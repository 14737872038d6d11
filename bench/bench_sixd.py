"""The 6-D explicit MPC: synthesis time, storage and point-location time per step.

Synthesizes the law of ``ImplicitMPC6D(horizon)`` from scratch (no cache; ``--law PATH``
times a saved law instead), then on sampled feasible states of the 6-D QP: the time of one
``evaluate_one`` (the controller's per-step path) mean / p50 / p99 / max, the batch throughput,
the largest |u - u_QP| against ``ImplicitMPC6D.solve`` and the fraction of the states located.
The machine is shared: wall-clock step times (``step_ms_*``) include the time the process
waits for a core, so they are also given as the thread's CPU time (``step_cpu_ms_*``, from
``time.thread_time_ns``: what a step costs, without the preemption of a loaded machine).
Prints one JSON object.

Usage: python bench/bench_sixd.py [--horizon 2] [--samples 10000] [--law PATH]
"""

import argparse
import json
import sys
import time

import numpy as np

from station.analysis.paper_sixd import sample_feasible, synthesize_sixd
from station.control.impc import ImplicitMPC6D
from station.control.law_nd import ExplicitLawND


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--horizon", type=int, default=1)
    ap.add_argument("--samples", type=int, default=10000)
    ap.add_argument("--law", default=None, help="a saved law (.npz) instead of synthesizing")
    args = ap.parse_args()
    mpc = ImplicitMPC6D(args.horizon)
    out: dict = {"horizon": args.horizon}
    if args.law:
        law = ExplicitLawND.load(args.law)
    else:
        t0 = time.perf_counter()

        def progress(p):
            if p.processed % 2000 == 0:
                print(f"{p.regions} regions, queue {p.queue}, {p.elapsed_s:.0f} s", file=sys.stderr)

        law = synthesize_sixd(mpc, progress=progress)
        out["synthesis_wall_s"] = time.perf_counter() - t0
    out.update(
        regions=law.meta.get("regions_total", law.n_regions),
        regions_stored=law.n_regions,
        storage_bytes=law.nbytes,
        synthesis_s=law.meta.get("synthesis_s"),
        tree_s=law.meta.get("tree_s"),
        tree_nodes=law.n_nodes,
        tree_levels=len(law.level_ptr) - 1,
    )
    states, u_qp, draws = sample_feasible(mpc, args.samples, seed=1)
    t0 = time.perf_counter()
    u, reg = law.evaluate(states)
    out["batch_us_per_state"] = (time.perf_counter() - t0) / len(states) * 1e6
    ok = reg >= 0
    out["samples"] = len(states)
    out["feasible_fraction_of_box"] = len(states) / draws
    out["coverage"] = float(ok.mean())
    out["max_abs_u_diff_vs_qp"] = float(np.max(np.abs(u[ok] - u_qp[ok])))
    n_box = np.array([len(law.candidates(law.canonical(z)[0])) for z in states[:2000]])
    out["candidates_mean"] = float(n_box.mean())  # regions whose box holds the state
    out["candidates_max"] = int(n_box.max())
    dt = np.empty(len(states))
    dc = np.empty(len(states))
    for k, z in enumerate(states):
        c1 = time.thread_time_ns()
        t1 = time.perf_counter()
        law.evaluate_one(z)
        dt[k] = time.perf_counter() - t1
        dc[k] = (time.thread_time_ns() - c1) * 1e-9
    for name, v in (("step_ms", dt), ("step_cpu_ms", dc)):
        out[f"{name}_mean"] = float(v.mean() * 1e3)
        out[f"{name}_p50"] = float(np.quantile(v, 0.5) * 1e3)
        out[f"{name}_p99"] = float(np.quantile(v, 0.99) * 1e3)
        out[f"{name}_max"] = float(v.max() * 1e3)
    print(json.dumps(out))


if __name__ == "__main__":
    main()

"""Our explicit-law synthesis against PPOPT's geometric mpQP algorithm, same per-axis problems.

Needs PPOPT (not a project dependency; it pulls gurobipy, whose pip licence is size-limited,
which is enough for these problems):

    python3 -m venv /tmp/ppopt-venv && /tmp/ppopt-venv/bin/pip install -e . ppopt
    /tmp/ppopt-venv/bin/python bench/bench_ppopt.py                      # Np = 5, 30
    /tmp/ppopt-venv/bin/python bench/bench_ppopt.py --horizons 5 30 100 --timeout 600

For every horizon and axis x, y, z, on one ``AxisProblem.paper(axis, Np)``:

* ours: ``synthesize(p)`` on a fresh problem (so the time also covers building the condensed
  QP, the terminal set and the feasible set), best of ``--repeat``; regions = ``law.n_regions``.
  PPOPT runs once per problem (its runs are long; no warm-up effect inside its solve).
* ppopt: ``MPQP_Program`` built from the same ``p.qp``, ``process_constraints()`` (redundant
  rows; timed apart as ``setup_seconds``), then ``solve_mpqp(prog, mpqp_algorithm.geometric)``
  (``seconds``). PPOPT's default sub-solvers are used (gurobi for LP and QP unless glpk or
  quadprog are installed). Each PPOPT run is a child process killed after ``--timeout`` s.
* agreement: at ``--samples`` random states strictly inside the feasible set, the first
  input of PPOPT's explicit solution ``solution.evaluate(theta)[0]`` against ours
  (``law.evaluate``) -> ``max_abs_diff``; ``max_abs_diff_qp`` compares ours with PPOPT's
  online QP (``prog.solve_theta``) at the same states, as an independent reference.
* ``ratio`` = ppopt seconds / ours seconds (``ratio_with_setup`` counts PPOPT's setup too).

Convention mapping (PPOPT: min 1/2 x'Qx + theta'H'x + c'x + 1/2 theta'Q_t theta
s.t. A x <= b + F theta, A_t theta <= b_t; ours: min 1/2 z'Hz + (F xi)'z + xi'Y xi
s.t. G z <= w + S xi, D xi <= d): Q = H, H = F (n, 2), c = 0, Q_t = 2 Y, A = G, b = w, F = S,
A_t = D, b_t = d.

Region counts: besides the count, PPOPT's regions are summarised (distinct active sets, how
many are lower-dimensional / slivers of area <= 1e-12, total area over the feasible set's
area, the overlap implied by it) and our number of distinct active sets is given, since our
synthesis may split one active set's region into several polygons where it meets a region
found first (see ``station.control.mpqp``).

Prints one JSON object (PPOPT's own prints go to stderr).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import queue
import sys
import time

import numpy as np

from station.control import AxisProblem, synthesize
from station.control.mpqp import solve_mpqp as our_solve_mpqp
from station.control.polygon import area, intersect_halfplanes, normalize_rows

SLIVER_AREA = 1e-12


def sample_states(p: AxisProblem, n: int, seed: int) -> np.ndarray:
    """n states drawn uniformly in the box, kept only strictly inside the feasible set."""
    fa, fb, _ = p.feasible_set
    rng = np.random.default_rng(seed)
    out: list[np.ndarray] = []
    while sum(len(o) for o in out) < n:
        x = rng.uniform(p.box_lo, p.box_hi, size=(4 * n, 2))
        out.append(x[np.all(x @ fa.T <= fb - 1e-6, axis=1)])
    return np.vstack(out)[:n]


def _polygon(a: np.ndarray, b: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    a_u, b_u, _, ok = normalize_rows(a, b)
    if not ok:
        return np.empty((0, 2))
    verts, _ = intersect_halfplanes(a_u, b_u, lo, hi)
    return verts


def _ppopt_child(axis: str, horizon: int, states: np.ndarray, out: mp.Queue) -> None:
    """One PPOPT run (in a child process so that it can be timed out)."""
    os.dup2(2, 1)  # PPOPT and gurobi print to stdout: keep the parent's JSON clean
    sys.stdout = sys.stderr
    try:
        from ppopt.mp_solvers.solve_mpqp import mpqp_algorithm, solve_mpqp
        from ppopt.mpqp_program import MPQP_Program

        p = AxisProblem.paper(axis, horizon)
        qp = p.qp
        t0 = time.perf_counter()
        prog = MPQP_Program(
            A=qp.G.copy(),
            b=qp.w.reshape(-1, 1).copy(),
            c=np.zeros((qp.H.shape[0], 1)),
            H=qp.F.copy(),
            Q=qp.H.copy(),
            A_t=qp.D.copy(),
            b_t=qp.d.reshape(-1, 1).copy(),
            F=qp.S.copy(),
            Q_t=2.0 * qp.Y,
            post_process=False,
        )
        prog.process_constraints()
        t1 = time.perf_counter()
        sol = solve_mpqp(prog, mpqp_algorithm.geometric)
        t2 = time.perf_counter()

        u_exp, u_qp = [], []
        for x in states:
            th = x.reshape(2, 1)
            z = sol.evaluate(th)
            u_exp.append(np.nan if z is None else float(np.ravel(z)[0]))
            r = prog.solve_theta(th)
            u_qp.append(np.nan if r is None else float(np.ravel(r.sol)[0]))

        crs = sol.critical_regions
        areas = []
        for cr in crs:
            v = _polygon(cr.E, np.ravel(cr.f), p.box_lo * 1.01, p.box_hi * 1.01)
            areas.append(area(v) if len(v) >= 3 else 0.0)
        feas_area = area(p.feasible_set[2])
        out.put(
            {
                "ok": True,
                "regions": len(crs),
                "seconds": t2 - t1,
                "setup_seconds": t1 - t0,
                "rows_after_processing": int(prog.A.shape[0]),
                "rows_before_processing": int(qp.G.shape[0]),
                "solvers": dict(prog.solver.solvers),
                "distinct_active_sets": len({tuple(cr.active_set) for cr in crs}),
                "slivers": int(sum(a <= SLIVER_AREA for a in areas)),
                "min_area": float(min(areas)) if areas else None,
                "area_over_feasible": float(sum(areas) / feas_area),
                "u_explicit": u_exp,
                "u_qp": u_qp,
            }
        )
    except BaseException as e:  # noqa: BLE001 - report anything to the parent
        out.put({"ok": False, "error": f"{type(e).__name__}: {e}"})


def run_ppopt(axis: str, horizon: int, states: np.ndarray, timeout: float) -> dict:
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    proc = ctx.Process(target=_ppopt_child, args=(axis, horizon, states, q), daemon=True)
    t0 = time.perf_counter()
    proc.start()
    try:
        res = q.get(timeout=timeout)
    except queue.Empty:
        res = {"ok": False, "error": f"timeout after {timeout:g} s"}
    proc.join(timeout=5)
    if proc.is_alive():
        proc.kill()
        proc.join()
    res["wall_seconds"] = time.perf_counter() - t0
    return res


def run_ours(axis: str, horizon: int, states: np.ndarray, repeat: int) -> tuple[dict, np.ndarray]:
    best = np.inf
    for _ in range(repeat):
        p = AxisProblem.paper(axis, horizon)  # fresh: QP, terminal and feasible sets rebuilt
        t0 = time.perf_counter()
        law = synthesize(p)
        best = min(best, time.perf_counter() - t0)
    u, _ = law.evaluate(states)
    # distinct active sets (for comparing region counts), outside the timing
    active = {r.active for r in our_solve_mpqp(AxisProblem.paper(axis, horizon)).regions}
    row = {"regions": law.n_regions, "seconds": best, "distinct_active_sets": len(active)}
    return row, u


def _max_abs(a: np.ndarray, b: np.ndarray) -> float | None:
    d = np.abs(np.asarray(a, dtype=float) - np.asarray(b, dtype=float))
    return None if np.all(np.isnan(d)) else float(np.nanmax(d))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--horizons", type=int, nargs="+", default=[5, 30])
    ap.add_argument("--axes", default="xyz")
    ap.add_argument("--samples", type=int, default=50, help="feasible states for agreement")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeat", type=int, default=3, help="ours: best of this many runs")
    ap.add_argument("--timeout", type=float, default=600.0, help="seconds per PPOPT run")
    args = ap.parse_args()

    out: dict = {"ppopt_version": None, "samples": args.samples, "horizons": {}}
    try:
        from importlib.metadata import version

        out["ppopt_version"] = version("ppopt")
    except Exception:  # noqa: BLE001
        pass
    for n in args.horizons:
        per_axis = {}
        for axis in args.axes:
            states = sample_states(AxisProblem.paper(axis, n), args.samples, args.seed)
            ours, u_ours = run_ours(axis, n, states, args.repeat)
            pp = run_ppopt(axis, n, states, args.timeout)
            row: dict = {"ours": ours}
            if pp.pop("ok"):
                u_exp = np.array(pp.pop("u_explicit"))
                u_qp = np.array(pp.pop("u_qp"))
                pp["max_abs_diff"] = _max_abs(u_exp, u_ours)
                pp["max_abs_diff_qp"] = _max_abs(u_qp, u_ours)
                pp["not_located"] = int(np.isnan(u_exp).sum())
                row["ppopt"] = pp
                row["ratio"] = pp["seconds"] / ours["seconds"]
                row["ratio_with_setup"] = (pp["seconds"] + pp["setup_seconds"]) / ours["seconds"]
            else:
                row["ppopt"] = pp
                row["ratio"] = None
            per_axis[axis] = row
            print(f"Np={n} {axis}: ours {ours['regions']} regions {ours['seconds']:.3f} s, "
                  f"ppopt {pp.get('regions')} regions {pp.get('seconds', pp.get('error'))}",
                  file=sys.stderr)  # fmt: skip
        out["horizons"][str(n)] = per_axis
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()

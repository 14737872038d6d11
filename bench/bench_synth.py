"""Synthesis time per horizon (5, 30, 100) for all three axes, certificates included.

"Certificates" are the geometric checks of ``station.control.verify`` (coverage against the
independently computed feasible set, pairwise overlaps, continuity on shared vertices); the
sampled comparison with the online QP is left out here (``station verify`` runs it).
Prints one JSON object. Usage: python bench/bench_synth.py [--repeat 3]
"""

import argparse
import json
import time

from station.control import AxisProblem, synthesize
from station.control.polygon import area
from station.control.verify import _continuity_gap, _overlap_area


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    out = {}
    for n in (5, 30, 100):
        best = None
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            rows = {}
            for axis in "xyz":
                p = AxisProblem.paper(axis, n)  # fresh: QP, terminal and feasible sets rebuilt
                t1 = time.perf_counter()
                law = synthesize(p)
                t2 = time.perf_counter()
                polys = [law.region_polygon(i) for i in range(law.n_regions)]
                cov = sum(area(q) for q in polys) / area(p.feasible_set[2])
                ov = _overlap_area(polys)
                gap = _continuity_gap(law, polys)
                t3 = time.perf_counter()
                rows[axis] = {
                    "regions": law.n_regions,
                    "synth_s": t2 - t1,
                    "cert_s": t3 - t2,
                    "coverage": cov,
                    "overlap": ov,
                    "continuity_gap": gap,
                }
            total = time.perf_counter() - t0
            if best is None or total < best[0]:
                best = (total, rows)
        out[n] = {"total_s_all_axes": best[0], "axes": best[1]}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()

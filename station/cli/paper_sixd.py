"""``station paper --sixd-explicit``: the 6-D explicit MPC row of the paper's comparison."""

from __future__ import annotations

import json
import sys
import time
from typing import Any

from station.analysis.paper_sixd import checkpoint_path, comparison, run_sixd_explicit
from station.cli.common import print_table
from station.control.impc import ImplicitMPC6D
from station.control.mpqp_nd import Progress


class _Reporter:
    """Progress lines on stderr, one every ``every_s`` seconds (and at each phase change)."""

    def __init__(self, every_s: float = 5.0) -> None:
        self.every_s = every_s
        self.last = -1e9
        self.phase = ""

    def __call__(self, p: Progress) -> None:
        now = time.monotonic()
        if now - self.last < self.every_s and p.phase == self.phase:
            return
        self.last, self.phase = now, p.phase
        sys.stderr.write(
            f"6-D mpQP [{p.phase}]: {p.regions} regions, queue {p.queue}, "
            f"{p.processed} explored, {p.qp_solves} QP solves, {p.elapsed_s:.0f} s\n"
        )
        sys.stderr.flush()


def cmd_paper_sixd(args: Any) -> int:
    """``station paper --sixd-explicit``: args has horizon, json, checkpoint, resume, samples."""
    try:
        res = run_sixd_explicit(
            args.horizon,
            samples=args.samples,
            progress=_Reporter(),
            checkpoint=args.checkpoint,
            resume=args.resume,
        )
    except KeyboardInterrupt:
        where = args.checkpoint or checkpoint_path(ImplicitMPC6D(args.horizon))
        print(f"station: interrupted; checkpoint saved to {where}; rerun with --resume",
              file=sys.stderr)  # fmt: skip
        return 130
    rows = comparison(args.horizon, res)
    if args.json:
        print(json.dumps({"sixd_explicit": res, "table": rows}))
        return 0
    print(f"6-D explicit MPC, Np = {res['horizon']} (Vc~ l1 = {res['l1']}, l2 = {res['l2']}), "
          "60 s from the paper's initial states")  # fmt: skip
    print(f"  regions                 {res['regions']} ({res['regions_stored']} stored: those "
          "meeting one fundamental domain of the symmetries)"
          f"{'  (from the cache)' if res['cached'] else ''}")  # fmt: skip
    print(f"  synthesis               {res['synthesis_s']:.1f} s wall, "
          f"{res['synthesis_cpu_s']:.1f} s CPU  ({res['qp_solves']} QP solves, "
          f"{res['image_regions']} regions as symmetric images, "
          f"{res['unresolved_facets']} unresolved facets, {res['repairs']} repairs)")  # fmt: skip
    print(f"  storage                 {res['storage_bytes']} bytes ({res['size_mb']:.1f} MB), "
          f"box tree {res['tree_nodes']} nodes in {res['tree_levels']} levels")  # fmt: skip
    print(f"  explicit step           {res['mean_step_ms']:.3f} ms mean, "
          f"{res['max_step_ms']:.3f} ms max")  # fmt: skip
    print(f"  RMS error               {res['rms_cm']:.3f} cm")
    print(f"  max |u - u_QP|          {res['max_abs_u_diff_vs_qp']:.3g} m/s^2 on {res['samples']} "
          f"sampled feasible states ({res['closed_loop_max_abs_u_diff_vs_qp']:.3g} on the "
          "closed loop)")  # fmt: skip
    print(f"  coverage                {res['coverage']:.6f} of the sampled feasible states")
    print()
    print_table(rows, ["controller", "regions", "synthesis_s", "storage_MB", "step_ms",
                       "max_step_ms", "rms_cm"])  # fmt: skip
    return 0

"""The ``station`` command line. Each subcommand parses its options and calls one function.

Exit status: 0 success, 1 a check failed, 2 bad input (a fleet file, an option).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable, Sequence

from station.cli import firmware, monitor, replay, track, up
from station.cli.common import Progress, print_table
from station.errors import ConfigError, StationError

AXES = ("x", "y", "z")


def _axes(arg: str) -> tuple[str, ...]:
    return AXES if arg == "all" else (arg,)


def cmd_synth(args: argparse.Namespace) -> int:
    from station.control import AxisProblem, synthesize

    rows = []
    bar = Progress(len(_axes(args.axis)), f"synthesizing Np={args.horizon}")
    for axis in _axes(args.axis):
        problem = AxisProblem.paper(axis, args.horizon)
        t0 = time.perf_counter()
        law = synthesize(problem)
        dt = time.perf_counter() - t0
        rows.append({"axis": axis, "regions": law.n_critical, "stored": law.n_regions,
                     "bytes": law.nbytes, "seconds": dt, "key": law.key})  # fmt: skip
        bar.step(axis)
    bar.close()
    if args.json:
        print(json.dumps({"horizon": args.horizon, "axes": {r["axis"]: r for r in rows}}))
    else:
        print_table(rows, ["axis", "regions", "stored", "bytes", "seconds", "key"])
    return 0


def cmd_verify(args: argparse.Namespace) -> int:
    from station.control import AxisProblem, cached_law
    from station.control.verify import verify

    results = []
    bar = Progress(len(_axes(args.axis)), f"verifying Np={args.horizon}")
    for axis in _axes(args.axis):
        problem = AxisProblem.paper(axis, args.horizon)
        law, _ = cached_law(problem)
        results.append(verify(problem, law, samples=args.samples, seed=args.seed))
        bar.step(axis)
    bar.close()
    ok = all(r.ok for r in results)
    if args.json:
        print(json.dumps({"horizon": args.horizon, "ok": ok,
                          "axes": {r.axis: r.to_dict() for r in results}}))  # fmt: skip
    else:
        print_table(
            [r.to_dict() for r in results],
            ["axis", "regions", "samples", "max_abs_diff", "coverage", "overlap_area",
             "continuity_gap", "max_bound_excess", "ok"],
        )  # fmt: skip
        for r in results:
            for f in r.failures:
                print(f"FAIL {r.axis}: {f}")
    return 0 if ok else 1


def cmd_paper(args: argparse.Namespace) -> int:
    from station.analysis.paper import run_paper
    from station.control import AxisProblem, cached_law

    if args.sixd_explicit:
        from station.cli.paper_sixd import cmd_paper_sixd

        return cmd_paper_sixd(args)

    laws = [cached_law(AxisProblem.paper(a, args.horizon))[0] for a in AXES]
    res = run_paper(args.horizon, laws=laws, impc=not args.no_impc)
    if args.json:
        print(json.dumps(res))
        return 0
    print(f"Paper study, Np = {res['horizon']}, 60 s from the paper's initial states")
    print(f"  regions x/y/z           {res['regions']['x']} / {res['regions']['y']} / "
          f"{res['regions']['z']}")  # fmt: skip
    print(f"  law size                {res['size_mb']:.3f} MB")
    print(f"  explicit step (3 axes)  {res['mean_step_ms']:.3f} ms")
    ra = res["rms_axis_cm"]
    print(f"  RMS error               {res['rms_cm']:.3f} cm  (x {ra['x']:.3f}, y {ra['y']:.3f}, "
          f"z {ra['z']:.3f})")  # fmt: skip
    print(f"  nonlinear model RMS     {res['nonlinear_rms_cm']:.3f} cm")
    print(f"  max |u - u_QP|          {res['max_abs_u_diff_vs_qp']:.3g} m/s^2")
    if "impc" in res:
        print(f"  6-D implicit MPC        {res['impc']['mean_step_ms']:.3f} ms/step, "
              f"RMS {res['impc']['rms_cm']:.3f} cm")  # fmt: skip
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="station",
        description="Ground station for Crazyflie swarms (flatness-based explicit MPC)",
    )
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("synth", help="synthesize the explicit laws of the paper's problem")
    p.add_argument("--horizon", type=int, default=30, help="prediction horizon Np")
    p.add_argument("--axis", choices=[*AXES, "all"], default="all")
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")
    p.set_defaults(func=cmd_synth)

    p = sub.add_parser("verify", help="check explicit laws against the online QP and geometry")
    p.add_argument("--horizon", type=int, default=30)
    p.add_argument("--axis", choices=[*AXES, "all"], default="all")
    p.add_argument("--samples", type=int, default=10000, help="sampled feasible states per axis")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_verify)

    p = sub.add_parser("paper", help="reproduce the paper's simulation study")
    p.add_argument("--horizon", type=int, default=30)
    p.add_argument("--no-impc", action="store_true", help="skip the 6-D implicit MPC")
    p.add_argument("--json", action="store_true")
    p.add_argument(
        "--sixd-explicit",
        action="store_true",
        help="the 6-D explicit MPC (cached; synthesized on a miss) and the comparison",
    )
    p.add_argument(
        "--checkpoint",
        default=None,
        metavar="PATH",
        help="with --sixd-explicit: the synthesis checkpoint (default: in the cache)",
    )
    p.add_argument(
        "--resume",
        action="store_true",
        help="with --sixd-explicit: continue an interrupted synthesis",
    )
    p.add_argument(
        "--samples",
        type=int,
        default=10000,
        help="with --sixd-explicit: sampled feasible states checked against the QP",
    )
    p.set_defaults(func=cmd_paper)

    for group in (up, track, replay, firmware, monitor):  # each adds its subcommands
        group.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "horizon", 1) is not None and getattr(args, "horizon", 1) < 1:
        parser.error("--horizon must be >= 1")
    func: Callable[[argparse.Namespace], int] = args.func
    try:
        return func(args)
    except ConfigError as exc:
        print(f"station: {exc}", file=sys.stderr)
        return 2
    except StationError as exc:
        print(f"station: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())

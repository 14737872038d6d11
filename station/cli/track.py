"""``station track``: the tracking layer in closed loop on the paper's scenarios.

    station track --scenario circle|square|setpoint [--horizon N] [--offset X Y Z]
                  [--plant linear|nonlinear] [--json]

A plugin of :mod:`station.cli.main` (``register(subparsers)``); ``main(argv)`` runs it alone.
"""

from __future__ import annotations

import argparse
import json
import time

from station.analysis.scenarios import SCENARIOS
from station.control.tracking import AXES


def cmd_track(args: argparse.Namespace) -> int:
    from station.analysis.scenarios import run_scenario

    res = run_scenario(
        args.scenario,
        offset_m=tuple(args.offset),
        horizon=args.horizon,
        plant=args.plant,
        timer=time.perf_counter,
    )
    if args.json:
        print(json.dumps(res))
        return 0 if res["inside_U"] == 1.0 else 1
    _print_report(res)
    return 0 if res["inside_U"] == 1.0 else 1


def _print_report(res: dict) -> None:
    from station.cli.common import print_table

    off = ", ".join(f"{x:g}" for x in res["offset_m"])
    print(f"Tracking scenario {res['scenario']}, Np = {res['horizon']}, {res['n_drones']} "
          f"drone(s), {res['duration_s']:.1f} s, {res['plant']} plant, start offset "
          f"({off}) m")  # fmt: skip
    boxes = res["boxes"]
    spans = [f"{a} [{boxes[a]['lo']:+.3f}, {boxes[a]['hi']:+.3f}]" for a in AXES]
    print("  tracking box (m/s^2)  " + "  ".join(spans))
    print(f"  regions x/y/z         {res['regions']['x']} / {res['regions']['y']} / "
          f"{res['regions']['z']}")  # fmt: skip
    print(f"  u inside U            {res['inside_U']:.4f} of the drone-steps")
    if "mean_step_ms" in res:
        print(f"  step (whole fleet)    {res['mean_step_ms']:.3f} ms mean, "
              f"{res['max_step_ms']:.3f} ms max")  # fmt: skip
    print()
    rows = []
    for d in range(res["n_drones"]):
        ra = res["rms_axis_cm"][d]
        rows.append({
            "drone": d, "rms_cm": res["rms_cm"][d], "x_cm": ra["x"], "y_cm": ra["y"],
            "z_cm": ra["z"], f"after_{res['transient_s']:g}s_cm": res["rms_after_transient_cm"][d],
            "fallback_steps": res["fallback_steps"][d],
        })  # fmt: skip
    print_table(rows, list(rows[0]))


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``track`` to the ``station`` subcommands."""
    p = subparsers.add_parser(
        "track", help="closed-loop tracking of the paper's scenarios (explicit MPC on the error)"
    )
    p.add_argument("--scenario", choices=SCENARIOS, required=True)
    p.add_argument("--horizon", type=int, default=30, help="prediction horizon Np")
    p.add_argument("--offset", type=float, nargs=3, default=(0.3, 0.3, 0.2),
                   metavar=("X", "Y", "Z"), help="start offset from the reference (m)")  # fmt: skip
    p.add_argument("--plant", choices=("linear", "nonlinear"), default="linear",
                   help="exact-linearized model, or the nonlinear map h(u, yaw)")  # fmt: skip
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")
    p.set_defaults(func=cmd_track)

"""Offset-free hover, measured: hold error, convergence time, overshoot and circle RMS with the
hover-thrust estimate on and off, in closed loop in-process (the station's control step at
10 Hz, the simulator plant at 100 Hz in simulated time; tests/mission/test_hover_estimate.py).

    python bench/bench_hover_estimate.py            # first_order and firmware (if built)
    python bench/bench_hover_estimate.py --models first_order

Prints, per plant and setting: a one-drone hold at 1 m with the plant needing 10 % more
thrust than the fleet file believes (hold error 5 s into the hold, time from the end of the
climb until the error stays under 1 cm, highest altitude, the estimate), and the four-drone
circle of configs/fleet.yaml (configs/firmware.yaml for the firmware plant), with the exact
thrust model and 10 % heavier: RMS error per drone over take-off, tracking and landing, and the
largest error of the tracking after 12 s (the climb ends at ~6 s).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np
import yaml

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from station.config import parse_fleet  # noqa: E402
from station.control.flat import G_MPS2  # noqa: E402
from station.mission.modes import TRACKING, airborne  # noqa: E402
from tests.mission.test_hover_estimate import HEAVY, fly, heavy_doc, hold_figures  # noqa: E402


def circle_doc(model: str, enabled: bool, heavy: bool) -> dict[str, Any]:
    """The shipped four-drone circle of the plant; ``heavy``: each drone needs 10 % more
    thrust than its hover_pwm gives (firmware: true mass 36.3 g; first-order: -0.1 g)."""
    name = "firmware.yaml" if model == "firmware" else "fleet.yaml"
    raw = yaml.safe_load((REPO / "configs" / name).read_text())
    raw["controller"].setdefault("hover_estimate", {})["enabled"] = enabled
    if heavy:
        for d in raw["drones"]:
            if model == "firmware":
                d["plant_mass_kg"] = 0.033 * HEAVY
            else:
                d["wind_mps2"] = [0.0, 0.0, -G_MPS2 * (HEAVY - 1.0)]
    return dict(raw)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", nargs="+", default=["first_order", "firmware"])
    args = ap.parse_args()
    for model in args.models:
        if model == "firmware":
            from tests.drones.test_firmware import _bindings_built

            if not _bindings_built():
                print("firmware: bindings not built (station firmware build), skipped")
                continue
        for enabled in (False, True):
            h = hold_figures(fly(parse_fleet(heavy_doc(model, enabled=enabled)), 20.0))
            print(
                f"{model:11s} estimate {'on ' if enabled else 'off'} | hold, 10 % heavier: "
                f"error {100 * h['late_max_m']:.2f} cm, settled "
                f"{h['settle_s'] - h['takeoff_end_s']:+.1f} s "
                f"after the climb, max z {h['max_z_m']:.4f} m, estimate {h['dist_g']:+.4f} g, "
                f"inside U {100 * h['inside_U']:.1f} %"
            )
            for heavy in (False, True):
                f = fly(parse_fleet(circle_doc(model, enabled, heavy)), 40.0)
                rms = " ".join(f"{100 * r:.2f}" for r in f.stats.rms_err_m)
                fly_steps = airborne(f.mode)
                late = (f.mode == TRACKING) & (f.t_s[:, None] > 12.0)
                err = np.linalg.norm(f.pos_m - f.ref_m, axis=2)[late]
                what = "10 % heavier" if heavy else "exact model "
                print(
                    f"{'':11s} {'':12s} | circle, 4 drones, {what}: RMS {rms} cm (max "
                    f"{100 * err.max():.2f} cm after 12 s), inside U "
                    f"{100 * np.mean(f.inside_U[fly_steps]):.1f} %, min T "
                    f"{f.thrust_mps2[fly_steps].min() / G_MPS2:.3f} g"
                )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

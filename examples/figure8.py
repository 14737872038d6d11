"""Every drone flies the figure-eight of figure8.csv, as an offset from where it hovers.

    station up --fleet configs/fleet.yaml --interactive --credentials-dir /tmp/creds  # terminal 1
    python examples/figure8.py --fleet configs/fleet.yaml --credentials /tmp/creds    # 2

The CSV holds ``t,x,y,z`` rows (``examples/make_figure8.py`` writes it); the client fits a
quintic B-spline through them for each drone and the station checks it like a mission
(workspace, input box, separation) before any drone moves.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from station.client import Fleet

CSV = Path(__file__).resolve().parent / "figure8.csv"


def main(fleet_file: str, credentials: str | None, csv: str | Path = CSV,
         height_m: float = 0.8) -> None:  # fmt: skip
    with Fleet.connect(fleet_file, credentials) as fleet:
        fleet.wait_for_states()
        fleet.takeoff(height_m=height_m, duration_s=2.5)
        fleet.wait()
        answer = fleet.follow(csv, relative=True)
        print(f"figure-eight: {answer.duration_s:.1f} s {answer.reason}")
        fleet.wait(timeout_s=answer.duration_s + 30.0)
        fleet.land(duration_s=2.5)
        fleet.wait()
        print({d: s.mode for d, s in fleet.states().items()})


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--fleet", default="configs/fleet.yaml")
    p.add_argument("--credentials", help="the station's --credentials-dir (or set "
                   "STATION_CREDENTIALS)")  # fmt: skip
    p.add_argument("--csv", default=str(CSV), help="t,x,y,z rows (default figure8.csv)")
    args = p.parse_args()
    main(args.fleet, args.credentials, args.csv)

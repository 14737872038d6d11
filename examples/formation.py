"""A formation change: the fleet takes off, lines up along x, turns the line onto y, lands.

    station up --fleet configs/fleet.yaml --interactive --credentials-dir /tmp/creds  # terminal 1
    python examples/formation.py --fleet configs/fleet.yaml --credentials /tmp/creds  # 2

Both moves are one ``go_to`` for every drone at once; where simultaneous straight moves would
come too close, the station splits them into waves (``station.mission.separation``) or
refuses, naming the pair.
"""

from __future__ import annotations

import argparse

from station.client import Fleet


def line(n: int, spacing_m: float, axis: int, z_m: float) -> list[tuple[float, float, float]]:
    """n points ``spacing_m`` apart along x (axis 0) or y (axis 1), centred on the origin."""
    out = []
    for k in range(n):
        c = (k - (n - 1) / 2) * spacing_m
        out.append((c, 0.0, z_m) if axis == 0 else (0.0, c, z_m))
    return out


def main(fleet_file: str, credentials: str | None, spacing_m: float = 0.5,
         height_m: float = 0.8) -> None:  # fmt: skip
    with Fleet.connect(fleet_file, credentials) as fleet:
        fleet.wait_for_states()
        ids = fleet.drone_ids
        fleet.takeoff(height_m=height_m, duration_s=2.5)
        fleet.wait()
        for axis in (0, 1):
            targets = dict(zip(ids, line(len(ids), spacing_m, axis, height_m), strict=True))
            answer = fleet.go_to(targets, duration_s=3.0)
            print(f"line along {'xy'[axis]}: {answer.duration_s:.1f} s {answer.reason}")
            fleet.wait()
        fleet.land(duration_s=2.5)
        fleet.wait()
        print({d: s.mode for d, s in fleet.states().items()})


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--fleet", default="configs/fleet.yaml")
    p.add_argument("--credentials", help="the station's --credentials-dir (or set "
                   "STATION_CREDENTIALS)")  # fmt: skip
    p.add_argument("--spacing", type=float, default=0.5, help="between neighbours (m)")
    args = p.parse_args()
    main(args.fleet, args.credentials, args.spacing)

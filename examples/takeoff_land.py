"""One drone: take off, go to two points, land.

    station up --fleet configs/fleet.yaml --interactive --credentials-dir /tmp/creds  # terminal 1
    python examples/takeoff_land.py --fleet configs/fleet.yaml --credentials /tmp/creds  # 2

The drone (``--drone``, default the fleet's first) climbs to 0.8 m in 2.5 s, flies 0.4 m
along x and back up to 1.0 m, then lands; every other drone stays on the ground.
"""

from __future__ import annotations

import argparse

from station.client import Fleet


def main(fleet_file: str, credentials: str | None, drone: str | None = None) -> None:
    with Fleet.connect(fleet_file, credentials) as fleet:
        fleet.wait_for_states()
        name = drone or fleet.drone_ids[0]
        cf = fleet[name]
        x, y, _ = cf.state().pos_m or (0.0, 0.0, 0.0)
        print(cf.takeoff(height_m=0.8, duration_s=2.5))
        fleet.wait()
        for target in ((x + 0.4, y, 0.8), (x, y, 1.0)):
            answer = cf.go_to(target, duration_s=2.5)
            print(f"{name} -> {target}: {answer.duration_s:.1f} s {answer.reason}")
            fleet.wait()
        print(cf.land(duration_s=2.5))
        fleet.wait()
        print(f"{name} is {cf.state().mode}")


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--fleet", default="configs/fleet.yaml")
    p.add_argument("--credentials", help="the station's --credentials-dir (or set "
                   "STATION_CREDENTIALS)")  # fmt: skip
    p.add_argument("--drone", help="which drone (default: the fleet's first)")
    args = p.parse_args()
    main(args.fleet, args.credentials, args.drone)

"""``station firmware build``: build the Crazyflie firmware's Python bindings into the cache.

    station firmware build --source PATH [--json]

PATH is a crazyflie-firmware checkout or its source tarball. The build runs in a temporary
directory and leaves ``cffirmware.py`` and ``_cffirmware*.so`` in
``<station cache dir>/firmware/``, where the simulator's ``model: firmware`` finds them.
A plugin of :mod:`station.cli.main` (``register(subparsers)``).
"""

from __future__ import annotations

import argparse
import json


def cmd_firmware_build(args: argparse.Namespace) -> int:
    from drones.firmware_bindings import build_bindings

    record = build_bindings(args.source)
    if args.json:
        print(json.dumps(record))
    else:
        print(f"built cffirmware from {record['source']} in {record['seconds']} s")
        print(f"  into {record['dest']}: {record['files']}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("firmware", help="the Crazyflie firmware in the loop (build bindings)")
    fsub = p.add_subparsers(dest="firmware_command", required=True)
    b = fsub.add_parser("build", help="build the firmware's Python bindings into the cache")
    b.add_argument("--source", required=True, help="crazyflie-firmware checkout or source tarball")
    b.add_argument("--json", action="store_true", help="one JSON object on stdout")
    b.set_defaults(func=cmd_firmware_build)

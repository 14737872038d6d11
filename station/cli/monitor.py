"""``station monitor``: a read-only live table of a running fleet, from any machine.

    station monitor --fleet FLEET.yaml [--connect tcp/HOST:PORT] [--every S] [--duration S]
                    [--user U --password-file FILE]

Connects as a Zenoh client to the fleet's router (the fleet file's ``zenoh.listen``
endpoints, or ``--connect``), never publishes, and redraws a table on a terminal (plain
screens otherwise) until Ctrl-C; see ``station.io.monitor``. Exit status 0 on Ctrl-C or after
``--duration``, 1 when the router cannot be reached, 2 for a bad fleet file.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from pathlib import Path

HELP = "watch a running fleet: modes, errors, battery, link, state age, ticks (read-only)"


def register(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add ``monitor`` to the ``station`` command line."""
    p = subparsers.add_parser("monitor", help=HELP, description=HELP)
    p.add_argument("--fleet", required=True, help="the fleet file the station flies")
    p.add_argument("--connect", action="append", metavar="EP",
                   help="the fleet's router, e.g. tcp/192.168.1.10:7447 (default: the fleet "
                        "file's zenoh.listen endpoints)")  # fmt: skip
    p.add_argument("--every", type=float, default=0.5, metavar="S", help="redraw period (s)")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    p.add_argument("--name", metavar="FLEET", help="watch swarm/FLEET (e.g. <fleet>-replay)")
    p.add_argument(
        "--credentials",
        type=Path,
        metavar="FILE",
        help="credentials file (user:password lines): the monitor.credentials "
        "that station up prints; default: the fleet's credentials_file",
    )
    p.add_argument("--user", help="which user of the file (default: the fleet's first monitor)")
    p.set_defaults(func=cmd_monitor)


def cmd_monitor(args: argparse.Namespace) -> int:
    from station.config import load_fleet
    from station.errors import ConfigError
    from station.io.bus import ZenohBus
    from station.io.monitor import FleetMonitor, client_settings, monitor_security, run_monitor
    from station.topology import plan_workers

    fleet = load_fleet(args.fleet)
    if not args.every > 0:
        raise ConfigError(f"--every must be > 0, got {args.every}")
    security = monitor_security(fleet, args.credentials, args.user)
    settings = client_settings(fleet, args.connect or ())
    stop = threading.Event()
    previous = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, lambda *_: stop.set())
    try:
        with ZenohBus(settings, security) as bus:
            name = args.name or fleet.name
            with FleetMonitor(bus, name, fleet.drone_ids, plan_workers(fleet, None)) as mon:
                run_monitor(mon, sys.stdout, every_s=args.every, stop=stop,
                            duration_s=args.duration)  # fmt: skip
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0

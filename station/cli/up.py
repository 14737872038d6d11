"""``station up``: fly a fleet file's mission over Zenoh, with simulated or real drones.

    station up --fleet configs/fleet.yaml [--duration 30] [--log-dir DIR] [--no-spawn]
               [--shard NAME]
               [--interactive [--operator-timeout S]]
               [--live [HOST:PORT] [--live-services] [--live-tls-cert PEM --live-tls-key PEM]]

``register(subparsers)`` adds the subcommand to ``station.cli.main``, which
maps the errors to exit statuses: 0 every drone landed without a fault, 1 a fault, an
emergency stop, an interrupted run or a failed start (e.g. no state from a drone, the Zenoh
port in use), 2 a bad fleet file (the message names the file and the field).
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from station.io.live import LiveSettings

HELP = "fly the fleet file's mission: Zenoh router, drone workers, 10 Hz loop, MCAP log"

EPILOG = """\
while running, type a command and Enter: start | land | stop [drone]
(stop = motors off). Ctrl-C lands everyone; a second Ctrl-C stops the motors.
Command messages on swarm/<fleet>/@command do the same over Zenoh."""


def _positive(text: str) -> float:
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return value


def _count(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {text}")
    return value


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--fleet", required=True, help="fleet YAML file (see configs/fleet.yaml)")
    p.add_argument("--duration", type=_positive, metavar="S",
                   help="land everyone S seconds after the loop started (take-off, or the "
                        "wait with --wait-start); default: fly the whole mission")  # fmt: skip
    p.add_argument(
        "--log-dir",
        type=Path,
        default=Path("logs"),
        metavar="DIR",
        help="where the MCAP recording and worker logs go (default: logs)",
    )
    p.add_argument(
        "--no-spawn",
        action="store_true",
        help="do not start drone workers: they are started separately",
    )
    p.add_argument(
        "--wait-start",
        action="store_true",
        help="wait for a start command instead of taking off at once",
    )
    p.add_argument("--sim-procs", type=_count, metavar="N",
                   help="simulator processes for the sim drones (default: one per drone up "
                        "to 4; with --no-spawn, 1)")  # fmt: skip
    p.add_argument(
        "--state-timeout",
        type=_positive,
        default=20.0,
        metavar="S",
        help="how long to wait for every drone's first state (default 20 s)",
    )
    p.add_argument("--credentials-dir", type=Path, metavar="DIR",
                   help="write this run's credentials into DIR (new, 0700; removed at the end) "
                        "instead of a fresh temporary directory: for workers and tools started "
                        "by hand")  # fmt: skip
    p.add_argument("--shard", metavar="NAME",
                   help="fly only this shard of a sharded fleet (its drones, its router): "
                        "one per machine; it takes off on a fleet-wide start command. Without "
                        "it a sharded fleet starts one child process per shard here")  # fmt: skip
    # set by station up for its shard children: the run's log stem and credentials
    p.add_argument("--run-stem", help=argparse.SUPPRESS)
    p.add_argument("--run-credentials", type=Path, help=argparse.SUPPRESS)
    p.add_argument("--interactive", action="store_true",
                   help="fly no mission: drones wait until an operator script asks "
                        "(station.client.Fleet; the mission sizes the controller)")  # fmt: skip
    p.add_argument("--operator-timeout", type=_positive, default=5.0, metavar="S",
                   help="--interactive: after the operator script is lost the fleet holds, "
                        "then lands S seconds later (default 5)")  # fmt: skip
    add_live_arguments(p, services=True)
    p.add_argument("--log-level", default="WARNING", help="Python logging level")
    p.set_defaults(func=cmd_up)


def add_live_arguments(p: argparse.ArgumentParser, services: bool) -> None:
    """``--live [HOST:PORT]`` and its TLS options (and ``--live-services`` for ``up``)."""
    p.add_argument("--live", nargs="?", const="127.0.0.1:8765", metavar="HOST:PORT",
                   help="serve the run to Foxglove over WebSocket (default 127.0.0.1:8765; "
                        "port 0: any free port)")  # fmt: skip
    if services:
        p.add_argument("--live-services", action="store_true",
                       help="offer start/land/stop as Foxglove services: whoever "
                            "reaches the port commands the fleet (refused off loopback "
                            "without TLS)")  # fmt: skip
    p.add_argument("--live-tls-cert", type=Path, metavar="PEM", help="serve wss:// with this "
                   "certificate (with --live-tls-key)")  # fmt: skip
    p.add_argument("--live-tls-key", type=Path, metavar="PEM", help="its PKCS#8 private key")


def live_settings(args: argparse.Namespace) -> LiveSettings | None:
    """The ``--live`` options as ``LiveSettings`` (None without ``--live``); ConfigError."""
    from station.errors import ConfigError
    from station.io.live import LiveSettings, parse_host_port

    if args.live is None:
        if args.live_tls_cert or args.live_tls_key or getattr(args, "live_services", False):
            raise ConfigError("--live-services and --live-tls-* need --live")
        return None
    host, port = parse_host_port(args.live)
    try:
        cert = args.live_tls_cert.read_bytes() if args.live_tls_cert else None
        key = args.live_tls_key.read_bytes() if args.live_tls_key else None
    except OSError as exc:
        raise ConfigError(f"--live-tls-*: {exc}") from None
    settings = LiveSettings(host=host, port=port, services=getattr(args, "live_services", False),
                            tls_cert=cert, tls_key=key)  # fmt: skip
    settings.check()
    return settings


ROUTER_HELP = "run this machine's Zenoh router of a fleet (its routers section), until Ctrl-C"


def register(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add ``up`` and ``router`` to the ``station`` command line."""
    p = subparsers.add_parser(
        "up", help=HELP, description=HELP, epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )  # fmt: skip
    add_arguments(p)
    r = subparsers.add_parser("router", help=ROUTER_HELP, description=ROUTER_HELP)
    r.add_argument("--fleet", required=True, help="fleet YAML file with a routers section")
    r.add_argument("--name", required=True, help="which router of the file this machine runs")
    r.add_argument("--run-credentials", type=Path, metavar="DIR",
                   help="a run's credentials directory (same machine); default: the fleet "
                        "file's security.credentials_file")  # fmt: skip
    r.add_argument("--sim-procs", type=_count, metavar="N",
                   help="as given to the shards' station up: the simulator workers it admits "
                        "are named by the same rule")  # fmt: skip
    r.add_argument("--log-level", default="WARNING", help="Python logging level")
    r.set_defaults(func=cmd_router)


def cmd_router(args: argparse.Namespace) -> int:
    """``station router``: serve until SIGINT/SIGTERM; exit 0 (2: bad fleet file)."""
    import signal
    import threading

    from station.config import load_fleet
    from station.io.console import Console
    from station.runtime.shards import run_router

    logging.basicConfig(level=args.log_level, format="%(asctime)s %(name)s %(message)s")
    fleet = load_fleet(args.fleet)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    run_router(fleet, args.name, args.run_credentials, stop, Console(live=False), args.sim_procs)
    return 0


def cmd_up(args: argparse.Namespace) -> int:
    """Load the fleet file and call ``station.runtime.up.up``. ConfigError propagates (exit 2)."""
    from station.config import load_fleet
    from station.runtime.up import UpOptions, up

    logging.basicConfig(level=args.log_level, format="%(asctime)s %(name)s %(message)s")
    fleet = load_fleet(args.fleet)
    sim_procs = args.sim_procs if args.sim_procs is not None else (1 if args.no_spawn else None)
    options = UpOptions(
        duration_s=args.duration,
        log_dir=args.log_dir,
        spawn=not args.no_spawn,
        wait_start=args.wait_start,
        sim_procs=sim_procs,
        state_timeout_s=args.state_timeout,
        stdin=sys.stdin,
        credentials_dir=args.credentials_dir,
        live=live_settings(args),
        shard=args.shard,
        run_stem=args.run_stem,
        run_credentials=args.run_credentials,
        interactive=args.interactive,
        operator_timeout_s=args.operator_timeout,
        settle_heap=True,  # this process is the run's
    )
    if args.shard is not None:
        from station.runtime.shards import check_shard

        check_shard(fleet, args.shard)
    return up(fleet, options)

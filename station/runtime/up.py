"""``station up``: start, fly and stop a fleet, end to end.

    up(fleet, UpOptions(duration_s=30))     # what the CLI calls

1. Builds the mission (``station.mission.planning``) and the tracking controller (explicit
   laws from the cache, synthesized on a miss) before anything starts.
2. Opens the fleet's Zenoh session (a router on loopback by default) and the recording
   (``<log_dir>/<fleet>-<UTC time>.mcap``, written by a child process that finishes the file
   even when the station is killed).
3. Spawns the workers unless ``spawn=False`` (``station.topology`` names them; without
   spawning, the station expects workers under the same names to notice a lost one).
4. Waits until every drone's state has arrived and kept arriving for 0.5 s
   (``runner.STEADY_S``; ``state_timeout_s``, then a clear error that names the missing
   drones and their workers, or those whose states stopped).
   With ``live`` (``station up --live``), the same records also go to a Foxglove WebSocket
   server (``station.io.live``), started before the drones are awaited; references,
   inputs and ticks are echoed on the bus for ``station monitor`` (``runtime.echo``).
5. Runs the loop (``station.runtime.runner``), then stops its children by PID (SIGTERM, then
   SIGKILL after 3 s) and finishes the recording.

Exit status of :func:`up`: 0 when every drone landed without a fault, 1 when a drone faulted,
was stopped or the run was cut short; a bad fleet file raises ``ConfigError`` (exit 2).

Recorded per drone: ``/<drone>/state`` (as received), ``/<drone>/pose``,
``/<drone>/reference``, ``/<drone>/setpoint`` (as sent), ``/<drone>/input``,
``/<drone>/mode`` (on change, with the reason), ``/<drone>/status`` (as received); and
``/station/tick``, ``/station/command``; metadata ``fleet`` (the file's text) and ``laws``
(the law hashes and digests per axis).

With ``interactive`` (``station up --interactive``) no mission is flown: the mission still
sizes the controller (its Vref box), and ``station.runtime.interactive.RequestServer`` flies
what the operator script asks; ``/station/request`` records each request with its answer.
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import IO

from station.config import Fleet
from station.control.tracking import TrackingController
from station.errors import ConfigError, StationError, names
from station.io import recorder as rec
from station.io.bus import BusError, ZenohBus
from station.io.console import Console
from station.io.heap import settle_heap
from station.io.live import LiveSettings, LiveView, SceneSpec, scene_spec, topics_for
from station.io.security import (
    RunCredentials,
    SessionSecurity,
    client_security,
    fleet_credentials,
    join_instructions,
    open_run_credentials,
    remove_run_credentials,
    station_security,
)
from station.mission.planning import MissionPlan, build_controller, build_mission, separation_note
from station.mission.requests import interactive_plan, limits_of
from station.mission.step import StepConfig
from station.runtime.echo import BusEcho
from station.runtime.interactive import RequestServer
from station.runtime.recording import FanOut, RecorderProcess
from station.runtime.runner import StationRunner
from station.runtime.shards import (
    ROUTERS_TIMEOUT_S,
    FleetCommands,
    Launcher,
    ShardBus,
    ShardRole,
    exit_status,
    fleet_workers,
    forward_stdin,
    launcher_zenoh,
    open_when_up,
    shard_fleet,
    shard_plan,
    shard_workers,
    wait_for_routers,
    wait_ready,
)
from station.runtime.summary import RunSummary
from station.runtime.workers import Children
from station.topology import WorkerSpec, plan_workers


@dataclass
class UpOptions:
    """Options of ``station up`` (see ``station.cli.up``)."""

    duration_s: float | None = None
    log_dir: Path = Path("logs")
    spawn: bool = True
    wait_start: bool = False
    sim_procs: int | None = None
    state_timeout_s: float = 20.0
    stdin: IO[str] | None = None
    record: bool = True
    credentials_dir: Path | None = None
    """Where this run's credentials go (a new directory, 0700; default: a fresh temporary
    one). Removed at the end of the run."""
    live: LiveSettings | None = None
    """Serve the run to Foxglove (``station up --live``); None: no live view."""
    shard: str | None = None
    """Fly this shard of a sharded fleet only (``station up --shard``); None: the whole fleet
    (for a sharded fleet: one child process per shard, ``station.runtime.shards``)."""
    run_stem: str | None = None
    """The run's log stem, given by the launcher of a sharded fleet (its shards add
    ``-<shard>``); None: ``<fleet>-<UTC time>``."""
    run_credentials: Path | None = None
    """The run's credentials directory, made by the launcher (kept at the end); None: made
    here and removed at the end."""
    interactive: bool = False
    """Fly what an operator script asks (``station up --interactive``, see
    ``station.runtime.interactive``) instead of the fleet file's mission."""
    operator_timeout_s: float = 5.0
    """Interactive: how long the fleet holds after its operator is lost before it lands (s)."""
    settle_heap: bool = False
    """Freeze the set-up's objects before the wait for the first states, so before the loop
    (``station.io.heap.settle_heap``): set by the ``station up`` command, whose process is the
    run's; not by a caller that goes on after ``up`` returns (a test process would keep its
    objects)."""


def log_stem(fleet_name: str, log_dir: Path, now: datetime | None = None) -> str:
    """``<fleet>-<UTC time>``, made unique in ``log_dir``."""
    stamp = (now or datetime.now(UTC)).strftime("%Y%m%dT%H%M%SZ")
    stem = f"{fleet_name}-{stamp}"
    k = 1
    while (log_dir / f"{stem}.mcap").exists():
        k += 1
        stem = f"{fleet_name}-{stamp}-{k}"
    return stem


def stdin_usable(stream: IO[str] | None) -> bool:
    """Reading a terminal from a background process would stop it (SIGTTIN): don't."""
    if stream is None or stream.closed:
        return False
    try:
        fd = stream.fileno()
    except (OSError, ValueError):
        return True  # not a real file (tests): readable
    if not os.isatty(fd):
        return True
    try:
        return os.tcgetpgrp(fd) == os.getpgrp()
    except OSError:
        return False


def scene_of(fleet: Fleet) -> SceneSpec:
    """The live view's scene for a fleet flown with its own input limits."""
    limits = StepConfig.from_fleet(fleet).limits
    return scene_spec(fleet, limits.tmax_mps2, limits.eps_max_rad)


SWITCH_INTERVAL_S = 0.001
"""The interpreter's thread switch interval in ``station up`` (Python's default: 5 ms). Zenoh's
callbacks (frames, commands) wait for the GIL while the tick computes; at 1 ms they get it
sooner. 1,000 drones, 30 s runs: pose-to-setpoint p99 26-33 ms (4 runs) against 29-39 ms at
5 ms (3 runs), station CPU unchanged."""


def run_station(
    fleet: Fleet, options: UpOptions, console: Console | None = None
) -> tuple[RunSummary, StationRunner]:
    """Start, fly and stop (see the module docstring); the summary and the runner (figures).

    Raises ConfigError for a bad fleet file or mission and StationError (e.g. BusError, a
    state timeout) for a failed start.
    """
    console = console or Console()
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    plan = build_mission(fleet)
    console.line(separation_note(plan))
    controller = build_controller(fleet, plan, console.synthesizing)
    whole = fleet
    shard: ShardRole | None = None
    if options.shard is not None:
        fleet = shard_fleet(whole, options.shard)
        plan = shard_plan(plan, fleet.drone_ids)
        workers = shard_workers(whole, options.shard, options.sim_procs)
        shard = ShardRole(fleet.name, options.shard, round(fleet.controller.ts_s * 1e9))
    else:
        if whole.shards:
            raise StationError("a sharded fleet flies with station up (one process per shard) "
                               "or station up --shard NAME")  # fmt: skip
        workers = plan_workers(fleet, options.sim_procs)
    if options.interactive:  # the mission sizes the controller (its Vref box), nothing more
        if whole.shards:
            raise StationError("--interactive flies one station: a sharded fleet is not supported")
        plan = interactive_plan(plan, fleet.mission.takeoff_height_m)
    fleet_path = os.path.abspath(fleet.source_path) if fleet.source_path else None
    if options.spawn and fleet_path is None:
        raise StationError("spawning workers needs a fleet loaded from a file")
    log_dir = Path(options.log_dir)
    log_dir.mkdir(parents=True, exist_ok=True)
    if options.run_stem is not None:
        stem = options.run_stem + (f"-{options.shard}" if options.shard else "")
    else:
        stem = log_stem(fleet.name + (f"-{options.shard}" if options.shard else ""), log_dir)
    laws = dict(zip("xyz", controller.law_keys, strict=True))
    # the problem hashes name the problems, the digests the laws themselves (replay --check)
    laws.update(
        {f"{a}_digest": law.digest() for a, law in zip("xyz", controller.laws, strict=True)}
    )
    # every worker of the fleet: each router of a sharded fleet admits them all
    worker_map = {w.name: w.drone_ids for w in fleet_workers(whole, options.sim_procs)}
    if options.run_credentials is not None:
        creds = open_run_credentials(options.run_credentials)
    else:
        creds = fleet_credentials(whole, worker_map, options.credentials_dir)
    try:
        return _fly(fleet, options, console, plan, controller, workers, creds, laws, stem,
                    shard, worker_map)  # fmt: skip
    finally:
        if options.run_credentials is None:
            remove_run_credentials(creds)


def open_router(fleet: Fleet, security: SessionSecurity, shard: str | None = None) -> ZenohBus:
    """The station's router session; a listen address in use is most likely another station
    of the fleet (whose liveliness token this one cannot query without its credentials)."""
    try:
        return ZenohBus(fleet.zenoh, security)
    except BusError as exc:
        if "Address already in use" not in str(exc):
            raise
        who = (f"another copy of shard {shard!r} of fleet {fleet.name!r} (one station per "
               "shard" if shard else f"another station of fleet {fleet.name!r} (one station "
               "per fleet")  # fmt: skip
        raise BusError(
            f"cannot listen on {', '.join(fleet.zenoh.listen)}: the address is in use, most "
            f"likely by {who}: stop it first), else by another program; Zenoh said: {exc}"
        ) from None


def _fly(
    fleet: Fleet, options: UpOptions, console: Console, plan: MissionPlan,
    controller: TrackingController, workers: list[WorkerSpec], creds: RunCredentials,
    laws: dict[str, str], stem: str, shard: ShardRole | None,
    worker_map: dict[str, tuple[str, ...]],
) -> tuple[RunSummary, StationRunner]:  # fmt: skip
    """The run itself, on an authenticated router session (see ``run_station``)."""
    log_dir = Path(options.log_dir)
    fleet_path = os.path.abspath(fleet.source_path) if fleet.source_path else ""
    security = station_security(fleet, worker_map, creds, shard.name if shard else None)
    metadata = rec.run_metadata(fleet.source_text or "", laws, fleet.source_path)
    if shard is not None:
        metadata["shard"] = {"name": shard.name, "drones": ",".join(plan.drone_ids),
                             "run": options.run_stem or ""}  # fmt: skip
    # a shard waits for the fleet's start; an interactive station for its operator script
    wait_start = options.wait_start or shard is not None or options.interactive
    with (
        open_router(fleet, security, shard.name if shard else None) as bus,
        Children(log_dir, stem) as children,
    ):
        wait_s = max(fleet.zenoh.connect_timeout_ms / 1e3, ROUTERS_TIMEOUT_S)
        if shard is not None and fleet.zenoh.connect and not wait_for_routers(bus, wait_s):
            raise StationError(
                f"shard {shard.name}: no router of the fleet accepted this one within "
                f"{wait_s:g} s (connect {', '.join(fleet.zenoh.connect)}): is another copy of "
                f"shard {shard.name} running (it holds the same router id: one station per "
                "shard), or is no router up there yet (start those first)?"
            )
        recorder = RecorderProcess(log_dir / f"{stem}.mcap", metadata) if options.record else None
        live: LiveView | None = None
        echo: BusEcho | None = None
        commands: list[StationRunner] = []  # the runner, once it exists (the live services)
        servers: list[RequestServer] = []
        try:
            if options.live is not None:
                live = LiveView(
                    options.live, topics_for(plan.drone_ids), scene=scene_of(fleet),
                    on_command=lambda c, d: commands[0].command(c, d, "foxglove") if commands
                    else None,
                )  # fmt: skip
            echo = BusEcho(bus, fleet.name, plan.drone_ids)  # for station monitor
            runner = StationRunner(
                fleet, plan, controller,
                ShardBus(bus, fleet.name, plan.drone_ids, others=sorted(
                    {d for ids in worker_map.values() for d in ids} - set(plan.drone_ids)))
                if shard else bus,
                recorder=FanOut([s for s in (recorder, live, echo) if s is not None],
                                path=recorder.path if recorder is not None else ""),
                workers=workers, console=console, shard=shard,
            )  # fmt: skip
            commands.append(runner)
            if shard is not None:  # after the copy check of the runner's intake
                shard_token = bus.declare_token(shard.token_key(runner.station_id))
                console.line(f"shard {shard.name} of fleet {fleet.name}: waits for a "
                             "fleet-wide start on swarm/<fleet>/@command")  # fmt: skip
            if options.interactive:
                server = RequestServer(
                    bus, fleet.name, plan.drone_ids,
                    limits_of(fleet, controller.vref_lo, controller.vref_hi, plan.pairs),
                    console, options.operator_timeout_s,
                )  # fmt: skip
                runner.hooks.append(server)
                servers.append(server)
            console.line(
                f"station: fleet {fleet.name}, {plan.n} drones, Zenoh {fleet.zenoh.mode} "
                f"on {', '.join(fleet.zenoh.listen) or '-'}; mission "
                + (
                    f"{plan.reference.duration_s:.1f} s"
                    if not options.interactive
                    else "none (interactive: scripts fly it, see station.client)"
                )  # fmt: skip
                + "; laws "
                + " ".join(f"{a}:{k}" for a, k in laws.items())
            )
            if isinstance(recorder, RecorderProcess):
                console.line(f"recording {recorder.path} (pid {recorder.pid})")
            for line in join_instructions(fleet, creds):
                console.line(line)
            if live is not None:
                services = " with services start/land/stop" if live.services_enabled else ""
                console.line(f"live view on {live.path}{services} (Foxglove: Open connection, "
                             "Foxglove WebSocket)")  # fmt: skip
            if options.spawn:
                for w in workers:
                    proc = children.start(w, fleet_path, creds.files[w.name])
                    console.line(
                        f"spawned {w.name} ({names(w.drone_ids)}) pid {proc.pid}, "
                        f"log {log_dir / f'{stem}-{w.name}.log'}"
                    )
            if options.settle_heap:  # the set-up (mission, laws) is done: no full collection
                # re-scans it mid-flight; before the wait for states, not at take-off (frames
                # were noted up to 85 ms late while it ran, just before the first tick)
                settle_heap()
            runner.wait_for_states(options.state_timeout_s, children if options.spawn else None)
            console.line(
                f"all {plan.n} drones reported; "
                + (
                    "waiting for an operator script (station.client.Fleet.connect)"
                    if options.interactive
                    else "waiting for start"
                    if wait_start
                    else "taking off"
                )  # fmt: skip
            )
            if stdin_usable(options.stdin) and shard is not None:
                # a shard's terminal speaks for the fleet: its commands go to every shard
                forward_stdin(options.stdin, FleetCommands(bus, fleet, watch=False), console)  # type: ignore[arg-type]
            elif stdin_usable(options.stdin):
                runner.read_commands(options.stdin)  # type: ignore[arg-type]
            summary = runner.run(duration_s=options.duration_s, wait_start=wait_start)
            if shard is not None:
                shard_token.undeclare()
            runner.close()
        finally:
            for server in servers:
                server.close()
            if echo is not None:
                echo.close()
            if live is not None:
                live.close()
            if recorder is not None:
                recorder.close()
    return summary, runner


def up(fleet: Fleet, options: UpOptions, console: Console | None = None) -> int:
    """``station up``: fly the fleet file's mission, print the closing summary.

    Returns the exit status (0: every drone landed without a fault, else 1); raises
    ConfigError for a bad fleet file or mission and StationError for a failed start.
    """
    console = console or Console()
    if fleet.shards and options.interactive:
        raise StationError("--interactive flies one station: a sharded fleet is not supported")
    if fleet.shards and options.shard is None:
        return launch_shards(fleet, options, console)
    summary, _ = run_station(fleet, options, console)
    console.line(summary.text())
    return 0 if summary.ok else 1


LAUNCH_READY_EXTRA_S = 60.0
"""On top of ``state_timeout_s``: a shard may load (or synthesize) its laws first."""


def launch_shards(fleet: Fleet, options: UpOptions, console: Console) -> int:
    """``station up`` of a sharded fleet: one ``station up --shard`` child per shard.

    Plans the whole mission and builds its laws first (a bad file fails here, once, and the
    children find the laws cached), makes the run's credentials for every shard, starts the
    children, then as an operator sends the fleet-wide start once every drone's setpoints
    flow (not with ``wait_start``), forwards stdin commands, ``--duration`` (a fleet-wide
    land) and Ctrl-C / SIGTERM (first: land, second: stop, as one station would), and
    returns the combined exit status (0 only when every shard exited 0).
    """
    import signal
    import threading
    import time

    if options.live is not None:
        raise ConfigError(f"{fleet.source_path}: shards: --live serves one station: start each "
                          "shard with station up --shard NAME --live HOST:PORT")  # fmt: skip
    plan = build_mission(fleet)
    console.line(separation_note(plan))
    build_controller(fleet, plan, console.synthesizing)
    log_dir = Path(options.log_dir)
    log_dir.mkdir(parents=True, exist_ok=True)
    stem = log_stem(fleet.name, log_dir)
    workers = {w.name: w.drone_ids for w in fleet_workers(fleet, options.sim_procs)}
    creds = fleet_credentials(fleet, workers, options.credentials_dir)
    extra = ["--state-timeout", f"{options.state_timeout_s:g}"]
    if options.sim_procs is not None:
        extra += ["--sim-procs", str(options.sim_procs)]
    if not options.spawn:
        extra.append("--no-spawn")
    if fleet.security is not None:
        operator = fleet.security.operators[0]
        security = client_security(fleet.security.credentials_file, operator,
                                   fleet.security.tls)  # fmt: skip
    else:
        security = client_security(creds.files["operator"], "operator")
    signals: list[int] = []
    old = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            old[sig] = signal.signal(sig, lambda s, _f: signals.append(s))
    try:
        with Launcher(fleet, log_dir, stem, creds.directory, extra) as launcher:
            launcher.start(console)
            ready_s = options.state_timeout_s + LAUNCH_READY_EXTRA_S
            with open_when_up(launcher, launcher_zenoh(fleet), security, ready_s) as bus:
                cmds = FleetCommands(bus, fleet)
                wait_ready(cmds, launcher, ready_s)
                console.line(f"every shard flies its drones' loop ({len(fleet.drone_ids)} drones)")
                if not options.wait_start:
                    cmds.send("start")
                    console.line("fleet-wide start sent")
                t0 = time.monotonic()
                if stdin_usable(options.stdin):
                    forward_stdin(options.stdin, cmds, console)  # type: ignore[arg-type]
                landed_at_duration = False
                handled = 0
                while launcher.running():
                    while handled < len(signals):
                        handled += 1
                        what = "land" if handled == 1 else "stop"
                        console.line(f"signal: fleet-wide {what}")
                        cmds.send(what)
                        if handled > 1:
                            launcher.signal_all(signal.SIGTERM)
                    if (options.duration_s is not None and not landed_at_duration
                            and time.monotonic() - t0 >= options.duration_s):  # fmt: skip
                        landed_at_duration = True
                        console.line(f"--duration {options.duration_s:g} s: fleet-wide land")
                        cmds.send("land")
                    launcher.wait(0.1)
                cmds.close()
            codes = launcher.exited()
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)
        remove_run_credentials(creds)
    for shard, code in codes.items():
        console.line(f"shard {shard}: exit {code}, log {log_dir / f'{stem}-{shard}.log'}, "
                     f"recording {log_dir / f'{stem}-{shard}.mcap'}")  # fmt: skip
    console.line(f"replay the run: station replay {log_dir / stem}-*.mcap")
    return exit_status(codes)

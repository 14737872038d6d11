"""Shards: several station processes fly one fleet's mission, each owning part of the fleet.

The fleet file's ``shards`` section (``station.config.ShardSettings``) gives each shard its
drones and its Zenoh router session; the routers connect to each other, so a command on
``swarm/<fleet>/@command`` reaches every shard wherever it is published.

One mission, one clock. Every shard plans the *whole* fleet's mission (``build_mission`` on
the fleet file: the same references, slots and separation check as one station would) and
flies its own drones' rows of it. A shard never takes off by itself: it waits for a
fleet-wide ``start`` command, and applies it on the first tick at or after
``ceil((stamp_ns + START_LEAD_S) / period) * period`` of the wall clock, where ``stamp_ns``
is the command's own stamp. Each shard's ticks lie on the wall-clock grid (multiples of the
control period, ``grid_start_ns``), so every shard that received the command starts its
drones' mission clocks on the same tick: as close as the machines' clocks agree (one
machine: exactly; several: NTP/PTP, the same assumption as the stamps' freshness check).
The lead (0.3 s) covers the command's way to every shard; a start arriving after its tick is
applied at once (and said so). ``land`` and ``stop`` are applied at once, as today.

Liveness. A shard's station declares ``shard_alive_key(fleet, shard, id)`` next to its station
token: a second copy of a shard refuses to start while the first holds it (two shards of one
fleet are fine), and a worker of a sharded fleet follows only a station holding its shard's
token. A shard that dies takes its token (and, on one machine, its router) with it: its
workers see their setpoints stop and land their drones (``drones.failsafe``); the other
shards fly on.

``station up --fleet F`` on a sharded fleet runs :func:`launch`: one ``station up --shard``
child per shard (each with its own console log and MCAP log), an operator session that sends
the fleet-wide start once every drone's setpoints are flowing, stdin commands and
``--duration`` as fleet-wide commands, and the children's exit statuses combined.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from station.config import Fleet
from station.errors import ConfigError, MessageError, StationError, names
from station.identity import shard_alive_key
from station.io.bus import Latest
from station.io.console import Console
from station.messages import (
    Command,
    SetpointBatch,
    command_key,
    decode,
    encode,
    new_sender_id,
    setpoint_key,
    state_key,
    status_key,
    worker_setpoints_key,
)
from station.mission.modes import ModeCommand
from station.mission.planning import MissionPlan
from station.topology import WorkerSpec, plan_workers

START_LEAD_S = 0.3
"""A fleet-wide start is applied on the first grid tick this long after its stamp (s)."""
READY_POLL_S = 0.05
"""How often the launcher looks for the shards' first setpoints and its children (s)."""
STOP_TIMEOUT_S = 30.0
"""How long the launcher waits for its shards to land and exit after SIGTERM (s)."""


# --- the parts of a fleet a shard flies -------------------------------------------------------


def check_shard(fleet: Fleet, shard: str) -> None:
    """ConfigError naming the file when ``shard`` is not one of the fleet's shards."""
    source = fleet.source_path or fleet.name
    if not fleet.shards:
        raise ConfigError(f"{source}: shards: the fleet file has no shards (--shard {shard})")
    if shard not in fleet.shards:
        raise ConfigError(
            f"{source}: shards: no shard {shard!r} (the file has {', '.join(fleet.shards)})"
        )


def shard_fleet(fleet: Fleet, shard: str) -> Fleet:
    """The fleet as one shard's station sees it: its drones only, its router session.

    The model is copied, not validated again (the whole file was): ``source_path`` and
    ``source_text`` stay those of the whole fleet file (the workers load the same file).
    """
    check_shard(fleet, shard)
    own = set(fleet.shard_drones(shard))
    return fleet.model_copy(
        update={
            "drones": [d for d in fleet.drones if d.id in own],
            "zenoh": fleet.shard_zenoh(shard),
        }
    )


def shard_plan(plan: MissionPlan, drone_ids: Sequence[str]) -> MissionPlan:
    """The rows of the whole fleet's ``plan`` for ``drone_ids`` (in the plan's order).

    The references, phases and slots are the fleet-wide ones; the pairs and closest approaches
    are left out (the plan check was fleet-wide; in flight a shard watches its own pairs).
    """
    wanted = set(drone_ids)
    idx = [i for i, d in enumerate(plan.drone_ids) if d in wanted]
    ids = tuple(plan.drone_ids[i] for i in idx)
    return MissionPlan(
        drone_ids=ids,
        reference=plan.reference.select(idx).with_drone_ids(ids),
        phases=plan.phases,
        initial_pos_m=plan.initial_pos_m[idx].copy(),
        slots=None if plan.slots is None else plan.slots[idx].copy(),
        transfer_waves=plan.transfer_waves,
    )


def shard_workers(fleet: Fleet, shard: str, sim_procs: int | None = None) -> list[WorkerSpec]:
    """The worker processes of one shard (``topology.plan_workers`` on its drones).

    A simulator is always named ``sim-<first drone id>`` (never the single ``sim``): worker
    names are user names on every router of the fleet, so they are unique fleet-wide.
    """
    specs = plan_workers(shard_fleet(fleet, shard), sim_procs)
    return [
        WorkerSpec(f"sim-{w.drone_ids[0]}", w.kind, w.drone_ids) if w.name == "sim" else w
        for w in specs
    ]


def fleet_workers(fleet: Fleet, sim_procs: int | None = None) -> list[WorkerSpec]:
    """Every worker of a (sharded or not) fleet: what the routers admit."""
    if not fleet.shards:
        return plan_workers(fleet, sim_procs)
    return [w for s in fleet.shards for w in shard_workers(fleet, s, sim_procs)]


# --- the station of one shard -----------------------------------------------------------------


def grid_start_ns(period_ns: int, clock_ns: Callable[[], int], wall_ns: Callable[[], int]) -> int:
    """The next monotonic time at which the wall clock is a multiple of ``period_ns``."""
    mono, wall = clock_ns(), wall_ns()
    return mono + (-wall) % period_ns


@dataclass
class ShardRole:
    """What makes a ``StationRunner`` the station of one shard (see the module docstring)."""

    fleet: str
    name: str
    period_ns: int
    lead_s: float = START_LEAD_S
    held: list[tuple[int, ModeCommand]] = field(default_factory=list)
    """Fleet-wide starts waiting for their tick: (wall time of the tick, command)."""
    start_wall_ns: int | None = None
    """The wall time of the tick the last fleet-wide start was applied on."""

    def intake_options(self) -> dict[str, Any]:
        """The intake's copy check: other stations of this shard, not of the fleet."""
        return {
            "others_key": shard_alive_key(self.fleet, self.name),
            "others_what": f"one station per shard ({self.name})",
        }

    def token_key(self, station_id: str) -> str:
        return shard_alive_key(self.fleet, self.name, station_id)

    def grid_start_ns(
        self, period_ns: int, clock_ns: Callable[[], int], wall_ns: Callable[[], int]
    ) -> int:
        return grid_start_ns(period_ns, clock_ns, wall_ns)

    def start_tick_ns(self, stamp_ns: int) -> int:
        """The wall time of the grid tick a start stamped ``stamp_ns`` is applied on."""
        p = self.period_ns
        return -(-(stamp_ns + round(self.lead_s * 1e9)) // p) * p

    def hold(self, cmd: ModeCommand, msg: Command, console: Console) -> bool:
        """True when ``cmd`` is a start for every drone (from the bus, or this shard's stdin):
        kept for its grid tick."""
        if cmd.command != "start" or cmd.drone is not None or not msg.sender:
            return False
        at = self.start_tick_ns(msg.stamp_ns)
        self.held.append((at, cmd))
        console.line(f"fleet-wide start: take-off on the tick at {_utc(at)} (all shards)")
        return True

    def due(self, wall_ns: int) -> list[ModeCommand]:
        """The held starts whose tick this is (a tick is taken as on the grid within half a
        period: sleep jitter never moves a start to the next tick)."""
        half = self.period_ns // 2
        out = [c for at, c in self.held if wall_ns >= at - half]
        if out:
            self.start_wall_ns = max(at for at, _ in self.held if wall_ns >= at - half)
        self.held = [(at, c) for at, c in self.held if wall_ns < at - half]
        return out


ROUTERS_TIMEOUT_S = 10.0
"""How long a shard's router waits at least (or ``connect_timeout_ms`` if longer) for one of
its ``connect`` routers before the copy check (a loaded machine's TLS handshake can be slow)."""


def wait_for_routers(bus: Any, timeout_s: float = ROUTERS_TIMEOUT_S,
                     sleep: Callable[[float], None] = time.sleep) -> bool:  # fmt: skip
    """Whether the router session ``bus`` is linked to another router within ``timeout_s``.

    A router session connects in the background: the copy check (a liveliness query) asked
    before the first link would hear only this machine. Polls Zenoh's session info.
    """
    session = getattr(bus, "_session", None)
    if session is None:
        return True  # a MemoryBus: nothing to wait for
    deadline = time.monotonic() + timeout_s
    while True:
        if list(session.info.routers_zid()):
            return True
        if time.monotonic() >= deadline:
            return False
        sleep(READY_POLL_S)


class ShardBus:
    """One shard's view of the bus: subscriptions to every drone's state or status are
    declared on its own drones' keys only, so the other shards' states never cross the
    routers to it (nor count as foreign messages). Everything else passes through.
    """

    def __init__(self, bus: Any, fleet: str, drone_ids: Sequence[str],
                 others: Sequence[str] = ()) -> None:  # fmt: skip
        self.bus = bus
        self.fleet = fleet
        self.ids = tuple(drone_ids)
        self.others = frozenset(others)
        """The other shards' drones: a command for one of them is theirs, not a foreign one."""
        self._narrowed = {
            state_key(fleet, "*"): lambda d: state_key(fleet, d),
            status_key(fleet, "*"): lambda d: status_key(fleet, d),
        }

    def __getattr__(self, name: str) -> Any:
        return getattr(self.bus, name)

    def subscribe_latest(self, key_expr: str, accept: Callable[[str, bytes], bool] | None = None
                         ) -> Latest:  # fmt: skip
        key_of = self._narrowed.get(key_expr)
        if key_of is None:
            return self.bus.subscribe_latest(key_expr, accept)
        latest = Latest(accept)  # one store fed by one subscription per own drone
        handles = [self.bus.subscribe(key_of(d), latest._put) for d in self.ids]
        latest._undeclare = _Handles(handles).undeclare
        return latest

    def subscribe(self, key_expr: str, callback: Callable[[str, bytes], None]) -> Any:
        if key_expr == command_key(self.fleet) and self.others:
            return self.bus.subscribe(key_expr, self._own_commands(callback))
        key_of = self._narrowed.get(key_expr)
        if key_of is None:
            return self.bus.subscribe(key_expr, callback)
        return _Handles([self.bus.subscribe(key_of(d), callback) for d in self.ids])

    def _own_commands(self, callback: Callable[[str, bytes], None]) -> Callable[[str, bytes], None]:
        """Commands minus those for another shard's drone (that shard takes them); anything
        else, malformed or for an unknown drone, goes on to be checked and counted."""
        others = self.others

        def on_command(key: str, payload: bytes) -> None:
            try:
                drone = json.loads(payload).get("drone")
            except (ValueError, AttributeError):
                drone = None
            if isinstance(drone, str) and drone in others:
                return
            callback(key, payload)

        return on_command


class _Handles:
    def __init__(self, handles: list[Any]) -> None:
        self.handles = handles

    def undeclare(self) -> None:
        for h in self.handles:
            h.undeclare()
        self.handles = []


def _utc(wall_ns: int) -> str:
    t = time.gmtime(wall_ns // 1_000_000_000)
    return time.strftime("%H:%M:%S", t) + f".{(wall_ns // 1_000_000) % 1000:03d} UTC"


# --- station up on a sharded fleet: one child per shard ---------------------------------------


@dataclass
class ShardChild:
    name: str
    proc: subprocess.Popen[bytes]
    log_path: Path
    log: IO[bytes]


def shard_argv(
    fleet_path: str, shard: str, log_dir: Path, stem: str, credentials_dir: Path | None,
    extra: Sequence[str] = (),
) -> list[str]:  # fmt: skip
    """The command line of one shard's station (``station up --shard``)."""
    argv = [sys.executable, "-m", "station.cli", "up", "--fleet", fleet_path, "--shard", shard,
            "--log-dir", str(log_dir), "--run-stem", stem]  # fmt: skip
    if credentials_dir is not None:
        argv += ["--run-credentials", str(credentials_dir)]
    return [*argv, *extra]


class Launcher:
    """The shards of a fleet as child processes of ``station up`` (one machine).

    Started and stopped by PID, each in its own session (a Ctrl-C in the terminal reaches the
    launcher, which turns it into one fleet-wide command); SIGTERM to a child lands its drones
    (the station's own signal handling). Each child writes ``<stem>-<shard>.log`` (its console) and
    ``<stem>-<shard>.mcap``.
    """

    def __init__(self, fleet: Fleet, log_dir: Path, stem: str, credentials_dir: Path | None,
                 extra: Sequence[str] = ()) -> None:  # fmt: skip
        if fleet.source_path is None or not fleet.shards:
            raise StationError("launching shards needs a sharded fleet loaded from a file")
        self.fleet = fleet
        self.log_dir, self.stem = log_dir, stem
        self.credentials_dir = credentials_dir
        self.extra = list(extra)
        self.children: dict[str, ShardChild] = {}

    def __enter__(self) -> Launcher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def start(self, console: Console) -> None:
        path = os.path.abspath(self.fleet.source_path or "")
        for shard in self.fleet.shards or {}:
            log_path = self.log_dir / f"{self.stem}-{shard}.log"
            log = open(log_path, "wb")  # noqa: SIM115 (closed in stop())
            try:
                proc = subprocess.Popen(
                    shard_argv(path, shard, self.log_dir, self.stem, self.credentials_dir,
                               self.extra),  # fmt: skip
                    stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                    env={**os.environ, "PYTHONUNBUFFERED": "1"},
                    start_new_session=True,  # a terminal's Ctrl-C reaches the launcher only
                )  # fmt: skip
            except BaseException:
                log.close()
                raise
            self.children[shard] = ShardChild(shard, proc, log_path, log)
            drones = self.fleet.shard_drones(shard)
            console.line(f"shard {shard} ({names(drones)}): pid {proc.pid}, log {log_path}")

    def exited(self) -> dict[str, int]:
        return {n: c.proc.returncode for n, c in self.children.items() if c.proc.poll() is not None}

    def running(self) -> list[str]:
        return [n for n, c in self.children.items() if c.proc.poll() is None]

    def signal_all(self, sig: int) -> None:
        for c in self.children.values():
            if c.proc.poll() is None:
                c.proc.send_signal(sig)

    def wait(self, timeout_s: float | None = None) -> dict[str, int]:
        """Wait for every child (at most ``timeout_s``); their exit statuses so far."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        for c in self.children.values():
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            try:
                c.proc.wait(left)
            except subprocess.TimeoutExpired:
                break
        return self.exited()

    def stop(self, timeout_s: float = STOP_TIMEOUT_S) -> None:
        """SIGTERM (land) every child still running, wait, then SIGKILL. Idempotent."""
        self.signal_all(signal.SIGTERM)
        self.wait(timeout_s)
        for c in self.children.values():
            if c.proc.poll() is None:
                c.proc.kill()
                c.proc.wait()
            c.log.close()


class FleetCommands:
    """Fleet-wide commands on ``swarm/<fleet>/@command`` (the launcher's operator session, a
    shard's stdin) and, with ``watch``, whether every drone's setpoints flow."""

    def __init__(self, bus: Any, fleet: Fleet, watch: bool = True) -> None:
        self.bus = bus
        self.fleet = fleet.name
        self.ids = fleet.drone_ids
        self.sender = new_sender_id()
        self._seq = 0
        self._seen: set[str] = set()
        self._lock = threading.Lock()
        self._subs = [
            bus.subscribe(setpoint_key(fleet.name, "*"), self._on_setpoint),
            # a simulator process gets its drones' setpoints as one batch
            bus.subscribe(worker_setpoints_key(fleet.name, "*"), self._on_batch),
        ] if watch else []  # fmt: skip

    def _on_setpoint(self, key: str, payload: bytes) -> None:
        with self._lock:
            self._seen.add(key.split("/")[2])

    def _on_batch(self, key: str, payload: bytes) -> None:
        try:
            drones = decode(SetpointBatch, payload).drones
        except MessageError:
            return
        with self._lock:
            self._seen.update(drones)

    def waiting_for(self) -> list[str]:
        """Drones no shard has sent a setpoint for yet (the shards' loops run once empty)."""
        with self._lock:
            return [d for d in self.ids if d not in self._seen]

    def send(self, command: str, drone: str | None = None) -> None:
        self._seq += 1
        msg = Command(seq=self._seq, stamp_ns=time.time_ns(), command=command,  # type: ignore[arg-type]
                      drone=drone, sender=self.sender)  # fmt: skip
        self.bus.publish(command_key(self.fleet), encode(msg))

    def close(self) -> None:
        while self._subs:
            self._subs.pop().undeclare()


def launcher_zenoh(fleet: Fleet) -> Any:
    """The launcher's client settings: every shard's loopback endpoints (a killed shard's
    router is replaced by the next one's)."""
    from station.config import ZenohSettings, is_loopback_endpoint

    shards = list(fleet.shards or {})
    endpoints = [e for s in shards for e in fleet.shard_zenoh(s).listen if is_loopback_endpoint(e)]
    if not endpoints:
        raise StationError("station up: no shard listens on loopback: start each shard with "
                           "station up --shard NAME on its machine")  # fmt: skip
    base = fleet.shard_zenoh(shards[0])
    return ZenohSettings(mode="client", listen=[], connect=endpoints, lease_ms=base.lease_ms,
                         connect_timeout_ms=min(base.connect_timeout_ms, 1000))  # fmt: skip


def open_when_up(launcher: Launcher, settings: Any, security: Any, timeout_s: float,
                 sleep: Callable[[float], None] = time.sleep) -> Any:  # fmt: skip
    """The launcher's client session, opened once a shard's router listens (the children
    load their laws first). Raises StationError when a shard exits first or on timeout."""
    from station.io.bus import BusError, ZenohBus

    deadline = time.monotonic() + timeout_s
    while True:
        _raise_if_exited(launcher)
        try:
            return ZenohBus(settings, security)
        except BusError:
            if time.monotonic() >= deadline:
                raise
        sleep(READY_POLL_S)


def _raise_if_exited(launcher: Launcher) -> None:
    exited = launcher.exited()
    if exited:
        shard, code = next(iter(exited.items()))
        log = launcher.children[shard].log_path
        raise StationError(f"shard {shard} exited with status {code} before the start; "
                           f"its log {log}:\n{_tail(log)}")  # fmt: skip


def wait_ready(cmds: FleetCommands, launcher: Launcher, timeout_s: float,
               sleep: Callable[[float], None] = time.sleep) -> None:  # fmt: skip
    """Block until every drone's setpoints flow (every shard is in its loop).

    Raises StationError naming the shard that exited first, or the drones still silent.
    """
    deadline = time.monotonic() + timeout_s
    while True:
        _raise_if_exited(launcher)
        missing = cmds.waiting_for()
        if not missing:
            return
        if time.monotonic() >= deadline:
            raise StationError(f"no setpoint after {timeout_s:g} s for {names(missing)}: "
                               "see the shards' logs")  # fmt: skip
        sleep(READY_POLL_S)


def _tail(path: Path, lines: int = 8) -> str:
    try:
        text = path.read_text(errors="replace").strip().splitlines()
    except OSError:
        return ""
    return "\n".join("    " + line for line in text[-lines:])


def exit_status(codes: dict[str, int]) -> int:
    """0 when every shard exited 0; 2 when one had a bad fleet file; else 1."""
    if all(c == 0 for c in codes.values()):
        return 0
    return 2 if any(c == 2 for c in codes.values()) else 1


# --- a machine's router without a shard (station router) --------------------------------------


def run_router(fleet: Fleet, name: str, credentials_dir: Path | None, stop: threading.Event,
               console: Console, sim_procs: int | None = None) -> None:  # fmt: skip
    """Serve ``fleet.routers[name]`` until ``stop``: a router session for the workers of a
    machine without a shard, connected to the other routers as the fleet file says.

    Its credentials: the fleet file's ``security.credentials_file`` (several machines), or a
    run's credentials directory (``credentials_dir``: the one ``station up --credentials-dir``
    made, on the same machine). ``sim_procs``: as given to the shards' ``station up`` (the
    workers it admits are named by the same rule). Raises ConfigError naming the file for an
    unknown router.
    """
    from station.io.bus import ZenohBus
    from station.io.security import (
        fleet_credentials,
        open_run_credentials,
        remove_run_credentials,
        station_security,
    )

    source = fleet.source_path or fleet.name
    if name not in fleet.routers:
        raise ConfigError(f"{source}: routers: no router {name!r} "
                          f"(the file has {', '.join(fleet.routers) or 'none'})")  # fmt: skip
    settings = fleet.routers[name]
    if settings.mode != "router":
        raise ConfigError(f"{source}: routers.{name}.mode: a machine's router is mode router")
    workers = {w.name: w.drone_ids for w in fleet_workers(fleet, sim_procs)}
    if credentials_dir is not None:
        creds, made = open_run_credentials(credentials_dir), False
    elif fleet.security is not None:
        creds, made = fleet_credentials(fleet, workers), True
    else:
        raise ConfigError(f"{source}: security: a router of its own needs the fleet's "
                          "credentials file (security.credentials_file) or a run's "
                          "credentials directory (--run-credentials)")  # fmt: skip
    try:
        security = station_security(fleet, workers, creds, router=name)
        with ZenohBus(settings, security):
            console.line(f"router {name} of fleet {fleet.name}: listening on "
                         f"{', '.join(settings.listen) or '-'}, connecting to "
                         f"{', '.join(settings.connect) or '-'}")  # fmt: skip
            stop.wait()
    finally:
        if made:
            remove_run_credentials(creds)


def forward_stdin(stream: IO[str], cmds: FleetCommands, console: Console) -> threading.Thread:
    """``start | land | stop [drone]`` lines from ``stream`` sent as fleet commands (a daemon
    thread): typed into the launcher or into any shard, they reach every shard."""

    def run() -> None:
        for line in stream:
            words = line.split()
            if not words:
                continue
            if words[0] not in ("start", "land", "stop") or len(words) > 2:
                console.line(f"unknown command {line.strip()!r}: start | land | stop [drone]")
                continue
            try:
                cmds.send(words[0], words[1] if len(words) > 1 else None)
            except (StationError, ValueError) as exc:  # a bad drone id, a closed session
                console.line(f"command {line.strip()!r} not sent: {exc}")

    t = threading.Thread(target=run, name="fleet-commands-stdin", daemon=True)
    t.start()
    return t

"""``station monitor``: a read-only view of a running fleet, from any machine that reaches it.

    with FleetMonitor(bus, "sim4", ["cf1", "cf2"]) as mon:   # a client session of the fleet
        print("\\n".join(mon.table()))

The monitor only subscribes: states and frames, setpoints and batches (mode, thrust), statuses
(link, battery), the station's echo (references, the controller's inputs and ticks,
``station.runtime.echo``: echo frames from ``station up``, per-drone records from ``station
replay --publish``) and the liveliness tokens of the station and the workers. It never
declares a publisher, a token or a queryable: watching cannot disturb the flight. When the
station goes away (its token vanishes, or its ticks stop for ``SILENT_S``), the table says so
and keeps waiting; a station that comes back is shown again.

Per drone: mode and thrust from its newest setpoint; tracking error = |input position -
reference position| of the newest tick that has both (what the station's controller saw);
battery and link from its newest Status; state age = time since its newest State arrived
here (this machine's clock: no clock sync needed); worker = the liveliness of the process
serving it (``station.topology``'s names for the default worker layout).
"""

from __future__ import annotations

import json
import math
import os
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, TextIO

from station import messages
from station.config import Fleet, ZenohSettings
from station.errors import MessageError
from station.io.bus import Bus, Handle
from station.io.security import SessionSecurity, client_security
from station.topology import WorkerSpec

SILENT_S = 1.5
"""A station whose ticks stopped this long is shown as silent."""


@dataclass
class DroneRow:
    mode: str = "-"
    thrust_mps2: float | None = None
    err_m: float | None = None
    battery_v: float | None = None
    link: str = "-"
    state_at: float | None = None  # monotonic time the newest state arrived
    pos_m: tuple[float, float, float] | None = None
    refs: dict[int, Any] = field(default_factory=dict)  # stamp -> reference pos (few kept)
    inputs: dict[int, Any] = field(default_factory=dict)


@dataclass
class StationRow:
    alive: bool | None = None  # None: never seen
    seen_once: bool = False
    tick_at: float | None = None
    seq: int | None = None
    compute_ms: float | None = None
    max_compute_ms: float = 0.0
    overruns: int | None = None
    tick_times: list[float] = field(default_factory=list)


def client_settings(fleet: Fleet, connect: Sequence[str] = ()) -> ZenohSettings:
    """A client of the fleet's router: ``connect`` if given, else the fleet's listen endpoints.

    A router listening on every interface (``0.0.0.0``) is reached on this machine's loopback.
    """
    endpoints = list(connect) or [e.replace("0.0.0.0", "127.0.0.1") for e in fleet.zenoh.listen]
    return ZenohSettings(mode="client", listen=[], connect=endpoints,
                         lease_ms=fleet.zenoh.lease_ms)  # fmt: skip


def monitor_security(
    fleet: Fleet, credentials_file: str | os.PathLike[str] | None, user: str | None
) -> SessionSecurity | None:
    """What ``station monitor`` authenticates with: ``credentials_file`` (the per-run
    ``monitor.credentials`` that ``station up`` prints, or any file of ``user:password``
    lines), else the fleet's own credentials file; user ``user``, else the fleet's first
    monitor. None without either (a router without authentication)."""
    path = credentials_file
    if path is None and fleet.security is not None:
        path = fleet.security.credentials_file
    if path is None:
        return None
    monitors = fleet.security.monitors if fleet.security is not None else ["monitor"]
    tls = fleet.security.tls if fleet.security is not None else None
    return client_security(path, user or (monitors[0] if monitors else "monitor"), tls)


class FleetMonitor:
    """The read-only subscriptions and the table (see the module docstring)."""

    KEEP = 8  # ticks of references and inputs kept per drone to pair them

    def __init__(self, bus: Bus, fleet: str, drone_ids: Sequence[str],
                 workers: Sequence[WorkerSpec] = (),
                 clock: Callable[[], float] = time.monotonic) -> None:  # fmt: skip
        self.fleet = fleet
        self.ids = list(drone_ids)
        self.serves = {w.name: w.drone_ids for w in workers}
        self.clock = clock
        self.rows = {d: DroneRow() for d in self.ids}
        self.station = StationRow()
        self.workers: dict[str, bool] = {}
        self.malformed = 0
        self._lock = threading.Lock()
        p = messages.fleet_prefix(fleet)
        self._handles: list[Handle] = [
            bus.subscribe(messages.state_key(fleet, "*"), self._on_state),
            bus.subscribe(messages.setpoint_key(fleet, "*"), self._on_setpoint),
            bus.subscribe(messages.status_key(fleet, "*"), self._on_status),
            bus.subscribe(messages.worker_states_key(fleet, "*"), self._on_frame),
            bus.subscribe(messages.worker_setpoints_key(fleet, "*"), self._on_batch),
            bus.subscribe(f"{p}/*/reference", self._on_reference),
            bus.subscribe(f"{p}/*/input", self._on_input),
            bus.subscribe(messages.station_record_key(fleet, "tick"), self._on_tick),
            bus.subscribe(messages.echo_frame_key(fleet), self._on_echo),
            bus.watch_liveliness(f"{p}/@alive/*", self._on_alive),
            bus.watch_liveliness(f"{p}/@alive/station/*", self._on_station),
        ]

    def __enter__(self) -> FleetMonitor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        for h in self._handles:
            h.undeclare()
        self._handles = []

    # -- callbacks (Zenoh threads: store and return) -------------------------------------------

    def _row(self, key: str) -> DroneRow | None:
        try:
            return self.rows.get(messages.drone_of_key(key))
        except MessageError:
            return None

    def _decode(self, cls: type[messages.M], payload: bytes) -> messages.M | None:
        try:
            return messages.decode(cls, payload)
        except MessageError:
            with self._lock:
                self.malformed += 1
            return None

    def _on_state(self, key: str, payload: bytes) -> None:
        row, msg = self._row(key), self._decode(messages.State, payload)
        if row is not None and msg is not None:
            with self._lock:
                row.state_at, row.pos_m = self.clock(), msg.pos_m

    def _on_setpoint(self, key: str, payload: bytes) -> None:
        row, msg = self._row(key), self._decode(messages.Setpoint, payload)
        if row is not None and msg is not None:
            with self._lock:
                row.mode, row.thrust_mps2 = msg.mode, msg.thrust_mps2

    def _on_frame(self, key: str, payload: bytes) -> None:
        """A multi-drone worker's StateFrame: the states of all its drones."""
        msg = self._decode(messages.StateFrame, payload)
        if msg is not None:
            pos = msg.rows()[:, :3].tolist()
            with self._lock:
                now = self.clock()
                for d, p in zip(msg.drones, pos, strict=True):
                    row = self.rows.get(d)
                    if row is not None:
                        row.state_at, row.pos_m = now, tuple(p)

    def _on_batch(self, key: str, payload: bytes) -> None:
        """The station's SetpointBatch to a multi-drone worker."""
        msg = self._decode(messages.SetpointBatch, payload)
        if msg is not None:
            thrust = msg.rows()[:, 0].tolist()
            with self._lock:
                for d, mode, t in zip(msg.drones, msg.mode_names(), thrust, strict=True):
                    row = self.rows.get(d)
                    if row is not None:
                        row.mode, row.thrust_mps2 = mode, t

    def _on_status(self, key: str, payload: bytes) -> None:
        row, msg = self._row(key), self._decode(messages.Status, payload)
        if row is not None and msg is not None:
            with self._lock:
                row.link, row.battery_v = msg.link, msg.battery_v

    def _record(self, payload: bytes) -> dict[str, Any] | None:
        try:
            out = json.loads(payload)
        except ValueError:
            out = None
        if not isinstance(out, dict) or not isinstance(out.get("stamp_ns"), int):
            with self._lock:
                self.malformed += 1
            return None
        return out

    def _pair(self, row: DroneRow, table: dict[int, Any], stamp: int, pos: Any) -> None:
        table[stamp] = pos
        if len(table) > self.KEEP:
            del table[min(table)]
        ref, inp = row.refs.get(stamp), row.inputs.get(stamp)
        if ref is not None and inp is not None:
            try:
                row.err_m = math.dist(ref, inp)
            except (TypeError, ValueError):
                pass

    def _on_reference(self, key: str, payload: bytes) -> None:
        row, rec = self._row(key), self._record(payload)
        if row is not None and rec is not None:
            with self._lock:
                self._pair(row, row.refs, rec["stamp_ns"], rec.get("pos_m"))

    def _on_input(self, key: str, payload: bytes) -> None:
        row, rec = self._row(key), self._record(payload)
        if row is not None and rec is not None:
            with self._lock:
                self._pair(row, row.inputs, rec["stamp_ns"], rec.get("pos_m"))

    def _on_echo(self, key: str, payload: bytes) -> None:
        """An echo frame of ``station up``: references and inputs of many drones, one tick."""
        try:
            records = messages.decode_echo_frame(payload)
        except MessageError:
            with self._lock:
                self.malformed += 1
            return
        for topic, body in records:
            parts = topic.split("/")  # the log's topic: /<drone>/<leaf>
            row = self.rows.get(parts[1]) if len(parts) == 3 and not parts[0] else None
            leaf = parts[-1]
            if row is None or leaf not in ("reference", "input"):
                continue  # another shard's drone, or a leaf this monitor does not show
            rec = self._record(body)
            if rec is not None:
                with self._lock:
                    table = row.refs if leaf == "reference" else row.inputs
                    self._pair(row, table, rec["stamp_ns"], rec.get("pos_m"))

    def _on_tick(self, key: str, payload: bytes) -> None:
        rec = self._record(payload)
        if rec is None:
            return
        now = self.clock()
        with self._lock:
            s = self.station
            s.tick_at, s.seq = now, rec.get("seq")
            s.compute_ms, s.overruns = rec.get("compute_ms"), rec.get("overruns_total")
            if isinstance(s.compute_ms, (int, float)):
                s.max_compute_ms = max(s.max_compute_ms, float(s.compute_ms))
            s.tick_times = [t for t in s.tick_times if t > now - 2.0] + [now]

    def _on_alive(self, key: str, alive: bool) -> None:
        with self._lock:
            self.workers[key.rsplit("/", 1)[-1]] = alive

    def _on_station(self, key: str, alive: bool) -> None:
        with self._lock:  # the station's token: @alive/station/<its session id>
            self.station.alive = alive
            self.station.seen_once |= alive

    # -- the table -----------------------------------------------------------------------------

    def station_state(self) -> str:
        """``up``, ``silent`` (token alive, no ticks), ``gone`` (was up), ``not seen``."""
        with self._lock:
            s = self.station
            ticking = s.tick_at is not None and self.clock() - s.tick_at < SILENT_S
            if s.alive:
                return "up" if ticking else "silent"
            if s.alive is None and not ticking:
                return "not seen"
            return "gone" if not ticking else "up"

    def table(self) -> list[str]:
        """The screen: a header, the station's tick figures, one line per drone."""
        now = self.clock()
        state = self.station_state()
        with self._lock:
            s = self.station
            head = f"station monitor: fleet {self.fleet}, {len(self.ids)} drones, " + \
                time.strftime("%H:%M:%S", time.localtime())  # fmt: skip
            if state == "gone":
                line = "station: GONE (its token vanished) - waiting for it to come back"
            elif state == "not seen":
                line = "station: not seen yet - waiting"
            else:
                rate = (len(s.tick_times) - 1) / (s.tick_times[-1] - s.tick_times[0]) \
                    if len(s.tick_times) > 2 else 0.0  # fmt: skip
                line = f"station: {state} | tick {s.seq if s.seq is not None else '-'} | " \
                    f"{rate:.1f} Hz | work {_num(s.compute_ms, '.2f')} ms (max " \
                    f"{s.max_compute_ms:.2f}) | overruns {_num(s.overruns, 'd')}"  # fmt: skip
            rows = [head, line, f"{'drone':<8} {'mode':<9} {'error':>8} {'thrust':>7} "
                    f"{'battery':>8} {'link':<10} {'state age':>9}  worker"]  # fmt: skip
            serving = self._serving()
            for d in self.ids:
                r = self.rows[d]
                err = f"{100 * r.err_m:.1f} cm" if r.err_m is not None else "-"
                age = _age(now - r.state_at) if r.state_at is not None else "-"
                bat = f"{r.battery_v:.2f} V" if r.battery_v is not None else "-"
                w = serving.get(d, "-")
                rows.append(f"{d:<8} {r.mode:<9} {err:>8} {_num(r.thrust_mps2, '.2f'):>7} "
                            f"{bat:>8} {r.link:<10} {age:>9}  {w}")  # fmt: skip
            if self.malformed:
                rows.append(f"malformed messages ignored: {self.malformed}")
        return rows

    def _serving(self) -> dict[str, str]:
        """Per drone, its worker's name and liveliness (for the workers this monitor knows)."""
        out = {}
        for name, alive in self.workers.items():
            for d in self.serves.get(name, ()):
                out[d] = f"{name} {'up' if alive else 'LOST'}"
        return out


def _num(x: Any, fmt: str) -> str:
    return "-" if x is None else format(x, fmt)


def _age(s: float) -> str:
    return f"{1000 * s:.0f} ms" if s < 10 else f"{s:.0f} s"


def run_monitor(
    monitor: FleetMonitor,
    out: TextIO,
    *,
    every_s: float = 0.5,
    live: bool | None = None,
    stop: threading.Event | None = None,
    duration_s: float | None = None,
) -> None:
    """Draw the table every ``every_s`` until ``stop`` is set (or ``duration_s`` passed).

    On a terminal (``live``; default: ``out.isatty()``) the table is redrawn in place; else
    it is printed as plain lines, a blank line between screens.
    """
    live = out.isatty() if live is None else live
    stop = stop or threading.Event()
    end = None if duration_s is None else time.monotonic() + duration_s
    while True:
        lines = monitor.table()
        if live:
            out.write("\x1b[H\x1b[2J" + "\n".join(lines) + "\n")
        else:
            out.write("\n".join(lines) + "\n\n")
        out.flush()
        if end is not None and time.monotonic() >= end:
            return
        if stop.wait(every_s):
            return

"""The station runner: owns time, the bus, the recorder and the drone worker processes.

    up(fleet, UpOptions(duration_s=30))     # what ``station up`` calls

1. Builds the mission (``station.mission.step.build_mission``) and the tracking controller (explicit
   laws from the cache, synthesized on a miss) before anything starts.
2. Opens the fleet's Zenoh session (a router on loopback by default), declares the station's
   liveliness token, subscribes to ``swarm/<fleet>/*/state`` (newest value per key, decoded at
   the tick), ``.../*/status``, the command key and the workers' liveliness tokens.
3. Spawns the workers unless ``spawn=False``: simulated drones in ``python -m drones.simproc``
   processes (by default one per drone for up to four drones, else four processes sharing the
   fleet), one ``python -m drones.radio`` per Crazyradio. Their output goes to log files next
   to the recording. Without spawning, the station expects the workers under the same names
   (``sim`` for a single simulator process serving every sim drone, ``sim-<first id>`` per
   group, ``radio<index>``) to notice a lost worker; other tokens are only reported.
4. Waits until every drone's state has arrived (``state_timeout_s``, then a clear error that
   names the missing drones and their workers).
5. Runs the 10 Hz loop on absolute deadlines (``time.monotonic_ns``, next += period): take
   the newest states, compute every setpoint in one ``control_step``, publish one Setpoint
   per drone, record, show the status. A tick that ends after the next deadline is an
   overrun: counted, recorded in ``/station/tick`` and reported; missed deadlines are
   skipped, never bunched.
6. Stops its children by PID (SIGTERM, then SIGKILL after 3 s) and finishes the recording.

Commands, all as ``station.messages.Command``: ``start``, ``land``, ``stop`` (motors off)
for the fleet or one drone, from Command messages on ``swarm/<fleet>/@command``, from
stdin lines (``start``, ``land``, ``stop``, optionally followed by a drone id) and from
signals: the first Ctrl-C (or SIGTERM) lands everyone, the second stops the motors, a third
leaves at once (the recording is still finished).

End of a run: when every drone is landed or stopped (a few more motors-off setpoints are sent
first). Without ``duration_s`` that is after the whole mission; with it, everyone still
flying is landed ``duration_s`` after the loop started (the run then lasts until they are
down, at most ``LAND_GRACE_S`` more, after which the motors of any drone still up are stopped).
``wait_start`` waits for a start command instead of taking off at once.

Exit status of :func:`up`: 0 when every drone landed without a fault, 1 when a drone faulted,
was stopped or the run was cut short, 2 for a bad fleet file (``ConfigError``).

Recording: ``<log_dir>/<fleet>-<UTC time>.mcap`` (see ``station.io.recorder``), written by a
child process (``RecorderProcess``: the tick only queues its records) that finishes the file
even when the station is killed; per drone
``/<drone>/state`` (as received), ``/<drone>/pose``, ``/<drone>/reference``,
``/<drone>/setpoint`` (as sent), ``/<drone>/mode`` (on change, with the reason),
``/<drone>/status`` (as received); ``/station/tick`` and ``/station/command``; metadata
``fleet`` (the file's text) and ``laws`` (the law hashes per axis).
"""

from __future__ import annotations

import logging
import math
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import IO, Any, Literal

import numpy as np

from station.control.flat import G_MPS2, InputLimits
from station.errors import MessageError, StationError
from station.io import recorder as rec
from station.messages import (
    Command,
    Setpoint,
    State,
    Status,
    command_key,
    decode,
    encode,
    setpoint_key,
    state_key,
    station_alive_key,
    status_key,
    worker_alive_key,
)
from station.mission.modes import MODES, ModeCommand, mode_counts, terminal
from station.mission.step import (
    LoopState,
    MissionPlan,
    RunStats,
    StateBatch,
    StepConfig,
    StepResult,
    build_mission,
    control_step,
)

logger = logging.getLogger(__name__)

LAND_GRACE_S = 20.0
"""After ``duration_s``, how long the landing may take before the motors are stopped."""
LINGER_TICKS = 3
"""Motors-off setpoints sent after every drone is down, before the run ends."""
STOP_TIMEOUT_S = 3.0
STATUS_EVERY_TICKS = 5
MAX_SIM_PROCS = 4


# --- workers ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class WorkerSpec:
    """One worker process: its liveliness name, kind and the drones it serves."""

    name: str
    kind: Literal["sim", "radio"]
    drone_ids: tuple[str, ...]

    def argv(self, fleet_path: str) -> list[str]:
        module = "drones.simproc" if self.kind == "sim" else "drones.radio"
        return [sys.executable, "-m", module, "--fleet", fleet_path,
                "--drones", ",".join(self.drone_ids), "--worker", self.name]  # fmt: skip


def plan_workers(fleet: Any, sim_procs: int | None = None) -> list[WorkerSpec]:
    """The worker processes of a fleet.

    Sim drones are split into ``sim_procs`` contiguous groups (default: one per drone up to
    four, else four); a single group is named ``sim`` (``python -m drones.simproc``'s own
    default), several ``sim-<first id>``. Crazyflies: one worker per Crazyradio, ``radio<k>``.
    """
    from drones.radio import radio_index
    from station.config import CrazyflieDrone, SimDrone

    sims = [d.id for d in fleet.drones if isinstance(d, SimDrone)]
    specs: list[WorkerSpec] = []
    if sims:
        k = (
            min(len(sims), MAX_SIM_PROCS)
            if sim_procs is None
            else max(1, min(sim_procs, len(sims)))
        )
        groups = [list(g) for g in np.array_split(np.array(sims, dtype=object), k)]
        for g in groups:
            name = "sim" if k == 1 else f"sim-{g[0]}"
            specs.append(WorkerSpec(name, "sim", tuple(g)))
    radios: dict[int | None, list[str]] = {}
    for d in fleet.drones:
        if isinstance(d, CrazyflieDrone):
            radios.setdefault(radio_index(d.radio_uri), []).append(d.id)
    for index, ids in radios.items():
        specs.append(WorkerSpec(f"radio{index}" if index is not None else "radio", "radio",
                                tuple(ids)))  # fmt: skip
    return specs


class Children:
    """Worker processes started by the station; a context manager that always stops them."""

    def __init__(self, log_dir: Path, stem: str) -> None:
        self.log_dir, self.stem = log_dir, stem
        self.procs: dict[str, tuple[subprocess.Popen[bytes], WorkerSpec, Path, IO[bytes]]] = {}

    def __enter__(self) -> Children:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def start(self, spec: WorkerSpec, fleet_path: str) -> subprocess.Popen[bytes]:
        log_path = self.log_dir / f"{self.stem}-{spec.name}.log"
        log = open(log_path, "wb")  # noqa: SIM115 (closed in stop()); a file: a pipe could fill
        try:
            proc = subprocess.Popen(
                spec.argv(fleet_path),
                stdin=subprocess.DEVNULL,
                stdout=log,
                stderr=subprocess.STDOUT,
                env={**os.environ, "PYTHONUNBUFFERED": "1"},
            )
        except BaseException:
            log.close()
            raise
        self.procs[spec.name] = (proc, spec, log_path, log)
        return proc

    def exited(self) -> list[tuple[WorkerSpec, int, Path]]:
        """Workers that have exited: (spec, exit status, log file)."""
        out = []
        for proc, spec, path, _ in self.procs.values():
            code = proc.poll()
            if code is not None:
                out.append((spec, code, path))
        return out

    def stop(self, timeout_s: float = STOP_TIMEOUT_S) -> None:
        """SIGTERM every child by PID, wait, SIGKILL those still running. Idempotent."""
        for proc, _, _, _ in self.procs.values():
            if proc.poll() is None:
                proc.terminate()
        deadline = time.monotonic() + timeout_s
        for proc, spec, _, log in self.procs.values():
            try:
                proc.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                logger.warning("worker %s (pid %d) ignored SIGTERM: killed", spec.name, proc.pid)
                proc.kill()
                proc.wait()
            log.close()
        self.procs.clear()


def _tail(path: Path, lines: int = 5) -> str:
    try:
        text = path.read_text(errors="replace").strip().splitlines()
    except OSError:
        return ""
    return "\n".join("    " + line for line in text[-lines:])


# --- console ----------------------------------------------------------------------------------


class Console:
    """Event lines, and on a terminal a live one-line status (rewritten in place)."""

    def __init__(self, out: IO[str] | None = None, live: bool | None = None) -> None:
        self.out = out if out is not None else sys.stdout
        self.live = bool(self.out.isatty()) if live is None else live
        self._status_shown = False

    def line(self, text: str) -> None:
        if self._status_shown:
            self.out.write("\r\x1b[K")
            self._status_shown = False
        self.out.write(text + "\n")
        self.out.flush()

    def status(self, text: str) -> None:
        if not self.live:
            return
        self.out.write("\r" + text + "\x1b[K")
        self.out.flush()
        self._status_shown = True

    def close(self) -> None:
        if self._status_shown:
            self.out.write("\n")
            self.out.flush()
            self._status_shown = False


def _names(ids: Sequence[str], most: int = 6) -> str:
    if len(ids) <= most:
        return ", ".join(ids)
    return ", ".join(ids[:most]) + f" and {len(ids) - most} more"


# --- recording in a child process -------------------------------------------------------------


MAX_PENDING_BATCHES = 50
"""Ticks of records the recording process may fall behind before batches are dropped."""


class RecorderProcess:
    """A ``station.io.recorder.Recorder`` in a child process, fed one batch of records per tick.

    Why: mcap's Python writer costs ~5 us per message and a fleet of 1000 drones writes
    ~4000 messages per tick; in the station's process that work competes with the loop for
    the GIL. Here a tick only queues its batch (``write_batch``: never blocks); a sender
    thread pickles it down a pipe; the child writes it. A child that falls behind by more
    than ``MAX_PENDING_BATCHES`` ticks costs whole batches (counted in ``dropped_batches``,
    logged), never a deadline.

    The child ignores SIGINT and SIGTERM (a Ctrl-C reaches the whole process group: the
    station decides) and finishes the file when the pipe closes: at ``close()``, or when the
    station dies, even by SIGKILL. It is started with "spawn" (a fresh interpreter, ~1 s):
    forking a process that runs Zenoh's threads is not safe.

    Raises StationError if the file cannot be created.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        metadata: dict[str, dict[str, str]],
        *,
        start_timeout_s: float = 60.0,
    ) -> None:
        import multiprocessing

        ctx = multiprocessing.get_context("spawn")
        self.path = os.fspath(path)
        reader, self._conn = ctx.Pipe(duplex=False)
        ack_reader, ack_writer = ctx.Pipe(duplex=False)
        self._proc = ctx.Process(
            target=_recorder_main,
            args=(self.path, metadata, reader, ack_writer),
            name="station-recorder",
        )
        self._proc.start()
        reader.close()  # the child's end: EOF reaches it once this process's end closes
        ack_writer.close()
        try:
            if not ack_reader.poll(start_timeout_s):
                raise StationError(f"the recording process did not start within "
                                   f"{start_timeout_s:g} s")  # fmt: skip
            answer = ack_reader.recv()
        except EOFError:
            answer = f"the recording process exited with status {self._proc.exitcode}"
        except StationError:
            self._proc.kill()
            raise
        finally:
            ack_reader.close()
        if answer != "ok":
            self._conn.close()
            self._proc.join(5.0)
            raise StationError(f"cannot record to {self.path}: {answer}")
        self.dropped_batches = 0
        self.failed = False
        self._queue: queue.Queue[list[Any] | None] = queue.Queue(MAX_PENDING_BATCHES)
        self._sender = threading.Thread(target=self._send, name="recorder-send", daemon=True)
        self._sender.start()
        self._closed = False

    @property
    def pid(self) -> int | None:
        return self._proc.pid

    def __enter__(self) -> RecorderProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def write_batch(self, records: list[Any]) -> None:
        """Queue records ``(topic, payload, log_time_ns, schema, publish_time_ns)``."""
        if self._closed or self.failed:
            return
        try:
            self._queue.put_nowait(records)
        except queue.Full:
            self.dropped_batches += 1
            n = self.dropped_batches
            if n & (n - 1) == 0:
                logger.warning("recording falls behind: %d batch(es) of records dropped", n)

    def _send(self) -> None:
        import pickle

        while True:
            batch = self._queue.get()
            if batch is None:
                return
            try:
                self._conn.send_bytes(pickle.dumps(batch, protocol=pickle.HIGHEST_PROTOCOL))
            except (OSError, ValueError):
                self.failed = True
                logger.error("the recording process is gone (exit status %s): recording "
                             "stopped", self._proc.exitcode)  # fmt: skip
                return

    def close(self, timeout_s: float = 30.0) -> None:
        """Send what is queued, close the pipe, wait for the child to finish the file."""
        if self._closed:
            return
        self._closed = True
        try:  # a dead sender drains nothing: never wait on a full queue
            self._queue.put(None, timeout=timeout_s if self._sender.is_alive() else 0.0)
        except queue.Full:
            logger.error("the recording process fell behind at the end: records lost")
        self._sender.join(timeout_s)
        self._conn.close()
        self._proc.join(timeout_s)
        if self._proc.exitcode is None:
            logger.error("the recording process did not finish %s in %g s: killed",
                         self.path, timeout_s)  # fmt: skip
            self._proc.kill()
            self._proc.join()
        elif self._proc.exitcode != 0:
            logger.error("the recording process exited with status %d", self._proc.exitcode)


def _recorder_main(path: str, metadata: dict[str, dict[str, str]], conn: Any, ack: Any) -> None:
    """The recording process: write every batch received until the pipe closes."""
    import pickle

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    try:
        recorder = rec.Recorder(path, metadata)
    except Exception as exc:  # reported to the station, which refuses to start
        ack.send(f"{type(exc).__name__}: {exc}")
        return
    ack.send("ok")
    ack.close()
    failures = 0
    with recorder:
        while True:
            try:
                data = conn.recv_bytes()
            except (EOFError, OSError):
                break
            for record in pickle.loads(data):
                try:
                    recorder.write(*record)
                except Exception:  # one bad record costs itself, not the rest of the log
                    failures += 1
                    if failures & (failures - 1) == 0:
                        logger.exception("record on %s not written (%d so far)", record[0],
                                         failures)  # fmt: skip


# --- record payloads --------------------------------------------------------------------------
# ``Recorder.write`` of a dict costs json.dumps (~5 us); a fleet of 1000 drones writes two such
# records per drone per tick. These build the same JSON as ``station.io.recorder.pose_record`` /
# ``reference_record`` with one format string (``%r`` of a finite float is its shortest exact
# repr, valid JSON); a non-finite number falls back to the dict (stored as null, logged).

_POSE = (
    '{"timestamp":{"sec":%d,"nsec":%d},"frame_id":"world","pose":{"position":'
    '{"x":%r,"y":%r,"z":%r},"orientation":{"x":0.0,"y":0.0,"z":%r,"w":%r}}}'
)
_REFERENCE = '{"stamp_ns":%d,"pos_m":[%r,%r,%r],"vel_mps":[%r,%r,%r],"acc_mps2":[%r,%r,%r]}'


def pose_json(stamp_ns: int, pos_m: Sequence[float], yaw_rad: float) -> bytes | dict[str, Any]:
    """``station.io.recorder.pose_record`` as JSON bytes (frame "world")."""
    x, y, z = (float(c) for c in pos_m)
    half = 0.5 * float(yaw_rad)
    vals = (x, y, z, math.sin(half), math.cos(half))
    if not all(math.isfinite(v) for v in vals):
        return rec.pose_record(stamp_ns, pos_m, yaw_rad)
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    return (_POSE % (sec, nsec, *vals)).encode()


def reference_json(
    stamp_ns: int, pos_m: Sequence[float], vel_mps: Sequence[float], acc_mps2: Sequence[float]
) -> bytes | dict[str, Any]:
    """``station.io.recorder.reference_record`` as JSON bytes."""
    vals = (*pos_m, *vel_mps, *acc_mps2)
    if not all(math.isfinite(v) for v in vals):
        return rec.reference_record(stamp_ns, pos_m, vel_mps, acc_mps2)
    return (_REFERENCE % (int(stamp_ns), *(float(v) for v in vals))).encode()


# --- the runner -------------------------------------------------------------------------------


@dataclass
class RunSummary:
    """What a run did; ``text()`` is the closing summary ``station up`` prints."""

    fleet: str
    drone_ids: tuple[str, ...]
    duration_s: float
    ticks: int
    overruns: int
    max_tick_ms: float
    mean_tick_ms: float
    rms_err_m: list[float]
    inside_share: list[float]
    final_modes: list[str]
    faults: list[str]
    dropped: dict[str, int]
    log_path: str | None
    interrupted: bool = False
    notes: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return (
            not self.interrupted
            and all(m == "landed" for m in self.final_modes)
            and not any(self.faults)
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "fleet": self.fleet, "duration_s": self.duration_s, "ticks": self.ticks,
            "overruns": self.overruns, "max_tick_ms": self.max_tick_ms,
            "mean_tick_ms": self.mean_tick_ms,
            "drones": {
                d: {"rms_err_cm": None if not np.isfinite(e) else 100.0 * e,
                    "inside_U": None if not np.isfinite(s) else s, "mode": m, "fault": f}
                for d, e, s, m, f in zip(self.drone_ids, self.rms_err_m, self.inside_share,
                                         self.final_modes, self.faults, strict=True)
            },
            "dropped": self.dropped, "log": self.log_path, "ok": self.ok,
        }  # fmt: skip

    def text(self) -> str:
        n = len(self.drone_ids)
        lines = [f"station up: fleet {self.fleet}, {n} drone{'s' if n != 1 else ''}, "
                 f"{self.duration_s:.1f} s, {self.ticks} ticks"]  # fmt: skip
        width = max(5, *(len(d) for d in self.drone_ids))
        lines.append(f"  {'drone':<{width}}  {'mode':<8} {'rms error':>10} {'inside U':>9}  fault")
        shown = list(range(n)) if n <= 20 else list(range(10))
        for i in shown:
            e, s = self.rms_err_m[i], self.inside_share[i]
            es = f"{100 * e:7.2f} cm" if np.isfinite(e) else "         -"
            ss = f"{100 * s:8.1f}%" if np.isfinite(s) else "        -"
            lines.append(f"  {self.drone_ids[i]:<{width}}  {self.final_modes[i]:<8} {es:>10} "
                         f"{ss:>9}  {self.faults[i] or '-'}")  # fmt: skip
        if n > len(shown):
            lines.append(f"  ... {n - len(shown)} more drones")
        if n > 1:
            errs = np.array(self.rms_err_m)
            shares = np.array(self.inside_share)
            fe, fs = errs[np.isfinite(errs)], shares[np.isfinite(shares)]
            lines.append(
                "  fleet: worst rms error "
                + (f"{100 * fe.max():.2f} cm" if fe.size else "-")
                + ", setpoints inside U "
                + (f"{100 * fs.min():.1f}% (worst drone)" if fs.size else "-")
            )
        counts = Counter(self.final_modes)
        lines.append("  final modes: " + ", ".join(f"{m} {c}" for m, c in sorted(counts.items())))
        lines.append(f"  overruns {self.overruns} of {self.ticks} ticks (tick work mean "
                     f"{self.mean_tick_ms:.2f} ms, max {self.max_tick_ms:.2f} ms)")  # fmt: skip
        dropped = ", ".join(f"{k} {v}" for k, v in sorted(self.dropped.items()) if v)
        lines.append(f"  malformed or foreign messages dropped: {dropped or 'none'}")
        for note in self.notes:
            lines.append(f"  {note}")
        lines.append(f"  log {self.log_path or '(not recorded)'}")
        return "\n".join(lines)


class StationRunner:
    """The 10 Hz loop over a bus (see the module docstring).

    Parameters
    ----------
    fleet : the loaded fleet file.
    plan : its mission; controller : the tracking controller for it.
    bus : an open ``station.io.bus`` Bus (ZenohBus, or MemoryBus in tests).
    recorder : a ``RecorderProcess`` (``write_batch``), a ``station.io.recorder.Recorder``
        (``write``) or None.
    workers : the worker processes expected (names map liveliness tokens to drones).
    console : where events and the live status go.
    clock_ns, wall_ns : monotonic clock (deadlines, ages) and wall clock (stamps).
    sleep : waits a number of seconds (tests pass a simulated clock's).
    """

    def __init__(
        self,
        fleet: Any,
        plan: MissionPlan,
        controller: Any,
        bus: Any,
        *,
        recorder: Any = None,
        workers: Sequence[WorkerSpec] = (),
        console: Console | None = None,
        clock_ns: Callable[[], int] = time.monotonic_ns,
        wall_ns: Callable[[], int] = time.time_ns,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self.fleet = fleet
        self.sleep = sleep
        self.name = fleet.name
        self.plan = plan
        self.controller = controller
        self.bus = bus
        self.recorder = recorder
        self.console = console or Console(live=False)
        self.clock_ns, self.wall_ns = clock_ns, wall_ns
        self.config = StepConfig.from_fleet(fleet)
        self.period_ns = round(self.config.ts_s * 1e9)
        ids = plan.drone_ids
        self.ids = ids
        n = self.n = len(ids)
        self.index = {d: i for i, d in enumerate(ids)}
        self._key_index = {state_key(self.name, d): i for i, d in enumerate(ids)}
        self._status_index = {status_key(self.name, d): i for i, d in enumerate(ids)}
        self._setpoint_keys = [setpoint_key(self.name, d) for d in ids]
        self._topics = {
            leaf: [rec.drone_topic(d, leaf) for d in ids] for leaf in rec.DRONE_TOPIC_SCHEMAS
        }
        self._status_topics = [f"/{d}/status" for d in ids]
        self.pos = np.full((n, 3), np.nan)
        self.vel = np.full((n, 3), np.nan)
        self.yaw = np.full(n, np.nan)
        self.recv_ns = np.full(n, -1, dtype=np.int64)
        self.stamp_ns = np.zeros(n, dtype=np.int64)
        self.loop = LoopState.initial(plan)
        self.stats = RunStats(n)
        self.dropped: Counter[str] = Counter()
        self.ticks = 0
        self.overruns = 0
        self.tick_ms: list[float] = []
        # per tick (ms): decode and intake, control_step, publish, record
        self.section_ms: dict[str, list[float]] = {k: [] for k in ("intake", "step", "publish",
                                                                   "record")}  # fmt: skip
        self.publish_ms: list[float] = []  # tick start to the last setpoint published
        self.latency_ms: list[np.ndarray] = []  # per drone: state stamp to setpoint published
        self.notes: list[str] = []
        # workers and liveliness
        self.workers = {w.name: w for w in workers}
        self.alive: dict[str, bool] = {}
        self.lost = np.zeros(n, dtype=bool)
        self.lost_why: dict[int, str] = {}
        self._lost_at_ns: dict[str, int] = {}
        # inputs from other threads
        self._commands: queue.SimpleQueue[tuple[bytes, str]] = queue.SimpleQueue()
        self._status: queue.SimpleQueue[tuple[str, bytes, int]] = queue.SimpleQueue()
        self._alive_q: queue.SimpleQueue[tuple[str, bool, int]] = queue.SimpleQueue()
        self._interrupts = 0
        self._handled_interrupts = 0
        self._cmd_seq = 0
        self._handles: list[Any] = []
        self._batch: list[tuple[str, Any, int, str, int | None]] = []
        self.latest = bus.subscribe_latest(state_key(self.name, "*"), self._valid_state)
        self._handles.append(self.latest)
        self._handles.append(bus.subscribe(command_key(self.name), self._on_command))
        self._handles.append(bus.subscribe(status_key(self.name, "*"), self._on_status))
        self._handles.append(
            bus.watch_liveliness(worker_alive_key(self.name, "*"), self._on_liveliness)
        )
        self._handles.append(bus.declare_token(station_alive_key(self.name)))

    # -- callbacks (Zenoh threads, stdin thread, signal handler): store, never block --------

    def _on_command(self, key: str, payload: bytes) -> None:
        self._commands.put((payload, "zenoh"))

    def _on_status(self, key: str, payload: bytes) -> None:
        self._status.put((key, payload, self.wall_ns()))

    def _on_liveliness(self, key: str, alive: bool) -> None:
        name = key.rsplit("/", 1)[-1]
        if name != "station":  # the station's own token matches @alive/* too
            self._alive_q.put((name, alive, self.clock_ns()))

    def command(self, command: str, drone: str | None = None, source: str = "operator") -> None:
        """Queue a command as if it came over the bus (thread-safe)."""
        self._cmd_seq += 1
        msg = Command(seq=self._cmd_seq, stamp_ns=self.wall_ns(), command=command, drone=drone)  # type: ignore[arg-type]
        self._commands.put((encode(msg), source))

    def interrupt(self) -> None:
        """Ctrl-C: the first lands everyone, the second stops the motors (signal-safe)."""
        self._interrupts += 1

    def read_commands(self, stream: IO[str]) -> threading.Thread:
        """Read ``start | land | stop [drone]`` lines from ``stream`` on a daemon thread."""

        def run() -> None:
            for line in stream:
                words = line.split()
                if not words:
                    continue
                cmd = words[0].lower()
                drone = words[1] if len(words) > 1 else None
                if cmd not in ("start", "land", "stop") or len(words) > 2:
                    self.console.line(
                        f"unknown command {line.strip()!r}: start | land | stop [drone]"
                    )
                    continue
                if drone is not None and drone not in self.index:
                    self.console.line(f"unknown drone {drone!r}: one of {_names(self.ids)}")
                    continue
                self.command(cmd, drone, source="stdin")

        t = threading.Thread(target=run, name="station-stdin", daemon=True)
        t.start()
        return t

    # -- intake ----------------------------------------------------------------------------

    def _drop(self, kind: str, why: str) -> None:
        self.dropped[kind] += 1
        n = self.dropped[kind]
        if n & (n - 1) == 0:  # 1, 2, 4, ...: visible, never a flood
            logger.warning("dropped %d %s message(s) so far; latest: %s", n, kind, why)

    def _valid_state(self, key: str, payload: bytes) -> bool:
        """Subscriber-thread filter: a state the tick would drop never hides a good one."""
        i = self._key_index.get(key)
        if i is None:
            return False
        try:
            return decode(State, payload).drone == self.ids[i]
        except MessageError:
            return False

    def _take_states(self, now_ns: int, wall_ns: int) -> list[tuple[int, bytes, State]]:
        new: list[tuple[int, bytes, State]] = []
        # refused payloads first: they are counted (and fail again), then the good ones
        incoming = list(self.latest.take_rejected().items()) + list(self.latest.take().items())
        for key, payload in incoming:
            i = self._key_index.get(key)
            if i is None:
                self._drop("state", f"state on a key of no drone of the fleet: {key!r}")
                continue
            try:
                msg = decode(State, payload)
            except MessageError as exc:
                self._drop("state", f"{key}: {exc}")
                continue
            if msg.drone != self.ids[i]:
                self._drop("state", f"state of {msg.drone!r} on the key of {self.ids[i]!r}")
                continue
            self.pos[i] = msg.pos_m
            self.vel[i] = msg.vel_mps
            self.yaw[i] = msg.yaw_rad
            self.recv_ns[i] = now_ns
            self.stamp_ns[i] = msg.stamp_ns
            new.append((i, payload, msg))
        return new

    def _rec(
        self, topic: str, payload: Any, log_ns: int, schema: str, pub_ns: int | None = None
    ) -> None:
        """Queue one record for this tick's batch (written by ``_flush_records``)."""
        if self.recorder is not None:
            self._batch.append((topic, payload, log_ns, schema, pub_ns))

    def _flush_records(self) -> None:
        """Hand the records queued since the last flush to the recorder, as one batch."""
        if self.recorder is None or not self._batch:
            return
        batch, self._batch = self._batch, []
        write_batch = getattr(self.recorder, "write_batch", None)
        if write_batch is not None:
            write_batch(batch)
        else:
            for record in batch:
                self.recorder.write(*record)

    def _record_states(self, new: list[tuple[int, bytes, State]], wall_ns: int) -> None:
        if self.recorder is None:
            return
        b = self._batch.append
        topics_s, topics_p = self._topics["state"], self._topics["pose"]
        for i, payload, msg in new:
            b((topics_s[i], payload, wall_ns, "State", msg.stamp_ns))
            b((topics_p[i], pose_json(msg.stamp_ns, msg.pos_m, msg.yaw_rad), wall_ns,
               "foxglove.PoseInFrame", msg.stamp_ns))  # fmt: skip

    def _take_commands(self, wall_ns: int) -> list[ModeCommand]:
        out: list[ModeCommand] = []
        while True:
            try:
                payload, source = self._commands.get_nowait()
            except queue.Empty:
                return out
            try:
                msg = decode(Command, payload)
            except MessageError as exc:
                self._drop("command", str(exc))
                continue
            if msg.drone is not None and msg.drone not in self.index:
                self._drop("command", f"{msg.command} for unknown drone {msg.drone!r}")
                continue
            self._rec("/station/command", payload, wall_ns, "Command", msg.stamp_ns)
            idx = None if msg.drone is None else self.index[msg.drone]
            self.console.line(f"command {msg.command} {msg.drone or 'all'} ({source})")
            out.append(ModeCommand(msg.command, idx, source))

    def _take_status(self) -> None:
        while True:
            try:
                key, payload, wall = self._status.get_nowait()
            except queue.Empty:
                return
            i = self._status_index.get(key)
            try:
                msg = decode(Status, payload)
            except MessageError as exc:
                self._drop("status", f"{key}: {exc}")
                continue
            if i is None or msg.drone != self.ids[i]:
                self._drop("status", f"status of {msg.drone!r} on {key!r}")
                continue
            self._rec(self._status_topics[i], payload, wall, "Status", msg.stamp_ns)

    def _take_liveliness(self) -> None:
        while True:
            try:
                name, alive, t_ns = self._alive_q.get_nowait()
            except queue.Empty:
                return
            was = self.alive.get(name)
            self.alive[name] = alive
            spec = self.workers.get(name)
            if alive:
                if was is not True:
                    self.console.line(f"worker {name} is up" + ("" if spec else " (not expected)"))
                continue
            if was is not True:
                continue
            self._lost_at_ns[name] = t_ns
            if spec is None:
                self.console.line(f"worker {name} is gone (not one of this station's workers)")
                continue
            self.console.line(f"worker {name} lost: its drones {_names(spec.drone_ids)} "
                              "hold, then land")  # fmt: skip
            for d in spec.drone_ids:
                i = self.index[d]
                if not self.lost[i]:
                    self.lost[i] = True
                    self.lost_why[i] = f"worker {name} lost"

    # -- waiting for the drones ---------------------------------------------------------------

    def wait_for_states(self, timeout_s: float, children: Children | None = None) -> None:
        """Block until every drone has sent a state (polling every 50 ms).

        Raises StationError naming the missing drones and their workers on timeout, or when a
        spawned worker exits first.
        """
        deadline = self.clock_ns() + round(timeout_s * 1e9)
        while True:
            now = self.clock_ns()
            wall = self.wall_ns()
            self._record_states(self._take_states(now, wall), wall)
            self._take_liveliness()
            self._take_status()
            missing = [d for i, d in enumerate(self.ids) if self.recv_ns[i] < 0]
            if not missing:
                return
            if children is not None:
                for spec, code, path in children.exited():
                    raise StationError(
                        f"worker {spec.name} ({_names(spec.drone_ids)}) exited with status "
                        f"{code} before its drones reported; its log {path}:\n{_tail(path)}"
                    )
            if now >= deadline:
                by_worker = {d: w.name for w in self.workers.values() for d in w.drone_ids}
                detail = []
                for d in missing[:10]:
                    w = by_worker.get(d)
                    if w is None:
                        detail.append(f"{d} (no worker known)")
                    else:
                        seen = {True: "alive", False: "gone", None: "never seen"}[self.alive.get(w)]
                        detail.append(f"{d} (worker {w}: token {seen})")
                raise StationError(
                    f"no state after {timeout_s:g} s from {len(missing)} of {self.n} drones: "
                    + ", ".join(detail)
                    + f"; is every worker connected to {self.fleet.zenoh.listen}?"
                )
            self._flush_records()
            self.sleep(0.05)

    # -- one tick ----------------------------------------------------------------------------

    def tick(self, now_ns: int, commands: Sequence[ModeCommand] = ()) -> StepResult:
        """One control period at monotonic time ``now_ns``: intake, step, publish, record."""
        wall = self.wall_ns()
        c0 = time.perf_counter()
        self._take_liveliness()
        self._take_status()
        fresh = self._take_states(now_ns, wall)  # decoded now, recorded after the publish
        cmds = list(commands) + self._take_commands(wall)
        age_s = np.where(self.recv_ns >= 0, (now_ns - self.recv_ns) / 1e9, np.inf)
        new = np.zeros(self.n, dtype=bool)
        new[[i for i, _, _ in fresh]] = True
        states = StateBatch(self.pos.copy(), self.vel.copy(), self.yaw.copy(), age_s, new)
        t_s = now_ns / 1e9
        c1 = time.perf_counter()
        r = control_step(
            t_s, states, self.plan, self.loop, self.controller, self.config,
            commands=cmds, worker_lost=self.lost, lost_why=self.lost_why,
        )  # fmt: skip
        c2 = time.perf_counter()
        self.loop = r.state
        self.ticks += 1
        self.stats.add(r)
        self._publish(r, wall)
        c3 = time.perf_counter()
        self._record_states(fresh, wall)
        self._record(r, wall)
        c4 = time.perf_counter()
        self._report(r, t_s)
        for name, ms in zip(self.section_ms, (c1 - c0, c2 - c1, c3 - c2, c4 - c3), strict=True):
            self.section_ms[name].append(ms * 1e3)
        return r

    def _publish(self, r: StepResult, tick_wall_ns: int) -> None:
        seq = self.ticks  # one setpoint per drone per tick: the tick number is each key's seq
        stamp = self.wall_ns()
        thrust, roll, pitch = r.thrust_mps2.tolist(), r.roll_rad.tolist(), r.pitch_rad.tolist()
        yawrate, v = r.yawrate_rad_s.tolist(), r.v_mps2.tolist()
        modes = [MODES[m] for m in r.mode.tolist()]
        payloads = []
        for i, d in enumerate(self.ids):
            payload = encode(
                Setpoint(
                    seq=seq, stamp_ns=stamp, drone=d, thrust_mps2=thrust[i], roll_rad=roll[i],
                    pitch_rad=pitch[i], yawrate_rad_s=yawrate[i], v_mps2=tuple(v[i]),
                    mode=modes[i],  # type: ignore[arg-type]
                )
            )  # fmt: skip
            self.bus.publish(self._setpoint_keys[i], payload)
            payloads.append(payload)
        done = self.wall_ns()
        self.publish_ms.append((done - tick_wall_ns) / 1e6)
        fresh = ~r.stale & (self.recv_ns >= 0)
        if np.any(fresh):
            self.latency_ms.append((done - self.stamp_ns[fresh]) / 1e6)
        self._last_payloads = payloads
        self._stamp = stamp

    def _record(self, r: StepResult, wall: int) -> None:
        if self.recorder is None:
            return
        b = self._batch.append
        stamp = self._stamp
        ref_p, ref_v, ref_a = r.ref_pos_m.tolist(), r.ref_vel_mps.tolist(), r.ref_acc_mps2.tolist()
        t_ref, t_sp = self._topics["reference"], self._topics["setpoint"]
        payloads = self._last_payloads
        for i in range(self.n):
            b((t_ref[i], reference_json(stamp, ref_p[i], ref_v[i], ref_a[i]), wall, "Reference",
               None))  # fmt: skip
            b((t_sp[i], payloads[i], wall, "Setpoint", stamp))
        if "input" in self._topics:  # the controller's exact inputs, for station replay --check
            t_in = self._topics["input"]
            pos, vel, yaw = r.pos_m.tolist(), r.vel_mps.tolist(), r.yaw_rad.tolist()
            dead, st = r.dead_reckoned.tolist(), self.stamp_ns.tolist()
            schema = rec.DRONE_TOPIC_SCHEMAS["input"]
            for i in range(self.n):
                b((t_in[i], {"stamp_ns": stamp, "pos_m": pos[i], "vel_mps": vel[i],
                             "yaw_rad": yaw[i], "dead_reckoned": dead[i],
                             "state_stamp_ns": st[i]}, wall, schema, None))  # fmt: skip
        t_mode = self._topics["mode"]
        for e in r.events:
            b((t_mode[e.drone], rec.mode_record(stamp, e.new_name, e.reason), wall, "Mode", None))

    def _report(self, r: StepResult, t_s: float) -> None:
        groups: dict[tuple[str, str, str], list[str]] = {}
        for e in r.events:
            groups.setdefault((e.old_name, e.new_name, e.reason), []).append(self.ids[e.drone])
        for (old, new, reason), ids in groups.items():
            self.console.line(f"{self._elapsed_s(t_s):7.1f} s  {_names(ids)}: {old} -> {new} "
                              f"({reason})")  # fmt: skip
        for note in r.notices:
            self.console.line(f"{self._elapsed_s(t_s):7.1f} s  {self._named(note)}")
        if self.console.live and self.ticks % STATUS_EVERY_TICKS == 0:
            self.console.status(self.status_line(r, t_s))

    def _named(self, notice: str) -> str:
        # the mode machine speaks of drone indices: name them
        if notice.startswith("drone "):
            head, _, rest = notice.partition(":")
            idx = head.split()[1]
            if idx.isdigit() and int(idx) < self.n:
                return f"{self.ids[int(idx)]}:{rest}"
        return notice

    def _elapsed_s(self, t_s: float) -> float:
        return t_s - self._t0_s if hasattr(self, "_t0_s") else 0.0

    def status_line(self, r: StepResult, t_s: float) -> str:
        counts = {m: c for m, c in mode_counts(r.mode).items() if c}
        err = r.err_m[np.isfinite(r.err_m)]
        worst = f"{100 * err.max():.1f} cm" if err.size else "-"
        dropped = sum(self.dropped.values())
        modes = " ".join(f"{m} {c}" for m, c in counts.items())
        line = f"{self._elapsed_s(t_s):6.1f} s | {modes} | worst error {worst}"
        line += f" | overruns {self.overruns}"
        return line + (f" | dropped {dropped}" if dropped else "")

    # -- the loop ----------------------------------------------------------------------------

    def run(
        self,
        *,
        duration_s: float | None = None,
        wait_start: bool = False,
        handle_signals: bool = True,
        max_ticks: int | None = None,
    ) -> RunSummary:
        """Run until every drone is down (see the module docstring); returns the summary."""
        restore = self._install_signals() if handle_signals else {}
        start_ns = self.clock_ns()
        self._t0_s = start_ns / 1e9
        next_ns = start_ns
        if not wait_start:
            self.command("start", None, "mission")
        if wait_start:
            self.console.line("waiting for a start command (stdin 'start', or a Command message)")
        land_at_ns = None if duration_s is None else start_ns + round(duration_s * 1e9)
        landing_forced = False
        cut_at_ns: int | None = None
        linger = 0
        interrupted = False
        try:
            while True:
                now = self.clock_ns()
                if self._interrupts > self._handled_interrupts:
                    self._handled_interrupts += 1
                    if self._handled_interrupts == 1:
                        self.console.line("Ctrl-C: landing everyone (Ctrl-C again: motors off)")
                        self.command("land", None, "Ctrl-C")
                    else:
                        self.console.line("Ctrl-C again: motors off")
                        self.command("stop", None, "Ctrl-C")
                    interrupted = True
                if land_at_ns is not None and not landing_forced and now >= land_at_ns:
                    landing_forced = True
                    cut_at_ns = now + round(LAND_GRACE_S * 1e9)
                    if not np.all(terminal(self.loop.modes.mode)):
                        self.console.line(f"--duration {duration_s:g} s reached: landing everyone")
                    self.command("land", None, "duration")
                if cut_at_ns is not None and now >= cut_at_ns:
                    cut_at_ns = None
                    self.notes.append(f"landing took over {LAND_GRACE_S:g} s: motors stopped")
                    self.command("stop", None, "landing grace over")
                r = self.tick(now)
                self._flush_records()  # this tick's records; the tick record goes with the next
                next_ns += self.period_ns
                after = self.clock_ns()
                tick_ms = (after - now) / 1e6
                self.tick_ms.append(tick_ms)
                overrun = after > next_ns
                if overrun:
                    self.overruns += 1
                    missed = (after - next_ns) // self.period_ns + 1
                    next_ns += missed * self.period_ns  # skip, never bunch
                if self.recorder is not None:
                    self._rec(
                        rec.TICK_TOPIC,
                        rec.tick_record(
                            self._stamp, self.ticks, tick_ms, overrun, self.overruns, self.n
                        ),  # fmt: skip
                        self._stamp,
                        "Tick",
                    )
                if np.all(terminal(r.mode)):
                    linger += 1
                    if linger > LINGER_TICKS:
                        break
                if max_ticks is not None and self.ticks >= max_ticks:
                    self.notes.append(f"stopped after max_ticks={max_ticks}")
                    interrupted = True
                    break
                delay = next_ns - self.clock_ns()
                if delay > 0:
                    self.sleep(delay / 1e9)
        except KeyboardInterrupt:
            interrupted = True
            self.notes.append("left at once on a third Ctrl-C: drones still up were not landed")
        finally:
            self._flush_records()
            for sig, handler in restore.items():
                signal.signal(sig, handler)
            self.console.close()
        return self.summary(interrupted, (self.clock_ns() - start_ns) / 1e9)

    def _install_signals(self) -> dict[int, Any]:
        if threading.current_thread() is not threading.main_thread():
            return {}

        def on_signal(signum: int, frame: Any) -> None:
            if self._interrupts >= 2:
                raise KeyboardInterrupt
            self.interrupt()

        old: dict[int, Any] = {}
        for sig in (signal.SIGINT, signal.SIGTERM):
            old[sig] = signal.signal(sig, on_signal)
        return old

    def summary(self, interrupted: bool, duration_s: float) -> RunSummary:
        ticks = np.asarray(self.tick_ms) if self.tick_ms else np.zeros(1)
        modes = [MODES[m] for m in self.loop.modes.mode.tolist()]
        notes = list(self.notes)
        if getattr(self.recorder, "dropped_batches", 0):
            notes.append(f"recording fell behind: {self.recorder.dropped_batches} ticks of "
                         "records dropped")  # fmt: skip
        if getattr(self.recorder, "failed", False):
            notes.append("the recording process died: the log ends early")
        faults = list(self.loop.modes.fault)
        return RunSummary(
            fleet=self.name,
            drone_ids=self.ids,
            duration_s=duration_s,
            ticks=self.ticks,
            overruns=self.overruns,
            max_tick_ms=float(ticks.max()),
            mean_tick_ms=float(ticks.mean()),
            rms_err_m=self.stats.rms_err_m.tolist(),
            inside_share=self.stats.inside_share.tolist(),
            final_modes=modes,
            faults=faults,
            dropped=dict(self.dropped),
            log_path=self.recorder.path if self.recorder is not None else None,
            interrupted=interrupted,
            notes=notes,
        )

    def close(self) -> None:
        """Undeclare the subscriptions and the station's token."""
        for h in reversed(self._handles):
            try:
                h.undeclare()
            except StationError:
                pass
        self._handles.clear()


# --- station up -------------------------------------------------------------------------------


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


def build_controller(fleet: Any, plan: MissionPlan, console: Console | None = None) -> Any:
    """The tracking controller of a fleet's mission (explicit laws from the cache)."""
    from station.control.tracking import TrackingController
    from station.errors import InfeasibleError

    c = fleet.controller
    limits = InputLimits(tmax_mps2=c.tmax_g * G_MPS2, eps_max_rad=c.eps_max_rad)

    def synthesizing(problem: Any) -> None:
        if console is not None:
            console.line(f"synthesizing the explicit law of axis {problem.axis} "
                         f"(Np = {problem.horizon}); cached for the next runs")  # fmt: skip

    try:
        return TrackingController.from_reference(
            plan.reference, limits=limits, l1=c.l1, l2=c.l2, horizon=c.horizon,
            p_err_max_m=c.p_err_max_m, v_err_max_mps=c.v_err_max_mps, q=c.q, r=c.r,
            ts_s=c.ts_s, on_synthesize=synthesizing,
        )  # fmt: skip
    except InfeasibleError as exc:
        from station.errors import ConfigError

        raise ConfigError(f"{fleet.source_path or '<fleet>'}: mission.trajectory: {exc}") from None


def log_stem(fleet_name: str, log_dir: Path, now: datetime | None = None) -> str:
    """``<fleet>-<UTC time>``, made unique in ``log_dir``."""
    stamp = (now or datetime.now(UTC)).strftime("%Y%m%dT%H%M%SZ")
    stem = f"{fleet_name}-{stamp}"
    k = 1
    while (log_dir / f"{stem}.mcap").exists():
        k += 1
        stem = f"{fleet_name}-{stamp}-{k}"
    return stem


def _stdin_usable(stream: IO[str] | None) -> bool:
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


def run_station(
    fleet: Any, options: UpOptions, console: Console | None = None
) -> tuple[RunSummary, StationRunner]:
    """Start, fly and stop (see the module docstring); the summary and the runner (figures).

    Raises ConfigError for a bad fleet file or mission and StationError (e.g. BusError, a
    state timeout) for a failed start.
    """
    from station.io.bus import ZenohBus

    console = console or Console()
    plan = build_mission(fleet)
    controller = build_controller(fleet, plan, console)
    workers = plan_workers(fleet, options.sim_procs)
    fleet_path = os.path.abspath(fleet.source_path) if fleet.source_path else None
    if options.spawn and fleet_path is None:
        raise StationError("spawning workers needs a fleet loaded from a file")
    log_dir = Path(options.log_dir)
    log_dir.mkdir(parents=True, exist_ok=True)
    stem = log_stem(fleet.name, log_dir)
    laws = dict(zip("xyz", controller.law_keys, strict=True))
    # the problem hashes name the problems, the digests the laws themselves (replay --check)
    laws.update(
        {f"{a}_digest": law.digest() for a, law in zip("xyz", controller.laws, strict=True)}
    )
    with ZenohBus(fleet.zenoh) as bus, Children(log_dir, stem) as children:
        recorder = (
            RecorderProcess(
                log_dir / f"{stem}.mcap",
                rec.run_metadata(fleet.source_text or "", laws, fleet.source_path),
            )
            if options.record
            else None
        )
        try:
            runner = StationRunner(
                fleet, plan, controller, bus, recorder=recorder, workers=workers, console=console
            )
            console.line(
                f"station: fleet {fleet.name}, {plan.n} drones, Zenoh {fleet.zenoh.mode} "
                f"on {', '.join(fleet.zenoh.listen) or '-'}; mission "
                f"{plan.reference.duration_s:.1f} s; laws "
                + " ".join(f"{a}:{k}" for a, k in laws.items())
            )
            if isinstance(recorder, RecorderProcess):
                console.line(f"recording {recorder.path} (pid {recorder.pid})")
            if options.spawn:
                for w in workers:
                    proc = children.start(w, fleet_path)  # type: ignore[arg-type]
                    console.line(
                        f"spawned {w.name} ({_names(w.drone_ids)}) pid {proc.pid}, "
                        f"log {log_dir / f'{stem}-{w.name}.log'}"
                    )
            runner.wait_for_states(options.state_timeout_s, children if options.spawn else None)
            console.line(
                f"all {plan.n} drones reported; "
                + ("waiting for start" if options.wait_start else "taking off")
            )
            if _stdin_usable(options.stdin):
                runner.read_commands(options.stdin)  # type: ignore[arg-type]
            summary = runner.run(duration_s=options.duration_s, wait_start=options.wait_start)
            runner.close()
        finally:
            if recorder is not None:
                recorder.close()
    return summary, runner


def up(fleet: Any, options: UpOptions, console: Console | None = None) -> int:
    """``station up``: fly the fleet file's mission, print the closing summary.

    Returns the exit status (0: every drone landed without a fault, else 1); raises
    ConfigError for a bad fleet file or mission and StationError for a failed start.
    """
    console = console or Console()
    summary, _ = run_station(fleet, options, console)
    console.line(summary.text())
    return 0 if summary.ok else 1

"""The station's 10 Hz loop: intake -> step -> publish -> record -> report, on deadlines.

``StationRunner`` composes parts that each do one job:

    Intake         (runtime.intake)     states, commands, status, liveliness from the bus
    control_step   (mission.step)       the pure fleet step: modes, references, setpoints
    SetpointSender (here)               one Setpoint per drone on the bus
    TickRecorder   (runtime.recording)  the tick's records, one batch to the recorder
    Deadlines      (io.clock)           absolute deadlines, skip-never-bunch catch-up

One tick at monotonic time ``now``: take what arrived, run one ``control_step``, publish, then
record (publishing comes first: recording never delays a setpoint). A tick that ends after the
next deadline is an overrun: counted, recorded in ``/station/tick`` and reported; missed
deadlines are skipped, never bunched.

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

Phase. The deadlines lie on one grid, but every ``ALIGN_EVERY_TICKS`` ticks the grid may move
(by at most half a state period) so that a tick starts ~0.5 ms after the periodic state
sources' newest frames typically arrive (``StateIntake.phase_shift``, ``PHASE_MARGIN_NS``): a
100 Hz simulator's frames are then taken ~0.5 ms after their arrival instead of 0-10 ms; the
period does not change. A tick whose source's burst is late (one to two source periods after
the typical end of the one before) or still coming waits for it, at most a tenth of the tick
period and never into the time its work needs (``StateIntake.await_due``, ``_wait_limit``):
its states would otherwise be a whole source period older. The wait is not tick work
(``/station/tick``'s ``sections_ms.wait``).

Hooks (``TickHook``, in ``hooks``) run on the loop's thread just before the step (they may
replace the plan and add mode commands to the step: ``station.runtime.interactive``) and
just after it.
"""

from __future__ import annotations

import logging
import signal
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import IO, Any, Protocol

import numpy as np

from station.config import Fleet
from station.errors import StationError, names
from station.io.bus import Bus
from station.io.clock import Deadlines
from station.io.console import Console
from station.messages import (
    MAX_FRAME_DRONES,
    MODES,
    FrameEncoder,
    Setpoint,
    SetpointBatch,
    encode,
    new_sender_id,
    setpoint_key,
    worker_setpoints_key,
)
from station.mission.modes import ModeCommand, airborne, mode_counts, terminal
from station.mission.planning import MissionPlan
from station.mission.step import (
    Controller,
    LoopState,
    RunStats,
    StateBatch,
    StepConfig,
    StepResult,
    control_step,
)
from station.runtime.intake import Fresh, Intake
from station.runtime.recording import RecordSink, SentSetpoints, TickRecorder, separation_status
from station.runtime.shards import ShardRole
from station.runtime.summary import RunSummary
from station.runtime.workers import Children, tail
from station.topology import MOTORS_CUT_AFTER_S, WorkerSpec

logger = logging.getLogger(__name__)

LAND_GRACE_S = 20.0
"""After ``duration_s``, how long the landing may take before the motors are stopped."""
LINGER_TICKS = 3
"""Motors-off setpoints sent after every drone is down, before the run ends."""
STATUS_EVERY_TICKS = 5
"""The live status line is redrawn every this many ticks."""
MAX_TICK_FAILURES = 3
"""Ticks failing in a row after which the loop gives up (the first one lands everyone)."""
ALIGN_EVERY_TICKS = 10
"""Every this many ticks the loop moves its deadline grid (by at most half a state period)
to start just after the periodic state sources' newest frames arrive
(``StateIntake.phase_shift``): fresher states, the same period."""
ARRIVAL_WAIT_DIVISOR = 10
"""A tick waits for a periodic source's late burst at most a tenth of its period after its
deadline (``StateIntake.await_due``; aligned ticks only), and never into the time its work
needs (``StationRunner._wait_limit``)."""
ARRIVAL_WAIT_TICKS = 10
"""The ticks whose work sets how long the next one may wait (``StationRunner._wait_limit``)."""
WAIT_POLL_S = 0.05
"""How often ``wait_for_states`` looks for the first states."""
STEADY_S = 0.5
"""``wait_for_states`` returns once every drone's newest state has stayed fresh (no older
than ``controller.stale_state_s``) for this long: the first state alone says a worker is up,
not that its stream flows (a 1,000-drone simulator's first periods are slow, and a take-off
on them faulted every drone for a stale state 0.3 s later)."""


@dataclass(frozen=True)
class Sent:
    """The setpoints of one tick as published: their payloads for the log
    (``SentSetpoints``), their stamp (ns), when the last was published (wall ns)."""

    payloads: SentSetpoints
    stamp_ns: int
    done_wall_ns: int


class SetpointSender:
    """The setpoints of one tick: one ``SetpointBatch`` per worker that reads batches (on
    ``swarm/<fleet>/@worker/<worker>/setpoints``, at most ``MAX_FRAME_DRONES`` drones each),
    one ``Setpoint`` on ``swarm/<fleet>/<drone>/setpoint`` for every other drone.

    ``routes`` (``StateIntake.routes``) says which worker reads batches for which drones (a
    simulator that sent frames for them, a radio worker of several drones once its token is
    up; never the motion-capture bridge: ``station.topology.reads_batches``). The
    tick number is the ``seq`` of every setpoint and batch (one per drone or chunk per tick).
    """

    def __init__(self, bus: Bus, fleet: str, drone_ids: Sequence[str],
                 wall_ns: Callable[[], int], sender: str) -> None:  # fmt: skip
        self.bus = bus
        self.fleet = fleet
        self.sender_id = sender
        self.ids = tuple(drone_ids)
        self.keys = [setpoint_key(fleet, d) for d in self.ids]
        self.wall_ns = wall_ns
        self._routes: dict[str, dict[str, int]] = {}
        self._batches: list[tuple[str, FrameEncoder, np.ndarray]] = []
        self._single = list(range(len(self.ids)))

    def route(self, routes: dict[str, dict[str, int]]) -> None:
        """Use ``routes`` (worker -> {drone: index}) from now on."""
        if routes is self._routes:
            return
        self._routes = routes
        batches, routed = [], set()
        for worker in sorted(routes):
            ids = sorted(routes[worker], key=routes[worker].__getitem__)
            for k in range(0, len(ids), MAX_FRAME_DRONES):
                chunk = tuple(ids[k : k + MAX_FRAME_DRONES])
                idx = np.array([routes[worker][d] for d in chunk], dtype=np.intp)
                enc = FrameEncoder(SetpointBatch, sender=self.sender_id, worker=worker,
                                   drones=chunk)  # fmt: skip
                batches.append((worker_setpoints_key(self.fleet, worker), enc, idx))
                routed.update(idx.tolist())
        self._batches = batches
        self._single = [i for i in range(len(self.ids)) if i not in routed]

    def send(self, r: StepResult, seq: int) -> Sent:
        stamp = self.wall_ns()
        rows = np.column_stack([r.thrust_mps2, r.roll_rad, r.pitch_rad, r.yawrate_rad_s, r.v_mps2])
        modes = [MODES[m] for m in r.mode.tolist()]
        if self._batches:
            codes = np.asarray(r.mode, dtype=np.uint8) + ord("0")  # one ASCII digit per drone
            for key, enc, idx in self._batches:
                payload = enc.encode(rows[idx], seq=seq, stamp_ns=stamp,
                                     modes=codes[idx].tobytes())  # fmt: skip
                self.bus.publish(key, payload)
        published: dict[int, bytes] = {}
        if self._single:
            values = rows.tolist()
            for i in self._single:
                t, ro, pi, yr, *v = values[i]
                published[i] = encode(
                    Setpoint(
                        seq=seq, stamp_ns=stamp, sender=self.sender_id, drone=self.ids[i],
                        thrust_mps2=t, roll_rad=ro, pitch_rad=pi, yawrate_rad_s=yr,
                        v_mps2=tuple(v), mode=modes[i],
                    )
                )  # fmt: skip
                self.bus.publish(self.keys[i], published[i])
        done = self.wall_ns()
        return Sent(SentSetpoints(seq, stamp, self.sender_id, self.ids, rows, modes, published),
                    stamp, done)  # fmt: skip


class TickHook(Protocol):
    """Something that acts around every step (on the loop's thread, must not block)."""

    def before_step(
        self, runner: StationRunner, t_s: float, states: StateBatch, wall_ns: int
    ) -> list[ModeCommand]: ...

    def after_step(self, runner: StationRunner, r: StepResult, wall_ns: int) -> None: ...


class TickTimes:
    """Per-tick figures of a run (ms), for the summary and the benchmarks."""

    SECTIONS = ("intake", "step", "publish", "record")

    def __init__(self) -> None:
        self.tick_ms: list[float] = []
        """Tick work, start to end (what an overrun is judged on)."""
        self.section_ms: dict[str, list[float]] = {k: [] for k in self.SECTIONS}
        self.publish_ms: list[float] = []
        """Tick start to the last setpoint published."""
        self.latency_ms: list[np.ndarray] = []
        """Per tick, per drone with a fresh state: state stamp to setpoint published."""
        self.wait_ms: list[float] = []
        """Per tick: the wait for a late burst before it (``StateIntake.await_due``)."""
        self.shifts_ms: list[float] = []
        """Each move of the deadline grid onto the states' arrivals (ms, ``ALIGN_EVERY_TICKS``)."""


class StationRunner:
    """The 10 Hz loop over a bus (see the module docstring).

    Parameters
    ----------
    fleet : the loaded fleet file.
    plan : its mission; controller : the tracking controller for it.
    bus : an open bus (``ZenohBus``, or ``MemoryBus`` in tests).
    recorder : where the records go (``RecorderProcess``, a ``Recorder``), or None.
    workers : the worker processes expected (names map liveliness tokens to drones).
    console : where events and the live status go.
    clock_ns, wall_ns : monotonic clock (deadlines, ages) and wall clock (stamps).
    sleep : waits a number of seconds (tests pass a simulated clock's).
    align_ticks : move the tick grid onto the periodic state sources' arrivals
        (``ALIGN_EVERY_TICKS``); off: the grid stays where the loop started.
    """

    def __init__(
        self,
        fleet: Fleet,
        plan: MissionPlan,
        controller: Controller,
        bus: Bus,
        *,
        recorder: RecordSink | None = None,
        workers: Sequence[WorkerSpec] = (),
        console: Console | None = None,
        clock_ns: Callable[[], int] = time.monotonic_ns,
        wall_ns: Callable[[], int] = time.time_ns,
        sleep: Callable[[float], None] = time.sleep,
        shard: ShardRole | None = None,
        align_ticks: bool = True,
    ) -> None:
        self.fleet = fleet
        self.align_ticks = align_ticks
        """Move the tick grid onto the periodic state sources' arrivals (``ALIGN_EVERY_TICKS``)."""
        self.shard = shard
        """A shard of a sharded fleet (``runtime.shards``): its own copy check, the fleet-wide
        start on the shared tick grid; None: the whole fleet."""
        self.name = fleet.name
        self.plan = plan
        self.controller = controller
        self.console = console or Console(live=False)
        self.clock_ns, self.wall_ns, self.sleep = clock_ns, wall_ns, sleep
        self.config = StepConfig.from_fleet(fleet)
        self.period_ns = round(self.config.ts_s * 1e9)
        self.ids = plan.drone_ids
        self.n = len(self.ids)
        self.index = {d: i for i, d in enumerate(self.ids)}
        self.recorder = recorder
        self.records = TickRecorder(recorder, self.ids) if recorder is not None else None
        self.station_id = new_sender_id()
        """This run's session id: carried by every setpoint and command it sends."""
        copies = shard.intake_options() if shard is not None else {}
        self.intake = Intake(bus, self.name, self.ids, workers, self.console,
                             stale_s=self.config.stale_s, station_id=self.station_id,
                             clock_ns=clock_ns, wall_ns=wall_ns, record_states=recorder is not None,
                             state_decimation=fleet.recording.state_decimation,
                             **copies)  # fmt: skip
        self.sender = SetpointSender(bus, self.name, self.ids, wall_ns, self.station_id)
        kind = {d: w.kind for w in workers for d in w.drone_ids}
        self.cut_after_s = np.array([MOTORS_CUT_AFTER_S.get(kind.get(d, ""), np.inf)
                                     for d in self.ids])  # fmt: skip
        """Per drone: station silence after which its worker lands it by itself (s)."""
        self._last_tick_ns: int | None = None
        self.tick_failures = 0
        self._failures_in_row = 0
        self._recording_lost = False
        self.errors: list[str] = []
        """What went wrong in the station itself (a failed tick, lost recording): exit 1."""
        self.loop = LoopState.initial(plan)
        self.stats = RunStats(self.n)
        self.times = TickTimes()
        self.ticks = 0
        self.overruns = 0
        self.notes: list[str] = []
        self._stamp_ns = 0  # stamp of the last tick's setpoints (its tick record's stamp)
        self.t0_s: float | None = None
        """Monotonic time the loop started (s); None before ``run``."""
        self._interrupts = 0
        self._handled_interrupts = 0
        self.hooks: list[TickHook] = []
        """Called around every step (``station.runtime.interactive``: operator requests)."""

    # -- figures other code reads ------------------------------------------------------------

    @property
    def dropped(self) -> dict[str, int]:
        """Malformed or foreign messages dropped, per kind."""
        return dict(self.intake.drops.counts)

    @property
    def tick_ms(self) -> list[float]:
        return self.times.tick_ms

    @property
    def latency_ms(self) -> list[np.ndarray]:
        return self.times.latency_ms

    @property
    def publish_ms(self) -> list[float]:
        return self.times.publish_ms

    @property
    def section_ms(self) -> dict[str, list[float]]:
        return self.times.section_ms

    # -- commands (any thread) -----------------------------------------------------------------

    def command(self, command: str, drone: str | None = None, source: str = "operator") -> None:
        """Queue a command as if it came over the bus (thread-safe)."""
        self.intake.commands.command(command, drone, source)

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
                    self.console.line(f"unknown drone {drone!r}: one of {names(self.ids)}")
                    continue
                self.command(cmd, drone, source="stdin")

        t = threading.Thread(target=run, name="station-stdin", daemon=True)
        t.start()
        return t

    # -- intake --------------------------------------------------------------------------------

    def _take_inputs(self, now_ns: int, wall_ns: int) -> tuple[list[Fresh], list[ModeCommand]]:
        """States, liveliness, status and commands since the last tick (status, commands logged)."""
        self.intake.workers.take()
        if self.recorder is not None and not self._recording_lost:
            problems = self.recorder.problems()
            if problems:  # flying on: a lost log never ends a flight (the exit status says it)
                self._recording_lost = True
                self.console.line(f"RECORDING LOST: {problems[-1]}; the fleet flies on")
        while self.intake.other_stations:
            station, alive = self.intake.other_stations.popleft()
            what = (
                "appeared: its setpoints are ignored by this fleet's workers" if alive else "gone"
            )
            self.console.line(f"another station of fleet {self.name}, {station}, {what}")
            if alive:
                self.notes.append(f"another station ({station}) appeared during the run")
        for i, payload, status, wall in self.intake.status.take():
            if status.link == "lost":
                self.intake.workers.link_lost(i, self.ids[i], status.detail[:80])
            if self.records is not None:
                self.records.add(f"/{self.ids[i]}/status", payload, wall, "Status", status.stamp_ns)
        fresh = self.intake.states.take(now_ns)
        commands = []
        for cmd, payload, msg, source in self.intake.commands.take():
            if self.records is not None:
                self.records.add("/station/command", payload, wall_ns, "Command", msg.stamp_ns)
            self.console.line(f"command {msg.command} {msg.drone or 'all'} ({source})")
            if self.shard is not None and self.shard.hold(cmd, msg, self.console):
                continue  # a fleet-wide start: applied on the tick all shards share
            commands.append(cmd)
        if self.shard is not None:
            commands.extend(self.shard.due(wall_ns))
        return fresh, commands

    def wait_for_states(
        self, timeout_s: float, children: Children | None = None, steady_s: float = STEADY_S
    ) -> None:
        """Block until every drone has sent a state and every drone's newest state has stayed
        fresh for ``steady_s`` (polling every ``WAIT_POLL_S``; see ``STEADY_S``).

        Raises StationError on timeout, naming the drones never heard from and their workers,
        or those whose states do not keep coming; or when a spawned worker exits first.
        """
        deadline = self.clock_ns() + round(timeout_s * 1e9)
        steady_ns = round(steady_s * 1e9)
        steady_since: int | None = None
        while True:
            now, wall = self.clock_ns(), self.wall_ns()
            fresh, _ = self._take_inputs(now, wall)
            if self.records is not None:
                self._record_states(fresh, wall)
            missing = self.intake.states.missing()
            late = [] if missing else self.intake.states.older_than(now, self.config.stale_s)
            if missing or late:
                steady_since = None
            elif steady_since is None:
                steady_since = now
            if steady_since is not None and now - steady_since >= steady_ns:
                return
            if children is not None:
                for spec, code, path in children.exited():
                    raise StationError(
                        f"worker {spec.name} ({names(spec.drone_ids)}) exited with status "
                        f"{code} before its drones reported; its log {path}:\n{tail(path)}"
                    )
            if now >= deadline:
                if missing:
                    detail = [self.intake.workers.describe(d) for d in missing[:10]]
                    raise StationError(
                        f"no state after {timeout_s:g} s from {len(missing)} of {self.n} drones: "
                        + ", ".join(detail)
                        + f"; is every worker connected to {self.fleet.zenoh.listen}?"
                    )
                if late:
                    raise StationError(
                        f"states not steady after {timeout_s:g} s: {len(late)} of {self.n} "
                        f"drones' newest state older than {self.config.stale_s:g} s "
                        f"(controller.stale_state_s): {names(late)}; is their worker "
                        "overloaded?"
                    )
            if self.records is not None:
                self.records.flush()
            self.sleep(WAIT_POLL_S)

    # -- one tick ------------------------------------------------------------------------------

    def tick(self, now_ns: int, commands: Sequence[ModeCommand] = ()) -> StepResult:
        """One control period at monotonic time ``now_ns``: intake, step, publish, record."""
        wall = self.wall_ns()
        c0 = time.perf_counter()
        fresh, received = self._take_inputs(now_ns, wall)  # states recorded after the publish
        received = [*self._after_pause(now_ns), *received]
        states = self.intake.states.batch(now_ns, fresh)
        t_s = now_ns / 1e9
        for hook in self.hooks:  # may replace self.plan; its commands go with this step
            received.extend(hook.before_step(self, t_s, states, wall))
        c1 = time.perf_counter()
        lost = self.intake.workers
        r = control_step(
            t_s, states, self.plan, self.loop, self.controller, self.config,
            commands=[*commands, *received], worker_lost=lost.lost, lost_why=lost.lost_why,
        )  # fmt: skip
        c2 = time.perf_counter()
        self.loop = r.state
        for hook in self.hooks:
            hook.after_step(self, r, wall)
        self.ticks += 1
        self.stats.add(r)
        self.sender.route(self.intake.states.routes)
        sent = self.sender.send(r, seq=self.ticks)
        c3 = time.perf_counter()
        self._measure_latency(r, sent, wall)
        if self.records is not None:
            self._record_states(fresh, wall)
            st = self.intake.states.stamp_ns.tolist()
            self.records.step(r, sent.payloads, sent.stamp_ns, st, wall)
        self._stamp_ns = sent.stamp_ns
        c4 = time.perf_counter()
        self._report(r, t_s)
        for name, s in zip(TickTimes.SECTIONS, (c1 - c0, c2 - c1, c3 - c2, c4 - c3), strict=True):
            self.times.section_ms[name].append(s * 1e3)
        return r

    def _record_states(self, fresh: Sequence[Fresh], wall_ns: int) -> None:
        """Every state and frame received since the last tick; poses of the new states."""
        if self.records is None:
            return
        st = self.intake.states
        self.records.received(st.take_received())
        idx = sorted({i for i, _, _ in fresh}.union(st.frame_fresh.tolist()))
        self.records.poses(idx, st.stamp_ns, st.pos_m, st.yaw_rad, wall_ns)

    def _after_pause(self, now_ns: int) -> list[ModeCommand]:
        """Stop commands for the flying drones whose worker took over during a pause.

        A station that did not tick for longer than ``MOTORS_CUT_AFTER_S`` (0.6 s; the workers
        take over after 0.5 s) finds those drones being landed by their worker
        (drones/failsafe.py), which ignores the station until they are down: they are
        ``stopped`` and stay so (never re-lifted by a hold), whatever their last state says.
        """
        last, self._last_tick_ns = self._last_tick_ns, now_ns
        if last is None:
            return []
        gap_s = (now_ns - last) / 1e9
        cut = np.flatnonzero(airborne(self.loop.modes.mode) & (gap_s > self.cut_after_s))
        if cut.size == 0:
            return []
        ids = [self.ids[i] for i in cut]
        self.console.line(f"the station paused {gap_s:.1f} s: the workers land them; "
                          f"{names(ids)} stopped, not re-lifted")  # fmt: skip
        self.notes.append(f"paused {gap_s:.1f} s: {len(ids)} drone(s) landed by their worker")
        return [ModeCommand("stop", int(i), f"station paused {gap_s:.1f} s") for i in cut]

    def _measure_latency(self, r: StepResult, sent: Sent, tick_wall_ns: int) -> None:
        states = self.intake.states
        self.times.publish_ms.append((sent.done_wall_ns - tick_wall_ns) / 1e6)
        fresh = ~r.stale & (states.recv_ns >= 0)
        if np.any(fresh):
            self.times.latency_ms.append((sent.done_wall_ns - states.stamp_ns[fresh]) / 1e6)

    def _report(self, r: StepResult, t_s: float) -> None:
        groups: dict[tuple[str, str, str], list[str]] = {}
        for e in r.events:
            groups.setdefault((e.old_name, e.new_name, e.reason), []).append(self.ids[e.drone])
        for (old, new, reason), ids in groups.items():
            self.console.line(f"{self._elapsed_s(t_s):7.1f} s  {names(ids)}: {old} -> {new} "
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

    def _wait_limit(self, deadline_ns: int) -> int:
        """Until when a tick due at ``deadline_ns`` may wait for a late burst: a tenth of the
        period after it at most, and never into the time its work needs (twice the longest
        of the last ``ARRIVAL_WAIT_TICKS`` ticks' work before the next deadline)."""
        base = min(deadline_ns, self.clock_ns())  # a first deadline may lie ahead
        work_ns = round(2e6 * max(self.times.tick_ms[-ARRIVAL_WAIT_TICKS:], default=0.0))
        room = min(self.period_ns // ARRIVAL_WAIT_DIVISOR, self.period_ns - work_ns)
        return base + max(0, room)

    def _elapsed_s(self, t_s: float) -> float:
        return t_s - self.t0_s if self.t0_s is not None else 0.0

    def status_line(self, r: StepResult, t_s: float) -> str:
        """The live one-line status: time, modes, worst error, overruns, drops."""
        counts = {m: c for m, c in mode_counts(r.mode).items() if c}
        err = r.err_m[np.isfinite(r.err_m)]
        worst = f"{100 * err.max():.1f} cm" if err.size else "-"
        dropped = self.intake.drops.total()
        modes = " ".join(f"{m} {c}" for m, c in counts.items())
        line = f"{self._elapsed_s(t_s):6.1f} s | {modes} | worst error {worst}"
        line += f" | overruns {self.overruns}" + separation_status(r, self.ids)
        if self._recording_lost:
            line += " | RECORDING LOST"
        return line + (f" | dropped {dropped}" if dropped else "")

    # -- the loop ------------------------------------------------------------------------------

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
        deadlines = Deadlines(
            self.period_ns, clock_ns=self.clock_ns, sleep=self.sleep,
            start_ns=self.shard.grid_start_ns(self.period_ns, self.clock_ns, self.wall_ns)
            if self.shard is not None else None,
        )  # fmt: skip
        start_ns = deadlines.start_ns
        self.t0_s = start_ns / 1e9
        if wait_start:
            self.console.line("waiting for a start command (stdin 'start', or a Command message)")
        else:
            self.command("start", None, "mission")
        ending = _Ending(self, duration_s, start_ns)
        interrupted = False
        try:
            while True:
                wait_ms = 0.0
                if self.align_ticks:  # a late burst of a periodic source: a moment's wait
                    limit = self._wait_limit(deadlines.next_ns)
                    waited = self.intake.states.await_due(self.period_ns, limit, self.sleep)
                    wait_ms = waited / 1e6
                now = self.clock_ns()
                interrupted |= self._handle_interrupts()
                ending.before_tick(now)
                try:
                    r = self.tick(now)
                    self._failures_in_row = 0
                except Exception as exc:  # the loop must outlive a bug: land, then give up
                    if not self._tick_failed(exc):
                        break
                    deadlines.advance()
                    deadlines.sleep()
                    continue
                if self.records is not None:
                    self.records.flush()  # this tick's records; its tick record goes with the next
                missed = deadlines.advance()
                tick_ms = (self.clock_ns() - now) / 1e6
                if self.align_ticks and self.ticks % ALIGN_EVERY_TICKS == 1:
                    shift = self.intake.states.phase_shift(deadlines.next_ns, self.period_ns)
                    if shift:
                        deadlines.shift(shift)
                        self.times.shifts_ms.append(shift / 1e6)
                self.times.tick_ms.append(tick_ms)
                self.times.wait_ms.append(wait_ms)
                self.overruns += missed > 0
                if self.records is not None:
                    sections = {k: v[-1] for k, v in self.times.section_ms.items() if v}
                    sections["wait"] = wait_ms
                    self.records.tick(self._stamp_ns, self.ticks, tick_ms, missed > 0,
                                      self.overruns, self.n, sections)  # fmt: skip
                if ending.done(r):
                    break
                if max_ticks is not None and self.ticks >= max_ticks:
                    self.notes.append(f"stopped after max_ticks={max_ticks}")
                    interrupted = True
                    break
                deadlines.sleep()
        except KeyboardInterrupt:
            interrupted = True
            self.notes.append("left at once on a third Ctrl-C: drones still up were not landed")
        finally:
            if self.records is not None:
                self.records.flush()
            for sig, handler in restore.items():
                signal.signal(sig, handler)
            self.console.close()
        return self.summary(interrupted, (self.clock_ns() - start_ns) / 1e9)

    def _tick_failed(self, exc: Exception) -> bool:
        """A tick raised: log it, land everyone; False once it failed ``MAX_TICK_FAILURES``
        times in a row (the loop ends; the workers' failsafes take over)."""
        self.tick_failures += 1
        self._failures_in_row += 1
        logger.exception("tick %d failed", self.ticks + 1)
        self.console.line(f"tick failed ({type(exc).__name__}: {exc}): landing everyone")
        if self._failures_in_row == 1:
            self.errors.append(f"a tick failed: {type(exc).__name__}: {exc}")
            self.command("land", None, "tick failure")
        if self._failures_in_row < MAX_TICK_FAILURES:
            return True
        self.errors.append(
            f"{MAX_TICK_FAILURES} ticks failed in a row: loop stopped, the drones still up are "
            "left to their workers' failsafe (stop after station silence)"
        )
        return False

    def _handle_interrupts(self) -> bool:
        """Turn pending Ctrl-Cs into commands; True when there was one."""
        if self._interrupts <= self._handled_interrupts:
            return False
        self._handled_interrupts += 1
        if self._handled_interrupts == 1:
            self.console.line("Ctrl-C: landing everyone (Ctrl-C again: motors off)")
            self.command("land", None, "Ctrl-C")
        else:
            self.console.line("Ctrl-C again: motors off")
            self.command("stop", None, "Ctrl-C")
        return True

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
        """The run's summary so far."""
        ticks = np.asarray(self.times.tick_ms) if self.times.tick_ms else np.zeros(1)
        notes = list(self.notes)
        errors = list(self.errors)
        if self.recorder is not None:
            errors.extend(self.recorder.problems())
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
            final_modes=[MODES[m] for m in self.loop.modes.mode.tolist()],
            faults=list(self.loop.modes.fault),
            dropped=self.dropped,
            log_path=self.recorder.path if self.recorder is not None else None,
            interrupted=interrupted,
            notes=notes,
            errors=errors,
            hover_thrust=self._hover_thrust(),
        )

    def _hover_thrust(self) -> list[float]:
        """Per drone, the estimated hover thrust over its thrust model's (NaN: none yet);
        empty when the fleet file turns the estimate off."""
        if self.config.observer is None:
            return []
        *_, samples, theta = self.loop.dist()
        return np.where(samples > 0, 1.0 / (1.0 + theta), np.nan).tolist()

    def close(self) -> None:
        """Undeclare the subscriptions and the station's token."""
        self.intake.close()


class _Ending:
    """When a run ends: the ``--duration`` landing, the landing grace, the final linger."""

    def __init__(self, runner: StationRunner, duration_s: float | None, start_ns: int) -> None:
        self.runner = runner
        self.duration_s = duration_s
        self.land_at_ns = None if duration_s is None else start_ns + round(duration_s * 1e9)
        self.cut_at_ns: int | None = None
        self.landing_forced = False
        self.linger = 0

    def before_tick(self, now: int) -> None:
        r = self.runner
        if self.land_at_ns is not None and not self.landing_forced and now >= self.land_at_ns:
            self.landing_forced = True
            self.cut_at_ns = now + round(LAND_GRACE_S * 1e9)
            if not np.all(terminal(r.loop.modes.mode)):
                r.console.line(f"--duration {self.duration_s:g} s reached: landing everyone")
            r.command("land", None, "duration")
        if self.cut_at_ns is not None and now >= self.cut_at_ns:
            self.cut_at_ns = None
            r.notes.append(f"landing took over {LAND_GRACE_S:g} s: motors stopped")
            r.command("stop", None, "landing grace over")

    def done(self, result: StepResult) -> bool:
        """True once every drone has been down for ``LINGER_TICKS`` ticks."""
        if np.all(terminal(result.mode)):
            self.linger += 1
        return self.linger > LINGER_TICKS

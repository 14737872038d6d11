"""What reaches the station between two ticks: drone states, commands, status, liveliness.

Bus callbacks run on Zenoh's threads: they only store (newest state per key, queues for the
rest) and never block. The tick takes everything at once (``take_*``), validates it and counts
what it drops (``Drops``): a malformed or foreign message costs itself, never the tick.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Collection, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from station.errors import MessageError, StationError, names
from station.identity import SeqGuard, freshness
from station.io.bus import Bus, Handle, Latest
from station.io.clock import PHASE_RESET_NS, ArrivalPhase, phase_shift_ns
from station.io.console import Console
from station.messages import (
    Command,
    State,
    StateFrame,
    Status,
    command_key,
    decode,
    encode,
    state_key,
    station_alive_key,
    status_key,
    worker_alive_key,
    worker_of_key,
    worker_states_key,
)
from station.mission.modes import ModeCommand
from station.mission.step import StateBatch
from station.topology import WorkerSpec, reads_batches

logger = logging.getLogger(__name__)

Array = npt.NDArray[np.float64]

Fresh = tuple[int, bytes, State]
"""A state that arrived since the last take: (drone index, payload as received, message)."""

Received = tuple[str, bytes, int, int]
"""A message to record as received: (key, payload, wall time received, sender's stamp)."""

MAX_RECORD_BACKLOG = 200_000
"""States and frames held for the log between two ticks at most (the oldest are dropped,
counted as ``record`` drops): 20 ticks of 1000 drones at 100 Hz."""


class Drops:
    """Messages dropped, per kind and per (kind, sender); logged at 1, 2, 4, 8, ... so that a
    flood never floods the log. Thread-safe (bus callbacks count overflows too)."""

    def __init__(self) -> None:
        self.counts: Counter[str] = Counter()
        self.by_sender: Counter[tuple[str, str]] = Counter()
        self._lock = threading.Lock()

    def add(self, kind: str, why: str, sender: str = "") -> None:
        with self._lock:
            self.counts[kind] += 1
            self.by_sender[(kind, sender)] += 1
            n = self.counts[kind]
        if n & (n - 1) == 0:
            logger.warning("dropped %d %s message(s) so far; latest: %s", n, kind, why)

    def total(self) -> int:
        return sum(self.counts.values())


class Inbox:
    """A bounded queue filled by bus callbacks: when full, the oldest entry is dropped, counted.

    What a flood of one key can cost the tick is bounded by ``maxlen`` (and what it costs
    memory); the callback only appends, never blocks.
    """

    def __init__(self, kind: str, maxlen: int, drops: Drops) -> None:
        self.kind, self.drops = kind, drops
        self._items: deque[tuple[str, bytes, int]] = deque()
        self.maxlen = maxlen
        self._lock = threading.Lock()

    def put(self, key: str, payload: bytes, t_ns: int) -> None:
        with self._lock:
            self._items.append((key, payload, t_ns))
            full = len(self._items) > self.maxlen
            if full:
                old_key = self._items.popleft()[0]
        if full:
            self.drops.add(self.kind, f"queue full ({self.maxlen}): oldest from {old_key} dropped")

    def take(self) -> list[tuple[str, bytes, int]]:
        with self._lock:
            items = list(self._items)
            self._items.clear()
        return items


class _Handles:
    """Several subscriptions undeclared as one."""

    def __init__(self, handles: Sequence[Handle]) -> None:
        self.handles = list(handles)

    def undeclare(self) -> None:
        while self.handles:
            self.handles.pop().undeclare()


class StateIntake:
    """The newest state of every drone, from ``swarm/<fleet>/*/state`` (one State per drone)
    and ``swarm/<fleet>/@worker/*/states`` (StateFrame: many drones of one worker).

    Arrays (batch order of ``drone_ids``): ``pos_m``, ``vel_mps`` (n, 3) and ``yaw_rad`` (n,)
    of the newest valid state, NaN before the first; ``recv_ns`` (n,) station clock when it
    was taken, -1 before the first; ``stamp_ns`` (n,) the sender's stamp.

    Frames are validated on the subscriber thread (kind, worker of the key, drones of this
    station, a worker of ``workers`` serving its own drones only, freshness, ``seq`` per
    worker key; who may publish on a worker's key at all is the access rules' job; a frame
    of none of this station's drones, another shard's worker's, is ignored, not counted) and
    their rows written into staging arrays, newest per drone; ``take`` copies those in O(n):
    the tick's cost does not depend on how many frames arrived. Every valid state and frame
    received is kept for the log (``take_received``; with ``decimation`` N, one in N per
    drone or per worker key), bounded by ``MAX_RECORD_BACKLOG``.

    Routes (``routes``: which drones' setpoints go to which worker as ``SetpointBatch``):
    a worker gets the drones it sends valid frames of, unless it is in ``states_only`` (a
    motion-capture bridge: its drones' setpoints go to their radio worker), and the drones
    :meth:`route_to` names (a multi-drone radio worker, when its token appears). The
    rule per worker kind is ``station.topology.reads_batches``.
    """

    def __init__(
        self, bus: Bus, fleet: str, drone_ids: Sequence[str], drops: Drops, *, stale_s: float,
        wall_ns: Callable[[], int] = time.time_ns,
        workers: Mapping[str, Sequence[str]] | None = None, decimation: int = 1,
        record: bool = False, clock_ns: Callable[[], int] = time.monotonic_ns,
        states_only: Collection[str] = (),
    ) -> None:  # fmt: skip
        self.ids = tuple(drone_ids)
        self.states_only = frozenset(states_only)
        self._route_lock = threading.Lock()  # frames and liveliness arrive on two threads
        self.clock_ns = clock_ns
        self._foreign_until: dict[str, int] = {}  # frame key -> skipped until (clock ns)
        self.phases: dict[str, ArrivalPhase] = {}
        """Per frame key (a burst: the worker's chunks of one stamp) and ``@states`` for the
        per-drone states together: when its messages arrive (``phase_shift``,
        ``await_due``)."""
        self.drops = drops
        self.stale_s = stale_s
        self.wall_ns = wall_ns
        self.seqs = SeqGuard()
        n = len(self.ids)
        self._index = {state_key(fleet, d): i for i, d in enumerate(self.ids)}
        self.pos_m = np.full((n, 3), np.nan)
        self.vel_mps = np.full((n, 3), np.nan)
        self.yaw_rad = np.full(n, np.nan)
        self.recv_ns = np.full(n, -1, dtype=np.int64)
        self.stamp_ns = np.zeros(n, dtype=np.int64)
        self.decimation = decimation
        self.record = record
        self.workers = None if workers is None else {w: frozenset(ds) for w, ds in workers.items()}
        self._drone_index = {d: i for i, d in enumerate(self.ids)}
        self._kept = np.zeros(n, dtype=np.int64)  # per drone: valid states seen (decimation)
        self._frames_kept: Counter[str] = Counter()
        self._to_record: deque[Received] = deque()
        self._record_lock = threading.Lock()
        # frames: validated on the subscriber thread into staging arrays (newest per drone),
        # copied by the tick in O(n) whatever the number of frames that arrived
        self.frame_seqs = SeqGuard()
        self._frame_index: dict[tuple[str, tuple[str, ...]], npt.NDArray[np.intp]] = {}
        self._stage_lock = threading.Lock()
        self._st_rows = np.zeros((n, 7))
        self._st_stamp = np.zeros(n, dtype=np.int64)
        self._st_new = np.zeros(n, dtype=bool)
        self.frames_received = 0
        self.frame_fresh: npt.NDArray[np.intp] = np.zeros(0, dtype=np.intp)
        """Drones whose state came in a frame in the last ``take``."""
        self.routes: dict[str, dict[str, int]] = {}
        """Worker -> {drone: index}: the station sends those drones' setpoints to it as
        ``SetpointBatch``, the others' on the per-drone keys (see the class docstring)."""
        self.routes_version = 0
        self.latest: Latest = bus.subscribe_latest(state_key(fleet, "*"), self._valid)
        self.frames = _Handles([bus.subscribe(worker_states_key(fleet, "*"), self._on_frame)])

    def _valid(self, key: str, payload: bytes) -> bool:
        """Subscriber-thread filter: a state the tick would drop never hides a good one."""
        i = self._index.get(key)
        if i is None:
            return False
        try:
            msg = decode(State, payload)
        except MessageError:
            return False
        wall = self.wall_ns()
        ok = (
            msg.drone == self.ids[i]
            and not freshness(msg.stamp_ns, wall, self.stale_s)
            and not self.seqs.is_old(key, msg.sender, msg.seq)  # a replay hides nothing either
        )
        if ok:
            now = self.clock_ns()  # several senders: their arrivals are the stamps
            self._note_arrival("@states", now, now)
        if ok and self.record:
            self._kept[i] += 1
            if (self._kept[i] - 1) % self.decimation == 0:
                self._keep((key, payload, wall, msg.stamp_ns))
        return ok

    def _keep(self, item: Received) -> None:
        with self._record_lock:
            self._to_record.append(item)
            full = len(self._to_record) > MAX_RECORD_BACKLOG
            if full:
                self._to_record.popleft()
        if full:
            self.drops.add("record", f"more than {MAX_RECORD_BACKLOG} states between two ticks")

    def take_received(self) -> list[Received]:
        """Every valid state and frame received since the last call (decimated), in order of
        arrival: what the log keeps (``/<drone>/state`` and ``/@frames/<worker>``)."""
        with self._record_lock:
            out = list(self._to_record)
            self._to_record.clear()
        return out

    def _on_frame(self, key: str, payload: bytes) -> None:
        """Subscriber thread: validate one StateFrame, stage its rows (see the class doc).

        A frame of a worker this station does not know (another shard's) that carried none
        of its drones makes it skip that key's frames, undecoded, for ``FOREIGN_SKIP_S``: a
        shard hears every shard's frames (the key expression is the fleet's) and decoding
        them all doubled a 2-shard fleet's intake."""
        now = self.clock_ns()  # the arrival, before the decode (ArrivalPhase)
        skip_until = self._foreign_until.get(key)
        if skip_until is not None and now < skip_until:
            return
        try:
            why = self._stage_frame(key, payload, now)
        except Exception as exc:  # one frame costs itself, never the subscriber
            logger.exception("frame on %s not taken", key)
            why = f"{type(exc).__name__}: {exc}"
        if why:
            self.drops.add("frame", f"{key}: {why}")

    def _stage_frame(self, key: str, payload: bytes, now_ns: int) -> str:
        worker = worker_of_key(key)
        try:
            msg = decode(StateFrame, payload)
        except MessageError as exc:
            return str(exc)
        if msg.worker != worker:
            return f"frame of worker {msg.worker!r} on the key of {worker!r}"
        wall = self.wall_ns()
        why = freshness(msg.stamp_ns, wall, self.stale_s) or self.frame_seqs.check(
            key, msg.sender, msg.seq
        )
        if why:
            return why
        chunk = (worker, msg.drones)
        idx = self._frame_index.get(chunk)
        if idx is None:
            ours = [d for d in msg.drones if d in self._drone_index]
            if not ours:  # another station's drones (a shard hears the other shards' workers)
                if self.workers is not None and worker not in self.workers:
                    if len(self._foreign_until) < MAX_FRAME_KEYS:
                        self._foreign_until[key] = now_ns + round(FOREIGN_SKIP_S * 1e9)
                return ""
            allowed = None if self.workers is None else self.workers.get(worker)
            foreign = [d for d in msg.drones if d not in self._drone_index
                       or (allowed is not None and d not in allowed)]  # fmt: skip
            if foreign:
                return f"frame with drones not served by worker {worker!r}: {foreign[:5]}"
            idx = np.array([self._drone_index[d] for d in msg.drones], dtype=np.intp)
            if len(self._frame_index) < 1024:  # a bounded cache: the chunks of a few workers
                self._frame_index[chunk] = idx
            if worker not in self.states_only:  # a bridge's drones are flown by their radio
                self._route(worker, msg.drones)
        rows = msg.rows()
        with self._stage_lock:
            self._st_rows[idx] = rows
            self._st_stamp[idx] = msg.stamp_ns
            self._st_new[idx] = True
            self.frames_received += 1
        self._note_arrival(key, now_ns, msg.stamp_ns)
        if self.record:
            self._frames_kept[key] += 1
            if (self._frames_kept[key] - 1) % self.decimation == 0:
                self._keep((key, payload, wall, msg.stamp_ns))
        return ""

    def _note_arrival(self, key: str, now_ns: int, stamp_ns: int) -> None:
        phase = self.phases.get(key)
        if phase is None:
            if len(self.phases) >= MAX_FRAME_KEYS:
                return
            phase = self.phases[key] = ArrivalPhase()
        phase.note(now_ns, stamp_ns)

    def phase_shift(self, next_ns: int, tick_ns: int) -> int:
        """How far to move the next tick (ns) so that it starts just after the periodic
        sources' newest states arrive (``station.io.clock.phase_shift_ns``): a 100 Hz
        simulator's frames are then taken ~0.5 ms after they typically arrive, not 0-10 ms after."""
        heard = self.clock_ns() - PHASE_RESET_NS  # a source silent for 1 s steers nothing
        phases = [p for p in list(self.phases.values()) if p.last_arrival_ns >= heard]
        sources = [e for e in (p.estimate() for p in phases) if e]
        return phase_shift_ns(next_ns, sources, tick_ns)

    def await_due(self, tick_ns: int, limit_ns: int, sleep: Callable[[float], None]) -> int:
        """Wait, in steps of ``ARRIVAL_POLL_S`` with ``sleep``, while a periodic source's
        burst is late or incomplete (``ArrivalPhase.due_until``), and at most until
        ``limit_ns`` (clock ns); returns the time waited (ns).

        The tick grid sits ~0.5 ms after the sources' typical burst end (``phase_shift``): a
        burst later than that would otherwise be taken a whole source period (10 ms) later, at
        the next tick. Measured at 1,000 drones with a 1 ms margin: 7 % of the ticks waited,
        0.9 ms on average, 2.2 at most."""
        start = now = self.clock_ns()
        while now < limit_ns:
            dues = [u for u in (p.due_until(now, tick_ns) for p in list(self.phases.values()))
                    if u is not None]  # fmt: skip
            if not dues:
                break
            sleep(max(0.0, min(ARRIVAL_POLL_S, (min(max(dues), limit_ns) - now) / 1e9)))
            now = self.clock_ns()
        return now - start

    def route_to(self, worker: str, drones: Sequence[str]) -> None:
        """``worker`` reads its batch key for ``drones`` (those of this station's): route
        them to it (a bus thread: the liveliness callback of a multi-drone radio worker)."""
        ours = [d for d in drones if d in self._drone_index]
        if ours and worker not in self.states_only:
            self._route(worker, ours)

    def _route(self, worker: str, drones: Sequence[str]) -> None:
        """Subscriber thread: ``drones`` are served by ``worker`` from now on."""
        with self._route_lock:
            mine = self.routes.get(worker, {})
            if all(d in mine for d in drones):
                return
            routes = {
                w: {d: i for d, i in r.items() if d not in drones} for w, r in self.routes.items()
            }
            routes[worker] = {**routes.get(worker, {}),
                              **{d: self._drone_index[d] for d in drones}}  # fmt: skip
            self.routes = {w: r for w, r in routes.items() if r}  # one assignment: the tick reads
            self.routes_version += 1

    def take(self, now_ns: int) -> list[Fresh]:
        """Every state that arrived since the last take, validated; the arrays updated."""
        new: list[Fresh] = []
        # refused payloads first: they are counted (and fail again), then the good ones
        incoming = list(self.latest.take_rejected().items()) + list(self.latest.take().items())
        wall = self.wall_ns()
        for key, payload in incoming:
            try:
                taken = self._take_one(key, payload, now_ns, wall)
            except Exception as exc:  # one message costs itself, never the tick
                logger.exception("state on %s not taken", key)
                self.drops.add("state", f"{key}: {type(exc).__name__}: {exc}")
                continue
            if taken is not None:
                new.append(taken)
        with self._stage_lock:
            idx = np.flatnonzero(self._st_new)
            rows, stamps = self._st_rows[idx], self._st_stamp[idx]
            self._st_new[idx] = False
        self.pos_m[idx], self.vel_mps[idx] = rows[:, :3], rows[:, 3:6]
        self.yaw_rad[idx] = rows[:, 6]
        self.stamp_ns[idx] = stamps
        self.recv_ns[idx] = now_ns
        self.frame_fresh = idx
        return new

    def _take_one(self, key: str, payload: bytes, now_ns: int, wall_ns: int) -> Fresh | None:
        i = self._index.get(key)
        if i is None:
            self.drops.add("state", f"state on a key of no drone of the fleet: {key!r}")
            return None
        try:
            msg = decode(State, payload)
        except MessageError as exc:
            self.drops.add("state", f"{key}: {exc}")
            return None
        if msg.drone != self.ids[i]:
            self.drops.add("state", f"state of {msg.drone!r} on the key of {self.ids[i]!r}",
                           msg.sender)  # fmt: skip
            return None
        why = freshness(msg.stamp_ns, wall_ns, self.stale_s) or self.seqs.check(
            key, msg.sender, msg.seq
        )
        if why:
            self.drops.add("state", f"{key}: {why}", msg.sender)
            return None
        self.stamp_ns[i] = msg.stamp_ns
        self.pos_m[i] = msg.pos_m
        self.vel_mps[i] = msg.vel_mps
        self.yaw_rad[i] = msg.yaw_rad
        self.recv_ns[i] = now_ns
        return i, payload, msg

    def batch(self, now_ns: int, fresh: Sequence[Fresh]) -> StateBatch:
        """What the step sees at ``now_ns``: copies of the newest states, ages, what is new."""
        age_s = np.where(self.recv_ns >= 0, (now_ns - self.recv_ns) / 1e9, np.inf)
        new = np.zeros(len(self.ids), dtype=bool)
        new[[i for i, _, _ in fresh]] = True
        new[self.frame_fresh] = True
        return StateBatch(self.pos_m.copy(), self.vel_mps.copy(), self.yaw_rad.copy(), age_s, new)

    def missing(self) -> list[str]:
        """Drones never heard from."""
        return [d for i, d in enumerate(self.ids) if self.recv_ns[i] < 0]

    def older_than(self, now_ns: int, age_s: float) -> list[str]:
        """Drones heard from whose newest state arrived more than ``age_s`` before ``now_ns``."""
        late = (self.recv_ns >= 0) & (now_ns - self.recv_ns > round(age_s * 1e9))
        return [self.ids[i] for i in np.flatnonzero(late)]


COMMAND_MAX_AGE_S = 1.0
"""A command from the bus stamped longer ago than this is refused (a replayed command)."""
MAX_QUEUED_COMMANDS = 64
"""Commands from the bus queued between two ticks at most (the oldest are dropped)."""
MAX_QUEUED_LIVELINESS = 10_000
"""Liveliness changes queued between two ticks at most (needs liveliness rights to flood)."""
FOREIGN_SKIP_S = 1.0
"""A frame key of another station's worker is skipped, undecoded, this long at a time."""
ARRIVAL_POLL_S = 0.0005
"""How often ``StateIntake.await_due`` looks whether a late burst has come."""
MAX_FRAME_KEYS = 64
"""Frame keys followed at most, for their arrival phase and as another shard's keys skipped (a
fleet has a few frame workers)."""
MAX_QUEUED_STATUS_PER_DRONE = 4
"""Status messages queued per drone between two ticks at most (the oldest are dropped)."""


class CommandInbox:
    """``Command`` messages from the bus, stdin, signals and the runner itself.

    The station's own commands (stdin, Ctrl-C, the duration, the mission start) are applied
    first, in order; commands from the bus are bounded (``MAX_QUEUED_COMMANDS``), must be
    fresh (``COMMAND_MAX_AGE_S``) and new per sender (``SeqGuard``).
    """

    def __init__(
        self, drone_ids: Sequence[str], drops: Drops, wall_ns: Callable[[], int] = time.time_ns,
        sender: str = "",
    ) -> None:  # fmt: skip
        self.index = {d: i for i, d in enumerate(drone_ids)}
        self.drops = drops
        self.wall_ns = wall_ns
        self.sender = sender
        self._local: queue.SimpleQueue[tuple[bytes, str]] = queue.SimpleQueue()
        self._bus = Inbox("command", MAX_QUEUED_COMMANDS, drops)
        self.seqs = SeqGuard()
        self._seq = 0

    def put(self, key: str, payload: bytes) -> None:
        """Thread-safe (a bus callback): a command payload as received."""
        self._bus.put(key, payload, 0)

    def command(self, command: str, drone: str | None, source: str) -> None:
        """Queue one of the station's own commands (thread-safe)."""
        self._seq += 1
        msg = Command(seq=self._seq, stamp_ns=self.wall_ns(), command=command, drone=drone,  # type: ignore[arg-type]
                      sender=self.sender)  # fmt: skip
        self._local.put((encode(msg), source))

    def take(self) -> list[tuple[ModeCommand, bytes, Command, str]]:
        """Every valid command queued: (command for the mode machine, payload, message, source)."""
        out: list[tuple[ModeCommand, bytes, Command, str]] = []
        while True:
            try:
                payload, source = self._local.get_nowait()
            except queue.Empty:
                break
            self._accept(payload, source, out, check=False)
        for _key, payload, _ in self._bus.take():
            self._accept(payload, "zenoh", out, check=True)
        return out

    def _accept(
        self, payload: bytes, source: str, out: list[tuple[ModeCommand, bytes, Command, str]],
        check: bool,
    ) -> None:  # fmt: skip
        try:
            msg = decode(Command, payload)
        except MessageError as exc:
            self.drops.add("command", str(exc))
            return
        if check:
            why = freshness(msg.stamp_ns, self.wall_ns(), COMMAND_MAX_AGE_S) or self.seqs.check(
                "command", msg.sender, msg.seq
            )
            if why:
                self.drops.add("command", f"{msg.command}: {why}", msg.sender)
                return
            source = f"zenoh, sender {msg.sender or '-'}"
        if msg.drone is not None and msg.drone not in self.index:
            self.drops.add("command", f"{msg.command} for unknown drone {msg.drone!r}", msg.sender)
            return
        idx = None if msg.drone is None else self.index[msg.drone]
        out.append((ModeCommand(msg.command, idx, source), payload, msg, source))


class StatusInbox:
    """Workers' ``Status`` messages (link, battery), validated, for the log."""

    def __init__(
        self, fleet: str, drone_ids: Sequence[str], drops: Drops,
        wall_ns: Callable[[], int] = time.time_ns,
    ) -> None:  # fmt: skip
        self.ids = tuple(drone_ids)
        self._index = {status_key(fleet, d): i for i, d in enumerate(self.ids)}
        self.drops = drops
        self.wall_ns = wall_ns
        self._queue = Inbox("status", MAX_QUEUED_STATUS_PER_DRONE * len(self.ids) + 16, drops)

    def put(self, key: str, payload: bytes) -> None:
        self._queue.put(key, payload, self.wall_ns())

    def take(self) -> list[tuple[int, bytes, Status, int]]:
        """(drone index, payload, message, wall time received) of every valid status."""
        out: list[tuple[int, bytes, Status, int]] = []
        for key, payload, wall in self._queue.take():
            i = self._index.get(key)
            try:
                msg = decode(Status, payload)
            except MessageError as exc:
                self.drops.add("status", f"{key}: {exc}")
                continue
            if i is None or msg.drone != self.ids[i]:
                self.drops.add("status", f"status of {msg.drone!r} on {key!r}", msg.sender)
                continue
            out.append((i, payload, msg, wall))
        return out


@dataclass
class WorkerWatch:
    """Workers' liveliness tokens: which drones lost their worker, and why.

    ``lost`` (n,) is True for a drone whose expected worker's token disappeared after it was
    seen; tokens of workers the station does not expect are only reported.
    """

    workers: Mapping[str, WorkerSpec]
    index: Mapping[str, int]
    console: Console
    clock_ns: Callable[[], int] = time.monotonic_ns

    def __post_init__(self) -> None:
        self.alive: dict[str, bool] = {}
        self.lost = np.zeros(len(self.index), dtype=bool)
        self.lost_why: dict[int, str] = {}
        self.lost_at_ns: dict[str, int] = {}
        self._queue: deque[tuple[str, bool, int]] = deque(maxlen=MAX_QUEUED_LIVELINESS)

    def put(self, key: str, alive: bool) -> None:
        """A liveliness callback for ``worker_alive_key(fleet, "*")``."""
        self._queue.append((key.rsplit("/", 1)[-1], alive, self.clock_ns()))

    def take(self) -> None:
        """Apply every liveliness change since the last take (reported on the console)."""
        while self._queue:
            name, alive, t_ns = self._queue.popleft()
            was = self.alive.get(name)
            self.alive[name] = alive
            spec = self.workers.get(name)
            if alive:
                if was is not True:
                    self.console.line(f"worker {name} is up" + ("" if spec else " (not expected)"))
                continue
            if was is not True:
                continue
            self.lost_at_ns[name] = t_ns
            if spec is None:
                self.console.line(f"worker {name} is gone (not one of this station's workers)")
                continue
            self.console.line(f"worker {name} lost: its drones {names(spec.drone_ids)} "
                              "hold, then land")  # fmt: skip
            for d in spec.drone_ids:
                i = self.index[d]
                if not self.lost[i]:
                    self.lost[i] = True
                    self.lost_why[i] = f"worker {name} lost"

    def link_lost(self, i: int, drone: str, detail: str) -> None:
        """A worker says its radio link to drone ``i`` is lost: that drone holds, then lands.

        Its states may still flow (a motion-capture bridge keeps publishing poses), but no
        setpoint reaches it: it must not be tracked as if it flew what the station sends.
        The worker's reconnect rules (drones/radio.py) then apply on the drone's side.
        """
        if self.lost[i]:
            return
        self.lost[i] = True
        self.lost_why[i] = "radio link lost" + (f" ({detail})" if detail else "")
        self.console.line(f"{drone}: its worker reports the radio link lost: it holds, then lands")

    def describe(self, drone: str) -> str:
        """``cf1 (worker sim: token alive)``: for an error naming a silent drone."""
        by_worker = {d: w.name for w in self.workers.values() for d in w.drone_ids}
        w = by_worker.get(drone)
        if w is None:
            return f"{drone} (no worker known)"
        seen = {True: "alive", False: "gone", None: "never seen"}[self.alive.get(w)]
        return f"{drone} (worker {w}: token {seen})"


class Intake:
    """Every input of the station, subscribed on one bus (see the module docstring)."""

    def __init__(
        self,
        bus: Bus,
        fleet: str,
        drone_ids: Sequence[str],
        workers: Sequence[WorkerSpec],
        console: Console,
        *,
        stale_s: float,
        station_id: str,
        clock_ns: Callable[[], int] = time.monotonic_ns,
        wall_ns: Callable[[], int] = time.time_ns,
        others_key: str | None = None,
        others_what: str = "one station per fleet",
        state_decimation: int = 1,
        record_states: bool = False,
    ) -> None:
        # the tokens of another copy of this station: any station of the fleet, or for a
        # shard (station.runtime.shards) another station of the same shard
        others_key = others_key or station_alive_key(fleet)
        others = bus.alive_tokens(others_key)
        if others:
            ids = ", ".join(k.rsplit("/", 1)[-1] for k in others)
            raise StationError(
                f"another station of fleet {fleet!r} is running (station {ids}): "
                f"{others_what}; stop it first"
            )
        self.station_id = station_id
        self.drops = Drops()
        # whose frames may carry which drones' states: a bridged drone's come from its
        # bridge only, never from its radio worker (which still flies it)
        bridged = {d for w in workers if w.kind == "mocap" for d in w.drone_ids}
        sources = {
            w.name: w.drone_ids if w.kind == "mocap"
            else tuple(d for d in w.drone_ids if d not in bridged)
            for w in workers
        }  # fmt: skip
        self.states = StateIntake(
            bus, fleet, drone_ids, self.drops, stale_s=stale_s, wall_ns=wall_ns,
            workers=sources if workers else None,
            decimation=state_decimation, record=record_states, clock_ns=clock_ns,
            states_only=[w.name for w in workers if reads_batches(w) is False],
        )  # fmt: skip
        self._batch_readers = {w.name: w.drone_ids for w in workers if reads_batches(w)}
        self.commands = CommandInbox(drone_ids, self.drops, wall_ns, sender=station_id)
        self.status = StatusInbox(fleet, drone_ids, self.drops, wall_ns)
        self.other_stations: deque[tuple[str, bool]] = deque(maxlen=64)
        index = {d: i for i, d in enumerate(drone_ids)}
        self.workers = WorkerWatch({w.name: w for w in workers}, index, console, clock_ns)
        self._handles: list[Handle] = [
            self.states.latest,
            self.states.frames,
            bus.subscribe(command_key(fleet), self.commands.put),
            bus.subscribe(status_key(fleet, "*"), self.status.put),
            bus.watch_liveliness(worker_alive_key(fleet, "*"), self._on_worker),
            bus.declare_token(station_alive_key(fleet, station_id)),
            bus.watch_liveliness(others_key, self._on_station),
        ]

    def _on_worker(self, key: str, alive: bool) -> None:
        """A worker's token (bus thread): watched; a batch reader's drones routed to it."""
        self.workers.put(key, alive)
        name = key.rsplit("/", 1)[-1]
        if alive and name in self._batch_readers:
            self.states.route_to(name, self._batch_readers[name])

    def _on_station(self, key: str, alive: bool) -> None:
        station = key.rsplit("/", 1)[-1]
        if station != self.station_id:
            self.other_stations.append((station, alive))

    def close(self) -> None:
        """Undeclare the subscriptions and the station's token."""
        for h in reversed(self._handles):
            try:
                h.undeclare()
            except StationError:
                pass
        self._handles.clear()

"""Recording a run: the recorder child process and the per-tick record batches.

The tick never writes a file: ``TickRecorder`` collects the records of one tick (every state
and frame received since the last, poses, references, setpoints as sent, the controller's
inputs, mode changes, commands, status, the tick's timing) and hands them to a ``RecordSink``
as one batch;
``RecorderProcess`` is the sink of a real run (a ``station.io.recorder.Recorder`` in a child
process), tests may pass a ``Recorder`` itself.
"""

from __future__ import annotations

import logging
import os
import queue
import signal
import sys
import threading
from collections.abc import Iterator, Mapping, Sequence
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
from pydantic_core import to_json

from station.errors import StationError
from station.io import recorder as rec
from station.messages import SCHEMA_VERSION, drone_of_key, worker_of_key

if TYPE_CHECKING:  # the recording process imports this module: not the mission and its laws
    from station.mission.step import StepResult

logger = logging.getLogger(__name__)

Record = tuple[str, Any, int, str, "int | None"]
"""``(topic, payload, log_time_ns, schema name, publish_time_ns)``: payload bytes or a dict."""


class RecordSink(Protocol):
    """Where a run's records go (``RecorderProcess``, or ``station.io.recorder.Recorder``)."""

    @property
    def path(self) -> str: ...

    def write_batch(self, records: list[Record]) -> None:
        """Take one tick's records; never blocks the tick.

        A sink whose class sets ``accepts_rows = True`` may get ``StepRows`` items (topic
        ``ROWS_TOPIC``) and writes their records itself (``expand``); others never see one.
        """
        ...

    def problems(self) -> list[str]:
        """What went wrong with the recording so far (lost records, a dead writer)."""
        ...


class FanOut:
    """One ``RecordSink`` made of several: every batch goes to each, in order.

    ``station up`` records, serves (``--live``) and echoes the same batches: the runner sees
    one sink. ``path`` is the log's; ``problems`` are everyone's. Each sink's
    ``write_batch`` must itself never block (the recorder, the live view and the echo only
    queue).
    """

    def __init__(self, sinks: Sequence[RecordSink], path: str | None = None) -> None:
        if not sinks:
            raise ValueError("FanOut needs at least one sink")
        self.sinks = list(sinks)
        self._path = path

    @property
    def path(self) -> str:
        """The log's path: the one given, else the first sink's ("" : nothing recorded)."""
        return self.sinks[0].path if self._path is None else self._path

    accepts_rows = True
    """Sinks with ``accepts_rows`` get the batch as given, the others it ``expand``-ed (once)."""

    def write_batch(self, records: list[Record]) -> None:
        expanded: list[Record] | None = None
        for sink in self.sinks:
            if getattr(sink, "accepts_rows", False):
                sink.write_batch(records)
            else:
                if expanded is None:
                    expanded = expand(records)
                sink.write_batch(expanded)

    def problems(self) -> list[str]:
        return [p for sink in self.sinks for p in sink.problems()]


def fan_out(*sinks: RecordSink | None) -> RecordSink | None:
    """The sinks given (None left out) as one sink: None, the only one, or a ``FanOut``."""
    present = [s for s in sinks if s is not None]
    if not present:
        return None
    return present[0] if len(present) == 1 else FanOut(present)


DISK_FAILED_EXIT = 3
"""Exit status of the recording process when the disk refuses a write (full, gone)."""

MAX_PENDING_BATCHES = 100
"""Ticks of records the recording process may fall behind before batches are dropped (at
1,000 drones a tick's batch is ~1 MB: 100 MB at most)."""
RECORDER_NICE = 15
"""The recording process runs this much nicer than the station (``os.nice``): when the
machine is busy the loop and the simulator get the CPU first and the recorder catches up in
between, up to ``MAX_PENDING_BATCHES`` ticks behind. At 1,000 drones on 2 cores (4 x 30 s,
alternated): pose-to-setpoint p99 37-40 ms at nice 5 against 63-82 ms at the same priority,
the simulator's periods over 15 ms 10-13 % against 15-32 %; nice 15 against nice 5 (3
alternated pairs of 30 s, a slow host): 17.4-26.9 against 23.2-38.5 ms, two pairs of three in
its favour. Every state recorded in all. Not ``SCHED_IDLE`` (weight 3): it gets next to no
CPU while other work keeps both cores busy; nice 15 keeps a share (weight 36 against 1024)."""


class RecorderProcess:
    """A ``station.io.recorder.Recorder`` in a child process, fed one batch of records per tick.

    Why: a fleet of 1000 drones writes ~4000 messages per tick, ~70 us of formatting and
    writing per drone on a slow host (JSON in Python, then the compiled MCAP writer); in the
    station's process that work would compete with the loop for the GIL. Here a tick only
    queues its batch (``write_batch``: never blocks); a sender thread pickles it down a pipe;
    the child writes it. A child that falls behind by more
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

    accepts_rows = True
    """``StepRows`` items go down the pipe as arrays; the child writes their records."""

    def write_batch(self, records: list[Record]) -> None:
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

    def problems(self) -> list[str]:
        """Records lost so far, and whether the recording process died."""
        out = []
        if self.dropped_batches:
            out.append(f"recording fell behind: {self.dropped_batches} ticks of records dropped")
        if self.failed:
            code = self._proc.exitcode
            if code == DISK_FAILED_EXIT:
                out.append(f"the disk refused the log {self.path} (full?): the log ends early")
            else:
                out.append(f"the recording process died (exit status {code}): the log ends early")
        return out

    def drain(self, timeout_s: float = 10.0) -> bool:
        """Wait until every queued batch is in the child's pipe; False on timeout.

        After this, the records survive this process dying (even by SIGKILL): the child reads
        what is in the pipe and finishes the file.
        """
        done = self._queue.all_tasks_done
        with done:
            return done.wait_for(lambda: self._queue.unfinished_tasks == 0, timeout_s)

    def _send(self) -> None:
        import pickle

        while True:
            batch = self._queue.get()
            if batch is None:
                self._queue.task_done()
                return
            try:
                self._conn.send_bytes(pickle.dumps(batch, protocol=pickle.HIGHEST_PROTOCOL))
            except (OSError, ValueError):
                self.failed = True
                logger.error("the recording process is gone (exit status %s): recording "
                             "stopped", self._proc.exitcode)  # fmt: skip
                return
            finally:
                self._queue.task_done()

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
        os.nice(RECORDER_NICE)
    except OSError:  # not allowed here: record at the station's priority
        logger.warning("could not lower the recording process's priority", exc_info=True)
    try:
        recorder = rec.Recorder(path, metadata)
    except Exception as exc:  # reported to the station, which refuses to start
        ack.send(f"{type(exc).__name__}: {exc}")
        return
    ack.send("ok")
    ack.close()
    failures = 0
    disk_error: OSError | None = None
    try:
        with recorder:
            while disk_error is None:
                try:
                    data = conn.recv_bytes()
                except (EOFError, OSError):
                    break
                try:
                    skipped = recorder.write_many(expand(pickle.loads(data)))
                except OSError as exc:  # the disk: nothing more can be written
                    disk_error = exc
                    break
                for topic, why in skipped:  # one bad record costs itself, not the rest of the log
                    failures += 1
                    if failures & (failures - 1) == 0:
                        logger.error("record on %s not written (%d so far)", topic, failures,
                                     exc_info=why)  # fmt: skip
    except OSError as exc:  # finishing the file failed too
        disk_error = disk_error or exc
    if disk_error is not None:
        logger.error("cannot write %s (%s): recording stopped, the file ends here", path,
                     disk_error)  # fmt: skip
        sys.exit(DISK_FAILED_EXIT)


# --- record payloads --------------------------------------------------------------------------
# ``Recorder.write`` of a dict costs json.dumps (~5 us); a fleet of 1000 drones writes four
# records per drone per tick. These build the same JSON as ``station.io.recorder.pose_record`` /
# ``reference_record`` / ``input_record`` and ``encode(Setpoint)``: the references', inputs' and
# setpoints' as dicts of the same keys in the same order, serialized together by
# ``_json_objects``; the poses' with one format string per record, the numbers formatted by
# ``_cells``. A non-finite row falls back to the builder's dict, stored as null and logged by
# the recorder.


def _json_objects(objs: list[dict[str, Any]]) -> list[bytes]:
    """The JSON of each dict of ``objs`` (every one with the same first key, as dicts built by
    one literal are), from one compiled ``to_json`` of the list cut at each ``,{"<first key>":``.

    At 1,000 drones a tick that is ~0.9 ms less per kind of record than a format string per
    record. A value that holds the cut (no number, name or mode can) would cut one object in
    two: then the count is off, and each dict is serialized alone. Non-finite floats come out
    as ``NaN``: not JSON, so callers serialize only finite rows.
    """
    if not objs:
        return []
    head = b'{"' + next(iter(objs[0])).encode() + b'":'
    parts = to_json(objs)[1:-1].split(b"," + head)
    if len(parts) != len(objs):
        return [to_json(o) for o in objs]
    return [parts[0], *[head + p for p in parts[1:]]]


_POSE = (
    '{"timestamp":{"sec":%d,"nsec":%d},"frame_id":"world","pose":{"position":'
    '{"x":%s,"y":%s,"z":%s},"orientation":{"x":0.0,"y":0.0,"z":%s,"w":%s}}}'
)


def _cells(a: Any) -> list[list[str]]:
    """The numbers of the 2-D float array ``a`` as JSON text, row by row (``[["1.0", "-2.5"],
    ...]``): each the shortest text that reads back as the same float (as ``repr``'s, though
    not always in the same form: ``1e-7`` for ``1e-07``, ``0.00001`` for ``1e-05``).

    pydantic-core's serializer formats them (compiled): at 1000 drones x 31 numbers per tick
    that is ~6 us per drone against ~30 us for ``repr`` on a slow host. A non-finite number
    comes out as ``NaN`` / ``Infinity``: not JSON, so callers format only finite rows.
    """
    a = np.asarray(a, dtype=float)
    if a.ndim != 2 or a.shape[1] == 0:
        raise ValueError(f"_cells needs a 2-D array with columns, got shape {a.shape}")
    rows = a.tolist()
    if not rows:
        return []
    return [row.split(",") for row in to_json(rows).decode()[2:-2].split("],[")]


class _Pickled:
    """Pickles the ``__slots__`` of a subclass as one tuple (what goes down the recorder's
    pipe every tick)."""

    __slots__: tuple[str, ...] = ()

    def __getstate__(self) -> tuple[Any, ...]:
        return tuple(getattr(self, k) for k in self.__slots__)

    def __setstate__(self, state: tuple[Any, ...]) -> None:
        for k, v in zip(self.__slots__, state, strict=True):
            setattr(self, k, v)


class SentSetpoints(_Pickled, Sequence[bytes]):
    """The ``Setpoint`` payloads of one tick in drone order, as the log keeps them: the
    payload published for a drone on its own key, and for a drone served by a batch the
    Setpoint the batch carried (same seq, stamp, sender and values), built only when read.

    At 1,000 drones building those costs ~3 ms; the tick hands this object (a few arrays) to
    the recorder child, which builds them there. Picklable.

    Parameters
    ----------
    seq, stamp_ns, sender : the tick's.
    ids : (n,) drone ids.  rows : (n, 7) thrust, roll, pitch, yaw rate, v (3) (finite where
        batched: a batch refuses anything else).  modes : (n,) mode names.
    published : drone index -> the payload published on its own key.
    """

    __slots__ = ("seq", "stamp_ns", "sender", "ids", "rows", "modes", "published")

    def __init__(self, seq: int, stamp_ns: int, sender: str, ids: Sequence[str], rows: Any,
                 modes: Sequence[str], published: Mapping[int, bytes]) -> None:  # fmt: skip
        self.seq, self.stamp_ns, self.sender = int(seq), int(stamp_ns), sender
        self.ids, self.rows, self.modes = tuple(ids), rows, list(modes)
        self.published = dict(published)

    def __len__(self) -> int:
        return len(self.ids)

    def _payloads(self, idx: Sequence[int]) -> list[bytes]:
        """The payloads of drones ``idx`` (indices in ``range(len(self))``), in that order."""
        got = self.published
        # a fleet of per-drone workers published every payload: nothing to build
        built = iter(self._built([i for i in idx if i not in got]))
        return [got[i] if i in got else next(built) for i in idx]

    def _built(self, idx: list[int]) -> list[bytes]:
        """``encode(Setpoint(...))`` of drones ``idx``: the same fields in the same order."""
        seq, stamp, sender, ids, modes = self.seq, self.stamp_ns, self.sender, self.ids, self.modes
        rows = np.asarray(self.rows, dtype=float)[idx].tolist()
        return _json_objects([
            {"v": SCHEMA_VERSION, "seq": seq, "stamp_ns": stamp, "sender": sender,
             "drone": ids[i], "thrust_mps2": q[0], "roll_rad": q[1], "pitch_rad": q[2],
             "yawrate_rad_s": q[3], "v_mps2": q[4:], "mode": modes[i]}
            for i, q in zip(idx, rows, strict=True)
        ])  # fmt: skip

    def __getitem__(self, i: int) -> bytes:  # type: ignore[override]
        if not -len(self) <= i < len(self):
            raise IndexError(i)
        return self._payloads([i % len(self)])[0]

    def __iter__(self) -> Iterator[bytes]:
        return iter(self._payloads(range(len(self.ids))))


class StepRows(_Pickled):
    """One step's per-drone records as arrays (``TickRecorder.step``): ``records()`` builds the
    ``/<drone>/reference | setpoint | input`` records, in drone order.

    A sink with ``accepts_rows = True`` gets this one object in its batch instead of three
    records per drone (``RecorderProcess``: a few arrays down the pipe, the child formats;
    ``BusEcho``: its thread formats): at 1000 drones that work (~15 ms per tick) leaves the
    tick. Other sinks get the records (``expand``). Picklable.
    """

    __slots__ = ("topics", "refs", "ins", "dead", "sent", "stamp_ns", "state_stamp_ns",
                 "wall_ns")  # fmt: skip

    def __init__(self, topics: tuple[Sequence[str], Sequence[str], Sequence[str]], refs: Any,
                 ins: Any, dead: Any, sent: Sequence[bytes], stamp_ns: int,
                 state_stamp_ns: Any, wall_ns: int) -> None:  # fmt: skip
        self.topics = topics
        self.refs, self.ins, self.dead = refs, ins, dead
        self.sent = sent if isinstance(sent, SentSetpoints) else list(sent)
        self.stamp_ns, self.state_stamp_ns, self.wall_ns = int(stamp_ns), state_stamp_ns, wall_ns

    def records(self) -> list[Record]:
        """The records, as ``TickRecorder.step`` wrote them before rows existed."""
        out: list[Record] = []
        b = out.append
        t_ref, t_sp, t_in = self.topics
        wall_ns, stamp_ns = self.wall_ns, self.stamp_ns
        # the fleet is a batch: finiteness once per array, the JSON of each kind in one call
        # (a non-finite row falls back to the dict, stored as null and logged by the recorder)
        refs = np.asarray(self.refs, dtype=float)
        ins = np.asarray(self.ins, dtype=float)
        ref_ok: list[bool] = np.isfinite(refs).all(axis=1).tolist()  # type: ignore[assignment]
        in_ok: list[bool] = np.isfinite(ins).all(axis=1).tolist()  # type: ignore[assignment]
        dead: list[bool] = np.asarray(self.dead, dtype=bool).tolist()  # type: ignore[assignment]
        state_stamps = np.asarray(self.state_stamp_ns, dtype=np.int64).tolist()
        p, v, a = refs[:, 0:3].tolist(), refs[:, 3:6].tolist(), refs[:, 6:9].tolist()
        ref_json = _json_objects([
            {"stamp_ns": stamp_ns, "pos_m": x, "vel_mps": y, "acc_mps2": z}
            for x, y, z in zip(p, v, a, strict=True)
        ])  # fmt: skip
        p, v, d = ins[:, 0:3].tolist(), ins[:, 3:6].tolist(), ins[:, 7:10].tolist()
        yaw = ins[:, 6].tolist()
        in_json = _json_objects([
            {"stamp_ns": stamp_ns, "pos_m": x, "vel_mps": y, "yaw_rad": r, "dead_reckoned": k,
             "state_stamp_ns": s, "dist_mps2": z}
            for x, y, r, k, s, z in zip(p, v, yaw, dead, state_stamps, d, strict=True)
        ])  # fmt: skip
        schema_in = rec.DRONE_TOPIC_SCHEMAS["input"]
        for i, payload in enumerate(self.sent):
            ref: bytes | dict[str, Any] = ref_json[i]
            if not ref_ok[i]:
                q = refs[i].tolist()
                ref = rec.reference_record(stamp_ns, q[:3], q[3:6], q[6:])
            b((t_ref[i], ref, wall_ns, "Reference", None))
            b((t_sp[i], payload, wall_ns, "Setpoint", stamp_ns))
            inp: bytes | dict[str, Any] = in_json[i]
            if not in_ok[i]:
                x = ins[i].tolist()
                inp = rec.input_record(stamp_ns, x[:3], x[3:6], x[6], dead[i], state_stamps[i],
                                       x[7:])  # fmt: skip
            b((t_in[i], inp, wall_ns, schema_in, None))
        return out


class PoseRows(_Pickled):
    """The ``/<drone>/pose`` records of one tick as arrays (``TickRecorder.poses``), built by
    ``records()`` where the sink wants them (as ``StepRows``). Picklable."""

    __slots__ = ("topics", "stamp_ns", "pos_m", "yaw_rad", "wall_ns")

    def __init__(self, topics: Sequence[str], stamp_ns: Any, pos_m: Any, yaw_rad: Any,
                 wall_ns: int) -> None:  # fmt: skip
        self.topics, self.stamp_ns, self.pos_m = list(topics), stamp_ns, pos_m
        self.yaw_rad, self.wall_ns = yaw_rad, int(wall_ns)

    def records(self) -> list[Record]:
        half = 0.5 * np.asarray(self.yaw_rad, dtype=float)
        vals = np.column_stack([np.asarray(self.pos_m, dtype=float), np.sin(half), np.cos(half)])
        ok, cells = np.isfinite(vals).all(axis=1).tolist(), _cells(vals)
        stamps = np.asarray(self.stamp_ns).tolist()
        wall_ns = self.wall_ns
        out: list[Record] = []
        for k, topic in enumerate(self.topics):
            st = int(stamps[k])
            if ok[k]:
                sec, nsec = divmod(st, 1_000_000_000)
                pose: bytes | dict[str, Any] = (_POSE % (sec, nsec, *cells[k])).encode()
            else:
                pose = rec.pose_record(st, self.pos_m[k], float(self.yaw_rad[k]))
            out.append((topic, pose, wall_ns, "foxglove.PoseInFrame", st))
        return out


ROWS_TOPIC = "@rows"
"""The topic of a ``StepRows`` item in a batch (never written as such: ``expand``)."""


def expand(records: list[Record]) -> list[Record]:
    """``records`` with each ``StepRows`` / ``PoseRows`` item replaced by its records (in
    place of it)."""
    if not any(r[0] == ROWS_TOPIC for r in records):
        return records
    out: list[Record] = []
    for r in records:
        if r[0] == ROWS_TOPIC:
            out.extend(r[1].records())
        else:
            out.append(r)
    return out


class TickRecorder:
    """The records of one run, collected per tick and handed to a sink as one batch.

    Parameters
    ----------
    sink : where the batches go.
    drone_ids : the fleet, in batch order (record ``i`` of every array is drone ``i``).
    """

    def __init__(self, sink: RecordSink, drone_ids: Sequence[str]) -> None:
        self.sink = sink
        self.ids = tuple(drone_ids)
        self.topics = {
            leaf: [rec.drone_topic(d, leaf) for d in drone_ids] for leaf in rec.DRONE_TOPIC_SCHEMAS
        }
        self._batch: list[Record] = []
        self._received_topics: dict[str, tuple[str, str]] = {}
        t = self.topics
        self._step_topics = (t["reference"], t["setpoint"], t["input"])
        self._rows = bool(getattr(sink, "accepts_rows", False))

    def add(
        self, topic: str, payload: Any, log_ns: int, schema: str, pub_ns: int | None = None
    ) -> None:
        """Queue one record for the current batch."""
        self._batch.append((topic, payload, log_ns, schema, pub_ns))

    def received(self, items: Sequence[tuple[str, bytes, int, int]]) -> None:
        """States and frames as received ``(key, payload, wall ns received, stamp ns)``, in
        order: ``/<drone>/state`` and ``/@frames/<worker>``, log time their arrival."""
        b = self._batch.append
        topics = self._received_topics
        for key, payload, wall, stamp in items:
            topic = topics.get(key)
            if topic is None:
                topic = self._received_topic(key)
            b((topic[0], payload, wall, topic[1], stamp))

    def _received_topic(self, key: str) -> tuple[str, str]:
        if key.endswith("/states"):
            topic = (rec.frame_topic(worker_of_key(key)), "StateFrame")
        else:
            topic = (rec.drone_topic(drone_of_key(key), "state"), "State")
        if len(self._received_topics) < 100_000:  # keys of the fleet's drones and workers
            self._received_topics[key] = topic
        return topic

    def poses(self, idx: Sequence[int], stamp_ns: Any, pos_m: Any, yaw_rad: Any,
              wall_ns: int) -> None:  # fmt: skip
        """The poses of drones ``idx`` (those with a new state this tick), from the arrays
        ``stamp_ns`` (n,), ``pos_m`` (n, 3), ``yaw_rad`` (n,)."""
        if len(idx) == 0:
            return
        ix = np.asarray(idx, dtype=np.intp)
        rows = PoseRows(
            [self.topics["pose"][i] for i in ix.tolist()],
            np.asarray(stamp_ns)[ix].copy(), np.asarray(pos_m)[ix].copy(),
            np.asarray(yaw_rad)[ix].copy(), wall_ns,
        )  # fmt: skip
        if self._rows:
            self._batch.append((ROWS_TOPIC, rows, wall_ns, "", None))
        else:
            self._batch.extend(rows.records())

    def step(
        self, r: StepResult, sent: Sequence[bytes], stamp_ns: int, state_stamp_ns: Sequence[int],
        wall_ns: int,
    ) -> None:  # fmt: skip
        """One step's references, setpoints as sent, the controller's inputs, mode changes.

        ``sent`` are the setpoint payloads published with stamp ``stamp_ns``; the inputs carry
        that stamp so that ``station replay --check`` re-runs exactly this step (including a
        dead-reckoned state, which no ``/<drone>/state`` message holds).
        """
        b = self._batch.append
        dist = np.zeros((len(sent), 3)) if r.dist_mps2 is None else r.dist_mps2
        rows = StepRows(
            self._step_topics,
            np.column_stack([r.ref_pos_m, r.ref_vel_mps, r.ref_acc_mps2]),
            np.column_stack([r.pos_m, r.vel_mps, r.yaw_rad, dist]),
            np.asarray(r.dead_reckoned, dtype=bool),
            sent,
            stamp_ns,
            np.asarray(state_stamp_ns, dtype=np.int64),
            wall_ns,
        )
        if self._rows:
            b((ROWS_TOPIC, rows, wall_ns, "", None))
        else:
            self._batch.extend(rows.records())
        t_mode = self.topics["mode"]
        for e in r.events:
            b((t_mode[e.drone], rec.mode_record(stamp_ns, e.new_name, e.reason), wall_ns, "Mode",
               None))  # fmt: skip
        if r.separation is not None:
            self.separation(r, stamp_ns, wall_ns)

    def separation(self, r: StepResult, stamp_ns: int, wall_ns: int) -> None:
        """The separation monitor's view of this step (``/station/separation``)."""
        sep = r.separation
        if sep is None:
            return
        ids = self.ids
        w = sep.worst()
        pair = [] if w is None else [ids[sep.pairs.i[w]], ids[sep.pairs.j[w]]]
        conflicts = [(ids[i], ids[j], now, pred, t) for i, j, now, pred, t in sep.conflicts()]
        payload = rec.separation_record(
            stamp_ns, None if w is None else float(sep.now[w]), pair, conflicts
        )
        self._batch.append((rec.SEPARATION_TOPIC, payload, wall_ns, "Separation", None))

    def tick(self, stamp_ns: int, seq: int, tick_ms: float, overrun: bool, overruns: int,
             n: int, sections_ms: Mapping[str, float] | None = None) -> None:  # fmt: skip
        """The timing of one tick (``/station/tick``)."""
        record = rec.tick_record(stamp_ns, seq, tick_ms, overrun, overruns, n, sections_ms)
        self.add(rec.TICK_TOPIC, record, stamp_ns, "Tick")

    def flush(self) -> None:
        """Hand the records queued since the last flush to the sink, as one batch."""
        if self._batch:
            batch, self._batch = self._batch, []
            self.sink.write_batch(batch)


def separation_status(r: StepResult, drone_ids: Sequence[str]) -> str:
    """The separation part of the live status: the closest pair, or the pairs in conflict."""
    sep = r.separation
    if sep is None:
        return ""
    conflicts = sep.conflicts()
    if conflicts:
        pairs = ", ".join(f"{drone_ids[i]}-{drone_ids[j]}" for i, j, *_ in conflicts[:3])
        more = f" +{len(conflicts) - 3}" if len(conflicts) > 3 else ""
        return f" | SEPARATION {pairs}{more}"
    w = sep.worst()
    if w is None:
        return ""
    a, b = drone_ids[sep.pairs.i[w]], drone_ids[sep.pairs.j[w]]
    return f" | closest {a}-{b} {sep.now[w]:.1f}"

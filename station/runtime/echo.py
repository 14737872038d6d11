"""The station's echo for watchers: a few of its records, republished on the bus.

``station monitor`` runs elsewhere and only listens; the tracking error and the tick figures
exist only inside the station. ``BusEcho`` is one more record sink (next to the recorder and
the live view) that puts, per tick, every drone's ``/<drone>/reference`` and ``/<drone>/input``
as echo frames on ``swarm/<fleet>/@station/echo`` (``station.messages.encode_echo_frame``: the
log's topic and payload per line, a frame per ~60 KB: a few puts per tick instead of two per
drone, which at 1000 drones cost the station's process 20,000 puts/s) and ``/station/tick`` on
``swarm/<fleet>/@station/tick``: the payloads of the log. ``station replay --publish`` puts
the same records on the per-drone keys ``swarm/<fleet>/<drone>/reference | input``; a monitor
reads both.

Nobody watching, nothing done: while no subscription matches the echo frames' key (Zenoh's
matching status), the thread only forwards the tick record (if watched) and never formats the
per-drone records.

The tick only appends its batch to a bounded deque (oldest dropped when a put blocks: the
bus uses congestion control BLOCK); a thread does the puts.
"""

from __future__ import annotations

import json
import logging
import threading
from collections.abc import Sequence
from typing import Any

from station import messages
from station.errors import MessageError
from station.io.bus import Bus
from station.io.handoff import DropOldest
from station.runtime.recording import PoseRows, Record, expand

logger = logging.getLogger(__name__)

ECHOED_LEAVES = ("reference", "input")
MAX_PENDING_BATCHES = 10
ECHO_FRAME_BYTES = 60_000
"""Records per echo frame at most this many bytes (under the bus's 64 KiB payload bound): at
1000 drones about 8 puts per tick instead of 2000."""


class BusEcho:
    """A ``RecordSink`` that republishes references, inputs and ticks on ``bus``."""

    def __init__(self, bus: Bus, fleet: str, drone_ids: Sequence[str]) -> None:
        self.bus = bus
        self.keys: dict[str, str] = {
            f"/{d}/{leaf}": messages.drone_record_key(fleet, d, leaf)
            for d in drone_ids
            for leaf in ECHOED_LEAVES
        }
        self._tick_key = messages.station_record_key(fleet, "tick")
        self.keys["/station/tick"] = self._tick_key
        self.frame_key = messages.echo_frame_key(fleet)
        self.path = f"{messages.fleet_prefix(fleet)}/..."
        self.failures = 0
        self._queue: DropOldest[list[Record]] = DropOldest(MAX_PENDING_BATCHES)
        self._thread = threading.Thread(target=self._run, name="station-echo", daemon=True)
        self._thread.start()

    accepts_rows = True
    """``StepRows`` are formatted in the echo's thread, not the tick's."""

    def write_batch(self, records: list[Record]) -> None:
        """Queue one tick's records (the oldest queued batch goes when full). Never blocks."""
        self._queue.put(records)

    @property
    def dropped_batches(self) -> int:
        """Batches dropped because the puts fell behind (the oldest go first)."""
        return self._queue.dropped

    def problems(self) -> list[str]:
        out = []
        if self.dropped_batches:
            out.append(f"monitor echo fell behind: {self.dropped_batches} ticks not echoed")
        if self.failures:
            out.append(f"monitor echo: {self.failures} puts failed")
        return out

    def _run(self) -> None:
        keys = self.keys
        while (batch := self._queue.take()) is not None:
            if not self._watched(self.frame_key):
                # nobody subscribed to the frames: the tick record only (its own key), and
                # the rows (~10 ms per tick at 1,000 drones) are never formatted
                for topic, payload, *_ in batch:
                    if topic == "/station/tick" and self._watched(self._tick_key):
                        self._put(self._tick_key, _payload(payload))
                continue
            rows: list[tuple[str, bytes]] = []
            size = 0
            batch = [r for r in batch if not isinstance(r[1], PoseRows)]  # poses: not echoed
            for topic, payload, *_ in expand(batch):
                key = keys.get(topic)
                if key is None:
                    continue
                if topic == "/station/tick":
                    self._put(key, _payload(payload))
                    continue
                row = (topic, _payload(payload))
                more = len(row[0]) + len(row[1]) + 2
                if rows and size + more > ECHO_FRAME_BYTES:
                    self._put_frame(rows)
                    rows, size = [], 0
                rows.append(row)
                size += more
            if rows:
                self._put_frame(rows)

    def _watched(self, key: str) -> bool:
        try:
            return self.bus.has_subscribers(key)
        except Exception:  # a closing bus at the end of the run
            return False

    def _put_frame(self, rows: list[tuple[str, bytes]]) -> None:
        try:
            frame = messages.encode_echo_frame(rows)
        except MessageError:  # a payload with a raw newline: never built by the recorder
            self.failures += 1
            return
        self._put(self.frame_key, frame)

    def _put(self, key: str, payload: bytes) -> None:
        try:
            self.bus.publish(key, payload)
        except Exception:  # a closing bus at the end of the run: counted, not raised
            self.failures += 1

    def close(self, timeout_s: float = 2.0) -> None:
        """Put what is queued (up to ``timeout_s``) and stop the thread. Idempotent."""
        self._queue.close()
        self._thread.join(timeout_s)


def _payload(payload: Any) -> bytes:
    if isinstance(payload, (bytes, bytearray, memoryview)):
        return bytes(payload)
    return json.dumps(payload, separators=(",", ":")).encode()

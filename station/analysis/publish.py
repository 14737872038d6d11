"""Republishing a run log with its original timing: on Zenoh (``station replay --publish``) or
to a record sink such as the live view (``station replay --live``)."""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from station import messages
from station.analysis.logs import NAME_RE, RunLog, split_topic
from station.io import recorder as rec

# --- republishing -----------------------------------------------------------------------------


def wire_key(fleet: str, topic: str) -> str:
    """The Zenoh key a recorded topic is republished on.

    ``/<drone>/state`` and ``/<drone>/setpoint`` go to their wire keys
    (``swarm/<fleet>/<drone>/state``...); the other per-drone topics to
    ``swarm/<fleet>/<drone>/<leaf>``; frames (``/@frames/<worker>``) to
    ``swarm/<fleet>/@worker/<worker>/states``; station topics (``/station/tick``) to
    ``swarm/<fleet>/@station/<leaf>``; anything else under ``swarm/<fleet>/@replay/...``.
    """
    split = split_topic(topic)
    prefix = messages.fleet_prefix(fleet)
    if split is not None:
        return f"{prefix}/{split[0]}/{split[1]}"
    parts = [p for p in topic.split("/") if p]
    if len(parts) == 2 and parts[0] == "@frames" and NAME_RE.fullmatch(parts[1]):
        return messages.worker_states_key(fleet, parts[1])
    if len(parts) == 2 and parts[0] == "station":
        return f"{prefix}/@station/{parts[1]}"
    safe = "/".join(p if NAME_RE.fullmatch(p) else "_" for p in parts) or "_"
    return f"{prefix}/@replay/{safe}"


@dataclass(frozen=True)
class PublishReport:
    published: int
    keys: int
    duration_s: float
    stopped: bool


def publish(
    log: RunLog,
    bus: Any,
    fleet: str,
    rate: float = 1.0,
    *,
    topics: Callable[[str], bool] | None = None,
    stop: threading.Event | None = None,
    on_message: Callable[[int, str], None] | None = None,
) -> PublishReport:
    """Put every recorded message on ``bus`` with its original timing scaled by ``1 / rate``.

    Parameters
    ----------
    log : the log.  bus : a ``station.io.bus.Bus`` (e.g. ``ZenohBus``).
    fleet : the key namespace (``swarm/<fleet>/...``).
    rate : speed-up (2.0: twice as fast); ``math.inf`` publishes as fast as possible.
    topics : a filter on the recorded topic names.  stop : set it to stop early.
    on_message : called with (index, key) after each put.

    Message ``i`` is put at ``t_start + (log_ns[i] - log_ns[0]) / rate`` on absolute deadlines
    (``time.monotonic_ns``), so a slow put never accumulates as drift.
    """
    if not rate > 0:
        raise ValueError(f"rate must be > 0, got {rate}")
    stop = stop or threading.Event()
    rows = [r for r in log.raw if topics is None or topics(r[1])]
    keys: dict[str, str] = {}
    t_start = time.monotonic_ns()
    n = 0
    base = rows[0][0] if rows else 0
    for log_ns, topic, payload in rows:
        if math.isfinite(rate):
            due = t_start + int((log_ns - base) / rate)
            delay = due - time.monotonic_ns()
            if delay > 0 and stop.wait(delay * 1e-9):
                break
        if stop.is_set():
            break
        key = keys.get(topic)
        if key is None:
            key = keys[topic] = wire_key(fleet, topic)
        bus.publish(key, payload)
        if on_message is not None:
            on_message(n, key)
        n += 1
    return PublishReport(n, len(keys), (time.monotonic_ns() - t_start) * 1e-9, stop.is_set())


# --- the live view ----------------------------------------------------------------------------


def schema_of(topic: str) -> str:
    """The schema name a station log records ``topic`` with ("" for a topic it does not know)."""
    split = split_topic(topic)
    if split is not None:
        return rec.DRONE_TOPIC_SCHEMAS.get(split[1], "")
    return {rec.TICK_TOPIC: "Tick", "/station/command": "Command"}.get(topic, "")


def feed(
    log: RunLog,
    sink: Any,
    rate: float = 1.0,
    *,
    stop: threading.Event | None = None,
) -> PublishReport:
    """Hand the log's records to a record sink (``LiveView``) with their original timing.

    Records with one log time (one tick's batch in a station log) go as one batch, at
    ``t_start + (log_ns - log_ns[0]) / rate`` on absolute deadlines, as ``publish`` does;
    ``rate = math.inf``: as fast as possible.
    """
    if not rate > 0:
        raise ValueError(f"rate must be > 0, got {rate}")
    stop = stop or threading.Event()
    rows = log.raw
    t_start = time.monotonic_ns()
    base = rows[0][0] if rows else 0
    n = 0
    topics: set[str] = set()
    i = 0
    while i < len(rows) and not stop.is_set():
        log_ns = rows[i][0]
        j = i
        while j < len(rows) and rows[j][0] == log_ns:
            j += 1
        if math.isfinite(rate):
            delay = t_start + int((log_ns - base) / rate) - time.monotonic_ns()
            if delay > 0 and stop.wait(delay * 1e-9):
                break
        batch = [(topic, payload, t, schema_of(topic), None) for t, topic, payload in rows[i:j]]
        sink.write_batch(batch)
        topics.update(r[0] for r in batch)
        n += j - i
        i = j
    return PublishReport(n, len(topics), (time.monotonic_ns() - t_start) * 1e-9, stop.is_set())

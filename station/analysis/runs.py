"""Several logs of one run: the shards of a sharded fleet (``station.runtime.shards``).

    run = merge_runs([load_log("f-...-a.mcap"), load_log("f-...-b.mcap")])
    summarize_run(run)        # summarize() of the whole fleet, plus one entry per shard

Each shard records its own drones in its own MCAP file, with a ``shard`` metadata record
(``name``, ``drones``, ``run``: the log stem ``station up`` gave its shards, empty for a shard
started by hand). Logs are one run when they record the same fleet file, are of different
shards, and either carry the same ``run`` or, started by hand, share the fleet-wide ``start``
command that launched them (same sender, seq and stamp: each shard records the command it
received). Anything else is refused with a ``ConfigError`` naming both files.

The merged ``RunLog`` has every shard's drones (in fleet-file order when the fleet file
parses), their messages merged by log time, and the ticks of every shard; the tick summary
of the run adds the shards' counts up (each shard keeps its own tick figures in
``summarize_run(...)["shards"]``).
"""

from __future__ import annotations

import heapq
import json
from typing import Any

import numpy as np

from station.analysis.logs import RunLog, TickLog, seconds
from station.analysis.summary import _tick_summary, summarize
from station.errors import ConfigError

SHARD_METADATA = "shard"


def shard_of(log: RunLog) -> dict[str, str] | None:
    """The log's ``shard`` metadata (name, drones, run), None for a log of a whole fleet."""
    meta = log.metadata.get(SHARD_METADATA)
    return dict(meta) if meta else None


def fleet_starts(log: RunLog) -> set[tuple[str, int, int]]:
    """The fleet-wide ``start`` commands from the bus the log recorded: (sender, seq, stamp)."""
    out = set()
    for _, topic, payload in log.raw:
        if topic != "/station/command":
            continue
        try:
            msg = json.loads(payload)
        except ValueError:
            continue
        if (isinstance(msg, dict) and msg.get("command") == "start" and msg.get("drone") is None
                and msg.get("sender")):  # fmt: skip
            out.add((str(msg["sender"]), int(msg.get("seq", -1)), int(msg.get("stamp_ns", -1))))
    return out


def check_one_run(logs: list[RunLog]) -> None:
    """ConfigError naming the files unless ``logs`` are the shards of one run."""
    if len(logs) < 2:
        return
    first = logs[0]
    shards: dict[str, str] = {}
    for log in logs:
        meta = shard_of(log)
        if meta is None:
            raise ConfigError(
                f"{log.path}: not the log of a shard (no 'shard' metadata): several logs are "
                "replayed together only when they are the shards of one run"
            )
        name = meta.get("name", "")
        if name in shards:
            raise ConfigError(f"{shards[name]} and {log.path} are both shard {name!r}: "
                              "two copies of one shard, not one run")  # fmt: skip
        shards[name] = log.path
        if log.fleet_text != first.fleet_text:
            raise ConfigError(f"{first.path} and {log.path} record different fleet files: "
                              "not one run")  # fmt: skip
    runs = {(shard_of(log) or {}).get("run", "") for log in logs}
    if len(runs) == 1 and "" not in runs:
        return
    if len(runs - {""}) > 1:
        a, b = sorted(runs - {""})[:2]
        raise ConfigError(f"the logs are of different runs ({a} and {b}): replay one run's "
                          "shards together")  # fmt: skip
    common = fleet_starts(first)
    for log in logs[1:]:
        common &= fleet_starts(log)
    if not common:
        raise ConfigError(
            f"{', '.join(log.path for log in logs)}: no fleet-wide start command in common: "
            "not one run (each shard records the start that launched it)"
        )


def merge_runs(logs: list[RunLog]) -> RunLog:
    """The shards' logs as one run (see the module docstring); one log is returned as is."""
    if not logs:
        raise ConfigError("no log given")
    if len(logs) == 1:
        return logs[0]
    check_one_run(logs)
    drones = {name: d for log in logs for name, d in log.drones.items()}
    try:
        order = [i for i in logs[0].fleet().drone_ids if i in drones]
    except ConfigError:
        order = []
    drones = {name: drones[name] for name in order + [n for n in drones if n not in order]}
    counts: dict[str, int] = {}
    malformed: dict[str, int] = {}
    for log in logs:
        for k, v in log.topic_counts.items():
            counts[k] = counts.get(k, 0) + v
        for k, v in log.malformed.items():
            malformed[k] = malformed.get(k, 0) + v
    nonempty = [log for log in logs if log.n_messages]
    first = logs[0]
    return RunLog(
        path=" + ".join(log.path for log in logs),
        metadata=dict(first.metadata),
        fleet_text=first.fleet_text,
        laws=dict(first.laws),
        truncated=any(log.truncated for log in logs),
        end_reason="; ".join(f"{log.path}: {log.end_reason}" for log in logs if log.truncated)
        or "complete",
        first_log_ns=min((log.first_log_ns for log in nonempty), default=0),
        last_log_ns=max((log.last_log_ns for log in nonempty), default=0),
        topic_counts=counts,
        malformed=malformed,
        malformed_examples=[e for log in logs for e in log.malformed_examples],
        drones=drones,
        ticks=_merged_ticks([log.ticks for log in logs]),
        raw=list(heapq.merge(*(log.raw for log in logs), key=lambda r: r[0])),
        _fleet=first._fleet,
    )


def _merged_ticks(ticks: list[TickLog]) -> TickLog:
    order = np.argsort(np.concatenate([t.t_ns for t in ticks]), kind="stable")
    return TickLog(
        t_ns=np.concatenate([t.t_ns for t in ticks])[order],
        seq=np.concatenate([t.seq for t in ticks])[order],
        compute_ms=np.concatenate([t.compute_ms for t in ticks])[order],
        overrun=np.concatenate([t.overrun for t in ticks])[order],
        overruns_total=np.concatenate([t.overruns_total for t in ticks])[order],
    )


def summarize_run(logs: list[RunLog]) -> dict[str, Any]:
    """``summarize`` of the merged run; its ``ticks`` add the shards' up, and ``shards``
    lists each shard (name, path, drones, its own tick summary)."""
    run = merge_runs(logs)
    out = summarize(run)
    if len(logs) < 2:
        return out
    t0 = run.first_log_ns
    per = [_tick_summary(log.ticks, t0) for log in logs]
    out["ticks"] = _sum_ticks(per, [log.ticks for log in logs], t0)
    out["shards"] = [
        {"name": (shard_of(log) or {}).get("name"), "path": log.path,
         "drones": list(log.drones), "ticks": tick}
        for log, tick in zip(logs, per, strict=True)
    ]  # fmt: skip
    return out


def _sum_ticks(per: list[dict[str, Any]], ticks: list[TickLog], t0: int) -> dict[str, Any]:
    got = [p for p in per if p["count"]]
    if not got:
        return {"count": 0}
    work = np.concatenate([t.compute_ms for t in ticks])
    periods = [p["max_period_s"] for p in got if p["max_period_s"] is not None]
    return {
        "count": sum(p["count"] for p in got),
        "overruns": sum(p["overruns"] for p in got),
        "overrun_ticks": sum(p["overrun_ticks"] for p in got),
        "missed_seq": sum(p["missed_seq"] for p in got),
        "compute_ms": {
            "mean": float(work.mean()),
            "p99": float(np.percentile(work, 99)),
            "max": float(work.max()),
        },  # fmt: skip
        "max_period_s": max(periods) if periods else None,
        "first_s": seconds(min(int(t.t_ns[0]) for t in ticks if len(t.t_ns)), t0),
        "last_s": seconds(max(int(t.t_ns[-1]) for t in ticks if len(t.t_ns)), t0),
    }

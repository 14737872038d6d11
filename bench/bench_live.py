"""What the live view costs the station, in CPU time (one JSON object).

The real runner flies N simulated drones (default 100) over the in-process bus with a
flat-model plant thread (states at 20 Hz) and a sink that only reads the tick thread's CPU
clock. Each repetition runs four conditions back to back (interleaved, so a load change on a
shared machine hits all of them):

- ``off``: no live view;
- ``idle``: the live view, no viewer;
- ``layout``: a viewer (another process, ``--viewer URL``: a ``websockets`` client speaking
  ``foxglove.sdk.v1``) subscribed to what ``configs/foxglove-layout.json`` shows (``/scene``,
  ``/live/fleet``, ``/<drone>/tracking``, ``/<drone>/setpoint``);
- ``all``: a viewer subscribed to every channel, reading everything.

Per run: the tick thread's CPU per tick (``time.thread_time`` between the runner's batches:
its work, not its sleep nor its waits for the GIL), the process CPU per tick
(``time.process_time``: every thread, with the live sender and the SDK's), the sender
thread's CPU per tick, the tick thread's CPU inside the live view's ``write_batch`` (all the
live view itself asks of the tick), the tick's wall-clock work, what the viewer received.
``overhead``: per condition the median and min/max over the repetitions, and against ``off``
of the same repetition the tick-CPU ratio, the tick-work (wall) ratio and the process CPU
added per tick.
The viewer's own CPU is not counted (it runs where the user watches).

``--e2e``: ``run_station`` over a Zenoh router on 127.0.0.1 with the MCAP recording and the
light drone process of ``bench_station.py``, with and without ``--live`` and a viewer of every
channel: wall-clock tick work only, far noisier.

Usage: python bench/bench_live.py [--drones 100] [--seconds 15] [--reps 3] [--horizon 30]
       [--e2e]
"""

from __future__ import annotations

import argparse
import asyncio
import io
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_station import STATE_JSON, fleet_doc, free_port, stats_ms  # noqa: E402

from station.config import load_fleet  # noqa: E402
from station.io.console import Console  # noqa: E402
from station.io.live import LiveSettings  # noqa: E402
from station.mission.planning import build_controller, build_mission  # noqa: E402
from station.runtime.up import UpOptions, run_station  # noqa: E402

BENCH_STATION = Path(__file__).resolve().parent / "bench_station.py"


LAYOUT_TOPICS = r"^/scene$|^/live/fleet$|/tracking$|/setpoint$"
"""What ``configs/foxglove-layout.json``'s panels subscribe to (3-D, plots, table, modes)."""


def viewer(url: str, seconds: float, topics: str | None = None) -> None:
    """Connect (retrying until the server is up), subscribe to every channel (or those whose
    topic matches the regex ``topics``), count; print JSON."""
    import re

    import websockets

    want = re.compile(topics) if topics else None

    async def main() -> dict:
        deadline = time.monotonic() + 120.0
        while True:
            try:
                ws = await websockets.connect(url, subprotocols=["foxglove.sdk.v1"])
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                await asyncio.sleep(0.2)
        channels: dict[int, str] = {}
        counts: dict[str, int] = {}
        n_sub = 0
        subs: dict[int, str] = {}
        first = None
        end = None
        async with ws:
            while True:
                timeout = None if end is None else max(0.0, end - time.monotonic())
                try:
                    frame = await asyncio.wait_for(ws.recv(), timeout)
                except (TimeoutError, websockets.ConnectionClosed):
                    break
                if isinstance(frame, bytes):
                    if frame[0] == 1:
                        if first is None:
                            first = time.monotonic()
                            end = first + seconds
                        topic = subs.get(int.from_bytes(frame[1:5], "little"), "?")
                        key = "pose" if topic.endswith("/pose") else topic.rsplit("/", 1)[-1]
                        counts[key] = counts.get(key, 0) + 1
                    continue
                msg = json.loads(frame)
                if msg.get("op") == "advertise":
                    new = []
                    for ch in msg["channels"]:
                        channels[ch["id"]] = ch["topic"]
                        if want is not None and not want.search(ch["topic"]):
                            continue
                        subs[n_sub] = ch["topic"]
                        new.append({"id": n_sub, "channelId": ch["id"]})
                        n_sub += 1
                    if new:
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
        span = (time.monotonic() - first) if first else 0.0
        per_s = {k: round(v / span, 1) for k, v in counts.items()} if span else {}
        return {"channels": len(channels), "seconds": round(span, 1), "messages": counts,
                "per_s": per_s}  # fmt: skip

    print(json.dumps(asyncio.run(main())), flush=True)


def one_run(path: Path, seconds: float, log_dir: Path, live: bool) -> tuple[dict, list[float]]:
    fleet = load_fleet(path)
    flat = subprocess.Popen([sys.executable, str(BENCH_STATION), "--flat-drones", str(path),
                             "--state-hz", str(fleet.sim.state_rate_hz)])  # fmt: skip
    view = None
    settings = None
    if live:
        settings = LiveSettings(port=free_port())
        view = subprocess.Popen(
            [sys.executable, __file__, "--viewer", f"ws://127.0.0.1:{settings.port}",
             "--seconds", str(seconds)], stdout=subprocess.PIPE, text=True,
        )  # fmt: skip
    try:
        summary, runner = run_station(
            fleet,
            UpOptions(
                duration_s=seconds,
                log_dir=log_dir,
                spawn=False,
                sim_procs=1,
                state_timeout_s=60.0,
                live=settings,
            ),  # fmt: skip
            Console(io.StringIO(), live=False),
        )
    finally:
        flat.terminate()
        flat.wait(10.0)
    out = {
        "live": live,
        "ticks": summary.ticks,
        "overruns": summary.overruns,
        "tick_work_ms": stats_ms(np.array(runner.tick_ms)),
        "tick_work_mean_ms": round(float(np.mean(runner.tick_ms)), 3),
        "notes": summary.notes,
    }
    if view is not None:
        text, _ = view.communicate(timeout=60.0)
        out["viewer"] = json.loads(text.strip().splitlines()[-1]) if text.strip() else None
    return out, runner.tick_ms


class CpuSink:
    """A record sink that keeps nothing but the tick thread's CPU clock at each batch.

    The runner hands over one batch per tick, from the tick thread: the differences of
    ``time.thread_time_ns()`` between batches are the CPU one whole tick cycle took in that
    thread (its work and bookkeeping; its sleep and its waits for the GIL cost no CPU)."""

    path = ""

    def __init__(self) -> None:
        self.cpu_ns: list[int] = []

    def write_batch(self, records: list) -> None:
        self.cpu_ns.append(time.thread_time_ns())

    def problems(self) -> list[str]:
        return []

    def tick_cpu_ms(self) -> np.ndarray:
        return np.diff(np.asarray(self.cpu_ns, dtype=float)) / 1e6


class Timed:
    """A sink wrapper that sums the tick thread's CPU inside the wrapped ``write_batch``: all
    the live view itself asks of the tick (the rest is the sender thread's)."""

    def __init__(self, sink: object) -> None:
        self.sink = sink
        self.path = ""
        self.cpu_ns: list[int] = []

    def write_batch(self, records: list) -> None:
        t0 = time.thread_time_ns()
        self.sink.write_batch(records)  # type: ignore[attr-defined]
        self.cpu_ns.append(time.thread_time_ns() - t0)

    def problems(self) -> list[str]:
        return []


CONDITIONS = ("off", "idle", "layout", "all")
"""No live view; the live view without a viewer; a viewer subscribed to what the shipped
layout shows (``LAYOUT_TOPICS``); a viewer subscribed to every channel."""


def plant(bus, fleet, stop: threading.Event, rate_hz: float = 20.0) -> None:
    """The exact-linearized model of every drone, closed loop on an in-process bus."""
    from station.control.flat import G_MPS2
    from station.messages import setpoint_key, state_key

    ids = fleet.drone_ids
    n = len(ids)
    index = {setpoint_key(fleet.name, d): i for i, d in enumerate(ids)}
    keys = [state_key(fleet.name, d) for d in ids]
    pos = np.array([d.initial_pos_m for d in fleet.drones], dtype=float)
    vel, acc, on = np.zeros((n, 3)), np.zeros((n, 3)), np.zeros(n, dtype=bool)
    latest = bus.subscribe_latest(setpoint_key(fleet.name, "*"))
    period, seq, next_t = 1.0 / rate_hz, 0, time.monotonic()
    while not stop.is_set():
        for key, payload in latest.take().items():
            sp = json.loads(payload)
            on[index[key]] = sp["mode"] not in ("waiting", "landed", "stopped")
            acc[index[key]] = sp["v_mps2"]
        a = np.where(on[:, None], acc, [0.0, 0.0, -G_MPS2])
        rest = (pos[:, 2] <= 0.0) & (a[:, 2] <= 0.0)
        a[rest], vel[rest] = 0.0, 0.0
        pos += vel * period + 0.5 * period * period * a
        vel += a * period
        pos[:, 2] = np.maximum(pos[:, 2], 0.0)
        stamp = time.time_ns()
        p, v = pos.tolist(), vel.tolist()
        for i in range(n):
            seq += 1
            bus.publish(keys[i], (STATE_JSON % (seq, stamp, ids[i], *p[i], *v[i])).encode())
        next_t += period
        stop.wait(max(0.0, next_t - time.monotonic()))


def inproc_run(path: Path, seconds: float, condition: str) -> tuple[dict, dict]:
    """The real runner over an in-process bus (no Zenoh, no recorder process) with a sink
    that only reads the tick thread's CPU clock, with or without the live view (and its
    viewer, ``condition``). Returns the run's entry and its per-tick figures."""
    from station.io.bus import MemoryBus
    from station.io.live import LiveView, topics_for
    from station.runtime.recording import FanOut
    from station.runtime.runner import StationRunner
    from station.runtime.up import scene_of

    fleet = load_fleet(path)
    plan = build_mission(fleet)
    controller = build_controller(fleet, plan)
    bus = MemoryBus()
    stop = threading.Event()
    view = lv = timed = None
    cpu = CpuSink()
    sink: object = cpu
    if condition != "off":
        port = free_port()
        lv = LiveView(LiveSettings(port=port), topics_for(plan.drone_ids), scene=scene_of(fleet))
        timed = Timed(lv)
        sink = FanOut([cpu, timed])
    if condition in ("layout", "all"):
        argv = [
            sys.executable,
            __file__,
            "--viewer",
            f"ws://127.0.0.1:{port}",
            "--seconds",
            str(seconds),
        ] + (["--topics", LAYOUT_TOPICS] if condition == "layout" else [])
        view = subprocess.Popen(argv, stdout=subprocess.PIPE, text=True)  # fmt: skip
    runner = StationRunner(fleet, plan, controller, bus, recorder=sink,  # type: ignore[arg-type]
                           console=Console(io.StringIO(), live=False))  # fmt: skip
    th = threading.Thread(target=plant, args=(bus, fleet, stop), daemon=True)
    th.start()
    try:
        runner.wait_for_states(30.0)
        if view is not None:  # the viewer subscribed before the flight starts
            deadline = time.monotonic() + 60.0
            while lv is not None and not lv._scene_channel.has_sinks():
                if time.monotonic() > deadline or view.poll() is not None:
                    raise RuntimeError("the viewer did not subscribe")
                time.sleep(0.1)
        sender0 = _thread_cpu_s(lv._sender) if lv is not None else 0.0
        batches0 = lv.batches if lv is not None else 0
        proc0 = time.process_time()
        summary = runner.run(duration_s=seconds, handle_signals=False)
        if lv is not None:
            lv.wait_idle(5.0)
        proc_s = time.process_time() - proc0
        sender_s = _thread_cpu_s(lv._sender) - sender0 if lv is not None else 0.0
    finally:
        stop.set()
        th.join(5.0)
        if lv is not None:
            lv.close()
    tick_cpu = cpu.tick_cpu_ms()
    ticks = max(1, summary.ticks)
    out = {
        "condition": condition, "ticks": summary.ticks, "overruns": summary.overruns,
        "tick_work_ms": stats_ms(np.array(runner.tick_ms)),
        "tick_cpu_ms": stats_ms(tick_cpu),
        "tick_cpu_mean_ms": round(float(tick_cpu.mean()), 3),
        "process_cpu_ms_per_tick": round(1e3 * proc_s / ticks, 3),
        "sender_cpu_ms_per_tick": round(1e3 * sender_s / ticks, 3),
    }  # fmt: skip
    figures = {"tick_cpu_median_ms": float(np.median(tick_cpu)),
               "tick_work_median_ms": float(np.median(runner.tick_ms)),
               "process_cpu_ms_per_tick": 1e3 * proc_s / ticks,
               "sender_cpu_ms_per_tick": 1e3 * sender_s / ticks}  # fmt: skip
    if timed is not None:
        out["enqueue_cpu_us"] = stats_ms(np.array(timed.cpu_ns) / 1e3)  # us, not ms
        figures["enqueue_cpu_us_per_tick"] = float(np.mean(timed.cpu_ns)) / 1e3
        figures["enqueue_share_of_tick_cpu"] = (
            figures["enqueue_cpu_us_per_tick"] / 1e3 / figures["tick_cpu_median_ms"]
        )
    if lv is not None:
        out["live_batches"] = lv.batches - batches0
        out["live_dropped_batches"] = lv.dropped_batches
    if view is not None:
        text, _ = view.communicate(timeout=60.0)
        out["viewer"] = json.loads(text.strip().splitlines()[-1]) if text.strip() else None
    return out, figures


def _thread_cpu_s(thread: threading.Thread) -> float:
    assert thread.ident is not None
    return time.clock_gettime(time.pthread_getcpuclockid(thread.ident))


def _spread(values: list[float]) -> dict[str, float]:
    x = np.asarray(values, dtype=float)
    return {"median": round(float(np.median(x)), 3), "min": round(float(x.min()), 3),
            "max": round(float(x.max()), 3)}  # fmt: skip


def overhead(figures: dict[str, list[dict]]) -> dict:
    """Per condition, the median (and min/max over the repetitions) of each figure, and
    against ``off`` in the same repetition: the tick thread's CPU ratio and the process CPU
    added per tick (paired: a repetition's conditions ran back to back)."""
    out: dict = {}
    off = figures["off"]
    for cond, runs in figures.items():
        entry = {k: _spread([r[k] for r in runs]) for k in runs[0]}
        if cond != "off":
            pairs = list(zip(runs, off, strict=False))
            entry["tick_cpu_ratio"] = _spread(
                [a["tick_cpu_median_ms"] / b["tick_cpu_median_ms"] for a, b in pairs]
            )
            entry["tick_work_ratio"] = _spread(
                [a["tick_work_median_ms"] / b["tick_work_median_ms"] for a, b in pairs]
            )
            entry["process_cpu_added_ms_per_tick"] = _spread(
                [a["process_cpu_ms_per_tick"] - b["process_cpu_ms_per_tick"] for a, b in pairs]
            )
        out[cond] = entry  # fmt: skip
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--drones", type=int, default=100)
    ap.add_argument("--seconds", type=float, default=15.0)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--horizon", type=int, default=30)
    ap.add_argument("--e2e", action="store_true",
                    help="over Zenoh with the recorder and a drone process (noisier)")  # fmt: skip
    ap.add_argument("--viewer", metavar="URL", help=argparse.SUPPRESS)
    ap.add_argument("--topics", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.viewer:
        viewer(args.viewer, args.seconds, args.topics)
        return
    n = args.drones
    result: dict = {"drones": n, "cpus": os.cpu_count(), "seconds": args.seconds,
                    "mode": "e2e" if args.e2e else "in-process", "runs": []}  # fmt: skip
    with tempfile.TemporaryDirectory(prefix="bench-live-") as tmp:
        path = Path(tmp) / f"fleet{n}.yaml"
        doc = fleet_doc(n, free_port(), args.horizon, 50.0, hold_s=args.seconds + 10.0)
        path.write_text(yaml.safe_dump(doc, sort_keys=False))
        fleet = load_fleet(path)  # the laws into the cache first: the drones wait only 5 s
        build_controller(fleet, build_mission(fleet))
        if args.e2e:
            e2e(args, doc, path, Path(tmp), result)
        else:
            figures: dict[str, list[dict]] = {c: [] for c in CONDITIONS}
            for rep in range(args.reps):  # interleaved: each repetition runs every condition
                for cond in CONDITIONS:
                    entry, fig = inproc_run(path, args.seconds, cond)
                    entry["rep"] = rep
                    figures[cond].append(fig)
                    result["runs"].append(entry)
                    print(f"rep {rep} {cond}: tick cpu {entry['tick_cpu_ms']} process cpu/tick "
                          f"{entry['process_cpu_ms_per_tick']} sender cpu/tick "
                          f"{entry['sender_cpu_ms_per_tick']}", file=sys.stderr,
                          flush=True)  # fmt: skip
            result["overhead"] = overhead(figures)
    print(json.dumps(result, indent=1))


def e2e(args: argparse.Namespace, doc: dict, path: Path, tmp: Path, result: dict) -> None:
    """``--e2e``: the whole station with and without ``--live`` (wall-clock tick work)."""
    work: dict[bool, list[float]] = {False: [], True: []}
    for rep in range(args.reps):
        for live in (False, True):
            doc["zenoh"]["listen"] = [f"tcp/127.0.0.1:{free_port()}"]
            path.write_text(yaml.safe_dump(doc, sort_keys=False))
            entry, ticks = one_run(path, args.seconds, tmp / f"l{rep}{live}", live)
            # the take-off transient and the landing are the same in both: all ticks count
            work[live].extend(ticks)
            result["runs"].append(entry)
            print(f"rep {rep} live={live}: {entry['tick_work_ms']}", file=sys.stderr,
                  flush=True)  # fmt: skip
    off, on = np.array(work[False]), np.array(work[True])
    result["overhead"] = {
        "without_ms": {"median": round(float(np.median(off)), 3),
                       "mean": round(float(off.mean()), 3), "ticks": int(off.size)},
        "with_ms": {"median": round(float(np.median(on)), 3),
                    "mean": round(float(on.mean()), 3), "ticks": int(on.size)},
        "ratio_median": round(float(np.median(on) / np.median(off)), 4),
        "ratio_mean": round(float(on.mean() / off.mean()), 4),
    }  # fmt: skip


if __name__ == "__main__":
    main()

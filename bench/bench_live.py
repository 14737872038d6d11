"""What the live view costs the station: tick work with and without ``--live`` (one JSON object).

The real runner flies N simulated drones (default 100), alternately without the live view and
with it, the latter read by a Foxglove viewer in another process (``--viewer URL``: a
``websockets`` client speaking ``foxglove.sdk.v1``, subscribed to every channel and reading
everything, so the SDK encodes and sends every message).

- default, in-process: ``StationRunner`` over the in-process bus with a flat-model plant thread
  (states at 20 Hz) and a null record sink, against the same plus the live view: what the
  live view alone adds to the tick (the enqueue, and the GIL its sender thread takes).
- ``--e2e``: ``run_station`` over a Zenoh router on 127.0.0.1 with the MCAP recording and
  the light drone process of ``bench_station.py`` (states at 50 Hz): the whole station, with
  far more noise from the other processes.

Per run: the tick work (start of the tick to its records handed over: what an overrun is
judged on), overruns, the live sender's CPU per tick, what the viewer received. ``overhead``
compares the medians and means of the tick work of all runs with and without, in this one
invocation.

Usage: python bench/bench_live.py [--drones 100] [--seconds 15] [--reps 2] [--horizon 30]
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


def viewer(url: str, seconds: float) -> None:
    """Connect (retrying until the server is up), subscribe to all, count; print JSON."""
    import websockets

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
                        subs[n_sub] = ch["topic"]
                        new.append({"id": n_sub, "channelId": ch["id"]})
                        n_sub += 1
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
        span = (time.monotonic() - first) if first else 0.0
        per_s = {k: round(v / span, 1) for k, v in counts.items()} if span else {}
        return {"channels": len(channels), "seconds": round(span, 1), "messages": counts,
                "per_s": per_s}  # fmt: skip

    print(json.dumps(asyncio.run(main())), flush=True)


def one_run(path: Path, seconds: float, log_dir: Path, live: bool) -> dict:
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


class NullSink:
    """A record sink that keeps nothing (the in-process runs measure the live view alone)."""

    path = ""

    def write_batch(self, records: list) -> None:
        pass

    def problems(self) -> list[str]:
        return []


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


def inproc_run(path: Path, seconds: float, live: bool) -> tuple[dict, list[float]]:
    """The real runner over an in-process bus (no Zenoh, no recorder process): the tick's
    work with a null sink, or with the null sink and the live view (read by a viewer)."""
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
    view = lv = None
    sink: object = NullSink()
    if live:
        port = free_port()
        lv = LiveView(LiveSettings(port=port), topics_for(plan.drone_ids), scene=scene_of(fleet))
        sink = FanOut([NullSink(), lv])
        view = subprocess.Popen([sys.executable, __file__, "--viewer", f"ws://127.0.0.1:{port}",
                                 "--seconds", str(seconds)], stdout=subprocess.PIPE,
                                text=True)  # fmt: skip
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
        summary = runner.run(duration_s=seconds, handle_signals=False)
        sender_cpu_s = None
        if lv is not None:
            clk = time.pthread_getcpuclockid(lv._sender.ident)
            sender_cpu_s = time.clock_gettime(clk)
    finally:
        stop.set()
        th.join(5.0)
        if lv is not None:
            lv.close()
    out = {
        "live": live, "ticks": summary.ticks, "overruns": summary.overruns,
        "tick_work_ms": stats_ms(np.array(runner.tick_ms)),
        "tick_work_mean_ms": round(float(np.mean(runner.tick_ms)), 3),
        "sections_ms": {k: stats_ms(np.array(v)) for k, v in runner.section_ms.items()},
    }  # fmt: skip
    if lv is not None:
        out["live_sender_cpu_ms_per_tick"] = round(1e3 * sender_cpu_s / max(1, lv.batches), 3)
        out["live_dropped_batches"] = lv.dropped_batches
    if view is not None:
        text, _ = view.communicate(timeout=60.0)
        out["viewer"] = json.loads(text.strip().splitlines()[-1]) if text.strip() else None
    return out, runner.tick_ms


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--drones", type=int, default=100)
    ap.add_argument("--seconds", type=float, default=15.0)
    ap.add_argument("--reps", type=int, default=2)
    ap.add_argument("--horizon", type=int, default=30)
    ap.add_argument("--e2e", action="store_true",
                    help="over Zenoh with the recorder and a drone process (noisier)")  # fmt: skip
    ap.add_argument("--viewer", metavar="URL", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.viewer:
        viewer(args.viewer, args.seconds)
        return
    n = args.drones
    result: dict = {"drones": n, "cpus": os.cpu_count(), "seconds": args.seconds,
                    "mode": "e2e" if args.e2e else "in-process", "runs": []}  # fmt: skip
    work: dict[bool, list[float]] = {False: [], True: []}
    with tempfile.TemporaryDirectory(prefix="bench-live-") as tmp:
        path = Path(tmp) / f"fleet{n}.yaml"
        doc = fleet_doc(n, free_port(), args.horizon, 50.0, hold_s=args.seconds + 10.0)
        path.write_text(yaml.safe_dump(doc, sort_keys=False))
        fleet = load_fleet(path)  # the laws into the cache first: the drones wait only 5 s
        build_controller(fleet, build_mission(fleet))
        for rep in range(args.reps):
            for live in (False, True):
                doc["zenoh"]["listen"] = [f"tcp/127.0.0.1:{free_port()}"]
                path.write_text(yaml.safe_dump(doc, sort_keys=False))
                if args.e2e:
                    entry, ticks = one_run(path, args.seconds, Path(tmp) / f"l{rep}{live}", live)
                else:
                    entry, ticks = inproc_run(path, args.seconds, live)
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
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()

"""What the live view costs the station: tick work with and without ``--live`` (one JSON object).

The real runner (``station.runtime.up.run_station``) flies N simulated drones (default 100;
the light exact-linearized drone process of ``bench_station.py``, states at 50 Hz) over a
Zenoh router on 127.0.0.1 with the MCAP recording on, alternately without the live view and
with it, the latter read by a Foxglove viewer in another process (``--viewer URL``: a
``websockets`` client speaking ``foxglove.sdk.v1``, subscribed to every channel, reading
everything, so the SDK encodes and sends every message). Per run: the tick work (start of the
tick to its records handed over, what an overrun is judged on), overruns, and for the live
runs what the viewer received. ``overhead`` compares the medians and means of the tick work
of all runs with and without, measured in this one process run.

Usage: python bench/bench_live.py [--drones 100] [--seconds 15] [--reps 2] [--horizon 30]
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
import time
from pathlib import Path

import numpy as np
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_station import fleet_doc, free_port, stats_ms  # noqa: E402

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


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--drones", type=int, default=100)
    ap.add_argument("--seconds", type=float, default=15.0)
    ap.add_argument("--reps", type=int, default=2)
    ap.add_argument("--horizon", type=int, default=30)
    ap.add_argument("--viewer", metavar="URL", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.viewer:
        viewer(args.viewer, args.seconds)
        return
    n = args.drones
    result: dict = {"drones": n, "cpus": os.cpu_count(), "seconds": args.seconds, "runs": []}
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
                entry, ticks = one_run(path, args.seconds, Path(tmp) / f"logs{rep}{live}", live)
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

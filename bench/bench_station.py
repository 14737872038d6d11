"""The station's 10 Hz loop for fleets of 4, 100 and 1000 simulated drones (prints one JSON object).

Two measurements per fleet size:

- ``step``: ``station.mission.step.control_step`` alone (mode machine, references, tracking
  controller
  with the explicit laws, setpoint arrays) in closed loop with the exact-linearized model, no
  I/O: the control time per tick, over the ticks of take-off and tracking.
- ``e2e``: the real runner (``station.runtime.runner.StationRunner``) with a Zenoh router on
  127.0.0.1 (scouting off, a free port), MCAP recording on, and the drones in one
  ``python -m drones.simproc`` process (states at ``--state-hz``, 20 Hz for 1000 drones: one
  Python process cannot publish 100k states/s). Per tick: the whole tick's work (decode every
  new state, step, encode and publish every setpoint, record ~4 messages per drone), overruns
  (a tick whose work ends after the next deadline), and per drone the pose-to-setpoint
  latency: from the state's stamp (the simulator's clock, the same machine) to its setpoint
  being published, which includes the wait for the tick (sampling, up to 1 / state rate for
  the newest state) and the tick's work up to the publish.

Usage: python bench/bench_station.py [--sizes 4,100,1000] [--seconds 10] [--horizon 30]
       [--no-e2e]
The explicit laws come from the law cache (synthesized once on a miss, which can take a
minute at Np = 30).
"""

from __future__ import annotations

import argparse
import io
import json
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import yaml

from station.config import load_fleet
from station.control.flat import G_MPS2
from station.io.console import Console
from station.mission.modes import ModeCommand
from station.mission.planning import build_controller, build_mission
from station.mission.step import LoopState, StateBatch, StepConfig, control_step
from station.runtime.up import UpOptions, run_station

SPACING_M = 0.25


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def fleet_doc(n: int, port: int, horizon: int, state_hz: float, hold_s: float) -> dict:
    """n sim drones on a square grid; each takes off to 0.8 m, moves 0.2 m along x, holds."""
    side = int(np.ceil(np.sqrt(n)))
    half = 0.5 * SPACING_M * (side - 1)
    lim = half + 1.0
    ids = [f"d{i:04d}" for i in range(n)]
    pos = [
        [round(-half + SPACING_M * (i % side), 4), round(-half + SPACING_M * (i // side), 4), 0.0]
        for i in range(n)
    ]
    return {
        "name": f"bench{n}",
        "zenoh": {"mode": "router", "listen": [f"tcp/127.0.0.1:{port}"], "lease_ms": 1000},
        "controller": {"horizon": horizon},
        "workspace": {"lo_m": [-lim, -lim, 0.0], "hi_m": [lim, lim, 2.0]},
        "mission": {
            "takeoff_height_m": 0.8,
            "trajectory": {
                "shape": "setpoint",
                "targets_m": {d: [p[0] + 0.2, p[1], 0.8] for d, p in zip(ids, pos, strict=True)},
                "hold_s": hold_s,
            },
        },
        "sim": {"state_rate_hz": state_hz, "physics_substeps": 5},
        "drones": [
            {"kind": "sim", "id": d, "initial_pos_m": p, "noise_pos_m": 0.002}
            for d, p in zip(ids, pos, strict=True)
        ],
    }


def stats_ms(x: np.ndarray) -> dict[str, float]:
    x = np.asarray(x, dtype=float)
    return {
        "median": round(float(np.median(x)), 3),
        "p99": round(float(np.percentile(x, 99)), 3),
        "max": round(float(np.max(x)), 3),
    }


def bench_step(fleet, controller, ticks: int) -> dict:
    """control_step alone, closed loop with the flat model, from take-off into the hold."""
    plan = build_mission(fleet)
    cfg = StepConfig.from_fleet(fleet)
    n = plan.n
    loop = LoopState.initial(plan)
    pos, vel = plan.initial_pos_m.copy(), np.zeros((n, 3))
    yaw = np.zeros(n)
    times = []
    for k in range(ticks):
        states = StateBatch(pos.copy(), vel.copy(), yaw, np.zeros(n), np.ones(n, bool))
        cmds = [ModeCommand("start")] if k == 0 else []
        t0 = time.perf_counter()
        r = control_step(10.0 + 0.1 * k, states, plan, loop, controller, cfg, commands=cmds)
        times.append((time.perf_counter() - t0) * 1e3)
        loop = r.state
        a = np.where((r.thrust_mps2 > 0)[:, None], r.v_mps2, [0.0, 0.0, -G_MPS2])
        a[(pos[:, 2] <= 0) & (a[:, 2] <= 0)] = 0.0
        pos, vel = pos + 0.1 * vel + 0.005 * a, vel + 0.1 * a
        pos[:, 2] = np.maximum(pos[:, 2], 0.0)
    return {"ticks": ticks, "control_ms": stats_ms(np.array(times[1:]))}


STATE_JSON = (
    '{"v":1,"seq":%d,"stamp_ns":%d,"drone":"%s","pos_m":[%r,%r,%r],'
    '"vel_mps":[%r,%r,%r],"yaw_rad":0.0}'
)


def flat_drones(fleet_path: str, rate_hz: float) -> None:
    """A light drone process for large fleets: the exact-linearized model of every drone.

    Closed loop on the bus like ``drones.simproc`` (client of the station's router, token
    ``sim``, newest setpoint per drone, one State per drone per period) but with a double
    integrator per axis driven by the setpoints' flat input v (motors-off modes: on the
    floor), JSON by format string, and two sessions: one publishes the states, the other
    receives the setpoints. Measured on 2 cores: one client session that both publishes 20k
    and receives 10k messages/s costs ~0.8-1 core (the simulator process, one session: ~1.4
    cores); split in two, ~0.06. Runs until SIGTERM.
    """
    import json as _json
    import signal

    from station.io.bus import ZenohBus
    from station.messages import setpoint_key, state_key, worker_alive_key

    fleet = load_fleet(fleet_path)
    ids = fleet.drone_ids
    n = len(ids)
    index = {setpoint_key(fleet.name, d): i for i, d in enumerate(ids)}
    keys = [state_key(fleet.name, d) for d in ids]
    pos = np.array([d.initial_pos_m for d in fleet.drones], dtype=float)
    vel = np.zeros((n, 3))
    acc = np.zeros((n, 3))
    on = np.zeros(n, dtype=bool)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    period = 1.0 / rate_hz
    with ZenohBus(fleet.zenoh.client_of()) as rx, ZenohBus(fleet.zenoh.client_of()) as bus:
        token = rx.declare_token(worker_alive_key(fleet.name, "sim"))
        latest = rx.subscribe_latest(setpoint_key(fleet.name, "*"))
        seq = 0
        next_t = time.monotonic()
        while not stop.is_set():
            for key, payload in latest.take().items():
                i = index.get(key)
                if i is None:
                    continue
                sp = _json.loads(payload)
                on[i] = sp["mode"] not in ("waiting", "landed", "stopped")
                acc[i] = sp["v_mps2"]
            a = np.where(on[:, None], acc, [0.0, 0.0, -G_MPS2])
            rest = (pos[:, 2] <= 0.0) & (a[:, 2] <= 0.0)
            a[rest] = 0.0
            vel[rest] = 0.0
            pos += vel * period + 0.5 * period * period * a
            vel += a * period
            low = pos[:, 2] < 0.0
            pos[low, 2] = 0.0
            vel[low] = 0.0
            stamp = time.time_ns()
            p, v = pos.tolist(), vel.tolist()
            for i in range(n):
                seq += 1
                bus.publish(keys[i], (STATE_JSON % (seq, stamp, ids[i], *p[i], *v[i])).encode())
            next_t += period
            stop.wait(max(0.0, next_t - time.monotonic()))
        latest.undeclare()
        token.undeclare()


class ChildCpu:
    """CPU seconds of this process's children by name, sampled from /proc (Linux)."""

    def __init__(self) -> None:
        self.me = os.getpid()
        self.tick = os.sysconf("SC_CLK_TCK")
        self.last: dict[int, tuple[str, float]] = {}
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self.stop.wait(0.2):
            for d in os.listdir("/proc"):
                if not d.isdigit():
                    continue
                try:
                    stat = open(f"/proc/{d}/stat").read()
                    rest = stat.rsplit(")", 1)[1].split()
                    if int(rest[1]) != self.me:
                        continue
                    cmd = open(f"/proc/{d}/cmdline", "rb").read().split(b"\0")
                except OSError:
                    continue
                args = [a.decode(errors="replace") for a in cmd]
                name = next((a for a in args if a.startswith("drones.")), None) or (
                    "recorder" if any("multiprocessing" in a for a in args)
                    else "flat_drones" if "--flat-drones" in args else args[0]
                )  # fmt: skip
                self.last[int(d)] = (name, (int(rest[11]) + int(rest[12])) / self.tick)

    def close(self) -> dict[str, float]:
        self.stop.set()
        self.thread.join()
        out: dict[str, float] = {}
        for name, secs in self.last.values():
            out[name] = out.get(name, 0.0) + secs
        return out


def bench_e2e(
    path: Path, seconds: float, log_dir: Path, record: bool = True, source: str = "simproc"
) -> dict:
    """The runner over Zenoh with one drone process; lands after ``seconds``.

    source: "simproc" (``drones.simproc``, spawned by the station) or "flat" (``flat_drones``,
    spawned here; the station runs with ``--no-spawn``).
    """
    fleet = load_fleet(path)
    out = io.StringIO()
    t0 = time.monotonic()
    c0 = os.times()
    children = ChildCpu()
    flat = None
    if source == "flat":
        flat = subprocess.Popen(
            [
                sys.executable,
                __file__,
                "--flat-drones",
                str(path),
                "--state-hz",
                str(fleet.sim.state_rate_hz),
            ]  # fmt: skip
        )
    try:
        summary, runner = run_station(
            fleet,
            UpOptions(
                duration_s=seconds,
                log_dir=log_dir,
                sim_procs=1,
                state_timeout_s=60.0,
                record=record,
                spawn=source == "simproc",
            ),  # fmt: skip
            Console(out, live=False),
        )
    finally:
        if flat is not None:
            flat.terminate()
            flat.wait(10.0)
    wall_s = time.monotonic() - t0
    t1 = os.times()
    child_cpu = children.close()
    if os.environ.get("BENCH_VERBOSE"):
        print(out.getvalue(), file=sys.stderr)
    lat = np.concatenate(runner.latency_ms) if runner.latency_ms else np.zeros(1)
    mcap = Path(summary.log_path) if summary.log_path else None
    return {
        "ticks": summary.ticks,
        "overruns": summary.overruns,
        "missed_deadlines": summary.overruns,
        "tick_work_ms": stats_ms(np.array(runner.tick_ms)),
        "sections_ms": {k: stats_ms(np.array(v)) for k, v in runner.section_ms.items()},
        "tick_to_last_publish_ms": stats_ms(np.array(runner.publish_ms)),
        "pose_to_setpoint_ms": stats_ms(lat),
        "final_modes": {m: summary.final_modes.count(m) for m in set(summary.final_modes)},
        "worst_rms_err_cm": round(100 * float(np.nanmax(summary.rms_err_m)), 2),
        "faulted_drones": sum(1 for f in summary.faults if f),
        "mcap_mb": round(mcap.stat().st_size / 1e6, 2) if mcap else None,
        "run_s": round(wall_s, 1),
        # CPU seconds per second of the run: the station process (loop, Zenoh threads, law
        # loading) and its children (the simulator process and the recording process)
        "cpu_station": round((t1.user + t1.system - c0.user - c0.system) / wall_s, 2),
        "cpu_children": {k: round(v / wall_s, 2) for k, v in child_cpu.items()},
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", default="4,100,1000")
    ap.add_argument("--seconds", type=float, default=10.0, help="flight before landing (e2e)")
    ap.add_argument("--horizon", type=int, default=30)
    ap.add_argument("--step-ticks", type=int, default=200)
    ap.add_argument("--no-e2e", action="store_true")
    ap.add_argument("--no-record", action="store_true", help="e2e without the MCAP recording")
    ap.add_argument("--state-hz", type=float, help="simulator state rate (default by size)")
    ap.add_argument("--source", default="simproc,flat", help="drone processes: simproc, flat")
    ap.add_argument("--flat-drones", metavar="FLEET", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.flat_drones:
        flat_drones(args.flat_drones, args.state_hz or 20.0)
        return
    sizes = [int(s) for s in args.sizes.split(",")]
    result: dict = {"horizon": args.horizon, "cpus": os.cpu_count(), "fleets": {}}
    with tempfile.TemporaryDirectory(prefix="bench-station-") as tmp:
        for n in sizes:
            state_hz = args.state_hz or (100.0 if n <= 4 else 50.0 if n <= 100 else 20.0)
            path = Path(tmp) / f"fleet{n}.yaml"
            doc = fleet_doc(n, free_port(), args.horizon, state_hz, hold_s=args.seconds + 10.0)
            path.write_text(yaml.safe_dump(doc, sort_keys=False))
            fleet = load_fleet(path)
            t0 = time.perf_counter()
            controller = build_controller(fleet, build_mission(fleet))
            entry: dict = {"state_hz": state_hz, "controller_build_s": time.perf_counter() - t0}
            entry["step"] = bench_step(fleet, controller, args.step_ticks)
            if not args.no_e2e:
                for source in args.source.split(","):
                    entry[f"e2e_{source}"] = bench_e2e(
                        path, args.seconds, Path(tmp) / f"logs{n}-{source}",
                        record=not args.no_record, source=source,
                    )  # fmt: skip
            result["fleets"][str(n)] = entry
            print(f"{n} drones done", file=sys.stderr, flush=True)
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()

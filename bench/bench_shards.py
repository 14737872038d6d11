"""Scale over shards: N simulated drones split over K shards, on one machine or on namespaced
hosts (prints one JSON line per run and a table; not a timed test).

    python bench/bench_shards.py --sizes 40,400 --shards 2 --duration 15       # one machine
    sudo .venv/bin/python bench/bench_shards.py --where netns --sizes 400 --shards 2

``--where local``: one machine. The bench writes a fleet file (``bench_scale.fleet_text``: drones
on a 0.6 m grid hovering at 0.5 m) with a ``shards`` section (K shards ``s0``..., the drones
split evenly in id order) and runs ``station up --fleet F --sim-procs 1 --duration D``: the
launcher starts one ``station up --shard`` child per shard, each with one simulator process and
its recorder child, sends the fleet-wide start, and the fleet-wide land D s later.

``--where netns``: 2K hosts as Linux network namespaces (root and ``ip netns``), joined by veth
links to a bridge in one more namespace, as ``tests/runtime/test_netns_hosts.py`` builds them:
shard host ``s<k>`` (10.78.0.<k+1>) runs ``station up --shard s<k> --no-spawn`` (its router
listens on its loopback and on TLS; shards after the first connect to the first), simulator
host ``h<k>`` (10.78.0.<101+k>) runs ``station router --name h<k>`` (connected to every shard)
and ``python -m drones.simproc --router h<k>`` for shard k's drones. Every link between hosts
is TLS with a certificate made for the run, on top of a credentials file; traffic stays inside
the namespaces. The bench types ``start`` into shard s0's terminal once every shard reports
its drones, and ``land`` D s later (fleet-wide commands). The namespaces are deleted at the
end, also on failure and Ctrl-C; every process is stopped by its PID.

A monitor client per shard (read-only user, a child process of this script: connected to
shard k's router on one machine, to simulator host ``h<k>``'s router, inside that namespace,
on namespaced hosts) times the arrival of shard k's setpoint batches, on the path its
simulator gets them. Per shard and in total, it prints:

- missed deadlines / ticks / grid slots, over the whole log of each shard (waiting, flight,
  landing), and the flight's (from the take-off tick to the land command) ticks / grid slots
  and length: ticks and slots are equal when no tick was skipped, and a D s flight holds
  about 10 D ticks;
- tick work p50 / p99 / max (ms), ``/station/tick``, every tick;
- pose-to-setpoint latency p50 / p99 (ms), in flight: the stamp of the state each tick used
  (``/<drone>/input`` ``state_stamp_ns``) to the arrival of that tick's batch at the monitor;
- CPU per component (station, simulator, recorder, router: ``station router`` processes of the
  simulator hosts; on one machine the shards' stations are the routers) in microseconds per
  drone per tick in flight, from ``/proc/<pid>/stat`` (``bench_scale.CpuWatch``), and the
  cores they keep busy: a shard's host (station + recorder) and its simulator's host
  (simulator + router), what one core per shard must carry;
- states recorded / sent: the states in each shard's logged frames, and the states of the
  frames its simulator numbered (``seq``) between the first and the last logged (equal when
  none was lost; with ``--decimation D`` about sent / D are recorded);
- the 1-minute load average before and after the run.

Fleets above ``station.config.MAX_DRONES`` are refused by the fleet file's validation; lower
``--state-rate`` (states per drone per second) to let large fleets start at all.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from array import array
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

from bench_scale import BatchClock, CpuWatch, fleet_text, loadavg  # noqa: E402

from station.config import ZenohSettings, load_fleet  # noqa: E402
from station.io.mcap_read import iter_raw  # noqa: E402

PERIOD_S = 0.1
"""The station's control period (``controller.ts_s`` of ``fleet_text``'s fleets)."""
SUBNET = "10.78.0"
"""The namespaced hosts' addresses (the netns test uses 10.77.0.0/24: both can run at once)."""
PEER_PORT = 7448  # between hosts, TLS
LOCAL_PORT = 7447  # each host's own loopback
LOCAL = f"tcp/127.0.0.1:{LOCAL_PORT}"
COMPONENTS = ("station", "simulator", "recorder", "router")
START_TIMEOUT_S = 300.0
"""Default ``--start-timeout``: how long a run may take to plan, load its laws and hear every
drone (s); large fleets plan for longer (every shard checks the whole fleet's plan)."""


# --- the fleet ------------------------------------------------------------------------------


def split(ids: Sequence[str], k: int) -> list[list[str]]:
    """``ids`` in ``k`` consecutive parts whose sizes differ by at most one."""
    bounds = np.linspace(0, len(ids), k + 1).round().astype(int)
    return [list(ids[a:b]) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]


def shard_names(k: int) -> list[str]:
    return [f"s{j}" for j in range(k)]


def worker_of(drones: Sequence[str]) -> str:
    """A shard's lone simulator process (``station.runtime.shards.shard_workers``' rule)."""
    return f"sim-{drones[0]}"


def local_fleet(n: int, k: int, port: int, state_rate_hz: float, decimation: int,
                hold_s: float) -> tuple[str, dict[str, list[str]]]:  # fmt: skip
    """The fleet text of ``bench_scale`` with K shards (default routers: port + j)."""
    parts = dict(zip(shard_names(k), split([f"d{i}" for i in range(n)], k), strict=True))
    text = fleet_text(n, port, state_rate_hz, decimation, hold_s)
    rows = [f"  {s}: {{drones: [{', '.join(d)}]}}\n" for s, d in parts.items()]
    text += "shards:\n" + "".join(rows)
    return text, parts


def with_stale(text: str, stale_s: float | None) -> str:
    """``controller.stale_state_s`` set (None: the default): a fleet larger than the machine
    delivers its states late, and a state older than the limit is a fault."""
    if stale_s is None:
        return text
    return text.replace("controller: {horizon: 10}",
                        f"controller: {{horizon: 10, stale_state_s: {stale_s:g}}}", 1)  # fmt: skip


def shard_addr(j: int) -> str:
    return f"{SUBNET}.{j + 1}"


def sim_addr(j: int) -> str:
    return f"{SUBNET}.{101 + j}"


def netns_fleet(n: int, k: int, state_rate_hz: float, decimation: int, hold_s: float,
                tls: dict[str, str]) -> tuple[str, dict[str, list[str]]]:  # fmt: skip
    """The fleet text for 2K namespaced hosts: TLS between them, a credentials file."""
    parts = dict(zip(shard_names(k), split([f"d{i}" for i in range(n)], k), strict=True))
    text = fleet_text(n, LOCAL_PORT, state_rate_hz, decimation, hold_s)
    peer = [f"tls/{shard_addr(j)}:{PEER_PORT}" for j in range(k)]
    lines = [
        "security: {credentials_file: credentials.txt, allow_remote: true, "
        f"tls: {{ca_file: {tls['ca_file']}, cert_file: {tls['cert_file']}, "
        f"key_file: {tls['key_file']}}}}}",
        "shards:",
    ]
    for j, (s, drones) in enumerate(parts.items()):
        connect = f", connect: ['{peer[0]}']" if j else ""
        lines.append(f"  {s}: {{drones: [{', '.join(drones)}], zenoh: {{mode: router, "
                     f"listen: ['{LOCAL}', '{peer[j]}']{connect}}}}}")  # fmt: skip
    lines.append("routers:")
    for j in range(k):
        lines.append(f"  h{j}: {{mode: router, listen: ['{LOCAL}'], "
                     f"connect: [{', '.join(repr(p) for p in peer)}]}}")  # fmt: skip
    return text + "\n".join(lines) + "\n", parts


def free_ports(k: int) -> int:
    """A base port with ``base .. base + k - 1`` free on 127.0.0.1 (shard j listens on base + j)."""
    for _ in range(100):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            base = int(s.getsockname()[1])
        if base + k > 65535:
            continue
        try:
            for p in range(base, base + k):
                with socket.socket() as t:
                    t.bind(("127.0.0.1", p))
        except OSError:
            continue
        return base
    raise SystemExit(f"no {k} consecutive free ports on 127.0.0.1")


# --- processes ------------------------------------------------------------------------------


class Child:
    """A process started by the bench, its output in a file and read line by line."""

    def __init__(self, name: str, argv: list[str], out: Path, stdin: bool = False) -> None:
        self.name, self.out = name, out
        self.lines: list[str] = []
        self.cond = threading.Condition()
        self.proc = subprocess.Popen(
            argv, cwd=REPO, env={**os.environ, "PYTHONUNBUFFERED": "1"}, text=True,
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
            stdin=subprocess.PIPE if stdin else subprocess.DEVNULL,
            start_new_session=True,  # a Ctrl-C reaches the bench only: it stops them in order
        )  # fmt: skip
        self.pid = self.proc.pid
        self._file: IO[str] = open(out, "w")  # noqa: SIM115 (closed by the reader thread)
        self.reader = threading.Thread(target=self._read, daemon=True)
        self.reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self._file.write(line)
            with self.cond:
                self.lines.append(line.rstrip("\n"))
                self.cond.notify_all()
        self._file.close()
        with self.cond:
            self.cond.notify_all()

    def wait_line(self, pattern: str, timeout_s: float) -> re.Match[str]:
        rx = re.compile(pattern)

        def found() -> re.Match[str] | None:
            return next((m for m in map(rx.search, self.lines) if m), None)

        with self.cond:
            self.cond.wait_for(lambda: found() or self.proc.poll() is not None, timeout_s)
            hit = found()
        if hit is None:
            tail = "\n".join(self.lines[-15:])
            state = f"exited {self.proc.returncode}" if self.proc.poll() is not None else "running"
            raise RuntimeError(f"{self.name} ({state}): no line matching {pattern!r} within "
                               f"{timeout_s:g} s; its output ({self.out}):\n{tail}")  # fmt: skip
        return hit

    def send(self, line: str) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()

    def stop(self, sig: int = signal.SIGTERM, timeout_s: float = 30.0) -> None:
        """Signal by PID, wait, then SIGKILL. Idempotent."""
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.reader.join(5.0)


def started(pid: int) -> int | None:
    """A process's start time (clock ticks after boot: with the PID, its identity), or None."""
    try:
        return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[19])
    except (OSError, IndexError, ValueError):
        return None


@dataclass(frozen=True)
class Grandchild:
    """A process our children started (a shard of the launcher, a station's recorder), known
    by PID and start time: stopped only while that PID is still the same process."""

    pid: int
    start: int | None

    @classmethod
    def of(cls, pid: int) -> Grandchild:
        return cls(pid, started(pid))

    def stop(self, timeout_s: float = 30.0) -> None:
        """SIGTERM (a station lands), wait, then SIGKILL; nothing once it is gone."""
        for sig in (signal.SIGTERM, signal.SIGKILL):
            if self.start is None or started(self.pid) != self.start:
                return
            os.kill(self.pid, sig)
            deadline = time.monotonic() + timeout_s
            while started(self.pid) == self.start and time.monotonic() < deadline:
                time.sleep(0.1)


# --- the monitor client (a child process of the bench) --------------------------------------


def monitor_main(args: argparse.Namespace) -> int:
    """``--monitor``: time shard batches as a monitor client until SIGTERM; write them as JSON."""
    from station.io.bus import ZenohBus
    from station.io.security import client_security
    from station.messages import worker_setpoints_key

    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    fleet = load_fleet(args.fleet)
    tls = fleet.security.tls if fleet.security is not None else None
    settings = ZenohSettings(mode="client", listen=[], connect=[args.connect])
    clock = BatchClock()
    deadline = time.monotonic() + float(args.start_timeout)
    bus = None
    while bus is None and not stop.is_set():  # the shard's router may not listen yet
        try:
            bus = ZenohBus(settings, client_security(args.credentials, args.user, tls))
        except Exception:
            if time.monotonic() > deadline:
                raise
            stop.wait(0.2)
    if bus is None:
        return 1
    with bus:
        for w in args.workers.split(","):
            bus.subscribe(worker_setpoints_key(fleet.name, w), clock.on_batch)
        print("READY", flush=True)
        stop.wait()
    Path(args.out).write_text(json.dumps({"first": clock.first_arrival,
                                          "last": clock.last_arrival}))  # fmt: skip
    return 0


def read_clock(path: Path) -> BatchClock:
    clock = BatchClock()
    if path.exists():
        d = json.loads(path.read_text())
        clock.first_arrival = {int(k): v for k, v in d["first"].items()}
        clock.last_arrival = {int(k): v for k, v in d["last"].items()}
    return clock


def monitor_argv(fleet: Path, connect: str, credentials: Path, user: str, workers: list[str],
                 out: Path, start_timeout_s: float) -> list[str]:  # fmt: skip
    return [sys.executable, str(Path(__file__).resolve()), "--monitor", "--fleet", str(fleet),
            "--connect", connect, "--credentials", str(credentials), "--user", user,
            "--workers", ",".join(workers), "--out", str(out),
            "--start-timeout", f"{start_timeout_s:g}"]  # fmt: skip


# --- one shard's log ------------------------------------------------------------------------


def analyse_shard(log: Path, first: str, clock: BatchClock) -> dict[str, Any]:
    """The figures of one shard's log (``bench_scale.analyse``'s, per shard, and in flight).

    ``first``: the shard's first drone (its ``/<first>/setpoint`` records give each tick's
    seq, which its batches carry). Flight: from the first take-off mode record to the land
    command (``/station/command``).
    """
    ticks: list[tuple[int, float, bool]] = []  # stamp, work ms, overrun
    frame_states = 0
    seq_first: dict[str, int] = {}
    seq_last: dict[str, int] = {}
    chunk: dict[str, int] = {}  # per worker chunk: drones
    chunks_of: dict[str, set[str]] = {}
    # every fresh input: its tick's stamp and its state's stamp (flat int64 arrays: 10,000
    # drones x 600 ticks are 6 M samples)
    in_tick, in_state = array("q"), array("q")
    sp_seq: dict[int, int] = {}
    takeoff_ns: int | None = None
    land_ns: int | None = None
    wanted = (f"/{first}/setpoint", f"/{first}/mode", "/station/tick", "/station/command")
    for topic, _, data in iter_raw(log):
        # decode only what is counted: most records are other drones' references, poses and
        # setpoints (a 10,000-drone minute holds tens of millions)
        if not (topic in wanted or topic.endswith("/input") or topic.startswith("/@frames/")):
            continue
        msg = json.loads(data)
        if topic == "/station/tick":
            ticks.append((msg["stamp_ns"], msg["compute_ms"], bool(msg["overrun"])))
        elif topic.startswith("/@frames/"):
            frame_states += len(msg["drones"])
            w = topic + "/" + msg["drones"][0]  # one sequence per chunk of drones
            seq_first.setdefault(w, msg["seq"])
            seq_last[w] = msg["seq"]
            chunk[w] = len(msg["drones"])
            chunks_of.setdefault(topic, set()).add(w)
        elif topic.endswith("/input"):
            if not msg.get("dead_reckoned") and msg.get("state_stamp_ns"):
                in_tick.append(msg["stamp_ns"])
                in_state.append(msg["state_stamp_ns"])
        elif topic == f"/{first}/setpoint":
            sp_seq[msg["stamp_ns"]] = msg["seq"]
        elif topic == f"/{first}/mode" and msg["mode"] == "takeoff" and takeoff_ns is None:
            takeoff_ns = msg["stamp_ns"]
        elif topic == "/station/command" and msg["command"] == "land" and land_ns is None:
            land_ns = msg["stamp_ns"]
    t0 = takeoff_ns if takeoff_ns is not None else (ticks[0][0] if ticks else 0)
    t1 = land_ns if land_ns is not None else (ticks[-1][0] if ticks else 0)
    tick_of = np.frombuffer(in_tick, dtype=np.int64)
    state_of = np.frombuffer(in_state, dtype=np.int64)
    arrival_of = {  # tick stamp -> the arrival of its batch at the monitor (flight only)
        stamp: clock.last_arrival[seq]
        for stamp, seq in sp_seq.items()
        if t0 <= stamp < t1 and seq in clock.last_arrival
    }
    stamps = np.fromiter(arrival_of, dtype=np.int64, count=len(arrival_of))
    arrivals = np.fromiter(arrival_of.values(), dtype=np.int64, count=len(arrival_of))
    order = np.argsort(stamps)
    stamps, arrivals = stamps[order], arrivals[order]
    at = np.searchsorted(stamps, tick_of).clip(0, max(len(stamps) - 1, 0))
    timed = (stamps[at] == tick_of) if len(stamps) else np.zeros(len(tick_of), bool)
    lat_ms = (arrivals[at][timed] - state_of[timed]) / 1e6
    # a frame's seq counts the worker's frames over all its chunks
    sent = 0
    for ws in chunks_of.values():
        sent += sum(chunk[w] * ((seq_last[w] - seq_first[w]) // len(ws) + 1) for w in ws)
    work = np.array([w for _, w, _ in ticks]) if ticks else np.full(1, np.nan)
    flight = [t for t in ticks if t0 <= t[0] < t1]
    return {
        "ticks": len(ticks),
        "missed": sum(o for *_, o in ticks),
        # the first tick runs as the loop starts, off the grid that the next ones keep
        "ticks_span": slots([t for t, *_ in ticks[1:]]) + 1 if ticks else 0,
        "flight_s": (t1 - t0) / 1e9,
        "flight_ticks": len(flight),
        # the grid slots from the flight's first tick to its last (equal when none was skipped)
        "flight_slots": slots([t for t, *_ in flight]),
        "flight_missed": sum(o for *_, o in flight),
        "flight_window_ns": [t0, t1],
        "tick_work_ms": [float(w) for w in work],
        "latency_samples_ms": lat_ms,
        "states_recorded": frame_states,
        "states_sent": sent,
    }


def slots(stamps_ns: Sequence[int]) -> int:
    """The grid slots consecutive ticks span: 1 per gap of about a period, 2 per gap of about
    two (a tick skipped), ... (the loop moves its grid by at most half a state period at a
    time onto the states' arrivals, ``ALIGN_EVERY_TICKS``: a gap stays within 1.5 periods)."""
    period_ns = PERIOD_S * 1e9
    gaps = (b - a for a, b in zip(stamps_ns[:-1], stamps_ns[1:], strict=True))
    return sum(max(1, round(g / period_ns)) for g in gaps) + 1 if len(stamps_ns) else 0


def pct(values: Sequence[float] | np.ndarray, q: float) -> float:
    return float(np.percentile(values, q)) if len(values) else float("nan")


def figures(parts: list[dict[str, Any]]) -> dict[str, Any]:
    """Tick work and latency percentiles over one or several shards' samples."""
    work = [w for p in parts for w in p["tick_work_ms"]]
    lat = np.concatenate([p["latency_samples_ms"] for p in parts]) if parts else np.zeros(0)
    return {
        "ticks": sum(p["ticks"] for p in parts),
        "ticks_span": sum(p["ticks_span"] for p in parts),
        "missed": sum(p["missed"] for p in parts),
        "flight_ticks": sum(p["flight_ticks"] for p in parts),
        "flight_slots": sum(p["flight_slots"] for p in parts),
        "flight_missed": sum(p["flight_missed"] for p in parts),
        "tick_ms": {"p50": pct(work, 50), "p99": pct(work, 99), "max": max(work, default=np.nan)},
        "latency_ms": {"p50": pct(lat, 50), "p99": pct(lat, 99), "samples": len(lat)},
        "states_recorded": sum(p["states_recorded"] for p in parts),
        "states_sent": sum(p["states_sent"] for p in parts),
    }


# --- CPU ------------------------------------------------------------------------------------


@dataclass
class Watched:
    """A CpuWatch on one process tree and how its components count: the watched root is
    always ``station`` in CpuWatch's terms; a simulator or router root is renamed."""

    watch: CpuWatch
    rename: dict[str, str] = field(default_factory=dict)

    def between(self, t0_ns: int, t1_ns: int) -> tuple[dict[str, float], float]:
        got = self.watch.between(t0_ns, t1_ns)
        window_s = getattr(self.watch, "window_ns", 0) / 1e9
        out: dict[str, float] = {}
        for k, v in got.items():  # a renamed root and CpuWatch's own name for it add up
            name = self.rename.get(k, k)
            out[name] = out.get(name, 0.0) + v
        return out, window_s


def cpu_us(watched: list[Watched], window_ns: Sequence[int], drones: int) -> dict[str, float]:
    """CPU microseconds per drone per tick per component, over the flight window."""
    out = {c: 0.0 for c in COMPONENTS}
    seen: set[str] = set()
    for w in watched:
        cpu, window_s = w.between(window_ns[0], window_ns[1])
        ticks = max(1, round(window_s / PERIOD_S))
        for comp, s in cpu.items():
            if comp in out:
                out[comp] += 1e6 * s / (drones * ticks)
                seen.add(comp)
    return {c: (out[c] if c in seen else float("nan")) for c in COMPONENTS}


def cores(cpu: dict[str, float], drones: int) -> dict[str, float]:
    """Cores busy in flight (CPU s per s) on a shard's host (station + recorder) and on its
    simulator's host (simulator + router: on one machine, the station is the router)."""

    def busy(*comps: str) -> float:
        return float(np.nansum([cpu[c] for c in comps])) * drones * 1e-6 / PERIOD_S

    return {"shard_host": busy("station", "recorder"), "sim_host": busy("simulator", "router")}


def cpu_total(per_shard: dict[str, dict[str, float]], sizes: dict[str, int]) -> dict[str, float]:
    """Fleet-wide CPU per drone per tick: the shards' figures weighted by their drones."""
    n = sum(sizes.values())
    return {c: float(np.nansum([per_shard[s][c] * sizes[s] for s in per_shard]) / n)
            if any(not np.isnan(per_shard[s][c]) for s in per_shard) else float("nan")
            for c in COMPONENTS}  # fmt: skip


# --- one machine ----------------------------------------------------------------------------


def run_local(n: int, k: int, args: argparse.Namespace, tmp: Path) -> dict[str, Any]:
    fleet_path = tmp / "fleet.yaml"
    text, parts = local_fleet(n, k, free_ports(k), args.state_rate, args.decimation,
                              args.duration + 60)  # fmt: skip
    text = with_stale(text, args.stale_state_s)
    fleet_path.write_text(text)
    fleet = load_fleet(fleet_path)
    creds = tmp / "creds"
    station = Child("station up", [
        sys.executable, "-m", "station.cli.main", "up", "--fleet", str(fleet_path), "--duration",
        f"{args.duration:g}", "--sim-procs", "1", "--log-dir", str(tmp / "logs"),
        "--credentials-dir", str(creds), "--state-timeout", f"{args.start_timeout:g}"],
        tmp / "station-up.out")  # fmt: skip
    monitors: dict[str, Child] = {}
    watched: dict[str, list[Watched]] = {}
    extra: list[Grandchild] = []
    try:
        for s in parts:
            m = station.wait_line(rf"^shard {s} \(.*\): pid (\d+)", args.start_timeout)
            extra.append(Grandchild.of(int(m.group(1))))
            watched[s] = [Watched(CpuWatch(int(m.group(1))))]  # station, simulator, recorder
        deadline = time.monotonic() + args.start_timeout
        while not (creds / "monitor.credentials").exists():
            if station.proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError("station up ended before writing its credentials:\n"
                                   + "\n".join(station.lines[-15:]))  # fmt: skip
            time.sleep(0.1)
        for s, drones in parts.items():
            (connect,) = [e for e in fleet.shard_zenoh(s).listen if "127.0.0.1" in e]
            argv = monitor_argv(fleet_path, connect, creds / "monitor.credentials", "monitor",
                                [worker_of(drones)], tmp / f"clock-{s}.json",
                                args.start_timeout)  # fmt: skip
            monitors[s] = Child(f"monitor {s}", argv, tmp / f"monitor-{s}.out")
        for mon in monitors.values():
            mon.wait_line(r"^READY", args.start_timeout)
        station.wait_line(r"^fleet-wide start sent", args.start_timeout)
        code = station.proc.wait(args.duration + 600.0)
    finally:
        station.stop(signal.SIGINT, 60.0)  # the launcher lands every shard on SIGINT
        for mon in monitors.values():
            mon.stop()
        for g in extra:  # shards the launcher left behind (it stops them itself)
            g.stop()
    logs = {s: next((tmp / "logs").glob(f"*-{s}.mcap")) for s in parts}
    return {"exit": {"station up": code}, "parts": parts, "logs": logs,
            "clocks": {s: read_clock(tmp / f"clock-{s}.json") for s in parts},
            "watched": watched}  # fmt: skip


# --- namespaced hosts -----------------------------------------------------------------------


def _ip(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)


def netns_unavailable() -> str:
    """Why namespaced hosts cannot be made here ("" when they can)."""
    if shutil.which("ip") is None:
        return "needs the ip command (iproute2)"
    if os.geteuid() != 0:
        return "needs root to create network namespaces"
    return ""


class Hosts:
    """Shard hosts ``s<k>`` and simulator hosts ``h<k>`` as namespaces on a bridge namespace
    (``tests/runtime/test_netns_hosts.py``'s ``Hosts``, for any K); ``close()`` deletes them."""

    def __init__(self, k: int) -> None:
        self.tag = f"{os.getpid() % 100000:05d}"
        self.addr = {f"s{j}": shard_addr(j) for j in range(k)}
        self.addr.update({f"h{j}": sim_addr(j) for j in range(k)})
        self.switch = f"b4s-{self.tag}-sw"
        self.ns = {h: f"b4s-{self.tag}-{h}" for h in self.addr}
        self.made: list[str] = []

    def run(self, *args: str) -> None:
        r = _ip(*args)
        if r.returncode != 0:
            raise RuntimeError(f"ip {' '.join(args)}: {r.stderr.strip()}")

    def up(self) -> Hosts:
        try:
            for ns in (self.switch, *self.ns.values()):
                self.run("netns", "add", ns)
                self.made.append(ns)
                self.run("-n", ns, "link", "set", "lo", "up")
            self.run("-n", self.switch, "link", "add", "br0", "type", "bridge")
            self.run("-n", self.switch, "link", "set", "br0", "up")
            for h, ns in self.ns.items():
                inside, outside = f"e{self.tag}{h}", f"b{self.tag}{h}"  # <= 15 characters
                self.run("link", "add", inside, "type", "veth", "peer", "name", outside)
                self.run("link", "set", inside, "netns", ns)
                self.run("link", "set", outside, "netns", self.switch)
                self.run("-n", self.switch, "link", "set", outside, "master", "br0")
                self.run("-n", self.switch, "link", "set", outside, "up")
                self.run("-n", ns, "addr", "add", f"{self.addr[h]}/24", "dev", inside)
                self.run("-n", ns, "link", "set", inside, "up")
        except BaseException:
            self.close()
            raise
        return self

    def argv(self, host: str, *argv: str) -> list[str]:
        return ["ip", "netns", "exec", self.ns[host], *argv]

    def close(self) -> None:
        for ns in reversed(self.made):  # deleting a namespace deletes its veth ends
            _ip("netns", "del", ns)
        self.made.clear()


def make_tls(directory: Path, addresses: Sequence[str]) -> dict[str, str]:
    """A CA for the run and one certificate naming every host's address (all hosts share it)."""

    def openssl(*args: str) -> None:
        subprocess.run(["openssl", *args], cwd=directory, check=True, capture_output=True,
                       timeout=60)  # fmt: skip

    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    openssl("req", "-x509", *ec, "-keyout", "ca.key", "-out", "ca.pem", "-days", "2",
            "-subj", "/CN=bench-ca")  # fmt: skip
    openssl("req", *ec, "-keyout", "key.pem", "-out", "cert.csr", "-subj", "/CN=swarm-host")
    sans = ",".join(f"IP:{a}" for a in (*addresses, "127.0.0.1"))
    (directory / "ext.cnf").write_text(f"subjectAltName={sans}\nbasicConstraints=CA:FALSE\n"
                                       "extendedKeyUsage=serverAuth,clientAuth\n")  # fmt: skip
    openssl("x509", "-req", "-in", "cert.csr", "-CA", "ca.pem", "-CAkey", "ca.key",
            "-CAcreateserial", "-out", "cert.pem", "-days", "2", "-extfile", "ext.cnf")  # fmt: skip
    os.chmod(directory / "key.pem", 0o600)
    return {"ca_file": "ca.pem", "cert_file": "cert.pem", "key_file": "key.pem"}


def run_netns(n: int, k: int, args: argparse.Namespace, tmp: Path) -> dict[str, Any]:
    why = netns_unavailable()
    if why:
        raise SystemExit(f"--where netns {why}")
    hosts = Hosts(k)
    tls = make_tls(tmp, list(hosts.addr.values()))
    fleet_path = tmp / "fleet.yaml"
    text, parts = netns_fleet(n, k, args.state_rate, args.decimation, args.duration + 60, tls)
    text = with_stale(text, args.stale_state_s)
    workers = {s: worker_of(d) for s, d in parts.items()}
    creds = tmp / "credentials.txt"
    users = ["station", *workers.values(), "operator", "monitor"]
    creds.write_text("".join(f"{u}:{u}-password-{os.urandom(8).hex()}\n" for u in users))
    creds.chmod(0o600)
    fleet_path.write_text(text)
    load_fleet(fleet_path)  # a bad fleet fails here, before any namespace
    py = sys.executable
    children: dict[str, Child] = {}
    watched: dict[str, list[Watched]] = {s: [] for s in parts}
    extra: list[Grandchild] = []
    codes: dict[str, int | None] = {}

    def start(name: str, host: str, *argv: str, stdin: bool = False) -> Child:
        children[name] = Child(name, hosts.argv(host, py, *argv), tmp / f"{name}.out", stdin)
        return children[name]

    hosts.up()
    try:
        for j, s in enumerate(parts):
            r = start(f"router-h{j}", f"h{j}", "-m", "station.cli.main", "router", "--fleet",
                      str(fleet_path), "--name", f"h{j}", "--sim-procs", "1")  # fmt: skip
            watched[s].append(Watched(CpuWatch(r.pid), {"station": "router"}))
        for s in parts:  # shard s0 first: the others connect to it
            st = start(s, s, "-m", "station.cli.main", "up", "--fleet", str(fleet_path),
                       "--shard", s, "--no-spawn", "--sim-procs", "1", "--state-timeout",
                       f"{args.start_timeout:g}", "--log-dir", str(tmp / "logs"),
                       stdin=True)  # fmt: skip
            watched[s].append(Watched(CpuWatch(st.pid)))  # station, its recorder
            st.wait_line(r"^station: fleet ", args.start_timeout)  # its router is up
            m = st.wait_line(r"^recording \S+ \(pid (\d+)\)", 60.0)
            extra.append(Grandchild.of(int(m.group(1))))
        for j in range(k):
            children[f"router-h{j}"].wait_line(rf"^router h{j} of fleet", 60.0)
        for j, (s, drones) in enumerate(parts.items()):
            sim = start(f"sim-h{j}", f"h{j}", "-m", "drones.simproc", "--fleet",
                        str(fleet_path), "--drones", ",".join(drones), "--worker", workers[s],
                        "--router", f"h{j}")  # fmt: skip
            watched[s].append(Watched(CpuWatch(sim.pid), {"station": "simulator"}))
            argv = monitor_argv(fleet_path, LOCAL, creds, "monitor", [workers[s]],
                                tmp / f"clock-{s}.json", args.start_timeout)  # fmt: skip
            start(f"monitor-{s}", f"h{j}", *argv[1:])  # start() puts the interpreter first
        for s, drones in parts.items():
            children[s].wait_line(rf"all {len(drones)} drones reported; waiting for start",
                                  args.start_timeout)  # fmt: skip
            children[f"monitor-{s}"].wait_line(r"^READY", 60.0)
        first = children["s0"]
        first.send("start")  # typed into shard s0's terminal: fleet-wide
        # applied on the grid tick >= 0.3 s after its stamp (START_LEAD_S): fly D s from there
        time.sleep(args.duration + 0.35)
        first.send("land")
        for s in parts:
            try:
                codes[s] = children[s].proc.wait(120.0)
            except subprocess.TimeoutExpired:
                codes[s] = None
    finally:
        for s in parts:  # stations first: SIGTERM lands their drones
            if s in children:
                children[s].stop(signal.SIGTERM, 60.0)
        for name, c in children.items():
            if name not in parts:
                c.stop()
        for g in extra:  # a recorder whose station was killed
            g.stop(5.0)
        hosts.close()
    logs = {s: next((tmp / "logs").glob(f"*-{s}-*.mcap")) for s in parts}
    return {"exit": codes, "parts": parts, "logs": logs,
            "clocks": {s: read_clock(tmp / f"clock-{s}.json") for s in parts},
            "watched": watched}  # fmt: skip


# --- a run ----------------------------------------------------------------------------------


def run_one(n: int, k: int, args: argparse.Namespace) -> dict[str, Any]:
    tmp = Path(tempfile.mkdtemp(prefix=f"bench-shards-{args.where}-{n}x{k}-"))
    load_before = loadavg()
    try:
        got = (run_local if args.where == "local" else run_netns)(n, k, args, tmp)
        watches = [w.watch for ws in got["watched"].values() for w in ws]
        for w in watches:
            w.totals()  # stops the sampling thread
        load_after = loadavg()
        failed = {name: code for name, code in got["exit"].items() if code != 0}
        if failed:  # the figures still count: the logs say what happened
            print(f"bench_shards: {args.where} {n}x{k}: exit statuses {failed} "
                  f"(None: did not exit in time)", file=sys.stderr)  # fmt: skip
        shards: dict[str, Any] = {}
        parts_of: list[dict[str, Any]] = []
        cpu_of: dict[str, dict[str, float]] = {}
        for s, drones in got["parts"].items():
            a = analyse_shard(got["logs"][s], drones[0], got["clocks"][s])
            parts_of.append(a)
            cpu_of[s] = cpu_us(got["watched"][s], a["flight_window_ns"], len(drones))
            shards[s] = {"drones": len(drones), **figures([a]),
                         "flight_s": a["flight_s"],
                         "cpu_us_per_drone_tick": cpu_of[s],
                         "cores": cores(cpu_of[s], len(drones))}  # fmt: skip
        sizes = {s: len(d) for s, d in got["parts"].items()}
        cpu_all = cpu_total(cpu_of, sizes)
        total = {"drones": n, **figures(parts_of), "cpu_us_per_drone_tick": cpu_all,
                 "cores": {h: sum(shards[s]["cores"][h] for s in shards)
                           for h in ("shard_host", "sim_host")}}  # fmt: skip
        out = {"where": args.where, "n": n, "shards": k, "duration_s": args.duration,
               "state_rate_hz": args.state_rate, "decimation": args.decimation,
               "exit": got["exit"], "load_before": load_before, "load_after": load_after,
               "total": total, "per_shard": shards}  # fmt: skip
    finally:
        if args.keep:
            print(f"kept {tmp}", file=sys.stderr)
        else:
            shutil.rmtree(tmp, ignore_errors=True)
    if args.keep:
        out["dir"] = str(tmp)
    return out


def table(rows: list[dict[str, Any]]) -> str:
    head = (f"{'run':<16} {'shard':<6} {'drones':>6} {'load':>9} {'missed/ticks/slots':>19} "
            f"{'flight ticks/slots':>19} {'tick p50/p99/max ms':>20} {'lat p50/p99 ms':>14} "
            f"{'cpu us/drone/tick st/sim/rec/rtr':>34} {'cores sh/sim':>12} "
            f"{'recorded/sent':>21}")  # fmt: skip
    lines = [head]

    def num(x: float, w: int) -> str:
        return f"{'-':>{w}}" if np.isnan(x) else f"{x:>{w}.1f}"

    for r in rows:
        run = f"{r['where']} {r['n']}x{r['shards']}"
        load = f"{r['load_before']:>4.1f}-{r['load_after']:<4.1f}"
        for name, f in [*r["per_shard"].items(), ("all", r["total"])]:
            t, lat, c, u = f["tick_ms"], f["latency_ms"], f["cpu_us_per_drone_tick"], f["cores"]
            flight = f"{f['flight_ticks']}/{f['flight_slots']}" + (
                f" {f['flight_s']:.1f}s" if "flight_s" in f else ""
            )
            lines.append(
                f"{run:<16} {name:<6} {f['drones']:>6} {load:>9} "
                f"{f['missed']:>6}/{f['ticks']:>6}/{f['ticks_span']:<6} {flight:>19} "
                f"{num(t['p50'], 6)}/{num(t['p99'], 6)}/{num(t['max'], 6)} "
                f"{num(lat['p50'], 6)}/{num(lat['p99'], 7)} "
                f"{num(c['station'], 8)}/{num(c['simulator'], 8)}/{num(c['recorder'], 7)}/"
                f"{num(c['router'], 7)} {u['shard_host']:>6.2f}/{u['sim_host']:<5.2f} "
                f"{f['states_recorded']:>10}/{f['states_sent']:<10}"
            )  # fmt: skip
    return "\n".join(lines)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--where", choices=("local", "netns"), default="local",
                   help="local: one machine; netns: namespaced hosts (root)")  # fmt: skip
    p.add_argument("--sizes", default="40,400", help="fleet sizes, comma-separated")
    p.add_argument("--shards", default="2", help="shard counts, comma-separated")
    p.add_argument("--duration", type=float, default=60.0, help="seconds of flight per run")
    p.add_argument("--state-rate", type=float, default=100.0, help="sim states per s per drone")
    p.add_argument("--decimation", type=int, default=1, help="recording.state_decimation")
    p.add_argument("--stale-state-s", type=float, default=None,
                   help="controller.stale_state_s (default: the fleet default, 0.3 s)")  # fmt: skip
    p.add_argument("--keep", action="store_true", help="keep each run's directory (logs)")
    p.add_argument("--start-timeout", type=float, default=START_TIMEOUT_S, metavar="S",
                   help="how long a run may take to plan and hear every drone (s)")  # fmt: skip
    # the monitor child (started by the bench itself)
    p.add_argument("--monitor", action="store_true", help=argparse.SUPPRESS)
    for opt in ("--fleet", "--connect", "--credentials", "--user", "--workers", "--out"):
        p.add_argument(opt, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.monitor:
        return monitor_main(args)

    def interrupted(sig: int, _frame: object) -> None:
        for other in (signal.SIGINT, signal.SIGTERM):  # once: the clean-up must not be cut
            signal.signal(other, signal.SIG_IGN)
        raise KeyboardInterrupt(f"signal {sig}")

    for sig in (signal.SIGINT, signal.SIGTERM):  # (SIGINT too: a background job ignores it)
        signal.signal(sig, interrupted)  # the runs' finally blocks clean up
    rows = []
    for k in [int(s) for s in args.shards.split(",")]:
        for n in [int(s) for s in args.sizes.split(",")]:
            r = run_one(n, k, args)
            rows.append(r)
            print(json.dumps(r), flush=True)
    print()
    print(table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Scale on one machine: ``station up`` with N simulated drones, station, simulator and recorder
as real processes (prints one table and one JSON line per fleet size; not a timed test).

    python bench/bench_scale.py                       # 4, 100, 1000 drones, 60 s each
    python bench/bench_scale.py --sizes 100,1000 --duration 15

Per fleet size, the bench writes a fleet file into a temporary directory (drones on a 0.6 m
grid, each hovering at 0.5 m above its start, one simulator process: its states arrive as
frames), runs ``station up --duration D`` as a child process, and joins the run as a
``monitor`` client (read-only credentials) to time the setpoint batches as the workers receive
them. It prints:

- missed deadlines / ticks: ticks whose work ended after the next deadline, from the station's
  running count (``overruns_total`` of ``/station/tick``), and the ticks run, from their
  numbers (``seq``): a recorder that falls behind drops whole ticks' records, and those ticks
  count too (``ticks_logged`` in the JSON: the tick records in the log);
- tick work p50 / p99 / max (ms), from the same records;
- pose-to-setpoint latency p50 / p99 (ms): from the stamp of the state a tick used (the
  ``/<drone>/input`` record's ``state_stamp_ns``) to the arrival at the monitor client of the
  batch carrying that tick's setpoint (the simulator reads the same router): every drone of
  every tick with a fresh state;
- CPU per component (station, simulator, recorder) in microseconds per drone per tick, from
  ``/proc/<pid>/stat`` of each process sampled until it exits;
- states recorded vs sent: the states in the log's frames, and the states of the frames the
  simulator numbered (``seq``) between the first and the last one logged; equal when none
  was lost;
- simulator periods late / skipped: its running counts of periods that ended after the next
  deadline, and of deadlines that got no frame (late twice in a row), from its Status
  messages in the log (the highest of any of its drones: every Status carries the counts);
- the 1-minute load average before and after each run: the machine may be shared.

Fleets above ``station.config.MAX_DRONES`` are refused by the fleet file's validation.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from station.config import load_fleet  # noqa: E402
from station.io.bus import ZenohBus  # noqa: E402
from station.io.mcap_read import read_messages  # noqa: E402
from station.io.security import client_security  # noqa: E402
from station.messages import worker_setpoints_key  # noqa: E402

CLK_TCK = os.sysconf("SC_CLK_TCK")
_SEQ = re.compile(rb'"seq":(\d+)')
_SIM_LATE = re.compile(r"overruns=(\d+) skipped=(\d+)")


def fleet_text(n: int, port: int, state_rate_hz: float, decimation: int, hold_s: float) -> str:
    side = int(np.ceil(np.sqrt(n)))
    spacing = 0.6
    half = spacing * (side - 1) / 2
    drones, targets = [], []
    for k in range(n):
        x, y = -half + spacing * (k % side), -half + spacing * (k // side)
        drones.append(f"  - {{kind: sim, id: d{k}, initial_pos_m: [{x:.3f}, {y:.3f}, 0.0]}}")
        targets.append(f"d{k}: [{x:.3f}, {y:.3f}, 0.5]")
    lim = half + 2.0
    return "\n".join(
        [
            "name: scale",
            f"zenoh: {{mode: router, listen: ['tcp/127.0.0.1:{port}']}}",
            "controller: {horizon: 10}",
            f"workspace: {{lo_m: [{-lim:.2f}, {-lim:.2f}, 0.0], "
            f"hi_m: [{lim:.2f}, {lim:.2f}, 2.5]}}",
            "mission:",
            "  takeoff_height_m: 0.5",
            "  trajectory:",
            "    shape: setpoint",
            f"    hold_s: {hold_s:g}",
            "    targets_m: {" + ", ".join(targets) + "}",
            f"sim: {{state_rate_hz: {state_rate_hz:g}}}",
            f"recording: {{state_decimation: {decimation}}}",
            "drones:",
            *drones,
            "",
        ]
    )


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def loadavg() -> float:
    return float(Path("/proc/loadavg").read_text().split()[0])


class CpuWatch:
    """CPU seconds (user + system) of a process tree, by component, sampled until each exits."""

    def __init__(self, root: int) -> None:
        self.root = root
        self.last: dict[int, tuple[str, float]] = {}
        self.samples: list[tuple[int, dict[str, float]]] = []
        """(wall ns, CPU s per component of the processes alive then), every 0.2 s."""
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    @staticmethod
    def _component(pid: int, root: int) -> str | None:
        try:
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            return None
        if pid == root:
            return "station"
        if "drones.simproc" in cmd:
            return "simulator"
        if "multiprocessing" in cmd:
            return "recorder"
        return None

    def _tree(self) -> list[int]:
        out, todo = [], [self.root]
        while todo:
            pid = todo.pop()
            out.append(pid)
            try:
                kids = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
            except OSError:
                continue
            todo.extend(int(k) for k in kids)
        return out

    def _run(self) -> None:
        while not self.stop.wait(0.2):
            for pid in self._tree():
                comp = self._component(pid, self.root)
                if comp is None:
                    continue
                try:
                    f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
                except OSError:
                    continue
                self.last[pid] = (comp, (int(f[11]) + int(f[12])) / CLK_TCK)
            now: dict[str, float] = {"station": 0.0, "simulator": 0.0, "recorder": 0.0}
            for comp, cpu in self.last.values():
                now[comp] += cpu
            self.samples.append((time.time_ns(), now))

    def between(self, t0_ns: int, t1_ns: int) -> dict[str, float]:
        """CPU s per component spent between the samples nearest ``t0_ns`` and ``t1_ns``."""
        inside = [s for s in self.samples if t0_ns <= s[0] <= t1_ns]
        if len(inside) < 2:
            return {"station": np.nan, "simulator": np.nan, "recorder": np.nan}
        (a_ns, a), (b_ns, b) = inside[0], inside[-1]
        self.window_ns = b_ns - a_ns
        return {k: b[k] - a[k] for k in a}

    def totals(self) -> dict[str, float]:
        self.stop.set()
        self.thread.join(2.0)
        out: dict[str, float] = {"station": 0.0, "simulator": 0.0, "recorder": 0.0}
        for comp, cpu in self.last.values():
            out[comp] += cpu
        return out


class BatchClock:
    """Arrival wall time of every setpoint batch (by tick seq), seen as a monitor client."""

    def __init__(self) -> None:
        self.first_arrival: dict[int, int] = {}
        self.last_arrival: dict[int, int] = {}

    def on_batch(self, key: str, payload: bytes) -> None:
        t = time.time_ns()
        m = _SEQ.search(payload[:200])
        if m:
            seq = int(m.group(1))
            self.first_arrival.setdefault(seq, t)
            self.last_arrival[seq] = t


def run_one(n: int, duration_s: float, state_rate_hz: float, decimation: int,
            keep: Path | None) -> dict:  # fmt: skip
    tmp = Path(tempfile.mkdtemp(prefix=f"bench-scale-{n}-"))
    fleet_path = tmp / "fleet.yaml"
    fleet_path.write_text(fleet_text(n, free_port(), state_rate_hz, decimation, duration_s + 30))
    fleet = load_fleet(fleet_path)
    creds = tmp / "creds"
    load_before = loadavg()
    station = subprocess.Popen(
        [sys.executable, "-m", "station.cli.main", "up", "--fleet", str(fleet_path), "--duration",
         str(duration_s), "--sim-procs", "1", "--log-dir", str(tmp / "logs"),
         "--credentials-dir", str(creds), "--state-timeout", "120"],
        cwd=REPO, stdout=open(tmp / "station.out", "wb"), stderr=subprocess.STDOUT,
        stdin=subprocess.DEVNULL,
    )  # fmt: skip
    cpu = CpuWatch(station.pid)
    clock = BatchClock()
    bus = None
    try:
        deadline = time.monotonic() + 300.0
        while not (creds / "monitor.credentials").exists():  # the run's credentials appear
            if station.poll() is not None or time.monotonic() > deadline:
                raise SystemExit(f"station up ended early:\n{(tmp / 'station.out').read_text()}")
            time.sleep(0.1)
        time.sleep(0.5)  # the router starts listening right after writing them
        for _ in range(50):
            try:
                sec = client_security(creds / "monitor.credentials", "monitor")
                bus = ZenohBus(fleet.zenoh.client_of(), sec)
                break
            except Exception:
                if station.poll() is not None:
                    raise
                time.sleep(0.2)
        if bus is not None:
            bus.subscribe(worker_setpoints_key(fleet.name, "*"), clock.on_batch)
        code = station.wait(duration_s + 600.0)
    except BaseException:
        station.send_signal(signal.SIGINT)
        station.wait(60.0)
        raise
    finally:
        if bus is not None:
            bus.close()
    totals = cpu.totals()
    load_after = loadavg()
    (log,) = (tmp / "logs").glob("*.mcap")
    out = analyse(log, n, clock)
    if keep is not None:  # per tick and per 0.2 s, for a look at the tail
        timing = {"batch_arrival_ns": {"first": clock.first_arrival, "last": clock.last_arrival},
                  "cpu_samples": cpu.samples}  # fmt: skip
        (tmp / "timing.json").write_text(json.dumps(timing))
    out.update(n=n, exit=code, load_before=load_before, load_after=load_after,
               cpu_s_total=totals, state_rate_hz=state_rate_hz, decimation=decimation)  # fmt: skip
    # CPU in flight only (start-up: imports, planning, spawning, is not per tick): from the
    # first to the last batch seen, over the ticks in between
    seqs = sorted(clock.last_arrival)
    if len(seqs) > 10:
        t0, t1 = clock.last_arrival[seqs[5]], clock.last_arrival[seqs[-5]]
        flight = cpu.between(t0, t1)
        ticks = max(1, round(getattr(cpu, "window_ns", 0) / 1e8))  # 10 Hz ticks in the window
        out["cpu_us_per_drone_tick"] = {k: 1e6 * v / (n * ticks) for k, v in flight.items()}
        out["cpu_share_in_flight"] = {k: v / (ticks * 0.1) for k, v in flight.items()}
    else:
        out["cpu_us_per_drone_tick"] = {k: np.nan for k in totals}
    if keep is None:
        import shutil

        shutil.rmtree(tmp, ignore_errors=True)
    else:
        out["dir"] = str(tmp)
    return out


def analyse(log: Path, n: int, clock: BatchClock) -> dict:
    tick_ms, overrun, tick_seq, overruns_total = [], [], [], 0
    sections: dict[str, list[float]] = {}
    frame_states, seq_first, seq_last = 0, {}, {}
    sim_late = sim_skipped = 0  # simulator periods late, deadlines without a frame
    per_frame: dict[str, int] = {}
    lat_ms: list[float] = []
    inputs: dict[int, list[int]] = {}  # setpoint stamp -> state stamps used
    sp_seq: dict[int, int] = {}  # setpoint stamp -> tick seq
    for topic, _, msg in read_messages(log):
        if topic == "/station/tick":
            tick_ms.append(msg["compute_ms"])
            overrun.append(bool(msg["overrun"]))
            tick_seq.append(msg["seq"])
            overruns_total = max(overruns_total, msg["overruns_total"])
            for k, v in (msg.get("sections_ms") or {}).items():
                sections.setdefault(k, []).append(v)
        elif topic.startswith("/@frames/"):
            k = len(msg["drones"])
            frame_states += k
            w = topic + "/" + msg["drones"][0]  # one sequence per chunk of drones
            seq_first.setdefault(w, msg["seq"])
            seq_last[w] = msg["seq"]
            per_frame[w] = k
        elif topic.endswith("/input"):
            if not msg.get("dead_reckoned") and msg.get("state_stamp_ns"):
                inputs.setdefault(msg["stamp_ns"], []).append(msg["state_stamp_ns"])
        elif topic == "/d0/setpoint":
            sp_seq[msg["stamp_ns"]] = msg["seq"]
        elif topic.endswith("/status"):  # the simulator's running counts, in every Status
            m = _SIM_LATE.search(msg.get("detail") or "")
            if m:
                sim_late = max(sim_late, int(m.group(1)))
                sim_skipped = max(sim_skipped, int(m.group(2)))
    age_ms: list[float] = []  # state stamp -> the tick's setpoint stamp (before the publish)
    delivery_ms: list[float] = []  # setpoint stamp -> the batch's arrival
    for stamp, states in inputs.items():
        seq = sp_seq.get(stamp)
        arrival = clock.last_arrival.get(seq) if seq is not None else None
        if arrival is not None:
            lat_ms.extend((arrival - s) / 1e6 for s in states)
            age_ms.extend((stamp - s) / 1e6 for s in states)
            delivery_ms.append((arrival - stamp) / 1e6)
    # a frame's seq counts the worker's frames over all its chunks: the states sent between
    # the first and last logged frame are the frames numbered in between, chunk by chunk
    n_chunks = max(len(per_frame), 1)
    sent = sum(per_frame[w] * ((seq_last[w] - seq_first[w]) // n_chunks + 1) for w in per_frame)
    t = np.asarray(tick_ms) if tick_ms else np.zeros(1)
    lat = np.asarray(lat_ms) if lat_ms else np.full(1, np.nan)
    # a recorder that falls behind drops whole ticks' records: the ticks run and the missed
    # deadlines come from the tick numbers and the station's own running count, not the
    # records kept
    ticks_run = max(tick_seq) - min(tick_seq) + 1 if tick_seq else 0
    return {
        "ticks": ticks_run,
        "ticks_logged": len(tick_ms),
        "missed": max(int(np.sum(overrun)), overruns_total),
        "tick_ms": {
            "p50": float(np.percentile(t, 50)),
            "p99": float(np.percentile(t, 99)),
            "max": float(t.max()),
        },  # fmt: skip
        "latency_ms": {
            "p50": float(np.nanpercentile(lat, 50)),
            "p99": float(np.nanpercentile(lat, 99)),
            "samples": len(lat_ms),
            "state_age_p50": float(np.percentile(age_ms, 50)) if age_ms else np.nan,
            "state_age_p99": float(np.percentile(age_ms, 99)) if age_ms else np.nan,
            "delivery_p50": float(np.percentile(delivery_ms, 50)) if delivery_ms else np.nan,
            "delivery_p99": float(np.percentile(delivery_ms, 99)) if delivery_ms else np.nan,
        },  # fmt: skip
        "sections_ms": {
            k: {"p50": float(np.percentile(v, 50)), "p99": float(np.percentile(v, 99))}
            for k, v in sections.items()
        },  # fmt: skip
        "sim_periods_late": sim_late,
        "sim_periods_skipped": sim_skipped,
        "states_recorded": frame_states,
        "states_sent": sent,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sizes", default="4,100,1000", help="fleet sizes, comma-separated")
    p.add_argument("--duration", type=float, default=60.0, help="seconds of flight per size")
    p.add_argument("--state-rate", type=float, default=100.0, help="sim states per s per drone")
    p.add_argument("--decimation", type=int, default=1, help="recording.state_decimation")
    p.add_argument("--keep", action="store_true",
                   help="keep each run's directory (logs; timing.json: each batch's arrival, CPU "
                        "samples)")  # fmt: skip
    args = p.parse_args()
    rows = []
    for n in [int(s) for s in args.sizes.split(",")]:
        r = run_one(n, args.duration, args.state_rate, args.decimation,
                    Path("kept") if args.keep else None)  # fmt: skip
        rows.append(r)
        print(json.dumps(r), flush=True)
    print()
    print(f"{'drones':>6} {'load':>9} {'ticks':>6} {'missed':>6} {'tick p50/p99/max ms':>21} "
          f"{'lat p50/p99 ms':>15} {'cpu us/drone/tick st/sim/rec':>29} "
          f"{'recorded/sent':>17} {'sim late/skipped':>16}")  # fmt: skip
    for r in rows:
        c = r["cpu_us_per_drone_tick"]
        print(f"{r['n']:>6} {r['load_before']:>4.1f}-{r['load_after']:<4.1f} {r['ticks']:>6} "
              f"{r['missed']:>6} {r['tick_ms']['p50']:>6.1f}/{r['tick_ms']['p99']:>6.1f}/"
              f"{r['tick_ms']['max']:>6.1f} {r['latency_ms']['p50']:>7.1f}/"
              f"{r['latency_ms']['p99']:>6.1f} {c['station']:>9.1f}/{c['simulator']:>8.1f}/"
              f"{c['recorder']:>8.1f} {r['states_recorded']:>8}/{r['states_sent']:<8} "
              f"{r['sim_periods_late']:>8}/{r['sim_periods_skipped']:<7}")  # fmt: skip


if __name__ == "__main__":
    main()

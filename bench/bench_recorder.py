"""The recording process's work per tick: unpickle, expand, write (prints a table and one JSON
line per fleet size and compression; not a timed test).

    python bench/bench_recorder.py                          # 100 and 1000 drones, zstd lz4 none
    python bench/bench_recorder.py --sizes 1000 --ticks 100 --compression zstd

At 1,000 drones the recording process is the largest consumer of CPU in ``station up`` (see
``bench/bench_scale.py``). This bench runs its loop (``station.runtime.recording``'s
``_recorder_main``: ``pickle.loads`` of one tick's batch, ``expand``, ``Recorder.write_many``)
in this process on synthetic ticks shaped as a hovering fleet's: one simulator's frames (10
periods of 100 Hz a tick, 334 drones a frame), one ``StepRows`` (reference, setpoint, input of
every drone) and one ``PoseRows``. The numbers are random normals: the log compresses worse
than a real one, whose positions change slowly.

It prints, per tick: the CPU time (``time.process_time``) of each part, the messages written
and their cost in microseconds, the batch's pickled size, and the file's size per tick.
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from station.io.recorder import Recorder  # noqa: E402
from station.messages import MAX_FRAME_DRONES, FrameEncoder, StateFrame  # noqa: E402
from station.runtime.recording import ROWS_TOPIC, PoseRows, SentSetpoints, StepRows, expand  # noqa: E402

SENDER = "0123456789abcdef"
STATE_PERIODS_PER_TICK = 10  # 100 Hz states, 10 Hz ticks


def tick_batch(n: int, tick: int, rng: np.random.Generator) -> list[Any]:
    """One tick's records as the station hands them to the recording process."""
    ids = [f"d{k}" for k in range(n)]
    t_ns = 1_700_000_000_000_000_000 + tick * 100_000_000
    batch: list[Any] = []
    chunks = [tuple(ids[s : s + MAX_FRAME_DRONES]) for s in range(0, n, MAX_FRAME_DRONES)]
    encoders = [FrameEncoder(StateFrame, sender=SENDER, worker="sim", drones=c) for c in chunks]
    seq = tick * STATE_PERIODS_PER_TICK * len(chunks)
    for period in range(STATE_PERIODS_PER_TICK):
        stamp = t_ns - (STATE_PERIODS_PER_TICK - period) * 10_000_000
        for enc, c in zip(encoders, chunks, strict=True):
            seq += 1
            payload = enc.encode(rng.normal(size=(len(c), 7)), seq=seq, stamp_ns=stamp)
            batch.append(("/@frames/sim", payload, stamp + 1_000_000, "StateFrame", stamp))
    t_ref, t_sp, t_in = (
        [f"/{d}/{leaf}" for d in ids] for leaf in ("reference", "setpoint", "input")
    )
    sent = SentSetpoints(tick, t_ns, SENDER, ids, rng.normal(size=(n, 7)), ["track"] * n, {})
    rows = StepRows(
        (t_ref, t_sp, t_in), rng.normal(size=(n, 9)), rng.normal(size=(n, 10)),
        np.zeros(n, dtype=bool), sent, t_ns, np.full(n, t_ns - 3_000_000, dtype=np.int64), t_ns,
    )  # fmt: skip
    poses = PoseRows([f"/{d}/pose" for d in ids], np.full(n, t_ns - 3_000_000, dtype=np.int64),
                     rng.normal(size=(n, 3)), rng.normal(size=n), t_ns)  # fmt: skip
    batch.append((ROWS_TOPIC, rows, t_ns, "", None))
    batch.append((ROWS_TOPIC, poses, t_ns, "", None))
    return batch


def measure(n: int, ticks: int, compression: str, out_dir: str) -> dict[str, Any]:
    rng = np.random.default_rng(0)
    datas = [pickle.dumps(tick_batch(n, t, rng), protocol=pickle.HIGHEST_PROTOCOL)
             for t in range(ticks)]  # fmt: skip
    path = os.path.join(out_dir, f"bench-{n}-{compression}.mcap")
    cpu = {"unpickle": 0.0, "expand": 0.0, "write": 0.0}
    messages = 0
    with Recorder(path, {}, compression=compression) as recorder:
        for k, data in enumerate(datas):
            t0 = time.process_time()
            records = pickle.loads(data)
            t1 = time.process_time()
            records = expand(records)
            t2 = time.process_time()
            skipped = recorder.write_many(records)
            t3 = time.process_time()
            if skipped:
                raise RuntimeError(f"records not written: {skipped[:3]}")
            if k == 0:
                continue  # the first tick makes the 4n channels
            messages += len(records)
            cpu["unpickle"] += t1 - t0
            cpu["expand"] += t2 - t1
            cpu["write"] += t3 - t2
    size = os.path.getsize(path)
    os.unlink(path)
    timed = ticks - 1
    ms = {k: 1e3 * v / timed for k, v in cpu.items()}
    total = sum(ms.values())
    return {
        "n": n,
        "compression": compression,
        "ticks": timed,
        "ms_per_tick": {**ms, "total": total},
        "messages_per_tick": messages / timed,
        "us_per_message": 1e3 * total / (messages / timed),
        "us_per_drone_tick": 1e3 * total / n,
        "batch_bytes": len(datas[1]),
        "file_bytes_per_tick": size / ticks,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sizes", default="100,1000", help="fleet sizes, comma-separated")
    parser.add_argument("--ticks", type=int, default=60, help="ticks per measurement (>= 2)")
    parser.add_argument("--compression", default="zstd,lz4,none", help="comma-separated")
    args = parser.parse_args()
    if args.ticks < 2:
        parser.error("--ticks must be >= 2 (the first tick is not timed)")
    rows = []
    with tempfile.TemporaryDirectory() as out_dir:
        for n in [int(s) for s in args.sizes.split(",")]:
            for comp in args.compression.split(","):
                r = measure(n, args.ticks, comp, out_dir)
                print(json.dumps(r), flush=True)
                rows.append(r)
    print()
    print(f"{'drones':>6} {'comp':>5} {'unpickle':>9} {'expand':>8} {'write':>8} {'total ms':>9}"
          f" {'msgs':>6} {'us/msg':>7} {'us/drone':>9} {'file kB/tick':>13}")  # fmt: skip
    for r in rows:
        m = r["ms_per_tick"]
        print(f"{r['n']:>6} {r['compression']:>5} {m['unpickle']:>9.2f} {m['expand']:>8.2f} "
              f"{m['write']:>8.2f} {m['total']:>9.2f} {r['messages_per_tick']:>6.0f} "
              f"{r['us_per_message']:>7.2f} {r['us_per_drone_tick']:>9.1f} "
              f"{r['file_bytes_per_tick'] / 1e3:>13.1f}")  # fmt: skip


if __name__ == "__main__":
    main()

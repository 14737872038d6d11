"""MCAP recorder: round trip, finished on exceptions, periodic flush, SIGKILL and recovery."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from station import messages as m
from station.errors import StationError
from station.io import mcap_read
from station.io import recorder as rec

ROOT = Path(__file__).resolve().parents[2]
TIMEOUT_S = 10.0
METADATA = {"fleet": {"text": "name: t\ndrones: []\n"}, "laws": {"cf1": "sha256:abc"}}


def wait_for(predicate: Callable[[], bool], timeout_s: float = TIMEOUT_S) -> bool:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            return predicate()
        time.sleep(0.005)
    return True


def _state(seq: int) -> m.State:
    return m.State(
        seq=seq,
        stamp_ns=seq * 10_000_000,
        drone="cf1",
        pos_m=(0.1 * seq, 0.0, 1.0),
        vel_mps=(0.0, 0.2, 0.0),
        yaw_rad=0.01 * seq,
    )


def _setpoint(seq: int) -> m.Setpoint:
    return m.Setpoint(
        seq=seq,
        stamp_ns=seq,
        drone="cf1",
        thrust_mps2=9.81,
        roll_rad=0.01,
        pitch_rad=-0.01,
        yawrate_rad_s=0.0,
        v_mps2=(0.1, 0.0, 0.0),
        mode="tracking",
    )


def _complete(path: Path) -> bool:
    return path.read_bytes().endswith(rec.MCAP_MAGIC)


def test_round_trip_every_topic(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    expected: list[tuple[str, int, dict[str, object]]] = []
    with rec.Recorder(path, METADATA) as r:
        for k in range(50):
            t = 1_000_000_000 + k * 100_000_000
            rows: list[tuple[str, object, str]] = [
                ("/cf1/state", m.encode(_state(k)), "State"),  # wire bytes, verbatim
                ("/cf1/setpoint", m.encode(_setpoint(k)), "Setpoint"),
                (
                    "/cf1/reference",
                    rec.reference_record(t, np.array([1.0, 2.0, 3.0]), [0, 0, 0], (0, 0, 0.5)),
                    "Reference",
                ),
                ("/cf1/pose", rec.pose_record(t, (0.1 * k, 0.0, 1.0), 0.3), "foxglove.PoseInFrame"),
                ("/station/tick", rec.tick_record(t, k, 0.4, k == 3, int(k >= 3), 1), "Tick"),
            ]
            if k % 10 == 0:
                rows.append(("/cf1/mode", rec.mode_record(t, "tracking", "start"), "Mode"))
            for topic, msg, schema in rows:
                r.write(topic, msg, t, schema)  # type: ignore[arg-type]
                as_dict = json.loads(msg) if isinstance(msg, bytes) else msg
                expected.append((topic, t, json.loads(json.dumps(as_dict))))
        assert r.messages_written == len(expected)

    assert _complete(path)
    assert list(mcap_read.read_messages(path)) == expected
    assert mcap_read.read_metadata(path) == METADATA

    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None
    assert summary.statistics.message_count == len(expected)
    schemas = {s.name: s for s in summary.schemas.values()}
    assert set(schemas) == {
        "State",
        "Setpoint",
        "Reference",
        "foxglove.PoseInFrame",
        "Tick",
        "Mode",
    }
    assert {s.encoding for s in schemas.values()} == {"jsonschema"}
    assert {c.message_encoding for c in summary.channels.values()} == {"json"}
    assert json.loads(schemas["State"].data) == m.State.model_json_schema(mode="serialization")
    topics = sorted(c.topic for c in summary.channels.values())
    assert topics == sorted({t for t, _, _ in expected})


def test_record_builders_match_their_schemas() -> None:
    rec.ModeRecord.model_validate(rec.mode_record(5, "hold", "stale state"))
    rec.ReferenceRecord.model_validate(rec.reference_record(5, (1, 2, 3), (0, 0, 0), (0, 0, 0)))
    rec.TickRecord.model_validate(rec.tick_record(5, 1, 0.25, False, 0, 4))
    pose = rec.pose_record(1_500_000_001, np.array([1.0, 2.0, 3.0]), 0.0)
    assert pose["timestamp"] == {"sec": 1, "nsec": 500_000_001}
    assert pose["frame_id"] == "world"
    props = rec.POSE_IN_FRAME_SCHEMA["properties"]
    assert set(pose) == set(props)
    assert set(pose["pose"]) == set(props["pose"]["properties"])


@pytest.mark.parametrize("yaw", [-3.0, -1.0, 0.0, 0.5, 2.0, math.pi])
def test_yaw_quaternion(yaw: float) -> None:
    q = rec.yaw_quaternion(yaw)
    # Tolerance: a few ulps of double-precision trigonometry.
    assert math.isclose(math.hypot(q["x"], q["y"], q["z"], q["w"]), 1.0, rel_tol=1e-12)
    back = 2.0 * math.atan2(q["z"], q["w"])
    assert math.isclose(math.remainder(back - yaw, 2 * math.pi), 0.0, abs_tol=1e-12)


def test_file_is_finished_on_exception(tmp_path: Path) -> None:
    path = tmp_path / "boom.mcap"
    with pytest.raises(RuntimeError, match="boom"):
        with rec.Recorder(path, METADATA) as r:
            r.write("/cf1/state", m.encode(_state(1)), 1, "State")
            raise RuntimeError("boom")
    assert _complete(path)
    assert [t for t, _, _ in mcap_read.read_messages(path)] == ["/cf1/state"]


def test_misuse_is_reported(tmp_path: Path) -> None:
    r = rec.Recorder(tmp_path / "x.mcap")
    with pytest.raises(ValueError, match="unknown schema"):
        r.write("/a", {}, 0, "NoSuchSchema")
    r.write("/cf1/mode", rec.mode_record(0, "hold", ""), 0, "Mode")
    with pytest.raises(ValueError, match="has schema 'Mode'"):
        r.write("/cf1/mode", rec.tick_record(0, 0, 0, False, 0, 0), 0, "Tick")
    r.close()
    r.close()  # idempotent
    with pytest.raises(StationError, match="closed"):
        r.write("/cf1/mode", rec.mode_record(0, "hold", ""), 1, "Mode")
    with pytest.raises(ValueError):
        rec.Recorder(tmp_path / "y.mcap", compression="brotli")


def test_write_many_writes_the_good_records_and_returns_the_bad(tmp_path: Path) -> None:
    """The recording process's batch write: each bad record costs itself only."""
    path = tmp_path / "many.mcap"
    mode = rec.mode_record(5, "hold", "r")
    state = m.encode(_state(1))
    with rec.Recorder(path) as r:
        skipped = r.write_many(
            [
                ("/cf1/mode", mode, 10, "Mode", None),
                ("/cf1/x", mode, 11, "NoSuchSchema", None),  # unknown schema
                ("/cf1/state", state, 12, "State", 3),  # bytes, stored verbatim
                ("/cf1/mode", state, 13, "State", None),  # the topic has another schema
                ("/cf1/mode", {"stamp_ns": {1, 2}}, 14, "Mode", None),  # not JSON (a set)
                ("/cf1/state", bytearray(state), 15, "State", None),
                ("/cf1/mode", mode, 16, "Mode", None),
            ]
        )
        assert [(t, type(e)) for t, e in skipped] == [
            ("/cf1/x", ValueError), ("/cf1/mode", ValueError), ("/cf1/mode", TypeError)
        ]  # fmt: skip
        assert r.messages_written == 4
        with pytest.raises(ValueError, match="has schema 'Mode'"):  # write raises what it skips
            r.write("/cf1/mode", state, 17, "State")
        assert r.messages_written == 4
    got = [(t, lt, msg) for t, lt, msg in mcap_read.read_messages(path)]
    assert [(t, lt) for t, lt, _ in got] == [
        ("/cf1/mode", 10), ("/cf1/state", 12), ("/cf1/state", 15), ("/cf1/mode", 16)
    ]  # fmt: skip
    assert got[0][2] == mode and got[1][2] == json.loads(state) == got[2][2]
    with pytest.raises(StationError, match="closed"):
        r.write_many([("/cf1/mode", mode, 18, "Mode", None)])


def test_non_finite_values_are_stored_as_null(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    path = tmp_path / "nan.mcap"
    with rec.Recorder(path) as r:
        r.write("/cf1/reference", rec.reference_record(0, (math.nan, 0, 0), (0, 0, 0), (0, 0, 0)),
                0, "Reference")  # fmt: skip
    [(_, _, msg)] = list(mcap_read.read_messages(path))
    assert msg["pos_m"] == [None, 0.0, 0.0]
    assert "non-finite" in caplog.text


def test_idle_recorder_flushes_on_time(tmp_path: Path) -> None:
    """With no further writes, the timer still writes the open chunk within the interval."""
    path = tmp_path / "idle.mcap"
    with rec.Recorder(path, METADATA, flush_interval_s=0.2) as r:
        for k in range(3):
            r.write("/cf1/state", m.encode(_state(k)), k, "State")
        # The chunk is tiny (far below 64 KiB): only the timer can write it out.
        assert wait_for(lambda: len(list(mcap_read.read_messages(path))) == 3, timeout_s=2.0)
        assert mcap_read.read_metadata(path) == METADATA


CHILD = """
import sys, time
from station import messages as m
from station.io.recorder import Recorder
path, rate_hz = sys.argv[1], float(sys.argv[2])
with Recorder(path, {"fleet": {"text": "kill-test"}}) as r:  # default 64 KiB / 1 s
    t0 = time.monotonic_ns()
    seq = 0
    while True:
        now = time.monotonic_ns()
        msg = m.State(seq=seq, stamp_ns=now, drone="cf1", pos_m=(0.0, 0.0, 1.0),
                      vel_mps=(0.0, 0.0, 0.0), yaw_rad=0.0)
        r.write("/cf1/state", m.encode(msg), now, "State")
        print(seq, now - t0, flush=True)
        seq += 1
        time.sleep(1.0 / rate_hz)
"""


@pytest.mark.integration
def test_sigkill_loses_at_most_the_last_second_and_recovers(tmp_path: Path) -> None:
    path, fixed = tmp_path / "killed.mcap", tmp_path / "fixed.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(path), "400"],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    written: list[tuple[int, int]] = []  # (seq, ns since the child's start), as it reports
    enough = threading.Event()

    def follow() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            seq, t_ns = map(int, line.split())
            written.append((seq, t_ns))
            if t_ns >= 2_300_000_000:  # 2.3 s of writing: at least two flush intervals
                enough.set()

    reader = threading.Thread(target=follow, daemon=True)
    reader.start()
    try:
        assert enough.wait(TIMEOUT_S * 2), f"child too slow: {written[-1:]} {proc.poll()}"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(TIMEOUT_S)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.communicate(timeout=TIMEOUT_S)
    reader.join(TIMEOUT_S)
    last_seq, last_t_ns = written[-1]

    assert not _complete(path)
    seqs = [msg["seq"] for _, _, msg in mcap_read.read_messages(path)]
    assert seqs == list(range(len(seqs))), "what is read back is a gap-free prefix"
    assert seqs, "more than a second was written: something must be on disk"
    kept_t_ns = dict(written)[seqs[-1]]
    lost_s = (last_t_ns - kept_t_ns) / 1e9
    print(
        f"\n[bench] SIGKILL after {last_seq + 1} messages ({last_t_ns / 1e9:.2f} s): "
        f"{len(seqs)} readable, lost the last {last_seq + 1 - len(seqs)} ({lost_s:.2f} s)"
    )
    # Bound: the 1 s flush interval, plus one 250 ms timer period and scheduling slack.
    assert lost_s <= 1.4
    assert mcap_read.read_metadata(path) == {"fleet": {"text": "kill-test"}}

    report = mcap_read.recover(path, fixed)
    assert report.truncated and report.messages == len(seqs) and report.metadata == 1
    assert _complete(fixed)
    assert [msg["seq"] for _, _, msg in mcap_read.read_messages(fixed)] == seqs
    assert mcap_read.read_metadata(fixed) == {"fleet": {"text": "kill-test"}}
    with open(fixed, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None
    assert summary.statistics.message_count == len(seqs)


def test_cut_anywhere_reads_a_prefix(tmp_path: Path) -> None:
    """Truncating a file at any byte gives a readable prefix of its messages, never an error."""
    full = tmp_path / "full.mcap"
    with rec.Recorder(full, METADATA, chunk_size=2048) as r:
        for k in range(300):
            r.write("/cf1/state", m.encode(_state(k)), k, "State")
    data = full.read_bytes()
    everything = [msg["seq"] for _, _, msg in mcap_read.read_messages(full)]
    cut = tmp_path / "cut.mcap"
    previous = -1
    for size in sorted({*range(0, len(data), 997), len(data) - 1, 8, 9, 30}):
        cut.write_bytes(data[:size])
        seqs = [msg["seq"] for _, _, msg in mcap_read.read_messages(cut)]
        assert seqs == everything[: len(seqs)]
        assert len(seqs) >= previous  # more bytes never give fewer messages
        previous = len(seqs)
        report = mcap_read.recover(cut, tmp_path / "re.mcap")
        assert report.messages == len(seqs)
    assert previous == len(everything)  # cut inside the summary: every message survives


def test_recover_refuses_to_overwrite_its_source(tmp_path: Path) -> None:
    path = tmp_path / "a.mcap"
    with rec.Recorder(path):
        pass
    with pytest.raises(ValueError, match="differ"):
        mcap_read.recover(path, path)
    report = mcap_read.recover(path, tmp_path / "b.mcap")
    assert not report.truncated and report.messages == 0


def test_topic_and_metadata_helpers() -> None:
    assert rec.drone_topic("cf1", "pose") == "/cf1/pose"
    assert rec.DRONE_TOPIC_SCHEMAS["pose"] == "foxglove.PoseInFrame"
    assert set(rec.DRONE_TOPIC_SCHEMAS.values()) <= set(rec.SCHEMAS)
    with pytest.raises(ValueError):
        rec.drone_topic("cf1", "battery")
    with pytest.raises(ValueError):
        rec.drone_topic("a/b", "state")
    meta = rec.run_metadata("name: x\n", {"x": "h1"}, "configs/x.yaml")
    assert meta == {"fleet": {"text": "name: x\n", "path": "configs/x.yaml"}, "laws": {"x": "h1"}}
